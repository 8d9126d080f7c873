"""OpenVINO CPU runner (optional extra: ``pip install plop-runtime[openvino]``).

The model is read from the verified bytes (``Core.read_model`` on a BytesIO), its dynamic axes
are bounded (batch 1..``max_batch``, neighbours 1..config.max_neighbours: bounded shapes let the
CPU plugin pre-allocate) and it is compiled for CPU with ``INFERENCE_NUM_THREADS = threads``,
``PERFORMANCE_HINT = LATENCY`` and one stream. ``precision_hint``: "f32" (default, the FP32 parity
the bundle was verified at; OpenVINO would otherwise pick BF16 by itself on CPUs with AMX) or
"bf16" (several times faster on AMX CPUs, less accurate; also applies to the float parts of an
INT8 bundle). ``cache_dir``: OpenVINO's compiled-model cache folder (None: no cache).

A bundle with external tensor data is materialised from the verified bytes into a private
temporary folder first (OpenVINO's ONNX reader cannot take external data from memory).
"""

from __future__ import annotations

import io
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..bundle import Bundle
from ..errors import EngineError, EngineUnavailableError
from .base import Runner

PRECISION_HINTS = ("f32", "bf16")


def _import_openvino():
    try:
        import openvino
    except ImportError:
        raise EngineUnavailableError("engine 'openvino' needs the openvino package: "
                                     "pip install plop-runtime[openvino]") from None
    return openvino


class OpenVinoRunner(Runner):
    """OpenVINO on CPU. See the module docstring for the options."""

    name = "openvino"

    def __init__(self, bundle: Bundle, threads: int = 2, precision_hint: str = "f32",
                 cache_dir: str | Path | None = None, max_batch: int = 1, device: str = "CPU") -> None:
        super().__init__(bundle, threads)
        self.ov = _import_openvino()
        hint = str(precision_hint).lower().replace("fp", "f")
        if hint not in PRECISION_HINTS:
            raise EngineError(f"precision_hint must be one of {list(PRECISION_HINTS)}, got {precision_hint!r}")
        if not isinstance(max_batch, int) or max_batch < 1:
            raise EngineError(f"max_batch must be an integer >= 1, got {max_batch!r}")
        self.precision_hint = hint
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.device = device
        self.max_batch = max_batch
        self.dim_bounds = {"batch": (1, max_batch), "neighbours": (1, bundle.config.max_neighbours)}
        self.compiled = None
        self.request = None

    def _read_model(self, core):
        if not self.bundle.external_data:
            return core.read_model(io.BytesIO(self.bundle.model_bytes))
        with tempfile.TemporaryDirectory(prefix="plop-ov-") as tmp:
            root = Path(tmp)
            (root / "model.onnx").write_bytes(self.bundle.model_bytes)
            for location, data in self.bundle.external_data.items():
                target = root / location
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(data)
            model = core.read_model(str(root / "model.onnx"))
            # Constants are copied into the ov.Model when read, so the folder can go.
            return model

    def activate_impl(self) -> None:
        ov = self.ov
        try:
            core = ov.Core()
            if self.cache_dir is not None:
                self.cache_dir.mkdir(parents=True, exist_ok=True)
                core.set_property({"CACHE_DIR": str(self.cache_dir)})
            model = self._read_model(core)
            shapes = {}
            for spec in self.input_specs:
                dims = []
                for d in spec.shape:
                    if isinstance(d, int):
                        dims.append(ov.Dimension(d))
                    else:
                        lo, hi = self.dim_bounds[str(d)]
                        dims.append(ov.Dimension(lo, -1 if hi is None else hi))
                shapes[spec.name] = ov.PartialShape(dims)
            model.reshape(shapes)
            config = {"INFERENCE_NUM_THREADS": self.threads, "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1,
                      "INFERENCE_PRECISION_HINT": self.precision_hint}
            self.compiled = core.compile_model(model, self.device, config)
            self.request = self.compiled.create_infer_request()
        except EngineError:
            raise
        except Exception as exc:
            raise EngineError(f"openvino could not compile bundle {self.bundle.path} "
                              f"({self.bundle.sha256[:12]}): {exc}") from exc
        self._outputs = []
        for out in self.compiled.outputs:
            names = out.get_names()
            match = [n for n in self.bundle.output_names if n in names]
            if not match:
                raise EngineError(f"openvino output {sorted(names)} is none of the declared {list(self.bundle.output_names)}")
            self._outputs.append((match[0], out))

    def deactivate_impl(self) -> None:
        self.request = None
        self.compiled = None

    def infer_impl(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        try:
            # share_inputs: OpenVINO reads the feeds where they are for this synchronous call instead of
            # copying them into its own tensors first (2 MB at the paper preset; 0.1 ms a call measured).
            result = self.request.infer({k: np.ascontiguousarray(v) for k, v in feeds.items()}, share_inputs=True)
            # The request reuses its output tensors: copy out, the caller keeps these.
            return {name: np.array(result[port], copy=True) for name, port in self._outputs}
        except Exception as exc:
            raise EngineError(f"openvino inference failed: {exc}") from exc

    def kernel_report(self, feeds: Mapping[str, np.ndarray] | None = None) -> dict[str, Any]:
        """What OpenVINO compiled for this bundle, read from the compiled model's runtime graph
        (:func:`plop_runtime.tools.engine_kernels.openvino_report`; nothing is run, ``feeds`` unused)."""
        from ..tools.engine_kernels import bundle_expectations, openvino_report

        if self.compiled is None:
            raise EngineError("the kernel report needs an active openvino runner (call activate() first)")
        report = openvino_report(self.compiled, **bundle_expectations(self.bundle, self.name))
        report["precision_hint"] = self.precision_hint
        return report

    def computes_at(self) -> str | None:
        return "bf16" if self.precision_hint == "bf16" else None

    def describe(self) -> dict[str, Any]:
        return {"engine": self.name, "version": self.ov.__version__, "threads": self.threads,
                "precision_hint": self.precision_hint, "device": self.device,
                "cache_dir": str(self.cache_dir) if self.cache_dir else None}
