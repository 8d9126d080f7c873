"""plop_deploy.poly (torch, used by the loss) computes what plop_runtime.poly (numpy, the runtime) computes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from plop_deploy import poly as tpoly
from plop_runtime import poly as npoly


@pytest.mark.parametrize("horizon,dt", [(40, 0.1), (7, 0.25)])
def test_time_grid(horizon: int, dt: float) -> None:
    np.testing.assert_allclose(tpoly.time_grid(horizon, dt, torch.float64).numpy(), npoly.time_grid(horizon, dt),
                               rtol=0, atol=1e-15)


@pytest.mark.parametrize("degree", [1, 2, 4])
def test_basis_and_evaluate(degree: int) -> None:
    rng = np.random.default_rng(degree)
    times = npoly.time_grid(40, 0.1)
    coef = rng.normal(size=(3, 5, 2, degree))
    b_t = tpoly.basis(torch.from_numpy(times), degree)
    np.testing.assert_allclose(b_t.numpy(), npoly.basis(times, degree), rtol=1e-14)
    got = tpoly.evaluate(torch.from_numpy(coef), b_t).numpy()
    np.testing.assert_allclose(got, npoly.evaluate(coef, times), rtol=1e-12, atol=1e-12)
    # float32, the training dtype, within float32 rounding of the float64 reference
    got32 = tpoly.evaluate(torch.from_numpy(coef).float(), tpoly.basis(torch.from_numpy(times).float(), degree))
    np.testing.assert_allclose(got32.numpy(), npoly.evaluate(coef, times), rtol=1e-5, atol=1e-5)


def test_known_polynomial() -> None:
    # m(t) = 1 t^4 - 2 t^3 + 0.5 t^2 + 3 t at t = 2: 16 - 16 + 2 + 6 = 8
    coef = torch.tensor([[1.0, -2.0, 0.5, 3.0]], dtype=torch.float64)
    times = torch.tensor([2.0], dtype=torch.float64)
    assert tpoly.evaluate(coef, tpoly.basis(times, 4)).item() == pytest.approx(8.0)
    assert npoly.evaluate(coef.numpy(), times.numpy()).item() == pytest.approx(8.0)
