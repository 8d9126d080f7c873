"""PLOP's training loss: mixture negative log-likelihood of the futures plus segmentation cross-entropy.

For one agent with K modes, mixture weights pi_k, polynomial means mu_k(t) and per-step sigmas, and
a ground-truth future (x_t, y_t) valid on the steps where ``mask_t = 1``::

    log L_k = sum_t mask_t * [ log N(x_t | mu_kx(t), s_kx(t)) + alpha * log N(y_t | mu_ky(t), s_ky(t)) ]
    NLL     = - logsumexp_k( log pi_k + log L_k )

``alpha`` (``config.alpha_y``, 3 in the paper) multiplies the y (lateral) Gaussian log-density of
every step inside each mode's log-likelihood, before the mixture: it is the likelihood
``prod_t N(x_t) N(y_t)^alpha``, so a lateral error costs alpha times what a longitudinal one costs
and the y term also weighs alpha times more in choosing which mode explains the future.
``log N`` is the full Gaussian log-density, ``-0.5 ((v - mu) / s)^2 - log s - 0.5 log(2 pi)``.

The ego NLL is summed over the samples whose future has at least one valid step and divided by
their count; the neighbour NLL likewise over present neighbours with at least one valid future
step. A batch without any such agent contributes 0 (still connected to the graph, so every
parameter receives a gradient and DistributedDataParallel stays in step).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from plop_runtime.config import PLOPConfig

from . import poly

PI_FLOOR = 1e-12  # log(pi) is taken on pi clamped here: a mode with pi underflowing to 0 stays finite
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def gaussian_log_density(value: torch.Tensor, mean: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Elementwise log N(value | mean, sigma); sigma > 0 (the model floors it)."""
    z = (value - mean) / sigma
    return -0.5 * z * z - torch.log(sigma) - _HALF_LOG_2PI


def mixture_nll(coef: torch.Tensor, sigma: torch.Tensor, pi: torch.Tensor, future: torch.Tensor,
                mask: torch.Tensor, *, dt: float, alpha_y: float) -> torch.Tensor:
    """Per-agent mixture NLL (nats) of a future under polynomial Gaussian modes.

    coef (..., K, 2, D) highest power first, metres; sigma (..., K, 2, T) metres; pi (..., K);
    future (..., T, 2) metres relative to the agent's current position; mask (..., T) 1 valid /
    0 missing. Returns (...). Missing steps may hold any value, NaN included: they are replaced
    before use, so they cannot leak into the loss or its gradient.
    """
    horizon, degree = sigma.shape[-1], coef.shape[-1]
    times = poly.time_grid(horizon, dt, coef.dtype).to(coef.device)  # (T,)
    mean = poly.evaluate(coef, poly.basis(times, degree))  # (..., K, 2, T)
    valid = mask > 0.5  # (..., T)
    target = torch.where(valid[..., None], future, torch.zeros_like(future))  # (..., T, 2)
    target = target.transpose(-1, -2)[..., None, :, :]  # (..., 1, 2, T)
    logp = gaussian_log_density(target, mean, sigma)  # (..., K, 2, T)
    axis_weight = torch.tensor([1.0, alpha_y], dtype=logp.dtype, device=logp.device)  # (2,)
    per_step = (logp * axis_weight[:, None]).sum(-2)  # (..., K, T)
    log_lik = (per_step * valid[..., None, :].to(per_step.dtype)).sum(-1)  # (..., K)
    log_pi = torch.log(pi.clamp_min(PI_FLOOR))  # (..., K)
    return -torch.logsumexp(log_pi + log_lik, dim=-1)  # (...)


def _masked_mean(values: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    # Multiplying (not indexing) keeps every agent in the graph; the clamp makes "no agent" give 0.
    return (values * weight).sum() / weight.sum().clamp_min(1.0)


def segmentation_ce(seg_logits: torch.Tensor, seg: torch.Tensor, has_seg: torch.Tensor) -> torch.Tensor:
    """Mean pixel cross-entropy over the samples that carry labels; 0 when none does.

    seg_logits (B, C, H, W); seg (B, H, W) int64 class ids; has_seg (B,) bool. Labels of samples
    without segmentation may be anything (they are replaced by class 0 and weighted 0).
    """
    labelled = has_seg.to(torch.bool)  # (B,)
    labels = torch.where(labelled[:, None, None], seg, torch.zeros_like(seg))  # (B, H, W)
    per_pixel = F.cross_entropy(seg_logits, labels, reduction="none")  # (B, H, W)
    return _masked_mean(per_pixel.mean(dim=(1, 2)), labelled.to(per_pixel.dtype))


def plop_loss(outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
              config: PLOPConfig) -> dict[str, torch.Tensor]:
    """The PLOP training loss on one batch.

    outputs: the model's dict (ego_coef (B, K, 2, D), ego_sigma (B, K, 2, T), ego_pi (B, K),
    nbr_coef (B, N, K, 2, D), nbr_sigma (B, N, K, 2, T), nbr_pi (B, N, K), seg_logits (B, C, H, W)).
    batch: ego_future (B, T, 2), ego_future_mask (B, T), nbr_future (B, N, T, 2) relative to each
    neighbour's current position, nbr_future_mask (B, N, T), nbr_mask (B, N), seg (B, H, W),
    has_seg (B,).

    Returns scalars ``total = ego_nll + nbr_nll + config.seg_weight * seg_ce`` and the three parts.
    """
    ego_mask = batch["ego_future_mask"].to(outputs["ego_sigma"].dtype)  # (B, T)
    ego = mixture_nll(outputs["ego_coef"], outputs["ego_sigma"], outputs["ego_pi"], batch["ego_future"],
                      ego_mask, dt=config.dt, alpha_y=config.alpha_y)  # (B,)
    ego_valid = (ego_mask > 0.5).any(-1).to(ego.dtype)  # (B,)

    present = (batch["nbr_mask"] > 0.5)[..., None]  # (B, N, 1)
    nbr_mask = batch["nbr_future_mask"].to(ego.dtype) * present.to(ego.dtype)  # (B, N, T)
    nbr = mixture_nll(outputs["nbr_coef"], outputs["nbr_sigma"], outputs["nbr_pi"], batch["nbr_future"],
                      nbr_mask, dt=config.dt, alpha_y=config.alpha_y)  # (B, N)
    nbr_valid = (nbr_mask > 0.5).any(-1).to(ego.dtype)  # (B, N)

    ego_nll = _masked_mean(ego, ego_valid)
    nbr_nll = _masked_mean(nbr, nbr_valid)
    seg_ce = segmentation_ce(outputs["seg_logits"], batch["seg"], batch["has_seg"])
    total = ego_nll + nbr_nll + config.seg_weight * seg_ce
    return {"total": total, "ego_nll": ego_nll, "nbr_nll": nbr_nll, "seg_ce": seg_ce}
