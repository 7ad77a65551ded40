"""The robust-LQR flat-input error bound against Monte Carlo samples of the GP posterior.

Under the affine posterior the plant's flat input is psi(z, u) = alpha + beta u with
(alpha, beta) ~ N(c, Sigma); sampling (alpha, beta) is therefore sampling the GP posterior.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flatgp_torch.control.affine_form import AffineForm
from flatgp_torch.control.robust import FlatInputPrediction, flat_input_error_bound

PROBABILITY = math.sqrt(1.0 - 0.05)
SAMPLES = 200_000


def _random_instance(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Posterior (c, Sigma), v_des, and a nominal gain within 25 % of the posterior-mean gain.

    The gain's posterior standard deviation is 2-20 % of its mean: a learned model that knows the
    sign of the input effect, where a finite bound exists.
    """
    c = np.array([rng.normal(0.0, 2.0), rng.uniform(0.5, 3.0)])
    std = np.array([rng.uniform(0.1, 1.0), c[1] * rng.uniform(0.02, 0.2)])
    correlation = rng.uniform(-0.9, 0.9)
    sigma = np.outer(std, std) * np.array([[1.0, correlation], [correlation, 1.0]])
    return c, sigma, float(rng.normal(0.0, 3.0)), float(c[1] * rng.uniform(0.8, 1.25))


def _achieved_error(
    rng: np.random.Generator, c: np.ndarray, sigma: np.ndarray, u: float, target: float
) -> np.ndarray:
    """Samples of eta = psi(z, u) - target under the posterior."""
    alpha, beta = rng.multivariate_normal(c, sigma, size=SAMPLES).T
    return alpha + beta * u - target


@pytest.mark.parametrize("direction", [1.0, -1.0, 0.0, 0.4])
def test_bound_has_the_stated_coverage_under_posterior_samples(direction: float) -> None:
    rng = np.random.default_rng(7)
    for _ in range(3):
        c, sigma, v_des, beta_hat = _random_instance(rng)
        u_mean = (v_des - c[0]) / c[1]
        prediction = FlatInputPrediction.from_affine_form(
            AffineForm(c, sigma).single_input(), u=u_mean, nominal_beta=beta_hat, v_target=v_des
        )
        bound = flat_input_error_bound(
            prediction, direction=direction, probability=PROBABILITY, max_bound=1e3
        )
        assert bound.attained
        v_rob = -bound.value * direction
        # the robust term shifts the command by v_rob, i.e. the plant input by v_rob / beta_hat
        eta = _achieved_error(rng, c, sigma, u_mean + v_rob / beta_hat, v_des + v_rob)
        covered = np.mean(np.abs(eta) <= bound.value)
        standard_error = math.sqrt(PROBABILITY * (1.0 - PROBABILITY) / SAMPLES)
        assert covered >= PROBABILITY - 4.0 * standard_error
        assert abs(covered - bound.coverage) <= 4.0 * standard_error
        # tight: ten percent less robustness no longer reaches the probability
        smaller = 0.9 * bound.value
        eta = _achieved_error(
            rng, c, sigma, u_mean - smaller * direction / beta_hat, v_des - smaller * direction
        )
        assert np.mean(np.abs(eta) <= smaller) < PROBABILITY - 4.0 * standard_error


def test_exact_posterior_needs_no_robustness() -> None:
    prediction = FlatInputPrediction.from_affine_form(
        AffineForm([0.3, 1.7], np.zeros((2, 2))).single_input(),
        u=0.4,
        nominal_beta=1.2,
        v_target=0.3 + 1.7 * 0.4,
    )
    bound = flat_input_error_bound(prediction, direction=1.0, probability=0.99, max_bound=10.0)
    assert bound.value == 0.0
    assert bound.attained


def test_without_robust_shift_the_bound_is_the_gaussian_quantile() -> None:
    sigma = np.array([[0.5, 0.1], [0.1, 0.2]])
    u = 0.7
    prediction = FlatInputPrediction.from_affine_form(
        AffineForm([1.0, 2.0], sigma).single_input(), u=u, nominal_beta=1.0, v_target=1.0 + 2.0 * u
    )
    bound = flat_input_error_bound(prediction, direction=0.0, probability=0.95, max_bound=10.0)
    std = math.sqrt(sigma[0, 0] + 2 * sigma[0, 1] * u + sigma[1, 1] * u**2)
    assert bound.value == pytest.approx(1.959963984540054 * std, rel=1e-9)


def test_expansion_matches_finite_differences_of_the_posterior() -> None:
    c = np.array([0.2, 1.5])
    sigma = np.array([[0.3, -0.05], [-0.05, 0.12]])
    u, beta_hat, target = -0.6, 0.8, 0.1
    prediction = FlatInputPrediction.from_affine_form(
        AffineForm(c, sigma).single_input(), u=u, nominal_beta=beta_hat, v_target=target
    )

    def moments(offset: float) -> tuple[float, float]:
        shifted = u + offset / beta_hat
        bar = np.array([1.0, shifted])
        return float(c @ bar) - target - offset, float(bar @ sigma @ bar)

    h = 1e-5
    (m_plus, s_plus), (m_0, s_0), (m_minus, s_minus) = moments(h), moments(0.0), moments(-h)
    assert prediction.mean_error == pytest.approx(m_0, abs=1e-12)
    assert prediction.mean_slope - 1.0 == pytest.approx((m_plus - m_minus) / (2 * h), rel=1e-7)
    assert prediction.variance == pytest.approx(s_0, rel=1e-12)
    assert prediction.variance_slope == pytest.approx((s_plus - s_minus) / (2 * h), rel=1e-6)
    assert prediction.slope_variance == pytest.approx(
        (s_plus - 2 * s_0 + s_minus) / (2 * h * h), rel=1e-4
    )
    for offset in (-2.0, 0.5, 3.0):
        assert prediction.error_moments(offset) == pytest.approx(moments(offset), rel=1e-12)


def test_unreachable_probability_is_capped_and_flagged() -> None:
    # the posterior mean gain is three times the nominal one: the robust term itself
    # adds an error twice its size, so no finite bound covers the error
    prediction = FlatInputPrediction.from_affine_form(
        AffineForm([0.0, 3.0], np.diag([0.1, 0.01])).single_input(),
        u=0.0,
        nominal_beta=1.0,
        v_target=0.0,
    )
    bound = flat_input_error_bound(prediction, direction=1.0, probability=0.95, max_bound=50.0)
    assert bound.value == 50.0
    assert not bound.attained
    assert bound.coverage < 0.95


@pytest.mark.parametrize(
    ("keyword", "value", "match"),
    [
        ("probability", 1.0, "probability"),
        ("max_bound", -1.0, "max_bound"),
        ("direction", 2.0, "direction"),
    ],
)
def test_invalid_arguments_are_named(keyword: str, value: float, match: str) -> None:
    prediction = FlatInputPrediction(0.0, 1.0, 1.0, 0.0, 0.0)
    arguments = {"direction": 1.0, "probability": 0.9, "max_bound": 10.0, keyword: value}
    with pytest.raises(ValueError, match=match):
        flat_input_error_bound(prediction, **arguments)


def test_affine_form_shape_and_nominal_gain_are_checked() -> None:
    with pytest.raises(ValueError, match="affine form"):
        FlatInputPrediction.from_affine_form(
            AffineForm([0.0, 1.0, 2.0], np.eye(3)).single_input(),
            u=0.0,
            nominal_beta=1.0,
            v_target=0.0,
        )
    with pytest.raises(ValueError, match="nominal_beta"):
        FlatInputPrediction.from_affine_form(
            AffineForm([0.0, 1.0], np.eye(2)).single_input(), u=0.0, nominal_beta=0.0, v_target=0.0
        )
