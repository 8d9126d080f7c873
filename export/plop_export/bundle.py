"""Stage 5: write the deployment bundle (model.onnx + plop.json), atomically.

The bundle is assembled in a temporary folder next to the target and moved into place with
``os.replace``; an existing bundle is swapped with it in one atomic step (Linux renameat2
RENAME_EXCHANGE) or, where the OS cannot, first moved aside and removed only after the new one is
in place (restored if the move fails), so an interrupted export never leaves a half-written bundle
where a good one was.

The manifest is embedded in the ONNX ``metadata_props`` under ``ONNX_METADATA_KEY`` before the
file is hashed. The embedded copy is plop.json without ``files.model.sha256`` and
``files.model.bytes`` (a file cannot contain its own hash, nor know its final size while its
metadata is being written); ``plop_runtime.bundle.load_bundle`` compares the two the same way.

Signing (``plop-export --sign KEY``, :func:`write_bundle` ``sign_key``): an Ed25519 signature of
the final plop.json bytes is written as ``plop.sig`` inside the temporary folder, so the bundle
appears signed in the same atomic step that makes it appear at all (see
:mod:`plop_runtime.signing`; the vehicle checks it with ``load_bundle(..., trusted_keys=...)``).
"""

from __future__ import annotations

import copy
import ctypes
import datetime
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import onnx

from plop_runtime import signing, spec
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import BundleFileError, ExportError
from plop_runtime.files import fsync_dir as _fsync_dir
from plop_runtime.files import open_regular
from plop_runtime.release import RELEASE_KEY

from .onnx_export import save_model

MODEL_NAME = "model.onnx"
MANIFEST_NAME = "plop.json"


def sha256_file(path: str | Path) -> str:
    """sha256 of a regular file (opened without blocking: plop_runtime.files), read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open_regular(path, "file to hash", BundleFileError, ExportError) as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def tool_versions() -> dict[str, str | None]:
    """Versions of the tools that made the bundle (None where one is not installed)."""
    from importlib import metadata

    versions: dict[str, str | None] = {}
    for name, dist in (("torch", "torch"), ("onnx", "onnx"), ("onnxruntime", "onnxruntime"),
                       ("polygraphy", "polygraphy"), ("plop_deploy", "plop-deploy"), ("plop_runtime", "plop-runtime")):
        try:
            versions[name] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def build_manifest(*, config: PLOPConfig, variant: str, outputs: tuple[str, ...], inputs: tuple[str, ...],
                   precision: str, quantization: dict | None, source_checkpoint: dict, reports: dict,
                   opset: int, exporter: str, export_config: dict | None = None) -> dict[str, Any]:
    """The plop.json content, without ``files`` (filled in by :func:`write_bundle`).

    export_config: the export's settings (``plop_export.pipeline.ExportConfig.to_dict``), saved so
    that ``plop-verify`` re-runs the checks as the export ran them and ``ExportConfig.from_dict``
    rebuilds the config."""
    if precision not in ("fp32", "int8"):
        raise ExportError(f"precision must be 'fp32' or 'int8', got {precision!r}")
    manifest = {
        "format": spec.MANIFEST_FORMAT,
        "schema_version": spec.MANIFEST_SCHEMA,
        "variant": variant,
        "outputs_kept": list(outputs),
        "precision": precision,
        "quantization": quantization,
        "config": config.to_dict(),
        "inputs": spec.io_description(inputs, config, outputs=False),
        "outputs": spec.io_description(outputs, config, outputs=True),
        "source_checkpoint": source_checkpoint,
        "reports": reports,
        "tools": tool_versions(),
        "opset": opset,
        "exporter": exporter,
        "export_config": export_config,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    return json_clean(manifest)


def json_clean(value: Any) -> Any:
    """JSON round-trip form: tuples become lists, non-finite floats None (NaN != NaN breaks comparisons)."""
    if isinstance(value, dict):
        return {str(k): json_clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_clean(v) for v in value]
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):  # numpy scalars
        return json_clean(value.item())
    return value


def embedded_manifest(manifest: dict[str, Any]) -> dict[str, Any]:
    """The manifest as embedded in the ONNX: without files.model.sha256 / bytes, nor the release (set at signing)."""
    out = copy.deepcopy(manifest)
    out.pop(RELEASE_KEY, None)
    model = out.get("files", {}).get("model")
    if isinstance(model, dict):
        model.pop("sha256", None)
        model.pop("bytes", None)
    return out


def write_bundle(out: str | Path, onnx_path: str | Path, manifest: dict[str, Any], *,
                 sign_key: Any = None, external_data: bool | None = None,
                 extra_files: dict[str, str | Path] | None = None, release: Any = None) -> Path:
    """Write ``out``/model.onnx (with the manifest embedded) and ``out``/plop.json, atomically.

    ``manifest`` comes from :func:`build_manifest`; its ``files`` entry is filled in here.
    sign_key: an Ed25519 private key (PEM path or key object) to sign plop.json with (plop.sig).
    external_data: None stores the tensors beside the graph only above protobuf's 2 GiB limit;
    True forces it (``model.onnx.data``), False forbids it. extra_files: more files to ship, keyed
    by their ``files`` entry (a TensorRT plan: ``{"tensorrt_plan": path}``), copied in under their
    own name and hashed like model.onnx. release: a :class:`plop_runtime.release.Release` (version,
    expiry) written into plop.json's ``release`` (signed bundles only: unsigned, it would prove
    nothing). Returns the bundle folder.
    """
    if release is not None and sign_key is None:
        raise ExportError("a release version / expiry was given without a signing key; they only mean something "
                          "inside a signed plop.json (add --sign KEY)")
    if sign_key is not None:
        sign_key = signing.load_private_key(sign_key)  # a bad key fails before anything is written
    out = Path(out).absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out} exists and is not a folder; choose another --out")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        manifest = copy.deepcopy(manifest)
        model = onnx.load(str(onnx_path))
        external = model.ByteSize() > 2 * 1024**3 if external_data is None else bool(external_data)
        if external_data is False and model.ByteSize() > 2 * 1024**3:
            raise ExportError(f"{onnx_path} is over protobuf's 2 GiB limit; it needs external data (external_data=None)")
        manifest["files"] = {"model": {"path": MODEL_NAME}}
        if external:
            manifest["files"]["model_data"] = {"path": MODEL_NAME + ".data"}
        for key, source in (extra_files or {}).items():
            source = Path(source)
            if key in manifest["files"] or source.name in (MODEL_NAME, MANIFEST_NAME):
                raise ExportError(f"extra bundle file {key} ({source.name}) collides with the bundle's own files")
            shutil.copyfile(source, tmp / source.name)
            manifest["files"][key] = {"path": source.name}
        _embed(model, embedded_manifest(manifest))
        if external:
            # Tensors under 1 KiB stay inline (onnx's default): engines need shape constants in the graph.
            onnx.save_model(model, str(tmp / MODEL_NAME), save_as_external_data=True, all_tensors_to_one_file=True,
                            location=MODEL_NAME + ".data", size_threshold=1024)
        else:
            save_model(model, tmp / MODEL_NAME)
        for key, entry in manifest["files"].items():
            path = tmp / entry["path"]
            if not path.is_file():
                raise ExportError(f"bundle file {entry['path']} was not written")
            entry.update(sha256=sha256_file(path), bytes=path.stat().st_size)
        if release is not None:
            manifest[RELEASE_KEY] = release.to_manifest()
        text = json.dumps(manifest, indent=2, sort_keys=False, allow_nan=False) + "\n"
        _write_text(tmp / MANIFEST_NAME, text)
        if sign_key is not None:
            signing.sign_bundle(tmp, sign_key)
        _fsync_dir(tmp)
        _swap_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _embed(model: onnx.ModelProto, manifest: dict[str, Any]) -> None:
    for i in reversed(range(len(model.metadata_props))):
        if model.metadata_props[i].key == spec.ONNX_METADATA_KEY:
            del model.metadata_props[i]
    entry = model.metadata_props.add()
    entry.key = spec.ONNX_METADATA_KEY
    entry.value = json.dumps(manifest, sort_keys=True, allow_nan=False)


def _write_text(path: Path, text: str) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def _exchange(a: Path, b: Path) -> bool:
    """Swap two folders in one atomic step with Linux renameat2(RENAME_EXCHANGE); False where unsupported.

    With it, a crash at any instant leaves ``b`` holding either the old or the new bundle; the
    two-rename fallback below has a short window where ``b`` is missing (the old bundle then sits
    in a ``.<name>.old-*`` folder beside it).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):  # no glibc >= 2.28
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    return renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def _swap_into_place(tmp: Path, out: Path) -> None:
    """Move ``tmp`` to ``out``; an existing ``out`` is swapped atomically where the OS can, else moved
    aside first and removed last."""
    old = None
    if out.is_dir() and _exchange(tmp, out):
        _fsync_dir(out.parent)
        shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the previous bundle
        return
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        old.rmdir()
        os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        if old is not None:
            os.replace(old, out)
        raise
    _fsync_dir(out.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
