"""The runner interface every engine implements (in the spirit of Polygraphy's BaseRunner).

A runner is built from a verified :class:`~plop_runtime.bundle.Bundle`, then::

    with runner:                      # activate() ... deactivate()
        outputs = runner.infer(feeds)  # dict name -> numpy array
        runner.last_inference_time()   # seconds spent in the engine by that call

The public :meth:`Runner.infer` validates the feeds once, for every engine, against the inputs the
bundle declares (missing or unexpected names, dtype, rank, fixed dimensions, and consistent
dynamic axes); subclasses implement :meth:`Runner.infer_impl` only and may assume valid feeds.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Any, Mapping

import numpy as np

from ..bundle import Bundle, IOSpec
from ..errors import EngineError, FeedError


class Runner(ABC):
    """Base class of the engines.

    Dynamic axes have bounds ``dim_bounds[name] = (min, max or None)``. The neighbour axis has a
    minimum of 1 for every engine: a zero-size neighbour axis crashed ONNX Runtime outright in
    this project's measurements, so a car with nobody around feeds one masked row instead.
    """

    name = "base"

    def __init__(self, bundle: Bundle, threads: int = 2) -> None:
        if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
            raise EngineError(f"threads must be an integer >= 1, got {threads!r}")
        self.bundle = bundle
        self.threads = threads
        self.input_specs: tuple[IOSpec, ...] = bundle.inputs
        self.output_specs: tuple[IOSpec, ...] = bundle.outputs
        self.dim_bounds: dict[str, tuple[int, int | None]] = {"batch": (1, None), "neighbours": (1, None)}
        self.is_active = False
        self._last_time: float | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    def activate(self) -> "Runner":
        """Build the engine session (idempotent). Returns self."""
        if not self.is_active:
            self.activate_impl()
            self.is_active = True
        return self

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
        outputs = self.infer_impl(feeds)
        self._last_time = time.perf_counter() - start
        return outputs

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

    def deactivate_impl(self) -> None:
        """Free the session."""

    def describe(self) -> dict[str, Any]:
        """Engine name, threads and engine-specific settings, for logs and benchmark records."""
        return {"engine": self.name, "threads": self.threads}
