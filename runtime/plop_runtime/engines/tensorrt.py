"""TensorRT through Polygraphy, for vehicles with an NVIDIA GPU (optional): the one TensorRT builder.

Needs ``tensorrt`` and ``polygraphy`` and a CUDA GPU. This module holds everything TensorRT for
the project, so the exporter (``plop-export --tensorrt``) and this runner build the same way:

- :func:`plan_precision`: the precision a plan is built in. By default the bundle's own (an FP32
  bundle builds FP32, TF32 off; an INT8 QDQ bundle builds INT8 from its own scales); "tf32",
  "fp16" or "bf16" only when asked. :func:`plan_file_name` puts that precision in the file name
  (``model.fp16.plan``) and the manifest's ``tensorrt`` section records the same value.
- :func:`build_plan`: ONNX bytes to a serialised plan, one optimisation profile covering batch
  1..``max_batch`` and neighbours 1..``max_neighbours`` (opt: batch 1, all neighbours; N = 0 is
  never fed).
- :func:`plan_decision`: whether a shipped plan can run here. A plan only runs on the TensorRT
  version and the GPU (name and compute capability) that built it; the runner also needs the
  precision it was asked for (when asked) and a profile covering its batch and neighbours.

A bundle that ships a plan lists it under ``files.tensorrt_plan`` (sha256 and size, written inside
the exporter's atomic bundle write, so a signature over plop.json covers it) with a ``tensorrt``
section saying how it was built. :class:`TensorRtRunner` reads it through
:func:`plop_runtime.bundle.read_verified_file` (hash checked, bytes read once) when
:func:`plan_decision` says it fits, and otherwise builds from the verified model.onnx bytes in
memory (seconds to minutes) and says why, in a log warning and in :meth:`TensorRtRunner.describe`.
Nothing is cached on disk: a plan that runs is one whose hash plop.json holds.
"""

from __future__ import annotations

import ctypes
import logging
import sys
from dataclasses import asdict, dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from ..bundle import Bundle, IOSpec, read_verified_file
from ..errors import EngineError, EngineUnavailableError, ManifestError, PlopError
from .base import Runner

log = logging.getLogger("plop_runtime")

PRECISIONS = ("fp32", "tf32", "fp16", "bf16", "int8")
PLAN_KEY = "tensorrt_plan"  # plop.json files entry of a shipped plan
MANIFEST_KEY = "tensorrt"  # plop.json section saying how that plan was built


def _import_trt():
    try:
        import tensorrt
        from polygraphy.backend import trt as poly_trt
    except ImportError as exc:
        raise EngineUnavailableError(f"engine 'tensorrt' needs the tensorrt and polygraphy packages and an NVIDIA "
                                     f"GPU ({exc}): pip install plop-runtime[tensorrt]") from None
    return tensorrt, poly_trt


# --- what to build, and where it may run -------------------------------------------------------

def plan_precision(bundle_precision: str, requested: str | None = None) -> str:
    """The precision a TensorRT plan for a bundle is built in.

    None takes the bundle's own: "fp32" (TF32 off) for an FP32 bundle, "int8" for an INT8 one
    (QDQ models carry their scales: no calibrator). An FP32 bundle may ask for "tf32", "fp16" or
    "bf16"; "int8" needs an INT8 bundle, and an INT8 bundle builds INT8 only.
    """
    if requested is not None and requested not in PRECISIONS:
        raise EngineError(f"TensorRT precision must be one of {list(PRECISIONS)}, got {requested!r}")
    if bundle_precision == "int8":
        if requested not in (None, "int8"):
            raise EngineError(f"an INT8 (QDQ) bundle builds as int8 in TensorRT, not {requested!r}; use an FP32 "
                              f"bundle for {requested}")
        return "int8"
    if requested == "int8":
        raise EngineError("TensorRT int8 needs an INT8 (QDQ) bundle: export with --int8 (calibrated scales); "
                          "an FP32 bundle builds fp32, tf32, fp16 or bf16")
    return requested or "fp32"


def plan_file_name(precision: str) -> str:
    """``model.<precision>.plan``: the precision in the name is the one the plan was built in."""
    if precision not in PRECISIONS:
        raise EngineError(f"TensorRT precision must be one of {list(PRECISIONS)}, got {precision!r}")
    return f"model.{precision}.plan"


@dataclass(frozen=True)
class Device:
    """What a plan is tied to: the TensorRT version and the GPU."""

    tensorrt: str
    gpu: str
    compute_capability: str  # "9.0"


@dataclass(frozen=True)
class PlanInfo:
    """The manifest's ``tensorrt`` section: how the shipped plan (``files.tensorrt_plan``) was built."""

    path: str
    precision: str
    tensorrt: str
    gpu: str
    compute_capability: str
    max_batch: int
    max_neighbours: int

    def to_dict(self) -> dict[str, Any]:
        return {"file": PLAN_KEY, **asdict(self)}

    @staticmethod
    def from_manifest(manifest: Mapping[str, Any]) -> "PlanInfo | None":
        """The shipped plan's description, None when the bundle ships none; ManifestError if malformed."""
        section = manifest.get(MANIFEST_KEY)
        files = manifest.get("files", {})
        if section is None and PLAN_KEY not in files:
            return None
        if not isinstance(section, dict) or PLAN_KEY not in files:
            raise ManifestError(f"plop.json: a TensorRT plan needs both files.{PLAN_KEY} and a {MANIFEST_KEY!r} "
                                f"section, found files.{PLAN_KEY} {'present' if PLAN_KEY in files else 'missing'} and "
                                f"{MANIFEST_KEY} {section!r}; re-export with --tensorrt")
        types = {"precision": str, "tensorrt": str, "gpu": str, "compute_capability": str, "max_batch": int,
                 "max_neighbours": int}
        bad = [k for k, t in types.items() if not isinstance(section.get(k), t) or isinstance(section.get(k), bool)]
        if bad:
            raise ManifestError(f"plop.json {MANIFEST_KEY}: fields {bad} missing or of the wrong type "
                                f"(expected {', '.join(f'{k}: {types[k].__name__}' for k in bad)})")
        if section["precision"] not in PRECISIONS:
            raise ManifestError(f"plop.json {MANIFEST_KEY}.precision {section['precision']!r} is not one of "
                                f"{list(PRECISIONS)}")
        path = files[PLAN_KEY]["path"]
        if path != plan_file_name(section["precision"]):
            raise ManifestError(f"plop.json files.{PLAN_KEY} is {path!r} but the plan was built "
                                f"{section['precision']}: expected {plan_file_name(section['precision'])!r}")
        return PlanInfo(path=path, **{k: section[k] for k in types})


def plan_decision(plan: PlanInfo | None, device: Device, *, precision: str | None, max_batch: int,
                  max_neighbours: int) -> tuple[bool, str]:
    """(use the shipped plan, why). The reason names what differs when it cannot be used."""
    if plan is None:
        return False, "the bundle ships no TensorRT plan"
    if plan.tensorrt != device.tensorrt:
        return False, f"{plan.path} was built with TensorRT {plan.tensorrt}, this machine has TensorRT {device.tensorrt}"
    if plan.compute_capability != device.compute_capability or plan.gpu != device.gpu:
        return False, (f"{plan.path} was built for {plan.gpu} (compute capability {plan.compute_capability}), "
                       f"this GPU is {device.gpu} (compute capability {device.compute_capability})")
    if precision is not None and precision != plan.precision:
        return False, f"{plan.path} is {plan.precision}, {precision} was asked for"
    if plan.max_batch < max_batch:
        return False, f"{plan.path} covers batch 1..{plan.max_batch}, max_batch {max_batch} was asked for"
    if plan.max_neighbours < max_neighbours:
        return False, f"{plan.path} covers neighbours 1..{plan.max_neighbours}, the model takes up to {max_neighbours}"
    return True, f"{plan.path} matches TensorRT {device.tensorrt} on {device.gpu}"


def profile_shapes(inputs: Sequence[IOSpec], *, max_batch: int, max_neighbours: int
                   ) -> list[tuple[str, tuple[int, ...], tuple[int, ...], tuple[int, ...]]]:
    """(name, min, opt, max) per input: batch 1..max_batch (opt 1), neighbours 1..max_neighbours (opt max)."""
    bounds = {"batch": (1, 1, max_batch), "neighbours": (1, max_neighbours, max_neighbours)}
    out = []
    for spec in inputs:
        lo, opt, hi = [], [], []
        for d in spec.shape:
            if isinstance(d, int):
                lo.append(d), opt.append(d), hi.append(d)
            elif d in bounds:
                a, o, b = bounds[d]
                lo.append(a), opt.append(o), hi.append(b)
            else:
                raise EngineError(f"input {spec.name}: dimension {d!r} is neither fixed nor a known dynamic axis "
                                  f"{sorted(bounds)}")
        out.append((spec.name, tuple(lo), tuple(opt), tuple(hi)))
    return out


# --- the machine -------------------------------------------------------------------------------

def _cuda_driver():
    names = ("nvcuda.dll",) if sys.platform == "win32" else ("libcuda.so.1", "libcuda.so")
    for name in names:
        try:
            return ctypes.CDLL(name)
        except OSError:
            continue
    return None


def probe_gpu() -> tuple[str, str]:
    """(name, compute capability) of CUDA device 0 (what TensorRT builds for), via the CUDA driver API.

    Raises EngineUnavailableError when there is no NVIDIA driver or no GPU.
    """
    cuda = _cuda_driver()
    if cuda is None:
        raise EngineUnavailableError("no NVIDIA GPU driver found (libcuda could not be loaded); the tensorrt engine "
                                     "needs an NVIDIA GPU, use onnxruntime or openvino here")

    def check(code: int, what: str) -> None:
        if code != 0:
            raise EngineUnavailableError(f"CUDA driver {what} failed (CUresult {code}); no usable NVIDIA GPU")

    check(cuda.cuInit(0), "cuInit")
    device, major, minor = ctypes.c_int(), ctypes.c_int(), ctypes.c_int()
    check(cuda.cuDeviceGet(ctypes.byref(device), 0), "cuDeviceGet(0)")
    name = ctypes.create_string_buffer(256)
    check(cuda.cuDeviceGetName(name, 256, device), "cuDeviceGetName")
    check(cuda.cuDeviceGetAttribute(ctypes.byref(major), 75, device), "compute capability (major)")
    check(cuda.cuDeviceGetAttribute(ctypes.byref(minor), 76, device), "compute capability (minor)")
    return name.value.decode(errors="replace"), f"{major.value}.{minor.value}"


def probe_device() -> Device:
    """This machine's TensorRT version and GPU; EngineUnavailableError when either is missing."""
    trt, _ = _import_trt()
    gpu, capability = probe_gpu()
    return Device(tensorrt=trt.__version__, gpu=gpu, compute_capability=capability)


def availability() -> tuple[bool, str]:
    """(available, reason): TensorRT and Polygraphy import and an NVIDIA GPU is present."""
    try:
        device = probe_device()
    except EngineUnavailableError as exc:
        return False, str(exc)
    return True, f"TensorRT {device.tensorrt} on {device.gpu} (compute capability {device.compute_capability})"


# --- building ----------------------------------------------------------------------------------

def build_plan(onnx_bytes: bytes, inputs: Sequence[IOSpec], *, precision: str, max_batch: int = 1,
               max_neighbours: int) -> bytes:
    """Build a serialised TensorRT plan from ONNX bytes in ``precision`` (see :func:`plan_precision`).

    ``inputs``: the graph inputs with named dynamic axes (a bundle's ``inputs``). Raises
    EngineUnavailableError without TensorRT, EngineError when TensorRT cannot build the graph.
    """
    if precision not in PRECISIONS:
        raise EngineError(f"TensorRT precision must be one of {list(PRECISIONS)}, got {precision!r}")
    _, poly = _import_trt()
    profile = poly.Profile()
    for name, lo, opt, hi in profile_shapes(inputs, max_batch=max_batch, max_neighbours=max_neighbours):
        profile.add(name, min=lo, opt=opt, max=hi)
    flags = {p: p == precision for p in ("tf32", "fp16", "bf16", "int8")}
    try:
        config = poly.CreateConfig(profiles=[profile], **flags)
        return bytes(poly.EngineBytesFromNetwork(poly.NetworkFromOnnxBytes(onnx_bytes), config=config)())
    except Exception as exc:  # noqa: BLE001 - TensorRT raises many types
        raise EngineError(f"TensorRT could not build a {precision} plan: {exc}") from exc


class TensorRtRunner(Runner):
    """TensorRT via Polygraphy: the bundle's plan when it fits this machine, else a build in memory.

    precision: None (default) runs the shipped plan whatever its precision, or builds at the
    bundle's own precision; "tf32" / "fp16" / "bf16" / "int8" ask for that one (see
    :func:`plan_precision`). max_batch: the largest batch this runner will be fed.
    After :meth:`activate`, ``plan_source`` says which engine runs and why.
    """

    name = "tensorrt"

    def __init__(self, bundle: Bundle, threads: int = 2, precision: str | None = None, max_batch: int = 1) -> None:
        super().__init__(bundle, threads)
        self.trt, self.poly = _import_trt()
        if bundle.external_data:
            raise EngineError("the tensorrt runner does not take bundles with external tensor data; re-export "
                              "the bundle as a single model.onnx")
        if not isinstance(max_batch, int) or max_batch < 1:
            raise EngineError(f"max_batch must be an integer >= 1, got {max_batch!r}")
        self.requested_precision = precision
        self.precision = plan_precision(bundle.precision, precision)  # what a build here would use
        self.max_batch = max_batch
        self.dim_bounds = {"batch": (1, max_batch), "neighbours": (1, bundle.config.max_neighbours)}
        self.plan = PlanInfo.from_manifest(bundle.manifest)
        self.plan_source = "not active"
        self.runner = None

    def _engine(self):
        device = probe_device()
        use, why = plan_decision(self.plan, device, precision=self.requested_precision, max_batch=self.max_batch,
                                 max_neighbours=self.bundle.config.max_neighbours)
        if use:
            data = read_verified_file(self.bundle, PLAN_KEY)
            self.precision = self.plan.precision
            self.plan_source = f"shipped {self.plan.path}: {why}"
        else:
            (log.info if self.plan is None else log.warning)(
                "tensorrt: building a %s engine from model.onnx (seconds to minutes): %s; to skip the build, "
                "export with plop-export --tensorrt on this machine", self.precision, why)
            data = build_plan(self.bundle.model_bytes, self.input_specs, precision=self.precision,
                              max_batch=self.max_batch, max_neighbours=self.bundle.config.max_neighbours)
            self.plan_source = f"built {self.precision} from model.onnx: {why}"
        return self.poly.EngineFromBytes(data)()

    def activate_impl(self) -> None:
        try:
            self.runner = self.poly.TrtRunner(self._engine())
            self.runner.activate()
        except PlopError:  # a bad plan (IntegrityError, ManifestError) or a build failure says so itself
            raise
        except Exception as exc:
            raise EngineError(f"tensorrt could not start bundle {self.bundle.path}: {exc}") from exc

    def deactivate_impl(self) -> None:
        if self.runner is not None:
            self.runner.deactivate()
        self.runner = None

    def infer_impl(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        try:
            out = self.runner.infer({k: np.ascontiguousarray(v) for k, v in feeds.items()}, check_inputs=False)
            return {name: np.array(out[name], copy=True) for name in self.bundle.output_names}
        except Exception as exc:
            raise EngineError(f"tensorrt inference failed: {exc}") from exc

    def computes_at(self) -> str | None:
        """The plan's precision (fp16 / bf16 plans compute otherwise than the FP32 / INT8 graph the export verified)."""
        return self.precision if self.precision != self.bundle.precision else None

    def describe(self) -> dict[str, Any]:
        return {"engine": self.name, "version": self.trt.__version__, "precision": self.precision,
                "max_batch": self.max_batch, "plan": self.plan_source}
