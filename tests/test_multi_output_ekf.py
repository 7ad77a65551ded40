"""The flat-state EKF and RTS smoother for p > 1 flat outputs against an independent Kalman filter.

Truth: a plain numpy Kalman filter and RTS smoother written here, on the block-diagonal chains
built entry by entry in the order s = [z, v] and discretised by scipy's matrix exponential (Van
Loan's method for the process noise), independent of flat_chains.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from flatgp_torch.control import lqr_clf, make_controller
from flatgp_torch.estimation import FlatStateEKF, rts_smooth
from flatgp_torch.references import Circle
from flatgp_torch.sensors import FlatStateSensor, make_sensor
from flatgp_torch.simulation import simulate, simulate_batch
from flatgp_torch.systems.planar_quadrotor import PlanarQuadrotor


def _discrete_model(orders, dt, densities):
    """(F, Q, E) of the chains in the order s = [z, v], by expm and Van Loan."""
    n, p = sum(orders), len(orders)
    a = np.zeros((n + p, n + p))
    g = np.zeros((n + p, p))
    start = 0
    for i, order in enumerate(orders):
        for k in range(order - 1):
            a[start + k, start + k + 1] = 1.0
        a[start + order - 1, n + i] = 1.0
        g[n + i, i] = 1.0
        start += order
    dim = n + p
    van_loan = np.zeros((2 * dim, 2 * dim))
    van_loan[:dim, :dim] = -a
    van_loan[:dim, dim:] = g @ np.diag(densities) @ g.T
    van_loan[dim:, dim:] = a.T
    block = scipy.linalg.expm(van_loan * dt)
    f = block[dim:, dim:].T
    q = f @ block[:dim, dim:]
    return f, 0.5 * (q + q.T), g


def _kalman(ys, f, q, h, r, s0, p0, jumps):
    """Plain KF: predict s = F (s + E jump), P = F P F' + Q; update on the finite channels."""
    s, cov = s0.copy(), p0.copy()
    means, covs, pred_means, pred_covs = [], [], [], []
    for k, y in enumerate(ys):
        if k > 0:
            s = f @ (s + jumps[k - 1])
            cov = f @ cov @ f.T + q
        pred_means.append(s.copy())
        pred_covs.append(cov.copy())
        ok = np.isfinite(y)
        if ok.any():
            hk, rk = h[ok], r[np.ix_(ok, ok)]
            gain = cov @ hk.T @ np.linalg.inv(hk @ cov @ hk.T + rk)
            s = s + gain @ (y[ok] - hk @ s)
            cov = (np.eye(len(s)) - gain @ hk) @ cov
        means.append(s.copy())
        covs.append(cov.copy())
    return np.array(means), np.array(covs), np.array(pred_means), np.array(pred_covs)


def _rts(means, covs, pred_means, pred_covs, f):
    s, cov = means.copy(), covs.copy()
    for k in range(len(s) - 2, -1, -1):
        gain = covs[k] @ f.T @ np.linalg.inv(pred_covs[k + 1])
        s[k] = means[k] + gain @ (s[k + 1] - pred_means[k + 1])
        cov[k] = covs[k] + gain @ (cov[k + 1] - pred_covs[k + 1]) @ gain.T
    return s, cov


CASES = [((3, 3), (10.0, 10.0)), ((2, 2), (5.0, 20.0)), ((1, 3, 2), (1.0, 2.0, 3.0))]


@pytest.mark.parametrize(("orders", "densities"), CASES, ids=lambda x: str(x))
def test_vector_ekf_and_smoother_equal_an_independent_kalman_filter(orders, densities, rng):
    n, p, dt, steps = sum(orders), len(orders), 0.02, 60
    indices = [0, orders[0], n]  # a position, the second output's position, the first v
    sensor = FlatStateSensor(indices, [1e-2, 2e-2, 0.5], n, num_outputs=p)
    s0 = rng.normal(size=n + p)
    ekf = FlatStateEKF(orders, dt, sensor, process_noise=list(densities), s0=s0)
    ys = rng.normal(size=(steps, len(indices)))
    ys[rng.random(steps) < 0.2] = np.nan  # dropped samples
    ys[5, 1] = np.nan  # a single missing channel
    nus = rng.normal(size=(steps, p)) * 3.0
    result = ekf.run(ys, nus)

    f, q, e = _discrete_model(orders, dt, densities)
    h = np.eye(n + p)[indices]
    r = np.diag(np.asarray(sensor.noise_std) ** 2)
    jumps = np.vstack([np.zeros(p), np.diff(nus, axis=0)]) @ e.T  # the first input: no jump
    means, covs, pred_means, pred_covs = _kalman(ys, f, q, h, r, s0, np.eye(n + p), jumps)
    np.testing.assert_allclose(ekf.F, f, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(ekf.Q, q, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(result.s, means, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(result.P, covs, rtol=1e-8, atol=1e-11)
    np.testing.assert_allclose(result.s_pred, pred_means, rtol=1e-8, atol=1e-9)
    assert result.z.shape == (steps, n) and result.v.shape == (steps, p)
    np.testing.assert_array_equal(result.v, result.s[:, n:])
    assert ekf.v.shape == (p,) and ekf.z.shape == (n,)

    smoothed = rts_smooth(result)
    truth_s, truth_p = _rts(means, covs, pred_means, pred_covs, f)
    np.testing.assert_allclose(smoothed.s, truth_s, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(smoothed.P, truth_p, rtol=1e-7, atol=1e-10)
    assert smoothed.v.shape == (steps, p)


def test_one_output_as_a_tuple_is_the_scalar_filter_and_a_kalman_filter(rng):
    n, dt, steps, q = 3, 0.01, 50, 10.0
    sensor = FlatStateSensor([0, 3], [1e-3, 0.2], n)
    scalar = FlatStateEKF(n, dt, sensor, process_noise=q)
    tupled = FlatStateEKF((n,), dt, sensor, process_noise=[q])
    ys = rng.normal(size=(steps, 2))
    nus = rng.normal(size=steps)
    a, b = scalar.run(ys, nus), tupled.run(ys, nus)
    np.testing.assert_array_equal(a.s, b.s)
    np.testing.assert_array_equal(a.P, b.P)
    assert isinstance(scalar.v, float) and isinstance(tupled.v, float) and a.v.shape == (steps,)
    f, q_matrix, e = _discrete_model((n,), dt, (q,))
    jumps = np.concatenate([[0.0], np.diff(nus)])[:, None] @ e.T
    h = np.eye(n + 1)[[0, 3]]
    means, covs, *_ = _kalman(
        ys, f, q_matrix, h, np.diag([1e-6, 0.04]), np.zeros(4), np.eye(4), jumps
    )
    np.testing.assert_allclose(a.s, means, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(a.P, covs, rtol=1e-8, atol=1e-13)


def test_bad_vector_arguments_raise():
    sensor = FlatStateSensor([0], 0.1, 6, num_outputs=2)
    with pytest.raises(ValueError, match="process_noise must be one value or 2"):
        FlatStateEKF((3, 3), 0.01, sensor, process_noise=[1.0, 2.0, 3.0])
    ekf = FlatStateEKF((3, 3), 0.01, sensor, process_noise=1.0)
    with pytest.raises(ValueError, match="v_input must be 2 finite values"):
        ekf.predict([1.0])
    with pytest.raises(ValueError, match=r"v_inputs must have shape \(4, 2\)"):
        ekf.run(np.zeros((4, 1)), np.zeros(4))
    with pytest.raises(ValueError, match=r"indices must lie in \[0, 7\]"):
        FlatStateSensor([8], 0.1, 6, num_outputs=2)


def test_closed_loop_with_the_vector_ekf_on_the_planar_quadrotor():
    plant = PlanarQuadrotor()
    nominal = PlanarQuadrotor(PlanarQuadrotor.NOMINAL_PARAMS)
    clf = lqr_clf(plant.flat_orders, [20.0, 15.0, 5.0] * 2, 0.1)
    sensor = make_sensor({"kind": "flat_state", "noise_std": 1e-3}, plant)
    assert sensor.jacobian(np.zeros(8)).shape == (6, 8)
    ekf = FlatStateEKF(plant.flat_orders, 0.01, sensor, process_noise=100.0)
    controller = make_controller("nominal_lqr", clf=clf, nominal=nominal, posterior=None)
    rollout = simulate(
        plant, controller, Circle(1.0, 1.0), duration=3.0, control_dt=0.01, sim_dt=0.002,
        sensor=sensor, estimator=ekf, process_model=nominal, seed=3,
    )  # fmt: skip
    assert rollout.v_hat.shape == (300, 2) and rollout.measurements.shape == (300, 6)
    assert np.max(np.abs(rollout.z_hat - rollout.z_true)[:, [0, 3]]) < 5e-3
    # the online loop is the offline filter run on the recorded samples and applied inputs
    offline = FlatStateEKF(plant.flat_orders, 0.01, sensor, process_noise=100.0)
    z0 = rollout.z_true[0]
    offline.reset(np.concatenate([z0, nominal.flat_input(z0, np.zeros(2))]))
    result = offline.run(rollout.measurements, process_model=nominal, inputs=rollout.u)
    np.testing.assert_allclose(result.z, rollout.z_hat, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(result.v, rollout.v_hat, rtol=1e-12, atol=1e-12)


def test_batched_vector_ekf_rollouts_equal_lone_ones_bit_for_bit():
    plant = PlanarQuadrotor()
    nominal = PlanarQuadrotor(PlanarQuadrotor.NOMINAL_PARAMS)
    clf = lqr_clf(plant.flat_orders, [20.0, 15.0, 5.0] * 2, 0.1)
    sensor = make_sensor({"kind": "flat_state", "noise_std": 1e-3, "dropout": 0.2}, plant)
    controller = make_controller("nominal_lqr", clf=clf, nominal=nominal, posterior=None)
    references = [Circle(1.0, 1.0), Circle(0.5, 2.0)]
    run = {"duration": 1.0, "control_dt": 0.01, "sim_dt": 0.002, "sensor": sensor,
           "process_model": nominal}  # fmt: skip

    def ekf(q):
        return FlatStateEKF(plant.flat_orders, 0.01, sensor, process_noise=[q, 2 * q])

    filters = [ekf(100.0), ekf(10.0)]
    batch = simulate_batch(plant, controller, references, estimators=filters, seeds=[3, 4], **run)
    for i, rollout in enumerate(batch):
        alone = ekf([100.0, 10.0][i])
        single = simulate(plant, controller, references[i], estimator=alone, seed=3 + i, **run)
        for field in ("x", "u", "measurements", "z_hat", "v_hat", "updated"):
            np.testing.assert_array_equal(getattr(rollout, field), getattr(single, field))
        np.testing.assert_array_equal(filters[i].P, alone.P)
        np.testing.assert_array_equal(filters[i].state.last_v_input, alone.state.last_v_input)
    assert not batch[0].updated.all()
