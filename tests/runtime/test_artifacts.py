"""Artefact attacks: damaged or hostile bundles and checkpoints are refused, each with its own error.

For every bundle attack the loader must raise a specific BundleError subclass before any engine
is built, and must not open any file outside the bundle folder: an audit hook records every
``open`` made by Python code while the attack runs, and a canary file outside the bundle proves a
symlink or a '..' reference was never followed. (ONNX Runtime's own C++ file reads are not seen by
the hook; that the session is built from the verified bytes, never from a path, is shown by
deleting the files after verification.)
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plop_runtime import Predictor
from plop_runtime.bundle import load_bundle, manifest_without_hash, read_onnx_facts, sha256_hex
from plop_runtime.engines import create_runner
from plop_runtime.errors import (BundleError, EngineError, IntegrityError, ManifestError, ModelFormatError,
                                 SchemaVersionError, UnsafePathError)


import test_bundle as bundles  # noqa: E402 (tests/runtime/conftest.py puts this folder on sys.path)

# --- recording file opens --------------------------------------------------------------------------

_OPENED: list[str] | None = None


def _audit(event: str, args: tuple) -> None:
    if _OPENED is not None and event in ("open", "os.listdir", "os.scandir") and args and isinstance(args[0], (str, bytes, os.PathLike)):
        _OPENED.append(os.fsdecode(args[0]))


sys.addaudithook(_audit)  # process-wide and permanent; it records only inside opened_files()


@contextmanager
def opened_files():
    global _OPENED
    _OPENED = seen = []
    try:
        yield seen
    finally:
        _OPENED = None


def assert_stays_inside(seen: list[str], root: Path) -> None:
    real = root.resolve()
    outside = [p for p in seen if real not in Path(p).resolve().parents and Path(p).resolve() != real
               and not p.endswith((".py", ".pyc"))]  # a lazy import is not a bundle read
    assert outside == [], f"read outside the bundle {root}: {outside}"


@contextmanager
def no_engine(monkeypatch):
    """Fail the test if an engine runner is created (the bundle must be refused before)."""
    import plop_runtime.predictor as predictor_module

    def refuse(*args, **kwargs):
        raise AssertionError("an engine was built for a bundle that should have been refused")

    monkeypatch.setattr(predictor_module, "create_runner", refuse)
    yield


def attack(folder: Path, error: type[BundleError], match: str, monkeypatch) -> BundleError:
    """from_bundle must raise ``error`` (exactly that class) matching ``match``, read nothing outside, build nothing."""
    with no_engine(monkeypatch), opened_files() as seen, pytest.raises(error, match=match) as info:
        Predictor.from_bundle(folder)
    assert type(info.value) is error, f"expected {error.__name__}, got {type(info.value).__name__}: {info.value}"
    assert_stays_inside(seen, folder)
    return info.value


# --- helpers to edit a bundle ------------------------------------------------------------------------

def _manifest(folder: Path) -> dict:
    return json.loads((folder / "plop.json").read_text())


def _save(folder: Path, manifest: dict) -> None:
    (folder / "plop.json").write_text(json.dumps(manifest))


def _rehash(folder: Path, key: str = "model") -> None:
    """Make plop.json's hash and size of ``files[key]`` match the file again (a consistent forgery)."""
    m = _manifest(folder)
    data = (folder / m["files"][key]["path"]).read_bytes()
    m["files"][key].update(sha256=sha256_hex(data), bytes=len(data))
    _save(folder, m)


def _reembed(folder: Path, manifest: dict) -> None:
    """Write ``manifest`` as plop.json and inside model.onnx (the forgery the embedded copy cannot catch)."""
    import onnx

    proto = onnx.load(str(folder / "model.onnx"), load_external_data=False)
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = "plop.json", json.dumps(manifest_without_hash(manifest))
    onnx.save_model(proto, str(folder / "model.onnx"))
    _save(folder, manifest)
    _rehash(folder)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root = tmp_path_factory.mktemp("art")
    return {"full": bundles.make_bundle(root), "ego": bundles.make_bundle(root, variant="ego-only"),
            "ext": bundles.make_bundle(root, external=True), "other": bundles.make_bundle(root, seed=1)}


@pytest.fixture
def bundle(source, tmp_path):
    dest = tmp_path / "bundle"
    shutil.copytree(source["full"], dest)
    return dest


@pytest.fixture
def ext_bundle(source, tmp_path):
    dest = tmp_path / "bundle-ext"
    shutil.copytree(source["ext"], dest)
    return dest


@pytest.fixture
def canary(tmp_path):
    """A file outside every bundle: no attack may get it opened."""
    path = tmp_path / "outside" / "secret.onnx"
    path.parent.mkdir()
    path.write_bytes(b"outside the bundle")
    return path


# --- the model file ----------------------------------------------------------------------------------

@settings(max_examples=25, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.floats(0.0, 1.0), bit=st.integers(0, 7))
def test_a_flipped_bit_anywhere_in_the_model_is_an_integrity_error(source, tmp_path_factory, monkeypatch, where, bit):
    folder = tmp_path_factory.mktemp("flip") / "b"
    shutil.copytree(source["full"], folder)
    data = bytearray((folder / "model.onnx").read_bytes())
    pos = min(int(where * len(data)), len(data) - 1)
    data[pos] ^= 1 << bit
    (folder / "model.onnx").write_bytes(bytes(data))
    attack(folder, IntegrityError, rf"model.onnx: sha256 mismatch: manifest says {_manifest(folder)['files']['model']['sha256']}",
           monkeypatch)


@pytest.mark.parametrize("cut", [0.0, 0.001, 0.3, 0.75, 0.999])
def test_truncated_model_with_a_matching_hash_is_refused_before_the_engine(bundle, monkeypatch, cut):
    data = (bundle / "model.onnx").read_bytes()
    (bundle / "model.onnx").write_bytes(data[: int(cut * len(data))])
    _rehash(bundle)
    if cut == 0.0:
        attack(bundle, ModelFormatError, "model.onnx is empty", monkeypatch)
    else:
        err = attack(bundle, ModelFormatError, r"model.onnx: truncated|holds no graph", monkeypatch)
        assert "truncated" in str(err) or "no graph" in str(err)


def test_model_cut_at_a_field_boundary_loses_its_manifest(bundle, monkeypatch):
    """Protobuf puts metadata_props (field 14) last: cutting just before it leaves a walkable graph."""
    data = (bundle / "model.onnx").read_bytes()
    facts_end = data.rfind(b"plop.json")  # the metadata entry's key
    # Walk back to the tag byte of field 14 (0x72) that starts the entry.
    start = data.rfind(b"\x72", 0, facts_end)
    (bundle / "model.onnx").write_bytes(data[:start])
    _rehash(bundle)
    assert "plop.json" not in read_onnx_facts((bundle / "model.onnx").read_bytes()).metadata
    attack(bundle, ManifestError, "carries no embedded manifest", monkeypatch)


@pytest.mark.parametrize("garbage", [b"\x00" * 64, b"\xff" * 64, b"\x08" + b"\xff" * 20, b"\x3a\xff\xff\xff\xff\x0f",
                                     b"PK\x03\x04 not onnx at all", b"\x0b"])
def test_garbage_model_with_a_matching_hash_is_a_model_format_error(bundle, monkeypatch, garbage):
    (bundle / "model.onnx").write_bytes(garbage)
    _rehash(bundle)
    attack(bundle, ModelFormatError, "model.onnx", monkeypatch)


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(blob=st.binary(min_size=0, max_size=256))
def test_the_onnx_reader_never_fails_any_other_way(blob):
    try:
        facts = read_onnx_facts(blob)
    except ModelFormatError:
        return
    assert facts.has_graph  # random bytes that happen to walk as a protobuf with a graph field


# --- the manifest ------------------------------------------------------------------------------------

@pytest.mark.parametrize("edit, error, match", [
    (lambda m: m["config"].update(num_modes=6), ManifestError, r"ego_coef is float32 .* implies float32 \['batch', 6"),
    (lambda m: m["config"].update(num_modes="six"), ManifestError, "field config.num_modes: expected integer, got str"),
    (lambda m: m["config"].update(warp_drive=True), ManifestError, r"unknown config fields \['warp_drive'\]"),
    (lambda m: m.update(precision="int4"), ManifestError, r"field precision: 'int4' is not one of"),
    (lambda m: m.update(variant="turbo"), ManifestError, "field variant: 'turbo' is not one of"),
    (lambda m: m.update(schema_version=99), SchemaVersionError, "schema_version 99 is newer"),
    (lambda m: m.update(schema_version="1"), ManifestError, "schema_version must be an integer"),
    (lambda m: m["outputs"].append(dict(m["outputs"][0], name="laser_eyes")), ManifestError, "unknown tensor 'laser_eyes'"),
    (lambda m: m.update(outputs_kept=m["outputs_kept"][:2]), ManifestError, "outputs_kept .* disagrees"),
    (lambda m: m.update(reports={"parity": "trust me"}), ManifestError, r"manifest from another model.*\['reports'\]"),
    (lambda m: m.update(files={"model": "model.onnx"}), ManifestError, "field files.model: expected object, got str"),
])
def test_edited_manifest(bundle, monkeypatch, edit, error, match):
    m = _manifest(bundle)
    edit(m)
    _save(bundle, m)
    attack(bundle, error, match, monkeypatch)


def test_manifest_from_another_model(source, bundle, monkeypatch):
    """The ego-only bundle's plop.json beside the full model.onnx, its hash forged to match."""
    m = _manifest(source["ego"])
    data = (bundle / "model.onnx").read_bytes()
    m["files"]["model"].update(sha256=sha256_hex(data), bytes=len(data))
    _save(bundle, m)
    attack(bundle, ManifestError, r"manifest from another model.*fields \[.*'inputs'.*'variant'", monkeypatch)


def test_graph_from_another_model_with_a_forged_embedded_manifest(source, bundle):
    """Full plop.json embedded in the ego-only graph: the loader cannot tell, the engine must."""
    shutil.copy(source["ego"] / "model.onnx", bundle / "model.onnx")
    _reembed(bundle, _manifest(bundle))
    b = load_bundle(bundle)
    with pytest.raises(EngineError, match=r"model.onnx has inputs .*'command'.*the manifest declares .*'nbr_past'"):
        create_runner("onnxruntime", b, cache=False).activate()


# --- paths: '..', absolute, symlinks ---------------------------------------------------------------

@pytest.mark.parametrize("ref, match", [
    ("../outside/secret.onnx", r"contains '\.\.'"),
    ("..\\outside\\secret.onnx", r"contains '\.\.'"),
    ("sub/../../outside/secret.onnx", r"contains '\.\.'"),
    ("ABSOLUTE", "is an absolute path"),
    ("C:\\Windows\\model.onnx", "is an absolute path"),
    ("model.onnx\x00.txt", "NUL byte"),
])
def test_manifest_file_reference_outside(bundle, canary, monkeypatch, ref, match):
    m = _manifest(bundle)
    m["files"]["model"]["path"] = str(canary) if ref == "ABSOLUTE" else ref
    _save(bundle, m)
    attack(bundle, UnsafePathError, match, monkeypatch)


def test_empty_file_reference_is_a_manifest_error(bundle, monkeypatch):
    m = _manifest(bundle)
    m["files"]["model"]["path"] = ""
    _save(bundle, m)
    attack(bundle, ManifestError, r"field files.model.path: empty or too short string ''", monkeypatch)


def test_extra_file_entry_outside_is_refused_before_anything_is_read(bundle, canary, monkeypatch):
    m = _manifest(bundle)
    m["files"]["notes"] = {"path": "../outside/secret.onnx", "sha256": "0" * 64, "bytes": 18}
    _save(bundle, m)
    with opened_files() as seen:
        attack(bundle, UnsafePathError, r"files.notes: .*contains '\.\.'", monkeypatch)
    assert not any(p.endswith("model.onnx") for p in seen)  # refused before reading even the model


def test_model_symlinked_out_of_the_bundle(bundle, canary, monkeypatch):
    shutil.copy(bundle / "model.onnx", canary)
    (bundle / "model.onnx").unlink()
    os.symlink(canary, bundle / "model.onnx")
    attack(bundle, UnsafePathError, "resolves to .*outside the bundle folder", monkeypatch)


def test_bundle_subfolder_symlinked_out(bundle, canary, monkeypatch):
    os.symlink(canary.parent, bundle / "weights")
    m = _manifest(bundle)
    m["files"]["model"]["path"] = "weights/secret.onnx"
    _save(bundle, m)
    attack(bundle, UnsafePathError, "outside the bundle folder", monkeypatch)


def _set_locations(folder: Path, location: str) -> None:
    import onnx

    proto = onnx.load(str(folder / "model.onnx"), load_external_data=False)
    for init in proto.graph.initializer:
        for e in init.external_data:
            if e.key == "location":
                e.value = location
    onnx.save_model(proto, str(folder / "model.onnx"))
    _rehash(folder)


@pytest.mark.parametrize("location, match", [("../outside/secret.onnx", r"contains '\.\.'"),
                                             ("ABSOLUTE", "is an absolute path")])
def test_external_data_reference_outside(ext_bundle, canary, monkeypatch, location, match):
    _set_locations(ext_bundle, str(canary) if location == "ABSOLUTE" else location)
    attack(ext_bundle, UnsafePathError, rf"initializer .* external data: .*{match}", monkeypatch)


def test_external_data_symlinked_out(ext_bundle, canary, monkeypatch):
    shutil.copy(ext_bundle / "model.onnx.data", canary)
    (ext_bundle / "model.onnx.data").unlink()
    os.symlink(canary, ext_bundle / "model.onnx.data")
    attack(ext_bundle, UnsafePathError, "model.onnx.data.*resolves to .*outside the bundle folder", monkeypatch)


def test_sessions_use_the_verified_bytes_external_data_included(ext_bundle, source):
    b = load_bundle(ext_bundle)
    for name in ("model.onnx", "model.onnx.data"):
        (ext_bundle / name).write_bytes(b"replaced after verification")
    with Predictor(b, create_runner("onnxruntime", b, cache=False)) as p:
        ref = Predictor.from_bundle(source["full"], cache=False)
        frames = bundles_frames()
        np.testing.assert_allclose(p.predict(frames).ego.means, ref.predict(frames).ego.means, atol=1e-5)
        ref.close()


def bundles_frames():
    from plop_runtime.tools.replay import procedural_drive

    return procedural_drive(3, points=500, vehicles=3, image_size=(36, 64))


# --- checkpoints ----------------------------------------------------------------------------------

class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint_path):
    return tiny_checkpoint_path  # tests/runtime/conftest.py


@pytest.mark.parametrize("where", ["meta", "state_dict", "top"])
def test_pickle_payload_checkpoint_is_refused_by_the_exporter(checkpoint, tmp_path, where):
    import torch

    from plop_export.pipeline import export_bundle
    from plop_runtime.errors import UnsafeCheckpointError

    marker = tmp_path / "pwned"
    data = torch.load(checkpoint, weights_only=True)
    payload = _Payload(marker)
    if where == "meta":
        data["meta"]["train"]["evil"] = payload
    elif where == "state_dict":
        data["state_dict"]["image_encoder.stages.0.0.weight"] = payload
    else:
        data = payload
    evil = tmp_path / "evil.pt"
    torch.save(data, evil)
    out = tmp_path / "bundle"
    with pytest.raises(UnsafeCheckpointError, match=r"evil.pt holds objects that need code execution to load; refused"):
        export_bundle(evil, out, progress=False)
    assert not marker.exists() and not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["evil.pt"]  # no temporary folder left either


@pytest.mark.parametrize("content, error, match", [
    (lambda t, d: [1, 2, 3], "CheckpointFormatError", "expected format 'plop-checkpoint', found 'list'"),
    (lambda t, d: t.zeros(3), "CheckpointFormatError", "found 'Tensor'"),
    (lambda t, d: dict(d, state_dict=list(d["state_dict"].values())), "CheckpointFormatError",
     "field 'state_dict' is missing or not a dict"),
    (lambda t, d: dict(d, config=dict(d["config"], num_modes="twelve")), "CheckpointFormatError",
     "its config is invalid: .*wrong type"),
    (lambda t, d: dict(d, state_dict={k: "x" for k in d["state_dict"]}), "ConfigMismatchError",
     "has shape str in the checkpoint"),
    (lambda t, d: dict(d, format_version=7), "CheckpointFormatError", "format_version 7"),
])
def test_checkpoint_of_an_unexpected_type(checkpoint, tmp_path, content, error, match):
    import torch

    from plop_export.pipeline import export_bundle
    from plop_runtime import errors

    data = torch.load(checkpoint, weights_only=True)
    odd = tmp_path / "odd.pt"
    torch.save(content(torch, data), odd)
    with pytest.raises(getattr(errors, error), match=match):
        export_bundle(odd, tmp_path / "bundle", progress=False)
    assert not (tmp_path / "bundle").exists()
