"""Sensors: Jacobians against finite differences, noise and dropout statistics (Monte Carlo)."""

from __future__ import annotations

import numpy as np
import pytest

from flatgp_torch.sensors import FlatStateSensor, PendulumTipSensor, Sensor, make_sensor
from flatgp_torch.systems import make_system


def finite_difference_jacobian(sensor: Sensor, s: np.ndarray, step: float = 1e-6) -> np.ndarray:
    columns = []
    for j in range(s.size):
        offset = np.zeros_like(s)
        offset[j] = step
        columns.append((sensor.h(s + offset) - sensor.h(s - offset)) / (2 * step))
    return np.stack(columns, axis=-1)


@pytest.mark.parametrize(
    "sensor",
    [FlatStateSensor([0, 2], [0.1, 0.2], n=3), PendulumTipSensor(0.5, 0.01)],
    ids=["flat_state", "pendulum_tip"],
)
def test_jacobian_matches_finite_differences(sensor: Sensor, rng: np.random.Generator) -> None:
    size = 4 if isinstance(sensor, FlatStateSensor) else 3
    for _ in range(10):
        s = rng.uniform(-3.0, 3.0, size)
        jacobian = sensor.jacobian(s)
        assert jacobian.shape == (sensor.dim, size)
        np.testing.assert_allclose(jacobian, finite_difference_jacobian(sensor, s), atol=1e-8)
    batch = rng.normal(size=(5, size))
    assert sensor.h(batch).shape == (5, sensor.dim)
    np.testing.assert_allclose(sensor.jacobian(batch)[3], sensor.jacobian(batch[3]))


def test_flat_state_and_tip_measurements() -> None:
    sensor = FlatStateSensor([3, 0], 0.1, n=3)
    np.testing.assert_array_equal(sensor.h([1.0, 2.0, 3.0, 4.0]), [4.0, 1.0])
    tip = PendulumTipSensor(length=2.0, noise_std=[0.1, 0.2])
    np.testing.assert_allclose(tip.h([0.0, 5.0, 1.0]), [0.0, -2.0])  # hanging down
    np.testing.assert_allclose(tip.h([np.pi / 2, 0.0, 0.0]), [2.0, 0.0], atol=1e-15)


def test_noise_statistics_and_reproducibility() -> None:
    sensor = FlatStateSensor([0, 1], [0.05, 0.3], n=2)
    s = np.array([1.0, -2.0, 0.5])
    samples = np.stack([sensor.measure(s, np.random.default_rng(seed)) for seed in range(4000)])
    error = samples - sensor.h(s)
    # mean within ~4 standard errors, std within ~4 of its standard errors (Monte Carlo)
    assert np.all(np.abs(error.mean(axis=0)) < 4 * sensor.noise_std / np.sqrt(4000))
    np.testing.assert_allclose(error.std(axis=0), sensor.noise_std, rtol=4 / np.sqrt(2 * 4000))
    assert abs(np.corrcoef(error.T)[0, 1]) < 4 / np.sqrt(4000)
    a = sensor.measure(s, np.random.default_rng(7))
    np.testing.assert_array_equal(a, sensor.measure(s, np.random.default_rng(7)))


def test_dropout_drops_whole_samples_at_the_given_rate() -> None:
    sensor = PendulumTipSensor(0.5, 0.01, dropout=0.3)
    rng = np.random.default_rng(1)
    samples = sensor.measure(np.zeros((20000, 3)), rng)
    dropped = np.isnan(samples)
    np.testing.assert_array_equal(dropped[:, 0], dropped[:, 1])
    assert abs(dropped[:, 0].mean() - 0.3) < 4 * np.sqrt(0.3 * 0.7 / 20000)
    # the stream is the same with or without dropout: kept samples are identical
    clean = PendulumTipSensor(0.5, 0.01).measure(np.zeros((20000, 3)), np.random.default_rng(1))
    np.testing.assert_array_equal(samples[~dropped[:, 0]], clean[~dropped[:, 0]])


def test_make_sensor() -> None:
    quadrotor, pendulum = make_system("quadrotor_1d"), make_system("pendulum")
    sensor = make_sensor({"kind": "flat_state", "noise_std": [0.01, 0.02, 0.05]}, quadrotor)
    # default: the whole flat state z = [y, y', y''], as the config reference documents
    assert isinstance(sensor, FlatStateSensor) and sensor.indices == (0, 1, 2) and sensor.n == 3
    sensor = make_sensor(
        {"kind": "flat_state", "indices": [0, 2], "noise_std": 0.1, "dropout": 0.2}, quadrotor
    )
    assert sensor.dim == 2 and sensor.dropout == 0.2
    np.testing.assert_array_equal(sensor.noise_std, [0.1, 0.1])
    tip = make_sensor({"kind": "pendulum_tip", "noise_std": 0.01}, pendulum)
    assert isinstance(tip, PendulumTipSensor) and tip.length == pendulum.params.length
    with pytest.raises(ValueError, match="needs the pendulum system, got 'quadrotor_1d'"):
        make_sensor({"kind": "pendulum_tip", "noise_std": 0.01}, quadrotor)
    with pytest.raises(ValueError, match="sensor kind must be one of flat_state, pendulum_tip"):
        make_sensor({"kind": "gps", "noise_std": 0.01}, quadrotor)
    with pytest.raises(ValueError, match="unknown parameter 'noise' for sensor 'flat_state'"):
        make_sensor({"kind": "flat_state", "noise": 0.01}, quadrotor)
    with pytest.raises(ValueError, match="needs parameter 'noise_std'"):
        make_sensor({"kind": "flat_state"}, quadrotor)


def test_invalid_arguments() -> None:
    with pytest.raises(ValueError, match=r"indices must lie in \[0, 3\]"):
        FlatStateSensor([4], 0.1, n=3)
    with pytest.raises(ValueError, match="indices must be non-empty and distinct"):
        FlatStateSensor([1, 1], 0.1, n=3)
    with pytest.raises(ValueError, match="noise_std must be one value or 2 finite values >= 0"):
        FlatStateSensor([0, 1], [0.1, 0.2, 0.3], n=3)
    with pytest.raises(ValueError, match="noise_std"):
        PendulumTipSensor(0.5, -0.1)
    with pytest.raises(ValueError, match=r"dropout must be in \[0, 1\)"):
        PendulumTipSensor(0.5, 0.1, dropout=1.0)
    with pytest.raises(ValueError, match="length must be finite and > 0"):
        PendulumTipSensor(0.0, 0.1)
    with pytest.raises(ValueError, match=r"s must have shape \(\.\.\., 4\)"):
        FlatStateSensor([0], 0.1, n=3).h(np.zeros(3))


@pytest.mark.parametrize(
    "sensor",
    [
        FlatStateSensor([0, 2, 3], [0.1, 0.2, 0.3], n=3, dropout=0.3),
        PendulumTipSensor(0.5, 0.01, 0.3),
    ],
    ids=["flat_state", "pendulum_tip"],
)
def test_measure_each_is_measure_row_by_row_with_each_rows_generator(sensor: Sensor) -> None:
    states = np.random.default_rng(0).normal(size=(7, 4)) * 3.0
    seeds = [11, 3, 5, 7, 2, 13, 17]
    generators = [np.random.default_rng(seed) for seed in seeds]
    batch = np.array([sensor.measure_each(states, generators) for _ in range(20)])
    generators = [np.random.default_rng(seed) for seed in seeds]
    rows = np.array(
        [
            [sensor.measure(s, rng) for s, rng in zip(states, generators, strict=True)]
            for _ in range(20)
        ]
    )
    np.testing.assert_array_equal(batch, rows)
    assert np.isnan(batch).any() and np.isfinite(batch).any()
    with pytest.raises(ValueError, match="one row per generator"):
        sensor.measure_each(states, generators[:3])


def test_sensors_with_equal_parameters_are_equal() -> None:
    a, b = FlatStateSensor([0, 2], [0.1, 0.2], n=3), FlatStateSensor([0, 2], [0.1, 0.2], n=3)
    assert a == b and hash(a) == hash(b) and len({a, b}) == 1
    assert a != FlatStateSensor([0, 2], [0.1, 0.3], n=3)
    assert a != FlatStateSensor([0, 2], [0.1, 0.2], n=3, dropout=0.1)
    assert a != FlatStateSensor([0, 2], [0.1, 0.2], n=2)
    assert PendulumTipSensor(0.5, 0.01) == PendulumTipSensor(0.5, [0.01, 0.01])
    assert PendulumTipSensor(0.5, 0.01) != PendulumTipSensor(0.6, 0.01)
    assert a != PendulumTipSensor(0.5, 0.01)

    class Custom(FlatStateSensor):
        def _parameters(self) -> None:
            return None

    c = Custom([0], 0.1, n=3)
    assert c == c and c != Custom([0], 0.1, n=3)
