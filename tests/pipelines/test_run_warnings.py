"""Warnings of a run, against hand-made check numbers and scipy's own LQR closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from flatgp_torch.config import load_config
from flatgp_torch.control.clf import lqr_clf
from flatgp_torch.pipelines.components import build_components
from flatgp_torch.pipelines.run_warnings import (
    COVERAGE_SHORTFALL,
    closed_loop_bandwidth,
    evaluation_warnings,
    posterior_check_warnings,
)
from tests.helpers.cli_runs import QUICK


def test_gp_worse_than_nominal_and_low_coverage_are_reported() -> None:
    calibrated = math.erf(2.0 / math.sqrt(2.0))  # 95.4 % at beta^(1/2) = 2
    checks = {
        "held_out": {"rmse": 2.06, "nominal_rmse": 0.17, "coverage": calibrated - 0.5},
        "evaluation_reference": {
            "rmse": 0.1,
            "nominal_rmse": 0.17,
            "coverage": calibrated - COVERAGE_SHORTFALL / 2,
        },
    }
    found = posterior_check_warnings(checks, beta_half=2.0)
    assert len(found) == 2
    assert "nominal model on held_out" in found[0] and "2.06" in found[0] and "0.17" in found[0]
    assert "coverage on held_out" in found[1] and "95.4%" in found[1]


@pytest.mark.parametrize("weights", [([20.0, 15.0, 5.0], 0.1), ([1.0, 1.0], 1.0), ([3.0], 0.5)])
def test_bandwidth_is_the_slowest_pole_of_scipys_lqr(weights: tuple[list[float], float]) -> None:
    q, r = weights
    n = len(q)
    a, b = np.eye(n, k=1), np.eye(n)[:, [-1]]
    p = scipy.linalg.solve_continuous_are(a, b, np.diag(q), np.array([[r]]))
    poles = np.linalg.eigvals(a - b @ (b.T @ p / r))
    assert closed_loop_bandwidth(lqr_clf(n, q, r)) == pytest.approx(np.min(np.abs(poles)))


def test_only_omegas_beyond_the_bandwidth_are_warned_about() -> None:
    config = load_config(
        QUICK, ["evaluation.scenarios=[{kind: t_sin, amplitude: 0.2, omegas: [0.3, 1.5, 20.0]}]"]
    )
    components = build_components(config)
    bandwidth = closed_loop_bandwidth(components.clf)
    found = evaluation_warnings(config, components, {"warnings": ["from training", 3]})
    assert found[0] == "from training"
    beyond = [w for w in found[1:] if "bandwidth" in w]
    assert len(beyond) == sum(omega > bandwidth for omega in (0.3, 1.5, 20.0))
