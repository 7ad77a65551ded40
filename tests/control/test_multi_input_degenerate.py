"""Degenerate filters and the trusted per-step path, against independent truth.

* Flat objectives (a curvature at or below the rounding level, no finite bounds): every path, the
  scalar exact and Clarabel filters and both multi-input paths, returns a bounded input whose
  objective (written from the problem statement, tests/helpers/multi_input_reference.py) is the
  analytic minimum of the problem to rounding; a subnormal curvature is no input effect.
* ``MultiInputFilter.solve_form`` (no shape checks, no projection) against scipy's L-BFGS-B on the
  same objective, and its never-raise rule on non-finite data.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatgp_torch.control.multi_input_filter import (
    MULTI_INPUT_METHODS,
    MultiInputFilter,
    solve_multi_input_filter,
)
from flatgp_torch.control.socp import solve_filter, solve_filter_batch
from tests.helpers.budget import examples
from tests.helpers.multi_input_reference import (
    FAMILIES,
    RELATIVE_GAP,
    Instance,
    chance_of,
    objective,
    random_instance,
    reference_minimum,
)


def scalar_instance(scale: float, c1: float, bounded: bool) -> Instance:
    """p = m = 1, Sigma = scale I, a CLF row that the input cannot change materially."""
    lower, upper = (-3.0, 4.0) if bounded else (-math.inf, math.inf)
    return Instance(
        np.array([[0.3, c1]]), scale * np.eye(2)[None], np.array([1.5]), np.array([0.2]),
        np.array([0.7]), -0.3, np.array([lower]), np.array([upper]),
    )  # fmt: skip


def analytic_minimum(instance: Instance) -> float:
    r"""min_u J(u) of a scalar instance whose CLF row is u-independent to rounding: the quadratic
    q_a u^2 + q_b u + q_c (of c and Sigma, written out) minimised in closed form, clipped to the
    bounds, plus the CLF penalty at u = 0."""
    (c0, c1), ((s00, s01), (_, s11)) = instance.c[0], instance.sigma[0]
    offset = c0 - instance.v_des[0]
    qa, qb, qc = c1 * c1 + s11, 2 * (c1 * offset + s01), offset * offset + s00
    u = 0.0 if qa == 0 else float(np.clip(-qb / (2 * qa), instance.u_min[0], instance.u_max[0]))
    penalty = objective(instance, np.zeros(1)) - qc
    return (qa * u + qb) * u + qc + penalty


def all_paths(instance: Instance) -> dict[str, tuple[float, str]]:
    """u and status of every path on a scalar instance."""
    bounds = {"u_min": float(instance.u_min[0]), "u_max": float(instance.u_max[0])}
    args = {
        "v_des": float(instance.v_des[0]), "v_nom": float(instance.v_nom[0]),
        "w": float(instance.w[0]), "h": instance.h,
    }  # fmt: skip
    results = {}
    for method in ("exact", "clarabel"):
        solution = solve_filter(instance.c[0], instance.sigma[0], **args, **bounds, method=method)
        results[method] = (float(solution.u), str(solution.status))
    batch = solve_filter_batch(instance.c, instance.sigma, **args, **bounds)
    results["batch"] = (float(batch.u[0]), str(batch.status[0]))
    for method in MULTI_INPUT_METHODS:
        solution = solve_multi_input_filter(
            instance.c[0], instance.sigma[0], **instance.kwargs(), **bounds, method=method
        )
        results[f"multi {method}"] = (float(solution.u[0]), str(solution.status))
    return results


@pytest.mark.parametrize("scale", [5e-324, 1e-310, 1e-300, 1e-200])
@pytest.mark.parametrize("c1", [0.0, 1e-200, 1e-160])
@pytest.mark.parametrize("bounded", [False, True])
def test_flat_objectives_give_the_minimum_with_a_bounded_input(scale, c1, bounded) -> None:
    """Sigma = 5e-324 I once gave u ~ 1e123 on one path and ~0 on the other. Now every path's
    objective is the analytic minimum to rounding and without bounds every input is small."""
    instance = scalar_instance(scale, c1, bounded)
    truth = analytic_minimum(instance)
    subnormal = c1 * c1 + scale < np.finfo(float).tiny  # the curvature q_a has lost its bits
    for path, (u, status) in all_paths(instance).items():
        if subnormal:  # no input effect: whatever exact arithmetic says about u ~ 1e160
            assert (u, status) == (0.0, "fallback:no_input_effect"), path
            continue
        assert objective(instance, np.array([u])) <= truth * (1 + 1e-12), (path, u, status)
        if not bounded:  # no input of 1e82: within the flat rule's unit of 0
            assert abs(u) < 1.0, (path, u, status)


def test_bound_solutions_stand_even_when_they_gain_little_over_zero() -> None:
    """A box [-3e-122, 0] with the tracking minimum at -1: the bound -3e-122 is the exact
    optimum (its KKT conditions hold), although 0 has the same objective to rounding."""
    args = {"v_des": 1.0, "v_nom": 0.0, "w": 0.0, "h": 0.0, "u_min": -3e-122}
    for upper in (0.0, math.inf):  # boxed, and one-sided (0 then 3e-122 away: no flat valley)
        exact = solve_filter(
            np.array([0.0, -1.0]), np.zeros((2, 2)), **args, u_max=upper, method="exact"
        )
        assert exact.u == -3e-122


@pytest.mark.parametrize("method", MULTI_INPUT_METHODS)
@settings(max_examples=examples(40), deadline=None)
@given(seed=st.integers(0, 2**32 - 1), family=st.sampled_from(FAMILIES))
def test_solve_form_matches_an_independent_solver(method: str, seed: int, family: str) -> None:
    rng = np.random.default_rng(seed)
    instance = random_instance(rng, family)
    solver = MultiInputFilter(
        2, 2, u_min=instance.u_min, u_max=instance.u_max, chance=chance_of(instance),
        method=method,
    )  # fmt: skip
    solution = solver.solve_form(
        instance.c, instance.sigma, v_des=instance.v_des, v_nom=instance.v_nom, w=instance.w,
        h=instance.h, z=instance.z,
    )  # fmt: skip
    assert not solution.fallback, solution.status
    ours = objective(instance, solution.u)
    reference, _ = reference_minimum(instance, rng)
    assert ours <= reference + RELATIVE_GAP * (1.0 + abs(reference)), (ours, reference)
    assert solution.d >= 0.0 and np.all(solution.chance_slacks >= 0.0)


@pytest.mark.parametrize("method", MULTI_INPUT_METHODS)
@pytest.mark.parametrize("field", ["c", "sigma", "v_des", "v_nom", "w", "h"])
def test_solve_form_falls_back_on_nonfinite_data(method: str, field: str) -> None:
    instance = random_instance(np.random.default_rng(7), "generic")
    data = {
        "c": instance.c.copy(), "sigma": instance.sigma.copy(), "v_des": instance.v_des.copy(),
        "v_nom": instance.v_nom.copy(), "w": instance.w.copy(), "h": instance.h,
    }  # fmt: skip
    if field == "h":
        data["h"] = math.inf
    else:
        data[field].flat[0] = math.nan
    solver = MultiInputFilter(2, 2, u_min=instance.u_min, u_max=instance.u_max, method=method)
    solution = solver.solve_form(
        data["c"], data["sigma"], v_des=data["v_des"], v_nom=data["v_nom"], w=data["w"],
        h=data["h"],
    )  # fmt: skip
    assert solution.status == "fallback:nonfinite_input"
    np.testing.assert_array_equal(solution.u, np.clip(0.0, instance.u_min, instance.u_max))
    assert math.isnan(solution.d)
