"""The multi-input filter against independent truth.

* scipy's L-BFGS-B (many starts) on the eliminated-slack objective written from the problem
  statement (tests/helpers/multi_input_reference.py): our objective is never worse beyond the
  solver tolerance, for both paths and every degenerate family;
* p = m = 1: the scalar filter's exact 1-D solver (``solve_filter(method="exact")``);
* the chance constraints: their discretisation against ``scipy.linalg.expm`` and their probability
  against Monte Carlo sampling of the GP's flat input.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from flatgp_torch.control.chance_constraints import (
    ChanceConstraint,
    FlatStateChanceConstraints,
    discretised_integrator_chains,
)
from flatgp_torch.control.multi_input_filter import (
    MULTI_INPUT_METHODS,
    MultiInputFilter,
    solve_multi_input_filter,
)
from flatgp_torch.control.socp import solve_filter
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


def solve(instance: Instance, method: str):
    return solve_multi_input_filter(
        instance.c, instance.sigma, **instance.kwargs(), u_min=instance.u_min,
        u_max=instance.u_max, method=method, chance=chance_of(instance), z=instance.z,
    )  # fmt: skip


@pytest.mark.parametrize("method", MULTI_INPUT_METHODS)
@settings(max_examples=examples(60), deadline=None)
@given(seed=st.integers(0, 2**32 - 1), family=st.sampled_from(FAMILIES))
def test_objective_matches_an_independent_solver(method: str, seed: int, family: str) -> None:
    rng = np.random.default_rng(seed)
    instance = random_instance(rng, family)
    solution = solve(instance, method)
    assert not solution.fallback, solution.status
    assert np.all(solution.u >= instance.u_min) and np.all(solution.u <= instance.u_max)
    ours = objective(instance, solution.u)
    reference, _ = reference_minimum(instance, rng)
    assert ours <= reference + RELATIVE_GAP * (1.0 + abs(reference)), (ours, reference)
    # the slacks reported are the ones the returned input needs
    assert solution.d >= 0.0 and np.all(solution.chance_slacks >= 0.0)
    assert len(solution.chance_slacks) == len(instance.chance)


@settings(max_examples=examples(200), deadline=None)
@given(seed=st.integers(0, 2**32 - 1), family=st.sampled_from(FAMILIES[:5]))
def test_single_input_single_output_reproduces_the_scalar_exact_filter(
    seed: int, family: str
) -> None:
    rng = np.random.default_rng(seed)
    instance = random_instance(rng, family, p=1, m=1)
    bounds = {"u_min": float(instance.u_min[0]), "u_max": float(instance.u_max[0])}
    scalar = solve_filter(
        instance.c[0], instance.sigma[0], v_des=float(instance.v_des[0]),
        v_nom=float(instance.v_nom[0]), w=float(instance.w[0]), h=instance.h, **bounds,
        method="exact",
    )  # fmt: skip
    ours = solve_multi_input_filter(instance.c[0], instance.sigma[0], **instance.kwargs(), **bounds)
    exact_value = objective(instance, np.array([scalar.u]))
    ours_value = objective(instance, ours.u)
    assert ours.u.shape == (1,)
    assert ours_value <= exact_value + RELATIVE_GAP * (1.0 + abs(exact_value))
    assert math.isclose(ours.d, scalar.d, rel_tol=1e-3, abs_tol=1e-5)


@pytest.mark.parametrize("method", MULTI_INPUT_METHODS)
def test_nonfinite_data_fall_back_to_the_clipped_zero_without_raising(method: str) -> None:
    instance = random_instance(np.random.default_rng(0), "generic")
    instance.c[1, 2] = math.nan
    solution = solve(instance, method)
    assert solution.status == "fallback:nonfinite_input"
    np.testing.assert_array_equal(solution.u, np.clip(0.0, instance.u_min, instance.u_max))
    assert math.isnan(solution.d)


@pytest.mark.parametrize("method", MULTI_INPUT_METHODS)
def test_no_input_effect_falls_back(method: str) -> None:
    instance = random_instance(np.random.default_rng(1), "generic")
    instance.c[:, 1:] = 0.0
    instance.sigma[:] = 0.0
    instance.sigma[:, 0, 0] = 0.5
    solution = solve(instance, method)
    assert solution.status == "fallback:no_input_effect"
    assert solution.fallback
    np.testing.assert_array_equal(solution.u, np.clip(0.0, instance.u_min, instance.u_max))


def test_solver_failure_falls_back_to_the_clipped_unconstrained_minimiser() -> None:
    instance = random_instance(np.random.default_rng(2), "active")
    solver = MultiInputFilter(2, 2, u_min=instance.u_min, u_max=instance.u_max, max_iter=1)
    solution = solver.solve(instance.c, instance.sigma, **instance.kwargs())
    assert solution.status == "fallback:max_iterations"
    gram = sum(
        np.outer(r, r) for r in np.vstack([instance.c - np.outer(instance.v_des, [1, 0, 0])])
    )
    gram = gram + instance.sigma.sum(axis=0)
    free = np.linalg.solve(gram[1:, 1:], -gram[1:, 0])
    np.testing.assert_allclose(
        solution.u, np.clip(free, instance.u_min, instance.u_max), rtol=1e-10
    )


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"u_min": [1.0, 0.0], "u_max": [0.0, 0.0]}, "u_min must be <= u_max"),
        ({"u_min": [math.nan, 0.0]}, "u_min"),
        ({"rho": 0.0}, "rho"),
        ({"beta_half": -1.0}, "beta_half"),
        ({"method": "exact"}, "method"),
    ],
)
def test_malformed_settings_raise(arguments: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MultiInputFilter(2, 2, **arguments)


def test_malformed_shapes_raise() -> None:
    instance = random_instance(np.random.default_rng(3), "generic")
    solver = MultiInputFilter(2, 2)
    with pytest.raises(ValueError, match="expected c"):
        solver.solve(instance.c[:, :2], instance.sigma, **instance.kwargs())
    with pytest.raises(ValueError, match="expected c"):  # transposed: refused, not reinterpreted
        solver.solve(instance.c.T, instance.sigma, **instance.kwargs())
    with pytest.raises(ValueError, match="u_max must be a number or have m = 2"):
        MultiInputFilter(2, 2, u_max=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="w must have p = 2"):
        solver.solve(instance.c, instance.sigma, **{**instance.kwargs(), "w": [1.0]})


def test_chance_constraints_need_the_flat_state() -> None:
    instance = random_instance(np.random.default_rng(4), "chance")
    solver = MultiInputFilter(2, 2, chance=chance_of(instance))
    with pytest.raises(ValueError, match="z must be the stacked flat state"):
        solver.solve(instance.c, instance.sigma, **instance.kwargs())


@settings(max_examples=examples(50), deadline=None)
@given(
    orders=st.lists(st.integers(1, 5), min_size=1, max_size=3),
    dt=st.floats(1e-4, 0.5),
)
def test_discretised_integrator_chains_equal_the_matrix_exponential(orders, dt) -> None:
    size, p = sum(orders), len(orders)
    continuous = np.zeros((size + p, size + p))  # [A B; 0 0], exponentiated: [A_d B_d; 0 I]
    start = 0
    for output, order in enumerate(orders):
        continuous[start : start + order, start : start + order] = np.eye(order, k=1)
        continuous[start + order - 1, size + output] = 1.0
        start += order
    exponential = expm(continuous * dt)
    a_d, b_d = discretised_integrator_chains(orders, dt)
    np.testing.assert_allclose(a_d, exponential[:size, :size], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(b_d, exponential[:size, size:], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("method", MULTI_INPUT_METHODS)
def test_without_input_in_the_clf_its_slack_is_fixed_by_the_data(method: str) -> None:
    for seed in range(20):
        instance = random_instance(np.random.default_rng(seed), "w_zero")
        solution = solve(instance, method)
        assert solution.status.startswith("optimal")
        assert solution.d == max(-instance.h, 0.0)


def test_one_problem_per_structure_whatever_the_bound_values() -> None:
    first = MultiInputFilter(2, 2, u_min=[-1.0, -2.0], u_max=[1.0, 3.0], method="clarabel")
    second = MultiInputFilter(
        2, 2, u_min=[-5.0, 0.0], u_max=[0.0, 0.0], rho=10.0, method="clarabel"
    )
    other = MultiInputFilter(2, 2, u_min=[-5.0, -math.inf], u_max=[0.0, 0.0], method="clarabel")
    assert first._problem is second._problem
    assert other._problem is not first._problem
    assert first._problem.problem.is_dpp()


def test_chance_constraint_holds_with_its_probability_by_monte_carlo() -> None:
    """The cone binds at the optimum: P[a^T z_next > b + s] = epsilon, s the reported slack."""
    rng = np.random.default_rng(5)
    a_d, b_d = discretised_integrator_chains((3, 3), 0.05)
    z = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    c = np.array([[0.1, 2.0, 0.3], [-0.2, 0.1, 1.5]])
    root = np.array([[[0.3, 0.1, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.2]]] * 2)
    sigma = np.swapaxes(root, 1, 2) @ root
    a = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])  # velocity of output 1
    bound = float(a @ a_d @ z)  # the desired input pushes against it
    constraint = ChanceConstraint(a=tuple(a), b=bound, epsilon=0.1, slack_weight=1e6)
    chance = FlatStateChanceConstraints(a_d, b_d, (constraint,))
    solution = solve_multi_input_filter(
        c, sigma, v_des=[30.0, 0.0], v_nom=[0.0, 0.0], w=[0.0, 0.0], h=1.0, chance=chance, z=z,
    )  # fmt: skip
    slack = solution.chance_slacks[0]
    assert slack > 0.0  # the desired input would violate it
    x = np.concatenate([[1.0], solution.u])
    v = c @ x + rng.standard_normal((400_000, 2)) * np.sqrt(np.einsum("i,pij,j->p", x, sigma, x))
    violation = np.mean((a_d @ z + v @ b_d.T) @ a > bound + slack)
    assert violation == pytest.approx(0.1, abs=0.004)  # binding: 4 binomial standard deviations


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"a": [1.0], "b": 0.0, "epsilon": 0.6}, "epsilon"),
        ({"a": [0.0, 0.0], "b": 0.0, "epsilon": 0.1}, "not all 0"),
        ({"a": [1.0], "b": math.inf, "epsilon": 0.1}, "b must be finite"),
        ({"a": [1.0], "b": 0.0, "epsilon": 0.1, "slack_weight": -1.0}, "slack_weight"),
        ({"a": [1.0], "b": 0.0, "epsilon": 0.1, "weight": 1.0}, "unknown"),
        ({"a": [1.0], "epsilon": 0.1}, "missing"),
        ({"a": [1.0], "b": "x", "epsilon": 0.1}, "b must be a number"),
    ],
)
def test_chance_constraint_spec_is_validated(spec: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ChanceConstraint.from_mapping(spec)


def test_chance_constraint_dimension_mismatch_names_the_constraint() -> None:
    a_d, b_d = discretised_integrator_chains((2, 2), 0.01)
    with pytest.raises(ValueError, match="chance constraint 0: a has length 3"):
        FlatStateChanceConstraints(a_d, b_d, (ChanceConstraint(a=(1.0, 0, 0), b=0.0, epsilon=0.1),))


@pytest.mark.parametrize("method", MULTI_INPUT_METHODS)
def test_a_raising_solver_is_retried_then_falls_back(method: str, monkeypatch) -> None:
    import cvxpy as cp

    instance = random_instance(np.random.default_rng(6), "active")
    solver = MultiInputFilter(
        2, 2, u_min=instance.u_min, u_max=instance.u_max, method=method, max_iter=200
    )
    calls = []

    def failing(*args, **kwargs):
        calls.append(kwargs)
        raise cp.SolverError("injected") if method == "clarabel" else RuntimeError("injected")

    if method == "clarabel":
        monkeypatch.setattr(solver._problem.problem, "solve", failing)
    else:
        monkeypatch.setattr(solver._problem, "_solver", failing)
    solution = solver.solve(instance.c, instance.sigma, **instance.kwargs())
    assert len(calls) == 2  # the given settings, then the retry without equilibration
    assert np.all(solution.u >= instance.u_min) and np.all(solution.u <= instance.u_max)
    if method == "clarabel":
        assert solution.status == "fallback:solver_error"
    else:  # the direct path's last attempt: the cvxpy reference, which solves the instance
        assert solution.status == "optimal_retried"
        reference = MultiInputFilter(
            2, 2, u_min=instance.u_min, u_max=instance.u_max, method="clarabel", max_iter=200
        ).solve(instance.c, instance.sigma, **instance.kwargs())
        np.testing.assert_array_equal(solution.u, reference.u)


def test_the_direct_path_solves_a_planar_quadrotor_step_where_clarabel_stalled(rng) -> None:
    """A step of the planar quadrotor's evaluation (true state, pitch within +-0.05, the wall
    chance constraint 1e-5 dependent on u and far inactive) on which Clarabel's own API stopped
    with InsufficientProgress with and without equilibration while the rows were scaled to unit
    dependence (its constant became -2000); with the scale bounded by the constant
    (MAX_SCALED_CONSTANT) its first attempt reaches the L-BFGS-B minimum of the independent
    objective."""
    a_d, b_d = discretised_integrator_chains((3, 3), 0.01)
    wall = (np.eye(6)[0], 0.51, 0.05, 625.0)
    instance = Instance(
        c=np.array([
            [0.929259542275324, -0.010520375730557538, 61.38593635584971],
            [0.0262026238250965, 1.0225074132224288, -0.7495726398338544],
        ]),
        sigma=np.array([
            [[0.0160211288453862, -0.0003067746597824483, 0.10694094102796825],
             [-0.0003067746597824483, 0.0001225657817625188, -0.0031139097151536305],
             [0.10694094102796825, -0.0031139097151536305, 4.155159348179875]],
            [[0.0036841037209399685, -5.0171809061776015e-05, 0.015104684612524365],
             [-5.0171809061776015e-05, 0.0006081212510630138, 0.0010623876569227648],
             [0.015104684612524365, 0.0010623876569227648, 0.5981912197595736]],
        ]),
        v_des=np.array([0.06109311875569673, 0.55614125129546]),
        v_nom=np.array([0.06109311875569673, 0.55614125129546]),
        w=np.array([-0.005552528019716806, -0.006407746280620269]),
        h=0.0011037746834602446,
        u_min=np.array([-math.inf, -0.05]), u_max=np.array([math.inf, 0.05]),
        chance=[wall], a_d=a_d, b_d=b_d,
        z=np.array([
            0.4936018888271696, -0.022309828542415915, -0.12370291820550795,
            -0.08853232684951831, -0.49436152156183505, 0.08665399449076927,
        ]),
    )  # fmt: skip
    solver = MultiInputFilter(
        2, 2, u_min=instance.u_min, u_max=instance.u_max, chance=chance_of(instance),
        method="direct", max_iter=200,  # Clarabel's default; own solvers, no shared history
    )  # fmt: skip
    solution = solver.solve(instance.c, instance.sigma, **instance.kwargs(), z=instance.z)
    assert solution.status == "optimal"
    best, _ = reference_minimum(instance, rng)
    assert objective(instance, solution.u) <= best + RELATIVE_GAP * max(1.0, abs(best))


@pytest.mark.parametrize(("seed", "family"), [(2, "infeasible"), (9, "generic"), (13, "singular")])
def test_a_kept_solver_does_not_carry_an_earlier_instance_s_scaling(seed: int, family: str) -> None:
    """Clarabel's data updates keep the equilibration of the first data: after these instances
    (found by search) instance 27406 ended ``optimal_retried`` or ``optimal_inaccurate`` on the
    kept solver, ``optimal`` on a new one. The direct path rebuilds a kept solver that fails."""
    target = random_instance(np.random.default_rng(27406), "generic")
    first = random_instance(np.random.default_rng(seed), family)
    solver = MultiInputFilter(
        2, 2, u_min=target.u_min, u_max=target.u_max, chance=chance_of(target),
        method="direct", max_iter=200,  # Clarabel's default; own solvers, no shared history
    )  # fmt: skip
    solver.solve(first.c, first.sigma, **first.kwargs(), z=first.z)
    solution = solver.solve(target.c, target.sigma, **target.kwargs(), z=target.z)
    assert solution.status == "optimal"
    best, _ = reference_minimum(target, np.random.default_rng(0))
    assert objective(target, solution.u) <= best + RELATIVE_GAP * max(1.0, abs(best))


def test_the_cvxpy_reference_solves_generic_instance_27406() -> None:
    """cvxpy + Clarabel stopped at their iteration limit on this instance (found by
    scripts/stress.sh; also with max_iter=1000 or without equilibration) until the rows' scale
    was bounded by their constants (MAX_SCALED_CONSTANT)."""
    instance = random_instance(np.random.default_rng(27406), "generic")
    direct = solve(instance, "direct")
    assert direct.status == "optimal"
    reference = solve(instance, "clarabel")
    assert not reference.fallback, reference.status
