"""Anti-rollback and expiry: the signed release version and expiry, and the vehicle's release state file.

An older bundle validly signed by the same key used to load. Now plop.json carries a release
version and an expiry inside the signed bytes (plop-keys sign, plop-export --sign), and a vehicle
that keeps a state file refuses anything older than what it accepted, and anything expired.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

import bundle_factory as bf
from plop_runtime import Predictor
from plop_runtime.bundle import load_bundle
from plop_runtime.errors import ExpiredBundleError, ProbeValueError, ReleaseError, RollbackError, SignatureError
from plop_runtime.release import Release, ReleaseState, format_time, parse_time
from plop_runtime.signing import generate_keypair, key_id, load_public_key, sign_bundle
from plop_runtime.tools.keys_cli import main as keys_main

NOW = parse_time("2027-01-01T00:00:00Z")
DAY = 86400.0


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    return generate_keypair(tmp_path_factory.mktemp("keys") / "vendor")


def release_bundle(root, keys, version, seed=0, valid_days=30.0, now=NOW):
    folder = bf.make_bundle(root / f"v{version}-{seed}", seed=seed)
    sign_bundle(folder, keys[0], release=Release.new(version, valid_days, now=now))
    return folder


def test_the_signer_writes_the_release_into_the_signed_manifest(tmp_path, keys):
    folder = release_bundle(tmp_path, keys, 7)
    assert bf.manifest(folder)["release"] == {"version": 7, "expires": "2027-01-31T00:00:00Z"}
    bundle = load_bundle(folder, trusted_keys=[keys[1]], now=NOW)
    assert bundle.release == Release(7, NOW + 30 * DAY)
    assert load_bundle(folder).release.version == 7  # not compared with the copy embedded in model.onnx
    text = (folder / "plop.json").read_bytes()  # the release is inside what the signature covers
    (folder / "plop.json").write_bytes(text.replace(b'"version": 7', b'"version": 8'))
    with pytest.raises(SignatureError, match="does not match plop.json"):
        load_bundle(folder, trusted_keys=[keys[1]], now=NOW)


def test_an_older_release_is_refused_once_a_newer_one_was_accepted(tmp_path, keys):
    state = tmp_path / "vehicle" / "release.json"
    v1, v2, v3 = (release_bundle(tmp_path, keys, v) for v in (1, 2, 3))
    load_bundle(v2, trusted_keys=[keys[1]], state_file=state, now=NOW)
    recorded = json.loads(state.read_text())
    assert recorded["release_version"] == 2 and recorded["key_id"] == key_id(load_public_key(keys[1]))
    with pytest.raises(RollbackError, match=r"is release 1, older than release 2 this vehicle already accepted"):
        load_bundle(v1, trusted_keys=[keys[1]], state_file=state, now=NOW)
    load_bundle(v2, trusted_keys=[keys[1]], state_file=state, now=NOW)  # a restart: the same release again
    other2 = release_bundle(tmp_path, keys, 2, seed=1)  # another bundle under a version already used
    with pytest.raises(RollbackError, match="already accepted with another plop.json"):
        load_bundle(other2, trusted_keys=[keys[1]], state_file=state, now=NOW)
    with Predictor.from_bundle(v3, trusted_keys=[keys[1]], state_file=state, now=NOW, threads=1):
        pass
    assert json.loads(state.read_text())["release_version"] == 3
    with pytest.raises(RollbackError, match="older than release 3"):
        Predictor.from_bundle(v2, trusted_keys=[keys[1]], state_file=state, now=NOW)
    assert sorted(p.name for p in state.parent.iterdir()) == ["release.json"]  # no temporary file left


def test_an_expired_release_is_refused(tmp_path, keys):
    folder = release_bundle(tmp_path, keys, 1, valid_days=30.0)
    load_bundle(folder, trusted_keys=[keys[1]], now=NOW + 29 * DAY)
    with pytest.raises(ExpiredBundleError, match=r"release 1 expired at 2027-01-31T00:00:00Z \(now 2027-02-02"):
        load_bundle(folder, trusted_keys=[keys[1]], now=NOW + 32 * DAY)
    with pytest.raises(ExpiredBundleError):
        Predictor.from_bundle(folder, trusted_keys=[keys[1]], now=NOW + 32 * DAY)
    bundle = load_bundle(folder, trusted_keys=[keys[1]], now=NOW)
    with pytest.raises(ExpiredBundleError):  # a Bundle object is checked again when used
        Predictor.from_bundle(bundle, trusted_keys=[keys[1]], now=NOW + 32 * DAY)
    load_bundle(folder, now=NOW + 32 * DAY)  # without keys the release is unauthenticated: not judged
    never = bf.make_bundle(tmp_path / "never")
    sign_bundle(never, keys[0], release=Release.new(2, valid_days=None))
    load_bundle(never, trusted_keys=[keys[1]], now=NOW + 1e4 * DAY)


def test_a_state_file_needs_signed_versions(tmp_path, keys):
    state = tmp_path / "release.json"
    unsigned = bf.make_bundle(tmp_path / "u")
    with pytest.raises(ReleaseError, match="without trusted_keys"):
        load_bundle(unsigned, state_file=state)
    no_release = bf.make_bundle(tmp_path / "n", sign_key=keys[0])  # signed the old way, no release field
    with pytest.raises(RollbackError, match="carries no signed release version"):
        load_bundle(no_release, trusted_keys=[keys[1]], state_file=state)
    assert not state.exists()


@pytest.mark.parametrize("content", [b"", b"{not json", b'{"format": "plop-release-state", "version": 1}',
                                     b'["plop-release-state"]'])
def test_an_unreadable_state_file_refuses_every_bundle(tmp_path, keys, content):
    state = tmp_path / "release.json"
    state.write_bytes(content)
    folder = release_bundle(tmp_path, keys, 9)
    with pytest.raises(ReleaseError, match="refusing every bundle until it is repaired"):
        load_bundle(folder, trusted_keys=[keys[1]], state_file=state, now=NOW)
    assert state.read_bytes() == content


def test_the_state_file_is_replaced_atomically(tmp_path, keys, monkeypatch):
    state = tmp_path / "release.json"
    v1, v2 = release_bundle(tmp_path, keys, 1), release_bundle(tmp_path, keys, 2)
    load_bundle(v1, trusted_keys=[keys[1]], state_file=state, now=NOW)
    before = state.read_bytes()
    calls = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real_fsync(fd))[1])

    def power_cut(src, dst):
        raise OSError("injected: power cut during rename")

    monkeypatch.setattr(os, "replace", power_cut)
    with pytest.raises(OSError, match="power cut"):
        load_bundle(v2, trusted_keys=[keys[1]], state_file=state, now=NOW)
    assert calls  # the new content was fsynced before the rename was tried
    assert state.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == [
        "release.json"]


def test_the_state_advances_only_once_the_engine_accepted_the_bundle(tmp_path, keys):
    from onnx import numpy_helper

    state = tmp_path / "release.json"
    good = release_bundle(tmp_path, keys, 1)
    Predictor.from_bundle(good, trusted_keys=[keys[1]], state_file=state, now=NOW, threads=1).close()
    broken = bf.make_bundle(tmp_path / "broken")

    def nan(proto):
        t = max((t for t in proto.graph.initializer if t.data_type == 1), key=lambda t: int(np.prod(t.dims)))
        t.CopyFrom(numpy_helper.from_array(np.full_like(numpy_helper.to_array(t), np.nan), t.name))

    bf.rewrite_graph(broken, nan)
    sign_bundle(broken, keys[0], release=Release.new(2, now=NOW))
    with pytest.raises(ProbeValueError):
        Predictor.from_bundle(broken, trusted_keys=[keys[1]], state_file=state, now=NOW)
    assert ReleaseState(state).read()["release_version"] == 1  # the good release can still be reinstalled
    Predictor.from_bundle(good, trusted_keys=[keys[1]], state_file=state, now=NOW, threads=1).close()


def test_plop_keys_sets_and_checks_the_release(tmp_path, keys, capsys):
    folder = bf.make_bundle(tmp_path)
    assert keys_main(["sign", str(folder), "--key", str(keys[0]), "--release-version", "41",
                      "--valid-days", "10"]) == 0
    assert "release 41, expires" in capsys.readouterr().out
    release = bf.manifest(folder)["release"]
    assert release["version"] == 41 and parse_time(release["expires"]) > parse_time(format_time(0))
    state = tmp_path / "state.json"
    assert keys_main(["verify", str(folder), "--trusted", str(keys[1]), "--state-file", str(state)]) == 0
    assert "release 41" in capsys.readouterr().out
    assert keys_main(["sign", str(folder), "--key", str(keys[0]), "--release-version", "40"]) == 0
    assert keys_main(["verify", str(folder), "--trusted", str(keys[1]), "--state-file", str(state)]) == 2
    assert "older than release 41" in capsys.readouterr().err
    assert keys_main(["sign", str(folder), "--key", str(keys[0]), "--no-expiry"]) == 0  # default version: now
    assert bf.manifest(folder)["release"]["expires"] is None
    assert bf.manifest(folder)["release"]["version"] > 1_700_000_000


def test_plop_export_sign_sets_the_release(tmp_path, keys, tiny_checkpoint_path, capsys):
    from plop_export.cli import main

    out = tmp_path / "bundle"
    assert main([str(tiny_checkpoint_path), "--out", str(out), "--sign", str(keys[0]), "--release-version", "12",
                 "--valid-days", "90", "--quiet"]) == 0
    bundle = load_bundle(out, trusted_keys=[keys[1]])
    assert bundle.release.version == 12 and bundle.release.expires is not None
    assert main([str(tiny_checkpoint_path), "--out", str(tmp_path / "x"), "--release-version", "3", "--quiet"]) == 2
    assert "need --sign" in capsys.readouterr().err and not (tmp_path / "x").exists()
