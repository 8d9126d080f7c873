"""Loading a deployment bundle: plop.json + model.onnx, verified before anything runs.

A bundle is a folder::

    bundle/
      model.onnx       the graph (external tensor data beside it only if the exporter needed it)
      plop.json        the manifest (see plop_export.bundle for the writer)

:func:`load_bundle` reads the manifest, refuses a newer schema, checks that every file reference
stays inside the folder (no absolute path, no '..', no symlink resolving outside), reads each file
ONCE, checks its size and sha256, and keeps the verified bytes: engines build their sessions from
those bytes, never by re-opening the path (a file swapped after the check is never run).

plop.json is validated against one schema (:data:`MANIFEST_JSON_SCHEMA`): every malformed
value is a :class:`ManifestError` naming its field, and sizes (config dimensions, files, nesting)
are bounded before anything is allocated. With ``trusted_keys`` the Ed25519 signature in
``plop.sig`` over the exact plop.json bytes is checked before the manifest is parsed
(:mod:`plop_runtime.signing`); plop.json holds every file's sha256, so the signature covers
every byte an engine runs.

The ONNX file is read with a small protobuf wire-format reader below instead of the ``onnx``
package (not a runtime dependency). It reads only what the checks need: the embedded manifest in
``metadata_props`` (it must equal plop.json minus the files' sha256 and sizes, which the exporter
can only know after embedding; else the model belongs to another bundle) and the
``external_data`` location of every tensor in the model (initializers, sparse initializers,
Constant-node and other attribute tensors, sub-graphs, functions), each of which passes the same
path checks as the manifest's files and must be listed in the manifest's ``files`` (so it is
hashed too, and engines get its verified bytes). Anything the reader cannot walk is a
:class:`ModelFormatError` before an engine sees it.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Iterable

from .config import IMAGE_BACKBONES, PLOPConfig
from .errors import (BundleFileError, BundleNotFoundError, ConfigError, IntegrityError, ManifestError,
                     ModelFormatError, ReleaseError, ResourceLimitError, SchemaVersionError, SignatureError,
                     UnsafePathError)
from .files import open_regular
from .release import RELEASE_KEY, RELEASE_SCHEMA, Release, ReleaseState, check_expiry
from .selfcheck import SCHEMA as SELF_CHECK_SCHEMA, SELF_CHECK_KEY
from .verdicts import ENGINES_KEY, SCHEMA as ENGINES_SCHEMA
from .spec import (INPUT_NAMES, MANIFEST_FORMAT, MANIFEST_SCHEMA, ONNX_METADATA_KEY, OUTPUT_NAMES, VARIANTS,
                   input_spec, inputs_for, output_spec, resolve_shape)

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


class GraphIO:
    """Names derived from a graph's ``inputs`` / ``outputs`` (IOSpec tuples): shared by :class:`Bundle`
    and the toolchain's torch stand-in for one, so the rules are written once."""

    inputs: tuple[IOSpec, ...]
    outputs: tuple[IOSpec, ...]

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.inputs)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.outputs)

    @property
    def has_neighbours(self) -> bool:
        return "nbr_past" in self.input_names


@dataclass(frozen=True)
class Bundle(GraphIO):
    """A verified bundle. ``model_bytes`` is the exact content whose sha256 was checked.

    external_data: the verified bytes of each external tensor file, keyed by the location string
    the graph uses (empty for a single-file model). signed_by: the trusted key id whose signature
    over plop.json was verified (None when no trusted keys were given). trusted_key_ids: the ids of
    the whole trusted key set the signature was checked against (None: not checked); a later use
    with another key set must verify again (:meth:`Predictor.from_bundle` does). manifest_sha256:
    the sha256 of the exact plop.json bytes (what the release state file records).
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
    signed_by: str | None = None  # key id of the trusted key whose signature was checked, None: not checked
    trusted_key_ids: frozenset[str] | None = None
    manifest_sha256: str = ""

    @property
    def release(self) -> Release | None:
        """The signed release metadata (version, expiry) of plop.json, None when it has none."""
        return Release.from_manifest(self.manifest)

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
    any '..' component, NUL bytes, symlink loops, and paths whose resolved target (symlinks
    followed) leaves ``root``.
    """
    if not isinstance(reference, str) or not reference.strip():
        raise UnsafePathError(f"{what}: file reference must be a non-empty relative path, got {reference!r}")
    if len(reference) > MAX_PATH_CHARS:
        raise UnsafePathError(f"{what}: file reference is {len(reference)} characters, more than {MAX_PATH_CHARS}")
    if "\x00" in reference:
        raise UnsafePathError(f"{what}: {reference!r} contains a NUL byte")
    posix, win = PurePosixPath(reference), PureWindowsPath(reference)
    if posix.is_absolute() or win.is_absolute() or win.drive or reference.startswith(("/", "\\")):
        raise UnsafePathError(f"{what}: {reference!r} is an absolute path; bundle files must be relative to "
                              f"the bundle folder {root}")
    if ".." in posix.parts or ".." in win.parts:
        raise UnsafePathError(f"{what}: {reference!r} contains '..'; bundle files must stay inside {root}")
    target = root / reference
    try:
        real_root = root.resolve()
        real = target.resolve()
    except (OSError, RuntimeError) as exc:  # a symlink loop: RuntimeError before Python 3.13, OSError after
        raise UnsafePathError(f"{what}: {reference!r} cannot be resolved ({exc}); a symlink loop in the bundle "
                              f"{root}? Copy real files into the bundle") from None
    if real != real_root and real_root not in real.parents:
        raise UnsafePathError(f"{what}: {reference!r} resolves to {real}, outside the bundle folder {real_root} "
                              f"(a symlink out of the bundle); copy the file into the bundle instead")
    return target


def _read_bounded(path: Path, limit: int, what: str, expected_size: int | None = None) -> bytes:
    """Read ``path`` whole after checking, on the open descriptor, that it is a regular file and that its
    size is within ``limit`` (and, when given, equals ``expected_size``), so nothing larger is ever
    allocated and a FIFO or device never blocks the load (:func:`plop_runtime.files.open_regular`)."""
    with open_regular(path, what, BundleFileError, BundleNotFoundError) as f:
        st = os.fstat(f.fileno())
        if st.st_size > limit:
            raise ResourceLimitError(f"{what}: {path} is {st.st_size} bytes, more than the {limit} this loader "
                                     f"accepts (max_file_bytes); refused before reading it")
        if expected_size is not None and st.st_size != expected_size:
            raise IntegrityError(f"{path.name}: size mismatch: manifest says {expected_size} bytes, file has "
                                 f"{st.st_size}; the file was modified or truncated, re-export or re-copy the bundle")
        data = f.read(st.st_size + 1)
    if len(data) != st.st_size:
        raise IntegrityError(f"{path.name}: changed size while being read ({st.st_size} -> {len(data)} bytes)")
    return data


def _read_verified(root: Path, entry: dict[str, Any], key: str, limit: int) -> bytes:
    """Read one manifest ``files`` entry once and check its size (before reading) and sha256."""
    what = f"plop.json files.{key}"
    path = safe_join(root, entry["path"], what)
    if not path.exists() and not path.is_symlink():
        raise BundleNotFoundError(f"{what}: {entry['path']!r} is missing from the bundle {root}; the bundle is "
                                  f"incomplete, copy it again or re-export it")
    data = _read_bounded(path, limit, what, expected_size=entry["bytes"])
    expected = entry["sha256"].lower()
    found = sha256_hex(data)
    if found != expected:
        raise IntegrityError(f"{entry['path']}: sha256 mismatch: manifest says {expected}, file has {found}; "
                             f"the file was modified or corrupted, re-export or re-copy the bundle")
    return data


def read_verified_file(bundle: "Bundle", key: str, max_file_bytes: int | None = None) -> bytes:
    """The bytes of plop.json ``files[key]`` (a file only some engines read, e.g. ``tensorrt_plan``),
    read once and checked against the manifest's size and sha256 like model.onnx."""
    entry = bundle.manifest["files"].get(key)
    if entry is None:
        raise ManifestError(f"{bundle.path}: plop.json lists no files.{key}")
    return _read_verified(bundle.path, entry, key, MAX_FILE_BYTES if max_file_bytes is None else max_file_bytes)


# --- minimal ONNX protobuf reader ----------------------------------------------------------------
# Field numbers from onnx.proto. ModelProto: graph 7, metadata_props 14, training_info 20,
# functions 25. GraphProto: node 1, initializer 5, sparse_initializer 15. NodeProto: attribute 5.
# FunctionProto: node 7. TrainingInfoProto: initialization 1, algorithm 2. AttributeProto: t 5,
# g 6, tensors 10, graphs 11, sparse_tensor 22, sparse_tensors 23. SparseTensorProto: values 1,
# indices 2. TensorProto: name 8, external_data 13, data_location 14 (EXTERNAL = 1).
# StringStringEntryProto: key 1, value 2.

MAX_GRAPH_DEPTH = 16  # nested sub-graphs (If / Loop bodies); deeper is refused, not recursed into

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
    """What the bundle checks need from model.onnx.

    external_locations: (where, location) for EVERY tensor of the model that names external data:
    graph initializers, sparse initializers, Constant-node and other attribute tensors, and those
    inside sub-graphs, functions and training graphs. ``where`` describes the tensor for messages.
    """

    metadata: dict[str, str]
    external_locations: tuple[tuple[str, str], ...]
    has_graph: bool


class _TensorWalk:
    """Collects the external-data references of every tensor in a ModelProto."""

    def __init__(self, buf: memoryview) -> None:
        self.buf = buf
        self.external: list[tuple[str, str]] = []

    def tensor(self, span: tuple[int, int], where: str) -> None:
        name, location, flagged, has_entries = "", None, False, False
        for num, wire, val in _fields(self.buf, *span):
            if num == 8 and wire == 2:
                name = _text(self.buf, val)
            elif num == 13 and wire == 2:
                has_entries = True
                k, v = _entry(self.buf, val)
                if k == "location":
                    location = v
            elif num == 14 and wire == 0:
                flagged = val == 1
        label = f"{where} tensor {name!r}" if name else f"{where} tensor"
        if flagged and location is None:
            raise ModelFormatError(f"model.onnx: {label} is external but names no location")
        if location is not None:  # checked even when data_location is not EXTERNAL: an engine might still follow it
            self.external.append((label, location))
        elif has_entries and flagged:
            raise ModelFormatError(f"model.onnx: {label} has external_data without a location")

    def sparse(self, span: tuple[int, int], where: str) -> None:
        for num, wire, val in _fields(self.buf, *span):
            if wire == 2 and num in (1, 2):
                self.tensor(val, f"{where} sparse {'values' if num == 1 else 'indices'}")

    def attribute(self, span: tuple[int, int], where: str, depth: int) -> None:
        for num, wire, val in _fields(self.buf, *span):
            if wire != 2:
                continue
            if num in (5, 10):
                self.tensor(val, f"{where} attribute")
            elif num in (22, 23):
                self.sparse(val, f"{where} attribute")
            elif num in (6, 11):
                self.graph(val, f"{where} sub-graph", depth + 1)

    def node(self, span: tuple[int, int], where: str, depth: int) -> None:
        for num, wire, val in _fields(self.buf, *span):
            if num == 5 and wire == 2:
                self.attribute(val, f"{where} node", depth)

    def graph(self, span: tuple[int, int], where: str, depth: int) -> None:
        if depth > MAX_GRAPH_DEPTH:
            raise ModelFormatError(f"model.onnx: sub-graphs nested deeper than {MAX_GRAPH_DEPTH}; refused")
        for num, wire, val in _fields(self.buf, *span):
            if wire != 2:
                continue
            if num == 1:
                self.node(val, where, depth)
            elif num == 5:
                self.tensor(val, f"{where} initializer")
            elif num == 15:
                self.sparse(val, f"{where} initializer")


def read_onnx_facts(data: bytes) -> OnnxFacts:
    """Walk the ModelProto wire format for metadata_props and every tensor's external-data location."""
    buf = memoryview(data)
    metadata: dict[str, str] = {}
    walk = _TensorWalk(buf)
    has_graph = False
    if not data:
        raise ModelFormatError("model.onnx is empty")
    for num, wire, val in _fields(buf, 0, len(buf)):
        if wire != 2:
            continue
        if num == 14:
            k, v = _entry(buf, val)
            metadata[k] = v
        elif num == 7:
            has_graph = True
            walk.graph(val, "graph", 0)
        elif num == 25:
            for fnum, fwire, fval in _fields(buf, *val):
                if fnum == 7 and fwire == 2:
                    walk.node(fval, "function", 1)
        elif num == 20:
            for tnum, twire, tval in _fields(buf, *val):
                if tnum in (1, 2) and twire == 2:
                    walk.graph(tval, "training graph", 1)
    if not has_graph:
        raise ModelFormatError("model.onnx holds no graph: not an ONNX model, or truncated")
    return OnnxFacts(metadata, tuple(walk.external), has_graph)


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
    """Manifest minus every file's sha256 and size and minus ``release``: the exporter embeds the
    manifest before it hashes any file, so only the identity of the files (their paths) is compared
    (their content is checked against the hashes in plop.json), and the release version and expiry
    are set when the bundle is signed, after the model was written (they are covered by the
    signature over plop.json, not by the embedded copy)."""
    out = manifest_without_hash(manifest)
    out.pop(RELEASE_KEY, None)
    files = out.get("files")
    if isinstance(files, dict):
        for entry in files.values():
            if isinstance(entry, dict):
                entry.pop("sha256", None)
                entry.pop("bytes", None)
    return out


# --- the manifest schema -------------------------------------------------------------------------
# One declaration of what plop.json may hold, in a JSON-Schema subset (type, properties,
# required, additionalProperties, items, minItems / maxItems, enum, minimum / maximum,
# exclusiveMinimum, minLength / maxLength, pattern). :func:`validate_manifest` checks it and
# names the first bad field; everything after it may then index the manifest freely.
# Sizes are bounded so that a manifest cannot make the runtime allocate without limit.

MAX_MANIFEST_BYTES = 8 * 1024 * 1024
MAX_FILE_BYTES = 2 * 1024**3  # per bundle file; protobuf caps a model.onnx at 2 GiB anyway
MAX_PATH_CHARS = 4096
MAX_JSON_DEPTH = 32
MAX_TENSOR_BYTES = 512 * 1024**2  # any one input or output at batch 1 (and N neighbours)

_INT, _NUM, _STR = {"type": "integer"}, {"type": "number"}, {"type": "string", "maxLength": 4096}


def _ints(lo: int, hi: int, n: int | None = None, min_items: int = 1, max_items: int = 16) -> dict:
    out: dict[str, Any] = {"type": "array", "items": {"type": "integer", "minimum": lo, "maximum": hi}}
    out.update(minItems=n if n is not None else min_items, maxItems=n if n is not None else max_items)
    return out


def _nums(n: int, lo: float = -1e6, hi: float = 1e6) -> dict:
    return {"type": "array", "minItems": n, "maxItems": n, "items": {"type": "number", "minimum": lo, "maximum": hi}}


def _int(lo: int, hi: int) -> dict:
    return {"type": "integer", "minimum": lo, "maximum": hi}


def _num(lo: float, hi: float, exclusive: bool = False) -> dict:
    out: dict[str, Any] = {"type": "number", "maximum": hi}
    out["exclusiveMinimum" if exclusive else "minimum"] = lo
    return out


_NAMES = {"type": "array", "minItems": 1, "maxItems": 256, "items": {"type": "string", "minLength": 1, "maxLength": 64}}

CONFIG_SCHEMA: dict[str, Any] = {
    "type": "object",
    "additionalProperties": True,  # unknown fields: PLOPConfig.from_dict names them
    "properties": {
        "name": {"type": "string", "maxLength": 200}, "version": _int(0, 1000),
        "num_modes": _int(1, 64), "horizon": _int(1, 600), "dt": _num(1e-3, 10.0, exclusive=True),
        "degree": _int(1, 12), "ego_past": _int(2, 600), "nbr_past": _int(2, 600),
        "max_neighbours": _int(1, 256), "commands": dict(_NAMES, maxItems=16), "seg_classes": _NAMES,
        "bev_frames": _int(1, 100), "bev_x_range": _nums(2, -1000, 1000), "bev_y_range": _nums(2, -1000, 1000),
        "bev_cell": _num(0.05, 100.0), "bev_capture_margin": _nums(2, 0, 1000), "lidar_ground_z": _num(-100, 100),
        "image_height": _int(32, 4096), "image_width": _int(32, 4096),
        "image_mean": _nums(3, -1e3, 1e3), "image_std": _nums(3, 1e-6, 1e3),
        "image_backbone": {"type": "string", "enum": sorted(IMAGE_BACKBONES)},
        "image_widths": _ints(1, 8192, n=5), "image_depths": _ints(1, 16, n=5), "image_expansion": _int(1, 64),
        "vgg_widths": _ints(1, 8192, n=5), "vgg_depths": _ints(1, 16, n=5), "image_code": _int(1, 65536),
        "image_code_channels": _int(1, 8192), "bev_widths": _ints(1, 8192, max_items=8), "bev_code": _int(1, 65536),
        "bev_code_channels": _int(1, 8192), "ego_hidden": _int(1, 65536), "nbr_hidden": _int(1, 65536),
        "ego_fc": _ints(1, 65536, n=2), "nbr_fc": _ints(1, 65536, n=2), "seg_widths": _ints(1, 8192, n=5),
        "sigma_min": _num(0.0, 1e3, exclusive=True), "coef_scale": _num(0.0, 1e6, exclusive=True),
        "track_scale": _num(0.0, 1e6, exclusive=True), "velocity_prior_steps": _int(0, 600),
        "accel_prior_steps": _int(0, 300), "prior_mode": {"type": "boolean"}, "aux_heads": {"type": "boolean"},
        "alpha_y": _num(0.0, 1e6), "seg_weight": _num(0.0, 1e6), "gap_fill": {"type": "string", "enum": ["linear", "hold"]},
    },
}
# Fields a bundle written before they existed lacks: PLOPConfig.from_dict gives a missing field its
# default, which is the graph such a bundle holds. A version-1 config names the image encoder's
# widths vgg_widths / vgg_depths (read as VGG16), so neither form is required.
_NOT_IN_OLD_BUNDLES = {"image_backbone", "image_widths", "image_depths", "image_expansion", "vgg_widths", "vgg_depths",
                       "accel_prior_steps", "prior_mode", "aux_heads"}
CONFIG_SCHEMA["required"] = sorted(set(CONFIG_SCHEMA["properties"]) - _NOT_IN_OLD_BUNDLES)

_TENSOR = {
    "type": "object", "required": ["name", "dtype", "shape"], "additionalProperties": True,
    "properties": {
        "name": {"type": "string", "maxLength": 64}, "dtype": {"type": "string", "enum": ["float32", "int64"]},
        "shape": {"type": "array", "maxItems": 8,
                  "items": {"type": ["integer", "string"], "minimum": 0, "maximum": 1 << 31, "maxLength": 64}},
        "doc": {"type": "string", "maxLength": 4096}, "atol": _num(0.0, 1e6), "rtol": _num(0.0, 1e6),
    },
}
_FILE = {
    "type": "object", "required": ["path", "sha256", "bytes"], "additionalProperties": True,
    "properties": {"path": {"type": "string", "minLength": 1, "maxLength": MAX_PATH_CHARS},
                   "sha256": {"type": "string", "pattern": r"^[0-9a-fA-F]{64}$"},
                   "bytes": {"type": "integer", "minimum": 0, "maximum": 1 << 50}},
}

MANIFEST_JSON_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": list(REQUIRED_FIELDS),
    "additionalProperties": True,  # reports, tools, created...: carried, compared with the embedded copy
    "properties": {
        "format": {"type": "string", "enum": [MANIFEST_FORMAT]},
        "schema_version": {"type": "integer", "minimum": 0},
        "variant": {"type": "string", "enum": sorted(VARIANTS) + ["custom"]},
        "outputs_kept": {"type": "array", "minItems": 1, "maxItems": len(OUTPUT_NAMES),
                         "items": {"type": "string", "enum": list(OUTPUT_NAMES)}},
        "precision": {"type": "string", "enum": list(PRECISIONS)},
        "quantization": {"type": ["object", "null"]},
        "config": CONFIG_SCHEMA,
        "inputs": {"type": "array", "minItems": 1, "maxItems": 16, "items": _TENSOR},
        "outputs": {"type": "array", "minItems": 1, "maxItems": 16, "items": _TENSOR},
        "files": {"type": "object", "required": ["model"], "maxProperties": 64, "additionalProperties": _FILE},
        "opset": {"type": "integer", "minimum": 1, "maximum": 1000},
        "exporter": {"type": "string", "maxLength": 200},
        "created": {"type": "string", "maxLength": 200},
        RELEASE_KEY: RELEASE_SCHEMA,
        SELF_CHECK_KEY: SELF_CHECK_SCHEMA,
        ENGINES_KEY: ENGINES_SCHEMA,
    },
}

_JSON_TYPES = {"object": dict, "array": list, "string": str, "null": type(None), "boolean": bool}


def _is_type(value: Any, name: str) -> bool:
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    return isinstance(value, _JSON_TYPES[name])


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _validate(value: Any, schema: dict[str, Any], where: str) -> None:
    types = schema.get("type")
    if types is not None:
        names = [types] if isinstance(types, str) else list(types)
        if not any(_is_type(value, t) for t in names):
            raise ManifestError(f"plop.json field {where}: expected {' or '.join(names)}, got "
                                f"{type(value).__name__} {_show(value)}")
    if "enum" in schema and value not in schema["enum"]:
        raise ManifestError(f"plop.json field {where}: {_show(value)} is not one of {schema['enum']}")
    if _is_type(value, "number"):
        if "minimum" in schema and value < schema["minimum"]:
            raise ManifestError(f"plop.json field {where}: {value} is below the minimum {schema['minimum']}")
        if "exclusiveMinimum" in schema and value <= schema["exclusiveMinimum"]:
            raise ManifestError(f"plop.json field {where}: {value} must be > {schema['exclusiveMinimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            raise ManifestError(f"plop.json field {where}: {value} is above the maximum {schema['maximum']} this "
                                f"plop-runtime accepts")
    if isinstance(value, str):
        if len(value) < schema.get("minLength", 0):
            raise ManifestError(f"plop.json field {where}: empty or too short string {_show(value)}")
        if "maxLength" in schema and len(value) > schema["maxLength"]:
            raise ManifestError(f"plop.json field {where}: string of {len(value)} characters, more than "
                                f"{schema['maxLength']}")
        if "pattern" in schema and not re.fullmatch(schema["pattern"], value):
            raise ManifestError(f"plop.json field {where}: {_show(value)} does not match {schema['pattern']}")
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0) or len(value) > schema.get("maxItems", 1 << 20):
            raise ManifestError(f"plop.json field {where}: {len(value)} items, expected "
                                f"{schema.get('minItems', 0)}..{schema.get('maxItems', 'any')}")
        if "items" in schema:
            for i, item in enumerate(value):
                _validate(item, schema["items"], f"{where or 'manifest'}[{i}]")
    if isinstance(value, dict):
        if len(value) > schema.get("maxProperties", 1 << 20):
            raise ManifestError(f"plop.json field {where}: {len(value)} entries, more than {schema['maxProperties']}")
        missing = [k for k in schema.get("required", ()) if k not in value]
        if missing:
            raise ManifestError(f"plop.json field {where}: missing fields {missing}")
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties", True)
        for key, item in value.items():
            at = f"{where}.{key}" if where else str(key)
            if key in props:
                _validate(item, props[key], at)
            elif extra is False:
                raise ManifestError(f"plop.json field {where or 'manifest'}: unknown field {key!r}")
            elif isinstance(extra, dict):
                _validate(item, extra, at)


def _depth(value: Any, limit: int, level: int = 0) -> None:
    if level > limit:
        raise ManifestError(f"plop.json: nested deeper than {limit} levels; not a bundle manifest")
    if isinstance(value, dict):
        for v in value.values():
            _depth(v, limit, level + 1)
    elif isinstance(value, list):
        for v in value:
            _depth(v, limit, level + 1)


def validate_manifest(manifest: Any) -> None:
    """Check ``manifest`` against :data:`MANIFEST_JSON_SCHEMA`; ManifestError naming the first bad field."""
    _depth(manifest, MAX_JSON_DEPTH)
    _validate(manifest, MANIFEST_JSON_SCHEMA, "")


def _check_sizes(config: PLOPConfig, where: str) -> None:
    """Refuse configurations whose tensors would be unreasonably large, before anything is allocated."""
    nx, ny = config.bev_size
    sizes = {
        "bev (config.bev_frames x BEV cells)": 5 * config.bev_frames * nx * ny * 4,
        "image (config.image_height x image_width)": 3 * config.image_height * config.image_width * 4,
        "seg_logits (config.seg_classes x image size)": len(config.seg_classes) * config.image_height
        * config.image_width * 4,
        "nbr_sigma (config.max_neighbours x num_modes x horizon)": config.max_neighbours * config.num_modes * 2
        * config.horizon * 4,
    }
    for name, size in sizes.items():
        if size > MAX_TENSOR_BYTES:
            raise ResourceLimitError(f"{where}: the {name} tensor would take {size} bytes, more than the "
                                     f"{MAX_TENSOR_BYTES} this plop-runtime allows per tensor; refused")


def _io_specs(manifest: dict[str, Any], config: PLOPConfig, key: str) -> tuple[IOSpec, ...]:
    entries = manifest[key]
    known = OUTPUT_NAMES if key == "outputs" else INPUT_NAMES
    specs = []
    for entry in entries:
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
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ManifestError(f"plop.json {key}: tensor names repeat: {names}")
    return tuple(specs)


def parse_manifest(text: str | bytes, where: str = MANIFEST_NAME) -> dict[str, Any]:
    """Parse plop.json and validate it against :data:`MANIFEST_JSON_SCHEMA`.

    The format and schema version are checked first (a newer schema is a SchemaVersionError,
    whatever else it holds); then every field. Raises ManifestError naming the field.
    """
    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ManifestError(f"{where}: not UTF-8 text ({exc.reason} at byte {exc.start}); the bundle is damaged, "
                                f"re-export it") from None
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{where}: not valid JSON ({exc}); the bundle is damaged, re-export it") from None
    except RecursionError:
        raise ManifestError(f"{where}: nested too deeply to parse; not a bundle manifest") from None
    except ValueError as exc:  # e.g. an integer literal beyond Python's digit limit
        raise ManifestError(f"{where}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict):
        raise ManifestError(f"{where}: expected a JSON object, found {type(manifest).__name__}")
    if manifest.get("format") != MANIFEST_FORMAT:
        raise ManifestError(f"{where}: format is {_show(manifest.get('format'))}, expected {MANIFEST_FORMAT!r}; "
                            f"this is not a PLOP bundle manifest")
    version = manifest.get("schema_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ManifestError(f"{where}: schema_version must be an integer, got {_show(version)}")
    if version > MANIFEST_SCHEMA:
        raise SchemaVersionError(f"{where}: bundle schema_version {version} is newer than the {MANIFEST_SCHEMA} this "
                                 f"plop-runtime reads; upgrade plop-runtime (pip install -U plop-runtime)")
    missing = [k for k in REQUIRED_FIELDS if k not in manifest]
    if missing:
        raise ManifestError(f"{where}: missing fields {missing}; a bundle manifest needs {list(REQUIRED_FIELDS)}")
    validate_manifest(manifest)
    return manifest


def load_bundle(path: str | Path, trusted_keys: Iterable[Any] | None = None,
                max_file_bytes: int = MAX_FILE_BYTES, state_file: str | os.PathLike | None = None,
                now: Any = None) -> Bundle:
    """Load and verify a bundle folder (or the path of its plop.json).

    trusted_keys: Ed25519 public keys (PEM paths, PEM bytes, raw bytes or key objects; see
    :mod:`plop_runtime.signing`). When given, the bundle must carry a ``plop.sig`` made by one
    of them over the exact plop.json bytes, checked before the manifest is even parsed; None
    checks hashes only (corruption, not a consistent rewrite). max_file_bytes: the largest
    bundle file read (its size is checked before it is read).

    Release checks (:mod:`plop_runtime.release`; they need ``trusted_keys``, since an unsigned
    version number proves nothing): a signed ``release.expires`` before ``now`` (Unix seconds or
    an aware datetime; default this computer's clock) is an ExpiredBundleError. state_file: the
    integrator's record of the last accepted release; a bundle with an older version, or the same
    version with another plop.json, is a RollbackError, and a bundle accepted here is recorded
    in it (atomically). Predictor.from_bundle records only once the engine accepted the graph too.

    Every file is opened without blocking and must be a regular file (a FIFO, device or folder in
    its place is a BundleFileError, a subclass of UnsafePathError).

    Raises BundleNotFoundError (folder, manifest or a file missing), ManifestError (bad JSON,
    a field of the wrong type or out of range, inconsistent manifest, or a model.onnx carrying
    another model's manifest), SchemaVersionError (newer schema), UnsafePathError (a reference
    leaving the folder, plop.json itself included; BundleFileError: not a regular file),
    IntegrityError (size or sha256 mismatch), ModelFormatError (model.onnx not walkable),
    ResourceLimitError (a file or a tensor too large), SignatureError (unsigned, untrusted key,
    or a signature that fails), ReleaseError (RollbackError, ExpiredBundleError, a state file
    without trusted keys or unreadable).
    """
    bundle = _load(path, trusted_keys, max_file_bytes, now)
    if state_file is not None:
        state = release_state(state_file, bundle)
        state.check(bundle.release, bundle.manifest_sha256, f"bundle {bundle.path}")
        state.record(bundle.release, bundle.manifest_sha256, bundle.signed_by)
    return bundle


def release_state(state_file: str | os.PathLike, bundle: Bundle) -> ReleaseState:
    """The release state file for ``bundle``; ReleaseError when the bundle's signature was not checked."""
    if bundle.trusted_key_ids is None:
        raise ReleaseError(f"state_file {state_file} was given without trusted_keys: a release version that no "
                           f"signature covers proves nothing; pass trusted_keys as well")
    return ReleaseState(state_file)


def check_release_expiry(bundle: Bundle, now: Any = None) -> None:
    """ExpiredBundleError when the signed release of ``bundle`` expired (unsigned bundles: not checked)."""
    if bundle.trusted_key_ids is not None:
        check_expiry(bundle.release, now, f"bundle {bundle.path}")


def _load(path: str | Path, trusted_keys: Iterable[Any] | None, max_file_bytes: int, now: Any) -> Bundle:
    if not isinstance(path, (str, os.PathLike)):
        raise BundleNotFoundError(f"bundle path must be a folder path (str or Path), got {type(path).__name__}")
    if not isinstance(max_file_bytes, int) or isinstance(max_file_bytes, bool) or max_file_bytes < 1:
        raise ResourceLimitError(f"max_file_bytes must be a positive integer, got {max_file_bytes!r}")
    root = Path(path)
    if root.name == MANIFEST_NAME and not root.is_dir():
        root = root.parent
    if not root.is_dir():
        raise BundleNotFoundError(f"bundle folder {root} does not exist; pass the folder plop-export wrote "
                                  f"(it holds {MANIFEST_NAME} and model.onnx)")
    manifest_path = root / MANIFEST_NAME
    if not manifest_path.exists() and not manifest_path.is_symlink():
        raise BundleNotFoundError(f"{root} is not a bundle: {MANIFEST_NAME} is missing")
    safe_join(root, MANIFEST_NAME, MANIFEST_NAME)  # plop.json itself may not be a symlink out of the folder
    manifest_bytes = _read_bounded(manifest_path, MAX_MANIFEST_BYTES, MANIFEST_NAME)

    signed_by = key_ids = None
    if trusted_keys is not None:
        from .signing import SIGNATURE_NAME, MAX_SIGNATURE_BYTES, trusted_key_ids, verify_manifest

        keys = trusted_key_ids(trusted_keys)
        sig_path = root / SIGNATURE_NAME
        signature = None
        if sig_path.exists() or sig_path.is_symlink():
            safe_join(root, SIGNATURE_NAME, SIGNATURE_NAME)
            try:
                signature = _read_bounded(sig_path, MAX_SIGNATURE_BYTES, SIGNATURE_NAME)
            except ResourceLimitError as exc:
                raise SignatureError(str(exc)) from None
        signed_by = verify_manifest(manifest_bytes, signature, list(keys.values()), where=f"bundle {root}")
        key_ids = frozenset(keys)

    manifest = parse_manifest(manifest_bytes, str(manifest_path))
    try:
        config = PLOPConfig.from_dict(manifest["config"])
    except ConfigError as exc:
        raise ManifestError(f"{manifest_path}: config is unusable: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ManifestError(f"{manifest_path}: config is malformed: {exc}") from None
    _check_sizes(config, str(manifest_path))

    variant = manifest["variant"]
    precision = manifest["precision"]
    inputs = _io_specs(manifest, config, "inputs")
    outputs = _io_specs(manifest, config, "outputs")
    kept = manifest["outputs_kept"]
    if set(kept) != {s.name for s in outputs} or len(kept) != len(outputs):
        raise ManifestError(f"{manifest_path}: outputs_kept {kept} disagrees with the outputs listed "
                            f"{[s.name for s in outputs]}")
    if variant != "custom" and set(VARIANTS[variant].outputs) != set(kept):
        raise ManifestError(f"{manifest_path}: variant {variant!r} keeps {list(VARIANTS[variant].outputs)}, but "
                            f"outputs_kept is {kept}")
    needed = set(inputs_for(tuple(kept)))
    if {s.name for s in inputs} != needed:
        raise ManifestError(f"{manifest_path}: inputs {[s.name for s in inputs]} do not match the inputs the kept "
                            f"outputs read, {sorted(needed)}")

    files = manifest["files"]
    self_check = manifest.get(SELF_CHECK_KEY)
    if self_check is not None and self_check["file"] not in files:
        raise ManifestError(f"{manifest_path}: self_check names files.{self_check['file']}, which plop.json does not "
                            f"list; the bundle is incomplete: re-export it")
    for key, entry in files.items():  # check every reference before reading any
        safe_join(root, entry["path"], f"plop.json files.{key}")
    model_bytes = _read_verified(root, files["model"], "model", max_file_bytes)
    sha = sha256_hex(model_bytes)

    facts = read_onnx_facts(model_bytes)
    embedded_text = facts.metadata.get(ONNX_METADATA_KEY)
    if embedded_text is None:
        raise ManifestError(f"{root / files['model']['path']}: carries no embedded manifest (metadata key "
                            f"{ONNX_METADATA_KEY!r}); it was not written by plop-export, re-export the bundle")
    try:
        embedded = json.loads(embedded_text)
    except (ValueError, RecursionError):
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
        safe_join(root, location, f"model.onnx {tensor} external data")
        if location in external:
            continue
        key = by_path.get(os.path.normpath(location))
        if key is None:
            raise ManifestError(f"model.onnx {tensor} reads external data {location!r}, which "
                                f"{MANIFEST_NAME} does not list under files (so it cannot be verified)")
        external[location] = _read_verified(root, files[key], key, max_file_bytes)

    bundle = Bundle(path=root, manifest=manifest, config=config, model_bytes=model_bytes, sha256=sha,
                    variant=variant, precision=precision, inputs=inputs, outputs=outputs, external_data=external,
                    signed_by=signed_by, trusted_key_ids=key_ids, manifest_sha256=sha256_hex(manifest_bytes))
    check_release_expiry(bundle, now)
    return bundle
