"""The PyTorch reference as a runtime engine, for like-for-like benchmarks (``plop-bench --vs-torch``).

It implements the runtime's Runner interface, so the same Predictor (preprocessing, sampling, health)
runs around it and only the engine differs. The checkpoint is pruned to the bundle's outputs with
the exporter's own pruner: the reference computes exactly what the bundle computes.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from plop_deploy.checkpoint import load_checkpoint
from plop_runtime.bundle import Bundle
from plop_runtime.engines.base import Runner
from plop_runtime.errors import EngineError

from .prune import prune


class TorchRunner(Runner):
    """PyTorch eager FP32, or torch.compile under BF16 autocast (``compile_bf16=True``)."""

    def __init__(self, bundle: Bundle, checkpoint: str, threads: int = 2, compile_bf16: bool = False) -> None:
        super().__init__(bundle, threads=threads)
        self.checkpoint = checkpoint
        self.compile_bf16 = compile_bf16
        self.name = "torch-compile-bf16" if compile_bf16 else "torch-eager"
        self._fn = None

    def activate_impl(self) -> None:
        torch.set_num_threads(self.threads)
        model, _ = load_checkpoint(self.checkpoint)
        if model.config != self.bundle.config:
            raise EngineError(f"checkpoint {self.checkpoint} has config {model.config.name!r}, the bundle was exported "
                              f"from {self.bundle.config.name!r}; pass the bundle's source checkpoint")
        pruned = prune(model.eval(), keep=self.bundle.output_names, measure=False)
        module = pruned.module.eval()
        self._inputs = pruned.inputs
        self._outputs = pruned.outputs
        if self.compile_bf16:
            compiled = torch.compile(module)

            def fn(*args: torch.Tensor):
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    return compiled(*args)
        else:
            fn = module
        self._fn = fn

    def infer_impl(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        with torch.inference_mode():
            result = self._fn(*(torch.from_numpy(feeds[n]) for n in self._inputs))
        return {n: r.float().numpy() for n, r in zip(self._outputs, result)}

    def deactivate_impl(self) -> None:
        self._fn = None

    def describe(self) -> dict[str, Any]:
        return {"engine": self.name, "threads": self.threads, "torch": torch.__version__,
                "checkpoint": str(self.checkpoint)}
