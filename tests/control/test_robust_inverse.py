"""The robust LQR of [5]: its bound against Monte Carlo of the ratio, its input law, the controller."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import cholesky

from flatgp_torch.control.clf import lqr_clf
from flatgp_torch.control.robust_inverse import InverseRobustLQR, inverse_robust_step
from flatgp_torch.control.robust_settings import RobustSettings
from flatgp_torch.gp.inverse_posterior import InversePosterior
from flatgp_torch.references import make_reference
from flatgp_torch.systems import make_system
from tests.helpers.budget import examples


class FixedInverse:
    """An inverse GP that predicts the same moments everywhere."""

    def __init__(
        self, mean: float, variance: float, slope: float, slope_variance: float, noise: float
    ):
        self.noise_variance = noise
        self._p = SimpleNamespace(
            mean=mean, variance=variance, mean_derivative=slope, derivative_variance=slope_variance
        )

    def predict(self, z, v):
        return self._p


@pytest.mark.parametrize(
    ("slope", "slope_variance"), [(-0.07, 0.01), (-0.5, 0.04), (0.3, 0.2), (0.0, 0.0)]
)
def test_bound_covers_the_ratio_with_probability_sqrt_one_minus_delta(slope, slope_variance):
    inverse = FixedInverse(0.1, 0.04, slope, slope_variance, 0.01)
    step = inverse_robust_step(inverse, np.zeros(3), 0.5, 1.0, RobustSettings())
    assert step.attained
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, math.sqrt(0.04 + 0.01), 10**6)
    y = rng.normal(1.0 + slope, math.sqrt(slope_variance), 10**6)
    coverage = np.mean(np.abs(x / y) <= step.bound)
    target = math.sqrt(0.95)
    assert abs(coverage - target) < 4 * math.sqrt(target * (1 - target) / 10**6)


def test_a_denominator_near_zero_hits_the_cap():
    inverse = FixedInverse(0.0, 1.0, -1.0, 0.01, 0.0)  # 1 + dmu/dv = 0: a heavy tail
    step = inverse_robust_step(inverse, np.zeros(3), 0.0, -2.0, RobustSettings(max_bound=5.0))
    assert (step.bound, step.attained) == (5.0, False)
    assert step.v_rob == 5.0  # -c sign(w), w < 0


@settings(max_examples=examples(50), deadline=None)
@given(
    w=st.floats(-10, 10),
    eps=st.sampled_from([0.0, 0.1, 2.0]),
    v_des=st.floats(-5, 5),
)
def test_input_law_is_v_des_plus_mean_minus_c_times_direction(w, eps, v_des):
    inverse = FixedInverse(0.3, 0.02, 0.1, 0.01, 0.005)
    step = inverse_robust_step(inverse, np.zeros(3), v_des, w, RobustSettings(boundary_layer=eps))
    direction = np.clip(w / eps, -1, 1) if eps > 0 else np.sign(w)
    assert step.v_rob == pytest.approx(-step.bound * direction, abs=1e-15)
    assert step.v_command == pytest.approx(v_des + 0.3 + step.v_rob, abs=1e-12)


@pytest.mark.parametrize(
    "bad", [{"delta": 0.0}, {"delta": 1.0}, {"max_bound": -1.0}, {"boundary_layer": -0.1}]
)
def test_invalid_settings_are_refused(bad):
    with pytest.raises(ValueError):
        RobustSettings(**bad)


def _posterior() -> InversePosterior:
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(30, 4))
    lengthscale = np.array([1.0, 1.5, 2.0, 3.0])
    d = (x[:, None, :] - x[None, :, :]) / lengthscale
    gram = 0.5 * np.exp(-0.5 * np.sum(d**2, axis=-1)) + 0.01 * np.eye(30)
    factor = cholesky(gram, lower=True)
    weights = np.linalg.solve(gram, rng.standard_normal(30))
    return InversePosterior(x, weights, factor, lengthscale, 0.5, 0.0, 0.01)


def test_controller_applies_the_nominal_inverse_of_the_commanded_flat_input():
    nominal = make_system("quadrotor_1d", variant="nominal")
    clf = lqr_clf(3, Q=[20.0, 15.0, 5.0], R=0.1)
    inverse = _posterior()
    reference = make_reference({"kind": "t_sin", "amplitude": 0.2, "omega": 0.5})
    z = np.array([0.05, -0.1, 0.2])
    controller = InverseRobustLQR(inverse, nominal, clf, None)
    u, info = controller.compute(1.0, z, reference)
    z_ref, v_ref = reference.flat(1.0, 3)
    terms = clf.terms(z - z_ref, v_ref)
    v_des, w = terms.v_nom, terms.w
    step = inverse_robust_step(inverse, z, v_des, w, RobustSettings())
    assert u == pytest.approx(float(nominal.inverse(z, step.v_command)), rel=1e-12)
    assert info["bound"] == step.bound and info["denominator"] == step.denominator
    bounded = InverseRobustLQR(inverse, nominal, clf, (-1e-3, 1e-3))
    u_bounded, info_bounded = bounded.compute(1.0, z, reference)
    assert u_bounded == pytest.approx(np.clip(u, -1e-3, 1e-3)) and info_bounded["saturated"]


def test_controller_refuses_a_forward_posterior():
    nominal = make_system("quadrotor_1d", variant="nominal")
    clf = lqr_clf(3, Q=[20.0, 15.0, 5.0], R=0.1)
    with pytest.raises(TypeError, match="inverse GP"):
        InverseRobustLQR(SimpleNamespace(affine_form=lambda z: None), nominal, clf)


@pytest.mark.parametrize("eps", [0.0, 0.1])
def test_a_non_finite_w_has_no_direction(eps) -> None:
    settings = RobustSettings(boundary_layer=eps)
    assert all(math.isnan(settings.direction(w)) for w in (math.nan, math.inf, -math.inf))
    assert settings.direction(0.0) == 0.0
