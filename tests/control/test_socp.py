r"""Tests of the stability filter: exact solver vs KKT conditions, Clarabel, Theorem 1, a fine grid.

The truth used here is written independently of the package, in the paper's gamma notation:
mean = g1 + g2 u, var = g3 + g4 u + g5 u^2, g(u) = 2 w (mean - v_nom) + 2 |w| b sqrt(var) - h,
J(u) = (mean - v_des)^2 + var + rho max(g, 0)^2 (the SOCP objective at its optimal slack) and
J'(u) with the one-sided derivatives of sqrt(var) at a kink (var = 0). sqrt(var) is evaluated
through numpy's eigen-decomposition, var = sum_i lambda_i (v_i . [1, u])^2, which (unlike the
expanded quadratic) does not cancel near a kink: there sqrt(var) is sensitive at the sqrt(eps)
level to rounding of Sigma, so the singular family is built exactly singular.
"""

from __future__ import annotations

import doctest
import math
import subprocess
import sys
import warnings
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatgp_torch._array import SCALAR_MATH
from flatgp_torch.control import socp as socp_module
from flatgp_torch.control.filter_coefficients import determinant_2x2
from flatgp_torch.control.socp import ExactFilter, SocpFilter, solve_filter, solve_filter_batch
from tests.helpers.budget import examples

BETA_HALF = 2.0
RHO = 625.0
EPS = float(np.finfo(np.float64).eps)
FAMILIES = ("inactive", "active", "infeasible", "gamma5_small", "w_zero", "singular")
FIELDS = ("v_des", "v_nom", "w", "h", "u_min", "u_max")


# --------------------------------------------------------------------------- independent truth
def gammas(c, sigma):
    return c[..., 0], c[..., 1], sigma[..., 0, 0], 2 * sigma[..., 0, 1], sigma[..., 1, 1]


def two_product(a, b):
    """``a * b`` as the sum of two floats, exactly (Dekker's algorithm, Veltkamp splitting)."""

    def split(x):
        scaled = 134217729.0 * x  # 2^27 + 1
        high = scaled - (scaled - x)
        return high, x - high

    product = a * b
    (a_high, a_low), (b_high, b_low) = split(a), split(b)
    error = ((a_high * b_high - product) + a_high * b_low + a_low * b_high) + a_low * b_low
    return product, error


def accurate_determinant(sigma):
    """det of symmetric 2x2 ``sigma`` to a few ulps of itself, however much s00 s11 - s01^2 cancels."""
    p1, e1 = two_product(sigma[..., 0, 0], sigma[..., 1, 1])
    p2, e2 = two_product(sigma[..., 0, 1], sigma[..., 0, 1])
    return (p1 - p2) + (e1 - e2)


def std_and_slope(p, u):
    """sqrt(var(u)) and d sqrt(var) / du (0 where var = 0) from the eigen-decomposition of Sigma.

    The smaller eigenvalue is det(Sigma) / lambda_max with the determinant computed exactly:
    eigh's own is accurate only to ~eps lambda_max, which near a kink of sqrt(var) (var dominated
    by the small eigenvalue) is a relative error far above the KKT tolerance.
    """
    eigenvalues, eigenvectors = np.linalg.eigh(p["Sigma"])
    largest = eigenvalues[..., 1]
    smallest = accurate_determinant(p["Sigma"]) / np.where(largest > 0, largest, 1.0)
    eigenvalues = np.stack([np.where(largest > 0, smallest, eigenvalues[..., 0]), largest], -1)
    # Below 16 eps lambda_max an eigenvalue is the rounding of a singular Sigma's zero (Sigma's
    # entries are rounded at eps lambda_max; the filter uses the same rule). A coarser cut would turn a genuinely
    # tiny eigenvalue, e.g. Sigma = diag(1e-12, 100), into a different, singular problem.
    cut = 16 * np.finfo(np.float64).eps * eigenvalues[..., -1:]
    eigenvalues = np.where(eigenvalues <= cut, 0.0, eigenvalues)
    u = np.asarray(u, dtype=float)
    projection = eigenvectors[..., 0, :] + eigenvectors[..., 1, :] * u[..., None]
    std = np.sqrt(np.sum(eigenvalues * projection**2, axis=-1))
    half_dvar = np.sum(eigenvalues * projection * eigenvectors[..., 1, :], axis=-1)
    return std, np.where(std > 0, half_dvar / np.where(std > 0, std, 1.0), 0.0)


def clf_excess(p, u):
    g1, g2, *_ = gammas(p["c"], p["Sigma"])
    std = std_and_slope(p, u)[0]
    return 2 * p["w"] * (g1 + g2 * u - p["v_nom"]) + 2 * np.abs(p["w"]) * BETA_HALF * std - p["h"]


def objective(p, u):
    g1, g2, *_ = gammas(p["c"], p["Sigma"])
    std = std_and_slope(p, u)[0]
    excess = np.maximum(clf_excess(p, u), 0.0)
    return (g1 + g2 * u - p["v_des"]) ** 2 + std**2 + RHO * excess**2


def kkt_residual(p, u):
    r"""Relative violation of 0 in dJ(u) + N_[u_min, u_max](u), with one-sided derivatives.

    At an interior point J'_-(u) <= 0 <= J'_+(u); at u_min only J'_+ >= 0, at u_max only J'_- <= 0.
    At a kink of sqrt(var) (singular Sigma, var = g5 (u - u0)^2) its slope is in [-sqrt(g5), sqrt(g5)];
    within ~1e-6 of the scale of sqrt(var) of a kink, both one-sided slopes are allowed.
    """
    g1, g2, g3, g4, g5 = gammas(p["c"], p["Sigma"])
    std, slope = std_and_slope(p, u)
    kink = std <= 1e-6 * np.sqrt((np.abs(g3) + np.abs(g5)) * (1 + u**2))
    sigma_slope_minus = np.where(kink, -np.sqrt(g5), slope)
    sigma_slope_plus = np.where(kink, np.sqrt(g5), slope)
    excess = np.maximum(clf_excess(p, u), 0.0)
    s = 2 * np.abs(p["w"]) * BETA_HALF
    quadratic = 2 * (g2**2 + g5) * u + 2 * g1 * g2 - 2 * g2 * p["v_des"] + g4
    minus = quadratic + 2 * RHO * excess * (2 * p["w"] * g2 + s * sigma_slope_minus)
    plus = quadratic + 2 * RHO * excess * (2 * p["w"] * g2 + s * sigma_slope_plus)
    scale = 1 + np.abs(quadratic) + 2 * RHO * excess * (np.abs(2 * p["w"] * g2) + s * np.sqrt(g5))
    at_low = u <= p["u_min"]
    at_high = u >= p["u_max"]
    violation = np.maximum(
        np.where(at_low, 0.0, np.maximum(minus, 0.0)),
        np.where(at_high, 0.0, np.maximum(-plus, 0.0)),
    )
    return violation / scale


def kkt_residual_to_rounding(p, u, ulps=2):
    """The smallest KKT residual within ``ulps`` units in the last place of ``u``.

    On ill-conditioned instances (a steep CLF penalty, J'' ~ 1e6) one ulp of u moves the
    relative residual by ~5e-9, so "KKT to 1e-8" can only be asked of u up to its rounding.
    """
    u = np.asarray(u, dtype=float)
    steps = np.arange(-ulps, ulps + 1)[(...,) + (None,) * u.ndim]
    return np.min(kkt_residual(p, u + steps * np.spacing(u)), axis=0)


def closed_form(p):
    """Theorem 1: u = (-g1 g2 + g2 v_des - g4 / 2) / (g2^2 + g5)."""
    g1, g2, _, g4, g5 = gammas(p["c"], p["Sigma"])
    return (-g1 * g2 + g2 * p["v_des"] - g4 / 2) / (g2**2 + g5)


# --------------------------------------------------------------------------- instance families
def make_instances(rng: np.random.Generator, family: str, count: int, bounded: bool) -> dict:
    """Random filter problems of one family; ``bounded`` draws finite (some one-sided) bounds."""
    c = np.stack(
        [rng.normal(0, 3, count), rng.choice([-1, 1], count) * rng.uniform(0.2, 10, count)], -1
    )
    factor = rng.normal(0, 1, (count, 2, 2)) * 10 ** rng.uniform(-3, 0, (count, 1, 1))
    sigma = factor @ factor.transpose(0, 2, 1)
    if family == "gamma5_small":
        g5 = 10 ** rng.uniform(-16, -6, count)
        g5[::4] = 0.0
        g3 = 10 ** rng.uniform(-4, 0, count)
        correlation = rng.uniform(-1, 1, count)
        sigma = np.zeros((count, 2, 2))
        sigma[:, 0, 0], sigma[:, 1, 1] = g3, g5
        sigma[:, 0, 1] = sigma[:, 1, 0] = correlation * np.sqrt(g3 * g5)
    if family == "singular":  # var = g5 (u - kink)^2, exactly singular in floating point
        kink = rng.integers(-16, 17, count) / 8
        g5 = 2.0 ** rng.integers(-10, 1, count)
        sigma = g5[:, None, None] * np.stack(
            [np.stack([kink**2, -kink], -1), np.stack([-kink, np.ones(count)], -1)], -1
        )
    v_des = rng.normal(0, 5, count)
    p = {
        "c": c,
        "Sigma": sigma,
        "v_des": v_des,
        "v_nom": v_des + rng.normal(0, 1, count),
        "w": rng.normal(0, 2, count) * (family != "w_zero"),
        "h": np.zeros(count),
        "u_min": np.full(count, -np.inf),
        "u_max": np.full(count, np.inf),
    }
    if bounded or family == "infeasible":
        # A few distinct bounds: each pair is one persistent SocpFilter (one cvxpy compile).
        p["u_min"] = -rng.choice([0.3, 1.0, 3.0], count)
        p["u_max"] = rng.choice([0.3, 1.0, 3.0], count)
        if family != "infeasible":
            p["u_min"][::3] = -np.inf
            p["u_max"][1::3] = np.inf
    u_free = np.clip(closed_form(p), p["u_min"], p["u_max"])
    excess_at_free = clf_excess(p, u_free)  # with h = 0
    if family == "inactive":
        p["h"] = excess_at_free + rng.uniform(1e-3, 5, count)
    elif family == "active":
        p["h"] = excess_at_free - rng.uniform(1e-3, 5, count)
    elif family == "infeasible":
        grid = np.linspace(p["u_min"], p["u_max"], 2001)
        p["h"] = clf_excess(p, grid).min(axis=0) - rng.uniform(0.1, 5, count)
    else:
        p["h"] = excess_at_free + rng.normal(0, 2, count)
    return p


def instances(seed: int, per_case: int) -> dict:
    """Every family, with and without bounds, ``per_case`` problems each, concatenated."""
    rng = np.random.default_rng(seed)
    parts = [make_instances(rng, f, per_case, b) for f in FAMILIES for b in (False, True)]
    return {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}


def one(p: dict, i: int) -> dict:
    return {key: value[i] for key, value in p.items()}


def scalar_args(p: dict, i: int) -> dict:
    return {"c": p["c"][i], "Sigma": p["Sigma"][i], **{f: float(p[f][i]) for f in FIELDS}}


@pytest.fixture(scope="module")
def problems() -> dict:
    return instances(seed=1, per_case=850)  # 6 families x 2 x 850 = 10,200 problems


@pytest.fixture(scope="module")
def exact(problems):
    return solve_filter_batch(problems["c"], problems["Sigma"], **{f: problems[f] for f in FIELDS})


# --------------------------------------------------------------------------- exact solver
def test_docstring_example():
    assert doctest.testmod(socp_module).failed == 0


def test_families_have_the_intended_structure():
    p = make_instances(np.random.default_rng(7), "infeasible", 200, bounded=True)
    grid = np.linspace(p["u_min"], p["u_max"], 5001)
    assert np.all(clf_excess(p, grid) > 0), "CLF condition satisfiable without slack"
    p = make_instances(np.random.default_rng(7), "active", 200, bounded=False)
    assert np.all(clf_excess(p, closed_form(p)) > 0)


def test_exact_satisfies_kkt(problems, exact):
    assert len(problems["h"]) >= 10_000
    assert all(status == "optimal" for status in exact.status)
    assert np.max(kkt_residual(problems, exact.u)) < 1e-8


def test_exact_is_feasible_with_optimal_slack(problems, exact):
    assert np.all((problems["u_min"] <= exact.u) & (exact.u <= problems["u_max"]))
    excess = clf_excess(problems, exact.u)
    # sigma = sqrt(var) is known to ~sqrt(eps) * its scale where var cancels (singular Sigma).
    _, _, g3, _, g5 = gammas(problems["c"], problems["Sigma"])
    sigma_error = 4 * np.abs(problems["w"]) * BETA_HALF * 1e-7 * np.sqrt(g3 + g5 * exact.u**2)
    assert np.all(np.abs(exact.d - np.maximum(excess, 0.0)) <= 1e-12 * (1 + exact.d) + sigma_error)


def test_exact_equals_theorem_1_without_bounds_when_inactive():
    p = make_instances(np.random.default_rng(3), "inactive", 500, bounded=False)
    solution = solve_filter_batch(p["c"], p["Sigma"], **{f: p[f] for f in FIELDS})
    np.testing.assert_allclose(solution.u, closed_form(p), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(solution.d, 0.0)


def test_scalar_exact_equals_batch(problems, exact):
    for i in range(0, len(problems["h"]), 7):
        solution = solve_filter(**scalar_args(problems, i), method="exact")
        assert solution.u == exact.u[i]
        assert solution.d == exact.d[i]
        assert solution.status == "optimal"
        assert solution.solve_time_s > 0


def test_persistent_exact_filter_satisfies_kkt(problems):
    """One ExactFilter per bounds pair, reused across problems, as a controller does."""
    filters: dict[tuple[float, float], ExactFilter] = {}
    indices = np.arange(0, len(problems["h"]), 5)
    u = np.empty(len(indices))
    for row, i in enumerate(indices):
        key = (float(problems["u_min"][i]), float(problems["u_max"][i]))
        exact_filter = filters.setdefault(key, ExactFilter(u_min=key[0], u_max=key[1]))
        data = {f: float(problems[f][i]) for f in ("v_des", "v_nom", "w", "h")}
        solution = exact_filter.solve(problems["c"][i], problems["Sigma"][i], **data)
        assert solution.status == "optimal"
        u[row] = solution.u
    subset = {key: value[indices] for key, value in problems.items()}
    assert np.all((subset["u_min"] <= u) & (u <= subset["u_max"]))
    assert np.max(kkt_residual(subset, u)) < 1e-8


@pytest.mark.parametrize("solver", [ExactFilter, SocpFilter])
def test_solve_form_equals_solve(problems, solver):
    """The controllers' float entry point gives the bits of solve() on the same data (two
    instances fed the same sequence: Clarabel's result can depend on the previous solve)."""
    instance, twin = solver(u_min=-2.0, u_max=3.0), solver(u_min=-2.0, u_max=3.0)
    step = 97 if solver is SocpFilter else 7
    for i in range(0, len(problems["h"]), step):
        c, sigma = problems["c"][i], problems["Sigma"][i]
        data = {f: float(problems[f][i]) for f in ("v_des", "v_nom", "w", "h")}
        expected = instance.solve(c, sigma, **data)
        form = (*c.tolist(), sigma[0, 0], 0.5 * (sigma[0, 1] + sigma[1, 0]), sigma[1, 1])
        got = twin.solve_form(tuple(map(float, form)), **data)
        assert (got.u, got.d, got.status) == (expected.u, expected.d, expected.status)


@pytest.mark.parametrize("solver", [ExactFilter, SocpFilter])
@pytest.mark.parametrize(
    ("settings_", "match"),
    [
        ({"u_min": 1.0, "u_max": -1.0}, "u_min must be <= u_max"),
        ({"u_max": math.nan}, "not NaN"),
        ({"rho": -1.0}, "rho must be"),
        ({"beta_half": math.inf}, "beta_half must be"),
    ],
)
def test_persistent_filters_validate_at_construction(solver, settings_, match):
    with pytest.raises(ValueError, match=match):
        solver(**settings_)


def test_exact_beats_a_fine_grid():
    p = instances(seed=5, per_case=4)
    solution = solve_filter_batch(p["c"], p["Sigma"], **{f: p[f] for f in FIELDS})
    for i in range(len(p["h"])):
        pi = one(p, i)
        centre = closed_form(pi)
        low = max(pi["u_min"], centre - 50.0)
        high = min(pi["u_max"], centre + 50.0)
        grid = np.linspace(low, high, 200_001)
        values = objective(pi, grid)
        optimum = objective(pi, solution.u[i])
        assert optimum <= values.min() + 1e-12 * max(1.0, values.min())
        assert abs(solution.u[i] - grid[np.argmin(values)]) < 1e-3


@settings(max_examples=examples(300), deadline=None)
@given(
    data=st.lists(st.floats(-10, 10), min_size=9, max_size=9),
    log_scale=st.floats(-8, 1),
    bounds=st.tuples(st.floats(-20, 0), st.floats(0, 20), st.booleans(), st.booleans()),
)
def test_exact_kkt_property(data, log_scale, bounds):
    g1, g2, a, b, cc, v_des, v_nom, w, h = data
    factor = np.array([[a, b], [0.0, cc]]) * 10**log_scale
    p = {
        "c": np.array([g1, g2]),
        "Sigma": factor.T @ factor,
        "v_des": v_des,
        "v_nom": v_nom,
        "w": w,
        "h": h,
        "u_min": bounds[0] if bounds[2] else -math.inf,
        "u_max": bounds[1] if bounds[3] else math.inf,
    }
    if g2**2 + p["Sigma"][1, 1] < 1e-12:
        return
    solution = solve_filter(**p, method="exact")
    assert solution.status == "optimal"
    assert p["u_min"] <= solution.u <= p["u_max"]
    assert kkt_residual_to_rounding(p, solution.u) < 1e-8


# --------------------------------------------------------------------------- Clarabel
def compare_with_clarabel(problems, exact, indices, socp_filters):
    worst_gap = worst_violation = 0.0
    for i in indices:
        pi = one(problems, i)
        key = (float(pi["u_min"]), float(pi["u_max"]))
        socp = socp_filters.setdefault(key, SocpFilter(u_min=key[0], u_max=key[1]))
        solution = socp.solve(
            pi["c"], pi["Sigma"], **{f: pi[f] for f in ("v_des", "v_nom", "w", "h")}
        )
        assert solution.status in (
            "optimal", "optimal_inaccurate", "optimal_retried", "optimal_inaccurate_retried"
        ), solution.status  # fmt: skip
        assert pi["u_min"] <= solution.u <= pi["u_max"]
        excess = float(clf_excess(pi, solution.u))
        worst_violation = max(
            worst_violation, abs(max(excess, 0.0) - solution.d) / (1 + solution.d)
        )
        clarabel_value = float(objective(pi, solution.u))
        exact_value = float(objective(pi, exact.u[i]))
        worst_gap = max(worst_gap, (exact_value - clarabel_value) / max(clarabel_value, 1e-12))
    return worst_gap, worst_violation


def test_exact_never_worse_than_clarabel(problems, exact):
    """A stratified 510 of the 10,200 problems (all 10,200 in the slow test)."""
    indices = range(0, len(problems["h"]), 20)
    gap, violation = compare_with_clarabel(problems, exact, indices, {})
    assert gap <= 1e-7
    assert violation <= 1e-6


@pytest.mark.slow
def test_exact_never_worse_than_clarabel_all(problems, exact):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        gap, violation = compare_with_clarabel(problems, exact, range(len(problems["h"])), {})
    assert gap <= 1e-7
    assert violation <= 1e-6


def test_clarabel_equals_theorem_1_without_bounds_when_inactive():
    """At default tolerances u is accurate to ~sqrt(tol); with tight ones to ~1e-8."""
    p = make_instances(np.random.default_rng(4), "inactive", 100, bounded=False)
    tight = SocpFilter(tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    for i in range(100):
        args = scalar_args(p, i)
        expected = closed_form(one(p, i))
        solution = solve_filter(**args, method="clarabel")
        assert solution.status == "optimal"
        assert solution.u == pytest.approx(expected, rel=1e-4, abs=1e-4)
        assert abs(solution.d) < 1e-6
        del args["u_min"], args["u_max"]
        assert tight.solve(**args).u == pytest.approx(expected, rel=1e-7, abs=1e-7)


# Clarabel 0.11 (equilibration on) stops with InsufficientProgress on this one; see SocpFilter.
HARD_FOR_CLARABEL = {
    "c": [3.31636931, -7.8298692],
    "Sigma": [[1.89416817e-04, 5.78902361e-11], [5.78902361e-11, 2.10627028e-16]],
    "v_des": 1.318142697390274,
    "v_nom": -0.2842544543513099,
    "w": 3.7482109678305555,
    "h": 14.731642971897825,
}


def _fail_first_clarabel_run(monkeypatch) -> list[dict]:
    """Make the first Clarabel run of every SocpFilter fail; return the settings of each run."""
    calls: list[dict] = []
    original = SocpFilter._run_clarabel

    def fail_first(self, settings):
        calls.append(dict(settings))
        return "fallback:solver_error" if len(calls) == 1 else original(self, settings)

    monkeypatch.setattr(SocpFilter, "_run_clarabel", fail_first)
    return calls


def test_clarabel_failure_is_retried_without_equilibration(monkeypatch):
    socp = SocpFilter(u_min=-2.791333997972394)
    calls = _fail_first_clarabel_run(monkeypatch)
    solution = socp.solve(**HARD_FOR_CLARABEL)
    assert solution.status == "optimal_retried"
    assert calls == [{}, {"equilibrate_enable": False}]
    exact = solve_filter(**HARD_FOR_CLARABEL, u_min=-2.791333997972394, method="exact")
    assert solution.u == pytest.approx(exact.u, rel=1e-6)


def test_hard_instance_is_solved():
    data = {k: np.asarray(v) for k, v in HARD_FOR_CLARABEL.items()}
    solution = SocpFilter(u_min=-2.791333997972394).solve(**HARD_FOR_CLARABEL)
    assert solution.status in ("optimal", "optimal_retried", "optimal_inaccurate_retried")
    exact = solve_filter(**HARD_FOR_CLARABEL, u_min=-2.791333997972394, method="exact")
    assert objective(data, exact.u) <= objective(data, solution.u) * (1 + 1e-12)
    assert solution.u == pytest.approx(exact.u, rel=1e-6)


def test_w_zero_skips_the_degenerate_cone():
    data = dict(HARD_FOR_CLARABEL, w=0.0, h=-2.0)
    solution = SocpFilter(u_min=-0.1, u_max=0.1).solve(**data)
    exact = solve_filter(**data, u_min=-0.1, u_max=0.1, method="exact")
    assert solution.status == exact.status == "optimal"
    assert (solution.u, solution.d) == (exact.u, exact.d) == (0.1, 2.0)  # closed form 0.26


def test_socp_problem_is_dpp_and_only_has_finite_bounds():
    assert SocpFilter().problem.is_dpp()
    assert len(SocpFilter().problem.constraints) == 1
    assert len(SocpFilter(u_min=-1.0).problem.constraints) == 2
    assert len(SocpFilter(u_min=-1.0, u_max=2.0).problem.constraints) == 3


# --------------------------------------------------------------------------- fallbacks and errors
GOOD = {
    "c": [0.5, 2.0],
    "Sigma": [[0.1, 0.01], [0.01, 0.05]],
    "v_des": 1.0,
    "v_nom": 0.5,
    "w": 1.0,
    "h": -3.0,
}


LOOSE_CLARABEL = {  # stops after 5 iterations, at its "reduced" accuracy: AlmostSolved
    "max_iter": 5,
    **{f"reduced_tol_{name}": 1e6 for name in ("gap_abs", "gap_rel", "feas", "ktratio")},
}


def test_inaccurate_retry_reports_both(monkeypatch):
    socp = SocpFilter(u_min=-1.0, u_max=1.0, **LOOSE_CLARABEL)
    calls = _fail_first_clarabel_run(monkeypatch)
    solution = socp.solve(**GOOD)
    assert socp.problem.status == "optimal_inaccurate"
    assert calls[1]["equilibrate_enable"] is False
    assert (solution.status, solution.fallback) == ("optimal_inaccurate_retried", False)
    data = {k: np.asarray(v, dtype=float) for k, v in GOOD.items()}
    assert solution.d == pytest.approx(max(float(clf_excess(data, solution.u)), 0.0), rel=1e-12)


def test_clarabel_input_is_clipped_and_gets_the_slack_it_needs(monkeypatch):
    """Clarabel meets a bound only to its feasibility tolerance; the slack is the clipped input's."""
    original = SocpFilter._run_clarabel

    def overshoot(self, settings):
        failure = original(self, settings)
        self._u.value = np.array(self.u_max + 1e-3)
        self._d.value = np.array(0.0)
        return failure

    monkeypatch.setattr(SocpFilter, "_run_clarabel", overshoot)
    solution = SocpFilter(u_min=-1.0, u_max=0.1).solve(**GOOD)
    data = {k: np.asarray(v, dtype=float) for k, v in GOOD.items()}
    expected_d = float(clf_excess(data, 0.1))
    assert expected_d > 0.0
    assert (solution.u, solution.status) == (0.1, "optimal")
    assert solution.d == pytest.approx(expected_d, rel=1e-12)


@pytest.mark.parametrize("method", ["exact", "clarabel"])
@pytest.mark.parametrize("field", ["c", "Sigma", "v_des", "h"])
def test_nonfinite_input_falls_back_to_clipped_closed_form(method, field):
    bad = dict(GOOD)
    bad[field] = np.full_like(np.asarray(GOOD[field], dtype=float), np.nan)
    solution = solve_filter(**bad, u_min=-0.1, u_max=0.1, method=method)
    assert solution.status == "fallback:nonfinite_input"
    assert solution.fallback
    assert math.isnan(solution.d)
    expected = closed_form({k: np.asarray(v, dtype=float) for k, v in bad.items()})
    assert solution.u == (np.clip(expected, -0.1, 0.1) if np.isfinite(expected) else 0.0)


@pytest.mark.parametrize("method", ["exact", "clarabel"])
def test_no_input_effect_falls_back(method):
    data = dict(GOOD, c=[0.5, 0.0], Sigma=[[0.1, 0.0], [0.0, 0.0]])
    solution = solve_filter(**data, u_min=0.2, u_max=1.0, method=method)
    assert solution.status == "fallback:no_input_effect"
    assert solution.u == 0.2
    assert solution.d == pytest.approx(
        max(
            float(
                clf_excess(
                    {**data, "c": np.array(data["c"]), "Sigma": np.array(data["Sigma"])}, 0.2
                )
            ),
            0.0,
        )
    )


def test_clarabel_failure_falls_back_without_raising():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        solution = SocpFilter(max_iter=1).solve(**GOOD)
    assert solution.status.startswith("fallback:")
    assert solution.u == pytest.approx(closed_form({k: np.asarray(v) for k, v in GOOD.items()}))


def test_iteration_limit_falls_back(monkeypatch):
    from flatgp_torch.control import exact_filter

    p = make_instances(np.random.default_rng(8), "active", 1, bounded=False)
    monkeypatch.setattr(exact_filter, "_MAX_ITER", 1)
    solution = solve_filter(**scalar_args(p, 0), method="exact")
    assert solution.status == "fallback:no_convergence"
    assert solution.u == pytest.approx(closed_form(one(p, 0)), rel=1e-12)


def test_batch_fallbacks_match_scalar():
    c = np.array([[0.5, 2.0], [np.nan, 1.0], [0.5, 0.0], [1.0, -3.0]])
    sigma = np.array([np.array(GOOD["Sigma"]), np.eye(2), np.diag([0.1, 0.0]), np.eye(2) * 1e-3])
    kwargs = {"v_des": 1.0, "v_nom": 0.5, "w": 1.0, "h": -3.0, "u_min": -1.0, "u_max": 1.0}
    batch = solve_filter_batch(c, sigma, **kwargs)
    assert batch.status == (
        "optimal",
        "fallback:nonfinite_input",
        "fallback:no_input_effect",
        "optimal",
    )
    np.testing.assert_array_equal(batch.fallback, [False, True, True, False])
    for i in range(4):
        single = solve_filter(c[i], sigma[i], **kwargs, method="exact")
        assert single.status == batch.status[i]
        assert single.u == batch.u[i]
        np.testing.assert_equal(single.d, batch.d[i])


def test_indefinite_sigma_is_projected_consistently():
    sigma = np.array([[0.2, 0.5], [0.5, 0.1]])  # eigenvalues 0.65, -0.35
    eigenvalues, eigenvectors = np.linalg.eigh(sigma)
    projected = (eigenvectors * np.maximum(eigenvalues, 0)) @ eigenvectors.T
    data = dict(GOOD, Sigma=sigma)
    for method in ("exact", "clarabel"):
        solution = solve_filter(**data, method=method)
        reference = solve_filter(**dict(data, Sigma=projected), method=method)
        assert solution.u == pytest.approx(reference.u, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        # two inputs with a one-input Sigma: the multi-input filter names both shapes
        ({"c": [1.0, 2.0, 3.0]}, r"expected c \(1, 3\) and Sigma \(1, 3, 3\)"),
        ({"Sigma": np.eye(3)}, r"expected c \(2,\) and Sigma \(2, 2\)"),
        ({"c": [[1.0, 2.0]]}, r"expected c \(1, 2\) and Sigma \(1, 2, 2\)"),
        ({"u_min": 1.0, "u_max": -1.0}, "u_min must be <= u_max"),
        ({"u_min": math.nan}, "not NaN"),
        ({"rho": 0.0}, "rho must be"),
        ({"beta_half": -1.0}, "beta_half must be"),
        ({"method": "osqp"}, "method must be"),
    ],
)
def test_bad_arguments_raise(change, match):
    with pytest.raises(ValueError, match=match):
        solve_filter(**{**GOOD, **change})


def test_batch_shape_errors():
    with pytest.raises(ValueError, match="expected c"):
        solve_filter_batch(np.zeros((3, 2)), np.zeros((2, 2, 2)), v_des=0, v_nom=0, w=0, h=0)
    with pytest.raises(ValueError, match="u_min must be <= u_max"):
        solve_filter_batch(np.zeros((1, 2)), np.zeros((1, 2, 2)), v_des=0, v_nom=0, w=0, h=0,
                           u_min=[1.0], u_max=[0.0])  # fmt: skip
    with pytest.raises(ValueError, match="must broadcast"):
        solve_filter_batch(
            np.zeros((3, 2)), np.zeros((3, 2, 2)), v_des=np.zeros(2), v_nom=0, w=0, h=0
        )


def test_exact_path_imports_neither_cvxpy_nor_torch():
    code = (
        "import sys, flatgp_torch.control as c\n"
        "s = c.solve_filter([0.5, 2.0], [[0.1, 0.0], [0.0, 0.1]], v_des=1.0, v_nom=0.0, w=1.0, h=-1.0,"
        " method='exact')\n"
        "assert s.status == 'optimal', s\n"
        "assert 'cvxpy' not in sys.modules and 'torch' not in sys.modules, 'heavy import'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_inaccurate_clarabel_solve_is_reported_in_the_status_not_as_a_warning():
    """Clarabel stops at max_iter=3 and, with loose reduced tolerances, reports AlmostSolved:
    cvxpy's 'Solution may be inaccurate' UserWarning is silenced, the status says it, and
    other warnings still pass."""
    loose = {
        f"reduced_tol_{name}": 1e3
        for name in ("gap_abs", "gap_rel", "feas", "ktratio", "infeas_abs", "infeas_rel")
    }
    socp = SocpFilter(max_iter=3, **loose)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        solution = socp.solve(**GOOD)
        warnings.warn("unrelated", UserWarning, stacklevel=1)
    assert socp.problem.status == "optimal_inaccurate"
    assert solution.status == "optimal_inaccurate"
    assert [str(warning.message) for warning in caught] == ["unrelated"]


def test_exact_is_not_stalled_by_a_near_kink_of_sigma():
    """Sigma = diag(1.3e-183, 1e-2): sigma has a near-kink at u = 0 where J'' ~ 1e93.

    A Newton step below an ulp there used to be taken for stationarity although J' > 0 on both
    sides. Away from the kink sigma = 0.1 |u| and J' = 2.02 u + 1250 (1.6 u + 1) 1.6 = 0 gives
    the optimum u = -2000 / 3202.02 in closed form.
    """
    factor = np.array([[3.6050434000518055e-91, 0.0], [0.0, 1.0]]) * 0.1
    solution = solve_filter(
        np.array([0.0, 1.0]), factor.T @ factor, v_des=0.0, v_nom=0.0, w=1.0, h=-1.0, method="exact"
    )
    assert solution.status == "optimal"
    assert solution.u == pytest.approx(-2000.0 / 3202.02, rel=1e-12)


# --------------------------------------------------------------------------- degenerate instances
def test_exact_solves_w_zero_with_subnormal_sigma_like_clarabel():
    """Issue 11: w = 0, a subnormal off-diagonal, u_max = 0 (was fallback:no_convergence)."""
    p = {
        "c": np.array([0.0, 1.2445992]),
        "Sigma": np.array([[0.0, 8.9e-313], [8.9e-313, 17.0]]),
        "v_des": 0.0, "v_nom": 0.0, "w": 0.0, "h": -1.0, "u_min": -math.inf, "u_max": 0.0,
    }  # fmt: skip
    exact = solve_filter(**p, method="exact")
    clarabel = solve_filter(**p, method="clarabel")
    assert exact.status == clarabel.status == "optimal"
    assert abs(exact.u - clarabel.u) <= 1e-12
    assert exact.d == clarabel.d == 1.0  # the slack max(-h, 0) that w = 0 needs
    assert kkt_residual_to_rounding(p, exact.u) < 1e-8


@pytest.mark.parametrize("w", [1e-300, 1e-160, 1.0])
def test_exact_converges_on_subnormal_sigma_with_active_constraint(w):
    p = {
        "c": np.array([0.0, 1.5]),
        "Sigma": np.array([[0.0, 8.9e-313], [8.9e-313, 17.0]]),
        "v_des": 0.0, "v_nom": 0.0, "w": w, "h": -1.0, "u_min": -math.inf, "u_max": 0.0,
    }  # fmt: skip
    solution = solve_filter(**p, method="exact")
    assert solution.status == "optimal"
    assert kkt_residual_to_rounding(p, solution.u) < 1e-8


def test_exact_kkt_regression_eigenvalue_at_rounding_level():
    """Issue 11: the randomised KKT property failed on Sigma = diag(1.42e-14, 9) (at u = -1.86e-7).

    Its small eigenvalue lies below 16 eps lambda_max, the rounding level of Sigma's entries:
    the filter's factor treats it as zero, as the independent truth here does.
    """
    test_exact_kkt_property.hypothesis.inner_test(
        data=[0.0, 6.0, 1.192092896e-07, 0.0, 3.0, 0.0, 0.0, 1.0, 0.0],
        log_scale=0.0,
        bounds=(0.0, 0.0, False, False),
    )


@pytest.mark.parametrize("bound", [-2.0, 0.0, 3.5])
@pytest.mark.parametrize("w", [0.0, 0.7])
def test_exact_zero_width_bounds(bound, w):
    p = {
        "c": np.array([0.3, 2.0]), "Sigma": np.array([[0.5, 0.1], [0.1, 0.2]]),
        "v_des": 1.0, "v_nom": 0.0, "w": w, "h": -0.5, "u_min": bound, "u_max": bound,
    }  # fmt: skip
    exact = solve_filter(**p, method="exact")
    clarabel = solve_filter(**p, method="clarabel")
    assert exact.status == "optimal" and exact.u == bound
    assert clarabel.status.startswith("optimal") and clarabel.u == bound
    assert abs(exact.d - max(float(clf_excess(p, bound)), 0.0)) <= 1e-12


def test_exact_kkt_regression_near_kink():
    """Found by the 10,000-example stress run: Sigma = [[4, 8], [8, 16 + 3.7e-9]] has its kink-like
    minimum at u = -0.49999904; the solver's u agrees with a 60-digit root of J' to the last
    digit, and the truth's sqrt(var) needs the exact determinant there."""
    test_exact_kkt_property.hypothesis.inner_test(
        data=[0.0, 1.0, 2.0, 4.0, 6.103515625e-05, 0.0, 0.0, -1.0, 0.0],
        log_scale=0.0,
        bounds=(0.0, 0.0, False, False),
    )


def test_exact_kkt_regression_cancelling_determinant():
    """Found by the 10,000-example stress run: det Sigma = 6.5e-9 from 15.8 - 15.8; with the
    determinant rounded at eps * 15.8 the solver's u was ~600 ulps from the root of J'."""
    test_exact_kkt_property.hypothesis.inner_test(
        data=[0.0, 1.0, 1.325512975379615, 3.0, 6.103515625e-05, 0.0, 0.0, -1.0, 0.0],
        log_scale=0.0,
        bounds=(0.0, 0.0, False, False),
    )


@settings(max_examples=examples(300), deadline=None)
@given(
    entries=st.tuples(st.floats(1e-6, 1e6), st.floats(-1.0, 1.0), st.floats(1e-6, 1e6)),
    tilt=st.floats(0.0, 1e-3),
)
def test_determinant_is_exact_to_a_few_ulps(entries, tilt):
    """Against rational arithmetic, on matrices close to singular (where s00 s11 - s01^2 cancels)."""
    s00, correlation, s11 = entries
    s01 = math.copysign(math.sqrt(s00 * s11) * (1.0 - tilt), correlation)
    exact = Fraction(s00) * Fraction(s11) - Fraction(s01) ** 2
    cancelling = exact <= Fraction(s00) * Fraction(s11) / 2**11  # inside the exact branch
    bound = 4 * math.ulp(float(exact)) if cancelling else 4 * EPS * s00 * s11
    for xp, cast in ((SCALAR_MATH, float), (np, np.float64)):
        det = determinant_2x2(cast(s00), cast(s01), cast(s11), xp)
        assert abs(Fraction(float(det)) - exact) <= Fraction(bound)


def test_a_degenerate_solve_does_not_spoil_the_next_regular_ones():
    """cvxpy warm-starts Clarabel from the previous solution by default; after a flat objective
    whose minimiser is ~1e82 a regular instance then needed a retry. Each solve starts cold."""
    p = make_instances(np.random.default_rng(4), "inactive", 100, bounded=False)
    regular = [scalar_args(p, i) for i in range(100)]
    for args in regular:
        del args["u_min"], args["u_max"]
    degenerate = {"v_des": 1.0, "v_nom": 0.0, "w": 1.0, "h": 0.0}
    sigma = 1e-200 * np.eye(2)
    solver = SocpFilter()
    assert {solver.solve(**args).status for args in regular} == {"optimal"}
    solver.solve(np.array([0.0, 1e-160]), sigma, **degenerate)
    assert {solver.solve(**args).status for args in regular} == {"optimal"}
