"""Tests of flatgp_torch.report.statistics against scipy's Student-t interval and pooled samples.

Expected numbers are computed here from the synthetic rows with scipy / numpy directly
(``scipy.stats.t.interval``, concatenated samples), never from the module's own output.
"""

from __future__ import annotations

import numpy as np
import pytest

from flatgp_torch.report import statistics as result_statistics
from flatgp_torch.report.results import STEP_TIME_KEYS
from tests.helpers.result_rows import (
    OMEGAS,
    SEEDS,
    expected_interval,
    make_row,
    seed_error,
    seed_saturation,
    synthetic_rows,
)


def test_error_tables_match_student_t_intervals() -> None:
    tables = result_statistics.error_tables(synthetic_rows())
    assert [(t.state_feedback, t.bounds) for t in tables] == [
        ("true", None),
        ("true", (-15.0, 15.0)),
    ]
    unbounded, bounded = tables
    assert unbounded.controllers == (
        "nominal_lqr",
        "closed_form",
        "robust_lqr",
        "socp",
        "socp_clarabel",
    )
    assert bounded.controllers == ("nominal_lqr", "constrained_qp", "robust_lqr", "socp")
    for table in tables:
        assert table.scenarios == tuple((0.2, w) for w in OMEGAS)
        for controller in table.controllers:
            for omega in OMEGAS:
                values = [seed_error(table.bounds is not None, controller, omega, s) for s in SEEDS]
                mean, half_width = expected_interval(values)
                cell = table.cells[(0.2, omega), controller]
                assert cell.n == 3
                assert cell.mean == pytest.approx(mean, rel=1e-12)
                assert cell.half_width == pytest.approx(half_width, rel=1e-12)


def test_single_seed_has_no_interval() -> None:
    (table, _) = result_statistics.error_tables(synthetic_rows(seeds=(4,)))
    cell = table.cells[(0.2, 0.9), "socp"]
    assert cell == result_statistics.SeedInterval(seed_error(False, "socp", 0.9, 4), None, 1)


def test_time_summary_pools_every_step() -> None:
    rng = np.random.default_rng(3)
    samples = [rng.lognormal(np.log(50e-6), 0.3 + 0.1 * k, size=400) for k in range(6)]
    rows = [
        make_row(
            seed=k // 2,
            omega=OMEGAS[k % 2],
            step_time_mean_s=float(s.mean()),
            step_time_std_s=float(s.std()),
            step_time_median_s=float(np.median(s)),
            step_time_p99_s=float(np.quantile(s, 0.99)),
        )
        for k, s in enumerate(samples)
    ]
    (summary,) = result_statistics.time_summaries(rows, "true")
    everything = np.concatenate(samples)
    assert summary.mean_s == pytest.approx(everything.mean(), rel=1e-12)
    assert summary.std_s == pytest.approx(everything.std(), rel=1e-9)
    per_seed = [np.concatenate(samples[2 * s : 2 * s + 2]).mean() for s in range(3)]
    mean, half_width = expected_interval(per_seed)
    assert summary.seed_mean.mean == pytest.approx(mean, rel=1e-12)
    assert summary.seed_mean.half_width == pytest.approx(half_width, rel=1e-12)
    assert summary.p99_s == max(np.quantile(s, 0.99) for s in samples)
    assert summary.runs == 6


UNTIMED = dict.fromkeys(STEP_TIME_KEYS)


def test_time_summaries_use_the_timed_runs_only() -> None:
    timed = [
        make_row(seed=0, omega=w, step_time_mean_s=1e-4 * (1 + k)) for k, w in enumerate(OMEGAS)
    ]
    untimed = [make_row(seed=s, omega=w, **UNTIMED) for s in (1, 2) for w in OMEGAS]
    (summary,) = result_statistics.time_summaries(timed + untimed, "true")
    (alone,) = result_statistics.time_summaries(timed, "true")
    assert summary == alone and summary.runs == len(OMEGAS)
    assert result_statistics.time_summaries(untimed, "true") == []
    errors = {e.controller: e for e in result_statistics.controller_errors(timed + untimed)}
    every = timed + [make_row(seed=s, omega=w) for s in (1, 2) for w in OMEGAS]
    (all_timed,) = result_statistics.controller_errors(every)
    assert errors["socp"].error == all_timed.error  # the tracking error still uses every run
    assert errors["socp"].median_step_s == pytest.approx(
        float(np.median([r["step_time_median_s"] for r in timed]))
    )
    (nothing,) = result_statistics.controller_errors(untimed[:1])
    assert nothing.median_step_s is None


def test_guarantee_summaries() -> None:
    summaries = result_statistics.guarantee_summaries(synthetic_rows(), "true")
    (socp,) = [s for s in summaries if s.controller == "socp" and s.constrained]
    assert socp.clf_rate_mean == pytest.approx(np.mean([1.0 - 0.01 * s for s in SEEDS]))
    assert socp.clf_rate_min == pytest.approx(0.98)
    assert socp.fallbacks == 2 * sum(SEEDS)  # two omegas per seed
    expected = np.mean([seed_saturation(True, "socp", w, s) for w in OMEGAS for s in SEEDS])
    assert socp.saturation_mean == pytest.approx(expected, rel=1e-12)


def test_error_tables_hold_mean_saturation_per_cell() -> None:
    unbounded, bounded = result_statistics.error_tables(synthetic_rows())
    assert not unbounded.bounds_ever_active
    assert set(unbounded.saturation.values()) == {0.0}
    assert bounded.bounds_ever_active
    for controller in bounded.controllers:
        for omega in OMEGAS:
            expected = np.mean([seed_saturation(True, controller, omega, s) for s in SEEDS])
            assert bounded.saturation[(0.2, omega), controller] == pytest.approx(expected)
    idle = [dict(row, saturation_rate=0.0) for row in synthetic_rows()]
    assert not any(table.bounds_ever_active for table in result_statistics.error_tables(idle))


def test_seed_interval_rejects_an_empty_sample() -> None:
    with pytest.raises(ValueError, match=r"values: expected a non-empty 1-D sample"):
        result_statistics.seed_interval([])


def test_seed_interval_of_equal_values_is_exactly_the_value_with_zero_width() -> None:
    value = 0.02707306101245459  # five copies have a floating-point std of 3.9e-18, not 0
    assert np.std(np.full(5, value), ddof=1) > 0.0
    interval = result_statistics.seed_interval([value] * 5)
    assert (interval.mean, interval.half_width, interval.n) == (value, 0.0, 5)
    assert result_statistics.seed_interval([value, value, 0.03]).half_width > 0.0
