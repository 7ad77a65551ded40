"""The controllers for m > 1 inputs / p > 1 flat outputs against independent truth.

Truth: scipy.optimize.minimize (unconstrained, with bounds, and on the slack-eliminated SOCP
objective written out here), the CLF terms recomputed from P, B, K, and the Gaussian quantile of
the predicted flat state for the chance constraints.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.special import ndtri

from flatgp_torch.control import lqr_clf, make_controller
from flatgp_torch.control.box_qp import box_qp
from flatgp_torch.control.chance_constraints import discretised_integrator_chains
from flatgp_torch.references import Circle
from flatgp_torch.systems.planar_quadrotor import PlanarQuadrotor

ORDERS = (3, 3)
CLF = lqr_clf(ORDERS, [20.0, 15.0, 5.0] * 2, 0.1)
BOUNDS = [(-2.0, 2.0), (-0.3, 0.3)]


class FixedForm:
    """A posterior with the same (c, Sigma) everywhere; p outputs, m inputs."""

    def __init__(self, c, sigma):
        self.c, self.sigma = np.asarray(c, float), np.asarray(sigma, float)
        self.num_outputs, self.num_inputs = self.c.shape[0], self.c.shape[1] - 1

    def affine_form(self, z):
        return self.c.copy(), self.sigma.copy()


def _random_form(rng, p=2, m=2, scale=1.0):
    c = rng.normal(size=(p, m + 1)) * scale
    roots = rng.normal(size=(p, m + 1, m + 1)) * 0.3
    return c, roots @ np.swapaxes(roots, -1, -2)


def _objective(c, sigma, v_des):
    def value(u):
        x = np.concatenate([[1.0], u])
        return float(np.sum((c @ x - v_des) ** 2) + np.einsum("i,pij,j->", x, sigma, x))

    return value


def _state_and_reference(rng):
    reference = Circle(1.0, 1.0)
    z_ref, v_ref = reference.flat(0.0, ORDERS)
    return z_ref + rng.normal(size=6) * 0.3, reference, v_ref


def test_tracking_objective_matches_its_definition(rng):
    from flatgp_torch.control.affine_form import AffineForm

    for _ in range(20):
        c, sigma = _random_form(rng)
        v_des = rng.normal(size=2)
        hessian, gradient = AffineForm(c, sigma).tracking_objective(v_des)
        value = _objective(c, sigma, v_des)
        for _ in range(3):
            u = rng.normal(size=2)
            assert u @ hessian @ u + gradient @ u + value(np.zeros(2)) == pytest.approx(value(u))


def test_closed_form_is_the_unconstrained_minimiser(rng):
    for _ in range(20):
        c, sigma = _random_form(rng)
        z, reference, v_ref = _state_and_reference(rng)
        ctrl = make_controller("closed_form", clf=CLF, nominal=None, posterior=FixedForm(c, sigma))
        u, info = ctrl.compute(0.0, z, reference)
        v_des = v_ref - CLF.K @ (z - reference.flat(0.0, ORDERS)[0])
        np.testing.assert_allclose(info["v_des"], v_des, rtol=1e-12)
        truth = minimize(_objective(c, sigma, v_des), np.zeros(2), method="BFGS", tol=1e-12)
        assert u.shape == (2,) and info["status"] == "optimal" and not info["fallback"]
        np.testing.assert_allclose(u, truth.x, rtol=1e-5, atol=1e-5)
        assert _objective(c, sigma, v_des)(u) <= truth.fun + 1e-9


@pytest.mark.parametrize("method", ["exact", "clarabel"])
def test_constrained_qp_is_the_box_minimiser(rng, method):
    objective_gap, saturated = [], []
    for _ in range(25):
        c, sigma = _random_form(rng, scale=2.0)
        z, reference, _ = _state_and_reference(rng)
        ctrl = make_controller(
            "constrained_qp", clf=CLF, nominal=None, posterior=FixedForm(c, sigma),
            input_bounds=BOUNDS, method=method,
        )  # fmt: skip
        u, info = ctrl.compute(0.0, z, reference)
        value = _objective(c, sigma, info["v_des"])
        starts = [np.zeros(2), np.array([1.9, 0.29]), np.array([-1.9, -0.29])]
        truth = min(
            (minimize(value, s, method="L-BFGS-B", bounds=BOUNDS, options={"ftol": 1e-15, "gtol": 1e-12}) for s in starts),
            key=lambda r: r.fun,
        )  # fmt: skip
        assert np.all(u >= [-2.0, -0.3]) and np.all(u <= [2.0, 0.3])
        objective_gap.append(value(u) - truth.fun)
        saturated.append(info["saturated"].any())
        assert info["slack"] == 0.0 and not info["fallback"], info["status"]
        if method == "exact":
            np.testing.assert_allclose(u, truth.x, atol=1e-4)
    tolerance = 1e-9 if method == "exact" else 1e-5
    assert max(objective_gap) <= tolerance * (1.0 + abs(truth.fun))
    assert any(saturated)  # the bounds were active


def test_box_qp_matches_an_independent_solver_with_unbounded_channels(rng):
    for _ in range(50):
        m = int(rng.integers(1, 4))
        root = rng.normal(size=(m + 1, m))
        hessian = root.T @ root
        gradient = rng.normal(size=m) * 4.0
        lower = np.where(rng.random(m) < 0.3, -np.inf, -rng.random(m))
        upper = np.where(rng.random(m) < 0.3, np.inf, rng.random(m))
        u = box_qp(hessian, gradient, lower, upper)
        bounds = [
            (None if math.isinf(lo) else lo, None if math.isinf(hi) else hi)
            for lo, hi in zip(lower, upper, strict=True)
        ]
        truth = minimize(
            lambda x, h=hessian, g=gradient: x @ h @ x + g @ x, np.zeros(m), method="L-BFGS-B",
            bounds=bounds, options={"ftol": 1e-15, "gtol": 1e-12},
        )  # fmt: skip
        assert u @ hessian @ u + gradient @ u <= truth.fun + 1e-9
        np.testing.assert_allclose(u, truth.x, atol=1e-4)


def _socp_objective(c, sigma, v_des, w, h, beta_half, rho):
    """The multi-input filter with the slack eliminated, written from DESIGN section 5."""

    def value(u):
        x = np.concatenate([[1.0], u])
        variances = np.einsum("i,pij,j->p", x, sigma, x)
        tracking = np.sum((c @ x - v_des) ** 2) + variances.sum()
        excess = 2 * w @ (c @ x - v_des) + 2 * beta_half * np.sqrt(max(w**2 @ variances, 0.0)) - h
        return float(tracking + rho * max(excess, 0.0) ** 2)

    return value


@pytest.mark.parametrize("method", ["exact", "clarabel"])
def test_socp_solves_the_multi_input_filter(rng, method):
    hits = 0
    for _ in range(15):
        c, sigma = _random_form(rng, scale=2.0)
        z, reference, _ = _state_and_reference(rng)
        ctrl = make_controller(
            "socp", clf=CLF, nominal=None, posterior=FixedForm(c, sigma), input_bounds=BOUNDS,
            method=method, beta_half=2.0, rho=625.0,
        )  # fmt: skip
        u, info = ctrl.compute(0.0, z, reference)
        terms = CLF.terms(z - reference.flat(0.0, ORDERS)[0], reference.flat(0.0, ORDERS)[1])
        value = _socp_objective(c, sigma, terms.v_nom, terms.w, terms.h, 2.0, 625.0)
        starts = [np.zeros(2), np.array([1.5, 0.2]), np.array([-1.5, -0.2]), u]
        truth = min(
            (minimize(value, s, method="Powell", bounds=BOUNDS, options={"xtol": 1e-10, "ftol": 1e-14}) for s in starts),
            key=lambda r: r.fun,
        )  # fmt: skip
        assert value(u) <= truth.fun + 1e-5 * (1.0 + abs(truth.fun)), info["status"]
        assert info["slack"] >= 0.0 and not info["fallback"]
        hits += info["slack"] > 0.0
    assert hits > 0  # some instances needed the slack


def test_socp_chance_constraints_hold_on_the_prediction():
    dt = 0.02
    a_d, b_d = discretised_integrator_chains(ORDERS, dt)
    plant = PlanarQuadrotor()
    reference = Circle(1.0, 1.0)
    z_ref, _ = reference.flat(0.0, ORDERS)
    c = np.concatenate([np.asarray(plant.alpha(z_ref))[:, None], plant.beta(z_ref)], axis=1)
    sigma = np.broadcast_to(np.diag([0.05, 0.02, 0.02]), (2, 3, 3)).copy()
    z = z_ref + np.array([0.2, 0.0, -1.0, 0.0, 0.0, 0.0])  # asks for a large jerk in x
    normal = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # on the next horizontal acceleration

    def predicted(u):
        x = np.concatenate([[1.0], u])
        g = b_d.T @ normal
        mean = normal @ (a_d @ z + b_d @ (c @ x))
        return mean, math.sqrt(g**2 @ np.einsum("i,pij,j->p", x, sigma, x))

    free = make_controller("socp", clf=CLF, nominal=None, posterior=FixedForm(c, sigma))
    free_mean, _ = predicted(free.compute(0.0, z, reference)[0])
    limit = free_mean - 0.05
    for slack_weight, needs_slack in ((1e8, False), (1e-6, True)):
        spec = {"a": normal.tolist(), "b": limit, "epsilon": 0.05, "slack_weight": slack_weight}
        ctrl = make_controller(
            "socp", clf=CLF, nominal=None, posterior=FixedForm(c, sigma), method="exact",
            state_constraints=[spec], control_dt=dt,
        )  # fmt: skip
        u, info = ctrl.compute(0.0, z, reference)
        assert info["chance_slacks"].shape == (1,)
        mean, std = predicted(u)
        excess = mean + ndtri(0.95) * std - limit
        assert max(excess, 0.0) == pytest.approx(info["chance_slacks"][0], abs=1e-7)
        if needs_slack:  # a cheap slack: the constraint is traded for tracking
            assert info["chance_slacks"][0] > 1e-3
        else:  # a dear slack: the constraint holds, it moved the prediction
            assert info["chance_slacks"][0] < 1e-4
            assert mean < free_mean - 0.04


def test_state_constraints_need_control_dt():
    form = FixedForm(*_random_form(np.random.default_rng(0)))
    with pytest.raises(ValueError, match="control_dt"):
        make_controller("socp", clf=CLF, nominal=None, posterior=form,
                        state_constraints=[{"a": [1.0] * 6, "b": 1.0, "epsilon": 0.1}])  # fmt: skip
    with pytest.raises(ValueError, match="epsilon"):
        make_controller("socp", clf=CLF, nominal=None, posterior=form, control_dt=0.01,
                        state_constraints=[{"a": [1.0] * 6, "b": 1.0, "epsilon": 0.9}])  # fmt: skip


@pytest.mark.parametrize("name", ["robust_lqr", "robust_lqr_exact"])
def test_robust_lqrs_refuse_several_inputs(name):
    form = FixedForm(*_random_form(np.random.default_rng(1)))
    nominal = PlanarQuadrotor(PlanarQuadrotor.NOMINAL_PARAMS)
    with pytest.raises(ValueError, match="one input and one flat output only"):
        make_controller(name, clf=CLF, nominal=nominal, posterior=form)


def test_nominal_lqr_inverts_the_decoupling_matrix(rng):
    nominal = PlanarQuadrotor(PlanarQuadrotor.NOMINAL_PARAMS)
    ctrl = make_controller("nominal_lqr", clf=CLF, nominal=nominal, posterior=None)
    z, reference, _ = _state_and_reference(rng)
    u, info = ctrl.compute(0.0, z, reference)
    np.testing.assert_allclose(nominal.flat_input(z, u), info["v_des"], rtol=1e-10, atol=1e-10)
    assert info["saturated"].shape == (2,) and not info["saturated"].any()
    bounded = make_controller("nominal_lqr", clf=CLF, nominal=nominal, posterior=None,
                              input_bounds=[None, (-1e-3, 1e-3)])  # fmt: skip
    u_bounded, info = bounded.compute(0.0, z, reference)
    assert u_bounded[0] == u[0] and u_bounded[1] == np.clip(u[1], -1e-3, 1e-3)
    assert info["saturated"].tolist() == [False, True]


def test_loop_safety_holds_the_previous_input(rng):
    c, sigma = _random_form(rng)
    form = FixedForm(c, sigma)
    original = float(c[0, 0])
    z, reference, _ = _state_and_reference(rng)
    for name in ("closed_form", "constrained_qp", "socp"):
        ctrl = make_controller(name, clf=CLF, nominal=None, posterior=form, input_bounds=BOUNDS)
        u, _ = ctrl.compute(0.0, z, reference)
        form.c[0, 0] = np.nan
        held, info = ctrl.compute(0.01, z, reference)
        np.testing.assert_array_equal(held, u)
        assert info["fallback"] and info["status"].endswith(":hold") and ctrl.fallback_count == 1
        form.c[0, 0] = original
        ctrl.reset()
        held, info = ctrl.compute(0.0, np.full(6, np.nan), reference)
        np.testing.assert_array_equal(held, np.zeros(2))
        assert info["status"] == "nonfinite_state:hold"
        assert np.isnan(info["v_des"]).all() and info["v_des"].shape == (2,)
    singular = PlanarQuadrotor(PlanarQuadrotor.NOMINAL_PARAMS)
    ctrl = make_controller("nominal_lqr", clf=CLF, nominal=singular, posterior=None)
    free_fall = np.array([0.0, 0.0, 0.0, 0.0, 0.0, -singular.params.gravity])  # T = 0
    u, info = ctrl.compute(0.0, free_fall, reference)
    assert info["fallback"] and info["status"].startswith("singular_decoupling")


def test_posterior_of_the_wrong_size_is_refused():
    c, sigma = _random_form(np.random.default_rng(2), p=3)
    with pytest.raises(ValueError, match="flat outputs"):
        make_controller("socp", clf=CLF, nominal=None, posterior=FixedForm(c, sigma))
