"""Refit the mixture weights of a trained PLOP as a classifier of the best mode, the other outputs frozen.

During training the weights chase a moving target: the mode that is best for a sample changes as
the means move, and the classifier lags behind them (measured: a checkpoint whose neighbour mode 3
was the min-ADE mode for 68 % of validation agents ranked mode 8 first for all of them). After
training the means are fixed, so the weights can be fitted to them exactly: the logit rows of each
head's last layer are refitted by cross-entropy against each agent's min-ADE mode (or the soft
target of ``LossConfig.mode_temperature``), on the features that layer sees, with everything else
frozen. Means, sigmas and segmentation are bit-for-bit unchanged; only pi changes.

The features are computed once (one forward pass over the split), the fit is a small multinomial
logistic regression per head (one per command for the ego, one for the neighbours). Fitting on the
validation split, as temperature scaling does, uses agents the regression did not memorise; the
test split stays untouched for reporting.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from plop_runtime.config import PLOPConfig
from plop_runtime.errors import DataError

from .data.dataset import collate, model_inputs
from .loss import agent_future_masks, has_future, mode_ade, mode_target
from .model import PLOP

REFIT_STEPS = 300
REFIT_LR = 0.05
REFIT_WEIGHT_DECAY = 1e-3  # on the change from the trained rows: keeps a head with few agents near them


@dataclass
class HeadFit:
    """Before / after cross-entropy and top-mode = best-mode rate of one head on its fitting agents."""

    head: str
    agents: int
    ce_before: float
    ce_after: float
    top1_before: float
    top1_after: float


@torch.no_grad()
def _collect(model: PLOP, dataset: Dataset, config: PLOPConfig, batch_size: int, temperature: float,
             progress: bool) -> dict[int, tuple[list[torch.Tensor], list[torch.Tensor]]]:
    """Per head index: (features (M, H) chunks, targets (M, K) chunks) of the agents it predicts."""
    from tqdm import tqdm

    heads = model.mixture_heads()
    captured: dict[int, torch.Tensor] = {}
    hooks = [h.out.register_forward_hook(lambda mod, args, out, i=i: captured.__setitem__(i, args[0].detach()))
             for i, h in enumerate(heads)]
    data: dict[int, tuple[list[torch.Tensor], list[torch.Tensor]]] = {i: ([], []) for i in range(len(heads))}
    nbr_index = len(heads) - 1
    try:
        loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate)
        for batch in tqdm(loader, desc="refit weights: features", disable=not progress, leave=False):
            out = model(**model_inputs(batch))
            ego_mask, nbr_mask = agent_future_masks(batch, torch.float32)  # (B, T), (B, N, T)
            ego_ade = mode_ade(out["ego_coef"], batch["ego_future"], ego_mask, config.dt)  # (B, K)
            ego_ok = has_future(ego_mask)  # (B,)
            for c in range(config.num_commands):
                sel = ego_ok & (batch["command"] == c)
                if sel.any():
                    data[c][0].append(captured[c][sel])
                    data[c][1].append(mode_target(ego_ade[sel], temperature))
            nbr_ok = has_future(nbr_mask)  # (B, N)
            if nbr_ok.any():
                nbr_ade = mode_ade(out["nbr_coef"], batch["nbr_future"], nbr_mask, config.dt)  # (B, N, K)
                data[nbr_index][0].append(captured[nbr_index][nbr_ok])
                data[nbr_index][1].append(mode_target(nbr_ade[nbr_ok], temperature))
    finally:
        for h in hooks:
            h.remove()
    return data


def refit_mode_weights(model: PLOP, dataset: Dataset, config: PLOPConfig, *, temperature: float = 0.0,
                       steps: int = REFIT_STEPS, batch_size: int = 32, progress: bool = False,
                       frozen: Sequence[nn.Module] = ()) -> list[HeadFit]:
    """Refit, in place, the logit rows of every head of ``model`` on ``dataset``; returns one HeadFit per head.

    A head without agents in ``dataset`` (a command the split never gives) keeps its rows. A head
    inside one of the ``frozen`` modules keeps its rows and gets no HeadFit.
    """
    if len(dataset) == 0:
        raise DataError("refit_mode_weights: the split is empty; nothing to fit the mixture weights on")
    started = time.perf_counter()
    was_training, emitted = model.training, model.emit_log_pi
    model.eval()
    model.emit_log_pi = False
    try:
        data = _collect(model, dataset, config, batch_size, temperature, progress)
    finally:
        model.train(was_training)
        model.emit_log_pi = emitted
    names = [f"ego/{c}" for c in config.commands] + ["nbr"]
    fits = []
    kept = {id(m) for module in frozen for m in module.modules()}
    for i, head in enumerate(model.mixture_heads()):
        if id(head) in kept:
            continue
        feats, targets = data[i]
        if not feats:
            fits.append(HeadFit(names[i], 0, float("nan"), float("nan"), float("nan"), float("nan")))
            continue
        x, q = torch.cat(feats), torch.cat(targets)  # (M, H), (M, K)
        rows = head.logit_rows
        w0, b0 = head.out.weight[rows].detach().clone(), head.out.bias[rows].detach().clone()  # (K, H), (K,)
        w, b = w0.clone().requires_grad_(True), b0.clone().requires_grad_(True)
        opt = torch.optim.Adam([w, b], lr=REFIT_LR)

        def loss_of(w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return -(q * torch.log_softmax(x @ w.T + b, dim=-1)).sum(-1).mean()

        def top1(w: torch.Tensor, b: torch.Tensor) -> float:
            return float(((x @ w.T + b).argmax(-1) == q.argmax(-1)).float().mean())

        with torch.no_grad():
            before, top_before = float(loss_of(w0, b0)), top1(w0, b0)
        for _ in range(steps):
            opt.zero_grad()
            penalty = REFIT_WEIGHT_DECAY * ((w - w0).pow(2).sum() + (b - b0).pow(2).sum())
            (loss_of(w, b) + penalty).backward()
            opt.step()
        with torch.no_grad():
            head.out.weight[rows] = w.detach()
            head.out.bias[rows] = b.detach()
            fits.append(HeadFit(names[i], len(x), before, float(loss_of(w, b)), top_before, top1(w, b)))
    if progress:
        from tqdm import tqdm

        tqdm.write(f"refitted the mixture weights of {len(fits)} heads in {time.perf_counter() - started:.1f} s: " +
                   ", ".join(f"{f.head} top1 {f.top1_before:.2f}->{f.top1_after:.2f} ({f.agents})"
                             for f in fits if f.agents))
    return fits
