"""Intervals over training seeds with noise seeds nested inside, against a direct computation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from flatgp_torch.report.statistics import controller_errors, interval_unit, nested_interval
from tests.helpers.result_rows import make_row


def test_two_training_seeds_give_the_interval_over_their_noise_seed_means() -> None:
    values = {(0, 0): 1.0, (0, 1): 3.0, (1, 0): 4.0, (1, 1): 8.0, (2, 0): 5.0, (2, 1): 5.0}
    rows = [make_row(training_seed=t, seed=s, mean_abs_error=v) for (t, s), v in values.items()]
    interval = nested_interval(rows, "mean_abs_error")
    means = np.array([2.0, 6.0, 5.0])  # per training seed, over its noise seeds
    half = stats.t.ppf(0.975, df=2) * means.std(ddof=1) / np.sqrt(3)
    assert (interval.mean, interval.n) == (pytest.approx(means.mean()), 3)
    assert interval.half_width == pytest.approx(half)
    assert interval_unit(rows) == "training seeds"
    (summary,) = controller_errors(rows)
    assert summary.error == interval


def test_one_training_seed_gives_the_interval_over_noise_seeds() -> None:
    rows = [make_row(training_seed=0, seed=s, mean_abs_error=v) for s, v in enumerate([1.0, 2.0])]
    interval = nested_interval(rows, "mean_abs_error")
    assert interval.n == 2 and interval.mean == pytest.approx(1.5)
    assert interval_unit(rows) == "noise seeds"
