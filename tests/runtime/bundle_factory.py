"""The one bundle factory of the test suite: tiny PLOP bundles written by the exporter itself.

Every test that needs a bundle gets it from :func:`make_bundle`, which runs
``plop_export.pipeline.export_bundle`` (prune, ONNX export, parity check, manifest, embedding,
atomic write) on a seeded tiny model, once per process per kind, and copies the result. An
external-data bundle is the same export rewritten by the exporter's own ``write_bundle`` with
``external_data=True``. No test writes a manifest by hand; the forgeries below edit what the
exporter wrote, the way an attacker with write access to the folder would.

The module is imported as ``bundle_factory`` (tests/runtime/conftest.py and
tests/export/conftest.py put this folder on sys.path), so its cache is shared by all tests.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable

_CACHE: dict[tuple, tuple[Path, Any]] = {}


def _has_plop_export() -> bool:
    try:
        import plop_export.pipeline  # noqa: F401
    except ImportError:
        return False
    return True


def _export(variant: str, seed: int, precision: str, external: bool) -> tuple[Path, Any]:
    import torch

    from plop_deploy.model import PLOP
    from plop_export.bundle import write_bundle
    from plop_export.pipeline import export_bundle
    from plop_runtime.config import PLOPConfig

    torch.manual_seed(seed)
    model = PLOP(PLOPConfig.preset("tiny")).eval()
    src = Path(tempfile.mkdtemp(prefix=f"plop-bundle-{variant}-{seed}-"))
    extra = {"precision": "int8", "recipe": "dynamic"} if precision == "int8" else {}
    export_bundle(model, src / "b", variant=variant, progress=False, **extra)
    if not external:
        return src / "b", model
    manifest = json.loads((src / "b" / "plop.json").read_text())
    manifest.pop("files")
    write_bundle(src / "ext", src / "b" / "model.onnx", manifest, external_data=True,
                 extra_files={"reference": src / "b" / "reference.bin"})
    return src / "ext", model


def make_bundle(root: Path, variant: str = "full", seed: int = 0, external: bool = False, with_model: bool = False,
                precision: str = "fp32", exporter: str = "plop_export", sign_key: Any = None):
    """A tiny exporter-written bundle folder under ``root`` (a fresh copy); optionally the torch model.

    external: tensors in ``model.onnx.data`` (files key ``model_data``). sign_key: a private key
    to sign the copy with (plop.sig). ``exporter`` is accepted for old callers; only the
    exporter writes bundles.
    """
    if exporter != "plop_export":
        raise ValueError(f"bundles are written by plop_export only, got exporter={exporter!r}")
    key = (variant, seed, external, precision)
    if key not in _CACHE:
        _CACHE[key] = _export(variant, seed, precision, external)
    src, model = _CACHE[key]
    dest = Path(root) / f"bundle-{variant}-{seed}-{precision}{'-ext' if external else ''}"
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(src, dest)
    if sign_key is not None:
        from plop_runtime.signing import sign_bundle

        sign_bundle(dest, sign_key)
    return (dest, model) if with_model else dest


# --- forgeries: edits an attacker with write access to the bundle folder could make ---------------

def manifest(folder: Path) -> dict:
    return json.loads((Path(folder) / "plop.json").read_text())


def save(folder: Path, m: dict) -> None:
    (Path(folder) / "plop.json").write_text(json.dumps(m))


def rehash(folder: Path, key: str = "model") -> None:
    """Make plop.json's sha256 and size of ``files[key]`` match the file again (a consistent forgery)."""
    from plop_runtime.bundle import sha256_hex

    m = manifest(folder)
    data = (Path(folder) / m["files"][key]["path"]).read_bytes()
    m["files"][key].update(sha256=sha256_hex(data), bytes=len(data))
    save(folder, m)


def reembed(folder: Path, m: dict, proto: Any = None) -> None:
    """Write ``m`` as plop.json and inside model.onnx (``proto`` when given), then re-hash: a complete,
    self-consistent forgery that only a signature can catch."""
    import onnx

    from plop_runtime.bundle import manifest_without_hash

    folder = Path(folder)
    if proto is None:
        proto = onnx.load(str(folder / "model.onnx"), load_external_data=False)
    for i in reversed(range(len(proto.metadata_props))):
        if proto.metadata_props[i].key == "plop.json":
            del proto.metadata_props[i]
    entry = proto.metadata_props.add()
    entry.key, entry.value = "plop.json", json.dumps(manifest_without_hash(m))
    onnx.save_model(proto, str(folder / "model.onnx"))
    save(folder, m)
    rehash(folder)


def drop_self_check(folder: Path) -> None:
    """Remove the self-check references (as in a bundle exported before they existed), re-embedded: what is left
    to catch a graph that goes wrong only on some inputs is the per-tick output check."""
    folder = Path(folder)
    m = manifest(folder)
    m.pop("self_check", None)
    entry = m["files"].pop("reference", None)
    if entry is not None:
        (folder / entry["path"]).unlink()
    reembed(folder, m)


def rewrite_graph(folder: Path, edit: Callable[[Any], None]) -> None:
    """Apply ``edit(model_proto)`` to model.onnx, keep plop.json, re-embed and re-hash (a consistent forgery)."""
    import onnx

    proto = onnx.load(str(Path(folder) / "model.onnx"))
    edit(proto)
    reembed(folder, manifest(folder), proto)


def append_to_output(proto: Any, output: str, op: str, constant: Any = None, **attrs: Any) -> None:
    """Route graph output ``output`` through one more node ``op`` (with an optional constant second input)."""
    import numpy as np
    import onnx
    from onnx import helper, numpy_helper

    inner = output + "_inner"
    for node in proto.graph.node:
        node.output[:] = [inner if o == output else o for o in node.output]
        node.input[:] = [inner if i == output else i for i in node.input]
    inputs = [inner]
    if constant is not None:
        proto.graph.initializer.append(numpy_helper.from_array(np.asarray(constant), output + "_const"))
        inputs.append(output + "_const")
    proto.graph.node.append(helper.make_node(op, inputs, [output], **attrs))
    onnx.checker.check_model(proto)
