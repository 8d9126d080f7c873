"""Bundle loading: every refusal has its own error type and says which file and why.

This file also holds the bundle factory the other runtime tests load (``make_bundle``): a tiny
PLOP exported with ``torch.onnx.export(dynamo=False)`` under the spec's names and dynamic axes,
with plop.json written per the manifest schema and embedded in the ONNX metadata.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from plop_runtime import spec
from plop_runtime.bundle import load_bundle, manifest_without_hash, read_onnx_facts, sha256_hex
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import (BundleNotFoundError, IntegrityError, ManifestError, ModelFormatError,
                                 SchemaVersionError, UnsafePathError)

_CACHE: dict[tuple, Path] = {}


def _export_onnx(variant: str, seed: int, dest: Path) -> tuple[PLOPConfig, object]:
    import torch

    from plop_deploy.model import PLOP

    config = PLOPConfig.preset("tiny")
    torch.manual_seed(seed)
    model = PLOP(config).eval()
    outputs = spec.get_variant(variant).outputs
    inputs = spec.inputs_for(outputs)
    module = model
    if variant != "full":
        from plop_export.prune import prune

        module = prune(model, variant, measure=False).module
    feeds = model.example_inputs(batch=1, neighbours=3, seed=seed)
    axes = {}
    for t in spec.INPUTS + spec.OUTPUTS:
        if t.name in inputs or t.name in outputs:
            axes[t.name] = {i: d for i, d in enumerate(t.shape) if d in spec.DYNAMIC_AXES}

    class _Wrap(torch.nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, *args):
            out = self.inner(*args)
            return tuple(out[n] for n in outputs) if isinstance(out, dict) else tuple(out)

    with torch.no_grad():
        torch.onnx.export(_Wrap(module), tuple(feeds[n] for n in inputs), str(dest), input_names=list(inputs),
                          output_names=list(outputs), dynamic_axes=axes, opset_version=17, dynamo=False)
    return config, model


def write_manifest(folder: Path, config: PLOPConfig, variant: str, external: bool = False) -> dict:
    """Write plop.json for folder/model.onnx and embed it (minus the hash) in the ONNX metadata."""
    import onnx

    outputs = list(spec.get_variant(variant).outputs)
    inputs = list(spec.inputs_for(outputs))
    model_path = folder / "model.onnx"
    proto = onnx.load(str(model_path))
    files = {"model": {"path": "model.onnx"}}
    if external:
        onnx.save_model(proto, str(model_path), save_as_external_data=True, all_tensors_to_one_file=True,
                        location="model.onnx.data", size_threshold=0)
        proto = onnx.load(str(model_path), load_external_data=False)
        data = (folder / "model.onnx.data").read_bytes()
        files["weights"] = {"path": "model.onnx.data", "sha256": sha256_hex(data), "bytes": len(data)}
    manifest = {
        "format": spec.MANIFEST_FORMAT, "schema_version": spec.MANIFEST_SCHEMA, "variant": variant,
        "outputs_kept": outputs, "precision": "fp32", "quantization": None, "config": config.to_dict(),
        "inputs": spec.io_description(inputs, config, outputs=False),
        "outputs": spec.io_description(outputs, config, outputs=True),
        "files": files, "source_checkpoint": {"sha256": None}, "reports": {}, "tools": {"test": "1"},
        "opset": 17, "created": "2026-01-01T00:00:00Z",
    }
    embedded = manifest_without_hash(json.loads(json.dumps(manifest)))
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = spec.ONNX_METADATA_KEY, json.dumps(embedded)
    onnx.save_model(proto, str(model_path))
    data = model_path.read_bytes()
    manifest["files"]["model"].update(sha256=sha256_hex(data), bytes=len(data))
    (folder / "plop.json").write_text(json.dumps(manifest, indent=2))
    return manifest


def _export_with_plop_export(variant: str, seed: int, precision: str, dest: Path):
    """The export helper's pipeline (prune, export, parity, manifest, embed), when it is importable."""
    import torch

    from plop_deploy.model import PLOP
    from plop_export.pipeline import export_bundle

    torch.manual_seed(seed)
    model = PLOP(PLOPConfig.preset("tiny")).eval()
    extra = {"precision": "int8", "recipe": "dynamic"} if precision == "int8" else {}
    export_bundle(model, dest, variant=variant, progress=False, **extra)
    return model


def _has_plop_export() -> bool:
    try:
        import plop_export.pipeline  # noqa: F401
    except ImportError:
        return False
    return True


def make_bundle(root: Path, variant: str = "full", seed: int = 0, external: bool = False,
                with_model: bool = False, precision: str = "fp32", exporter: str = "hand"):
    """A tiny bundle folder under ``root`` (copied from a per-process cache); optionally the torch model.

    exporter "hand": the quick hand-written export above (about 1 s); "plop_export": the export
    helper's full pipeline (prune, export, parity check, manifest), several times slower, used by
    the tests that prove the two sides agree and for INT8 bundles.
    """
    import tempfile

    if precision != "fp32":
        exporter = "plop_export"
    key = (variant, seed, external, precision, exporter)
    if key not in _CACHE or with_model:
        src = Path(tempfile.mkdtemp(prefix=f"plop-bundle-{variant}-"))
        if exporter == "plop_export":
            if external:
                raise ValueError("plop_export writes external data only above 2 GB; use exporter='hand'")
            model = _export_with_plop_export(variant, seed, precision, src / "b")
            src = src / "b"
        else:
            config, model = _export_onnx(variant, seed, src / "model.onnx")
            write_manifest(src, config, variant, external)
        _CACHE[key] = src
    dest = root / f"bundle-{variant}-{seed}-{precision}-{exporter}{'-ext' if external else ''}"
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(_CACHE[key], dest)
    if with_model:
        return dest, model
    return dest


def _manifest(folder: Path) -> dict:
    return json.loads((folder / "plop.json").read_text())


def _save(folder: Path, manifest: dict) -> None:
    (folder / "plop.json").write_text(json.dumps(manifest))


def _save_rehashed(folder: Path, manifest: dict) -> None:
    """Save ``manifest`` with the hash and size of the model.onnx now on disk (a consistent forgery)."""
    data = (folder / "model.onnx").read_bytes()
    manifest["files"]["model"].update(sha256=sha256_hex(data), bytes=len(data))
    _save(folder, manifest)


# --- tests ---------------------------------------------------------------------------------------

def test_loads_and_describes(tmp_path):
    folder = make_bundle(tmp_path)
    b = load_bundle(folder)
    assert b.variant == "full" and b.precision == "fp32"
    assert b.config == PLOPConfig.preset("tiny")
    assert b.input_names == spec.INPUT_NAMES and b.output_names == spec.OUTPUT_NAMES
    assert b.sha256 == sha256_hex((folder / "model.onnx").read_bytes())
    assert b.model_bytes == (folder / "model.onnx").read_bytes()
    assert dict(zip(b.input_names, (s.shape for s in b.inputs)))["nbr_past"] == ("batch", "neighbours", 10, 2)
    assert load_bundle(folder / "plop.json").sha256 == b.sha256


def test_hash_mismatch(tmp_path):
    folder = make_bundle(tmp_path)
    data = bytearray((folder / "model.onnx").read_bytes())
    data[-5] ^= 0xFF
    (folder / "model.onnx").write_bytes(bytes(data))
    expected = _manifest(folder)["files"]["model"]["sha256"]
    with pytest.raises(IntegrityError, match=rf"model.onnx: sha256 mismatch: manifest says {expected}, "
                                             rf"file has {sha256_hex(bytes(data))}"):
        load_bundle(folder)


def test_newer_schema(tmp_path):
    folder = make_bundle(tmp_path)
    m = _manifest(folder)
    m["schema_version"] = spec.MANIFEST_SCHEMA + 1
    _save(folder, m)
    with pytest.raises(SchemaVersionError, match=r"newer than the 1 .*upgrade plop-runtime"):
        load_bundle(folder)


def test_bad_json_missing_field_and_format(tmp_path):
    folder = make_bundle(tmp_path)
    (folder / "plop.json").write_text("{not json")
    with pytest.raises(ManifestError, match="not valid JSON"):
        load_bundle(folder)
    m = make_bundle(tmp_path)
    man = _manifest(m)
    del man["precision"]
    _save(m, man)
    with pytest.raises(ManifestError, match=r"missing fields \['precision'\]"):
        load_bundle(m)
    man["precision"], man["format"] = "fp32", "something-else"
    _save(m, man)
    with pytest.raises(ManifestError, match="format is 'something-else'"):
        load_bundle(m)


@pytest.mark.parametrize("ref, pattern", [
    ("../model.onnx", r"contains '\.\.'"),
    ("sub/../../model.onnx", r"contains '\.\.'"),
    ("/etc/passwd", "is an absolute path"),
    ("C:\\model.onnx", "is an absolute path"),
])
def test_path_outside(tmp_path, ref, pattern):
    folder = make_bundle(tmp_path)
    m = _manifest(folder)
    m["files"]["model"]["path"] = ref
    _save(folder, m)
    with pytest.raises(UnsafePathError, match=pattern):
        load_bundle(folder)


def test_symlink_out(tmp_path):
    folder = make_bundle(tmp_path)
    outside = tmp_path / "elsewhere.onnx"
    shutil.move(folder / "model.onnx", outside)
    os.symlink(outside, folder / "model.onnx")
    with pytest.raises(UnsafePathError, match="outside the bundle folder .*symlink"):
        load_bundle(folder)
    # A symlink that stays inside the folder is fine.
    os.unlink(folder / "model.onnx")
    shutil.move(outside, folder / "real.onnx")
    os.symlink("real.onnx", folder / "model.onnx")
    assert load_bundle(folder).variant == "full"


def test_missing_file_and_folder(tmp_path):
    folder = make_bundle(tmp_path)
    (folder / "model.onnx").unlink()
    with pytest.raises(BundleNotFoundError, match=r"'model.onnx' is missing from the bundle"):
        load_bundle(folder)
    with pytest.raises(BundleNotFoundError, match="does not exist"):
        load_bundle(tmp_path / "nowhere")
    (folder / "plop.json").unlink()
    with pytest.raises(BundleNotFoundError, match="plop.json is missing"):
        load_bundle(folder)


def test_manifest_from_another_model(tmp_path):
    a = make_bundle(tmp_path, seed=0)
    m = _manifest(a)
    # Another bundle's plop.json beside this model.onnx: hash recomputed so only the embedded check can catch it.
    m["reports"] = {"parity": {"max_abs": 1e-6}}
    _save(a, m)
    with pytest.raises(ManifestError, match=r"manifest from another model.*fields \['reports'\]"):
        load_bundle(a)


def test_onnx_without_embedded_manifest(tmp_path):
    import onnx

    folder = make_bundle(tmp_path)
    proto = onnx.load(str(folder / "model.onnx"))
    del proto.metadata_props[:]
    onnx.save_model(proto, str(folder / "model.onnx"))
    m = _manifest(folder)
    _save_rehashed(folder, m)
    with pytest.raises(ManifestError, match="carries no embedded manifest"):
        load_bundle(folder)


def test_garbage_model_is_model_format_error(tmp_path):
    folder = make_bundle(tmp_path)
    for garbage in (b"", b"\xff" * 64, (folder / "model.onnx").read_bytes()[:1000]):
        with pytest.raises(ModelFormatError):
            read_onnx_facts(garbage)


def test_external_data_verified(tmp_path):
    folder = make_bundle(tmp_path, external=True)
    b = load_bundle(folder)
    assert list(b.external_data) == ["model.onnx.data"]
    assert b.external_data["model.onnx.data"] == (folder / "model.onnx.data").read_bytes()
    assert len(read_onnx_facts(b.model_bytes).external_locations) > 10
    # Tampered external data is caught by its own hash.
    data = bytearray((folder / "model.onnx.data").read_bytes())
    data[10] ^= 0x01
    (folder / "model.onnx.data").write_bytes(bytes(data))
    with pytest.raises(IntegrityError, match="model.onnx.data: sha256 mismatch"):
        load_bundle(folder)


def _rewrite_locations(folder: Path, location: str, register: bool) -> None:
    import onnx

    proto = onnx.load(str(folder / "model.onnx"), load_external_data=False)
    for init in proto.graph.initializer:
        for e in init.external_data:
            if e.key == "location":
                e.value = location
    m = _manifest(folder)
    if register:
        m["files"]["weights"]["path"] = location
    embedded = manifest_without_hash(m)
    proto.metadata_props[0].value = json.dumps(embedded)
    onnx.save_model(proto, str(folder / "model.onnx"))
    _save_rehashed(folder, m)


@pytest.mark.parametrize("location, pattern", [("../model.onnx.data", r"contains '\.\.'"),
                                               ("/tmp/model.onnx.data", "is an absolute path")])
def test_external_data_outside(tmp_path, location, pattern):
    folder = make_bundle(tmp_path, external=True)
    _rewrite_locations(folder, location, register=False)
    with pytest.raises(UnsafePathError, match=rf"initializer .* external data: .*{pattern}"):
        load_bundle(folder)


def test_external_data_unlisted(tmp_path):
    folder = make_bundle(tmp_path, external=True)
    shutil.copy(folder / "model.onnx.data", folder / "other.data")
    _rewrite_locations(folder, "other.data", register=False)
    with pytest.raises(ManifestError, match="'other.data', which plop.json does not list"):
        load_bundle(folder)


def test_inconsistent_io_shapes(tmp_path):
    folder = make_bundle(tmp_path)
    m = _manifest(folder)
    m["inputs"][0]["shape"] = ["batch", 3, 10, 10]
    embedded = manifest_without_hash(m)
    import onnx

    proto = onnx.load(str(folder / "model.onnx"))
    proto.metadata_props[0].value = json.dumps(embedded)
    onnx.save_model(proto, str(folder / "model.onnx"))
    _save_rehashed(folder, m)
    with pytest.raises(ManifestError, match=r"image is float32 \['batch', 3, 10, 10\].*implies float32 \['batch', 3, 64, 112\]"):
        load_bundle(folder)


@pytest.mark.skipif(not _has_plop_export(), reason="plop_export's pipeline is not importable")
def test_bundle_from_plop_export_loads(tmp_path):
    folder = make_bundle(tmp_path, exporter="plop_export")
    b = load_bundle(folder)
    assert b.variant == "full" and b.precision == "fp32" and b.config == PLOPConfig.preset("tiny")
    assert b.input_names == spec.INPUT_NAMES and b.output_names == spec.OUTPUT_NAMES
    # Its plop.json beside another export's model.onnx is caught.
    other = make_bundle(tmp_path)
    shutil.copy(other / "model.onnx", folder / "model.onnx")
    m = _manifest(folder)
    _save_rehashed(folder, m)
    with pytest.raises(ManifestError, match="manifest from another model"):
        load_bundle(folder)


def test_factory_bundle_matches_embedded_layout(tmp_path):
    folder = make_bundle(tmp_path)
    facts = read_onnx_facts((folder / "model.onnx").read_bytes())
    embedded = json.loads(facts.metadata[spec.ONNX_METADATA_KEY])
    assert "sha256" not in embedded["files"]["model"]
    assert np.isclose(embedded["config"]["dt"], 0.1)
