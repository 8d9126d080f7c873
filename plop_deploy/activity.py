"""Is every sensor read? The activity of each branch that feeds the heads (issue 24).

The losses alone cannot say whether the network uses its camera: the segmentation loss falls through
the U-Net skips while the image code stays constant, and the trajectories then follow the motion
prior. What shows it is each fusion input's spread across samples and the gradient reaching each
encoder:

- ``spread``: for a code (B, C), the mean over units of the standard deviation across the batch,
  over the mean absolute value of the code: 0 for a code that is the same for every input (a dead
  branch), of order 1 for one that varies as much as it is large. Neighbour codes count present
  neighbours only.
- ``grad``: the norm of the gradient over an encoder's parameters after a backward pass.

:func:`branch_codes` reads the four codes with forward hooks, without changing the model's outputs;
train.py writes both figures in every epoch line and in the checkpoint meta.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Mapping

import torch
from torch import nn

# Fusion input -> the submodule whose output it is (PLOP attribute names).
BRANCHES: dict[str, str] = {"image": "image_code", "bev": "bev_encoder", "ego": "ego_encoder", "nbr": "nbr_encoder"}
# Encoder -> the submodules whose parameters make it (the gradient that reaches a sensor's path).
ENCODERS: dict[str, tuple[str, ...]] = {"image": ("image_encoder", "image_code"), "bev": ("bev_encoder",),
                                        "ego": ("ego_encoder",), "nbr": ("nbr_encoder",)}


@contextmanager
def branch_codes(model: nn.Module) -> Iterator[dict[str, torch.Tensor]]:
    """While active, every forward of ``model`` (a PLOP) stores its fusion inputs in the yielded dict:
    image (B, Ci), bev (B, Cb), ego (B, He), nbr (B * N, Hn), detached."""
    codes: dict[str, torch.Tensor] = {}
    handles = []
    for name, attr in BRANCHES.items():
        def hook(_module, _inputs, output, name=name):
            codes[name] = output.detach()
        handles.append(getattr(model, attr).register_forward_hook(hook))
    try:
        yield codes
    finally:
        for h in handles:
            h.remove()


def spread(code: torch.Tensor, mask: torch.Tensor | None = None, eps: float = 1e-12) -> float:
    """mean_u std_b(code[b, u]) / mean_{b,u} |code[b, u]| over the rows where ``mask`` (B,) is set;
    NaN with fewer than two rows."""
    code = code.float().flatten(1)  # (B, C)
    if mask is not None:
        code = code[mask.reshape(-1) > 0.5]
    if code.shape[0] < 2:
        return float("nan")
    return float(code.std(dim=0).mean() / (code.abs().mean() + eps))


def code_spreads(codes: Mapping[str, torch.Tensor], nbr_mask: torch.Tensor | None = None) -> dict[str, float]:
    """:func:`spread` of each code :func:`branch_codes` caught (neighbours: present rows only)."""
    return {name: spread(code, nbr_mask if name == "nbr" else None) for name, code in codes.items()}


def encoder_grad_norms(model: nn.Module) -> dict[str, float]:
    """The gradient norm over each encoder's parameters (after ``backward``; 0 where none arrived)."""
    out = {}
    for name, attrs in ENCODERS.items():
        grads = [p.grad.detach().float().norm() for a in attrs for p in getattr(model, a).parameters()
                 if p.grad is not None]
        out[name] = float(torch.stack(grads).norm()) if grads else 0.0
    return out


class ActivityMeter:
    """Running means of the code spreads and encoder gradient norms over an epoch's batches."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, values: Mapping[str, float], prefix: str) -> None:
        for name, value in values.items():
            if value == value:  # NaN (too few rows) is left out
                key = f"{prefix}_{name}"
                self.sums[key] = self.sums.get(key, 0.0) + float(value)
                self.counts[key] = self.counts.get(key, 0) + 1

    def means(self) -> dict[str, float]:
        return {k: self.sums[k] / self.counts[k] for k in sorted(self.sums)}
