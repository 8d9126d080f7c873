"""Pictures of predictions: per sample, the BEV with predicted modes and truth, and the camera with seg.

Matplotlib with the Agg backend (no display needed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from plop_runtime.config import PLOPConfig
from plop_runtime.metrics import means_from_coef

from .data.dataset import collate, model_inputs
from .model import PLOP

LIDAR_COUNT = 4  # BEV channel index of the lidar point count
EGO_MODES_WITH_ELLIPSES = 3
ELLIPSE_TIMES_S = (1.0, 2.0, 4.0)
NBR_MIN_PI = 0.1  # neighbour modes drawn (each neighbour's top mode always is)
VIEW_X, VIEW_Y = (-15.0, 55.0), (-17.5, 17.5)  # m around the ego, equal aspect: 4 s at 14 m/s ahead
LIGHT_NAMES = ("none", "green", "yellow", "red")  # plop_deploy.data.synth.traffic.LIGHT_STATES


def _draw_agent(ax, origin: np.ndarray, means: np.ndarray, sigma: np.ndarray, pi: np.ndarray, colour: str,
                times_idx: Sequence[int], ellipse_modes: int) -> None:
    """means (K, T, 2) relative to ``origin``; sigma (K, 2, T); opacity follows pi / max pi."""
    from matplotlib.patches import Ellipse

    weight = pi / max(float(pi.max()), 1e-12)  # (K,)
    order = np.argsort(-pi)
    for rank, k in enumerate(order):
        xy = origin + means[k]  # (T, 2)
        ax.plot(xy[:, 0], xy[:, 1], color=colour, alpha=0.15 + 0.85 * float(weight[k]), lw=1.2)
        if rank < ellipse_modes:
            for t in times_idx:
                ax.add_patch(Ellipse((xy[t, 0], xy[t, 1]), 2 * sigma[k, 0, t], 2 * sigma[k, 1, t], fill=False,
                                     color=colour, alpha=0.2 + 0.6 * float(weight[k]), lw=0.8))


def plot_samples(model: PLOP, dataset: Dataset, config: PLOPConfig, out: str | Path, *,
                 indices: Sequence[int] | None = None, count: int = 6, dpi: int = 110) -> Path:
    """Write a PNG grid, one row per sample: BEV panel and camera panel.

    BEV panel, equal-aspect metres around the ego (x forward to the right, -15..55 m; y left up): the
    lidar point count of the current frame (grey); the ego (blue) with every predicted mode (opacity
    by pi) and 1-sigma ellipses at 1, 2 and 4 s on its top modes; present neighbours (orange) with their
    modes of pi >= :data:`NBR_MIN_PI` only; ground-truth futures (green dashed) and pasts (black). The
    title names the sample's situation strata, its command and the light ahead (state and distance,
    where the source knows it). Camera panel: the input image with the predicted segmentation over it.
    indices: which samples (default: up to ``count``, one per situation stratum first, then spread
    evenly). Returns ``out``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .data.situations import tag_names

    if indices is None:
        indices = _pick_samples(dataset, count)
    samples = [dataset[int(i)] for i in indices]
    batch = collate(samples)
    device = next(model.parameters()).device
    model.eval()
    with torch.no_grad():
        outputs = {k: v.cpu().numpy() for k, v in model(**model_inputs(batch, device)).items()}
    batch = {k: v.cpu().numpy() for k, v in batch.items() if isinstance(v, torch.Tensor)}

    horizon, dt = config.horizon, config.dt
    times_idx = [min(horizon, max(1, int(round(t / dt)))) - 1 for t in ELLIPSE_TIMES_S]
    (x0, x1), (y0, y1) = config.bev_x_range, config.bev_y_range
    mean_rgb, std_rgb = np.asarray(config.image_mean), np.asarray(config.image_std)
    colours = plt.get_cmap("tab10")(np.arange(config.num_seg_classes) % 10)[:, :3]  # (C, 3)
    (vx0, vx1), (vy0, vy1) = VIEW_X, VIEW_Y

    rows = len(samples)
    fig, axes = plt.subplots(rows, 2, figsize=(13, 3.4 * rows), squeeze=False,
                             gridspec_kw={"width_ratios": [1.55, 1.0]})
    for r in range(rows):
        ax_bev, ax_cam = axes[r]
        lidar = batch["bev"][r, LIDAR_COUNT, -1]  # (X, Y)
        ax_bev.imshow(np.log1p(lidar).T, origin="lower", extent=(x0, x1, y0, y1), cmap="Greys", aspect="equal")
        ego_means = means_from_coef(outputs["ego_coef"][r], horizon, dt)  # (K, T, 2)
        _draw_agent(ax_bev, np.zeros(2), ego_means, outputs["ego_sigma"][r], outputs["ego_pi"][r], "tab:blue",
                    times_idx, EGO_MODES_WITH_ELLIPSES)
        valid = batch["ego_future_mask"][r] > 0.5
        ax_bev.plot(*batch["ego_future"][r][valid].T, "--", color="tab:green", lw=1.5)
        ax_bev.plot(*batch["ego_past"][r].T, color="black", lw=1.5)
        for j in np.flatnonzero(batch["nbr_mask"][r] > 0.5):
            past = batch["nbr_past"][r, j]  # (Pn, 2)
            if not (vx0 <= past[-1, 0] <= vx1 and vy0 <= past[-1, 1] <= vy1):
                continue
            pi = outputs["nbr_pi"][r, j]
            keep = pi >= min(NBR_MIN_PI, float(pi.max()))  # (K,) at least the top mode
            nbr_means = means_from_coef(outputs["nbr_coef"][r, j], horizon, dt)[keep]  # (K', T, 2)
            _draw_agent(ax_bev, past[-1], nbr_means, outputs["nbr_sigma"][r, j][keep], pi[keep], "tab:orange",
                        times_idx, 1)
            valid = batch["nbr_future_mask"][r, j] > 0.5
            ax_bev.plot(*(past[-1] + batch["nbr_future"][r, j][valid]).T, "--", color="tab:green", lw=1.0)
            ax_bev.plot(*past.T, color="black", lw=1.0)
        command = config.commands[int(batch["command"][r])]
        ax_bev.set_xlim(vx0, vx1)
        ax_bev.set_ylim(vy0, vy1)
        ax_bev.set_aspect("equal")
        strata = ", ".join(tag_names(int(batch["situation"][r]))) if "situation" in batch else "untagged"
        ax_bev.set_title(f"sample {indices[r]}: {strata} | command {command} | {_light_text(batch, r)}", fontsize=9)
        ax_bev.set_xlabel("x (m)", fontsize=8)
        ax_bev.set_ylabel("y (m)", fontsize=8)

        image = np.clip(batch["image"][r].transpose(1, 2, 0) * std_rgb + mean_rgb, 0.0, 1.0)  # (H, W, 3)
        seg = outputs["seg_logits"][r].argmax(0)  # (H, W)
        ax_cam.imshow(0.6 * image + 0.4 * colours[seg])
        ax_cam.set_title("camera + predicted segmentation", fontsize=9)
        ax_cam.axis("off")
    return _save(fig, out, dpi)


def _light_text(batch: dict[str, np.ndarray], r: int) -> str:
    state = int(batch["light_state"][r]) if "light_state" in batch else -1
    if state < 0:
        return "light: unknown"
    if state == 0:
        return "no light ahead"
    return f"light {LIGHT_NAMES[state]} at {float(batch['light_gap'][r]):.0f} m"


def _pick_samples(dataset: Dataset, count: int) -> list[int]:
    """Up to ``count`` sample indices: the first of each situation stratum (in :data:`STRATA` order) at an
    even spread through the split, then evenly spread samples."""
    from .data.situations import STRATA, stratum_mask

    n = len(dataset)
    spread = np.linspace(0, n - 1, num=min(count, n)).round().astype(int).tolist()
    reader = getattr(dataset, "reader", None)
    if reader is None or "situation" not in reader.fields:
        return spread
    tags = np.concatenate([b["situation"] for b in reader.iter_batches(512, ["situation"])])
    picked: list[int] = []
    for name in STRATA:
        hits = np.flatnonzero(stratum_mask(tags, name))
        if len(hits) and len(picked) < count:
            choice = int(hits[len(hits) // 2])
            if choice not in picked:
                picked.append(choice)
    picked += [i for i in spread if i not in picked][: count - len(picked)]
    return sorted(picked)


def strata_path(plot: str | Path) -> Path:
    """Where the per-stratum chart goes beside a trajectory plot: ``<stem>_strata.png``."""
    plot = Path(plot)
    return plot.with_name(f"{plot.stem}_strata.png")


def plot_strata(metrics: dict, out: str | Path, *, dpi: int = 110) -> Path:
    """Bar chart of the top mode's ADE (confADE) per situation stratum beside the CA and CV baselines, ego
    and neighbours, from a report's ``metrics`` (``TrajectoryEvaluator.summary()``); the sample count of
    each stratum under its name. Strata are where the model must beat physics (issue 24)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(who, metrics[who].get("by_stratum", {})) for who in ("ego", "nbr") if metrics[who].get("by_stratum")]
    fig, axes = plt.subplots(1, max(1, len(panels)), figsize=(6.5 * max(1, len(panels)), 4.0), squeeze=False,
                             gridspec_kw={"width_ratios": [max(1, len(p[1])) for p in panels] or [1]})
    bars = (("model", "confADE", "PLOP top mode", "tab:blue"), ("ca", "minADE_1", "constant acceleration", "tab:orange"),
            ("cv", "minADE_1", "constant velocity", "tab:grey"))
    for ax, (who, strata) in zip(axes[0], panels):
        names = list(strata)
        x = np.arange(len(names))
        for i, (src, metric, label, colour) in enumerate(bars):
            ax.bar(x + (i - 1) * 0.27, [strata[n][src].get(metric, np.nan) for n in names], width=0.26, label=label,
                   color=colour)
        ax.set_xticks(x, [f"{n}\n{strata[n]['model'].get('count', 0):.0f}" for n in names], fontsize=8)
        ax.set_ylabel("ADE (m)")
        ax.set_title(f"{'ego' if who == 'ego' else 'neighbours'}: top-mode ADE per situation (samples below)",
                     fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(axis="y", alpha=0.3)
    return _save(fig, out, dpi)


def reliability_path(plot: str | Path) -> Path:
    """Where the reliability diagram goes beside a trajectory plot: ``<stem>_reliability.png``."""
    plot = Path(plot)
    return plot.with_name(f"{plot.stem}_reliability.png")


def plot_reliability(calibrations: dict[str, dict], out: str | Path, *, dpi: int = 110) -> Path:
    """Reliability diagram of pi as "the probability that this mode is the min-ADE mode".

    calibrations: label -> ``MetricAccumulator.calibration()`` (e.g. {"ego": ..., "nbr": ...}). Per
    label, one panel: the top mode's weight (binned) against how often it was the best mode, with
    the bin counts as bars and the ECE in the title; the diagonal is perfect calibration.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [k for k, v in calibrations.items() if v.get("count")]
    fig, axes = plt.subplots(1, max(1, len(labels)), figsize=(4.2 * max(1, len(labels)), 4.0), squeeze=False)
    for ax, label in zip(axes[0], labels):
        cal = calibrations[label]
        bins = [b for b in cal["bins"] if b["count"]]
        centres = [(b["lo"] + b["hi"]) / 2 for b in cal["bins"]]
        width = cal["bins"][0]["hi"] - cal["bins"][0]["lo"]
        total = max(1, cal["count"])
        ax.bar(centres, [b["count"] / total for b in cal["bins"]], width=width * 0.9, color="lightgrey",
               label="share of agents")
        ax.plot([0, 1], [0, 1], "--", color="grey", lw=1)
        ax.plot([b["confidence"] for b in bins], [b["accuracy"] for b in bins], "o-", color="tab:blue",
                label="top mode is the best mode")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_xlabel("top-mode weight pi (binned)")
        ax.set_ylabel("frequency")
        ax.set_title(f"{label}: top1 = best {100 * cal['top1_is_best']:.0f} %, ECE {cal['ece_top']:.3f}", fontsize=9)
        ax.legend(fontsize=7, loc="upper left")
    return _save(fig, out, dpi)


def _save(fig, out: str | Path, dpi: int) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
