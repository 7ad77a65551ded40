"""The batched L-BFGS against scipy's L-BFGS-B, and its members against their separate runs."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
import torch

from flatgp_torch.gp.lbfgs import minimise

DTYPE = torch.float64
SHIFTS = torch.tensor([[1.0, 1.0], [-0.5, 2.0], [2.0, -1.0]], dtype=DTYPE)
CURVATURES = torch.tensor([100.0, 10.0, 30.0], dtype=DTYPE)


def rosenbrock(x: torch.Tensor, members: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Member :math:`b`: :math:`c_b (y - x^2)^2 + (1 - x)^2` in coordinates shifted by :math:`s_b`
    (minimum at :math:`s_b`), with its analytic gradient."""
    index = list(members)
    shifted = x - SHIFTS[index] + 1.0
    a, b = shifted[:, 0], shifted[:, 1]
    c = CURVATURES[index]
    f = c * (b - a**2) ** 2 + (1 - a) ** 2
    g = torch.stack([-4 * c * a * (b - a**2) - 2 * (1 - a), 2 * c * (b - a**2)], dim=-1)
    return f, g


X0 = torch.tensor([[-1.2, 1.0], [0.0, 0.0], [1.5, 1.5]], dtype=DTYPE)


def test_each_member_reaches_scipys_minimum() -> None:
    result = minimise(rosenbrock, X0, iterations=500, lr=1.0, tolerance=1e-14)
    assert result.stopped == ("converged",) * 3
    for b in range(3):

        def fun(x: np.ndarray, b: int = b) -> tuple[float, np.ndarray]:
            f, g = rosenbrock(torch.as_tensor(x, dtype=DTYPE)[None], (b,))
            return float(f[0]), g[0].numpy()

        reference = scipy.optimize.minimize(
            fun, X0[b].numpy(), jac=True, method="L-BFGS-B", options={"ftol": 1e-15, "gtol": 1e-10}
        )
        np.testing.assert_allclose(result.x[b].numpy(), reference.x, atol=1e-5)
        np.testing.assert_allclose(result.x[b].numpy(), SHIFTS[b].numpy(), atol=1e-5)


def test_a_batched_member_follows_its_separate_run() -> None:
    batched = minimise(rosenbrock, X0, iterations=60, lr=1.0, tolerance=1e-12)
    assert len(set(batched.steps)) > 1  # the members stop at different steps
    for b in range(3):

        def alone(x: torch.Tensor, members: tuple[int, ...], b: int = b):
            return rosenbrock(x, (b,))

        single = minimise(alone, X0[b : b + 1], iterations=60, lr=1.0, tolerance=1e-12)
        assert single.steps[0] == batched.steps[b] and single.stopped[0] == batched.stopped[b]
        np.testing.assert_array_equal(single.x[0].numpy(), batched.x[b].numpy())
        assert single.history[0] == batched.history[b]


def test_the_losses_never_increase_and_non_finite_trials_are_rejected() -> None:
    def walled(x: torch.Tensor, members: tuple[int, ...]):
        f, g = rosenbrock(x, members)
        outside = x[:, 0] > 0.5  # undefined beyond x0 = 0.5: the minimum (1, 1) is out of reach
        return torch.where(outside, torch.nan, f), g

    result = minimise(walled, X0[:1], iterations=200, lr=1.0, tolerance=1e-12)
    assert np.all(np.diff(result.history[0]) <= 0.0)
    assert result.x[0, 0] <= 0.5 and np.isfinite(float(result.loss[0]))


def test_a_non_finite_start_raises() -> None:
    def undefined(x: torch.Tensor, members: tuple[int, ...]):
        f, g = rosenbrock(x, members)
        return f * torch.nan, g

    with pytest.raises(ValueError, match="not finite at the initial point"):
        minimise(undefined, X0, iterations=5, lr=1.0, tolerance=1e-9)
