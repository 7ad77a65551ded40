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
    found = evaluation_warnings(config, components, {0: {"warnings": ["from training", 3]}})
    assert found[0] == "from training"
    beyond = [w for w in found[1:] if "bandwidth" in w]
    assert len(beyond) == sum(omega > bandwidth for omega in (0.3, 1.5, 20.0))


def _quadrotor(drag: float):
    from flatgp_torch.systems import make_system

    return make_system("quadrotor_1d", {"drag": drag})


def test_a_reference_outside_the_plants_feasible_set_is_reported() -> None:
    """Drag 3 with the paper's training reference t sin t (A = 1): the pitch that tracks it
    needs sin(theta) = (y'' + gamma y') / T beyond 1, computed here by hand."""
    from flatgp_torch.pipelines.run_warnings import reference_feasibility_warnings
    from flatgp_torch.references import make_reference

    reference = make_reference({"kind": "t_sin", "amplitude": 1.0, "omega": 1.0})
    t = np.arange(501) * 0.01
    y = reference.derivatives(t, 2)
    sin_theta = (y[:, 2] + 3.0 * y[:, 1]) / 10.0
    assert np.max(np.abs(sin_theta)) > 1.0  # the hand computation: infeasible
    plant = _quadrotor(3.0)
    found = reference_feasibility_warnings(
        "training.reference", reference, plant, duration=5.0, dt=0.01
    )
    assert len(found) == 1 and "cannot follow" in found[0]
    # the model's pitch is limited to PITCH_LIMIT (< pi/2): its feasible set ends there
    share = f"{np.mean(np.abs(sin_theta) > np.sin(plant.PITCH_LIMIT)):.1%}"
    assert share in found[0]
    # the paper's plant (drag 0.3) follows it
    assert not reference_feasibility_warnings(
        "training.reference", reference, _quadrotor(0.3), duration=5.0, dt=0.01
    )


def test_a_reference_that_needs_more_than_the_input_bound_is_reported() -> None:
    """u_ref of the 1-D quadrotor: theta + tau theta' with theta = arcsin((y'' + gamma y') / T)."""
    from flatgp_torch.pipelines.run_warnings import reference_feasibility_warnings
    from flatgp_torch.references import make_reference

    bound = np.deg2rad(15.0)
    reference = make_reference({"kind": "t_sin", "amplitude": 0.2, "omega": 0.9})
    t = np.arange(1001) * 0.01
    y = reference.derivatives(t, 3)
    s = (y[:, 2] + 3.0 * y[:, 1]) / 10.0
    theta = np.arcsin(s)
    theta_dot = (y[:, 3] + 3.0 * y[:, 2]) / 10.0 / np.sqrt(1.0 - s**2)
    u_ref = theta + 0.2 * theta_dot
    outside = np.mean(np.abs(u_ref) > bound)
    assert outside > 0.05
    found = reference_feasibility_warnings(
        "evaluation", reference, _quadrotor(3.0), duration=10.0, dt=0.01,
        input_bounds=(None, (-bound, bound)),
    )  # fmt: skip
    assert len(found) == 1 and f"{outside:.1%}" in found[0]
    assert f"{np.max(np.abs(u_ref)):.4g}" in found[0]


def test_an_input_gain_of_the_wrong_sign_is_reported() -> None:
    base = {"rmse": 0.1, "nominal_rmse": 0.17, "coverage": 1.0}
    checks = {
        "held_out": {**base, "input_gain_sign_agreement": 0.75},
        "evaluation_reference": {**base, "input_gain_sign_agreement": 1.0},
        "multi_output": {**base, "input_gain_sign_agreement": None},
    }
    found = posterior_check_warnings(checks, beta_half=2.0)
    assert found == [
        "the GP's input gain d mu/du has the opposite sign of the nominal model's on 25.0% of"
        " held_out: a controller that inverts it pushes the wrong way"
    ]


def test_every_training_seeds_warnings_are_reported_with_its_seed() -> None:
    config = load_config(QUICK)
    components = build_components(config)
    summaries = {0: {"warnings": ["a"]}, 3: {"warnings": ["b", "c"]}, 4: {}}
    found = evaluation_warnings(config, components, summaries)
    assert found[:3] == ["training seed 0: a", "training seed 3: b", "training seed 3: c"]
    (only,) = evaluation_warnings(config, components, {None: {"warnings": ["a"]}})[:1]
    assert only == "a"  # a run of one seed names none
