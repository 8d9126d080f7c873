"""What the Predictor returns: per-agent Gaussian mixtures of polynomial trajectories.

Conventions (DESIGN.md): positions in metres in the ego frame at the prediction's time (x forward,
y left); the future time grid is t = dt .. T*dt. A mode's mean is ``origin + poly(t)`` with the
polynomial from ``coef`` (highest power first, no constant term, so the mean starts at
``origin`` at t = 0). The ego's origin is (0, 0); a neighbour's is its current position.
``sigmas`` are per step and per axis (x, y) of the ego frame; the model gives no correlation
between axes or between steps, so the mixture's density at a step is
``sum_k pi_k N(x; mean_kx, sigma_kx^2) N(y; mean_ky, sigma_ky^2)``.

Modes are ranked by ``pi`` (descending, ties kept in the network's order): mode 0 is the most
likely one.

Every tick the Predictor runs :func:`check_outputs` on the raw engine outputs (about 10
microseconds): every value finite, every sigma > 0, pi non-negative and summing to 1 within
:data:`PI_TOLERANCE`. What the caller gets when they fail: the ego's arrays exactly as the
engine gave them, with ``health.usable`` False and the flag ``ego_output_invalid`` (do not use
them); a neighbour that fails is left out of ``Prediction.neighbours`` and counted under
``nbr_output_invalid`` (degraded).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import poly, tick_loops
from .errors import InputError
from .geometry import ego_to_world
from .health import HealthReport

PI_TOLERANCE = 1e-3  # |sum(pi) - 1| allowed (float32 softmax is within 1e-6)
_add, _min, _max = np.add.reduce, np.minimum.reduce, np.maximum.reduce


def check_outputs(coef: np.ndarray, sigma: np.ndarray, pi: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Which of A agents' raw outputs are unusable, and why.

    coef (A, K, 2, D), sigma (A, K, 2, T), pi (A, K). Returns bad (A,) bool and one message per
    failed check (naming the agents' rows). Finiteness is read from min / max reductions (NaN
    propagates through them, an infinity is the min or the max): the all-good case costs a few
    SIMD reductions, and per-agent detail is computed only when one fails.
    """
    a = pi.shape[0]
    if a and _compiled(coef, sigma, pi) and pi.ndim == 2 and pi.shape[1] and coef.size and sigma.size:
        # The fast path compiled: one pass, the same decision as the reductions below (same sums).
        if tick_loops.compiled.check(coef, sigma, pi, pi.shape[1], PI_TOLERANCE):
            return np.zeros(a, bool), []
    elif a:  # the fast path, every tick: ufunc reductions straight, no Python-level wrappers
        sums = _add(pi, axis=-1, dtype=np.float64)  # (A,)
        lo, hi = float(_min(coef, axis=None)), float(_max(coef, axis=None))
        if (-math.inf < lo and hi < math.inf and 0.0 < float(_min(sigma, axis=None))
                and float(_max(sigma, axis=None)) < math.inf and 0.0 <= float(_min(pi, axis=None))
                and 1.0 - PI_TOLERANCE <= float(_min(sums, axis=None))
                and float(_max(sums, axis=None)) <= 1.0 + PI_TOLERANCE):
            return np.zeros(a, bool), []
    with np.errstate(invalid="ignore"):
        flat_c, flat_s = coef.reshape(a, -1), sigma.reshape(a, -1)
        sums = pi.sum(axis=1, dtype=np.float64)
        finite = (np.isfinite(flat_c).all(axis=1) & np.isfinite(flat_s).all(axis=1) & np.isfinite(pi).all(axis=1))
        sigma_ok = (flat_s > 0).all(axis=1)
        pi_ok = (pi >= 0).all(axis=1) & (np.abs(sums - 1.0) <= PI_TOLERANCE)
    bad = ~(finite & sigma_ok & pi_ok)
    problems = []
    for name, ok in (("non-finite values", finite), ("sigma <= 0", sigma_ok | ~finite),
                     (f"pi not a distribution (sum off 1 by more than {PI_TOLERANCE:g} or negative)", pi_ok | ~finite)):
        if not ok.all():
            problems.append(f"{name} in rows {np.flatnonzero(~ok).tolist()}")
    return bad, problems


def _compiled(*arrays: np.ndarray) -> bool:
    """The compiled output loops apply: built, and every array float32 and C-contiguous (the engines' outputs)."""
    return tick_loops.compiled is not None and all(
        isinstance(x, np.ndarray) and x.dtype == np.float32 and x.flags.c_contiguous for x in arrays)


def _times(times: object, what: str = "times") -> np.ndarray:
    try:
        t = np.atleast_1d(np.asarray(times, np.float64))
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a number or an array of numbers (s), got {type(times).__name__}") from None
    if t.ndim != 1 or not np.isfinite(t).all():
        raise InputError(f"{what} must be finite seconds (a number or a 1-D array), got {t.tolist()[:8]}")
    return t


@dataclass(frozen=True)
class AgentPrediction:
    """K ranked modes for one agent.

    coef (K, 2, D) m/s^j; pi (K,) summing to 1; means (K, T, 2) m, absolute ego-frame positions
    on ``times``; sigmas (K, T, 2) m; origin (2,) m, the agent's current ego-frame position;
    times (T,) s. ``agent`` is "ego" or the track id as a string; ``track_id`` / ``cls`` (class
    name) are set for neighbours.
    """

    agent: str
    coef: np.ndarray
    pi: np.ndarray
    means: np.ndarray
    sigmas: np.ndarray
    origin: np.ndarray
    times: np.ndarray
    track_id: int | None = None
    cls: str | None = None

    @property
    def num_modes(self) -> int:
        return int(self.pi.shape[0])

    def _mode(self, mode: object) -> int:
        if isinstance(mode, bool) or not isinstance(mode, (int, np.integer)) or not 0 <= mode < self.num_modes:
            raise InputError(f"mode must be an integer in 0..{self.num_modes - 1}, got {mode!r}")
        return int(mode)

    @property
    def best(self) -> np.ndarray:
        """Mean trajectory of the most likely mode, (T, 2) m."""
        return self.means[0]

    def at(self, times: np.ndarray | float, mode: int | None = None) -> np.ndarray:
        """Mean positions at arbitrary ``times`` (s, from now): (K, len, 2), or (len, 2) for one mode.

        Exact polynomial evaluation, so any time in 0 .. T*dt (and beyond, as an extrapolation).
        """
        t = _times(times)
        coef = self.coef if mode is None else self.coef[self._mode(mode)]
        rel = poly.evaluate(coef, t)  # (K, 2, len) or (2, len)
        return np.swapaxes(rel, -1, -2) + self.origin

    def kinematics(self, times: np.ndarray | float, mode: int = 0) -> dict[str, np.ndarray]:
        """Exact kinematics of one mode at ``times``: each entry (len,).

        x, y (m, absolute ego frame), vx, vy (m/s), ax, ay (m/s^2), speed (m/s), heading (rad,
        0 along ego +x, counter-clockwise), curvature (1/m, positive turning left).
        """
        t = _times(times)
        out = poly.kinematics(self.coef[self._mode(mode)], t)
        out["x"] = out["x"] + self.origin[0]
        out["y"] = out["y"] + self.origin[1]
        return out

    def sample(self, n: int, seed: int | np.random.Generator | None = None) -> np.ndarray:
        """Draw ``n`` trajectories from the mixture: (n, T, 2) m on the time grid.

        Each draw picks a mode with probability pi, then adds independent Gaussian noise per step
        and per axis with that step's sigma (the model's per-step marginals; the draws are not
        temporally smooth). The same integer seed gives the same draws.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= 1_000_000:
            raise InputError(f"n must be an integer in 0..1000000, got {n!r}")
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        p = np.asarray(self.pi, np.float64)
        p = p / p.sum()
        modes = rng.choice(self.num_modes, size=int(n), p=p)  # (n,)
        noise = rng.standard_normal((int(n),) + self.means.shape[1:])  # (n, T, 2)
        return self.means[modes] + self.sigmas[modes] * noise

    def to_world(self, ego_pose: np.ndarray) -> np.ndarray:
        """Mode means in the world frame given the ego's world pose [x, y, yaw]: (K, T, 2) m.

        Only the means move: sigmas stay along the ego-frame axes they were predicted on.
        """
        return ego_to_world(self.means, np.asarray(ego_pose, np.float64))

    def origin_world(self, ego_pose: np.ndarray) -> np.ndarray:
        """The agent's current position in the world frame, (2,) m."""
        return ego_to_world(self.origin, np.asarray(ego_pose, np.float64))

    def to_dict(self, decimals: int = 4) -> dict[str, Any]:
        """JSON-ready form: ranked probabilities and mean trajectories."""
        return {"agent": self.agent, "track_id": self.track_id, "class": self.cls,
                "origin": np.round(self.origin, decimals).tolist(),
                "probabilities": np.round(self.pi, 6).tolist(),
                "prediction": np.round(self.means, decimals).tolist()}


@dataclass(frozen=True)
class Prediction:
    """One tick's result.

    ego: the ego's modes for ``command``; neighbours: the real neighbours only (masked rows
    dropped, and rows whose outputs failed :func:`check_outputs`), nearest first as the
    preprocessing ordered them; seg: (H, W) uint8 class ids over config.seg_classes at the
    model's image size, or None when the bundle has no segmentation; health: what was degraded
    and how long it took (``health.ok``: safe to use; ``health.usable`` False: the ego arrays
    failed the output checks and must not be used); timestamp: s, of the newest frame.
    """

    ego: AgentPrediction
    neighbours: list[AgentPrediction]
    seg: np.ndarray | None
    health: HealthReport
    command: str
    timestamp: float
    times: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

    def target_point(self, horizon_s: float = 1.0) -> np.ndarray:
        """The ego-frame point ``horizon_s`` ahead on the most likely ego mode, (2,) m.

        This is what the paper's controller tracks; the ego output already corresponds to the
        command the prediction was made with.
        """
        if isinstance(horizon_s, bool) or not isinstance(horizon_s, (int, float, np.integer, np.floating)):
            raise InputError(f"horizon_s must be a number of seconds, got {type(horizon_s).__name__} {horizon_s!r}")
        return self.ego.at(float(horizon_s), mode=0)[0]

    def agents(self) -> list[AgentPrediction]:
        return [self.ego] + list(self.neighbours)

    def to_dict(self, decimals: int = 4) -> dict[str, Any]:
        return {"timestamp": self.timestamp, "command": self.command,
                "agents": [a.to_dict(decimals) for a in self.agents()], "health": self.health.to_dict()}


def rank_modes(pi: np.ndarray) -> np.ndarray:
    """Indices sorting modes by descending pi along the last axis, stable for ties."""
    return np.argsort(-pi, axis=-1, kind="stable")


class OutputDecoder:
    """Turns raw engine outputs into :class:`AgentPrediction` objects, vectorised over agents.

    The position basis on the time grid is computed once; every call evaluates all agents' modes
    with one matrix product.
    """

    def __init__(self, horizon: int, dt: float, degree: int) -> None:
        self.times = poly.time_grid(horizon, dt)  # (T,)
        self.basis = poly.basis(self.times, degree)  # (T, D)
        self._basis_t = np.ascontiguousarray(self.basis.T)  # (D, T)

    def decode(self, coef: np.ndarray, sigma: np.ndarray, pi: np.ndarray, origins: np.ndarray) -> tuple:
        """Rank and evaluate A agents at once.

        coef (A, K, 2, D), sigma (A, K, 2, T), pi (A, K), origins (A, 2).
        Returns ranked coef (A, K, 2, D), pi (A, K), means (A, K, T, 2), sigmas (A, K, T, 2), float64.
        A mean is ``((c_0 b_0 + c_1 b_1) + ...) + origin`` with products and sums in that order (not a
        BLAS product, whose order is the library's): compiled (``plop_runtime/_tick.c``) for
        float32 outputs, NumPy otherwise, the same bits either way.
        """
        origins = np.asarray(origins, np.float64)
        if _compiled(coef, sigma, pi) and coef.ndim == 4 and coef.shape[2] == 2 and sigma.ndim == 4 and coef.shape[1]:
            a, k, _, d = coef.shape
            t = self._basis_t.shape[1]
            if sigma.shape == (a, k, 2, t) and pi.shape == (a, k) and origins.shape == (a, 2) and d == self._basis_t.shape[0]:
                out = (np.empty((a, k, 2, d)), np.empty((a, k)), np.empty((a, k, t, 2)), np.empty((a, k, t, 2)))
                tick_loops.compiled.decode(coef, sigma, pi, np.ascontiguousarray(origins), self._basis_t, a, k, d, t, *out)
                return out
        order = rank_modes(pi)  # (A, K)
        rows = np.arange(order.shape[0])[:, None]  # (A, 1)
        # Gather, then widen: the same values as widening first, on the ranked copy only.
        coef = np.asarray(coef)[rows, order].astype(np.float64)  # (A, K, 2, D)
        sigma = np.asarray(sigma)[rows, order].astype(np.float64)  # (A, K, 2, T)
        pi = np.asarray(pi)[rows, order].astype(np.float64)  # (A, K)
        basis = self._basis_t  # (D, T)
        rel = coef[..., 0, None] * basis[0]  # (A, K, 2, T)
        for j in range(1, basis.shape[0]):
            rel = rel + coef[..., j, None] * basis[j]
        means = np.swapaxes(rel, -1, -2) + origins[:, None, None, :]  # (A, K, T, 2)
        sigmas = np.swapaxes(sigma, -1, -2)  # (A, K, T, 2)
        return coef, pi, means, sigmas

    def agents(self, coef: np.ndarray, sigma: np.ndarray, pi: np.ndarray, origins: np.ndarray, names: list[str],
               track_ids: list[int | None] | None = None, classes: list[str | None] | None = None
               ) -> list[AgentPrediction]:
        if len(names) == 0:
            return []
        origins = np.array(origins, np.float64).reshape(-1, 2)  # (A, 2) a copy: each agent keeps a row of it
        coef, pi, means, sigmas = self.decode(coef, sigma, pi, origins)
        track_ids = track_ids or [None] * len(names)
        classes = classes or [None] * len(names)
        return [AgentPrediction(names[a], coef[a], pi[a], means[a], sigmas[a], origins[a], self.times, track_ids[a],
                                classes[a]) for a in range(len(names))]


def seg_classes(seg_logits: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Class-id mask (H, W) uint8 from logits (C, H, W); ``out`` is reused when given.

    np.argmax's answer (first maximum; a NaN counts as the maximum): compiled where the runtime was
    built with its tick loops (``plop_runtime/_tick.c``: one contiguous pass per class plane,
    0.1-0.2 ms at 224 x 400 against NumPy's strided 1.5-2 ms), NumPy otherwise.
    """
    logits = np.asarray(seg_logits)
    compiled = (tick_loops.compiled is not None and logits.dtype == np.float32 and logits.ndim == 3
                and 1 <= logits.shape[0] <= 256 and logits[0].size > 0)
    if compiled and (out is None or (out.shape == logits.shape[1:] and out.dtype == np.uint8 and out.flags.c_contiguous)):
        if out is None:
            out = np.empty(logits.shape[1:], np.uint8)  # (H, W)
        tick_loops.compiled.argmax(out, np.ascontiguousarray(logits), logits.shape[0])
        return out
    ids = np.argmax(logits, axis=0)  # (H, W)
    if out is None or out.shape != ids.shape:
        return ids.astype(np.uint8)
    np.copyto(out, ids, casting="unsafe")
    return out
