"""Polynomial maths in torch, the twin of ``plop_runtime.poly`` (tested equal to it)."""

from __future__ import annotations

import torch


def time_grid(horizon: int, dt: float, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """t = dt .. horizon*dt, shape (T,)."""
    return dt * torch.arange(1, horizon + 1, dtype=dtype)


def basis(times: torch.Tensor, degree: int) -> torch.Tensor:
    """(T, D) with columns t^D, t^(D-1), ..., t (highest power first, no constant)."""
    p = torch.arange(degree, 0, -1, dtype=times.dtype)
    return times[:, None] ** p[None, :]


def evaluate(coef: torch.Tensor, basis_td: torch.Tensor) -> torch.Tensor:
    """coef (..., D) at the basis' times: (..., T)."""
    return torch.einsum("...d,td->...t", coef, basis_td)
