"""Checkpoints: round trip, refusal of code-executing pickles, truncation, version and config mismatch."""

from __future__ import annotations

import os
import random
import pickle
import warnings
import zipfile
from pathlib import Path

import pytest
import torch

from plop_deploy.checkpoint import FORMAT_VERSION, load_checkpoint, read_checkpoint_config, save_checkpoint
from plop_deploy.model import PLOP
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import (CheckpointCorruptError, CheckpointError, CheckpointFormatError,
                                 ConfigMismatchError, UnsafeCheckpointError)

TINY = PLOPConfig.preset("tiny")


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, PLOP]:
    torch.manual_seed(3)
    model = PLOP(TINY)
    opt = torch.optim.RAdam(model.parameters(), lr=1e-3)
    path = tmp_path_factory.mktemp("ckpt") / "model.pt"
    save_checkpoint(path, model, step=7, epoch=2, metrics={"val": {"minADE_12": 1.5}},
                    train_meta={"rng": torch.arange(5, dtype=torch.uint8), "history": [{"epoch": 1}]}, optimizer=opt)
    return path, model.eval()


def test_round_trip_bitwise(saved: tuple[Path, PLOP]) -> None:
    path, model = saved
    loaded, meta = load_checkpoint(path)
    assert not loaded.training
    assert meta["step"] == 7 and meta["epoch"] == 2 and meta["metrics"]["val"]["minADE_12"] == 1.5
    assert meta["config"] == TINY and read_checkpoint_config(path) == TINY
    assert torch.equal(meta["train"]["rng"], torch.arange(5, dtype=torch.uint8))
    assert meta["train"]["history"] == [{"epoch": 1}]
    inputs = model.example_inputs(batch=2, neighbours=3)
    with torch.no_grad():
        ref, out = model(**inputs), loaded(**inputs)
    for name in ref:
        assert torch.equal(ref[name], out[name]), name
    _, meta = load_checkpoint(path, with_optimizer=True)
    assert meta["optimizer"]["param_groups"][0]["lr"] == 1e-3


def test_file_layout(saved: tuple[Path, PLOP]) -> None:
    data = torch.load(saved[0], weights_only=True)
    assert data["format"] == "plop-checkpoint" and data["format_version"] == FORMAT_VERSION
    assert data["config"] == TINY.to_dict()
    assert set(data) == {"format", "format_version", "config", "state_dict", "optimizer", "meta"}


def test_write_is_atomic(tmp_path: Path, saved: tuple[Path, PLOP]) -> None:
    path = tmp_path / "m.pt"
    save_checkpoint(path, saved[1], step=1, epoch=0)
    before = path.read_bytes()

    class Boom:  # not a plain value: the save is refused before anything is written
        pass

    with pytest.raises(CheckpointFormatError, match=r"checkpoint\['meta'\]\['metrics'\]\['x'\] is a Boom"):
        save_checkpoint(path, saved[1], step=2, epoch=0, metrics={"x": Boom()})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]  # no temporary file left behind


class _Payload:
    """Unpickling this runs a shell command that creates a marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_code_executing_pickle_is_refused(tmp_path: Path, saved: tuple[Path, PLOP]) -> None:
    marker = tmp_path / "pwned"
    data = torch.load(saved[0], weights_only=True)
    data["meta"]["train"]["evil"] = _Payload(marker)
    evil = tmp_path / "evil.pt"
    torch.save(data, evil)
    with pytest.raises(UnsafeCheckpointError, match="need code execution"):
        load_checkpoint(evil)
    assert not marker.exists()
    # The same payload as a bare (non-torch, protocol 4) pickle.
    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps({"format": "plop-checkpoint", "x": _Payload(marker)}, protocol=4))
    with pytest.raises(UnsafeCheckpointError, match="need code execution"):
        load_checkpoint(raw)
    assert not marker.exists()
    # Sanity of the test itself: the payload does create the marker when unpickled unsafely.
    pickle.loads(raw.read_bytes())
    assert marker.exists()


def test_only_the_pickle_protocol_warning_of_torch_load_is_silenced(tmp_path: Path, saved: tuple[Path, PLOP],
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    foreign = tmp_path / "protocol4.pt"
    foreign.write_bytes(pickle.dumps({"format": "plop-checkpoint"}, protocol=4))  # torch warns, then cannot read it
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning that got through would surface as the error instead
        with pytest.raises(CheckpointCorruptError, match="corrupt pickle"):
            load_checkpoint(foreign)
    real_load = torch.load

    def load(*args, **kwargs):
        warnings.warn("an unrelated warning of torch.load", UserWarning)
        return real_load(*args, **kwargs)

    monkeypatch.setattr(torch, "load", load)
    with pytest.warns(UserWarning, match="an unrelated warning of torch.load"):
        load_checkpoint(saved[0])


def test_truncated_and_garbage(tmp_path: Path, saved: tuple[Path, PLOP]) -> None:
    blob = saved[0].read_bytes()
    for name, content in [("trunc.pt", blob[: len(blob) // 2]), ("head.pt", blob[:100]), ("empty.pt", b""),
                          ("garbage.pt", random.Random(0).randbytes(4096)), ("text.pt", b"not a checkpoint\n" * 20)]:
        bad = tmp_path / name
        bad.write_bytes(content)
        with pytest.raises(CheckpointCorruptError, match="truncated or not a checkpoint|corrupt pickle"):
            load_checkpoint(bad)


def test_corrupt_pickle_inside_archive(tmp_path: Path, saved: tuple[Path, PLOP]) -> None:
    bad = tmp_path / "badpkl.pt"
    with zipfile.ZipFile(saved[0]) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.namelist():
            content = zin.read(item)
            zout.writestr(item, b"\x80\x02garbage" if item.endswith("data.pkl") else content)
    with pytest.raises(CheckpointCorruptError):
        load_checkpoint(bad)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")


def _rewrite(src: Path, dst: Path, edit) -> Path:
    data = torch.load(src, weights_only=True)
    edit(data)
    torch.save(data, dst)
    return dst


def test_unknown_format_version_and_foreign_file(tmp_path: Path, saved: tuple[Path, PLOP]) -> None:
    newer = _rewrite(saved[0], tmp_path / "v2.pt", lambda d: d.update(format_version=FORMAT_VERSION + 1))
    with pytest.raises(CheckpointFormatError, match="format_version 2; this plop-deploy reads version 1"):
        load_checkpoint(newer)
    foreign = tmp_path / "sd.pt"
    torch.save(PLOP(TINY).state_dict(), foreign)  # a bare state dict, not our format
    with pytest.raises(CheckpointFormatError, match="not a plop checkpoint"):
        load_checkpoint(foreign)


def test_weights_not_matching_the_config(tmp_path: Path, saved: tuple[Path, PLOP]) -> None:
    with pytest.raises(ConfigMismatchError, match=r"image_encoder\.stages\.0\.0\.weight.*\(4, 3, 3, 3\).*"
                                                  r"\(16, 3, 3, 3\)"):
        load_checkpoint(saved[0], config=TINY.replace(image_widths=(16, 8, 8, 16, 16)))

    def drop(d):
        del d["state_dict"]["nbr_head.out.bias"]

    with pytest.raises(ConfigMismatchError, match="'nbr_head.out.bias'.*missing"):
        load_checkpoint(_rewrite(saved[0], tmp_path / "drop.pt", drop))

    def shrink(d):
        d["config"]["num_modes"] = 6  # the stored config no longer fits the stored weights

    with pytest.raises(ConfigMismatchError, match="ego_heads.0.out.weight"):
        load_checkpoint(_rewrite(saved[0], tmp_path / "k6.pt", shrink))
