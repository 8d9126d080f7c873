"""PLOP's training loss: mixture negative log-likelihood of the futures plus segmentation cross-entropy.

For one agent with K modes, log mixture weights log pi_k (a log-softmax of the head's logits, so
every mode keeps a gradient however small its weight), polynomial means mu_k(t), per-step sigmas,
and a ground-truth future (x_t, y_t) valid on the steps where ``mask_t = 1``, two objectives are
registered in :data:`OBJECTIVES`:

``"paper"`` (Eq. 1 of the paper, ``--loss paper``): for x and for y separately and at every step, a
mixture of K Gaussians whose weights are shared by all steps of the trajectory::

    NLL = - sum_t mask_t * [ log sum_k pi_k N(x_t | mu_kx(t), s_kx(t))
                             + alpha * log sum_k pi_k N(y_t | mu_ky(t), s_ky(t)) ]

``"trajectory"`` (the default, chosen by measurement on the validation split: issue 10 in the README):
one mixture over whole trajectories, the y density weighted by alpha inside
each mode's likelihood (``prod_t N(x_t) N(y_t)^alpha``)::

    log L_k = sum_t mask_t * [ log N(x_t | mu_kx(t), s_kx(t)) + alpha * log N(y_t | mu_ky(t), s_ky(t)) ]
    NLL     = - logsumexp_k( log pi_k + log L_k )

With K = 1 the two are the same function. ``alpha`` is ``config.alpha_y`` (3 in the paper);
``log N`` is the full Gaussian log-density, ``-0.5 ((v - mu) / s)^2 - log s - 0.5 log(2 pi)``.

Optionally (``LossConfig.mode_weight`` > 0) a mode-classification term is added: the
cross-entropy of log pi against the mode whose mean is closest to the ground truth (smallest ADE
over the valid steps; the choice is not differentiated). It trains pi to be "the probability that
this mode is the best one", which is what the car uses when it follows the top mode. With
``LossConfig.pi_from = "best_mode"`` the weights are learned from that term alone: the mixture
likelihood sees them detached, so it trains the means and sigmas given the current weights and
its far larger gradients (hundreds of nats per agent against a few for the classification) do
not drown the classifier in the weights' parameters.

Optionally (``LossConfig.top_weight`` > 0) the mode the car would follow, the one with the highest
weight (chosen without gradient), gets its own trajectory negative log-likelihood
``-log L_top`` added: the mixture keeps every mode's coverage, this term makes the followed mode a
good point estimate where the classifier picks it.

The ego NLL is summed over the samples whose future has at least one valid step and divided by
their count; the neighbour NLL likewise over present neighbours with at least one valid future
step. A batch without any such agent contributes 0 (still connected to the graph, so every
parameter receives a gradient and DistributedDataParallel stays in step).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from plop_runtime import poly
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import ConfigError

LOSS_CONFIG_VERSION = 1
PI_SOURCES = ("mixture", "best_mode")
MEAN_SOURCES = ("mixture", "wta")
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True)
class LossConfig:
    """How the trajectory outputs are scored in training (the weights alpha_y, seg_weight live in PLOPConfig).

    objective: a key of :data:`OBJECTIVES`; mode_weight: weight of the best-mode cross-entropy on pi
    (0 disables it), added for the ego and for the neighbours alike; pi_from: what trains the
    mixture weights, "mixture" (the objective, plus the best-mode term if weighted) or "best_mode"
    (the best-mode term only: the objective sees the weights detached; needs mode_weight > 0);
    top_weight: weight of the top mode's own trajectory NLL (0 disables it); mode_temperature:
    metres; 0 makes the best-mode term a cross-entropy on the argmin-ADE mode, tau > 0 on the soft
    target softmax(-ADE_k / tau), whose optimum ranks first the mode with the smallest expected
    (soft) error rather than the one most often best; anchor_weight: weight of mode 0's own
    trajectory NLL on every agent, which makes mode 0 a point estimate (mode 1 with config.prior_mode,
    whose mode 0 is the prior; 0 disables it); means: what
    trains the mode means, "mixture" (the objective) or "wta" (winner takes all: each agent's closest
    mode is regressed onto its future, :func:`mode_sq_error`, and the objective sees the means detached,
    so it trains the sigmas; the anchor term is then mode 0's squared error on every agent); aux_weight:
    weight of the situation heads' losses (:func:`situation_loss`; needs config.aux_heads and samples
    with ground truth, else 0); nll_weight: weight of the trajectory objective (with ``means="wta"`` it
    trains the sigmas only, and its gradients of 1e3-1e5 otherwise swamp the shared layers: 0.01 there).
    """

    objective: str = "trajectory"
    mode_weight: float = 1.0
    pi_from: str = "best_mode"
    top_weight: float = 0.0
    mode_temperature: float = 0.0
    anchor_weight: float = 0.0
    means: str = "mixture"
    aux_weight: float = 0.0
    nll_weight: float = 1.0
    version: int = LOSS_CONFIG_VERSION

    def __post_init__(self) -> None:
        if self.version > LOSS_CONFIG_VERSION:
            raise ConfigError(f"LossConfig version {self.version} is newer than {LOSS_CONFIG_VERSION}; upgrade plop-deploy")
        if self.objective not in OBJECTIVES:
            raise ConfigError(f"unknown loss objective {self.objective!r}; choose one of {sorted(OBJECTIVES)}")
        for name in ("mode_weight", "top_weight", "mode_temperature", "anchor_weight", "aux_weight", "nll_weight"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.pi_from not in PI_SOURCES:
            raise ConfigError(f"pi_from must be one of {list(PI_SOURCES)}, got {self.pi_from!r}")
        if self.means not in MEAN_SOURCES:
            raise ConfigError(f"means must be one of {list(MEAN_SOURCES)}, got {self.means!r}")
        if self.pi_from == "best_mode" and not self.mode_weight > 0:
            raise ConfigError("pi_from='best_mode' trains the weights by the best-mode term only: it needs "
                              f"mode_weight > 0, got {self.mode_weight}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> "LossConfig":
        known = {f.name for f in dataclasses.fields(LossConfig)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"LossConfig: unknown fields {unknown}; known: {sorted(known)}")
        return LossConfig(**data)


def gaussian_log_density(value: torch.Tensor, mean: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Elementwise log N(value | mean, sigma); sigma > 0 (the model floors it)."""
    z = (value - mean) / sigma
    return -0.5 * z * z - torch.log(sigma) - _HALF_LOG_2PI


def mode_means(coef: torch.Tensor, horizon: int, dt: float) -> torch.Tensor:
    """coef (..., K, 2, D) -> means (..., K, 2, T) at t = dt .. horizon dt."""
    basis = torch.from_numpy(poly.basis(poly.time_grid(horizon, dt), coef.shape[-1]))  # (T, D), the runtime's
    return torch.einsum("...d,td->...t", coef, basis.to(dtype=coef.dtype, device=coef.device))  # (..., K, 2, T)


def _step_log_density(coef: torch.Tensor, sigma: torch.Tensor, future: torch.Tensor, valid: torch.Tensor,
                      dt: float) -> torch.Tensor:
    """log N of the truth under every mode, per axis and step: (..., K, 2, T); missing steps hold 0."""
    mean = mode_means(coef, sigma.shape[-1], dt)  # (..., K, 2, T)
    target = torch.where(valid[..., None], future, torch.zeros_like(future))  # (..., T, 2)
    target = target.transpose(-1, -2)[..., None, :, :]  # (..., 1, 2, T)
    return gaussian_log_density(target, mean, sigma)  # (..., K, 2, T)


def _mode_log_likelihood(coef: torch.Tensor, sigma: torch.Tensor, future: torch.Tensor, mask: torch.Tensor, *,
                         dt: float, alpha_y: float) -> torch.Tensor:
    """log L_k = sum_t mask_t [log N(x_t) + alpha log N(y_t)] of every mode: (..., K)."""
    valid = mask > 0.5  # (..., T)
    logp = _step_log_density(coef, sigma, future, valid, dt)  # (..., K, 2, T)
    per_step = logp[..., 0, :] + alpha_y * logp[..., 1, :]  # (..., K, T)
    return (per_step * valid[..., None, :].to(per_step.dtype)).sum(-1)  # (..., K)


def trajectory_nll(coef: torch.Tensor, sigma: torch.Tensor, log_pi: torch.Tensor, future: torch.Tensor,
                   mask: torch.Tensor, *, dt: float, alpha_y: float) -> torch.Tensor:
    """Trajectory-level mixture NLL (nats), see the module docstring.

    coef (..., K, 2, D) highest power first, metres; sigma (..., K, 2, T) metres; log_pi (..., K);
    future (..., T, 2) metres relative to the agent's current position; mask (..., T) 1 valid /
    0 missing. Returns (...). Missing steps may hold any value, NaN included: they are replaced
    before use, so they cannot leak into the loss or its gradient.
    """
    log_lik = _mode_log_likelihood(coef, sigma, future, mask, dt=dt, alpha_y=alpha_y)  # (..., K)
    return -torch.logsumexp(log_pi + log_lik, dim=-1)  # (...)


def paper_nll(coef: torch.Tensor, sigma: torch.Tensor, log_pi: torch.Tensor, future: torch.Tensor,
              mask: torch.Tensor, *, dt: float, alpha_y: float) -> torch.Tensor:
    """The paper's per-step, per-axis mixture NLL (Eq. 1); arguments as :func:`trajectory_nll`."""
    valid = mask > 0.5  # (..., T)
    logp = _step_log_density(coef, sigma, future, valid, dt)  # (..., K, 2, T)
    per_axis = torch.logsumexp(log_pi[..., :, None, None] + logp, dim=-3)  # (..., 2, T)
    per_step = per_axis[..., 0, :] + alpha_y * per_axis[..., 1, :]  # (..., T)
    return -(per_step * valid.to(per_step.dtype)).sum(-1)  # (...)


Objective = Callable[..., torch.Tensor]
OBJECTIVES: dict[str, Objective] = {"paper": paper_nll, "trajectory": trajectory_nll}


def mode_ade(coef: torch.Tensor, future: torch.Tensor, mask: torch.Tensor, dt: float) -> torch.Tensor:
    """ADE (..., K) of every mode over the valid steps, metres (no gradient; 0 without a valid step)."""
    with torch.no_grad():
        valid = mask > 0.5  # (..., T)
        mean = mode_means(coef, mask.shape[-1], dt).transpose(-1, -2)  # (..., K, T, 2)
        target = torch.where(valid[..., None], future, torch.zeros_like(future))[..., None, :, :]  # (..., 1, T, 2)
        dist = torch.linalg.vector_norm(mean - target, dim=-1)  # (..., K, T)
        count = valid.sum(-1, keepdim=True).clamp_min(1).to(dist.dtype)  # (..., 1)
        return (dist * valid[..., None, :].to(dist.dtype)).sum(-1) / count  # (..., K)


def best_mode(coef: torch.Tensor, future: torch.Tensor, mask: torch.Tensor, *, dt: float) -> torch.Tensor:
    """Index (...,) of the mode with the smallest ADE over the valid steps (no gradient)."""
    return mode_ade(coef, future, mask, dt).argmin(-1)  # (...)


def mode_target(ade: torch.Tensor, temperature: float) -> torch.Tensor:
    """The best-mode target (..., K) from per-mode ADE (..., K): one-hot on the min-ADE mode
    (temperature <= 0) or softmax(-ADE / temperature)."""
    if temperature > 0:
        return torch.softmax(-ade / temperature, dim=-1)
    return F.one_hot(ade.argmin(-1), ade.shape[-1]).to(ade.dtype)


def mode_ce(coef: torch.Tensor, log_pi: torch.Tensor, future: torch.Tensor, mask: torch.Tensor, *,
            dt: float, temperature: float = 0.0) -> torch.Tensor:
    """Cross-entropy of log pi against the best-matching mode: (...).

    temperature 0: -log pi of the min-ADE mode (:func:`best_mode`); > 0 (metres): against the soft
    target softmax(-ADE_k / temperature).
    """
    if temperature <= 0:
        best = best_mode(coef, future, mask, dt=dt)  # (...)
        return -torch.gather(log_pi, -1, best[..., None])[..., 0]  # (...)
    target = mode_target(mode_ade(coef, future, mask, dt), temperature)  # (..., K)
    return -(target * log_pi).sum(-1)  # (...)


def mode_sq_error(coef: torch.Tensor, future: torch.Tensor, mask: torch.Tensor, *, dt: float,
                  alpha_y: float) -> torch.Tensor:
    """Mean squared error (..., K) of every mode's mean over the valid steps, m^2, the y error weighted
    by ``alpha_y`` as in the NLL; 0 without a valid step. Missing steps may hold anything (NaN too)."""
    valid = mask > 0.5  # (..., T)
    mean = mode_means(coef, mask.shape[-1], dt).transpose(-1, -2)  # (..., K, T, 2)
    target = torch.where(valid[..., None], future, torch.zeros_like(future))[..., None, :, :]  # (..., 1, T, 2)
    err = (mean - target) ** 2  # (..., K, T, 2)
    per_step = err[..., 0] + alpha_y * err[..., 1]  # (..., K, T)
    count = valid.sum(-1, keepdim=True).clamp_min(1).to(per_step.dtype)  # (..., 1)
    return (per_step * valid[..., None, :].to(per_step.dtype)).sum(-1) / count  # (..., K)


def wta_error(coef: torch.Tensor, future: torch.Tensor, mask: torch.Tensor, *, dt: float,
              alpha_y: float) -> torch.Tensor:
    """Winner takes all: the squared error (...) of each agent's closest mode (by ADE, chosen without
    gradient), the only mode whose mean this term moves."""
    err = mode_sq_error(coef, future, mask, dt=dt, alpha_y=alpha_y)  # (..., K)
    best = best_mode(coef, future, mask, dt=dt)  # (...)
    return torch.gather(err, -1, best[..., None])[..., 0]


def top_mode_nll(coef: torch.Tensor, sigma: torch.Tensor, log_pi: torch.Tensor, future: torch.Tensor,
                 mask: torch.Tensor, *, dt: float, alpha_y: float) -> torch.Tensor:
    """-log L of the highest-weight mode (chosen without gradient): (...)."""
    log_lik = _mode_log_likelihood(coef, sigma, future, mask, dt=dt, alpha_y=alpha_y)  # (..., K)
    top = log_pi.detach().argmax(-1)  # (...)
    return -torch.gather(log_lik, -1, top[..., None])[..., 0]  # (...)


LIGHT_GAP_RANGE = 80.0  # m: a light beyond is "none" for the situation head (the truth's range)
LEAD_RANGE = 60.0  # m: a leader beyond is absent for the situation head (the BEV reaches 60.5 m ahead)


# What :func:`situation_loss` reads from each sample: the light ahead and the leader, from the simulator's truth.
SITUATION_FIELDS = ("light_state", "light_gap", "lead")


def situation_loss(outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The situation heads' losses (plop_deploy.model.SituationHeads) against the samples' ground truth:
    ``aux_light`` the cross-entropy of the light-ahead class plus the squared error of its distance
    (/ 20 m, where a light is ahead), ``aux_lead`` the binary cross-entropy of a leader within
    :data:`LEAD_RANGE` plus the squared errors of its gap (/ 20 m), speed (/ 10 m/s) and acceleration
    (/ 2 m/s^2) where there is one. Samples without ground truth (light_state -1, lead NaN) are left out;
    a batch without any gives 0 (still in the graph)."""
    light, lead = outputs["aux_light"], outputs["aux_lead"]  # (B, 5), (B, 4)
    state = batch["light_state"].long()  # (B,) -1 unknown
    known = (state >= 0).to(light.dtype)
    ce = F.cross_entropy(light[:, :4], state.clamp_min(0), reduction="none")  # (B,)
    gap = torch.nan_to_num(batch["light_gap"].to(light.dtype), nan=0.0, posinf=0.0)
    has_light = ((state > 0) & (batch["light_gap"] < LIGHT_GAP_RANGE)).to(light.dtype)
    light_loss = _masked_mean(ce, known) + _masked_mean((light[:, 4] - gap / 20.0) ** 2, has_light)
    truth = batch["lead"].to(lead.dtype)  # (B, 3) gap, speed, accel
    lead_known = torch.isfinite(truth[:, 1]).to(lead.dtype)  # NaN: no ground truth
    present = (torch.nan_to_num(truth[:, 0], nan=np.inf) < LEAD_RANGE).to(lead.dtype)
    bce = F.binary_cross_entropy_with_logits(lead[:, 0], present, reduction="none")
    target = torch.nan_to_num(truth, nan=0.0, posinf=0.0) / truth.new_tensor([20.0, 10.0, 2.0])
    lead_sq = ((lead[:, 1:] - target) ** 2).sum(-1)  # (B,)
    lead_loss = _masked_mean(bce, lead_known) + _masked_mean(lead_sq, present * lead_known)
    return {"aux_light": light_loss, "aux_lead": lead_loss}


def log_weights(outputs: dict[str, torch.Tensor], who: str) -> torch.Tensor:
    """log pi for ``who`` ("ego" / "nbr"): the model's log-softmax when given, else log of the weights.

    The model emits ``<who>_log_pi`` when ``PLOP.emit_log_pi`` is set (training does); a caller
    scoring plain weights gets ``log(pi)``, which is exact for weights that do not underflow.
    """
    key = f"{who}_log_pi"
    return outputs[key] if key in outputs else torch.log(outputs[f"{who}_pi"])


def mixture_nll(coef: torch.Tensor, sigma: torch.Tensor, pi: torch.Tensor, future: torch.Tensor,
                mask: torch.Tensor, *, dt: float, alpha_y: float, objective: str = "paper") -> torch.Tensor:
    """Per-agent NLL of ``objective`` from mixture weights pi (..., K); see :func:`trajectory_nll`."""
    if objective not in OBJECTIVES:
        raise ConfigError(f"unknown loss objective {objective!r}; choose one of {sorted(OBJECTIVES)}")
    return OBJECTIVES[objective](coef, sigma, torch.log(pi), future, mask, dt=dt, alpha_y=alpha_y)


def present_neighbours(nbr_mask: torch.Tensor) -> torch.Tensor:
    """(B, N) bool: the neighbour rows that hold a vehicle (``nbr_mask`` 1; padding rows hold 0)."""
    return nbr_mask > 0.5


def agent_future_masks(batch: dict[str, torch.Tensor], dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """The future-step masks of the agents a batch is scored on, in ``dtype``: the ego's (B, T) and the
    neighbours' (B, N, T), zero on every step of an absent neighbour (:func:`present_neighbours`)."""
    ego = batch["ego_future_mask"].to(dtype)  # (B, T)
    nbr = batch["nbr_future_mask"].to(dtype) * present_neighbours(batch["nbr_mask"])[..., None].to(dtype)  # (B, N, T)
    return ego, nbr


def has_future(mask: torch.Tensor) -> torch.Tensor:
    """(...) bool: the agents with at least one valid step in their future-step mask (..., T)."""
    return (mask > 0.5).any(-1)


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


def plop_loss(outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], config: PLOPConfig,
              loss_config: LossConfig | None = None) -> dict[str, torch.Tensor]:
    """The PLOP training loss on one batch.

    outputs: the model's dict (ego_coef (B, K, 2, D), ego_sigma (B, K, 2, T), ego_pi (B, K),
    nbr_coef (B, N, K, 2, D), nbr_sigma (B, N, K, 2, T), nbr_pi (B, N, K), seg_logits (B, C, H, W),
    and, from a training model, ego_log_pi (B, K) / nbr_log_pi (B, N, K)).
    batch: ego_future (B, T, 2), ego_future_mask (B, T), nbr_future (B, N, T, 2) relative to each
    neighbour's current position, nbr_future_mask (B, N, T), nbr_mask (B, N), seg (B, H, W),
    has_seg (B,).

    Returns scalars ``total = nll_weight * (ego_nll + nbr_nll) [+ ego_wta + nbr_wta]
    + mode_weight * (ego_mode + nbr_mode) + anchor_weight * (ego_anchor + nbr_anchor)
    + top_weight * (ego_top + nbr_top) + config.seg_weight * seg_ce [+ aux_weight * (aux_light + aux_lead)]``
    and each part (the wta parts with ``means="wta"``, the aux parts with situation heads).
    """
    lc = LossConfig() if loss_config is None else loss_config
    nll = OBJECTIVES[lc.objective]
    dtype = outputs["ego_sigma"].dtype
    ego_mask, nbr_mask = agent_future_masks(batch, dtype)  # (B, T), (B, N, T)
    ego_log_pi = log_weights(outputs, "ego")  # (B, K)
    detach = lc.pi_from == "best_mode"
    wta = lc.means == "wta"  # the means are regressed (below); the objective trains the sigmas
    ego_coef_nll = outputs["ego_coef"].detach() if wta else outputs["ego_coef"]
    ego = nll(ego_coef_nll, outputs["ego_sigma"], ego_log_pi.detach() if detach else ego_log_pi,
              batch["ego_future"], ego_mask,
              dt=config.dt, alpha_y=config.alpha_y)  # (B,)
    ego_valid = has_future(ego_mask).to(dtype)  # (B,)

    nbr_log_pi = log_weights(outputs, "nbr")  # (B, N, K)
    nbr_coef_nll = outputs["nbr_coef"].detach() if wta else outputs["nbr_coef"]
    nbr = nll(nbr_coef_nll, outputs["nbr_sigma"], nbr_log_pi.detach() if detach else nbr_log_pi,
              batch["nbr_future"], nbr_mask,
              dt=config.dt, alpha_y=config.alpha_y)  # (B, N)
    nbr_valid = has_future(nbr_mask).to(dtype)  # (B, N)

    parts = {"ego_nll": _masked_mean(ego, ego_valid), "nbr_nll": _masked_mean(nbr, nbr_valid)}
    total = lc.nll_weight * (parts["ego_nll"] + parts["nbr_nll"])
    if wta:
        parts["ego_wta"] = _masked_mean(wta_error(outputs["ego_coef"], batch["ego_future"], ego_mask, dt=config.dt,
                                                  alpha_y=config.alpha_y), ego_valid)
        parts["nbr_wta"] = _masked_mean(wta_error(outputs["nbr_coef"], batch["nbr_future"], nbr_mask, dt=config.dt,
                                                  alpha_y=config.alpha_y), nbr_valid)
        total = total + parts["ego_wta"] + parts["nbr_wta"]
    if lc.mode_weight > 0:
        tau = lc.mode_temperature
        ego_ce = mode_ce(outputs["ego_coef"], ego_log_pi, batch["ego_future"], ego_mask, dt=config.dt,
                         temperature=tau)  # (B,)
        nbr_ce = mode_ce(outputs["nbr_coef"], nbr_log_pi, batch["nbr_future"], nbr_mask, dt=config.dt,
                         temperature=tau)  # (B, N)
        parts["ego_mode"] = _masked_mean(ego_ce, ego_valid)
        parts["nbr_mode"] = _masked_mean(nbr_ce, nbr_valid)
        total = total + lc.mode_weight * (parts["ego_mode"] + parts["nbr_mode"])
    if lc.anchor_weight > 0:
        anchor = {"ego": (outputs["ego_coef"], outputs["ego_sigma"], batch["ego_future"], ego_mask, ego_valid),
                  "nbr": (outputs["nbr_coef"], outputs["nbr_sigma"], batch["nbr_future"], nbr_mask, nbr_valid)}
        # The anchor is the first mode that learns: mode 1 where mode 0 is the prior itself (config.prior_mode).
        a = slice(1, 2) if config.prior_mode and config.num_modes > 1 else slice(0, 1)
        for who, (coef, sigma, future, mask, valid) in anchor.items():
            if wta:  # regressed onto every future: the conditional mean
                term = mode_sq_error(coef[..., a, :, :], future, mask, dt=config.dt, alpha_y=config.alpha_y)[..., 0]
            else:
                term = -_mode_log_likelihood(coef[..., a, :, :], sigma[..., a, :, :], future, mask, dt=config.dt,
                                             alpha_y=config.alpha_y)[..., 0]  # (...)
            parts[f"{who}_anchor"] = _masked_mean(term, valid)
        total = total + lc.anchor_weight * (parts["ego_anchor"] + parts["nbr_anchor"])
    if lc.top_weight > 0:
        ego_top = top_mode_nll(outputs["ego_coef"], outputs["ego_sigma"], ego_log_pi, batch["ego_future"], ego_mask,
                               dt=config.dt, alpha_y=config.alpha_y)  # (B,)
        nbr_top = top_mode_nll(outputs["nbr_coef"], outputs["nbr_sigma"], nbr_log_pi, batch["nbr_future"], nbr_mask,
                               dt=config.dt, alpha_y=config.alpha_y)  # (B, N)
        parts["ego_top"] = _masked_mean(ego_top, ego_valid)
        parts["nbr_top"] = _masked_mean(nbr_top, nbr_valid)
        total = total + lc.top_weight * (parts["ego_top"] + parts["nbr_top"])
    parts["seg_ce"] = segmentation_ce(outputs["seg_logits"], batch["seg"], batch["has_seg"])
    total = total + config.seg_weight * parts["seg_ce"]
    if lc.aux_weight > 0 and "aux_light" in outputs and all(f in batch for f in SITUATION_FIELDS):
        aux = situation_loss(outputs, batch)
        parts.update(aux)
        total = total + lc.aux_weight * (aux["aux_light"] + aux["aux_lead"])
    return {"total": total, **parts}
