"""Special files where a regular file is expected: refused with a typed error, never blocking.

A FIFO in place of a bundle file, a key, a drive log or a sample file used to block the reader
forever (open() waits for a writer); a folder gave a bare IsADirectoryError. Every file the
runtime and the tools read goes through plop_runtime.files.open_regular (non-blocking open, fstat,
then read). Each case runs the load in a thread: should it block, the test writes to the FIFO's
other end to free it and fails, instead of hanging the suite.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

import bundle_factory as bf
from plop_runtime import Predictor
from plop_runtime.bundle import load_bundle
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import (BundleError, BundleFileError, CheckpointError, CheckpointFileError, ConfigError,
                                 ConfigFileError, DataError, DataFileError, KeyFileError, ReleaseError,
                                 ReleaseStateFileError, SignatureError, SpecialFileError)
from plop_runtime.files import open_regular, read_regular
from plop_runtime.signing import SIGNATURE_NAME, generate_keypair, sign_bundle

pytestmark = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs POSIX FIFOs")

BLOCK_LIMIT_S = 30.0  # a load that has not returned by then is blocked (it returns in milliseconds)


def outcome(call, fifos=()):
    """The exception ``call()`` raises (None if it returns); fails the test, after unblocking, if it blocks."""
    result: dict = {}

    def run():
        try:
            call()
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            result["exc"] = exc

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(BLOCK_LIMIT_S)
    if worker.is_alive():
        for fifo in fifos:  # free the blocked open(): a writer appears and goes away
            try:
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass
        worker.join(5.0)
        pytest.fail(f"blocked on a FIFO for {BLOCK_LIMIT_S:g} s")
    return result.get("exc")


def replace_with_fifo(path: Path) -> Path:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()
    os.mkfifo(path)
    return path


def replace_with_folder(path: Path) -> Path:
    path.unlink()
    path.mkdir()
    return path


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    return generate_keypair(tmp_path_factory.mktemp("keys") / "vendor")


@pytest.fixture
def signed(tmp_path, keys):
    return bf.make_bundle(tmp_path, sign_key=keys[0])


def test_the_helper_refuses_each_kind_of_special_file(tmp_path):
    regular = tmp_path / "file"
    regular.write_bytes(b"abc")
    assert read_regular(regular, "test file") == b"abc"
    fifo = replace_with_fifo(tmp_path / "fifo")
    for path, kind in ((fifo, "FIFO"), (tmp_path, "folder"), (Path("/dev/zero"), "character device")):
        exc = outcome(lambda: open_regular(path, "test file"), [fifo])
        assert isinstance(exc, SpecialFileError) and kind in str(exc) and "not a regular file" in str(exc), exc
    with pytest.raises(SpecialFileError, match="does not exist"):
        open_regular(tmp_path / "nothing", "test file")
    with pytest.raises(SpecialFileError, match="more than the 2 accepted"):
        read_regular(regular, "test file", limit=2)


@pytest.mark.parametrize("name", ["plop.json", SIGNATURE_NAME, "model.onnx"])
def test_a_fifo_in_the_bundle_is_refused(signed, keys, name):
    fifo = replace_with_fifo(signed / name)
    exc = outcome(lambda: load_bundle(signed, trusted_keys=[keys[1]]), [fifo])
    assert isinstance(exc, BundleFileError) and isinstance(exc, BundleError), repr(exc)
    assert "FIFO (named pipe), not a regular file" in str(exc) and name in str(exc)
    exc = outcome(lambda: Predictor.from_bundle(signed, trusted_keys=[keys[1]]), [fifo])
    assert isinstance(exc, BundleFileError), repr(exc)


def test_a_folder_in_place_of_the_signature_is_a_typed_error(signed, keys):
    replace_with_folder(signed / SIGNATURE_NAME)
    with pytest.raises(BundleFileError, match=r"plop.sig: .* is a folder, not a regular file"):
        load_bundle(signed, trusted_keys=[keys[1]])


def test_a_fifo_or_a_device_as_a_key_is_refused(signed, keys, tmp_path):
    fifo = replace_with_fifo(tmp_path / "fleet.pub")
    exc = outcome(lambda: load_bundle(signed, trusted_keys=[fifo]), [fifo])
    assert isinstance(exc, KeyFileError) and isinstance(exc, SignatureError), repr(exc)
    os.symlink("/dev/zero", tmp_path / "zero.pub")
    with pytest.raises(KeyFileError, match="character device, not a regular file"):
        load_bundle(signed, trusted_keys=[tmp_path / "zero.pub"])
    private = replace_with_fifo(tmp_path / "signing.key")
    exc = outcome(lambda: sign_bundle(signed, private), [private])
    assert isinstance(exc, KeyFileError), repr(exc)
    with pytest.raises(KeyFileError, match="is a folder"):
        load_bundle(signed, trusted_keys=[tmp_path])


def test_plop_keys_reports_a_fifo_key_without_a_traceback(signed, tmp_path, capsys):
    from plop_runtime.tools.keys_cli import main

    fifo = replace_with_fifo(tmp_path / "fleet.pub")
    result = {}
    exc = outcome(lambda: result.update(rc=main(["verify", str(signed), "--trusted", str(fifo)])), [fifo])
    assert exc is None and result["rc"] == 2
    assert "FIFO (named pipe), not a regular file" in capsys.readouterr().err


def test_a_fifo_as_the_release_state_file_is_refused(signed, keys, tmp_path):
    from plop_runtime.release import Release

    sign_bundle(signed, keys[0], release=Release.new(5))
    fifo = replace_with_fifo(tmp_path / "release.state")
    exc = outcome(lambda: load_bundle(signed, trusted_keys=[keys[1]], state_file=fifo), [fifo])
    assert isinstance(exc, ReleaseStateFileError) and isinstance(exc, ReleaseError), repr(exc)


@pytest.fixture
def drive_log(tmp_path):
    from plop_runtime.logs import DriveLogWriter
    from plop_runtime.tools.replay import procedural_drive

    folder = tmp_path / "data" / "logs" / "drive"
    writer = DriveLogWriter(folder, scene="drive", source="test", camera={"fov_deg": 70})
    for frame in procedural_drive(3, points=200, vehicles=2, image_size=(36, 64)):
        writer.add(frame)
    return writer.close()


@pytest.mark.parametrize("name", ["log.json", "frames.npz", "detections.npz", "lidar/000001.npy",
                                  "camera/000001.jpg"])
def test_a_fifo_in_a_drive_log_is_refused(drive_log, name):
    from plop_runtime.logs import DriveLog

    fifo = replace_with_fifo(drive_log / name)

    def read():
        log = DriveLog.open(drive_log)
        log.frame(1)

    exc = outcome(read, [fifo])
    assert isinstance(exc, DataFileError) and isinstance(exc, DataError), repr(exc)
    assert "FIFO" in str(exc)


def test_a_folder_in_place_of_a_camera_frame_is_refused(drive_log):
    from plop_runtime.logs import DriveLog

    replace_with_folder(drive_log / "camera" / "000002.jpg")
    with pytest.raises(DataFileError, match="is a folder"):
        DriveLog.open(drive_log).frame(2)


def test_a_fifo_dataset_json_stops_plop_predict_with_an_error(drive_log, tmp_path, capsys):
    from plop_runtime.tools.predict_cli import main

    data = drive_log.parent.parent
    fifo = replace_with_fifo(data / "dataset.json")
    result = {}
    exc = outcome(lambda: result.update(rc=main([str(bf.make_bundle(tmp_path)), "--data", str(data), "--out",
                                                 str(tmp_path / "p.json"), "--no-progress"])), [fifo])
    assert exc is None and result["rc"] == 2 and "FIFO" in capsys.readouterr().err


@pytest.fixture
def samples(tmp_path):
    from plop_runtime.samples import SampleWriter, sample_fields

    cfg = PLOPConfig.preset("tiny")
    with SampleWriter(tmp_path, "train", cfg, shard_size=4) as writer:
        for k in range(3):
            writer.add({name: np.full(shape, k, dtype) for name, (dtype, shape) in sample_fields(cfg).items()})
    return tmp_path


@pytest.mark.parametrize("name, error", [
    ("samples/64x112/train/shard_00000/bev.npy", DataFileError),
    ("samples/64x112/train/shard_00000/shard.json", DataFileError),
    ("samples/64x112/config.json", ConfigFileError),
])
def test_a_fifo_in_a_sample_set_is_refused(samples, name, error):
    from plop_runtime.samples import SampleReader

    fifo = replace_with_fifo(samples / name)
    exc = outcome(lambda: SampleReader(samples, "train")[0], [fifo])
    assert isinstance(exc, error), repr(exc)
    assert isinstance(exc, (DataError, ConfigError)) and "FIFO" in str(exc)


def test_sample_fields_read_through_the_helper_are_the_same_memory_maps(samples):
    from plop_runtime.samples import SampleReader

    reader = SampleReader(samples, "train")
    assert isinstance(reader[2]["bev"], np.memmap) and reader[2]["command"] == 2
    np.testing.assert_array_equal(reader.batch(0, 3, names=["frame"])["frame"], [0, 1, 2])


def test_a_fifo_as_a_checkpoint_is_refused(tmp_path):
    pytest.importorskip("torch")
    from plop_deploy.checkpoint import load_checkpoint

    fifo = replace_with_fifo(tmp_path / "model.pt")
    exc = outcome(lambda: load_checkpoint(fifo), [fifo])
    assert isinstance(exc, CheckpointFileError) and isinstance(exc, CheckpointError), repr(exc)


def test_a_fifo_as_a_config_file_is_refused(tmp_path):
    fifo = replace_with_fifo(tmp_path / "config.json")
    exc = outcome(lambda: PLOPConfig.load(fifo), [fifo])
    assert isinstance(exc, ConfigFileError), repr(exc)
    (tmp_path / "ok.json").write_text(json.dumps(PLOPConfig.preset("tiny").to_dict()))
    assert PLOPConfig.load(tmp_path / "ok.json") == PLOPConfig.preset("tiny")
