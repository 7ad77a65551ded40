"""The paper's stated values (Greeff, Hall, Schoellig, CDC 2021, section V) against the configs.

configs/quadrotor_1d.yaml must hold every stated value; configs/quadrotor_1d_drag3.yaml may
deviate only where documented (:data:`DRAG3_DEVIATIONS`), and its training reference must be
feasible for its plant.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from flatgp_torch.config import ExperimentConfig, load_config
from flatgp_torch.config_plant import reference_arguments
from flatgp_torch.references import make_reference
from flatgp_torch.schema import to_data

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

#: Dotted key -> the paper's value.
PAPER = {
    "system.true_params.tau": 0.2,
    "system.true_params.thrust": 10.0,
    "system.true_params.drag": 0.3,
    "system.nominal_params.tau": 0.15,
    "system.nominal_params.thrust": 7.0,
    "system.nominal_params.drag": 0.0,
    "lqr.Q": [20.0, 15.0, 5.0],
    "lqr.R": 0.1,
    "training.reference.kind": "t_sin",
    "training.reference.amplitude": 1.0,
    "training.reference.omega": 1.0,
    "evaluation.scenarios.0.kind": "t_sin",
    "evaluation.scenarios.0.amplitude": 0.2,
    "evaluation.scenarios.0.omegas": [0.3, 0.5, 0.7, 0.9],
    "evaluation.input_bounds": [None, [-math.radians(15.0), math.radians(15.0)]],
}
#: The paper's 5 s of training data (the rest of training.duration is the held-out block).
PAPER_TRAINING_SECONDS = 5.0
PAPER_FILTER = {"rho": 625.0, "beta_half": 2.0}
#: The documented deviations of the drag-3 config: the authors' plant, a feasible reference and a
#: prior on the beta block's prior std (the input-gain residual's).
DRAG3_DEVIATIONS = {
    "system.true_params.drag": 3.0,
    "training.reference.amplitude": 0.5,
    "training.reference.omega": 0.8,
    # training seed 4's wrong-sign gain (experiments.md)
    "gp.beta_kernel.outputscale_prior": {"scale": 20.0, "kind": "half_cauchy"},
}


def _get(data: object, key: str) -> object:
    for part in key.split("."):
        data = data[int(part)] if isinstance(data, list) else data[part]
    return data


def _paper_checks(config: ExperimentConfig, deviations: dict[str, object]) -> None:
    data = to_data(config)
    for key, value in PAPER.items():
        expected = deviations.get(key, value)
        assert _get(data, key) == expected, key
    training = config.training
    assert training.duration * (1.0 - training.held_out_fraction) == pytest.approx(
        PAPER_TRAINING_SECONDS
    )
    socp = [c for c in config.controllers if c.name == "socp"]
    assert socp and all(
        c.params[k] == pytest.approx(v) for c in socp for k, v in PAPER_FILTER.items()
    )


def test_default_config_holds_the_papers_values() -> None:
    _paper_checks(load_config(CONFIGS / "quadrotor_1d.yaml"), {})


def test_drag3_config_deviates_only_where_documented() -> None:
    config = load_config(CONFIGS / "quadrotor_1d_drag3.yaml")
    _paper_checks(config, DRAG3_DEVIATIONS)
    default = to_data(load_config(CONFIGS / "quadrotor_1d.yaml"))
    data = to_data(config)
    data["output"], default["output"] = {}, {}
    for key, value in DRAG3_DEVIATIONS.items():
        assert _get(default, key) != value, key  # a deviation from the paper, not a copy
        parent, _, leaf = key.rpartition(".")
        _get(data, parent)[leaf] = _get(default, key)
    assert data == default


def _max_sin_pitch(config: ExperimentConfig, spec: dict, duration: float) -> float:
    r"""max |sin theta| along a reference: T sin(theta) = y'' + gamma y' on the true plant."""
    params = config.system.true_params
    t = np.arange(0.0, duration + 1e-9, 1e-3)
    derivatives = make_reference(reference_arguments(spec)).derivatives(t, 2)
    return float(
        np.max(np.abs(derivatives[:, 2] + params["drag"] * derivatives[:, 1]) / params["thrust"])
    )


def test_drag3_training_reference_is_feasible_and_the_papers_is_not() -> None:
    config = load_config(CONFIGS / "quadrotor_1d_drag3.yaml")
    training = to_data(config.training.reference)
    assert _max_sin_pitch(config, training, config.training.duration) < 1.0
    papers = {"kind": "t_sin", "amplitude": 1.0, "omega": 1.0}
    assert _max_sin_pitch(config, papers, PAPER_TRAINING_SECONDS) > 1.0


def test_drag3_evaluation_needs_more_pitch_than_the_bound_at_high_omega() -> None:
    config = load_config(CONFIGS / "quadrotor_1d_drag3.yaml")
    bound = math.sin(config.evaluation.input_bounds[1][1])
    scenario = config.evaluation.scenarios[0]
    for omega in (0.7, 0.9):
        spec = {"kind": scenario.kind, "amplitude": scenario.amplitude, "omega": omega}
        assert _max_sin_pitch(config, spec, config.evaluation.duration) > bound
