"""The load-time self-check: does this CPU and engine still compute what the export verified?

A bundle is built on one machine and runs on another, and INT8 arithmetic differs between AMX,
AVX-512 VNNI, AVX2 and ARM (on AVX2 without VNNI, u8 x s8 products go through saturating 16-bit
sums; oneDNN halves the weights there to avoid it). So ``plop-export`` ships a few reference inputs
with the float model's outputs for them (``reference.bin``, listed under the manifest's ``files``
and so hashed and signed like model.onnx), measures each engine it verified on those inputs, and
records the figures and the tolerance derived from them in plop.json's ``self_check``. At load,
:meth:`plop_runtime.engines.Runner.activate` runs the references on the engine and CPU at hand
(:func:`run_self_check`) and refuses the bundle with a :class:`~plop_runtime.errors.SelfCheckError`
naming the engine, the ISA class, the output and the figure when an output leaves its tolerance.
A CPU kind the export never saw is checked, not trusted.

The figure, per output: the relative L2 error ``||engine - float|| / ||float||`` of each reference
sample (neighbour outputs on the present rows only), the largest over the samples. The tolerance
per output: ``max(floor, margin * the largest figure of any engine the export verified)``. A CPU
that computes the verified arithmetic gives the same figure to the last bits (the kernels are
deterministic); ``margin`` (1.5 by default) leaves room for another kernel of the same precision and
refuses one whose error grows by half; ``floor`` (1e-3) keeps an FP32 bundle, whose figure is about
1e-7, from being refused over summation order.

``reference.bin`` is raw little-endian arrays, each starting at a 64-byte aligned offset; the
manifest's ``self_check.tensors`` lists every array (sample, role input / output, name, dtype,
shape, offset, bytes), so a reader needs no NumPy or zip library (the C core reads it the same way).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from .errors import ManifestError, SchemaVersionError, SelfCheckError

if TYPE_CHECKING:  # the runner imports this module, not the reverse
    from .engines.base import Runner

SELF_CHECK_KEY = "self_check"  # plop.json entry
FILE_KEY = "reference"  # plop.json files entry
FILE_NAME = "reference.bin"
VERSION = 1
ALIGN = 64
DEFAULT_MARGIN = 1.5
DEFAULT_FLOOR = 1e-3
MAX_SAMPLES = 16
MAX_FILE_BYTES = 256 * 1024**2  # reference.bin: 3 paper-preset samples with segmentation are about 14 MB
DTYPES = ("float32", "int64")
METRIC = ("relative L2 error ||engine - float|| / ||float|| per output and reference sample (neighbour outputs on "
          "present rows), the largest over the samples")

SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["version", "file", "samples", "tensors", "tolerance", "margin", "floor", "verified"],
    "additionalProperties": True,
    "properties": {
        "version": {"type": "integer", "minimum": 1, "maximum": 1000},
        "file": {"type": "string", "enum": [FILE_KEY]},
        "samples": {"type": "integer", "minimum": 1, "maximum": MAX_SAMPLES},
        "tensors": {"type": "array", "minItems": 2, "maxItems": MAX_SAMPLES * 32, "items": {
            "type": "object", "required": ["sample", "role", "name", "dtype", "shape", "offset", "bytes"],
            "additionalProperties": False,
            "properties": {
                "sample": {"type": "integer", "minimum": 0, "maximum": MAX_SAMPLES - 1},
                "role": {"type": "string", "enum": ["input", "output"]},
                "name": {"type": "string", "minLength": 1, "maxLength": 64},
                "dtype": {"type": "string", "enum": list(DTYPES)},
                "shape": {"type": "array", "maxItems": 8, "items": {"type": "integer", "minimum": 0,
                                                                      "maximum": 1 << 31}},
                "offset": {"type": "integer", "minimum": 0, "maximum": 1 << 40},
                "bytes": {"type": "integer", "minimum": 0, "maximum": 1 << 40}}}},
        "tolerance": {"type": "object", "maxProperties": 32,
                      "additionalProperties": {"type": "number", "minimum": 0, "maximum": 1e6}},
        "margin": {"type": "number", "minimum": 1.0, "maximum": 100.0},
        "floor": {"type": "number", "minimum": 0.0, "maximum": 1.0},
        "verified": {"type": "object", "maxProperties": 16, "additionalProperties": {"type": "object"}},
        "metric": {"type": "string", "maxLength": 1000},
    },
}


# Writing (plop-export) ---------------------------------------------------------------------------

def write_reference(path: str | Path, samples: Sequence[tuple[Mapping[str, np.ndarray], Mapping[str, np.ndarray]]]
                    ) -> list[dict[str, Any]]:
    """Write ``samples`` ((inputs, float outputs) per reference sample) to ``path``; returns the
    ``self_check.tensors`` entries that describe the file."""
    if not 1 <= len(samples) <= MAX_SAMPLES:
        raise ValueError(f"1..{MAX_SAMPLES} reference samples, got {len(samples)}")
    entries, chunks, offset = [], [], 0
    for i, (inputs, outputs) in enumerate(samples):
        for role, tensors in (("input", inputs), ("output", outputs)):
            for name in sorted(tensors):
                array = np.ascontiguousarray(tensors[name])
                if array.dtype.name not in DTYPES:
                    raise ValueError(f"reference {role} {name}: dtype {array.dtype}, only {DTYPES}")
                data = array.astype(array.dtype.newbyteorder("<"), copy=False).tobytes()
                pad = -offset % ALIGN
                chunks.append(b"\0" * pad)
                offset += pad
                entries.append({"sample": i, "role": role, "name": name, "dtype": array.dtype.name,
                                "shape": [int(d) for d in array.shape], "offset": offset, "bytes": len(data)})
                chunks.append(data)
                offset += len(data)
    Path(path).write_bytes(b"".join(chunks))
    return entries


def tolerances(verified: Mapping[str, Mapping[str, Any]], margin: float = DEFAULT_MARGIN,
               floor: float = DEFAULT_FLOOR) -> dict[str, float]:
    """Per output: ``max(floor, margin * the largest figure over every verified ISA and engine)``.

    verified: ``{isa: {"cpu": model, engine: {output: figure}}}`` (the manifest's ``self_check.verified``).
    """
    worst: dict[str, float] = {}
    for engines in verified.values():
        for engine, figures in engines.items():
            if engine == "cpu" or not isinstance(figures, Mapping):
                continue
            for name, value in figures.items():
                worst[name] = max(worst.get(name, 0.0), float(value))
    return {name: float(max(floor, margin * value)) for name, value in sorted(worst.items())}


# Reading (the runtime) ---------------------------------------------------------------------------

def read_reference(entry: Mapping[str, Any], data: bytes, bundle) -> list[tuple[dict, dict]]:
    """The reference samples of a validated ``self_check`` entry over the verified bytes ``data`` of
    ``reference.bin``: [(inputs, float outputs)] per sample. ManifestError naming the first tensor that
    does not fit the file or the bundle's declared inputs and outputs."""
    declared = {s.name: s for s in (*bundle.inputs, *bundle.outputs)}
    samples: list[tuple[dict, dict]] = [({}, {}) for _ in range(int(entry["samples"]))]
    for t in entry["tensors"]:
        where = f"plop.json self_check: sample {t['sample']} {t['role']} {t['name']!r}"
        if t["sample"] >= len(samples):
            raise ManifestError(f"{where}: sample index beyond self_check.samples = {len(samples)}")
        spec = declared.get(t["name"])
        role_names = bundle.input_names if t["role"] == "input" else bundle.output_names
        if spec is None or t["name"] not in role_names:
            raise ManifestError(f"{where}: the bundle declares no {t['role']} of that name ({list(role_names)})")
        if t["dtype"] != spec.dtype or len(t["shape"]) != spec.rank or any(
                isinstance(d, int) and d != s for d, s in zip(spec.shape, t["shape"])):
            raise ManifestError(f"{where}: {t['dtype']} {t['shape']} does not fit the declared {spec.dtype} "
                                f"{list(spec.shape)}")
        dtype = np.dtype(t["dtype"]).newbyteorder("<")
        count = math.prod(t["shape"])
        if t["offset"] % ALIGN:
            raise ManifestError(f"{where}: offset {t['offset']} is not {ALIGN}-byte aligned")
        if t["bytes"] != count * dtype.itemsize or t["offset"] + t["bytes"] > len(data):
            raise ManifestError(f"{where}: {t['bytes']} bytes at offset {t['offset']} do not hold shape {t['shape']} "
                                f"inside reference.bin ({len(data)} bytes)")
        array = np.frombuffer(data, dtype=dtype, count=count, offset=t["offset"]).reshape(t["shape"])
        samples[t["sample"]][0 if t["role"] == "input" else 1][t["name"]] = array.astype(dtype.newbyteorder("="))
    for i, (inputs, outputs) in enumerate(samples):
        missing = [n for n in bundle.input_names if n not in inputs] + [n for n in bundle.output_names if n not in outputs]
        if missing:
            raise ManifestError(f"plop.json self_check: reference sample {i} lacks {missing}")
        _check_axes(i, inputs, outputs, bundle)
    return samples


def _check_axes(i: int, inputs: dict, outputs: dict, bundle) -> None:
    """Each reference sample is what a tick feeds: batch 1, 1..max_neighbours rows (never N = 0: ONNX Runtime
    aborts the process on a zero-size axis), every dynamic axis of one size across the sample's tensors."""
    limits = {"batch": (1, 1), "neighbours": (1, bundle.config.max_neighbours)}
    sizes: dict[str, tuple[int, str]] = {}
    for role, tensors, specs in (("input", inputs, bundle.inputs), ("output", outputs, bundle.outputs)):
        for spec in specs:
            for dim, size in zip(spec.shape, tensors[spec.name].shape):
                if isinstance(dim, int):
                    continue
                lo, hi = limits.get(str(dim), (1, None))
                if size < lo or (hi is not None and size > hi):
                    raise ManifestError(f"plop.json self_check: sample {i} {role} {spec.name!r}: axis {dim!r} is {size}, "
                                        f"a reference holds {lo}..{hi} (one tick's tensors)")
                seen = sizes.setdefault(str(dim), (size, spec.name))
                if seen[0] != size:
                    raise ManifestError(f"plop.json self_check: sample {i} {role} {spec.name!r}: axis {dim!r} is {size} "
                                        f"but {seen[1]!r} has {seen[0]}")


def output_figures(reference: Sequence[Mapping[str, np.ndarray]], got: Sequence[Mapping[str, np.ndarray]],
                   feeds: Sequence[Mapping[str, np.ndarray]]) -> dict[str, float]:
    """Per output, the largest relative L2 error of ``got`` against ``reference`` over the samples
    (neighbour outputs compared on the rows ``nbr_mask`` marks present; inf where a value is not finite)."""
    figures: dict[str, float] = {}
    for ref, out, feed in zip(reference, got, feeds):
        present = feed.get("nbr_mask")
        for name, r in ref.items():
            g = np.asarray(out[name], dtype=np.float64)
            r = np.asarray(r, dtype=np.float64)
            if name.startswith("nbr_") and present is not None and r.ndim >= 2:
                rows = np.asarray(present) > 0  # (B, N)
                r, g = r[rows], g[rows]
            if not np.isfinite(g).all():
                value = math.inf
            else:
                value = float(np.linalg.norm(g - r) / max(float(np.linalg.norm(r)), 1e-12)) if r.size else 0.0
            figures[name] = max(figures.get(name, 0.0), value)
    return figures


@dataclass
class SelfCheckResult:
    """What the load-time self-check found (``runner.self_check``)."""

    checked: bool
    engine: str
    isa: str
    reason: str = ""
    figures: dict[str, float] = field(default_factory=dict)
    tolerance: dict[str, float] = field(default_factory=dict)
    seen_at_export: bool = False
    passed: bool = True

    def to_dict(self) -> dict[str, Any]:
        return {"checked": self.checked, "passed": self.passed, "engine": self.engine, "isa": self.isa,
                "reason": self.reason, "figures": self.figures, "tolerance": self.tolerance,
                "seen_at_export": self.seen_at_export}


def run_self_check(runner: "Runner", enforce: bool = True) -> SelfCheckResult:
    """Run the bundle's reference samples on ``runner`` (active session, before it is handed out);
    ``enforce``: refuse with SelfCheckError when an output leaves its tolerance, else return the
    failed result. A bundle without references (one exported before they existed, or an in-memory
    graph being verified) is not checked, and the result says so."""
    from .bundle import read_verified_file
    from .cpu import engine_isa

    isa = engine_isa(runner.name)
    entry = (getattr(runner.bundle, "manifest", None) or {}).get(SELF_CHECK_KEY)
    if not entry:
        return SelfCheckResult(False, runner.name, isa, "the bundle carries no reference outputs (exported before "
                               "the self-check existed): re-export it to have every load checked")
    if entry["version"] > VERSION:
        raise SchemaVersionError(f"plop.json self_check is version {entry['version']}, this runtime reads up to "
                                 f"{VERSION}: upgrade plop-runtime")
    data = read_verified_file(runner.bundle, entry["file"], max_file_bytes=MAX_FILE_BYTES)
    samples = read_reference(entry, data, runner.bundle)
    feeds = [inputs for inputs, _ in samples]
    got = []
    for f in feeds:
        runner.check_feeds(f)
        # copied at once: a runner may hand out buffers it reuses on its next call (ONNX Runtime's output binding)
        got.append({k: np.array(v, copy=True) for k, v in runner.probe_impl(f).items()})
        runner.check_outputs(got[-1], f, when="on a self-check reference")
    figures = output_figures([outputs for _, outputs in samples], got, feeds)
    tolerance = {k: float(v) for k, v in entry["tolerance"].items()}
    seen = isa in entry["verified"] and runner.name in entry["verified"][isa]
    result = SelfCheckResult(True, runner.name, isa, "", figures, tolerance, seen)
    other = runner.computes_at()
    if other is not None and other != runner.bundle.precision:
        # asked to compute at another precision than the bundle was verified at (OpenVINO's bf16 hint, a TensorRT
        # plan in fp16 / bf16): the figures are measured and reported, not held to the verified tolerance
        enforce = False
        result.reason = (f"{runner.name} computes in {other}, the bundle was verified in {runner.bundle.precision}: "
                         f"figures reported, not enforced")
    over = [(name, value, tolerance.get(name, entry["floor"])) for name, value in figures.items()
            if not value <= tolerance.get(name, entry["floor"])]
    if over:
        verified = ", ".join(f"{engine} on {where}" for where, engines in entry["verified"].items()
                             for engine in engines if engine != "cpu") or "no engine"
        detail = "; ".join(f"{name} {value:.4g} > {limit:.4g}" for name, value, limit in over)
        result.passed = False
        result.reason = (f"{detail} on {isa} (tolerance from {verified}"
                         f"{'' if seen else '; this engine on this ISA class was not verified'})"
                         + (f"; {result.reason}" if result.reason else ""))
        if not enforce:
            return result
        raise SelfCheckError(
            f"{runner.name} on this {isa} CPU does not compute what bundle {runner.bundle.path} was verified to: "
            f"on its {len(samples)} reference inputs {detail} (relative L2 error against the float model; the export "
            f"verified {verified}{'' if seen else ', not this engine on this ISA class'}). Re-export and verify the "
            f"bundle on this CPU kind (plop-export on it, or plop-verify --engine {runner.name}), or run another "
            f"engine", engine=runner.name, isa=isa, figures={n: v for n, v, _ in over},
            tolerance={n: t for n, _, t in over})
    return result
