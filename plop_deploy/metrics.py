"""Metrics on torch batches: the numpy definitions of ``plop_runtime.metrics`` fed from the model's outputs.

:class:`TrajectoryEvaluator` keeps four accumulators, ego and neighbours, each for the model and
for the constant-velocity baseline, so every report carries the baseline beside the model.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import torch

from plop_runtime.config import PLOPConfig
from plop_runtime.metrics import (AGENT_BINS, CV_VELOCITY_STEPS, DEFAULT_KS, MISS_THRESHOLD_M, MetricAccumulator,
                                  agent_metrics, constant_velocity, format_table, group_label_key, means_from_coef,
                                  metric_names)

__all__ = ["AGENT_BINS", "CV_VELOCITY_STEPS", "DEFAULT_KS", "MISS_THRESHOLD_M", "MetricAccumulator",
           "TrajectoryEvaluator", "agent_metrics", "constant_velocity", "default_ks", "format_table", "group_label_key",
           "means_from_coef", "metric_names"]

# The rows of the headline table (the rest stay in the JSON report).
HEADLINE = ("minADE_{K}", "minFDE_{K}", "minMSD_{K}", "MR_{K}", "minADE_1", "minFDE_1", "minADE_5", "minFDE_5",
            "MR_5", "minADE_10", "minFDE_10", "MR_10", "confADE", "confFDE", "weightFDE",
            "minADE_{K}_x", "minADE_{K}_y", "minFDE_{K}_x", "minFDE_{K}_y", "count")


def default_ks(config: PLOPConfig) -> tuple[int, ...]:
    """Top-k sizes reported: 1, 5, 10 (nuScenes) and K (all modes, the paper's minADE)."""
    return tuple(sorted(set(DEFAULT_KS) | {config.num_modes}))


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy()


class TrajectoryEvaluator:
    """Accumulates ego and neighbour metrics of a model and of the constant-velocity baseline.

    Agents in a sample's scene = 1 (ego) + its present neighbours; it is every agent's group.
    """

    def __init__(self, config: PLOPConfig, ks: Iterable[int] | None = None) -> None:
        self.config = config
        self.ks = tuple(ks) if ks is not None else default_ks(config)
        self.acc = {who: {src: MetricAccumulator(self.ks) for src in ("model", "cv")} for who in ("ego", "nbr")}

    def add_agents(self, who: str, means: np.ndarray, pi: np.ndarray, gt: np.ndarray, mask: np.ndarray,
                   past: np.ndarray, groups: np.ndarray) -> None:
        """Score M agents of kind ``who`` ("ego" or "nbr") for the model and for constant velocity.

        means (M, K, T, 2), pi (M, K), gt (M, T, 2), mask (M, T), past (M, P, 2), all relative to
        each agent's current position (the last row of past); groups (M,) agents in the scene.
        """
        self.acc[who]["model"].add(means, pi, gt, mask, groups)
        cv = constant_velocity(past, gt.shape[1], self.config.dt)  # (M, 1, T, 2)
        self.acc[who]["cv"].add(cv, np.ones((len(cv), 1)), gt, mask, groups)

    def add_batch(self, outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> None:
        """outputs: the model's dict; batch: the training batch dict (see plop_deploy.loss.plop_loss)."""
        dt = self.config.dt
        present = _np(batch["nbr_mask"]) > 0.5  # (B, N)
        groups = 1 + present.sum(-1)  # (B,)
        horizon = batch["ego_future"].shape[1]
        ego_past = _np(batch["ego_past"])  # (B, P, 2)
        self.add_agents("ego", means_from_coef(_np(outputs["ego_coef"]), horizon, dt), _np(outputs["ego_pi"]),
                        _np(batch["ego_future"]), _np(batch["ego_future_mask"]),
                        ego_past - ego_past[:, -1:], groups)
        if present.any():
            nbr_past = _np(batch["nbr_past"])[present]  # (M, Pn, 2) absolute ego frame
            self.add_agents("nbr", means_from_coef(_np(outputs["nbr_coef"])[present], horizon, dt),
                            _np(outputs["nbr_pi"])[present], _np(batch["nbr_future"])[present],
                            _np(batch["nbr_future_mask"])[present], nbr_past - nbr_past[:, -1:],
                            np.broadcast_to(groups[:, None], present.shape)[present])

    def summary(self) -> dict:
        """{"ego": {"model": {...}, "cv": {...}, "by_agents_in_scene": {...}}, "nbr": {...}, "ks": [...]}."""
        out: dict = {"ks": list(self.ks), "miss_threshold_m": MISS_THRESHOLD_M, "cv_velocity_steps": CV_VELOCITY_STEPS}
        for who, accs in self.acc.items():
            out[who] = {src: acc.summary() for src, acc in accs.items()}
            out[who]["by_agents_in_scene"] = {src: acc.summary_by_group() for src, acc in accs.items()}
        return out

    def table(self, model_name: str = "PLOP") -> str:
        """Headline metrics, model beside constant velocity, ego and neighbours; then minADE_K / MR_K by
        number of agents in the scene."""
        k = self.config.num_modes
        rows = [r.format(K=k) for r in HEADLINE]
        rows = [r for i, r in enumerate(rows) if r not in rows[:i] and (r == "count" or r in metric_names(self.ks))]
        columns = {f"{who} {name}": self.acc[who][src].summary()
                   for who in ("ego", "nbr") for src, name in (("model", model_name), ("cv", "CV"))}
        parts = [format_table(columns, rows, title="Trajectory metrics (m; MR = miss rate at 2 m)")]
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
