"""Trajectory-prediction metrics (numpy only): the PLOP paper's and the nuScenes prediction benchmark's.

Every metric is computed per agent, then averaged over agents. Inputs for M agents:

    means (M, K, T, 2)  predicted mode means, metres (or coef (M, K, 2, D) via :func:`means_from_coef`)
    pi    (M, K)        mode weights (renormalised to sum 1 where a weighted mean needs it)
    gt    (M, T, 2)     ground truth, same frame and origin as the means
    mask  (M, T)        1 where the ground-truth step exists

Definitions (d_kt = ||mean_k(t) - gt(t)||, over the valid steps only; agents without a valid step
are skipped):

    ADE_k   mean_t d_kt               FDE_k   d_kt at the last valid step
    MSD_k   mean_t d_kt^2             max_k   max_t d_kt
    top-k   the k modes with the highest pi (stable sort; all K modes when k > K, as nuScenes does)
    minADE_k, minFDE_k, minMSD_k      min over the top-k modes
    MR_k    miss rate at ``miss_threshold`` (2 m): the agent is missed when max_t d_kt >= 2 m for
            ALL top-k modes (the nuScenes devkit's code compares ``>=``; its docs say "more than")
    confADE, confFDE                  of the single highest-pi mode (equal to minADE_1, minFDE_1)
    weightFDE                         sum_k pi_k FDE_k
    top1_is_best                      1 when the highest-pi mode is the min-ADE mode (ties: either)
    top_pi, pi_entropy                the highest weight and the entropy of pi (nats)

Calibration treats pi_k as "the probability that mode k is the min-ADE mode":
:meth:`MetricAccumulator.calibration` bins the top mode's weight against how often it is the best
mode (the reliability diagram) and gives the expected calibration error, ECE =
sum_bins (n_bin / n) |accuracy_bin - confidence_bin|, over the top mode and over all K modes.

Missing prediction steps (mask 0) may hold anything, NaN included: they never reach a metric. An
agent marked as *failed* (ground truth but no prediction, see :meth:`MetricAccumulator.add`) is
scored with the given (stationary) prediction for the distance metrics and counts as missed at
every k and as a wrong top mode.

Each ADE/FDE-type metric also exists per axis, suffix ``_x`` / ``_y``, computed the same way on
|dx| and |dy|; the min over modes is taken per axis (the best mode along x need not be the best
along y), the conf and weighted forms use the same mode(s) as their 2-D version.

Agents carry a group, the number of agents in their scene (ego + present neighbours), so any
metric can be split by scene crowding (:meth:`MetricAccumulator.summary_by_group`).

The constant-velocity baseline (:func:`constant_velocity`) is scored with the same definitions
as a one-mode predictor.
"""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import numpy as np

from . import poly
from .errors import InputError

DEFAULT_KS = (1, 5, 10)
MISS_THRESHOLD_M = 2.0
CALIBRATION_BINS = 10
# Bin edges on the number of agents in the scene: 1, 2-3, 4-6, 7-10, 11+.
AGENT_BINS = (1, 2, 4, 7, 11)


def metric_names(ks: Sequence[int] = DEFAULT_KS) -> list[str]:
    """Names :meth:`MetricAccumulator.summary` reports, in table order."""
    names = []
    for k in ks:
        names += [f"minADE_{k}", f"minFDE_{k}", f"minMSD_{k}", f"MR_{k}"]
    names += ["confADE", "confFDE", "weightFDE", "top1_is_best", "top_pi", "pi_entropy"]
    for k in ks:
        names += [f"minADE_{k}_{a}" for a in "xy"] + [f"minFDE_{k}_{a}" for a in "xy"]
    names += [f"{m}_{a}" for m in ("confADE", "confFDE", "weightFDE") for a in "xy"]
    return names


def means_from_coef(coef: np.ndarray, horizon: int, dt: float) -> np.ndarray:
    """Mode means (..., K, T, 2) from polynomial coefficients (..., K, 2, D) at t = dt .. horizon dt."""
    pos = poly.evaluate(coef, poly.time_grid(horizon, dt))  # (..., K, 2, T)
    return np.swapaxes(pos, -1, -2)


def constant_velocity(past: np.ndarray, horizon: int, dt: float, steps: int) -> np.ndarray:
    """Constant-velocity prediction relative to the current position: (M, 1, T, 2).

    past (M, P, 2), last row the current position. The velocity is the mean over the last
    ``steps`` intervals, (past[-1] - past[-1 - steps]) / (steps dt) (fewer when the past is
    shorter): the rule of the model's velocity prior, ``PLOPConfig.cv_steps``, which damps the
    jitter of tracked positions that a last-two-points difference would carry. Steps before a
    track's first sighting are extrapolated back at its observed velocity by the track encoder
    (:func:`plop_runtime.tracks.fill_gaps`), so a newly seen car is not made slow by the window.
    Prediction: v t for t = dt .. horizon dt.
    """
    past = np.asarray(past, np.float64)
    if past.ndim != 3 or past.shape[-1] != 2 or past.shape[1] < 2:
        raise InputError(f"constant_velocity: past must be (M, P >= 2, 2), got {past.shape}")
    if int(steps) < 1:
        raise InputError(f"constant_velocity: steps must be >= 1, got {steps}")
    n = min(int(steps), past.shape[1] - 1)
    velocity = (past[:, -1] - past[:, -1 - n]) / (n * dt)  # (M, 2)
    times = poly.time_grid(horizon, dt)  # (T,)
    return (velocity[:, None, :] * times[:, None])[:, None]  # (M, 1, T, 2)


# Window of the constant-acceleration baseline when the model has no acceleration prior (steps):
# the best of 2..5 on the main job's validation split (0.2 s windows; positions there are exact).
CA_STEPS = 2


def ca_steps(config) -> int:
    """Steps w of the constant-acceleration baseline: the model's ``accel_prior_steps`` (one rule for
    the prior and the baseline), else :data:`CA_STEPS`."""
    return int(getattr(config, "accel_prior_steps", 0) or CA_STEPS)


def constant_acceleration(past: np.ndarray, horizon: int, dt: float, steps: int) -> np.ndarray:
    """Constant-acceleration prediction relative to the current position: (M, 1, T, 2).

    past (M, P, 2), last row the current position. v = (past[-1] - past[-1-w]) / (w dt), the mean
    velocity over the last w steps, a = its change from the w steps before, over w dt (w shrinks to
    (P - 1) // 2 for a shorter past; a past of 2 rows is constant velocity). Prediction:
    v t + a t^2 / 2 for t = dt .. horizon dt: the model's acceleration prior with zero departures.
    """
    past = np.asarray(past, np.float64)
    if past.ndim != 3 or past.shape[-1] != 2 or past.shape[1] < 2:
        raise InputError(f"constant_acceleration: past must be (M, P >= 2, 2), got {past.shape}")
    if int(steps) < 1:
        raise InputError(f"constant_acceleration: steps must be >= 1, got {steps}")
    w = min(int(steps), (past.shape[1] - 1) // 2)
    times = poly.time_grid(horizon, dt)[:, None]  # (T, 1)
    if w < 1:
        return constant_velocity(past, horizon, dt, 1)
    span = w * dt
    recent = past[:, -1] - past[:, -1 - w]  # (M, 2)
    before = past[:, -1 - w] - past[:, -1 - 2 * w]  # (M, 2)
    velocity, accel = recent / span, (recent - before) / (span * span)  # (M, 2)
    return (velocity[:, None, :] * times + 0.5 * accel[:, None, :] * times ** 2)[:, None]  # (M, 1, T, 2)


def _check(means: np.ndarray, pi: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> None:
    ok = means.ndim == 4 and means.shape[-1] == 2
    if ok:
        m, k, t = means.shape[:3]
        ok = pi.shape == (m, k) and gt.shape == (m, t, 2) and mask.shape == (m, t)
    if not ok:
        raise InputError(f"metrics: expected means (M, K, T, 2), pi (M, K), gt (M, T, 2), mask (M, T); got "
                         f"{means.shape}, {pi.shape}, {gt.shape}, {mask.shape}")


def agent_metrics(means: np.ndarray, pi: np.ndarray, gt: np.ndarray, mask: np.ndarray,
                  ks: Sequence[int] = DEFAULT_KS, miss_threshold: float = MISS_THRESHOLD_M,
                  failed: np.ndarray | None = None) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-agent metric values (each (M',)) and the boolean (M,) selecting the M' scored agents.

    failed (M,) bool: agents to count as missed and as a wrong top mode whatever their means.
    """
    values, scored, _ = _agent_metrics(means, pi, gt, mask, ks, miss_threshold, failed)
    return values, scored


def _agent_metrics(means: np.ndarray, pi: np.ndarray, gt: np.ndarray, mask: np.ndarray, ks: Sequence[int],
                   miss_threshold: float, failed: np.ndarray | None
                   ) -> tuple[dict[str, np.ndarray], np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """:func:`agent_metrics` plus, for calibration, the normalised pi (M', K) in mode order and each
    agent's min-ADE mode (M',) (-1 for a failed agent)."""
    means, pi = np.asarray(means, np.float64), np.asarray(pi, np.float64)
    gt, mask = np.asarray(gt, np.float64), np.asarray(mask) > 0.5
    _check(means, pi, gt, mask)
    failed = np.zeros(len(mask), bool) if failed is None else np.asarray(failed, bool).reshape(-1)
    if failed.shape != mask.shape[:1]:
        raise InputError(f"metrics: failed must be (M,) = {mask.shape[:1]}, got {failed.shape}")
    scored = mask.any(-1)  # (M,)
    means, pi, gt, mask, failed = means[scored], pi[scored], gt[scored], mask[scored], failed[scored]
    num_modes, horizon = means.shape[1], means.shape[2]

    valid = mask[:, None, :]  # (M, 1, T)
    target = np.where(mask[..., None], gt, 0.0)[:, None]  # (M, 1, T, 2)
    # A masked step's prediction may be NaN or Inf: zero it so it cannot reach a sum.
    diff = np.where(valid[..., None], means - target, 0.0)  # (M, K, T, 2)
    err = {"": np.linalg.norm(diff, axis=-1), "_x": np.abs(diff[..., 0]), "_y": np.abs(diff[..., 1])}  # (M, K, T)
    count = mask.sum(-1)[:, None]  # (M, 1)
    last = horizon - 1 - np.argmax(mask[:, ::-1], axis=-1)  # (M,) last valid step

    order = np.argsort(-pi, axis=-1, kind="stable")  # (M, K), best first

    def ranked(v: np.ndarray) -> np.ndarray:
        return np.take_along_axis(v, order, axis=1)  # (M, K)

    weight = pi / np.where(pi.sum(-1, keepdims=True) > 0, pi.sum(-1, keepdims=True), 1.0)  # (M, K)
    out: dict[str, np.ndarray] = {}
    per_mode: dict[str, np.ndarray] = {}
    for suffix, e in err.items():
        per_mode["ADE" + suffix] = ranked((e * valid).sum(-1) / count)
        per_mode["FDE" + suffix] = ranked(np.take_along_axis(e, last[:, None, None], axis=2)[..., 0])
    per_mode["MSD"] = ranked((err[""] ** 2 * valid).sum(-1) / count)
    worst = ranked(np.where(valid, err[""], -np.inf).max(-1))  # (M, K)
    for k in ks:
        top = min(int(k), num_modes)
        out[f"minADE_{k}"] = per_mode["ADE"][:, :top].min(1)
        out[f"minFDE_{k}"] = per_mode["FDE"][:, :top].min(1)
        out[f"minMSD_{k}"] = per_mode["MSD"][:, :top].min(1)
        out[f"MR_{k}"] = ((worst[:, :top] >= miss_threshold).all(1) | failed).astype(np.float64)
        for a in "xy":
            out[f"minADE_{k}_{a}"] = per_mode[f"ADE_{a}"][:, :top].min(1)
            out[f"minFDE_{k}_{a}"] = per_mode[f"FDE_{a}"][:, :top].min(1)
    ranked_weight = ranked(weight)
    for suffix in ("", "_x", "_y"):
        out["confADE" + suffix] = per_mode["ADE" + suffix][:, 0]
        out["confFDE" + suffix] = per_mode["FDE" + suffix][:, 0]
        out["weightFDE" + suffix] = (ranked_weight * per_mode["FDE" + suffix]).sum(1)
    ade = per_mode["ADE"]  # (M, K) ranked by pi
    out["top1_is_best"] = ((ade[:, 0] <= ade.min(1)) & ~failed).astype(np.float64)
    out["top_pi"] = ranked_weight[:, 0]
    out["pi_entropy"] = -(weight * np.log(np.where(weight > 0, weight, 1.0))).sum(1)
    best = np.where(failed, -1, np.take_along_axis(order, ade.argmin(1)[:, None], 1)[:, 0])  # (M,)
    return out, scored, (weight, best)


def _bin_label(n: int, bins: Sequence[int]) -> str:
    edges = list(bins)
    for lo, hi in zip(edges, edges[1:]):
        if lo <= n < hi:
            return str(lo) if hi - lo == 1 else f"{lo}-{hi - 1}"
    return f"{edges[-1]}+" if n >= edges[-1] else f"<{edges[0]}"


def group_label_key(label: str) -> int:
    """Sort key of a group label ("1", "2-3", "11+", "<1"): its lower bound."""
    return int(label.strip("<+").split("-")[0])


class MetricAccumulator:
    """Collects per-agent metrics batch by batch; :meth:`merge` joins accumulators (e.g. of shards).

    ``ks`` are the top-k sizes (default 1, 5, 10); give every accumulator of one table the same.
    """

    def __init__(self, ks: Iterable[int] = DEFAULT_KS, miss_threshold: float = MISS_THRESHOLD_M) -> None:
        self.ks = tuple(sorted({int(k) for k in ks}))
        if not self.ks or self.ks[0] < 1:
            raise InputError(f"top-k sizes must be >= 1, got {self.ks}")
        self.miss_threshold = float(miss_threshold)
        self._values: dict[str, list[np.ndarray]] = {name: [] for name in metric_names(self.ks)}
        self._groups: list[np.ndarray] = []
        self._calib: list[tuple[np.ndarray, np.ndarray]] = []  # (pi (M, K), best mode (M,)) per add

    def add(self, means: np.ndarray, pi: np.ndarray, gt: np.ndarray, mask: np.ndarray,
            groups: np.ndarray | None = None, failed: np.ndarray | None = None) -> int:
        """Score M agents (see the module docstring for shapes); returns how many were scored.

        groups (M,) int: number of agents in each agent's scene (any integer label works).
        failed (M,) bool: agents with ground truth but no prediction (counted as missed).
        """
        values, scored, calib = _agent_metrics(means, pi, gt, mask, self.ks, self.miss_threshold, failed)
        self._calib.append(calib)
        groups = np.zeros(len(scored), np.int64) if groups is None else np.asarray(groups, np.int64).reshape(-1)
        if groups.shape != scored.shape:
            raise InputError(f"groups must be (M,) = {scored.shape}, got {groups.shape}")
        for name, v in values.items():
            self._values[name].append(v)
        self._groups.append(groups[scored])
        return int(scored.sum())

    def add_coef(self, coef: np.ndarray, pi: np.ndarray, gt: np.ndarray, mask: np.ndarray, dt: float,
                 groups: np.ndarray | None = None) -> int:
        """As :meth:`add` from coefficients (M, K, 2, D); the horizon is gt's T."""
        return self.add(means_from_coef(coef, np.shape(gt)[1], dt), pi, gt, mask, groups)

    def merge(self, other: "MetricAccumulator") -> "MetricAccumulator":
        if other.ks != self.ks or other.miss_threshold != self.miss_threshold:
            raise InputError(f"cannot merge accumulators with ks {other.ks} / miss {other.miss_threshold} into "
                             f"ks {self.ks} / miss {self.miss_threshold}")
        for name in self._values:
            self._values[name] += other._values[name]
        self._groups += other._groups
        self._calib += other._calib
        return self

    def _column(self, name: str) -> np.ndarray:
        parts = self._values[name]
        return np.concatenate(parts) if parts else np.zeros(0)

    @property
    def count(self) -> int:
        return int(sum(len(g) for g in self._groups))

    def summary(self, select: np.ndarray | None = None) -> dict[str, float]:
        """Mean of every metric over the scored agents (or the ``select`` mask of them), plus ``count``."""
        out: dict[str, float] = {}
        for name in self._values:
            col = self._column(name)
            if select is not None:
                col = col[select]
            out[name] = float(col.mean()) if len(col) else float("nan")
        out["count"] = float(self.count if select is None else int(np.sum(select)))
        return out

    def calibration(self, bins: int = CALIBRATION_BINS) -> dict:
        """pi as the probability of being the min-ADE mode: reliability bins and ECE.

        Returns {"ece_top", "ece_all", "top1_is_best", "count", "bins": [{"lo", "hi", "count",
        "confidence", "accuracy"}]}: the bins are those of the top mode's weight (the reliability
        diagram); ece_all bins every (agent, mode) pair (agents may have different K). NaN where
        nothing was scored.
        """
        parts = [(p, b) for p, b in self._calib if len(p)]
        if not parts:
            return {"ece_top": float("nan"), "ece_all": float("nan"), "top1_is_best": float("nan"), "count": 0,
                    "bins": []}
        hits = [np.arange(p.shape[1])[None, :] == b[:, None] for p, b in parts]  # (M, K) each
        conf_top = np.concatenate([p.max(1) for p, _ in parts])  # (M,)
        hit_top = np.concatenate([h[np.arange(len(p)), p.argmax(1)] for (p, _), h in zip(parts, hits)])
        edges = np.linspace(0.0, 1.0, bins + 1)

        def binned(conf: np.ndarray, correct: np.ndarray) -> tuple[float, list[dict]]:
            idx = np.clip(np.searchsorted(edges, conf, side="right") - 1, 0, bins - 1)
            rows, ece = [], 0.0
            for b in range(bins):
                sel = idx == b
                n = int(sel.sum())
                c = float(conf[sel].mean()) if n else float("nan")
                a = float(correct[sel].mean()) if n else float("nan")
                if n:
                    ece += n / len(conf) * abs(a - c)
                rows.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "count": n, "confidence": c,
                             "accuracy": a})
            return float(ece), rows

        ece_top, rows = binned(conf_top, hit_top.astype(np.float64))
        ece_all, _ = binned(np.concatenate([p.reshape(-1) for p, _ in parts]),
                            np.concatenate([h.reshape(-1) for h in hits]).astype(np.float64))
        return {"ece_top": ece_top, "ece_all": ece_all, "top1_is_best": float(hit_top.mean()), "count": len(conf_top),
                "bins": rows}

    def summary_by_group(self, bins: Sequence[int] | None = AGENT_BINS) -> dict[str, dict[str, float]]:
        """Summaries keyed by agents-in-scene label ("1", "2-3", ...; exact counts when bins is None)."""
        groups = np.concatenate(self._groups) if self._groups else np.zeros(0, np.int64)
        labels = np.array([str(g) if bins is None else _bin_label(int(g), bins) for g in groups])
        ordered = sorted(set(labels.tolist()), key=group_label_key)
        return {label: self.summary(labels == label) for label in ordered}

    def to_dict(self, bins: Sequence[int] | None = AGENT_BINS) -> dict:
        return {"ks": list(self.ks), "miss_threshold_m": self.miss_threshold, "overall": self.summary(),
                "by_agents_in_scene": self.summary_by_group(bins), "calibration": self.calibration()}


def format_table(columns: Mapping[str, Mapping[str, float]], rows: Sequence[str] | None = None,
                 title: str = "", digits: int = 3, row_head: str = "metric") -> str:
    """A fixed-width text table: one column per entry of ``columns`` (e.g. "ego PLOP", "ego CV"),
    one row per name in ``rows`` (default: the keys of the first column). Missing values print "-"."""
    if rows is None:
        rows = list(next(iter(columns.values()), {}).keys())
    heads = list(columns)
    cells = [[_fmt(columns[h].get(r), 0 if r == "count" else digits) for h in heads] for r in rows]
    w0 = max([len(r) for r in rows] + [len(row_head)])
    widths = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h) for i, h in enumerate(heads)]
    lines = [title] if title else []
    lines.append("  ".join([row_head.ljust(w0)] + [h.rjust(w) for h, w in zip(heads, widths)]))
    lines.append("  ".join(["-" * w0] + ["-" * w for w in widths]))
    for r, c in zip(rows, cells):
        lines.append("  ".join([r.ljust(w0)] + [v.rjust(w) for v, w in zip(c, widths)]))
    return "\n".join(lines)


def _fmt(value: float | None, digits: int) -> str:
    if value is None or np.isnan(value):
        return "-"
    return f"{value:.{digits}f}"
