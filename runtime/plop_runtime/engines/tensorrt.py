"""TensorRT runner through Polygraphy, for vehicles with an NVIDIA GPU (optional).

Needs ``tensorrt`` and ``polygraphy`` (and a CUDA GPU). The network is parsed from the verified
bytes (``NetworkFromOnnxBytes``), built with one optimisation profile covering batch
1..``max_batch`` and neighbours 1..config.max_neighbours (opt: batch 1, the configured N), and
run with Polygraphy's ``TrtRunner``. ``precision``: "fp32" (default), "tf32", "fp16" or "bf16"
builder flags; an INT8 (QDQ) bundle builds as INT8 whatever the flag. Engine building takes
seconds to minutes; ``engine_cache`` (a folder) keeps the serialised plan, keyed by model sha256
and TensorRT version. Bundles with external tensor data are not supported by this runner.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..bundle import Bundle, sha256_hex
from ..errors import EngineError, EngineUnavailableError
from .base import Runner

PRECISIONS = ("fp32", "tf32", "fp16", "bf16")


def _import_trt():
    try:
        import tensorrt
        from polygraphy.backend import trt as poly_trt
    except ImportError as exc:
        raise EngineUnavailableError(f"engine 'tensorrt' needs the tensorrt and polygraphy packages and an NVIDIA "
                                     f"GPU ({exc}): pip install plop-runtime[tensorrt]") from None
    return tensorrt, poly_trt


class TensorRtRunner(Runner):
    """TensorRT via Polygraphy. See the module docstring for the options."""

    name = "tensorrt"

    def __init__(self, bundle: Bundle, threads: int = 2, precision: str = "fp32", max_batch: int = 1,
                 engine_cache: str | Path | None = None) -> None:
        super().__init__(bundle, threads)
        self.trt, self.poly = _import_trt()
        if precision not in PRECISIONS:
            raise EngineError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
        if bundle.external_data:
            raise EngineError("the tensorrt runner does not take bundles with external tensor data; re-export "
                              "the bundle as a single model.onnx")
        self.precision = precision
        self.max_batch = int(max_batch)
        self.engine_cache = None if engine_cache is None else Path(engine_cache)
        self.dim_bounds = {"batch": (1, self.max_batch), "neighbours": (1, bundle.config.max_neighbours)}
        self.runner = None

    def _profile(self):
        profile = self.poly.Profile()
        opt_size = {"batch": 1, "neighbours": self.bundle.config.max_neighbours}
        for spec in self.input_specs:
            lo, opt, hi = [], [], []
            for d in spec.shape:
                if isinstance(d, int):
                    lo.append(d), opt.append(d), hi.append(d)
                else:
                    a, b = self.dim_bounds[str(d)]
                    lo.append(a), opt.append(opt_size[str(d)]), hi.append(b)
            profile.add(spec.name, min=tuple(lo), opt=tuple(opt), max=tuple(hi))
        return profile

    def _engine(self):
        poly = self.poly
        plan_path = None
        if self.engine_cache is not None:
            tag = sha256_hex(f"{self.precision}-{self.max_batch}".encode())[:8]
            plan_path = self.engine_cache / f"{self.bundle.sha256[:16]}-trt{self.trt.__version__}-{tag}.plan"
            if plan_path.is_file():
                return poly.EngineFromBytes(plan_path.read_bytes())()
        network = poly.NetworkFromOnnxBytes(self.bundle.model_bytes)
        flags = {p: True for p in ("tf32", "fp16", "bf16") if p == self.precision}
        config = poly.CreateConfig(profiles=[self._profile()], int8=self.bundle.precision == "int8", **flags)
        engine = poly.EngineFromNetwork(network, config=config)()
        if plan_path is not None:
            plan_path.parent.mkdir(parents=True, exist_ok=True)
            plan_path.write_bytes(bytes(engine.serialize()))
        return engine

    def activate_impl(self) -> None:
        try:
            self.runner = self.poly.TrtRunner(self._engine())
            self.runner.activate()
        except EngineError:
            raise
        except Exception as exc:
            raise EngineError(f"tensorrt could not build bundle {self.bundle.path}: {exc}") from exc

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

    def describe(self) -> dict[str, Any]:
        return {"engine": self.name, "version": self.trt.__version__, "precision": self.precision,
                "max_batch": self.max_batch}
