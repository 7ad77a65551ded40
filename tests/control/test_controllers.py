"""The five controllers against independent truth: the plant's own flat map, Theorem 1 checked by
numerical minimisation, Clarabel, and Monte Carlo samples of the posterior.

The posterior is a hand-built stand-in with the AffinePosterior interface: its mean is a known
plant's (alpha(z), beta(z)) and its variance form a chosen PSD Sigma.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from flatgp_torch.control import (
    CONTROLLERS,
    ClosedForm,
    ConstrainedQP,
    NominalLQR,
    RobustLQR,
    SocpController,
    lqr_clf,
    make_controller,
)
from flatgp_torch.control.controller_base import saturation_reach
from flatgp_torch.references import Sinusoid
from flatgp_torch.simulation import simulate
from flatgp_torch.systems import make_system

Q, R = [20.0, 15.0, 5.0], 0.1
LEARNING = [
    ("closed_form", {}),
    ("constrained_qp", {"method": "exact"}),
    ("constrained_qp", {"method": "clarabel"}),
    ("socp", {"method": "exact"}),
    ("socp", {"method": "clarabel"}),
    ("robust_lqr_exact", {}),
]
DIAGNOSTIC_KEYS = {"solve_time_s", "status", "slack", "fallback", "v_des", "saturated"}


class PlantPosterior:
    """Stand-in posterior: mean = the plant's (alpha, beta) (+ offset), variance form = sigma."""

    def __init__(self, plant, sigma=None, offset=(0.0, 0.0)) -> None:
        self.plant = plant
        self.sigma = np.zeros((2, 2)) if sigma is None else np.asarray(sigma, dtype=np.float64)
        self.offset = np.asarray(offset, dtype=np.float64)

    def affine_form(self, z):
        c = np.array([self.plant.alpha(z), self.plant.beta(z)]) + self.offset
        return c, self.sigma.copy()


class FixedPosterior:
    """Stand-in posterior with the same affine form ``(c, sigma)`` everywhere (reassignable)."""

    def __init__(self, c, sigma) -> None:
        self.c = np.asarray(c, dtype=np.float64)
        self.sigma = np.asarray(sigma, dtype=np.float64)

    def affine_form(self, z):
        return self.c.copy(), self.sigma.copy()


class FlakyPosterior(PlantPosterior):
    """Returns NaN on the calls listed in ``bad_calls``."""

    def __init__(self, plant, bad_calls) -> None:
        super().__init__(plant, sigma=1e-3 * np.eye(2))
        self.bad_calls, self.calls = set(bad_calls), 0

    def affine_form(self, z):
        self.calls += 1
        c, sigma = super().affine_form(z)
        return (c * np.nan, sigma) if self.calls in self.bad_calls else (c, sigma)


@pytest.fixture(scope="module")
def plant():
    return make_system("quadrotor_1d")


@pytest.fixture(scope="module")
def nominal():
    return make_system("quadrotor_1d", variant="nominal")


@pytest.fixture(scope="module")
def clf():
    return lqr_clf(3, Q=Q, R=R)


@pytest.fixture(scope="module")
def reference():
    return Sinusoid(amplitude=0.2, omega=0.7)


def _random_states(rng, reference, count):
    """Flat states near the reference (pitch well inside the quadrotor's domain)."""
    times = rng.uniform(0.0, 10.0, size=count)
    z_ref, _ = reference.flat(times, 3)
    return times, z_ref + rng.normal(0.0, [0.3, 0.3, 0.5], size=(count, 3))


def _sigma(rng, scale=0.3):
    root = rng.normal(0.0, scale, size=(2, 2))
    return root @ root.T


def _objective(c, sigma, v_des, u):
    r"""Objective (13): E[(psi - v_des)^2] = (mean - v_des)^2 + var."""
    bar = np.array([1.0, u])
    return (c @ bar - v_des) ** 2 + bar @ sigma @ bar


@pytest.mark.parametrize(("name", "params"), LEARNING)
def test_exact_posterior_feedback_linearises(name, params, plant, nominal, clf, reference):
    controller = make_controller(
        name, clf=clf, nominal=nominal, posterior=PlantPosterior(plant), **params
    )
    # Clarabel solves to its default tolerances; the exact paths are exact
    tolerance = 1e-6 if params.get("method") == "clarabel" else 1e-9
    rng = np.random.default_rng(1)
    for t, z in zip(*_random_states(rng, reference, 25), strict=True):
        u, info = controller.compute(t, z, reference)
        assert not info["fallback"]
        v = float(plant.flat_input(z, u))
        assert v == pytest.approx(info["v_des"], rel=tolerance, abs=tolerance)


def test_closed_form_is_theorem_1_and_minimises_the_expected_error(clf, reference):
    rng = np.random.default_rng(2)
    for _ in range(50):
        c = rng.normal(0.0, 2.0, size=2)
        sigma = _sigma(rng)
        controller = ClosedForm(FixedPosterior(c, sigma), clf)
        t, z = (x[0] for x in _random_states(rng, reference, 1))
        u, info = controller.compute(t, z, reference)
        g1, g2, g3, g4, g5 = c[0], c[1], sigma[0, 0], 2.0 * sigma[0, 1], sigma[1, 1]
        v_des = info["v_des"]
        theorem_1 = (-g1 * g2 + g2 * v_des - 0.5 * g4) / (g2**2 + g5)
        assert u == pytest.approx(theorem_1, rel=1e-12, abs=1e-12)
        numerical = minimize_scalar(functools.partial(_objective, c, sigma, v_des), tol=1e-12).x
        assert u == pytest.approx(numerical, rel=1e-6, abs=1e-6)
        assert g3 >= 0.0


def test_constrained_qp_exact_agrees_with_clarabel(clf, reference):
    rng = np.random.default_rng(3)
    worst_gap = 0.0
    for _ in range(100):
        c = rng.normal(0.0, 2.0, size=2)
        sigma = _sigma(rng)
        lower = rng.uniform(-2.0, 0.0)
        bounds = (lower, lower + rng.uniform(0.1, 2.0))
        posterior = FixedPosterior(c, sigma)
        t, z = (x[0] for x in _random_states(rng, reference, 1))
        exact = ConstrainedQP(posterior, clf, bounds, method="exact")
        clarabel = ConstrainedQP(posterior, clf, bounds, method="clarabel")
        u_exact, info = exact.compute(t, z, reference)
        u_clarabel, info_clarabel = clarabel.compute(t, z, reference)
        assert info_clarabel["status"] == "optimal"
        assert bounds[0] <= u_exact <= bounds[1]
        assert u_exact == pytest.approx(u_clarabel, abs=1e-5 * (1.0 + abs(u_exact)))
        gap = _objective(c, sigma, info["v_des"], u_exact) - _objective(
            c, sigma, info["v_des"], u_clarabel
        )
        worst_gap = max(worst_gap, gap)
    assert worst_gap <= 1e-7


def _clf_excess(c, sigma, controller, e, u, beta_half=2.0):
    r"""2 w (mean(u) - v_nom) + 2 |w| beta^(1/2) sigma(u) - h (condition (16) minus its bound)."""
    clf = controller.clf
    bar = np.array([1.0, u])
    w, h = float(clf.w(e)), float(clf.h(e))
    v_nom = float(clf.v_nominal(e, 0.0))
    mean, std = c @ bar, math.sqrt(max(bar @ sigma @ bar, 0.0))
    return 2.0 * w * (mean - v_nom) + 2.0 * abs(w) * beta_half * std - h


@pytest.mark.parametrize("method", ["exact", "clarabel"])
def test_socp_is_closed_form_when_the_filter_is_inactive_and_enforces_it_otherwise(method, clf):
    rng = np.random.default_rng(4)
    zero_reference = Sinusoid(amplitude=0.0, omega=1.0)  # z_ref = 0, v_ref = 0: e = z
    tolerance = 1e-5 if method == "clarabel" else 1e-9
    counts = {"inactive": 0, "active": 0}
    posterior = FixedPosterior(np.zeros(2), np.zeros((2, 2)))
    socp, closed_form = SocpController(posterior, clf, method=method), ClosedForm(posterior, clf)
    for _ in range(200):
        c = np.array([rng.normal(0.0, 2.0), rng.uniform(0.3, 3.0)])
        sigma = _sigma(rng, scale=rng.choice([0.01, 1.0]))
        posterior.c, posterior.sigma = c, sigma
        e = rng.normal(0.0, 0.3, size=3)
        u, info = socp.compute(0.0, e, zero_reference)
        u_closed, _ = closed_form.compute(0.0, e, zero_reference)
        excess_closed = _clf_excess(c, sigma, socp, e, u_closed)
        excess = _clf_excess(c, sigma, socp, e, u)
        assert not info["fallback"]
        assert excess <= info["slack"] + tolerance * (1.0 + abs(excess))
        if excess_closed < -1e-6:
            counts["inactive"] += 1
            assert u == pytest.approx(u_closed, abs=tolerance * (1.0 + abs(u)))
            assert info["slack"] == pytest.approx(0.0, abs=tolerance)
        elif excess_closed > 1e-6:
            counts["active"] += 1
            assert excess < excess_closed  # the filter moved the input towards condition (16)
    assert min(counts.values()) >= 20


@pytest.mark.parametrize("method", ["exact", "clarabel"])
def test_socp_with_beta_half_zero_is_the_certainty_equivalent_filter(method, clf):
    """beta_half = 0 drops sigma(u) from condition (16): against a bounded 1-D minimisation."""
    rng = np.random.default_rng(11)
    zero_reference = Sinusoid(amplitude=0.0, omega=1.0)  # e = z
    bounds, rho = (-2.0, 2.0), 625.0
    tolerance = 1e-4 if method == "clarabel" else 1e-8
    posterior = FixedPosterior(np.zeros(2), np.zeros((2, 2)))
    socp = SocpController(posterior, clf, bounds, beta_half=0.0, rho=rho, method=method)
    robust_violated = 0
    for _ in range(40):
        c = np.array([rng.normal(0.0, 2.0), rng.uniform(0.3, 3.0)])
        sigma = _sigma(rng)
        posterior.c, posterior.sigma = c, sigma
        e = rng.normal(0.0, 0.3, size=3)
        u, info = socp.compute(0.0, e, zero_reference)

        def filter_objective(x, c=c, sigma=sigma, e=e, v_des=info["v_des"]):
            excess = max(_clf_excess(c, sigma, socp, e, x, beta_half=0.0), 0.0)
            return _objective(c, sigma, v_des, x) + rho * excess**2

        truth = minimize_scalar(filter_objective, bounds=bounds, method="bounded",
                                options={"xatol": 1e-12})  # fmt: skip
        assert filter_objective(u) <= truth.fun + tolerance * (1.0 + truth.fun)
        expected_slack = max(_clf_excess(c, sigma, socp, e, u, beta_half=0.0), 0.0)
        assert info["slack"] == pytest.approx(expected_slack, rel=1e-9, abs=1e-12)
        robust_violated += _clf_excess(c, sigma, socp, e, u, beta_half=2.0) > info["slack"] + 1e-6
    assert robust_violated >= 5  # the variance term really is gone from the constraint


@pytest.mark.parametrize(("name", "params"), [("nominal_lqr", {}), *LEARNING])
def test_input_bounds_are_respected_and_flagged(name, params, plant, nominal, clf):
    bounds = (-0.05, 0.05)
    far_reference = Sinusoid(amplitude=2.0, omega=2.0, offset=3.0)
    controller = make_controller(
        name, clf=clf, nominal=nominal, posterior=PlantPosterior(plant, 1e-3 * np.eye(2)),
        input_bounds=bounds, **params,
    )  # fmt: skip
    saturated = 0
    rng = np.random.default_rng(5)
    for t, z in zip(*_random_states(rng, far_reference, 20), strict=True):
        u, info = controller.compute(t, z - far_reference.flat(t, 3)[0], far_reference)
        assert bounds[0] <= u <= bounds[1]
        assert DIAGNOSTIC_KEYS <= set(info)
        # Clarabel lands on a bound to within its tolerance
        assert info["saturated"] == any(abs(u - b) <= saturation_reach(b) for b in bounds)
        saturated += info["saturated"]
    assert saturated >= 15


@pytest.mark.parametrize("name", ["constrained_qp", "socp"])
def test_the_cvxpy_path_counts_the_steps_on_a_bound_as_the_exact_path(name, plant, nominal, clf):
    """Both solver paths decide alike (to the solvers' accuracy), so the saturation flag, which
    the report's saturation rates count, must agree step by step; Clarabel's optimum at an
    active bound lies up to ~3e-7 inside it, and the flag's reach must cover that."""
    bounds = (-0.2617993877991494, 0.2617993877991494)  # the paper's +-15 deg
    reference = Sinusoid(amplitude=0.6, omega=1.5, offset=0.0)
    kwargs = dict(clf=clf, nominal=nominal, posterior=PlantPosterior(plant, 1e-3 * np.eye(2)),
                  input_bounds=bounds)  # fmt: skip
    exact = make_controller(name, method="exact", **kwargs)
    generic = make_controller(name, method="clarabel", **kwargs)
    rng = np.random.default_rng(11)
    flags = []
    for t, z in zip(*_random_states(rng, reference, 300), strict=True):
        e = z - reference.flat(t, 3)[0]
        (u_exact, exact_info), (u_generic, generic_info) = (
            controller.compute(t, e, reference) for controller in (exact, generic)
        )
        assert u_generic == pytest.approx(u_exact, abs=1e-5)
        assert generic_info["saturated"] == exact_info["saturated"], (u_exact, u_generic)
        flags.append(exact_info["saturated"])
    assert 30 <= sum(flags) <= 270  # bounds active on some steps, free on others


@pytest.mark.parametrize(("name", "params"), LEARNING)
def test_nonfinite_posterior_holds_the_previous_input(name, params, plant, nominal, clf, reference):
    posterior = FlakyPosterior(plant, bad_calls={1, 3})
    controller = make_controller(name, clf=clf, nominal=nominal, posterior=posterior, **params)
    z = reference.flat(0.0, 3)[0] + 0.1
    u1, info1 = controller.compute(0.0, z, reference)
    assert (u1, info1["fallback"]) == (0.0, True)
    u2, info2 = controller.compute(0.0, z, reference)
    assert not info2["fallback"] and math.isfinite(u2) and u2 != 0.0
    u3, info3 = controller.compute(0.0, z, reference)
    assert (u3, info3["fallback"]) == (u2, True)
    assert info3["status"].endswith(":hold")
    assert controller.fallback_count == 2
    controller.reset()
    assert controller.fallback_count == 0


def test_saturation_is_flagged_only_on_a_finite_bound(clf):
    zero_reference = Sinusoid(amplitude=0.0, omega=1.0)  # e = z, v_des = -K z
    e = np.array([0.1, 0.0, 0.0])
    v_des = -float(clf.K[0] @ e)
    for u_free in (5.0, -5.0):  # c1 = 1, Sigma = 0: the closed form is u = v_des - c0
        posterior = FixedPosterior([v_des - u_free, 1.0], np.zeros((2, 2)))
        u, info = ClosedForm(posterior, clf, (-math.inf, 1.0)).compute(0.0, e, zero_reference)
        assert (u, info["saturated"]) == ((1.0, True) if u_free > 1.0 else (u_free, False))
        assert u == pytest.approx(min(u_free, 1.0), rel=1e-12)


def test_nonfinite_reference_holds_and_a_misshaped_one_is_named(nominal, clf):
    class BrokenReference:
        def __init__(self, z_ref):
            self.z_ref = np.asarray(z_ref, dtype=np.float64)

        def flat(self, t, n):
            return self.z_ref, 0.0

    controller = NominalLQR(nominal, clf)
    u, info = controller.compute(0.0, np.zeros(3), BrokenReference([0.0, np.inf, 0.0]))
    assert (u, info["fallback"], info["status"]) == (0.0, True, "nonfinite_state:hold")
    with pytest.raises(ValueError, match=r"reference z_ref must have shape \(3,\)"):
        controller.compute(0.0, np.zeros(3), BrokenReference(np.zeros((2, 3))))


def test_nominal_lqr_is_the_nominal_inverse_and_holds_on_a_nonfinite_state(nominal, clf, reference):
    controller = NominalLQR(nominal, clf)
    z = reference.flat(1.0, 3)[0] + np.array([0.1, -0.1, 0.2])
    u, info = controller.compute(1.0, z, reference)
    assert float(nominal.flat_input(z, u)) == pytest.approx(info["v_des"], rel=1e-12)
    u_nan, info_nan = controller.compute(1.1, np.full(3, np.nan), reference)
    assert (u_nan, info_nan["fallback"], info_nan["status"]) == (u, True, "nonfinite_state:hold")


def test_robust_lqr_bound_covers_the_flat_input_error_under_posterior_samples(
    plant, nominal, clf, reference
):
    rng = np.random.default_rng(6)
    sigma = np.array([[0.4, 0.05], [0.05, 0.5]])
    posterior = PlantPosterior(plant, sigma, offset=(0.3, -1.0))
    controller = RobustLQR(posterior, nominal, clf, delta=0.05)
    samples = 200_000
    tolerance = 4.0 * math.sqrt(
        controller.settings.probability * (1 - controller.settings.probability) / samples
    )
    for t, z in zip(*_random_states(rng, reference, 5), strict=True):
        u, info = controller.compute(t, z, reference)
        assert info["status"] == "ok"
        c, _ = posterior.affine_form(z)
        alpha, beta = rng.multivariate_normal(c, sigma, size=samples).T
        v = alpha + beta * u  # the plant's flat input under posterior samples of psi
        eta = v - (info["v_des"] + info["v_rob"])
        assert np.mean(np.abs(eta) <= info["bound"]) >= controller.settings.probability - tolerance
        # robust CLF decrease: 2 w (v - v_nom) <= 0 whenever |eta| <= c
        w = float(clf.w(clf.error(z, reference.flat(t, 3)[0])))
        decrease = np.mean(2.0 * w * (v - info["v_des"]) <= 0.0)
        assert decrease >= controller.settings.probability - tolerance


def test_robust_lqr_boundary_layer_scales_the_robust_term(plant, nominal, clf, reference):
    posterior = PlantPosterior(plant, 0.2 * np.eye(2))
    z = reference.flat(0.0, 3)[0] + np.array([0.0, 0.0, 1e-3])
    w = float(clf.w(clf.error(z, reference.flat(0.0, 3)[0])))
    layer = 10.0 * abs(w)
    sign_law = RobustLQR(posterior, nominal, clf).compute(0.0, z, reference)[1]
    smooth = RobustLQR(posterior, nominal, clf, boundary_layer=layer).compute(0.0, z, reference)[1]
    assert sign_law["v_rob"] == pytest.approx(-sign_law["bound"] * np.sign(w))
    assert smooth["v_rob"] == pytest.approx(-smooth["bound"] * w / layer)


def test_closed_loop_on_the_quadrotor_tracks(plant, nominal, clf):
    """With a near-exact posterior every learning controller beats the nominal model."""
    reference = Sinusoid(amplitude=0.2, omega=0.7)
    posterior = PlantPosterior(plant, 1e-4 * np.eye(2))
    errors = {}
    for name, params in [("nominal_lqr", {}), *LEARNING]:
        controller = make_controller(name, clf=clf, nominal=nominal, posterior=posterior, **params)
        rollout = simulate(
            plant, controller, reference, duration=4.0, control_dt=0.01, sim_dt=0.005
        )
        assert not np.any(rollout.diagnostics["fallback"].astype(bool))
        label = f"{name}/{params.get('method', '')}"
        errors[label] = float(np.sqrt(np.mean((rollout.z_true[:, 0] - rollout.z_ref[:, 0]) ** 2)))
    nominal_error = errors.pop("nominal_lqr/")
    assert nominal_error > 1e-3
    for label, error in errors.items():
        assert error < 0.2 * nominal_error, (label, error, nominal_error)


def test_make_controller_routes_components_and_parameters(plant, nominal, clf):
    posterior = PlantPosterior(plant)
    socp = make_controller(
        "socp", clf=clf, nominal=nominal, posterior=posterior, input_bounds=(-1, 1), rho=100.0
    )
    assert isinstance(socp, SocpController)
    assert (socp.rho, socp.beta_half, socp.input_bounds) == (100.0, 2.0, (-1.0, 1.0))
    lqr = make_controller("nominal_lqr", clf=clf, nominal=nominal, posterior=None)
    assert isinstance(lqr, NominalLQR)
    assert set(CONTROLLERS) == {
        "nominal_lqr",
        "closed_form",
        "constrained_qp",
        "socp",
        "robust_lqr",
        "robust_lqr_exact",
    }


@pytest.mark.parametrize(
    ("name", "params", "components", "match"),
    [
        ("lqr", {}, {}, r"unknown controller 'lqr'; valid: \['closed_form'"),
        ("socp", {"beta": 2.0}, {}, r"unknown parameter\(s\) \['beta'\].*valid: \['beta_half'"),
        ("closed_form", {}, {"posterior": None}, "needs a posterior"),
        ("robust_lqr_exact", {}, {"nominal": None}, "needs a nominal"),
        ("socp", {"method": "mosek"}, {}, "method must be one of"),
        ("socp", {"rho": -1.0}, {}, "rho must be"),
        ("socp", {"beta_half": -0.5}, {}, r"beta_half must be finite and >= 0, got -0.5"),
        ("robust_lqr_exact", {"delta": 1.5}, {}, "delta must lie"),
        ("closed_form", {}, {"input_bounds": (1.0, -1.0)}, "input_bounds"),
    ],
)
def test_make_controller_rejects_bad_input(name, params, components, match, plant, nominal, clf):
    arguments = {"clf": clf, "nominal": nominal, "posterior": PlantPosterior(plant)}
    arguments.update(components)
    with pytest.raises(ValueError, match=match):
        make_controller(name, **arguments, **params)


def test_wrong_component_types_are_named(nominal, clf):
    with pytest.raises(TypeError, match="posterior must provide affine_form"):
        ClosedForm(object(), clf)
    with pytest.raises(TypeError, match="nominal must be a FlatSystem"):
        NominalLQR(object(), clf)
    with pytest.raises(TypeError, match="clf must be a ClfDesign"):
        NominalLQR(nominal, clf="lqr")
    with pytest.raises(ValueError, match=r"z_hat must have shape \(3,\)"):
        NominalLQR(nominal, clf).compute(0.0, np.zeros(2), Sinusoid(1.0, 1.0))
