"""FlatStateEKF and RTS smoothing against analytic trajectories, filterpy, scipy and chi-square."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

from flatgp_torch.estimation import (
    FlatStateEKF,
    process_noise_covariance,
    rts_smooth,
    transition_matrix,
)
from tests.helpers.budget import examples


class LinearSensor:
    """Stand-in for ``flatgp_torch.sensors``: y = C s + noise."""

    def __init__(self, C: np.ndarray, noise_std: np.ndarray) -> None:
        self.C = np.atleast_2d(np.asarray(C, dtype=float))
        self.dim = self.C.shape[0]
        self.noise_std = np.asarray(noise_std, dtype=float).reshape(self.dim)
        self.dropout = 0.0

    def h(self, s: np.ndarray) -> np.ndarray:
        return self.C @ s

    def jacobian(self, s: np.ndarray) -> np.ndarray:
        return self.C.copy()

    def measure(self, s_true: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.h(s_true) + self.noise_std * rng.standard_normal(self.dim)


class PendulumTipSensor:
    """Stand-in: tip position (l sin(theta), -l cos(theta)) of a pendulum, s = [theta, theta', theta'']."""

    def __init__(self, length: float, noise_std: float) -> None:
        self.length = length
        self.dim = 2
        self.noise_std = np.full(2, noise_std)
        self.dropout = 0.0

    def h(self, s: np.ndarray) -> np.ndarray:
        return self.length * np.array([np.sin(s[0]), -np.cos(s[0])])

    def jacobian(self, s: np.ndarray) -> np.ndarray:
        H = np.zeros((2, s.shape[0]))
        H[:, 0] = self.length * np.array([np.cos(s[0]), np.sin(s[0])])
        return H

    def measure(self, s_true: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.h(s_true) + self.noise_std * rng.standard_normal(self.dim)


def position_sensor(n: int, noise_std: float) -> LinearSensor:
    C = np.zeros((1, n + 1))
    C[0, 0] = 1.0
    return LinearSensor(C, [noise_std])


def sine_states(t: np.ndarray, n: int, omega: float = 1.0) -> np.ndarray:
    """[y, y', ..., y^(n)] of y = sin(omega t), analytically."""
    return np.stack([omega**k * np.sin(omega * t + k * np.pi / 2) for k in range(n + 1)], axis=1)


def rmse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean((a - b) ** 2, axis=0))


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
def test_transition_matrix_is_matrix_exponential_of_shift(n: int) -> None:
    dt = 0.037
    shift = np.eye(n + 1, k=1)
    np.testing.assert_allclose(transition_matrix(n, dt), scipy.linalg.expm(shift * dt), atol=1e-15)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_process_noise_matches_filterpy_continuous_white_noise(n: int) -> None:
    dt, q = 0.02, 3.5
    expected = Q_continuous_white_noise(dim=n + 1, dt=dt, spectral_density=q)
    np.testing.assert_allclose(process_noise_covariance(n, dt, q), expected, rtol=1e-13)


@pytest.mark.parametrize("n", [1, 3, 5, 7])
def test_process_noise_matches_van_loan_integral(n: int) -> None:
    """Van Loan: expm([[-A, G q G^T], [0, A^T]] dt) holds F^{-1} Q in its upper-right block."""
    dt, q, dim = 0.1, 2.0, n + 1
    A = np.eye(dim, k=1)
    G = np.zeros((dim, 1))
    G[-1] = 1.0
    block = np.zeros((2 * dim, 2 * dim))
    block[:dim, :dim] = -A
    block[:dim, dim:] = q * G @ G.T
    block[dim:, dim:] = A.T
    M = scipy.linalg.expm(block * dt)
    F = M[dim:, dim:].T
    expected = F @ M[:dim, dim:]
    np.testing.assert_allclose(process_noise_covariance(n, dt, q), expected, rtol=1e-9, atol=1e-18)


def test_every_derivative_of_a_sine_converges() -> None:
    n, dt = 3, 0.01
    t = np.arange(0.0, 12.0, dt)
    truth = sine_states(t, n)
    rng = np.random.default_rng(1)
    sensor = position_sensor(n, noise_std=1e-3)
    ys = truth[:, :1] + 1e-3 * rng.standard_normal((t.size, 1))
    ekf = FlatStateEKF(n, dt, sensor, process_noise=1.0, P0=np.eye(n + 1) * 10.0)
    result = ekf.run(ys)
    errors = np.abs(result.s - truth)
    early, late = errors[:50].max(axis=0), rmse(result.s[600:], truth[600:])
    # Error on y, y', y'', y''' after the transient: the usual growth by derivative order.
    assert np.all(late < [1e-3, 1e-2, 0.06, 0.3]), late
    assert np.all(late[1:] < 0.2 * early[1:]), (early, late)
    # The filter knows its own accuracy: the late errors are within 3.5 sigma.
    z_score = np.abs(result.s[600:] - truth[600:]) / result.std[600:]
    assert np.mean(z_score < 3.5) > 0.99


def test_smoothed_flat_input_beats_filtered() -> None:
    n, dt = 3, 0.01
    t = np.arange(0.0, 8.0, dt)
    truth = sine_states(t, n, omega=1.5)
    rng = np.random.default_rng(2)
    sensor = LinearSensor(np.eye(n + 1)[:2], [2e-3, 2e-2])
    ys = truth[:, :2] + sensor.noise_std * rng.standard_normal((t.size, 2))
    ekf = FlatStateEKF(n, dt, sensor, process_noise=5.0, s0=truth[0], P0=np.eye(n + 1))
    filtered = ekf.run(ys)
    smoothed = rts_smooth(filtered)
    for column in (2, 3):
        assert rmse(smoothed.s[:, column], truth[:, column]) < 0.5 * rmse(
            filtered.s[:, column], truth[:, column]
        )
    assert np.all(
        np.diagonal(smoothed.P, axis1=1, axis2=2)
        <= np.diagonal(filtered.P, axis1=1, axis2=2) + 1e-15
    )


def test_rts_smooth_matches_filterpy_rts_smoother_without_input() -> None:
    n, dt = 2, 0.05
    rng = np.random.default_rng(3)
    sensor = position_sensor(n, noise_std=0.1)
    ys = rng.standard_normal((40, 1))
    result = FlatStateEKF(n, dt, sensor, process_noise=1.0).run(ys)
    Qs = np.broadcast_to(process_noise_covariance(n, dt, 1.0), result.P.shape)
    expected_s, expected_P, _, _ = KalmanFilter(dim_x=n + 1, dim_z=1).rts_smoother(
        result.s[:, :, None], result.P, result.F, Qs
    )
    smoothed = rts_smooth(result)
    np.testing.assert_allclose(smoothed.s, expected_s[:, :, 0], atol=1e-11)
    np.testing.assert_allclose(smoothed.P, expected_P, atol=1e-11)


def test_nees_is_chi_square_consistent_on_a_linear_gaussian_model() -> None:
    """Monte Carlo over runs drawn from exactly the filter's model: the mean NEES across
    runs at each step is chi2(runs * dim) / runs; 95% two-sided bounds hold at ~95% of steps."""
    n, dt, q, runs, steps = 2, 0.1, 4.0, 150, 40
    dim = n + 1
    F, Q = transition_matrix(n, dt), process_noise_covariance(n, dt, q)
    sensor = LinearSensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [0.05, 0.3])
    P0 = np.diag([1.0, 1.0, 4.0])
    rng = np.random.default_rng(4)
    chol_Q, chol_P0 = np.linalg.cholesky(Q), np.linalg.cholesky(P0)
    nees = np.empty((runs, steps))
    nees_smoothed = np.empty((runs, steps))
    ekf = FlatStateEKF(n, dt, sensor, process_noise=q)
    for r in range(runs):
        state = chol_P0 @ rng.standard_normal(dim)
        truth = np.empty((steps, dim))
        for k in range(steps):
            if k > 0:
                state = F @ state + chol_Q @ rng.standard_normal(dim)
            truth[k] = state
        ys = truth @ sensor.C.T + sensor.noise_std * rng.standard_normal((steps, 2))
        ekf.reset(np.zeros(dim), P0)
        result = ekf.run(ys)
        smoothed = rts_smooth(result)
        for out, est in ((nees, result), (nees_smoothed, smoothed)):
            err = est.s - truth
            out[r] = np.einsum("ti,ti->t", err, np.linalg.solve(est.P, err[:, :, None])[:, :, 0])
    low, high = chi2.ppf([0.025, 0.975], runs * dim) / runs
    for values in (nees, nees_smoothed):
        inside = np.mean((values.mean(axis=0) > low) & (values.mean(axis=0) < high))
        assert inside >= 0.85, inside
        # and the grand mean is close to dim (the expected NEES)
        assert abs(values.mean() - dim) < 0.15 * dim


def test_nan_measurement_skips_the_update_and_is_counted() -> None:
    n = 2
    sensor = LinearSensor(np.eye(3)[:2], [0.1, 0.2])
    ekf = FlatStateEKF(n, 0.01, sensor, process_noise=1.0)
    ekf.predict()
    prior_s, prior_P = ekf.s, ekf.P
    assert ekf.update(np.array([np.nan, np.nan])) is False
    assert ekf.update(None) is False
    assert ekf.skipped_updates == 2
    np.testing.assert_array_equal(ekf.s, prior_s)
    np.testing.assert_array_equal(ekf.P, prior_P)


def test_partially_missing_measurement_uses_the_remaining_channel() -> None:
    """One NaN channel: identical to a hand-written Kalman update with the other channel only."""
    sensor = LinearSensor(np.eye(3)[:2], [0.1, 0.2])
    ekf = FlatStateEKF(2, 0.01, sensor, process_noise=1.0, s0=[0.3, -0.2, 1.0])
    ekf.predict()
    x, P = ekf.s, ekf.P
    H, R = np.array([[0.0, 1.0, 0.0]]), np.array([[0.04]])
    y = np.array([0.5])
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    expected_x = x + K @ (y - H @ x)
    expected_P = (np.eye(3) - K @ H) @ P
    assert ekf.update(np.array([np.nan, 0.5])) is True
    assert ekf.skipped_updates == 0
    np.testing.assert_allclose(ekf.s, expected_x, atol=1e-14)
    np.testing.assert_allclose(ekf.P, expected_P, atol=1e-14)


def test_dropped_samples_in_run_are_flagged() -> None:
    sensor = position_sensor(1, 0.1)
    ys = np.array([[0.0], [np.nan], [0.1], [np.nan]])
    ekf = FlatStateEKF(1, 0.1, sensor, process_noise=1.0)
    result = ekf.run(ys)
    np.testing.assert_array_equal(result.updated, [True, False, True, False])
    assert ekf.skipped_updates == 2
    np.testing.assert_array_equal(result.s[1], result.s_pred[1])


def test_nonlinear_pendulum_tip_sensor_tracks_the_angle_and_its_derivatives() -> None:
    n, dt, length = 2, 0.01, 0.5
    t = np.arange(0.0, 10.0, dt)
    theta = 1.2 * np.sin(2.0 * t)  # swings well into the nonlinear part of h
    truth = np.stack([theta, 2.4 * np.cos(2.0 * t), -4.8 * np.sin(2.0 * t)], axis=1)
    sensor = PendulumTipSensor(length, noise_std=2e-3)
    rng = np.random.default_rng(5)
    ys = np.array([sensor.measure(s, rng) for s in truth])
    ekf = FlatStateEKF(n, dt, sensor, process_noise=30.0, s0=[0.3, 0.0, 0.0])
    result = ekf.run(ys)
    late = rmse(result.s[200:], truth[200:])
    assert np.all(late < [3e-3, 0.08, 1.0]), late  # amplitudes 1.2, 2.4, 4.8
    assert rmse(rts_smooth(result).v[200:], truth[200:, 2]) < 0.5 * late[2]


def test_nominal_input_jump_enters_as_specified() -> None:
    ekf = FlatStateEKF(2, 0.1, position_sensor(2, 0.1), process_noise=1.0, s0=[1.0, 2.0, 3.0])
    F = transition_matrix(2, 0.1)
    ekf.predict(v_input=5.0)  # first input after reset: no jump
    np.testing.assert_allclose(ekf.s, F @ [1.0, 2.0, 3.0])
    before = ekf.s
    ekf.predict(v_input=7.0)  # jump of +2 in v, then propagated
    np.testing.assert_allclose(ekf.s, F @ (before + np.array([0.0, 0.0, 2.0])))


def test_nominal_input_helps_when_it_predicts_the_jumps_of_v() -> None:
    """v is piecewise constant (zero-order-hold input), position measured: knowing the jumps
    from the nominal model leaves only a small residual for the filter to track."""
    n, dt = 2, 0.01
    rng = np.random.default_rng(6)
    steps = 600
    v_true = np.repeat(rng.uniform(-3.0, 3.0, steps // 20), 20)  # v on [t_k, t_k+1)
    F = transition_matrix(n, dt)
    truth = np.zeros((steps, n + 1))
    truth[0, -1] = v_true[0]
    for k in range(1, steps):  # the state's v is v(t_k^-) = v_true[k - 1]
        truth[k] = F @ np.append(truth[k - 1, :-1], v_true[k - 1])
    nominal = 0.9 * v_true + 0.2  # imperfect nominal model: predicts 90% of each jump
    ys = truth[:, :1] + 1e-3 * rng.standard_normal((steps, 1))
    sensor = position_sensor(n, 1e-3)
    plain = FlatStateEKF(n, dt, sensor, process_noise=10.0, s0=truth[0]).run(ys)
    informed = FlatStateEKF(n, dt, sensor, process_noise=10.0, s0=truth[0]).run(ys, nominal)
    assert rmse(informed.v, truth[:, -1]) < 0.5 * rmse(plain.v, truth[:, -1])
    assert rmse(rts_smooth(informed).v, truth[:, -1]) < rmse(informed.v, truth[:, -1])


class AffineFlatInput:
    """Stand-in process model: psi(z, u) = z_0 - z_1 + 2 u, so nu depends on the estimate."""

    def flat_input(self, z: np.ndarray, u: float) -> np.ndarray:
        return z[..., 0] - z[..., 1] + 2.0 * u


def test_run_with_a_process_model_uses_the_filters_own_estimates() -> None:
    """run(process_model, inputs) is the online protocol written out with update / predict:
    nu_k = psi(z_hat_{k|k}, u_k) from the filtered estimate, passed to the next predict."""
    n, dt, steps = 2, 0.02, 60
    rng = np.random.default_rng(11)
    t = dt * np.arange(steps)
    ys = sine_states(t, n)[:, :1] + 1e-2 * rng.standard_normal((steps, 1))
    inputs = rng.uniform(-1.0, 1.0, steps)
    model, sensor = AffineFlatInput(), position_sensor(n, 1e-2)
    result = FlatStateEKF(n, dt, sensor, process_noise=5.0).run(
        ys, process_model=model, inputs=inputs
    )
    by_hand = FlatStateEKF(n, dt, sensor, process_noise=5.0)
    expected = []
    for k in range(steps):
        if k > 0:
            by_hand.predict(float(model.flat_input(expected[-1][:n], inputs[k - 1])))
        by_hand.update(ys[k])
        expected.append(by_hand.s)
    np.testing.assert_allclose(result.s, np.array(expected), rtol=1e-13, atol=1e-13)
    plain = FlatStateEKF(n, dt, sensor, process_noise=5.0).run(ys)
    assert np.max(np.abs(plain.v - result.v)) > 0.1  # the model's jumps did enter


@settings(max_examples=examples(40), deadline=None)
@given(
    n=st.integers(1, 5),
    log_dt=st.floats(-3.0, 0.0),
    log_q=st.floats(-3.0, 4.0),
    log_noise=st.floats(-4.0, 1.0),
    seed=st.integers(0, 2**16),
)
def test_covariance_stays_symmetric_positive_definite(
    n: int, log_dt: float, log_q: float, log_noise: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    C = rng.standard_normal((2, n + 1))
    sensor = LinearSensor(C, np.full(2, 10.0**log_noise))
    ekf = FlatStateEKF(n, 10.0**log_dt, sensor, process_noise=10.0**log_q)
    for _ in range(30):
        ekf.predict(v_input=float(rng.standard_normal()))
        y = rng.standard_normal(2) * 10.0
        if rng.random() < 0.2:
            y[rng.integers(2)] = np.nan
        ekf.update(y)
        P = ekf.P
        np.testing.assert_array_equal(P, P.T)
        assert np.linalg.eigvalsh(P)[0] > -1e-12 * max(1.0, np.abs(P).max())


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n": 0}, "n \\(flat order\\)"),
        ({"n": 2.5}, "n \\(flat order\\)"),
        ({"dt": 0.0}, "dt"),
        ({"dt": math.nan}, "dt"),
        ({"process_noise": -1.0}, "process_noise"),
        ({"s0": [0.0, 0.0]}, "s0"),
        ({"P0": -np.eye(3)}, "P0"),
        ({"P0": np.eye(2)}, "P0"),
    ],
)
def test_invalid_arguments_raise_naming_the_argument(kwargs: dict, match: str) -> None:
    args = {"n": 2, "dt": 0.01, "sensor": position_sensor(2, 0.1), "process_noise": 1.0}
    args.update(kwargs)
    if "n" in kwargs:
        args["sensor"] = position_sensor(3, 0.1)
    with pytest.raises(ValueError, match=match):
        FlatStateEKF(args.pop("n"), args.pop("dt"), args.pop("sensor"), **args)


def test_invalid_measurements_and_inputs_raise() -> None:
    ekf = FlatStateEKF(2, 0.01, position_sensor(2, 0.1), process_noise=1.0)
    with pytest.raises(ValueError, match="y must have shape"):
        ekf.update(np.zeros(2))
    with pytest.raises(ValueError, match="v_input"):
        ekf.predict(v_input=math.inf)
    with pytest.raises(ValueError, match="measurements"):
        ekf.run(np.zeros(5))
    with pytest.raises(ValueError, match="v_inputs"):
        ekf.run(np.zeros((5, 1)), v_inputs=np.zeros(4))
    with pytest.raises(ValueError, match="inputs must have shape"):
        ekf.run(np.zeros((5, 1)), process_model=AffineFlatInput(), inputs=np.zeros(4))
    with pytest.raises(ValueError, match="process_model and inputs must be given together"):
        ekf.run(np.zeros((5, 1)), inputs=np.zeros(5))
    with pytest.raises(ValueError, match="either v_inputs or process_model"):
        ekf.run(np.zeros((5, 1)), np.zeros(5), process_model=AffineFlatInput(), inputs=np.zeros(5))
    with pytest.raises(ValueError, match="noise_std"):
        FlatStateEKF(2, 0.01, LinearSensor([[1.0, 0.0, 0.0]], [0.0]), process_noise=1.0)
