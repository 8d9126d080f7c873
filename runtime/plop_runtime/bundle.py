"""Loading a deployment bundle: plop.json + model.onnx, verified before anything runs.

A bundle is a folder::

    bundle/
      model.onnx       the graph (external tensor data beside it only if the exporter needed it)
      plop.json        the manifest (see plop_export.bundle for the writer)

:func:`load_bundle` reads the manifest, refuses a newer schema, checks that every file reference
stays inside the folder (no absolute path, no '..', no symlink resolving outside), reads each file
ONCE, checks its size and sha256, and keeps the verified bytes: engines build their sessions from
those bytes, never by re-opening the path (a file swapped after the check is never run).

The ONNX file is read with a small protobuf wire-format reader below instead of the ``onnx``
package (not a runtime dependency). It reads only what the checks need: the embedded manifest in
``metadata_props`` (it must equal plop.json minus the files' sha256 and sizes, which the exporter
can only know after embedding; else the model belongs to another bundle) and the ``external_data`` locations of initializers, which pass the same path
checks as the manifest's files and must be listed in the manifest's ``files`` (so they are hashed
too). Anything the reader cannot walk is a :class:`ModelFormatError` before an engine sees it.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

from .config import PLOPConfig
from .errors import (BundleNotFoundError, ConfigError, IntegrityError, ManifestError, ModelFormatError,
                     SchemaVersionError, UnsafePathError)
from .spec import (INPUT_NAMES, MANIFEST_FORMAT, MANIFEST_SCHEMA, ONNX_METADATA_KEY, OUTPUT_NAMES, VARIANTS,
                   input_spec, output_spec, resolve_shape)

MANIFEST_NAME = "plop.json"
REQUIRED_FIELDS = ("format", "schema_version", "variant", "outputs_kept", "precision", "config", "inputs",
                   "outputs", "files")
PRECISIONS = ("fp32", "int8")


@dataclass(frozen=True)
class IOSpec:
    """One declared graph input or output, as the manifest states it.

    shape: ints for fixed sizes, axis names ("batch", "neighbours") for dynamic ones.
    atol / rtol: FP32 parity tolerances (outputs only).
    """

    name: str
    dtype: str
    shape: tuple[int | str, ...]
    doc: str = ""
    atol: float = 0.0
    rtol: float = 0.0

    @property
    def rank(self) -> int:
        return len(self.shape)


@dataclass(frozen=True)
class Bundle:
    """A verified bundle. ``model_bytes`` is the exact content whose sha256 was checked.

    external_data: the verified bytes of each external tensor file, keyed by the location string
    the graph uses (empty for a single-file model).
    """

    path: Path
    manifest: dict[str, Any]
    config: PLOPConfig
    model_bytes: bytes
    sha256: str
    variant: str
    precision: str
    inputs: tuple[IOSpec, ...]
    outputs: tuple[IOSpec, ...]
    external_data: dict[str, bytes] = field(default_factory=dict)

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.inputs)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.outputs)

    @property
    def has_neighbours(self) -> bool:
        return "nbr_past" in self.input_names

    def output(self, name: str) -> IOSpec | None:
        for s in self.outputs:
            if s.name == name:
                return s
        return None

    def describe(self) -> dict[str, Any]:
        """Short identity for logs and prediction files."""
        return {"sha256": self.sha256, "variant": self.variant, "precision": self.precision,
                "config": self.config.name, "path": str(self.path)}


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# --- path safety -------------------------------------------------------------------------------

def safe_join(root: Path, reference: object, what: str) -> Path:
    """``root / reference`` after checking the reference stays inside ``root``.

    Refuses non-strings, empty names, absolute paths (POSIX or Windows, drive letters included),
    any '..' component, and paths whose resolved target (symlinks followed) leaves ``root``.
    """
    if not isinstance(reference, str) or not reference.strip():
        raise UnsafePathError(f"{what}: file reference must be a non-empty relative path, got {reference!r}")
    posix, win = PurePosixPath(reference), PureWindowsPath(reference)
    if posix.is_absolute() or win.is_absolute() or win.drive or reference.startswith(("/", "\\")):
        raise UnsafePathError(f"{what}: {reference!r} is an absolute path; bundle files must be relative to "
                              f"the bundle folder {root}")
    if ".." in posix.parts or ".." in win.parts:
        raise UnsafePathError(f"{what}: {reference!r} contains '..'; bundle files must stay inside {root}")
    if "\x00" in reference:
        raise UnsafePathError(f"{what}: {reference!r} contains a NUL byte")
    target = root / reference
    real_root = root.resolve()
    real = target.resolve()
    if real != real_root and real_root not in real.parents:
        raise UnsafePathError(f"{what}: {reference!r} resolves to {real}, outside the bundle folder {real_root} "
                              f"(a symlink out of the bundle); copy the file into the bundle instead")
    return target


def _read_verified(root: Path, entry: dict[str, Any], key: str) -> bytes:
    """Read one manifest ``files`` entry once and check its size and sha256."""
    what = f"plop.json files.{key}"
    if not isinstance(entry, dict) or "path" not in entry or "sha256" not in entry:
        raise ManifestError(f"{what} must be an object with 'path' and 'sha256', got {entry!r}")
    path = safe_join(root, entry["path"], what)
    if not path.is_file():
        raise BundleNotFoundError(f"{what}: {entry['path']!r} is missing from the bundle {root}; the bundle is "
                                  f"incomplete, copy it again or re-export it")
    data = path.read_bytes()
    expected = str(entry["sha256"]).lower()
    found = sha256_hex(data)
    if found != expected:
        raise IntegrityError(f"{entry['path']}: sha256 mismatch: manifest says {expected}, file has {found}; "
                             f"the file was modified or corrupted, re-export or re-copy the bundle")
    if "bytes" in entry and int(entry["bytes"]) != len(data):
        raise IntegrityError(f"{entry['path']}: size mismatch: manifest says {entry['bytes']} bytes, file has "
                             f"{len(data)}")
    return data


# --- minimal ONNX protobuf reader ----------------------------------------------------------------
# Field numbers from onnx.proto3: ModelProto.graph = 7, ModelProto.metadata_props = 14;
# GraphProto.initializer = 5; TensorProto.name = 8, external_data = 13, data_location = 14 (EXTERNAL = 1);
# StringStringEntryProto.key = 1, value = 2.

def _varint(buf: memoryview, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= end or shift > 63:
            raise ModelFormatError("model.onnx: truncated or malformed protobuf varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7


def _fields(buf: memoryview, start: int, end: int):
    """Yield (field number, wire type, value) where value is an int or a (start, end) slice."""
    pos = start
    while pos < end:
        key, pos = _varint(buf, pos, end)
        num, wire = key >> 3, key & 7
        if num == 0:
            raise ModelFormatError("model.onnx: not an ONNX protobuf (field number 0)")
        if wire == 0:
            val, pos = _varint(buf, pos, end)
            yield num, wire, val
        elif wire == 1:
            pos += 8
            yield num, wire, None
        elif wire == 2:
            n, pos = _varint(buf, pos, end)
            if pos + n > end:
                raise ModelFormatError("model.onnx: truncated (a length-delimited field runs past the end)")
            yield num, wire, (pos, pos + n)
            pos += n
        elif wire == 5:
            pos += 4
            yield num, wire, None
        else:
            raise ModelFormatError(f"model.onnx: not an ONNX protobuf (wire type {wire})")
    if pos != end:
        raise ModelFormatError("model.onnx: truncated protobuf")


def _text(buf: memoryview, span: tuple[int, int]) -> str:
    try:
        return bytes(buf[span[0]:span[1]]).decode("utf-8")
    except UnicodeDecodeError:
        raise ModelFormatError("model.onnx: a string field is not UTF-8") from None


def _entry(buf: memoryview, span: tuple[int, int]) -> tuple[str, str]:
    key = value = ""
    for num, wire, val in _fields(buf, *span):
        if wire == 2 and num == 1:
            key = _text(buf, val)
        elif wire == 2 and num == 2:
            value = _text(buf, val)
    return key, value


@dataclass(frozen=True)
class OnnxFacts:
    """What the bundle checks need from model.onnx."""

    metadata: dict[str, str]
    external_locations: tuple[tuple[str, str], ...]  # (initializer name, location)
    has_graph: bool


def read_onnx_facts(data: bytes) -> OnnxFacts:
    """Walk the ModelProto wire format for metadata_props and external-data locations."""
    buf = memoryview(data)
    metadata: dict[str, str] = {}
    external: list[tuple[str, str]] = []
    has_graph = False
    if not data:
        raise ModelFormatError("model.onnx is empty")
    for num, wire, val in _fields(buf, 0, len(buf)):
        if num == 14 and wire == 2:
            k, v = _entry(buf, val)
            metadata[k] = v
        elif num == 7 and wire == 2:
            has_graph = True
            for gnum, gwire, gval in _fields(buf, *val):
                if gnum != 5 or gwire != 2:
                    continue
                name, location, external_flag = "", None, False
                for tnum, twire, tval in _fields(buf, *gval):
                    if tnum == 8 and twire == 2:
                        name = _text(buf, tval)
                    elif tnum == 13 and twire == 2:
                        k, v = _entry(buf, tval)
                        if k == "location":
                            location = v
                    elif tnum == 14 and twire == 0:
                        external_flag = tval == 1
                if external_flag:
                    if location is None:
                        raise ModelFormatError(f"model.onnx: initializer {name!r} is external but names no location")
                    external.append((name, location))
    if not has_graph:
        raise ModelFormatError("model.onnx holds no graph: not an ONNX model, or truncated")
    return OnnxFacts(metadata, tuple(external), has_graph)


# --- manifest -----------------------------------------------------------------------------------

def manifest_without_hash(manifest: dict[str, Any]) -> dict[str, Any]:
    """The manifest as compared with the ONNX metadata: plop.json minus ``files.model.sha256``.

    ``files.model.bytes`` is dropped too: like the hash, the file's own size cannot be known while
    its metadata is written, so an embedded copy may or may not carry it; neither side's value is
    compared (the size is checked against the real file by :func:`load_bundle` anyway).
    """
    out = copy.deepcopy(manifest)
    model = out.get("files", {}).get("model") if isinstance(out.get("files"), dict) else None
    if isinstance(model, dict):
        model.pop("sha256", None)
        model.pop("bytes", None)
    return out


def _comparable(manifest: dict[str, Any]) -> dict[str, Any]:
    """Manifest minus every file's sha256 and size: the exporter embeds the manifest before it hashes
    any file, so only the identity of the files (their paths) is compared; their content is checked
    against the hashes in plop.json."""
    out = manifest_without_hash(manifest)
    files = out.get("files")
    if isinstance(files, dict):
        for entry in files.values():
            if isinstance(entry, dict):
                entry.pop("sha256", None)
                entry.pop("bytes", None)
    return out


def _io_specs(manifest: dict[str, Any], config: PLOPConfig, key: str) -> tuple[IOSpec, ...]:
    entries = manifest[key]
    known = OUTPUT_NAMES if key == "outputs" else INPUT_NAMES
    if not isinstance(entries, list) or not entries:
        raise ManifestError(f"plop.json {key!r} must be a non-empty list of tensors, got {entries!r}")
    specs = []
    for entry in entries:
        if not isinstance(entry, dict) or not {"name", "dtype", "shape"} <= set(entry):
            raise ManifestError(f"plop.json {key}: each entry needs name, dtype and shape, got {entry!r}")
        name = entry["name"]
        if name not in known:
            raise ManifestError(f"plop.json {key}: unknown tensor {name!r}; this plop-runtime knows {list(known)}; "
                                f"upgrade plop-runtime")
        declared = output_spec(name) if key == "outputs" else input_spec(name)
        expected = list(resolve_shape(declared, config))
        if list(entry["shape"]) != expected or entry["dtype"] != declared.dtype:
            raise ManifestError(f"plop.json {key}: {name} is {entry['dtype']} {entry['shape']}, but its config "
                                f"{config.name!r} implies {declared.dtype} {expected}; the manifest is inconsistent")
        specs.append(IOSpec(name, entry["dtype"], tuple(entry["shape"]), entry.get("doc", ""),
                            float(entry.get("atol", 0.0)), float(entry.get("rtol", 0.0))))
    return tuple(specs)


def parse_manifest(text: str, where: str = MANIFEST_NAME) -> dict[str, Any]:
    """Parse and check the top-level fields of plop.json (format, schema version, required keys)."""
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{where}: not valid JSON ({exc}); the bundle is damaged, re-export it") from None
    if not isinstance(manifest, dict):
        raise ManifestError(f"{where}: expected a JSON object, found {type(manifest).__name__}")
    if manifest.get("format") != MANIFEST_FORMAT:
        raise ManifestError(f"{where}: format is {manifest.get('format')!r}, expected {MANIFEST_FORMAT!r}; "
                            f"this is not a PLOP bundle manifest")
    version = manifest.get("schema_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ManifestError(f"{where}: schema_version must be an integer, got {version!r}")
    if version > MANIFEST_SCHEMA:
        raise SchemaVersionError(f"{where}: bundle schema_version {version} is newer than the {MANIFEST_SCHEMA} this "
                                 f"plop-runtime reads; upgrade plop-runtime (pip install -U plop-runtime)")
    missing = [k for k in REQUIRED_FIELDS if k not in manifest]
    if missing:
        raise ManifestError(f"{where}: missing fields {missing}; a bundle manifest needs {list(REQUIRED_FIELDS)}")
    return manifest


def load_bundle(path: str | Path) -> Bundle:
    """Load and verify a bundle folder (or the path of its plop.json).

    Raises BundleNotFoundError (folder, manifest or a file missing), ManifestError (bad JSON,
    missing field, inconsistent manifest, or a model.onnx carrying another model's manifest),
    SchemaVersionError (newer schema), UnsafePathError (a reference leaving the folder),
    IntegrityError (size or sha256 mismatch), ModelFormatError (model.onnx not walkable).
    """
    root = Path(path)
    if root.name == MANIFEST_NAME and root.is_file():
        root = root.parent
    if not root.is_dir():
        raise BundleNotFoundError(f"bundle folder {root} does not exist; pass the folder plop-export wrote "
                                  f"(it holds {MANIFEST_NAME} and model.onnx)")
    manifest_path = root / MANIFEST_NAME
    if not manifest_path.is_file():
        raise BundleNotFoundError(f"{root} is not a bundle: {MANIFEST_NAME} is missing")
    manifest = parse_manifest(manifest_path.read_text(encoding="utf-8"), str(manifest_path))

    try:
        config = PLOPConfig.from_dict(manifest["config"])
    except ConfigError as exc:
        raise ManifestError(f"{manifest_path}: config is unusable: {exc}") from None
    except TypeError as exc:
        raise ManifestError(f"{manifest_path}: config is malformed: {exc}") from None

    variant = manifest["variant"]
    if variant != "custom" and variant not in VARIANTS:
        raise ManifestError(f"{manifest_path}: unknown variant {variant!r}; expected one of "
                            f"{sorted(VARIANTS) + ['custom']}")
    precision = manifest["precision"]
    if precision not in PRECISIONS:
        raise ManifestError(f"{manifest_path}: precision {precision!r} is not one of {list(PRECISIONS)}")
    inputs = _io_specs(manifest, config, "inputs")
    outputs = _io_specs(manifest, config, "outputs")
    kept = manifest["outputs_kept"]
    if not isinstance(kept, list) or set(kept) != {s.name for s in outputs}:
        raise ManifestError(f"{manifest_path}: outputs_kept {kept} disagrees with the outputs listed "
                            f"{[s.name for s in outputs]}")

    files = manifest["files"]
    if not isinstance(files, dict) or "model" not in files:
        raise ManifestError(f"{manifest_path}: files must be an object with a 'model' entry, got {files!r}")
    for key, entry in files.items():  # check every reference before reading any
        if not isinstance(entry, dict) or "path" not in entry:
            raise ManifestError(f"{manifest_path}: files.{key} must be an object with a 'path', got {entry!r}")
        safe_join(root, entry["path"], f"plop.json files.{key}")
    model_bytes = _read_verified(root, files["model"], "model")
    sha = sha256_hex(model_bytes)

    facts = read_onnx_facts(model_bytes)
    embedded_text = facts.metadata.get(ONNX_METADATA_KEY)
    if embedded_text is None:
        raise ManifestError(f"{root / files['model']['path']}: carries no embedded manifest (metadata key "
                            f"{ONNX_METADATA_KEY!r}); it was not written by plop-export, re-export the bundle")
    try:
        embedded = json.loads(embedded_text)
    except json.JSONDecodeError:
        raise ManifestError(f"{files['model']['path']}: its embedded manifest is not valid JSON") from None
    expected = _comparable(manifest)
    embedded = _comparable(embedded) if isinstance(embedded, dict) else embedded
    if embedded != expected:
        diff = sorted(k for k in set(embedded) | set(expected)
                      if embedded.get(k) != expected.get(k)) if isinstance(embedded, dict) else []
        raise ManifestError(f"{files['model']['path']}: manifest from another model: the manifest embedded in the "
                            f"ONNX differs from {MANIFEST_NAME} (fields {diff}); the two files do not belong "
                            f"together, re-copy the bundle as one folder")

    external: dict[str, bytes] = {}
    by_path = {os.path.normpath(e["path"]): key for key, e in files.items() if key != "model"}
    for tensor, location in facts.external_locations:
        safe_join(root, location, f"model.onnx initializer {tensor!r} external data")
        if location in external:
            continue
        key = by_path.get(os.path.normpath(location))
        if key is None:
            raise ManifestError(f"model.onnx initializer {tensor!r} reads external data {location!r}, which "
                                f"{MANIFEST_NAME} does not list under files (so it cannot be verified)")
        external[location] = _read_verified(root, files[key], key)

    return Bundle(path=root, manifest=manifest, config=config, model_bytes=model_bytes, sha256=sha,
                  variant=variant, precision=precision, inputs=inputs, outputs=outputs, external_data=external)
