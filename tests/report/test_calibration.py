"""GP calibration: coverage against Gaussian Monte Carlo, the conformal quantile's guarantee."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatgp_torch.report.calibration import calibration, conformal_beta_half, nominal_level
from tests.helpers.budget import examples


def test_nominal_levels_are_the_gaussian_probabilities() -> None:
    # erf(k / sqrt 2) is an independent closed form of 2 Phi(k) - 1.
    for k in (1, 2, 3, 0.5):
        assert nominal_level(k) == pytest.approx(math.erf(k / math.sqrt(2.0)), abs=1e-14)


def test_a_calibrated_gaussian_posterior_meets_its_levels(rng: np.random.Generator) -> None:
    n = 200_000
    sigma = rng.uniform(0.1, 3.0, n)
    mean = rng.normal(size=n)
    target = mean + sigma * rng.normal(size=n)
    result = calibration(mean, sigma, target)
    for k, coverage in result.coverage.items():  # Monte Carlo error ~ 1e-3
        assert coverage == pytest.approx(nominal_level(k), abs=5e-3)
    overconfident = calibration(mean, sigma / 2.0, target)
    assert overconfident.coverage[2] == pytest.approx(nominal_level(1), abs=5e-3)


def test_the_conformal_scale_covers_at_least_its_level_on_new_samples(
    rng: np.random.Generator,
) -> None:
    # Student-t errors: the Gaussian scale 1.96 under-covers, the conformal scale does not.
    trials, n, level = 400, 60, 0.9
    covered = []
    for _ in range(trials):
        sigma = rng.uniform(0.5, 2.0, n + 1)
        error = sigma * rng.standard_t(df=2, size=n + 1)
        beta = conformal_beta_half(np.zeros(n), sigma[:n], error[:n], level)
        covered.append(abs(error[n]) <= beta * sigma[n])
    # P(covered) >= level; the mean of 400 trials lies within 3 standard errors of it.
    assert np.mean(covered) >= level - 3 * math.sqrt(level * (1 - level) / trials)


@settings(max_examples=examples(50), deadline=None)
@given(
    st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=80),
    st.floats(0.05, 0.95),
)
def test_the_conformal_scale_is_the_rank_of_the_definition(
    errors: list[float], level: float
) -> None:
    error = np.asarray(errors)
    rank = math.ceil((error.size + 1) * level)
    if rank > error.size:
        with pytest.raises(ValueError, match="too few"):
            conformal_beta_half(np.zeros_like(error), np.ones_like(error), error, level)
        return
    beta = conformal_beta_half(np.zeros_like(error), np.ones_like(error), error, level)
    assert np.sum(np.abs(error) <= beta) >= rank  # at least rank samples covered
    assert np.sum(np.abs(error) < beta) < rank  # and beta is the smallest such scale


def test_bad_inputs_are_named() -> None:
    with pytest.raises(ValueError, match="one non-empty shape"):
        calibration(np.zeros(3), np.ones(2), np.zeros(3))
    with pytest.raises(ValueError, match="level"):
        conformal_beta_half(np.zeros(3), np.ones(3), np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="zero posterior variance"):
        conformal_beta_half(np.zeros(3), np.zeros(3), np.ones(3), 0.5)
