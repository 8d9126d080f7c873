"""``engine="auto"``: pick the fastest installed CPU engine for this machine and bundle by a short trial.

Every installed candidate (ONNX Runtime, OpenVINO; TensorRT only where asked for, it needs a GPU)
is built from the bundle's verified bytes, warmed up and timed on the same feeds for a few
inferences (the median of ``runs`` after ``warmup``); the fastest is kept active and returned, the
others are released. Why: the winner depends on the CPU and on the bundle (OpenVINO runs unsigned
INT8 convolutions on AMX tiles and was 4-9x faster than ONNX Runtime on an AMX Xeon; on an AMD EPYC
without AMX the two landed within 1.0-1.45x, either way round), so a fixed rule would be wrong on
some machines, and a trial of a few inferences costs about a second at the paper preset.

Nothing is written anywhere (in particular not into the bundle): the choice is made again at every
start and returned as an :class:`EngineChoice` that says what was picked and why. The trial feeds
are synthetic (deterministic, declared shapes, one neighbour row): engine speed does not depend on
the values.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..bundle import Bundle
from ..errors import EngineError, EngineUnavailableError, SelfCheckError
from .base import Runner
from ..verdicts import auto_candidates

DEFAULT_CANDIDATES = ("openvino", "onnxruntime")  # CPU engines, in the order tried


@dataclass
class EngineChoice:
    """What ``engine="auto"`` picked: the engine, the measured median ms of every candidate, and why."""

    engine: str
    timings_ms: dict[str, float]
    skipped: dict[str, str] = field(default_factory=dict)
    runner: Runner | None = None

    @property
    def reason(self) -> str:
        ranked = sorted(self.timings_ms.items(), key=lambda kv: kv[1])
        text = ", ".join(f"{name} {ms:.2f} ms" for name, ms in ranked)
        why = f"fastest in a measured trial on this CPU ({text}, median per inference)"
        if len(ranked) == 1:
            why = f"the only engine that ran ({text})"
        if self.skipped:
            why += "; not tried: " + ", ".join(f"{k} ({v})" for k, v in self.skipped.items())
        return why

    def to_dict(self) -> dict[str, Any]:
        return {"engine": self.engine, "timings_ms": self.timings_ms, "skipped": self.skipped, "reason": self.reason}


def trial_feeds(bundle: Bundle, seed: int = 0) -> dict[str, np.ndarray]:
    """Deterministic feeds of the bundle's declared shapes: batch 1, one neighbour row (mask 1)."""
    rng = np.random.default_rng(seed)
    feeds = {}
    for spec in bundle.inputs:
        shape = tuple(d if isinstance(d, int) else 1 for d in spec.shape)
        dtype = np.dtype(spec.dtype)
        if dtype.kind in "iu":
            feeds[spec.name] = np.zeros(shape, dtype)
        elif spec.name.endswith("mask"):
            feeds[spec.name] = np.ones(shape, dtype)
        else:
            feeds[spec.name] = rng.standard_normal(shape).astype(dtype)
    return feeds


def _median_ms(runner: Runner, feeds: dict[str, np.ndarray], warmup: int, runs: int, budget_s: float) -> float:
    for _ in range(warmup):
        runner.infer(feeds, check=False)
    times = []
    end = time.perf_counter() + budget_s
    for _ in range(runs):
        runner.infer(feeds, check=False)
        times.append(runner.last_inference_time())
        if time.perf_counter() > end:
            break
    return 1e3 * float(np.median(times))


def choose_engine(bundle: Bundle, threads: int = 2, candidates: Sequence[str] = DEFAULT_CANDIDATES, *,
                  warmup: int = 2, runs: int = 5, budget_s: float = 2.0,
                  options: dict[str, dict[str, Any]] | None = None, self_check: str = "enforce") -> EngineChoice:
    """Time each installed candidate on ``bundle``; return the choice with the winner's runner active.

    Only the candidates the bundle's export verified and passed are tried when its manifest records
    verdicts (:func:`plop_runtime.verdicts.auto_candidates`); a candidate whose load-time
    self-check fails on this CPU (:mod:`plop_runtime.selfcheck`) is skipped with the figure that failed.

    options: per-engine runner options (e.g. ``{"onnxruntime": {"spinning": False}}``).
    budget_s: the most time spent timing one engine (after its warm-up). Raises
    EngineUnavailableError when no candidate is installed or none could run the bundle.
    """
    from . import create_runner

    if isinstance(candidates, str) or not candidates:
        raise EngineError(f"candidates must be a non-empty sequence of engine names, got {candidates!r}")
    if "auto" in candidates:
        raise EngineError("'auto' cannot be its own candidate")
    feeds = trial_feeds(bundle)
    timings: dict[str, float] = {}
    candidates, skipped = auto_candidates(bundle.manifest, candidates)
    best: tuple[float, str, Runner] | None = None
    for name in candidates:
        try:
            runner = create_runner(name, bundle, threads=threads, self_check=self_check, **(options or {}).get(name, {}))
            runner.activate()
        except EngineUnavailableError as exc:
            skipped[name] = str(exc).split(":")[-1].strip() or "not installed"
            continue
        except SelfCheckError as exc:
            skipped[name] = f"failed the load-time self-check on this CPU: {exc}"[:400]
            continue
        except EngineError as exc:
            skipped[name] = f"could not build: {exc}"[:200]
            continue
        try:
            ms = _median_ms(runner, feeds, warmup, runs, budget_s)
        except EngineError as exc:
            runner.deactivate()
            skipped[name] = f"failed the trial: {exc}"[:200]
            continue
        timings[name] = ms
        if best is None or ms < best[0]:
            if best is not None:
                best[2].deactivate()
            best = (ms, name, runner)
        else:
            runner.deactivate()
    if best is None:
        raise EngineUnavailableError(f"engine='auto' found no engine that runs bundle {bundle.path}: "
                                     + "; ".join(f"{k}: {v}" for k, v in skipped.items())
                                     + ". Install one (pip install plop-runtime[openvino]) or name an engine")
    return EngineChoice(engine=best[1], timings_ms=timings, skipped=skipped, runner=best[2])
