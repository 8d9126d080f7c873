"""Fine-tuning a channel-pruned PLOP, with or without distillation from the unpruned model.

The distillation term compares the student's mixture with the teacher's, mode by mode (the student
was sliced from the teacher, so mode k of one is mode k of the other), on every agent the batch has
(the ego of every sample, the neighbours present in ``nbr_mask``):

    L_distill = sum_(ego, nbr) mean_agents [ mean_k sum_(axis, t) KL(N(mu_t, sigma_t) || N(mu_s, sigma_s))
                                             + sum_k pi_t (log pi_t - log pi_s) ]                  (nats)

with mu the mode means sampled at t = dt .. T dt from the polynomial coefficients and
KL(N_t || N_s) = log(sigma_s / sigma_t) + (sigma_t^2 + (mu_t - mu_s)^2) / (2 sigma_s^2) - 1/2 per step
and axis; the ego's mean and the neighbours' mean are added, each over its own agents (a frozen
neighbour path then costs the ego nothing). Summed over the steps like the training NLL, the term has
the NLL's scale, so at weight 1 the teacher's twelve modes, not only the one nearest the ground
truth, shape every student mode. (The previous form, L1 distances of the means in metres and of log
sigma averaged over modes and steps, had about a thousandth of the NLL's gradient: at weight 1 it
changed nothing, issue-11 note.) Those two L1 distances are still reported, not optimised.
Fine-tuning minimises ``plop_loss + distill_weight * L_distill``; ``distill_weight = 0`` is plain
fine-tuning (no teacher is run).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset, RandomSampler

from plop_runtime.config import PLOPConfig

from ..data.dataset import collate
from ..loss import LossConfig, mode_means, present_neighbours
from ..model import PLOP


def distill_loss(student: dict[str, torch.Tensor], teacher: dict[str, torch.Tensor], nbr_mask: torch.Tensor,
                 config: PLOPConfig) -> dict[str, torch.Tensor]:
    """The terms of the module docstring as scalars: ``distill_gauss`` (the modes' Gaussian KL),
    ``distill_pi`` and their sum ``distill`` (the objective); ``distill_mean`` (metres) and
    ``distill_sigma`` (|log ratio|), means over modes, axes and steps, reported only.

    student / teacher: model outputs (ego_coef (B, K, 2, D), ego_sigma (B, K, 2, T), ego_pi (B, K) and
    the nbr_* of shape (B, N, ...)); nbr_mask (B, N), 1 where a neighbour is present.
    """
    eps = 1e-12
    weights = {"ego": torch.ones(student["ego_pi"].shape[0], dtype=student["ego_pi"].dtype),
               "nbr": present_neighbours(nbr_mask).to(student["nbr_pi"].dtype)}  # (B,), (B, N)
    parts: dict[str, torch.Tensor] = {}
    for who, w in weights.items():
        t_mu = mode_means(teacher[f"{who}_coef"].detach(), config.horizon, config.dt)  # (..., K, 2, T)
        s_mu = mode_means(student[f"{who}_coef"], config.horizon, config.dt)
        t_sigma, s_sigma = teacher[f"{who}_sigma"].detach(), student[f"{who}_sigma"]  # (..., K, 2, T)
        log_ratio = torch.log(s_sigma) - torch.log(t_sigma)
        gauss = log_ratio + (t_sigma ** 2 + (t_mu - s_mu) ** 2) / (2 * s_sigma ** 2) - 0.5  # (..., K, 2, T)
        p_t = teacher[f"{who}_pi"].detach()  # (..., K)
        kl = (p_t * (torch.log(p_t + eps) - torch.log(student[f"{who}_pi"] + eps))).sum(-1)  # (...)
        terms = {"gauss": gauss.sum(dim=(-2, -1)).mean(-1), "pi": kl,
                 "mean": (s_mu - t_mu).abs().mean(dim=(-3, -2, -1)).detach(),
                 "sigma": log_ratio.abs().mean(dim=(-3, -2, -1)).detach()}  # each (...)
        agents = torch.clamp(w.sum(), min=1.0)
        for key, value in terms.items():  # the ego's mean plus the neighbours' mean, as plop_loss sums its NLLs
            parts[f"distill_{key}"] = parts.get(f"distill_{key}", 0.0) + (value * w).sum() / agents
    parts["distill"] = parts["distill_gauss"] + parts["distill_pi"]
    return parts


@dataclass(frozen=True)
class FineTuneConfig:
    """A bounded fine-tuning run: ``steps`` RAdam steps of ``batch_size`` at ``lr`` (cosine decay);
    ``precision`` as plop_deploy.train's (the student's and teacher's encoders under bf16 autocast);
    ``freeze_unpruned``: the submodules pruning left untouched (:func:`pruned_modules`) keep their
    weights and batch-norm statistics, so fine-tuning cannot drift what it did not cut."""

    steps: int = 100
    batch_size: int = 16
    lr: float = 5e-4
    distill_weight: float = 1.0
    seed: int = 0
    precision: str = "fp32"
    freeze_unpruned: bool = True

    def __post_init__(self) -> None:
        from .channels import PruneChannelsError
        from ..train import PRECISIONS

        if self.steps < 0 or self.batch_size < 1 or not self.lr > 0 or self.distill_weight < 0:
            raise PruneChannelsError(f"fine-tuning needs steps >= 0, batch_size >= 1, lr > 0 and distill_weight "
                                     f">= 0; got {self}")
        if self.precision not in PRECISIONS:
            raise PruneChannelsError(f"precision must be one of {list(PRECISIONS)}, got {self.precision!r}")

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def pruned_modules(source: PLOP, pruned: PLOP) -> list[str]:
    """The top-level submodules of ``pruned`` that pruning can have changed: :attr:`PLOP.image_path`
    when every submodule whose parameters changed shape lies on it (what plop_deploy.compress.channels
    cuts), else every submodule."""
    before = dict(source.named_parameters())
    changed = {name.split(".")[0] for name, p in pruned.named_parameters() if before[name].shape != p.shape}
    path = set(PLOP.image_path)
    return sorted(path if changed <= path else {name for name, _ in pruned.named_children()})


def fine_tune(student: PLOP, train_set: Dataset, ft: FineTuneConfig, *, teacher: PLOP | None = None,
              loss_config: LossConfig | None = None, progress: bool = True,
              trainable: list[str] | None = None) -> dict[str, Any]:
    """Fine-tune ``student`` in place on ``train_set``; with ``teacher`` and ``ft.distill_weight > 0`` the
    distillation term is added. ``trainable``: the top-level submodules that train (None: all); the
    others keep their weights and batch-norm statistics. Returns the mean losses of the first and last
    tenth of the steps, the frozen submodules and the time."""
    from tqdm import tqdm

    from ..train import encoder_dtype, resolve_precision, scheduled_lr, train_step

    torch.manual_seed(ft.seed)
    config = student.config
    use_teacher = teacher is not None and ft.distill_weight > 0
    precision = resolve_precision(ft.precision)
    student.encoder_dtype = encoder_dtype(precision)
    student.conv_memory_format_(torch.channels_last)  # as plop-train: NHWC convolutions are faster
    if use_teacher:
        teacher.eval()
        teacher.encoder_dtype = encoder_dtype(precision)
        teacher.conv_memory_format_(torch.channels_last)
    frozen = [] if trainable is None else [name for name, _ in student.named_children() if name not in trainable]
    for name in frozen:
        getattr(student, name).requires_grad_(False)
    student.train()
    for name in frozen:
        getattr(student, name).eval()  # batch norms keep their statistics
    student.emit_log_pi = True
    optimizer = torch.optim.RAdam([p for p in student.parameters() if p.requires_grad], lr=ft.lr)
    sampler = RandomSampler(train_set, replacement=True, num_samples=max(1, ft.steps * ft.batch_size),
                            generator=torch.Generator().manual_seed(ft.seed))
    loader = DataLoader(train_set, batch_size=ft.batch_size, sampler=sampler, collate_fn=collate)
    history: list[dict[str, float]] = []

    def distill_term(outputs: dict[str, torch.Tensor], inputs: dict[str, torch.Tensor]):
        with torch.no_grad():
            target = teacher(**inputs)
        parts = distill_loss(outputs, target, inputs["nbr_mask"], config)
        return ft.distill_weight * parts["distill"], parts

    start = time.perf_counter()
    for step, batch in enumerate(tqdm(loader, total=ft.steps, desc="fine-tune", disable=not progress)):
        if step >= ft.steps:
            break
        batch = {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}
        for group in optimizer.param_groups:
            group["lr"] = scheduled_lr(ft.lr, step, ft.steps)
        losses = train_step(student, optimizer, batch, config, loss_config,
                            extra_loss=distill_term if use_teacher else None)
        history.append(losses | {"objective": losses.get("objective", losses["total"])})
    student.emit_log_pi = False
    student.requires_grad_(True)
    student.encoder_dtype = None
    student.conv_memory_format_(torch.contiguous_format)
    if use_teacher:
        teacher.encoder_dtype = None
        teacher.conv_memory_format_(torch.contiguous_format)
    student.eval()
    tenth = max(1, len(history) // 10)

    def mean(rows: list[dict[str, float]]) -> dict[str, float]:
        keys = rows[0].keys() if rows else ()
        return {k: sum(r[k] for r in rows) / len(rows) for k in keys if all(math.isfinite(r[k]) for r in rows)}

    return {"steps": len(history), "seconds": round(time.perf_counter() - start, 1), "teacher": use_teacher,
            "precision_used": precision, "frozen": frozen,
            "first_tenth": mean(history[:tenth]), "last_tenth": mean(history[-tenth:])}
