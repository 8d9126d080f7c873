"""The PyTorch reference as a runtime engine: the one torch runner of the project.

:class:`TorchRunner` implements the runtime's Runner interface (``activate`` / ``infer`` /
``deactivate``, ``last_inference_time``), so the same Predictor (preprocessing, sampling, health)
runs around it in ``plop-bench --vs-torch`` and only the engine differs; the verifier wraps the
same class for Polygraphy's Comparator (``verify.polygraphy_runner``). It runs a pruned graph
(``PrunedModel``) in one of :data:`MODES`:

- ``eager``: PyTorch eager FP32, the reference.
- ``compile-bf16``: ``torch.compile`` (Inductor, weights frozen) under BF16 autocast, the neighbour
  axis marked dynamic (``torch._dynamo.mark_dynamic``) so a frame with another neighbour count does
  not recompile; :meth:`TorchRunner.activate` warms it up over every neighbour count
  1..max_neighbours until a full pass compiles nothing new, and reports the compile time and the
  number of graphs compiled separately (``compile_report``).
- ``pt2e-int8``: PyTorch's own INT8 path, the strongest torch peer: ``torch.export`` (neighbour axis
  dynamic), PT2E quantisation with the X86 Inductor quantizer (torchao; static, per-channel
  weights, calibrated on ``calib_feeds``), then ``torch.compile`` with frozen weights, warmed the
  same way. Needs the ``torchao`` package.

Build one from a bundle and its source checkpoint with :meth:`TorchRunner.from_checkpoint` (the
checkpoint is pruned to the bundle's outputs with the exporter's own pruner, so the reference
computes exactly what the bundle computes), or from a ``PrunedModel`` directly.

A mode this machine cannot run fails at :meth:`TorchRunner.activate` (build, compile, warm-up or the
probe inference) with an :class:`~plop_runtime.errors.EngineError` naming the mode and torch's own
message, never with torch's exception. Under BF16 autocast torch runs the LSTM as a oneDNN BF16 RNN
primitive, which oneDNN does not have on a CPU without AVX-512 BF16 (an AVX2-only AMD Zen 3, eager
as well as compiled): there ``compile-bf16`` fails at its first warm-up call with "could not create
a primitive descriptor for the LSTM forward propagation primitive". ``plop-bench`` records such a
peer as skipped, with that reason.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch._dynamo

from plop_runtime import spec
from plop_runtime.bundle import Bundle, GraphIO, IOSpec
from plop_runtime.config import PLOPConfig
from plop_runtime.engines.base import Runner
from plop_runtime.errors import EngineError, EngineUnavailableError, PlopError

from .prune import PrunedModel, prune

MODES = {
    "eager": "PyTorch eager FP32",
    "compile-bf16": "torch.compile (Inductor, frozen weights) under BF16 autocast, dynamic neighbour axis",
    "pt2e-int8": "PT2E static INT8 (X86InductorQuantizer) + torch.compile, dynamic neighbour axis",
}
# plop-bench engine names of the modes.
ENGINE_NAMES = {"torch-eager": "eager", "torch-compile-bf16": "compile-bf16", "torch-pt2e-int8": "pt2e-int8"}
NEIGHBOUR_INPUTS = ("nbr_past", "nbr_mask")  # the inputs whose axis 1 is the neighbour axis


@dataclass(frozen=True)
class GraphSignature(GraphIO):
    """The inputs and outputs a pruned graph declares (what Runner reads from a bundle)."""

    config: PLOPConfig
    variant: str
    inputs: tuple[IOSpec, ...]
    outputs: tuple[IOSpec, ...]
    precision: str = "fp32"
    path: Path = Path("<torch>")

    @staticmethod
    def of(pruned: PrunedModel) -> "GraphSignature":
        def io(names: Sequence[str], outputs: bool) -> tuple[IOSpec, ...]:
            specs = []
            for n in names:
                s = spec.output_spec(n) if outputs else spec.input_spec(n)
                specs.append(IOSpec(n, s.dtype, tuple(spec.resolve_shape(s, pruned.config))))
            return tuple(specs)

        return GraphSignature(pruned.config, pruned.variant, io(pruned.inputs, False), io(pruned.outputs, True))


def _canonical(t: torch.Tensor) -> torch.Tensor:
    """The same memory with C-order strides on every axis.

    The runtime's feeds are views such as ``buffer[None]`` whose size-1 batch axis has stride 0;
    NumPy and torch call that contiguous, but torch.compile guards on the strides, so such a feed
    would recompile the graph at the first real frame (measured: 28 s to 107 s on the first tick).
    """
    strides, step = [], 1
    for size in reversed(t.shape):
        strides.append(step)
        step *= max(int(size), 1)
    strides = tuple(reversed(strides))
    return t if t.stride() == strides else t.as_strided(t.shape, strides)


class TorchRunner(Runner):
    """A pruned PLOP graph in PyTorch, in one of :data:`MODES` (see the module docstring).

    bundle: the bundle this reference stands beside (a ``GraphSignature`` of ``pruned`` when None).
    calib_feeds: batch-1 feed dicts for ``pt2e-int8`` calibration (required there).
    """

    def __init__(self, pruned: PrunedModel, bundle: Bundle | GraphSignature | None = None, *, mode: str = "eager",
                 threads: int = 2, calib_feeds: Sequence[Mapping[str, np.ndarray]] | None = None,
                 name: str | None = None) -> None:
        if mode not in MODES:
            raise EngineError(f"unknown torch mode {mode!r}; choose one of {list(MODES)}")
        super().__init__(bundle if bundle is not None else GraphSignature.of(pruned), threads=threads)
        if tuple(self.bundle.output_names) != tuple(pruned.outputs):
            raise EngineError(f"the pruned graph returns {list(pruned.outputs)}, the bundle declares "
                              f"{list(self.bundle.output_names)}; prune to the bundle's outputs")
        if mode == "pt2e-int8" and not calib_feeds:
            raise EngineError("pt2e-int8 needs calibration feeds (calib_feeds: a few batch-1 feed dicts)")
        self.pruned = pruned
        self.mode = mode
        self.name = name or {"eager": "torch-eager", "compile-bf16": "torch-compile-bf16",
                             "pt2e-int8": "torch-pt2e-int8"}[mode]
        self.calib_feeds = list(calib_feeds or [])
        self.compile_report: dict[str, Any] = {}
        self._fn = None
        self._inputs = tuple(pruned.inputs)
        self._outputs = tuple(pruned.outputs)
        # The float reference or a torch peer at its own precision (BF16, PT2E INT8), not the bundle's graph: its
        # outputs are not the engine's, so the bundle's self-check references are not held against them.
        self.self_check_policy = "off"

    @classmethod
    def from_checkpoint(cls, bundle: Bundle, checkpoint: str | Path, *, mode: str = "eager", threads: int = 2,
                        calib_feeds: Sequence[Mapping[str, np.ndarray]] | None = None) -> "TorchRunner":
        """The bundle's source checkpoint, pruned to the bundle's outputs."""
        from plop_deploy.checkpoint import load_checkpoint

        model, _ = load_checkpoint(checkpoint)
        if model.config != bundle.config:
            raise EngineError(f"checkpoint {checkpoint} has config {model.config.name!r}, the bundle was exported "
                              f"from {bundle.config.name!r}; pass the bundle's source checkpoint")
        pruned = prune(model.eval(), keep=bundle.output_names, measure=False)
        return cls(pruned, bundle, mode=mode, threads=threads, calib_feeds=calib_feeds)

    # -- lifecycle -------------------------------------------------------------------------------
    def activate_impl(self) -> None:
        try:
            self._build()
        except PlopError:
            raise
        except Exception as exc:  # torch's own failure (oneDNN, Dynamo, Inductor): typed, with its message
            raise _cannot_run(self.name, f"building and warming up {MODES[self.mode]}", exc) from exc

    def probe_impl(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        # Runner.activate calls this directly (not through infer, which types engine failures itself).
        try:
            return self.infer_impl(feeds)
        except PlopError:
            raise
        except Exception as exc:
            raise _cannot_run(self.name, f"the load-time probe inference of {MODES[self.mode]}", exc) from exc

    def _build(self) -> None:
        torch.set_num_threads(self.threads)
        module = self.pruned.module.eval()
        if self.mode == "eager":
            self._fn = module
            return
        import torch._inductor.config as inductor_config

        inductor_config.freezing = True  # constant weights: Inductor prepacks them (oneDNN), as the engines do
        torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 64)
        t0 = time.perf_counter()
        if self.mode == "compile-bf16":
            def forward(*args: torch.Tensor):
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    return module(*args)

            self._fn = torch.compile(forward)
            prepare_s = 0.0
        else:
            self._fn, prepare_s = self._pt2e(module)
        self.compile_report = self._warm_up(time.perf_counter() - t0, prepare_s)

    def _pt2e(self, module: torch.nn.Module):
        try:
            from torchao.quantization.pt2e.quantize_pt2e import convert_pt2e, prepare_pt2e
            from torchao.quantization.pt2e.quantizer import x86_inductor_quantizer as xiq
        except ImportError:
            raise EngineUnavailableError("the pt2e-int8 torch peer needs torchao (PT2E quantisation moved there "
                                         "from torch.ao): pip install torchao") from None
        t0 = time.perf_counter()
        example = self._example(max(1, min(2, self.bundle.config.max_neighbours)))
        dynamic = self._dynamic_shapes()
        with torch.no_grad():
            exported = torch.export.export(module, example, dynamic_shapes=dynamic).module()
            quantizer = xiq.X86InductorQuantizer()
            quantizer.set_global(xiq.get_default_x86_inductor_quantization_config())
            prepared = prepare_pt2e(exported, quantizer)
            for feeds in self.calib_feeds:
                prepared(*self._tensors(feeds))
            converted = convert_pt2e(prepared)
        return torch.compile(converted), time.perf_counter() - t0

    def _dynamic_shapes(self):
        if not self.bundle.has_neighbours:
            return None
        dim = torch.export.Dim("neighbours", min=1, max=max(2, self.bundle.config.max_neighbours))
        return tuple({1: dim} if n in NEIGHBOUR_INPUTS else None for n in self._inputs)

    def _example(self, neighbours: int) -> tuple[torch.Tensor, ...]:
        ex = self.pruned.example_inputs(batch=1, neighbours=neighbours)
        return tuple(ex[n] for n in self._inputs)

    def _tensors(self, feeds: Mapping[str, np.ndarray]) -> tuple[torch.Tensor, ...]:
        out = []
        for n in self._inputs:
            t = _canonical(torch.from_numpy(np.ascontiguousarray(feeds[n])))
            if n in NEIGHBOUR_INPUTS and self.mode == "compile-bf16":
                torch._dynamo.mark_dynamic(t, 1)
            out.append(t)
        return tuple(out)

    def _warm_up(self, setup_s: float, prepare_s: float, max_passes: int = 4) -> dict[str, Any]:
        """Run every neighbour count until a whole pass compiles no new graph; time and graphs compiled."""
        from torch._dynamo.utils import counters

        counts = range(1, self.bundle.config.max_neighbours + 1) if self.bundle.has_neighbours else (1,)
        t0 = time.perf_counter()
        graphs = passes = 0
        with torch.inference_mode():
            for passes in range(1, max_passes + 1):
                before = int(counters["stats"]["unique_graphs"])
                for n in counts:
                    self._call(self._example(n))
                new = int(counters["stats"]["unique_graphs"]) - before
                graphs += new
                if new == 0 and passes > 1:
                    break
        stable = passes < max_passes or new == 0
        return {"compile_s": setup_s + time.perf_counter() - t0, "quantise_s": prepare_s, "graphs_compiled": graphs,
                "warm_up_passes": passes, "neighbour_counts": [counts[0], counts[-1]], "stable": stable}

    def _call(self, args: tuple[torch.Tensor, ...]):
        if self.mode == "compile-bf16":
            for n, t in zip(self._inputs, args):
                if n in NEIGHBOUR_INPUTS:
                    torch._dynamo.mark_dynamic(t, 1)
        return self._fn(*args)

    def infer_impl(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        with torch.inference_mode():
            result = self._call(self._tensors(feeds))
        if isinstance(result, dict):
            result = tuple(result[n] for n in self._outputs)
        out = {n: r.float().numpy() for n, r in zip(self._outputs, result)}
        if self.mode == "compile-bf16":
            # Autocast runs the softmax in BF16 (8-bit mantissa): twelve weights then sum to 1 within only
            # ~4e-3, which the runtime's output checks refuse (1e-3). A BF16 deployment renormalises the
            # weights in float32; so does this peer (a few microseconds, inside the timed call).
            for name in ("ego_pi", "nbr_pi"):
                if name in out:
                    out[name] = out[name] / out[name].sum(axis=-1, keepdims=True)
        return out

    def deactivate_impl(self) -> None:
        self._fn = None

    def describe(self) -> dict[str, Any]:
        return {"engine": self.name, "mode": self.mode, "doc": MODES[self.mode], "threads": self.threads,
                "torch": torch.__version__, **({"compile": self.compile_report} if self.compile_report else {})}


def _cannot_run(name: str, stage: str, exc: BaseException) -> EngineError:
    """The EngineError of a torch failure at ``stage``: the type and the first line of the message of its
    root cause (Dynamo and Inductor wrap the kernel's error and append pages of traceback and advice)."""
    root = exc
    while root.__cause__ is not None:
        root = root.__cause__
    what = type(exc).__name__ if root is exc else f"{type(exc).__name__} from {type(root).__name__}"
    first = (str(root).strip().splitlines() or [""])[0].rstrip(".")
    return EngineError(f"{name}: {stage} failed on this machine: {what}: {first}; this torch build cannot run "
                       f"this peer here: use another torch peer (or a CPU with the kernels it needs)")


def torch_runner_for_bench(engine: str, bundle: Bundle, checkpoint: str, threads: int,
                           calib_feeds: Sequence[Mapping[str, np.ndarray]] | None = None) -> TorchRunner:
    """What ``plop-bench --vs-torch`` builds for engine ``torch-eager`` / ``torch-compile-bf16`` / ``torch-pt2e-int8``.

    Every failure is a PlopError: the checkpoint's own (CheckpointError), or an EngineError for torch's.
    """
    if engine not in ENGINE_NAMES:
        raise EngineError(f"unknown torch engine {engine!r}; choose one of {list(ENGINE_NAMES)}")
    try:
        return TorchRunner.from_checkpoint(bundle, checkpoint, mode=ENGINE_NAMES[engine], threads=threads,
                                           calib_feeds=calib_feeds)
    except PlopError:
        raise
    except Exception as exc:
        raise _cannot_run(engine, f"building the peer from {checkpoint}", exc) from exc
