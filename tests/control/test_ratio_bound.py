"""The ratio-of-Gaussians CDF and bound against Monte Carlo, numerical integration of the density,
and the Gaussian / reciprocal limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate
from scipy.stats import cauchy, norm

from flatgp_torch.control.ratio_bound import (
    DEFAULT_CAP,
    interval_probability,
    ratio_bound,
    ratio_cdf,
    ratio_density,
)
from tests.helpers.budget import examples

SAMPLES = 10**6
# (mean_x, mean_y, std_x, std_y, rho): the authors' case (0, 1 + dmu/dv, sigma, std dg/dv, 0),
# a denominator near 0, a correlated pair, a heavy tail.
CASES = [
    (0.0, 0.93, 0.3, 0.2, 0.0),
    (0.0, -0.07, 0.3, 0.2, 0.0),
    (0.5, 0.1, 1.0, 0.7, 0.4),
    (1.0, 2.0, 0.5, 1.5, -0.6),
    (0.0, 0.0, 1.0, 1.0, 0.0),
]
POINTS = [-3.0, -0.5, 0.0, 0.4, 2.5]


def _samples(case: tuple, seed: int = 0) -> np.ndarray:
    mean_x, mean_y, std_x, std_y, rho = case
    rng = np.random.default_rng(seed)
    a, b = rng.standard_normal((2, SAMPLES))
    x = mean_x + std_x * a
    y = mean_y + std_y * (rho * a + math.sqrt(1 - rho**2) * b)
    return x / y


def _within_binomial_error(estimate: float, probability: float) -> bool:
    """|estimate - p| below 5 binomial standard errors of SAMPLES draws (plus rounding)."""
    return (
        abs(estimate - probability)
        <= 5 * math.sqrt(probability * (1 - probability) / SAMPLES) + 1e-12
    )


@pytest.mark.parametrize("case", CASES)
def test_cdf_equals_monte_carlo(case: tuple) -> None:
    ratio = _samples(case)
    for z in POINTS:
        assert _within_binomial_error(np.mean(ratio <= z), ratio_cdf(z, *case)), z


@pytest.mark.parametrize("case", CASES[:4])
def test_cdf_equals_the_integral_of_hinkleys_density(case: tuple) -> None:
    for low, high in [(-3.0, -0.5), (-0.5, 0.4), (0.4, 2.5)]:
        area, _ = integrate.quad(lambda z: ratio_density(z, *case), low, high, epsabs=1e-13)
        assert ratio_cdf(high, *case) - ratio_cdf(low, *case) == pytest.approx(area, abs=1e-9)
    tail, _ = integrate.quad(lambda z: ratio_density(z, *case), -np.inf, 0.0, epsabs=1e-13)
    assert ratio_cdf(0.0, *case) == pytest.approx(tail, abs=1e-8)


@settings(max_examples=examples(50), deadline=None)
@given(
    mean_x=st.floats(-3.0, 3.0),
    mean_y=st.floats(-3.0, 3.0),
    std_x=st.floats(0.05, 3.0),
    std_y=st.floats(0.05, 3.0),
    rho=st.floats(-0.95, 0.95),
    low=st.floats(-5.0, 5.0),
    width=st.floats(0.01, 5.0),
)
def test_cdf_increments_equal_the_integrated_density(
    mean_x: float, mean_y: float, std_x: float, std_y: float, rho: float, low: float, width: float
) -> None:
    case = (mean_x, mean_y, std_x, std_y, rho)
    area, _ = integrate.quad(
        lambda z: ratio_density(z, *case), low, low + width, epsabs=1e-12, limit=200
    )
    increment = ratio_cdf(low + width, *case) - ratio_cdf(low, *case)
    assert increment == pytest.approx(area, abs=1e-8)
    assert 0.0 <= ratio_cdf(low, *case) <= ratio_cdf(low + width, *case) <= 1.0


def test_standard_normals_give_cauchy() -> None:
    for z in POINTS:
        assert ratio_cdf(z, 0.0, 0.0, 1.0, 1.0) == pytest.approx(cauchy.cdf(z), abs=1e-14)


@pytest.mark.parametrize("case", CASES)
def test_bound_covers_the_probability_by_monte_carlo(case: tuple) -> None:
    probability = math.sqrt(1 - 0.05)
    bound = ratio_bound(probability, *case)
    assert bound.attained and 0 < bound.c < DEFAULT_CAP
    assert bound.probability == pytest.approx(probability, abs=1e-11)
    coverage = np.mean(np.abs(_samples(case, seed=1)) <= bound.c)
    assert _within_binomial_error(coverage, probability)


@settings(max_examples=examples(200), deadline=None)
@given(
    mean_y=st.floats(-3.0, 3.0),
    std_x=st.floats(1e-3, 3.0),
    std_y=st.floats(1e-3, 3.0),
    rho=st.floats(-0.9, 0.9),
    probability=st.floats(0.5, 0.999),
)
def test_bound_solves_its_equation_or_reports_the_cap(
    mean_y: float, std_x: float, std_y: float, rho: float, probability: float
) -> None:
    case = (0.0, mean_y, std_x, std_y, rho)
    bound = ratio_bound(probability, *case)
    if bound.attained:
        assert interval_probability(bound.c, *case) == pytest.approx(probability, abs=1e-10)
        assert interval_probability(0.999 * bound.c, *case) < probability
    else:
        assert bound.c == DEFAULT_CAP
        assert interval_probability(DEFAULT_CAP, *case) < probability


def test_deterministic_denominator_is_gaussian() -> None:
    # sigma_y = 0: Z ~ N(0, sigma_x^2 / mu_y^2), and the general formula converges to it.
    p = 0.95
    exact = norm.ppf(0.5 * (1 + p)) * 0.3 / 0.8
    assert ratio_bound(p, 0.0, 0.8, 0.3, 0.0).c == pytest.approx(exact, rel=1e-12)
    assert ratio_bound(p, 0.0, 0.8, 0.3, 1e-7).c == pytest.approx(exact, rel=1e-6)
    assert ratio_cdf(0.2, 0.1, -0.8, 0.3, 0.0) == pytest.approx(norm.cdf(0.2, -0.125, 0.375))


def test_denominator_mean_to_zero_is_continuous_and_heavy_tailed() -> None:
    at_zero = ratio_bound(0.9747, 0.0, 0.0, 0.3, 0.2).c
    near = ratio_bound(0.9747, 0.0, 1e-9, 0.3, 0.2).c
    assert near == pytest.approx(at_zero, rel=1e-6)
    assert at_zero > 10 * ratio_bound(0.9747, 0.0, 1.0, 0.3, 0.2).c
    assert ratio_cdf(0.7, 0.0, 0.0, 0.3, 0.2) == pytest.approx(cauchy.cdf(0.7, scale=1.5))


def test_constant_numerator() -> None:
    # sigma_x = 0, mu_x = 0: Z = 0 surely; mu_x != 0: Z = mu_x / Y, checked by Monte Carlo.
    assert ratio_bound(0.95, 0.0, 1.0, 0.0, 1.0).c == 0.0
    case = (1.0, 1.0, 0.0, 1.0, 0.0)
    ratio = _samples(case)
    for z in POINTS:
        assert _within_binomial_error(np.mean(ratio <= z), ratio_cdf(z, *case)), z
    bound = ratio_bound(0.95, *case)
    assert _within_binomial_error(np.mean(np.abs(ratio) <= bound.c), 0.95)


def test_cap_when_the_probability_is_out_of_reach() -> None:
    bound = ratio_bound(0.9999, 0.0, 0.0, 1.0, 1.0, cap=100.0)  # Cauchy: Pr{|Z| <= 100} = 0.9936
    assert not bound.attained and bound.c == 100.0
    assert bound.probability == pytest.approx(2 * cauchy.cdf(100.0) - 1, abs=1e-12)
    assert not ratio_bound(0.5, 0.0, 0.0, 1.0, 0.0).attained  # Y = 0: no ratio


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: ratio_bound(1.0, 0.0, 1.0, 1.0, 1.0), "probability"),
        (lambda: ratio_bound(0.9, 0.0, 1.0, -1.0, 1.0), "standard deviations"),
        (lambda: ratio_bound(0.9, 0.0, 1.0, 1.0, 1.0, 1.0), "correlation"),
        (lambda: ratio_bound(0.9, 0.0, 1.0, 1.0, 1.0, cap=0.0), "cap"),
        (lambda: interval_probability(-1.0, 0.0, 1.0, 1.0, 1.0), "c must be"),
        (lambda: ratio_density(0.0, 0.0, 1.0, 0.0, 1.0), "std_x > 0"),
    ],
)
def test_rejects_invalid_arguments(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()
