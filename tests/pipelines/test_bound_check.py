"""The bound check of a robust controller's rollout: coverage of its flat-input bound on the
true plant and the share of steps at the cap, counted by hand on constructed rollouts."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from flatgp_torch.control.robust_settings import RobustSettings
from flatgp_torch.control.settings import FilterSettings
from flatgp_torch.pipelines.rollout_tasks import bound_check
from flatgp_torch.report.evidence import bound_coverage_section


def _rollout(bound, attained, error):
    """A rollout whose true flat input misses v_des + v_rob by ``error`` at each step."""
    v_des = np.linspace(-1.0, 1.0, len(bound))
    v_rob = -0.5 * np.asarray(bound)
    return SimpleNamespace(
        v_true=v_des + v_rob + np.asarray(error),
        diagnostics={
            "bound": np.asarray(bound, dtype=float),
            "bound_attained": np.asarray(attained, dtype=float),
            "v_des": v_des,
            "v_rob": v_rob,
        },
    )


def test_coverage_and_cap_share_are_those_counted_by_hand() -> None:
    # steps: covered, covered (at the cap), missed, NaN bound (a failed step), covered, missed
    bound = [1.0, 100.0, 0.5, math.nan, 2.0, 0.1]
    attained = [1, 0, 1, math.nan, 1, 1]
    error = [0.9, -50.0, 0.6, 0.0, -2.0, 0.2]
    check = bound_check(
        _rollout(bound, attained, error), SimpleNamespace(settings=RobustSettings(delta=0.1))
    )
    assert check.coverage == pytest.approx(3 / 5)
    assert check.at_cap == pytest.approx(1 / 5)
    assert check.probability == pytest.approx(math.sqrt(0.9))


def test_controllers_without_a_robust_bound_get_no_check() -> None:
    rollout = _rollout([1.0, 1.0], [1, 1], [0.0, 0.0])
    assert bound_check(rollout, SimpleNamespace()) is None
    assert bound_check(rollout, SimpleNamespace(settings=FilterSettings())) is None
    no_bound = SimpleNamespace(v_true=np.zeros(2), diagnostics={"v_des": np.zeros(2)})
    assert bound_check(no_bound, SimpleNamespace(settings=RobustSettings())) is None
    failed = _rollout([math.nan, math.nan], [math.nan, math.nan], [0.0, 0.0])
    assert bound_check(failed, SimpleNamespace(settings=RobustSettings())) is None


def test_the_report_shows_the_cap_share_next_to_the_coverage() -> None:
    record = {"controller": "robust_lqr", "state_feedback": "ekf", "rollouts": 3,
              "coverage": 1.0, "worst_rollout": 1.0, "at_cap": 0.968, "probability": 0.9747}  # fmt: skip
    lines = bound_coverage_section([record])
    header = next(line for line in lines if line.startswith("| controller"))
    assert "c at the cap c0" in header and "target probability" in header
    row = next(line for line in lines if line.startswith("| robust LQR"))
    assert row.split(" | ")[-2:] == ["96.8%", "97.5% |"]
    older = {key: value for key, value in record.items() if key != "at_cap"}  # an older run's
    assert "| — |" in bound_coverage_section([older])[-2]
