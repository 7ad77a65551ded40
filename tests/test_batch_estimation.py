"""BatchFlatStateEKF against filterpy's own ExtendedKalmanFilter (step by step), and the
independence of a row's numbers from the batch it is stepped in."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from flatgp_torch.batch_estimation import BatchFlatStateEKF
from flatgp_torch.estimation import FlatStateEKF
from flatgp_torch.sensors import FlatStateSensor, PendulumTipSensor, Sensor

STEPS = 300
DT = 0.01


class Reference:
    """One filter as filterpy's ExtendedKalmanFilter runs it, set up by hand: F, Q, R, B = F E
    and the initial moments; NaN channels dropped from z, H and R; the covariance symmetrised
    after every step (as FlatStateEKF documents)."""

    def __init__(self, ekf: FlatStateEKF, s0: np.ndarray, P0: np.ndarray) -> None:
        self.sensor, self.n = ekf.sensor, ekf.n
        self.kf = ExtendedKalmanFilter(dim_x=ekf.dim, dim_z=ekf.sensor.dim)
        self.kf.F, self.kf.Q, self.kf.R = ekf.F, ekf.Q, ekf.R
        self.kf.B = ekf.F[:, ekf.n :]
        self.kf.x, self.kf.P = s0.reshape(-1, 1).copy(), P0.copy()
        self.last: np.ndarray | None = None

    def update(self, y: np.ndarray) -> bool:
        valid = np.isfinite(y)
        if not valid.any():
            return False
        self.kf.update(
            y[valid].reshape(-1, 1),
            lambda x: self.sensor.jacobian(x[:, 0])[valid],
            lambda x: self.sensor.h(x[:, 0])[valid].reshape(-1, 1),
            R=self.kf.R[np.ix_(valid, valid)],
        )
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)
        return True

    def predict(self, nu: np.ndarray | None) -> None:
        jump = np.zeros((self.kf.B.shape[1], 1))
        if nu is not None:
            if self.last is not None:
                jump[:, 0] = nu - self.last
            self.last = nu
        self.kf.predict(u=jump)
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)


def _tip_truth(t: np.ndarray, row: int) -> np.ndarray:
    """[theta, theta', theta''] of theta = a sin(w t + phase)."""
    a, w, phase = 0.5 + 0.1 * row, 1.0 + 0.3 * row, 0.2 * row
    return np.stack([a * w**k * np.sin(w * t + phase + k * np.pi / 2) for k in range(3)], axis=1)


def _chain_truth(t: np.ndarray, row: int, orders: tuple[int, ...]) -> np.ndarray:
    """s = [z, v] of independent sines y_i, one chain of order n_i per output."""
    chains, inputs = [], []
    for i, order in enumerate(orders):
        w, phase = 0.7 + 0.2 * i + 0.1 * row, 0.3 * row + i
        derivs = [w**k * np.sin(w * t + phase + k * np.pi / 2) for k in range(order + 1)]
        chains += derivs[:-1]
        inputs.append(derivs[-1])
    return np.stack(chains + inputs, axis=1)


CASES: dict[str, tuple[tuple[int, ...], Callable[[], Sensor], Callable[..., np.ndarray]]] = {
    "position, order 3": (
        (3,),
        lambda: FlatStateSensor([0], 1e-3, n=3, dropout=0.2),
        lambda t, row: _chain_truth(t, row, (3,)),
    ),
    "every entry, order 3": (
        (3,),
        lambda: FlatStateSensor([0, 1, 2, 3], [1e-3, 1e-2, 0.1, 1.0], n=3, dropout=0.1),
        lambda t, row: _chain_truth(t, row, (3,)),
    ),
    "two outputs, orders (2, 3)": (
        (2, 3),
        lambda: FlatStateSensor([0, 2, 3, 5], [1e-3, 1e-3, 1e-2, 0.5], 5, 0.1, num_outputs=2),
        lambda t, row: _chain_truth(t, row, (2, 3)),
    ),
    "pendulum tip, order 2": (
        (2,),
        lambda: PendulumTipSensor(0.5, [1e-3, 2e-3], dropout=0.1),
        _tip_truth,
    ),
}


def _scenario(case: str, rows: int, seed: int = 0):
    """Filters (a different q and P0 per row), their initial moments, measurements (B, T, k)
    with dropouts and single NaN channels, and nominal inputs (T, B, p)."""
    orders, make_sensor, truth = CASES[case]
    rng = np.random.default_rng(seed)
    sensor = make_sensor()
    p, n = len(orders), sum(orders)
    t = DT * np.arange(STEPS)
    filters, moments, ys = [], [], []
    for row in range(rows):
        q = [10.0 ** (1 + row % 3 + i) for i in range(p)]
        ekf = FlatStateEKF(orders if p > 1 else orders[0], DT, sensor, process_noise=q)
        states = truth(t, row)
        s0 = states[0] + 0.01 * rng.standard_normal(n + p)
        A = rng.standard_normal((n + p, n + p))
        P0 = 1e-3 * (A @ A.T) + np.diag(np.full(n + p, 1e-2 * (row + 1)))
        ekf.reset(s0, P0)
        filters.append(ekf)
        moments.append((s0, P0))
        y = np.array([sensor.measure(s, rng) for s in states])
        y[rng.random(y.shape) < 0.05] = np.nan  # single lost channels
        ys.append(y)
    nus = rng.standard_normal((STEPS, rows, p))
    return filters, moments, np.array(ys), nus


def _run_batch(batch: BatchFlatStateEKF, ys: np.ndarray, nus: np.ndarray | None):
    """Update then predict at every step; the moments after each update and each predict."""
    scalar = batch.num_outputs == 1
    records = []
    for k in range(STEPS):
        updated = batch.update(ys[:, k])
        posterior = (batch.s, batch.P, updated)
        nu = None if nus is None else (nus[k, :, 0] if scalar else nus[k])
        batch.predict(nu)
        records.append((*posterior, batch.s, batch.P))
    return records


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("nominal_input", [False, True], ids=["no-input", "nominal-input"])
@pytest.mark.parametrize("case", list(CASES))
def test_every_step_agrees_with_filterpys_extended_kalman_filter(case, nominal_input):
    """Each update and predict from the batch's own moments agrees with filterpy's to a few
    ulps; free-running filterpy filters stay within 1e-11 over the whole record."""
    filters, moments, ys, nus = _scenario(case, rows=4)
    free = [Reference(f, s0, P0) for f, (s0, P0) in zip(filters, moments, strict=True)]
    batch = BatchFlatStateEKF(filters)
    scalar = batch.num_outputs == 1
    step_worst = run_worst = 0.0
    last: list[np.ndarray | None] = [None] * len(filters)
    for k in range(STEPS):
        s, P = batch.s, batch.P
        updated = batch.update(ys[:, k])
        for i, f in enumerate(filters):
            one = Reference(f, s[i], P[i])
            assert updated[i] == one.update(ys[i, k]) == free[i].update(ys[i, k])
            step_worst = max(step_worst, _relative(batch.s[i], one.kf.x[:, 0]))
            step_worst = max(step_worst, _relative(batch.P[i], one.kf.P))
        s, P = batch.s, batch.P
        nu = nus[k] if nominal_input else None
        batch.predict(None if nu is None else nu[:, 0] if scalar else nu)
        for i, f in enumerate(filters):
            one = Reference(f, s[i], P[i])
            one.last = last[i]
            one.predict(None if nu is None else nu[i])
            free[i].predict(None if nu is None else nu[i])
            last[i] = free[i].last
            step_worst = max(step_worst, _relative(batch.s[i], one.kf.x[:, 0]))
            step_worst = max(step_worst, _relative(batch.P[i], one.kf.P))
            run_worst = max(run_worst, _relative(batch.s[i], free[i].kf.x[:, 0]))
            run_worst = max(run_worst, _relative(batch.P[i], free[i].kf.P))
    assert (~np.isfinite(ys)).all(axis=2).any(), "the scenario has dropped samples"
    if ys.shape[2] > 1:
        partial = np.isnan(ys).any(axis=2) & np.isfinite(ys).any(axis=2)
        assert partial.any(), "and samples with lost channels"
    assert step_worst < 1e-13, step_worst
    assert run_worst < 1e-11, run_worst


@pytest.mark.parametrize("case", list(CASES))
def test_a_rows_numbers_do_not_depend_on_its_batch(case):
    """All rows together, each row alone and the rows reversed give the same bits."""
    filters, moments, ys, nus = _scenario(case, rows=5, seed=1)
    together = _run_batch(BatchFlatStateEKF(filters), ys, nus)

    def fresh(i: int) -> FlatStateEKF:
        ekf = FlatStateEKF(filters[i].flat_orders, DT, filters[i].sensor,
                           process_noise=filters[i].process_noise)  # fmt: skip
        ekf.reset(*moments[i])
        return ekf

    for i in range(len(filters)):
        alone = _run_batch(BatchFlatStateEKF([fresh(i)]), ys[i : i + 1], nus[:, i : i + 1])
        for step_together, step_alone in zip(together, alone, strict=True):
            for a, b in zip(step_together, step_alone, strict=True):
                np.testing.assert_array_equal(a[i], b[0])
    order = list(range(len(filters)))[::-1]
    reversed_run = _run_batch(
        BatchFlatStateEKF([fresh(i) for i in order]), ys[order], nus[:, order]
    )
    for step_together, step_reversed in zip(together, reversed_run, strict=True):
        for a, b in zip(step_together, step_reversed, strict=True):
            np.testing.assert_array_equal(a[order], b)


def test_write_back_lets_each_filter_continue_where_the_batch_stopped():
    filters, moments, ys, nus = _scenario("two outputs, orders (2, 3)", rows=3)
    references = [Reference(f, s0, P0) for f, (s0, P0) in zip(filters, moments, strict=True)]
    batch = BatchFlatStateEKF(filters)
    skipped = np.zeros(3, dtype=int)
    for k in range(STEPS - 1):
        batch.update(ys[:, k])
        batch.predict(nus[k])
        for i, reference in enumerate(references):
            skipped[i] += not reference.update(ys[i, k])
            reference.predict(nus[k, i])
    batch.write_back()
    for i, (ekf, reference) in enumerate(zip(filters, references, strict=True)):
        assert ekf.skipped_updates == skipped[i]
        ekf.update(ys[i, -1])
        reference.update(ys[i, -1])
        ekf.predict(nus[-1, i] + 1.0)  # the jump needs the batch's last nominal input
        reference.predict(nus[-1, i] + 1.0)
        np.testing.assert_allclose(ekf.s, reference.kf.x[:, 0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ekf.P, reference.kf.P, rtol=1e-11, atol=1e-15)
    assert skipped.sum() > 0


def test_invalid_batches_and_arguments_raise():
    sensor = FlatStateSensor([0], 1e-3, n=3)
    ekf = FlatStateEKF(3, DT, sensor, process_noise=1.0)
    with pytest.raises(ValueError, match="at least one filter"):
        BatchFlatStateEKF([])
    other = FlatStateEKF(3, DT, FlatStateSensor([1], 1e-3, n=3), process_noise=1.0)
    with pytest.raises(ValueError, match="same flat orders and sensor"):
        BatchFlatStateEKF([ekf, other])
    same = FlatStateEKF(3, DT, FlatStateSensor([0], 1e-3, n=3), process_noise=5.0)
    batch = BatchFlatStateEKF([ekf, same])  # equal sensors, different objects: one batch
    with pytest.raises(ValueError, match=r"y must have shape \(2, 1\)"):
        batch.update(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="v_input must be finite"):
        batch.predict(np.array([0.0, np.inf]))


@pytest.mark.parametrize("d", [3, 4, 5, 7, 8])
def test_the_stacked_products_it_relies_on_are_row_by_row(d):
    """What the batch independence rests on: numpy.matmul and numpy.linalg.inv of stacked
    matrices give every matrix the bits it gets alone, wherever it sits in memory (here also
    at odd 8-byte offsets of an unaligned buffer)."""
    rng = np.random.default_rng(d)
    for k in (1, 2, 3):
        for rows in (2, 7, 48):
            a, b = rng.standard_normal((rows, d, d)), rng.standard_normal((rows, d, k))
            spd = rng.standard_normal((rows, k, k))
            spd = spd @ spd.mT + np.eye(k)
            raw = np.empty(rows * d * d + 1)[1:].reshape(rows, d, d)  # shifted by one double
            raw[...] = a
            for stacked in (a, raw):
                products = {
                    "gemm": stacked @ stacked.mT @ stacked,
                    "gemv": (stacked @ b[:, :, :1])[:, :, 0],
                    "tall": b.mT @ stacked @ b,
                    "outer": b @ spd @ b.mT,
                    "inv": np.linalg.inv(spd),
                }
                for i in range(rows):
                    alone, spd_i, b_i = stacked[i : i + 1].copy(), spd[i : i + 1], b[i : i + 1]
                    expected = {
                        "gemm": alone @ alone.mT @ alone,
                        "gemv": (alone @ b_i[:, :, :1])[:, :, 0],
                        "tall": b_i.mT @ alone @ b_i,
                        "outer": b_i @ spd_i @ b_i.mT,
                        "inv": np.linalg.inv(spd_i),
                    }
                    for name, value in products.items():
                        np.testing.assert_array_equal(value[i], expected[name][0], err_msg=name)
