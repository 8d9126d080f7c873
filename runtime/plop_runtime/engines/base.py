"""The runner interface every engine implements (in the spirit of Polygraphy's BaseRunner).

A runner is built from a verified :class:`~plop_runtime.bundle.Bundle`, then::

    with runner:                      # activate() ... deactivate()
        outputs = runner.infer(feeds)  # dict name -> numpy array
        runner.last_inference_time()   # seconds spent in the engine by that call

The public :meth:`Runner.infer` validates the feeds once, for every engine, against the inputs the
bundle declares (missing or unexpected names, dtype, rank, fixed dimensions, and consistent
dynamic axes); subclasses implement :meth:`Runner.infer_impl` only and may assume valid feeds.

The outputs are held to the manifest too: :meth:`Runner.activate` runs one probe inference on
zero feeds (batch 1, one neighbour row) and refuses the graph with an
:class:`~plop_runtime.errors.OutputContractError` when any output's name, dtype or shape differs
from plop.json (a graph exported with another horizon, degree or mode count), or with a
:class:`~plop_runtime.errors.ProbeValueError` when the probe's values fail the per-tick output
checks (NaN weights); every :meth:`Runner.infer` checks the shapes on its result (a few
microseconds). An engine that fails inside ``infer_impl`` with its own exception type is
reported as an :class:`~plop_runtime.errors.EngineError` (nothing else escapes ``infer``).
"""

from __future__ import annotations

import os
import time
from abc import ABC, abstractmethod
from typing import Any, Mapping

import numpy as np

from ..bundle import Bundle, IOSpec
from ..errors import EngineError, FeedError, OutputContractError, PlopError, ProbeValueError

# More intra-op threads than this is a configuration error, not a tuning choice: ONNX Runtime hung
# with threads=1200 and crashed with larger counts. At least 64 so that a small container still
# accepts the usual settings.
MAX_THREADS = max(64, os.cpu_count() or 1)


class Runner(ABC):
    """Base class of the engines.

    Dynamic axes have bounds ``dim_bounds[name] = (min, max or None)``. The neighbour axis has a
    minimum of 1 for every engine: a zero-size neighbour axis crashed ONNX Runtime outright in
    this project's measurements, so a car with nobody around feeds one masked row instead.
    """

    name = "base"

    def __init__(self, bundle: Bundle, threads: int = 2) -> None:
        if not isinstance(threads, int) or isinstance(threads, bool) or not 1 <= threads <= MAX_THREADS:
            raise EngineError(f"threads must be an integer in 1..{MAX_THREADS} (this computer has {os.cpu_count()} "
                              f"logical CPUs), got {threads!r}")
        self.bundle = bundle
        self.threads = threads
        self.input_specs: tuple[IOSpec, ...] = bundle.inputs
        self.output_specs: tuple[IOSpec, ...] = bundle.outputs
        self.dim_bounds: dict[str, tuple[int, int | None]] = {"batch": (1, None), "neighbours": (1, None)}
        self.is_active = False
        self._last_time: float | None = None
        self.self_check_policy = "enforce"  # create_runner sets it; see plop_runtime.selfcheck
        self.self_check = None  # the SelfCheckResult of the last activate()

    # -- lifecycle -------------------------------------------------------------------------------
    def activate(self) -> "Runner":
        """Build the engine session (idempotent) and check its outputs against the manifest. Returns self.

        Raises OutputContractError (and leaves the runner inactive) when the graph's outputs do
        not have the names, dtypes and shapes plop.json declares, and its subclass ProbeValueError
        when the probe's values fail the output checks (a graph whose weights hold NaN).
        """
        if not self.is_active:
            self.activate_impl()
            try:
                feeds = self.probe_feeds()
                outputs = self.probe_impl(feeds)
                self.check_outputs(outputs, feeds, when="at load, on a probe inference")
                self.check_probe_values(outputs)
                self._self_check()
            except BaseException:
                self.deactivate_impl()
                raise
            self.is_active = True
        return self

    def _self_check(self) -> None:
        """The bundle's reference inputs on this engine and CPU against the float outputs it ships
        (:func:`plop_runtime.selfcheck.run_self_check`), as ``self_check_policy`` says."""
        if self.self_check_policy == "off":
            return
        from ..selfcheck import run_self_check

        self.self_check = run_self_check(self, enforce=self.self_check_policy == "enforce")

    def deactivate(self) -> None:
        """Release the session (idempotent)."""
        if self.is_active:
            self.deactivate_impl()
            self.is_active = False

    def __enter__(self) -> "Runner":
        return self.activate()

    def __exit__(self, *exc: object) -> None:
        self.deactivate()

    # -- inference -------------------------------------------------------------------------------
    def infer(self, feeds: Mapping[str, np.ndarray], check: bool = True) -> dict[str, np.ndarray]:
        """Run the graph. feeds: name -> array per the declared inputs. Returns name -> array.

        ``check=False`` skips validation for callers that built the feeds themselves and checked
        them once already (the Predictor does not: validation is cheap next to inference).
        """
        if not self.is_active:
            raise EngineError(f"{self.name} runner is not active; call activate() or use it as a context manager")
        if check:
            self.check_feeds(feeds)
        start = time.perf_counter()
        try:
            outputs = self.infer_impl(feeds)
        except PlopError:
            raise
        except Exception as exc:  # an engine (or a wrapper around one) failing in its own way: typed here
            raise EngineError(f"{self.name} inference failed: {type(exc).__name__}: {exc}; the streaming state is "
                              f"unchanged by it, the next call may be tried") from exc
        self._last_time = time.perf_counter() - start
        self.check_outputs(outputs, feeds)
        return outputs

    def probe_feeds(self) -> dict[str, np.ndarray]:
        """Zero feeds of the declared inputs, every dynamic axis 1 (batch 1, one neighbour row)."""
        return {s.name: np.zeros([d if isinstance(d, int) else 1 for d in s.shape], np.dtype(s.dtype))
                for s in self.input_specs}

    def check_outputs(self, outputs: Mapping[str, Any], feeds: Mapping[str, Any], when: str = "") -> None:
        """Raise OutputContractError listing every output whose name, dtype or shape differs from plop.json.

        Dynamic axes take their sizes from ``feeds`` (batch, neighbours).
        """
        sizes: dict[str, int] = {}
        for spec in self.input_specs:
            value = feeds.get(spec.name)
            for dim, size in zip(spec.shape, getattr(value, "shape", ())):
                if not isinstance(dim, int):
                    sizes.setdefault(str(dim), int(size))
        problems = []
        for spec in self.output_specs:
            value = outputs.get(spec.name) if isinstance(outputs, Mapping) else None
            if not isinstance(value, np.ndarray):
                problems.append(f"{spec.name}: missing" if value is None else
                                f"{spec.name}: a {type(value).__name__}, not an array")
                continue
            expected = tuple(d if isinstance(d, int) else sizes.get(str(d), -1) for d in spec.shape)
            if value.dtype != np.dtype(spec.dtype):
                problems.append(f"{spec.name}: dtype {value.dtype}, plop.json declares {spec.dtype}")
            if value.shape != expected:
                problems.append(f"{spec.name}: shape {list(value.shape)}, plop.json declares {list(spec.shape)} = "
                                f"{list(expected)}")
        if problems:
            raise OutputContractError(f"{self.name}: the graph's outputs do not match plop.json{' ' + when if when else ''}: "
                                      + "; ".join(problems) + "; the model was exported with another configuration "
                                      "than its manifest says: re-export the bundle")

    def check_probe_values(self, outputs: Mapping[str, np.ndarray]) -> None:
        """Raise ProbeValueError when the probe inference's values fail the per-tick output checks.

        The probe feeds are zeros (a stationary ego, one masked neighbour row): a sound graph gives
        finite coefficients, sigma > 0 and mixture weights summing to 1 there, like on any input;
        a graph whose weights were rewritten to NaN (consistently re-hashed and even re-signed)
        gives NaN on every input, and is refused here instead of returning invalid trajectories
        at every tick. Segmentation logits must be finite.
        """
        from ..outputs import check_outputs

        problems = []
        for agent, prefix in (("ego", "ego_"), ("neighbour row", "nbr_")):
            names = [prefix + part for part in ("coef", "sigma", "pi")]
            if not all(n in outputs for n in names):
                continue
            coef, sigma, pi = (outputs[n] for n in names)
            if agent != "ego":  # (B, N, ...) -> (B * N, ...)
                coef, sigma, pi = (x.reshape((-1,) + x.shape[2:]) for x in (coef, sigma, pi))
            _, found = check_outputs(np.ascontiguousarray(coef), np.ascontiguousarray(sigma), np.ascontiguousarray(pi))
            problems += [f"{agent}: {p}" for p in found]
        seg = outputs.get("seg_logits")
        if seg is not None and not np.isfinite(seg).all():
            problems.append(f"seg_logits: {int((~np.isfinite(seg)).sum())} non-finite values")
        if problems:
            raise ProbeValueError(f"{self.name}: the probe inference at load gave invalid outputs ("
                                  + "; ".join(problems) + "); the graph computes no usable trajectory (weights "
                                  "holding NaN or Inf?): refused. Re-export the bundle from a sound checkpoint")

    def last_inference_time(self) -> float | None:
        """Seconds the last :meth:`infer` spent in the engine (None before the first call)."""
        return self._last_time

    def check_feeds(self, feeds: Mapping[str, Any]) -> None:
        """Raise FeedError listing every problem with ``feeds`` (not only the first)."""
        problems: list[str] = []
        if not isinstance(feeds, Mapping):
            raise FeedError(f"feeds must be a dict of name -> numpy array, got {type(feeds).__name__}")
        declared = {s.name: s for s in self.input_specs}
        missing = [n for n in declared if n not in feeds]
        unexpected = sorted(n for n in feeds if n not in declared)
        if missing:
            problems.append(f"missing inputs {missing}")
        if unexpected:
            problems.append(f"unexpected inputs {unexpected} (this {self.bundle.variant} bundle takes {list(declared)})")
        axes: dict[str, tuple[int, str]] = {}
        for name, spec in declared.items():
            if name not in feeds:
                continue
            value = feeds[name]
            if not isinstance(value, np.ndarray):
                problems.append(f"{name}: expected a numpy array, got {type(value).__name__}")
                continue
            if value.dtype != np.dtype(spec.dtype):
                problems.append(f"{name}: dtype {value.dtype}, expected {spec.dtype}")
            if value.ndim != spec.rank:
                problems.append(f"{name}: rank {value.ndim} (shape {list(value.shape)}), expected rank {spec.rank} "
                                f"{list(spec.shape)}")
                continue
            for i, (dim, size) in enumerate(zip(spec.shape, value.shape)):
                if isinstance(dim, int):
                    if size != dim:
                        problems.append(f"{name}: dimension {i} is {size}, expected {dim} (shape {list(value.shape)}, "
                                        f"declared {list(spec.shape)})")
                    continue
                lo, hi = self.dim_bounds.get(str(dim), (0, None))
                if size < lo or (hi is not None and size > hi):
                    what = f"{lo}..{hi}" if hi is not None else f">= {lo}"
                    hint = "; with no neighbour around, feed one row with nbr_mask 0" if dim == "neighbours" and size == 0 else ""
                    problems.append(f"{name}: axis {dim!r} is {size}, {self.name} accepts {what}{hint}")
                seen = axes.get(str(dim))
                if seen is None:
                    axes[str(dim)] = (size, name)
                elif seen[0] != size:
                    problems.append(f"{name}: axis {dim!r} is {size} but {seen[1]} has {seen[0]}")
        if problems:
            raise FeedError(f"{self.name}: feeds do not match the bundle's inputs: " + "; ".join(problems))

    # -- to implement ----------------------------------------------------------------------------
    @abstractmethod
    def activate_impl(self) -> None:
        """Create the session from ``self.bundle.model_bytes`` (never from the path)."""

    @abstractmethod
    def infer_impl(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run on validated feeds; return every declared output by name."""

    def probe_impl(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The load-time probe inference (``infer_impl`` unless an engine must run it differently)."""
        return self.infer_impl(feeds)

    def deactivate_impl(self) -> None:
        """Free the session."""

    def kernel_report(self, feeds: Mapping[str, np.ndarray] | None = None) -> dict[str, Any] | None:
        """What the engine runs for this bundle: the kernel (primitive) and precision of each heavy layer,
        counted (:mod:`plop_runtime.tools.engine_kernels`); None for an engine that does not expose it. Engines that
        must run the graph to know (ONNX Runtime profiles) need ``feeds``."""
        return None

    def computes_at(self) -> str | None:
        """The precision this runner was asked to compute in when it is not the bundle's (None: the bundle's);
        the load-time self-check then reports its figures instead of refusing (plop_runtime.selfcheck)."""
        return None

    def describe(self) -> dict[str, Any]:
        """Engine name, threads and engine-specific settings, for logs and benchmark records."""
        return {"engine": self.name, "threads": self.threads}
