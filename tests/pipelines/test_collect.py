"""Training-data collection on the paper's quadrotor run, against the plant's own psi(z, u).

The experiment takes its settings from built components (a config), as the train pipeline does.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flatgp_torch.config import load_config
from flatgp_torch.data import SCHEMA_VERSION, TrainingData
from flatgp_torch.estimation import FlatEstimate
from flatgp_torch.pipelines.collect import collect_training_data, estimation_rmse, with_targets
from flatgp_torch.pipelines.components import Components, build_components
from flatgp_torch.references import make_reference
from tests.helpers.cli_runs import QUICK

#: The paper's quadrotor training run (section V): 5 s of t sin t, position sensor, LQR weights.
PAPER = [
    "system={name: quadrotor_1d}",
    "sensor={kind: flat_state, indices: [0], noise_std: [0.001]}",
    "lqr={Q: [20.0, 15.0, 5.0], R: 0.1}",
    "training.reference={kind: t_sin, amplitude: 1.0, omega: 1.0}",
    "training.duration=5.0",
    "training.control_dt=0.01",
    "training.sim_dt=0.001",
    "training.seed=3",
    "ekf.process_noise=10.0",
]


def experiment(*overrides: str) -> Components:
    """The components of quick.yaml with the paper's training run and ``overrides``."""
    return build_components(load_config(QUICK, [*PAPER, *overrides]))


@pytest.fixture(scope="module")
def paper_run() -> TrainingData:
    spec = {"kind": "t_sin", "amplitude": 1.0, "omega": 1.0}
    return collect_training_data(experiment(), metadata={"reference": spec})


def test_smoothing_lowers_the_error_of_every_estimate(paper_run: TrainingData) -> None:
    for key in ("z1", "z2", "v"):
        assert paper_run.rmse[f"smoothed_{key}"] < 0.6 * paper_run.rmse[f"filtered_{key}"], key
    assert paper_run.rmse["smoothed_z0"] < 1e-3  # below the sensor's noise std


def test_targets_are_close_to_the_true_flat_input(paper_run: TrainingData) -> None:
    plant = experiment().plant
    psi_true = plant.flat_input(paper_run.z_true, paper_run.u)  # independent of the pipeline
    np.testing.assert_allclose(paper_run.v_true, psi_true, rtol=1e-12, atol=1e-12)
    error = paper_run.v - psi_true
    spread = np.std(psi_true)
    after_start = paper_run.t > 0.5
    assert np.sqrt(np.mean(error[after_start] ** 2)) < 0.1 * spread
    assert np.sqrt(np.mean(error**2)) < 0.2 * spread
    # and the GP inputs are accurate: position to the noise level, derivatives to a few %.
    z_error = np.sqrt(np.mean((paper_run.z - paper_run.z_true) ** 2, axis=0))
    assert np.all(z_error < [1e-3, 0.01, 0.05]), z_error


def test_each_target_is_paired_with_the_input_that_produced_it() -> None:
    """A near noise-free sensor of all of s = [z, v]: the filtered target is psi(z_k, u_{k-1})
    of the true plant to 1e-4, while a one-step shift of the inputs, either way, is off by
    more than 0.05 (the input changes by that much between control steps)."""
    components = experiment(
        "sensor={kind: flat_state, indices: [0, 1, 2, 3], noise_std: [1.0e-6, 1.0e-6, 1.0e-6, 1.0e-6]}",
        "training.duration=2.0",
        "ekf.smooth=false",
    )
    plant = components.plant
    data = collect_training_data(components)

    def rmse(error: np.ndarray) -> float:
        return float(np.sqrt(np.mean(error**2)))

    assert rmse(data.v - plant.flat_input(data.z_true, data.u)) < 1e-4
    assert rmse(data.v[:-1] - plant.flat_input(data.z_true[:-1], data.u[1:])) > 0.05
    assert rmse(data.v[1:] - plant.flat_input(data.z_true[1:], data.u[:-1])) > 0.05
    np.testing.assert_allclose(data.z, data.z_true, atol=1e-4)


def test_states_are_those_of_the_true_plant_trajectory(paper_run: TrainingData) -> None:
    """z_true follows the paper's reference (up to the nominal model's tracking error, which the
    GP is meant to remove), from t = dt to t = 5 s - dt."""
    reference = make_reference({"kind": "t_sin", "amplitude": 1.0, "omega": 1.0})
    z_ref, _ = reference.flat(paper_run.t, 3)
    assert np.max(np.abs(paper_run.z_true[:, 0] - z_ref[:, 0])) < 0.5
    np.testing.assert_allclose(paper_run.t[[0, -1]], [0.01, 4.99])
    assert paper_run.num_points == 499
    assert paper_run.train_x.shape == (499, 4) and paper_run.train_y.shape == (499,)
    np.testing.assert_array_equal(paper_run.train_x[:, 3], paper_run.u)


def test_subsampling_is_even_and_keeps_the_ends() -> None:
    data = collect_training_data(
        experiment("training.duration=1.0", "training.num_points=2"), num_points=20
    )
    assert data.num_points == 20
    np.testing.assert_allclose(data.t[[0, -1]], [0.01, 0.99])
    gaps = np.diff(data.t)
    assert gaps.max() - gaps.min() <= 0.01 + 1e-12


def test_same_seed_reproduces_other_seed_differs() -> None:
    first, again, other = (
        collect_training_data(
            experiment("training.duration=1.0", "training.num_points=2", f"training.seed={seed}")
        )
        for seed in (3, 3, 4)
    )
    np.testing.assert_array_equal(again.v, first.v)
    assert not np.allclose(other.v, first.v)
    assert again.provenance == first.provenance != other.provenance


def test_estimator_in_the_loop_and_nominal_input_still_give_usable_targets() -> None:
    data = collect_training_data(experiment("ekf.nominal_input=true"), estimator_in_loop=True)
    after_start = data.t > 0.5
    error = data.target_error()[after_start]
    # The config's EKF starts from P0 = I (the old hand-picked P0 gave < 0.2): 0.21 measured.
    assert np.sqrt(np.mean(error**2)) < 0.25 * np.std(data.v_true)
    assert data.provenance["estimator_in_loop"] and data.provenance["nominal_input"]


def test_pendulum_with_a_nonlinear_tip_sensor() -> None:
    components = experiment(
        "system={name: pendulum}",
        "sensor={kind: pendulum_tip, noise_std: [0.001]}",
        "lqr={Q: [10.0, 5.0], R: 0.1}",
        "training.reference={kind: sin, amplitude: 0.8, omega: 1.5}",
        "training.duration=3.0",
        "ekf.process_noise=1.0",
    )
    plant = components.plant
    data = collect_training_data(components)
    assert data.rmse["smoothed_v"] < data.rmse["filtered_v"]
    psi_true = plant.flat_input(data.z_true, data.u)
    after_start = data.t > 0.5
    error = (data.v - psi_true)[after_start]
    assert np.sqrt(np.mean(error**2)) < 0.1 * np.std(psi_true)


def test_save_load_round_trip_without_pickle(tmp_path: Path, paper_run: TrainingData) -> None:
    path = paper_run.save(tmp_path / "train.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["train.npz"]  # no temp file left
    loaded = TrainingData.load(path)
    for name in ("t", "z", "u", "v", "z_true", "v_true"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(paper_run, name))
        assert getattr(loaded, name).dtype == np.float64
    assert loaded.rmse == paper_run.rmse
    assert loaded.provenance == json.loads(json.dumps(paper_run.provenance))
    with np.load(path, allow_pickle=False) as archive:
        header = json.loads(str(archive["header"]))
    assert header["schema_version"] == SCHEMA_VERSION
    assert header["provenance"]["plant"]["system"] == "quadrotor_1d"
    assert loaded.provenance["metadata"]["reference"]["kind"] == "t_sin"


def test_load_rejects_foreign_or_newer_files(tmp_path: Path, paper_run: TrainingData) -> None:
    np.savez(tmp_path / "foreign.npz", t=paper_run.t)
    with pytest.raises(ValueError, match="not a training-data file"):
        TrainingData.load(tmp_path / "foreign.npz")
    arrays = {k: getattr(paper_run, k) for k in ("t", "z", "u", "v", "z_true", "v_true")}
    header = json.dumps({"schema_version": SCHEMA_VERSION + 1, "rmse": {}, "provenance": {}})
    np.savez(tmp_path / "newer.npz", header=np.array(header), **arrays)
    with pytest.raises(ValueError, match="schema_version"):
        TrainingData.load(tmp_path / "newer.npz")


def test_estimation_rmse_by_hand() -> None:
    s = np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 5.0]])
    estimate = FlatEstimate(s=s, P=np.broadcast_to(np.eye(3), (2, 3, 3)))
    result = estimation_rmse(estimate, z_true=[[1.0, 1.0], [1.0, 4.0]], v_true=[3.0, 3.0])
    assert result == pytest.approx({"z0": 0.0, "z1": np.sqrt(2.5), "v": np.sqrt(2.0)})
    with pytest.raises(ValueError, match="truth has shape"):
        estimation_rmse(estimate, z_true=np.zeros((2, 1)), v_true=np.zeros(2))


def test_invalid_arguments_raise() -> None:
    short = experiment("training.duration=0.1", "training.num_points=2")  # 9 candidate samples
    with pytest.raises(ValueError, match="num_points"):
        collect_training_data(short, num_points=10)
    with pytest.raises(TypeError, match="num_points"):
        collect_training_data(short, num_points=2.5)
    with pytest.raises(ValueError, match="v must have shape"):
        TrainingData(
            t=np.zeros(3),
            z=np.zeros((3, 2)),
            u=np.zeros(3),
            v=np.zeros(2),
            z_true=np.zeros((3, 2)),
            v_true=np.zeros(3),
        )
    with pytest.raises(ValueError, match="z and z_true"):
        TrainingData(
            t=np.zeros(3),
            z=np.zeros((3, 2)),
            u=np.zeros(3),
            v=np.zeros(3),
            z_true=np.zeros((3, 1)),
            v_true=np.zeros(3),
        )


def test_exact_targets_are_the_simulators_flat_state_and_flat_input(
    paper_run: TrainingData,
) -> None:
    exact = with_targets(paper_run, "exact")
    np.testing.assert_array_equal(exact.z, paper_run.z_true)
    np.testing.assert_array_equal(exact.v, paper_run.v_true)
    np.testing.assert_array_equal(exact.u, paper_run.u)
    assert exact.provenance["targets"] == "exact"
    config = load_config(QUICK)
    plant = build_components(config).plant
    # psi(z(t_k), u_{k-1}) of the true plant: the target an ideal sensor would give
    np.testing.assert_allclose(exact.v, plant.flat_input(exact.z, exact.u), rtol=1e-12)
    ekf = with_targets(paper_run, "ekf")
    np.testing.assert_array_equal(ekf.v, paper_run.v)
    with pytest.raises(ValueError, match="targets must be one of"):
        with_targets(paper_run, "noisy")
