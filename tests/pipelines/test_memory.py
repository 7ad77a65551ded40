"""The evaluation's memory estimate against the bytes of real rollouts."""

from __future__ import annotations

import numpy as np
import pytest

from flatgp_torch.config import load_config
from flatgp_torch.pipelines.components import build_components, reference_from_config
from flatgp_torch.pipelines.evaluate import ControllerBank
from flatgp_torch.pipelines.memory import available_memory_bytes, diagnostics_bytes, estimate_memory
from flatgp_torch.simulation import simulate_batch
from tests.helpers.cli_runs import QUICK


def test_array_bytes_per_step_match_the_rollouts_of_simulate_batch() -> None:
    components = build_components(load_config(QUICK, ["evaluation.duration=0.5"]))
    evaluation = components.config.evaluation
    batch = 3
    spec = {"kind": "t_sin", "amplitude": 0.2, "omega": 0.5}
    rollouts = simulate_batch(
        components.plant,
        ControllerBank([components.controller(0, None, None) for _ in range(batch)]),
        [reference_from_config(spec, "test") for _ in range(batch)],
        duration=evaluation.duration,
        control_dt=evaluation.control_dt,
        sim_dt=evaluation.sim_dt,
        sensor=components.sensor(),
        estimators=[components.ekf(evaluation.control_dt) for _ in range(batch)],
        seeds=list(range(batch)),
    )
    steps = rollouts[0].t.shape[0]
    array_bytes = sum(
        value.nbytes
        for value in vars(rollouts[0]).values()
        if isinstance(value, np.ndarray) and value.dtype != object
    )
    estimate = estimate_memory(
        rollouts=batch,
        steps=steps,
        batch=batch,
        state_dim=components.plant.state_dim,
        flat_order=components.flat_order,
        sensor_dim=components.sensor().dim,
        step_diagnostics_bytes=0,
    )
    assert estimate.bytes_per_batch_step == array_bytes / steps
    assert estimate.total_bytes == batch * steps * (array_bytes / steps + 4 * 8)
    assert estimate.batch == batch and "GiB" in estimate.describe()


def test_diagnostics_bytes_count_the_dict_and_its_values() -> None:
    assert (
        diagnostics_bytes({}) < diagnostics_bytes({"a": 1.5}) < diagnostics_bytes({"a": "x" * 1000})
    )


def test_available_memory_is_positive_here() -> None:
    available = available_memory_bytes()
    assert available is None or available > 0


def test_a_bank_of_controllers_with_different_clfs_has_no_single_clf() -> None:
    shared = build_components(load_config(QUICK))
    other = build_components(load_config(QUICK, ["lqr.R=1.0"]))
    same = ControllerBank([shared.controller(0, None, None) for _ in range(2)])
    assert same.clf is shared.clf
    mixed = ControllerBank([shared.controller(0, None, None), other.controller(0, None, None)])
    assert mixed.clfs == [shared.clf, other.clf]
    with pytest.raises(ValueError, match="different CLFs"):
        _ = mixed.clf
