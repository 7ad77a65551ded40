"""Multi-output row metrics against their definitions, computed by plain Python loops."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from flatgp_torch.pipelines.row_metrics import multi_output_fields, violation_rates
from flatgp_torch.report.results import make_row


def _rollout(seed: int = 0, steps: int = 40) -> SimpleNamespace:
    rng = np.random.default_rng(seed)
    return SimpleNamespace(
        t=np.arange(steps) * 0.01,
        z_true=rng.normal(size=(steps, 6)),
        z_ref=rng.normal(size=(steps, 6)),
        u=np.clip(rng.normal(size=(steps, 2)), -0.5, 0.5),
        diagnostics={"chance_slacks": np.column_stack([np.maximum(rng.normal(size=steps), 0.0),
                                                       np.zeros(steps)])},
    )  # fmt: skip


def test_multi_output_fields_are_the_definitions() -> None:
    rollout = _rollout()
    bounds = [None, (-0.5, 0.5)]
    constraints = [((1.0, 0, 0, 0, 0, 0), 0.3), ((0, 0, 0, -1.0, 0, 0), 0.0)]
    fields = multi_output_fields(rollout, (0, 3), bounds, constraints)
    steps = rollout.t.size
    distances = [
        math.hypot(
            rollout.z_true[k, 0] - rollout.z_ref[k, 0], rollout.z_true[k, 3] - rollout.z_ref[k, 3]
        )
        for k in range(steps)
    ]
    assert math.isclose(fields["mean_abs_error"], sum(distances) / steps, rel_tol=1e-12)
    assert math.isclose(fields["max_abs_error"], max(distances), rel_tol=1e-12)
    rms = math.sqrt(sum(d * d for d in distances) / steps)
    assert math.isclose(fields["rms_error"], rms, rel_tol=1e-12)
    for i, column in enumerate((0, 3)):
        errors = [abs(rollout.z_true[k, column] - rollout.z_ref[k, column]) for k in range(steps)]
        assert math.isclose(fields["output_mean_abs_errors"][i], sum(errors) / steps, rel_tol=1e-12)
        assert math.isclose(fields["output_max_abs_errors"][i], max(errors), rel_tol=1e-12)
    for j in range(2):
        channel = [rollout.u[k, j] for k in range(steps)]
        low, high = bounds[j] if bounds[j] is not None else (-math.inf, math.inf)
        on_bound = sum(1 for value in channel if value <= low or value >= high) / steps
        assert math.isclose(fields["input_saturation_rates"][j], on_bound, abs_tol=1e-15)
        variation = sum(abs(channel[k + 1] - channel[k]) for k in range(steps - 1))
        assert math.isclose(fields["input_total_variation"][j], variation, rel_tol=1e-12)
        assert fields["input_max_abs"][j] == max(abs(value) for value in channel)
    assert fields["input_saturation_rates"][0] == 0.0 < fields["input_saturation_rates"][1]
    assert math.isclose(fields["total_variation_u"], sum(fields["input_total_variation"]))
    for j, (a, b) in enumerate(constraints):
        violated = sum(
            1
            for k in range(1, steps)
            if sum(x * y for x, y in zip(a, rollout.z_true[k], strict=True)) > b
        )
        assert fields["constraint_violation_rates"][j] == violated / (steps - 1)
    slacks = rollout.diagnostics["chance_slacks"]
    expected = [sum(1 for k in range(steps) if slacks[k, j] > 0) / steps for j in range(2)]
    assert fields["constraint_slack_active_rates"] == expected
    # the fields form a valid row
    make_row({**_base_row(), **fields, "reference": "circle", "input_bounds": [None, [-0.5, 0.5]],
              "constrained": True})  # fmt: skip


def test_no_constraints_give_no_violation_rates() -> None:
    rollout = _rollout(1)
    rollout.diagnostics = {"chance_slacks": np.full(rollout.t.size, None, dtype=object)}
    fields = multi_output_fields(rollout, (0, 3), None, [])
    assert fields["constraint_violation_rates"] is None
    assert fields["constraint_slack_active_rates"] is None
    assert fields["saturation_rate"] == 0.0
    assert violation_rates(np.zeros((3, 2)), [((1.0, 0.0), -1.0)]) == [1.0]


def _base_row() -> dict:
    return {
        "controller": "socp",
        "constrained": False,
        "u_min": None,
        "u_max": None,
        "omega": 0.5,
        "amplitude": 0.5,
        "seed": 0,
        "state_feedback": "true",
        "step_time_median_s": 1e-4,
        "step_time_mean_s": 1e-4,
        "step_time_std_s": 1e-5,
        "step_time_p99_s": 2e-4,
        "fallbacks": 0,
        "clf_condition_rate": 1.0,
    }


def test_an_optimum_a_solver_returns_next_to_a_bound_counts_as_on_it() -> None:
    rollout = _rollout(2, steps=4)
    rollout.u = np.array([[0.0, 0.05 - 1e-13], [0.0, -0.05 + 1e-10], [0.0, 0.0499], [0.0, 0.0]])
    fields = multi_output_fields(rollout, (0, 3), [None, (-0.05, 0.05)], [])
    assert fields["input_saturation_rates"] == [0.0, 0.5]
