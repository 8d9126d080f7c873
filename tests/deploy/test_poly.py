"""Training computes its polynomial maths from plop_runtime.poly, bit for bit the runtime's.

The loss evaluates each mode's mean on ``plop_runtime.poly.basis`` and the model scales its raw
coefficients by ``plop_runtime.poly.coef_gain``: there is no second implementation to drift.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from plop_deploy.loss import mode_means
from plop_deploy.model import PLOP, MixtureHead
from plop_runtime import poly
from plop_runtime.config import PLOPConfig


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("horizon,dt,degree", [(40, 0.1, 4), (7, 0.25, 2), (12, 0.3, 1)])
def test_loss_means_are_the_runtime_basis_bit_for_bit(horizon: int, dt: float, degree: int, dtype) -> None:
    basis = poly.basis(poly.time_grid(horizon, dt), degree)  # (T, D) float64
    # One-hot coefficients read the basis back out column by column: any re-computation shows.
    eye = torch.eye(degree, dtype=dtype)  # (D, D)
    got = mode_means(eye, horizon, dt).numpy()  # (D, T)
    np.testing.assert_array_equal(got, basis.T.astype(got.dtype))


def test_loss_means_equal_runtime_evaluate() -> None:
    rng = np.random.default_rng(0)
    coef = rng.normal(size=(3, 5, 2, 4))  # (B, K, 2, D)
    got = mode_means(torch.from_numpy(coef), 40, 0.1).numpy()  # (B, K, 2, T)
    want = poly.evaluate(coef, poly.time_grid(40, 0.1))
    # Same basis bits; only the order of the four-term sums may differ between the two einsums.
    np.testing.assert_allclose(got, want, rtol=1e-15, atol=1e-13)


@pytest.mark.parametrize("changes", [{}, {"horizon": 7, "dt": 0.3, "coef_scale": 3.7}])
def test_model_coefficient_gain_is_the_runtimes(changes: dict) -> None:
    cfg = PLOPConfig.preset("tiny").replace(**changes)
    want = poly.coef_gain(cfg.degree, cfg.horizon * cfg.dt, cfg.coef_scale).astype(np.float32)
    heads = [m for m in PLOP(cfg).modules() if isinstance(m, MixtureHead)]
    assert len(heads) == cfg.num_commands + 1
    for head in heads:
        assert head.coef_gain.dtype == torch.float32 and np.array_equal(head.coef_gain.numpy(), want)


def test_coef_gain_moves_scale_metres_at_the_horizon() -> None:
    gain = poly.coef_gain(4, 4.0, 10.0)
    # A unit raw coefficient on each power alone reaches exactly 10 m at t = 4 s.
    np.testing.assert_allclose(poly.evaluate(np.diag(gain), [4.0])[:, 0], 10.0, rtol=1e-15)


def test_known_polynomial() -> None:
    # m(t) = 1 t^4 - 2 t^3 + 0.5 t^2 + 3 t at t = 2: 16 - 16 + 2 + 6 = 8
    coef = np.array([[1.0, -2.0, 0.5, 3.0]])
    assert poly.evaluate(coef, [2.0]).item() == pytest.approx(8.0)
    assert poly.evaluate(coef, [2.0], derivative=1).item() == pytest.approx(4 * 8 - 6 * 4 + 2 + 3)
