"""Metrics on torch batches: the numpy definitions of ``plop_runtime.metrics`` fed from the model's outputs.

:class:`TrajectoryEvaluator` keeps four accumulators, ego and neighbours, each for the model and
for the constant-velocity and constant-acceleration baselines, so every report carries the
baselines beside the model.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import torch

from plop_runtime.config import PLOPConfig
from plop_runtime.metrics import (AGENT_BINS, DEFAULT_KS, MISS_THRESHOLD_M, MetricAccumulator,
                                  agent_metrics, ca_steps, constant_acceleration, constant_velocity, format_table,
                                  group_label_key, means_from_coef, metric_names)

from .data.situations import CA_MISS_FDE, STRATA, stratum_mask

__all__ = ["AGENT_BINS", "DEFAULT_KS", "MISS_THRESHOLD_M", "MetricAccumulator",
           "TrajectoryEvaluator", "agent_metrics", "constant_acceleration", "constant_velocity", "default_ks", "format_table", "group_label_key",
           "means_from_coef", "metric_names"]

# The rows of the headline table (the rest stay in the JSON report).
HEADLINE = ("minADE_1", "minFDE_1", "MR_1", "minADE_5", "minFDE_5", "MR_5", "minADE_10", "minFDE_10", "MR_10",
            "minADE_{K}", "minFDE_{K}", "minMSD_{K}", "MR_{K}", "confADE", "confFDE", "weightFDE",
            "top1_is_best", "top_pi", "pi_entropy", "ECE_top",
            "minADE_{K}_x", "minADE_{K}_y", "minFDE_{K}_x", "minFDE_{K}_y", "count")


# Strata every agent falls in by the constant-acceleration baseline: where it misses and where it is right.
CA_STRATA = ("ca_miss", "ca_right")


def ca_miss_mask(ca: np.ndarray, gt: np.ndarray, mask: np.ndarray, threshold: float = CA_MISS_FDE) -> np.ndarray:
    """(M,) bool: the constant-acceleration prediction ``ca`` (M, 1, T, 2) ends more than ``threshold`` m
    from the ground truth at the agent's last valid step (agents without a valid step: False)."""
    valid = mask > 0.5  # (M, T)
    has = valid.any(-1)
    last = np.where(has, valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1), 0)  # (M,)
    rows = np.arange(len(gt))
    err = np.linalg.norm(ca[rows, 0, last] - gt[rows, last], axis=-1)  # (M,)
    return has & (err > threshold)


def _ratio(a: float, b: float) -> float:
    """a / b, NaN where b is 0 or either is NaN (a stratum where the baseline is exact: stopped agents)."""
    return a / b if b and a == a and b == b else float("nan")


# The physics baselines scored beside the model: accumulator key and table label.
BASELINES = (("cv", "CV"), ("ca", "CA"))
SOURCES = ("model",) + tuple(src for src, _ in BASELINES)


def default_ks(config: PLOPConfig) -> tuple[int, ...]:
    """Top-k sizes reported: 1, 5, 10 (nuScenes) and K (all modes, the paper's minADE)."""
    return tuple(sorted(set(DEFAULT_KS) | {config.num_modes}))


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy()


class TrajectoryEvaluator:
    """Accumulates ego and neighbour metrics of a model and of the constant-velocity ("cv") and
    constant-acceleration ("ca", :func:`plop_runtime.metrics.constant_acceleration`) baselines.

    Agents in a sample's scene = 1 (ego) + its present neighbours; it is every agent's group.
    """

    def __init__(self, config: PLOPConfig, ks: Iterable[int] | None = None) -> None:
        self.config = config
        self.ks = tuple(ks) if ks is not None else default_ks(config)
        self.acc = {who: {src: MetricAccumulator(self.ks) for src in SOURCES} for who in ("ego", "nbr")}
        self.ego_by_command = {name: {src: MetricAccumulator(self.ks) for src in SOURCES}
                               for name in config.commands}
        # Situation strata (plop_deploy.data.situations): the ego's tags from the samples, and for ego and
        # neighbours alike where the constant-acceleration baseline misses (FDE > 2 m) or not.
        self.by_stratum = {who: {name: {src: MetricAccumulator(self.ks) for src in SOURCES}
                                 for name in (STRATA if who == "ego" else ()) + CA_STRATA}
                           for who in ("ego", "nbr")}

    def add_agents(self, who: str, means: np.ndarray, pi: np.ndarray, gt: np.ndarray, mask: np.ndarray,
                   past: np.ndarray, groups: np.ndarray, failed: np.ndarray | None = None,
                   commands: np.ndarray | None = None, situations: np.ndarray | None = None) -> None:
        """Score M agents of kind ``who`` ("ego" or "nbr") for the model and for each of :data:`BASELINES`.

        means (M, K, T, 2), pi (M, K), gt (M, T, 2), mask (M, T), past (M, P, 2), all relative to
        each agent's current position (the last row of past); groups (M,) agents in the scene;
        failed (M,) bool: agents without a prediction (counted as missed, see plop_runtime.metrics);
        commands (M,) int, ego only: the navigation command, for the per-command breakdown;
        situations (M,) uint8, ego only: the samples' situation bits (plop_deploy.data.situations), for
        the per-stratum breakdown (the CA-miss strata need nothing: they come from the baseline).
        """
        self.acc[who]["model"].add(means, pi, gt, mask, groups, failed)
        horizon, dt = gt.shape[1], self.config.dt
        baseline = {"cv": constant_velocity(past, horizon, dt, self.config.cv_steps),  # (M, 1, T, 2)
                    "ca": constant_acceleration(past, horizon, dt, ca_steps(self.config))}  # (M, 1, T, 2)
        for src, pred in baseline.items():
            self.acc[who][src].add(pred, np.ones((len(pred), 1)), gt, mask, groups)
        failed_m = np.zeros(len(means), bool) if failed is None else np.asarray(failed, bool).reshape(-1)
        strata = {name: ca_miss_mask(baseline["ca"], gt, mask) if name == "ca_miss" else None for name in CA_STRATA}
        strata["ca_right"] = ~strata["ca_miss"] & mask.astype(bool).any(-1)
        if who == "ego" and situations is not None:
            for name in STRATA:
                strata[name] = stratum_mask(situations, name)
        for name, sel in strata.items():
            if sel is not None and sel.any():
                accs = self.by_stratum[who][name]
                accs["model"].add(means[sel], pi[sel], gt[sel], mask[sel], failed=failed_m[sel])
                for src, pred in baseline.items():
                    accs[src].add(pred[sel], np.ones((int(sel.sum()), 1)), gt[sel], mask[sel])
        if who == "ego" and commands is not None:
            commands = np.asarray(commands, np.int64).reshape(-1)
            failed = np.zeros(len(commands), bool) if failed is None else np.asarray(failed, bool).reshape(-1)
            for c, name in enumerate(self.config.commands):
                sel = commands == c
                if sel.any():
                    self.ego_by_command[name]["model"].add(means[sel], pi[sel], gt[sel], mask[sel], failed=failed[sel])
                    for src, pred in baseline.items():
                        self.ego_by_command[name][src].add(pred[sel], np.ones((int(sel.sum()), 1)), gt[sel], mask[sel])

    def add_batch(self, outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> None:
        """outputs: the model's dict; batch: the training batch dict (see plop_deploy.loss.plop_loss)."""
        dt = self.config.dt
        present = _np(batch["nbr_mask"]) > 0.5  # (B, N)
        groups = 1 + present.sum(-1)  # (B,)
        horizon = batch["ego_future"].shape[1]
        ego_past = _np(batch["ego_past"])  # (B, P, 2)
        situations = batch["situation"].cpu().numpy() if "situation" in batch else None
        self.add_agents("ego", means_from_coef(_np(outputs["ego_coef"]), horizon, dt), _np(outputs["ego_pi"]),
                        _np(batch["ego_future"]), _np(batch["ego_future_mask"]),
                        ego_past - ego_past[:, -1:], groups, commands=_np(batch["command"]).astype(np.int64),
                        situations=situations)
        if present.any():
            nbr_past = _np(batch["nbr_past"])[present]  # (M, Pn, 2) absolute ego frame
            self.add_agents("nbr", means_from_coef(_np(outputs["nbr_coef"])[present], horizon, dt),
                            _np(outputs["nbr_pi"])[present], _np(batch["nbr_future"])[present],
                            _np(batch["nbr_future_mask"])[present], nbr_past - nbr_past[:, -1:],
                            np.broadcast_to(groups[:, None], present.shape)[present])

    def summary(self) -> dict:
        """{"ego": {"model": {...}, "cv": {...}, "by_agents_in_scene": {...}}, "nbr": {...}, "ks": [...]}."""
        out: dict = {"ks": list(self.ks), "miss_threshold_m": MISS_THRESHOLD_M, "cv_velocity_steps": self.config.cv_steps,
                     "ca_steps": ca_steps(self.config)}
        for who, accs in self.acc.items():
            calibration = accs["model"].calibration()
            out[who] = {"model": {**accs["model"].summary(), "ECE_top": calibration["ece_top"]},
                        **{src: self._summary(accs[src]) for src, _ in BASELINES}}
            out[who]["by_agents_in_scene"] = {src: acc.summary_by_group() for src, acc in accs.items()}
            out[who]["calibration"] = calibration
        out["ego"]["by_command"] = {name: {src: self._summary(acc) for src, acc in accs.items()}
                                    for name, accs in self.ego_by_command.items() if accs["model"].count}
        for who in ("ego", "nbr"):
            out[who]["by_stratum"] = {name: {src: self._summary(acc) for src, acc in accs.items()}
                                      for name, accs in self.by_stratum[who].items() if accs["model"].count}
        return out

    def strata_table(self, model_name: str = "PLOP") -> str:
        """Per situation stratum: the top mode (confADE) and minADE_K beside CA and CV, and their ratio to CA."""
        k = self.config.num_modes
        parts = []
        for who in ("ego", "nbr"):
            rows = {}
            for name, accs in self.by_stratum[who].items():
                if not accs["model"].count:
                    continue
                m, cv, ca = (accs[src].summary() for src in SOURCES)
                rows[name] = {"count": m["count"], f"{model_name} confADE": m["confADE"], "CA ADE": ca["minADE_1"],
                              "CV ADE": cv["minADE_1"], "confADE / CA": _ratio(m["confADE"], ca["minADE_1"]),
                              f"minADE_{k}": m[f"minADE_{k}"], f"minADE_{k} / CA": _ratio(m[f"minADE_{k}"], ca["minADE_1"]),
                              "MR_1": m["MR_1"], "CA MR": ca["MR_1"]}
            if rows:
                heads = list(next(iter(rows.values())))
                columns = {h: {name: row[h] for name, row in rows.items()} for h in heads}
                parts.append(format_table(columns, list(rows), row_head="stratum",
                                          title=f"{'Ego' if who == 'ego' else 'Neighbours'} by situation (ca_miss: CA "
                                                f"FDE > {CA_MISS_FDE:g} m)"))
        return "\n\n".join(parts)

    @staticmethod
    def _summary(acc: MetricAccumulator) -> dict[str, float]:
        """acc.summary() plus ECE_top (pi of the top mode as the probability that it is the best mode)."""
        return {**acc.summary(), "ECE_top": acc.calibration()["ece_top"]}

    def table(self, model_name: str = "PLOP") -> str:
        """Headline metrics, model beside constant velocity, ego and neighbours; then minADE_K / MR_K by
        number of agents in the scene."""
        k = self.config.num_modes
        rows = [r.format(K=k) for r in HEADLINE]
        rows = [r for i, r in enumerate(rows) if r not in rows[:i] and (r in ("count", "ECE_top") or r in metric_names(self.ks))]
        columns = {f"{who} {name}": self._summary(self.acc[who][src])
                   for who in ("ego", "nbr") for src, name in (("model", model_name),) + BASELINES}
        parts = [format_table(columns, rows, title="Trajectory metrics (m; MR = miss rate at 2 m; "
                                                   "top1_is_best / ECE_top: pi as P(mode is the min-ADE mode))")]
        cmd_rows = ["minADE_1", f"minADE_{k}", "confADE", "MR_1", "top1_is_best", "pi_entropy", "count"]
        cmd_cols = {f"{name} {label}": self._summary(accs[src]) for name, accs in self.ego_by_command.items()
                    if accs["model"].count for src, label in (("model", model_name),) + BASELINES}
        if cmd_cols:
            parts.append(format_table(cmd_cols, cmd_rows, title="Ego by navigation command"))
        strata = self.strata_table(model_name)
        if strata:
            parts.append(strata)
        group_cols = {}
        for who in ("ego", "nbr"):
            for src, name in (("model", model_name), ("cv", "CV")):
                for label, summ in self.acc[who][src].summary_by_group().items():
                    for metric in (f"minADE_{k}", f"MR_{k}"):
                        group_cols.setdefault(f"{who} {name} {metric}", {})[label] = summ[metric]
        labels = sorted({lab for col in group_cols.values() for lab in col}, key=group_label_key)
        if labels:
            parts.append(format_table(group_cols, labels, title="By number of agents in the scene",
                                      row_head="agents"))
        return "\n\n".join(parts)
