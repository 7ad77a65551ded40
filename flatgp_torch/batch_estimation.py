r"""Several flat-state EKFs stepped together, one array operation per step for the whole batch.

:class:`BatchFlatStateEKF` runs ``B`` independent :class:`~flatgp_torch.estimation.FlatStateEKF`
filters of one flat order and one sensor model in lockstep, on stacked means ``s`` (B, d) and
covariances ``P`` (B, d, d), ``d = n + p``; each row keeps its own :math:`F`, :math:`Q`,
:math:`R` and nominal-input memory. The equations are those of filterpy's
``ExtendedKalmanFilter`` as :class:`~flatgp_torch.estimation.FlatStateEKF` calls it (see
:mod:`flatgp_torch.estimation` for the process model):

.. math::

    \text{predict:}\quad s \leftarrow F s + F E\, \Delta\nu, \qquad
    P \leftarrow \tfrac12 (P' + P'^\top), \quad P' = F P F^\top + Q,

    \text{update:}\quad H = \frac{\partial h}{\partial s}(s), \quad S = H P H^\top + R, \quad
    K = P H^\top S^{-1}, \quad s \leftarrow s + K (y - h(s)),

    P \leftarrow \tfrac12 (P' + P'^\top), \quad
    P' = (I - K H) P (I - K H)^\top + K R K^\top \quad \text{(Joseph form)}.

NaN channels of a row's measurement are left out of its update (that row is then updated
alone, on its measured channels); a row whose channels are all NaN keeps its prior (a skipped
update, counted per row).

**Batch composition changes no number.** Each product is one ``numpy.matmul`` over the stacked
rows, which calls BLAS (or its own loop) once per row with the row's own matrix sizes and strides
-- the same for every row of any batch, one row alone included -- and :math:`S^{-1}` is one
LAPACK inverse per row (``scipy.linalg.inv``, as filterpy; :math:`1/S` for one channel). So a
row's numbers do not depend on how many rows, or which, share its batch:
``tests/test_batch_estimation.py`` and ``tests/test_simulation.py`` check it bit for bit. Measured
here (numpy 2.4, scipy 1.17, OpenBLAS 0.3.31) the steps even equal filterpy's bit for bit, whose
``numpy.dot`` calls on single matrices reach the same BLAS routines; the tests only ask for
agreement to rounding, which is what the equations promise across library versions.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from flatgp_torch.estimation import FilterState, FlatStateEKF

__all__ = ["BatchFlatStateEKF"]

FloatArray = NDArray[np.float64]


class BatchFlatStateEKF:
    r"""``B`` :class:`~flatgp_torch.estimation.FlatStateEKF` filters stepped as one.

    Built from the filters' current :attr:`~flatgp_torch.estimation.FlatStateEKF.state`;
    :meth:`write_back` hands each filter its final state. :meth:`update` and :meth:`predict`
    take one row per filter and do for every row what the filter's own methods do (module
    docstring: same equations, rounding aside).

    Args:
        filters: the filters, all of one ``flat_orders`` and with equal sensors (``==``).

    Example:
        >>> from flatgp_torch.sensors import FlatStateSensor
        >>> sensor = FlatStateSensor([0], 1e-3, n=3)
        >>> filters = [FlatStateEKF(3, 0.01, sensor, process_noise=q) for q in (10.0, 1.0)]
        >>> batch = BatchFlatStateEKF(filters)
        >>> batch.update(np.array([[0.02], [np.nan]])).tolist()
        [True, False]
        >>> batch.predict(np.array([0.5, 0.1]))
        >>> batch.z.shape, batch.P.shape
        ((2, 3), (2, 4, 4))
        >>> batch.write_back()
        >>> [f.skipped_updates for f in filters]
        [0, 1]
    """

    def __init__(self, filters: Sequence[FlatStateEKF]) -> None:
        if not filters:
            raise ValueError("BatchFlatStateEKF needs at least one filter")
        first = filters[0]
        for other in filters[1:]:
            if other.flat_orders != first.flat_orders or other.sensor != first.sensor:
                raise ValueError("every filter of a batch needs the same flat orders and sensor")
        self.filters = list(filters)
        self.sensor = first.sensor
        self.n, self.num_outputs, self.dim = first.n, first.num_outputs, first.dim
        self._F = np.stack([f.F for f in filters])
        self._jump = self._F[:, :, self.n :].copy()  # B = F E, as in FlatStateEKF
        self._Q = np.stack([f.Q for f in filters])
        self._R = np.stack([f.R for f in filters])
        self._identity = np.eye(self.dim)
        states = [f.state for f in filters]
        self._s = np.stack([state.s for state in states])
        self._P = np.stack([state.P for state in states])
        self._has_last = np.array([state.last_v_input is not None for state in states])
        self._every_row_has_last = bool(self._has_last.all())
        self._last = np.array(
            [
                np.zeros(self.num_outputs) if state.last_v_input is None else state.last_v_input
                for state in states
            ],
            dtype=np.float64,
        ).reshape(len(filters), self.num_outputs)
        self.skipped_updates = np.array([state.skipped_updates for state in states])

    @property
    def s(self) -> FloatArray:
        """Means of :math:`[z, v]`, (B, n + p)."""
        return self._s.copy()

    @property
    def P(self) -> FloatArray:
        """Covariances, (B, n + p, n + p)."""
        return self._P.copy()

    @property
    def z(self) -> FloatArray:
        """Means of the flat state, (B, n)."""
        return self._s[:, : self.n].copy()

    @property
    def v(self) -> FloatArray:
        """Means of the flat input: (B,) for one output, (B, p) for several."""
        return self._s[:, -1].copy() if self.num_outputs == 1 else self._s[:, self.n :].copy()

    def predict(self, v_input: ArrayLike | None = None) -> None:
        r"""Every row's :meth:`~flatgp_torch.estimation.FlatStateEKF.predict`.

        ``v_input``: the rows' nominal flat inputs :math:`\nu_k`, (B,) or (B, p), or ``None``
        (no jump, and the last inputs are kept).
        """
        mean = self._F @ self._s[:, :, None]
        if v_input is not None:
            nu = np.array(v_input, dtype=np.float64).reshape(self._last.shape)
            if not np.isfinite(nu).all():
                raise ValueError(f"v_input must be finite, got {np.asarray(v_input).tolist()!r}")
            last = self._last
            if not self._every_row_has_last:  # a row's first input causes no jump
                last = np.where(self._has_last[:, None], last, nu)
            mean = mean + self._jump @ (nu - last)[:, :, None]
            self._last = nu
            self._has_last[:] = True
            self._every_row_has_last = True
        self._s = mean[:, :, 0]
        cov = self._F @ self._P @ self._F.mT + self._Q
        self._P = 0.5 * (cov + cov.mT)

    def update(self, y: ArrayLike) -> NDArray[np.bool_]:
        """Every row's :meth:`~flatgp_torch.estimation.FlatStateEKF.update` with its row of
        ``y`` (B, k); returns which rows were updated (not all-NaN)."""
        meas = np.asarray(y, dtype=np.float64)
        rows, k = self._s.shape[0], self.sensor.dim
        if meas.shape != (rows, k):
            raise ValueError(f"y must have shape ({rows}, {k}), got {meas.shape}")
        valid = np.isfinite(meas)
        if valid.all():
            self._s, self._P = self._correct(self._s, self._P, meas, self._R)
            return np.ones(rows, dtype=bool)
        complete, used = valid.all(axis=1), valid.any(axis=1)
        self.skipped_updates += ~used
        if complete.any():
            self._s[complete], self._P[complete] = self._correct(
                self._s[complete], self._P[complete], meas[complete], self._R[complete]
            )
        for i in np.flatnonzero(used & ~complete):  # some channels lost: this row alone
            channels = valid[i]
            one = slice(i, i + 1)
            self._s[one], self._P[one] = self._correct(
                self._s[one], self._P[one], meas[one][:, channels],
                self._R[one][:, channels][:, :, channels], channels,
            )  # fmt: skip
        return used

    def _correct(
        self,
        s: FloatArray,
        P: FloatArray,
        y: FloatArray,
        R: FloatArray,
        channels: NDArray[np.bool_] | slice = slice(None),
    ) -> tuple[FloatArray, FloatArray]:
        """The update (module docstring) of rows ``s``, ``P`` with the measured ``channels``
        ``y`` (rows, j) of noise covariance ``R`` (rows, j, j)."""
        h = np.asarray(self.sensor.h(s), dtype=np.float64)
        H = np.asarray(self.sensor.jacobian(s), dtype=np.float64)
        assert h.shape == (s.shape[0], self.sensor.dim), f"sensor.h returned shape {h.shape}"
        assert H.shape == (*h.shape, self.dim), f"sensor.jacobian gave {H.shape}"
        h, H = h[:, channels], H[:, channels]
        PHT = P @ H.mT
        S = H @ PHT + R
        gain = PHT @ (1.0 / S if S.shape[-1] == 1 else scipy.linalg.inv(S, check_finite=False))
        mean = s + (gain @ (y - h)[:, :, None])[:, :, 0]
        I_KH = self._identity - gain @ H
        cov = I_KH @ P @ I_KH.mT + gain @ R @ gain.mT
        return mean, 0.5 * (cov + cov.mT)

    def write_back(self) -> None:
        """Hand every filter its row's state (:meth:`FlatStateEKF.restore`)."""
        scalar = self.num_outputs == 1
        for i, f in enumerate(self.filters):
            last: float | FloatArray | None = None
            if self._has_last[i]:
                last = float(self._last[i, 0]) if scalar else self._last[i].copy()
            f.restore(
                FilterState(
                    s=self._s[i], P=self._P[i], last_v_input=last,
                    skipped_updates=int(self.skipped_updates[i]),
                )
            )  # fmt: skip
