"""``solve_filter`` dispatches several outputs or inputs to the multi-input filter."""

from __future__ import annotations

import numpy as np
import pytest

from flatgp_torch.control import solve_filter, solve_multi_input_filter
from flatgp_torch.control.settings import FilterSettings


def _instance(rng: np.random.Generator, p: int, m: int) -> dict:
    factors = rng.normal(size=(p, m + 1, m + 1)) * 0.3
    return {
        "c": rng.normal(size=(p, m + 1)),
        "Sigma": factors.transpose(0, 2, 1) @ factors,
        "v_des": rng.normal(size=p),
        "v_nom": rng.normal(size=p),
        "w": rng.normal(size=p),
        "h": float(rng.normal()),
    }


@pytest.mark.parametrize("method", ["exact", "clarabel"])
def test_two_outputs_two_inputs_go_to_the_multi_input_filter(method: str) -> None:
    rng = np.random.default_rng(3)
    for _ in range(5):
        data = _instance(rng, 2, 2)
        bounds = {"u_min": np.array([-1.0, -0.5]), "u_max": np.array([1.0, 0.5])}
        ours = solve_filter(**data, **bounds, method=method)
        direct = "direct" if method == "exact" else "clarabel"
        reference = solve_multi_input_filter(**data, **bounds, method=direct)
        assert ours.u.shape == (2,)
        np.testing.assert_allclose(ours.u, reference.u, atol=1e-9)
        assert np.all(ours.u >= bounds["u_min"] - 1e-9) and np.all(ours.u <= bounds["u_max"] + 1e-9)


def _objective(data: dict, u: float, beta_half: float, rho: float) -> float:
    """The filter objective with the slack eliminated, d = max(CLF excess, 0), written here from
    the problem statement (independent of both solvers)."""
    x = np.array([1.0, u])
    mean, var = float(data["c"][0] @ x), float(x @ data["Sigma"][0] @ x)
    w = float(data["w"][0])
    excess = 2 * w * (mean - float(data["v_nom"][0])) + 2 * abs(w) * beta_half * np.sqrt(var)
    d = max(excess - data["h"], 0.0)
    return (mean - float(data["v_des"][0])) ** 2 + var + rho * d**2


def test_one_output_as_a_matrix_equals_the_scalar_exact_filter() -> None:
    """``c`` of shape (1, 2) takes the multi-input path; it must agree with the 1-D exact
    solver on the same problem, compared by objective (Clarabel's interior-point tolerance
    leaves u ~1e-5 off on flat objectives)."""
    settings = FilterSettings()
    rng = np.random.default_rng(4)
    for _ in range(20):
        data = _instance(rng, 1, 1)
        matrix = solve_filter(**data, u_min=np.array([-2.0]), u_max=np.array([2.0]))
        scalar = solve_filter(
            data["c"][0], data["Sigma"][0], v_des=float(data["v_des"][0]),
            v_nom=float(data["v_nom"][0]), w=float(data["w"][0]), h=data["h"],
            u_min=-2.0, u_max=2.0, method="exact",
        )  # fmt: skip
        ours = _objective(data, float(matrix.u[0]), settings.beta_half, settings.rho)
        exact = _objective(data, scalar.u, settings.beta_half, settings.rho)
        assert ours - exact <= 1e-7 * (1.0 + abs(exact))
