r"""Extended Kalman filtering and RTS smoothing of the flat state and the flat input.

The filter estimates the flat state augmented with the flat input,
:math:`s = [z, v] = [y, \dot y, \dots, y^{(n-1)}, y^{(n)}] \in \mathbb{R}^{n+1}`, from the
measurements :math:`y_k = h(s_k) + \eta_k`, :math:`\eta_k \sim \mathcal N(0, R)` of a
:class:`~flatgp_torch.sensors.Sensor`. The estimate of :math:`v` is the training target of the
GP, so the filter never uses a model of :math:`\psi(z, u)`: :math:`s` is an integrator chain of
order :math:`n + 1` driven by continuous white noise :math:`w` of spectral density :math:`q` on
:math:`\dot v`,

.. math::

    \dot s = A s + e_{n} w, \qquad A_{ij} = \delta_{i+1, j}, \qquad
    \mathbb E[w(t) w(\tau)] = q\, \delta(t - \tau),

discretised exactly over the step :math:`\Delta t` (:func:`transition_matrix`,
:func:`process_noise_covariance`).

Nominal process input. With the nominal model's prediction :math:`\nu_k` of the flat input
over :math:`[t_k, t_{k+1})` (e.g. :math:`\hat\alpha(\hat z_k) + \hat\beta(\hat z_k) u_k`), the
filter models the *residual* :math:`r = v - \nu` as the integrated white noise instead of
:math:`v`, with :math:`\nu` held piecewise constant: at each control step the predicted
:math:`v` moves by the change of the nominal prediction,

.. math::

    s_{k+1|k} = F\,\bigl(s_{k|k} + e_n (\nu_k - \nu_{k-1})\bigr), \qquad
    \nu_k - \nu_{k-1} =
    \underbrace{\hat\psi(\hat z_k, u_k) - \hat\psi(\hat z_k, u_{k-1})}_{\text{jump at } t_k}
    + \underbrace{\hat\psi(\hat z_k, u_{k-1}) - \hat\psi(\hat z_{k-1}, u_{k-1})}
      _{\text{drift over } [t_{k-1}, t_k]},

the nominal model's jump of :math:`v` at the input change *plus* its drift of :math:`v` along
the estimated flat state over the previous step (which the integrator chain has already
partly extrapolated). The filter then only has to track the model error :math:`r`; this pays
off when the nominal model is accurate, its jumps of :math:`v` at input changes then being
nearly the true ones.
The state's :math:`v` is always :math:`v(t_k^-)`, the flat input under the input applied over
the step that ended at :math:`t_k` -- what :func:`flatgp_torch.simulation.simulate` measures;
the first input after :meth:`FlatStateEKF.reset` causes no jump.

**Several flat outputs.** With orders :math:`(n_1, \dots, n_p)` the filter state is
:math:`s = [z, v]` with the stacked chains :math:`z = [y_1, \dots, y_1^{(n_1 - 1)}, \dots, y_p,
\dots, y_p^{(n_p - 1)}]` (length :math:`n = \sum_i n_i`) followed by
:math:`v = (y_1^{(n_1)}, \dots, y_p^{(n_p)})`. Each output is its own integrator chain of order
:math:`n_i + 1`, :math:`c_i = [y_i, \dots, y_i^{(n_i - 1)}, v_i]`, driven by independent white
noise of density :math:`q_i`; in the chain order :math:`c = [c_1, \dots, c_p] = \Pi s` the
one-step model is block diagonal,

.. math::

    F_c = \operatorname{blkdiag}(F_{n_1}, \dots, F_{n_p}), \qquad
    Q_c = \operatorname{blkdiag}(Q_{n_1}(q_1), \dots, Q_{n_p}(q_p)), \qquad
    F = \Pi^\top F_c \Pi, \quad Q = \Pi^\top Q_c \Pi,

with the single-chain :func:`transition_matrix` and :func:`process_noise_covariance`, and the
nominal input's jumps enter every :math:`v_i` as above, :math:`s_{k+1|k} = F (s_{k|k} +
E (\nu_k - \nu_{k-1}))`, :math:`E` the columns of the identity at the :math:`v` entries. For
one output (an int order or a 1-tuple) :math:`\Pi = I` and everything is the scalar filter.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray

from flatgp_torch.flat_chains import (
    block_model,
    chain_permutation,
    check_orders,
    check_positive,
    process_noise_covariance,
    transition_matrix,
)

if TYPE_CHECKING:
    from flatgp_torch.sensors import Sensor
    from flatgp_torch.systems import FlatSystem

__all__ = [
    "FilterResult",
    "FilterState",
    "FlatEstimate",
    "FlatStateEKF",
    "chain_permutation",
    "process_noise_covariance",
    "rts_smooth",
    "transition_matrix",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FlatEstimate:
    """Means ``s`` (T, n + p) and covariances ``P`` (T, n + p, n + p) of the flat state and input
    (``p = num_outputs``, 1 by default)."""

    s: FloatArray
    P: FloatArray
    num_outputs: int = field(default=1, kw_only=True)

    @property
    def z(self) -> FloatArray:
        """Flat state estimates, (T, n)."""
        return self.s[:, : -self.num_outputs]

    @property
    def v(self) -> FloatArray:
        """Flat input estimates, (T,) for one output, (T, p) for several."""
        return self.s[:, -1] if self.num_outputs == 1 else self.s[:, -self.num_outputs :]

    @property
    def std(self) -> FloatArray:
        """Marginal standard deviations, (T, n + p)."""
        return np.sqrt(np.diagonal(self.P, axis1=1, axis2=2))


@dataclass(frozen=True)
class FilterResult(FlatEstimate):
    """Output of :meth:`FlatStateEKF.run`, everything needed by :func:`rts_smooth`.

    ``s``/``P`` are the filtered (posterior) moments at each sample, ``s_pred``/``P_pred`` the
    predicted (prior) moments before the update at that sample (index 0: the initial prior),
    ``F[k]`` the transition from sample ``k - 1`` to ``k`` (``F[0]`` = identity, unused), and
    ``updated[k]`` whether at least one measurement channel was used at sample ``k``.
    """

    s_pred: FloatArray
    P_pred: FloatArray
    F: FloatArray
    updated: NDArray[np.bool_]


@dataclass(frozen=True)
class FilterState:
    """What a :class:`FlatStateEKF` carries from one step to the next (:attr:`FlatStateEKF.state`).

    ``s`` (n + p,) and ``P`` (n + p, n + p) are the current moments, ``last_v_input`` the nominal
    input of the last :meth:`~FlatStateEKF.predict` (``None`` before the first), and
    ``skipped_updates`` the count since the last reset.
    """

    s: FloatArray
    P: FloatArray
    last_v_input: float | FloatArray | None
    skipped_updates: int


class FlatStateEKF:
    r"""EKF over :math:`s = [z, v]` on integrator chains, with any (nonlinear) sensor.

    Built on :class:`filterpy.kalman.ExtendedKalmanFilter` (composition); see the module
    docstring for the process model and how the nominal input ``v_input`` enters. The update
    linearises ``sensor.h`` at the predicted mean (its ``jacobian``); NaN channels of a
    measurement are left out, an all-NaN (dropped) sample skips the update. In the closed loop of
    :func:`~flatgp_torch.simulation.simulate` the filter is stepped as a row of a
    :class:`~flatgp_torch.batch_estimation.BatchFlatStateEKF` (the same equations) and left in
    its final state (:attr:`state`, :meth:`restore`).

    Args:
        n: flat order (length of :math:`z`); the filter state has ``n + 1`` entries. Or the
            orders :math:`(n_1, \dots, n_p)` of ``p`` flat outputs: ``n + p`` entries
            (module docstring); :attr:`n` is then :math:`\sum_i n_i`.
        dt: time between two predictions (the control/sampling period) [s].
        sensor: measurement model with ``dim`` (k), ``h(s) -> (k,)``,
            ``jacobian(s) -> (k, n + p)`` and ``noise_std`` (k,), all > 0;
            :math:`R = \operatorname{diag}(\sigma^2)`.
        process_noise: spectral density :math:`q` of the white noise on :math:`\dot v` (on
            :math:`\dot r` with a nominal input); one value for every output or one per output.
        s0: initial mean (default zeros).
        P0: initial covariance (default identity), also the default of :meth:`reset`.

    Example:
        >>> from flatgp_torch.sensors import FlatStateSensor
        >>> ekf = FlatStateEKF(3, 0.01, FlatStateSensor([0], 1e-3, n=3), process_noise=10.0)
        >>> ekf.predict()
        >>> ekf.update(np.array([0.02]))
        True
        >>> ekf.s.shape, ekf.P.shape
        ((4,), (4, 4))
    """

    def __init__(
        self,
        n: int | Sequence[int],
        dt: float,
        sensor: Sensor,
        *,
        process_noise: float | Sequence[float],
        s0: ArrayLike | None = None,
        P0: ArrayLike | None = None,
    ) -> None:
        self.flat_orders = check_orders(n)
        self.num_outputs = len(self.flat_orders)
        self.n = sum(self.flat_orders)
        self.dt = check_positive("dt", dt)
        if isinstance(process_noise, Sequence):
            if len(process_noise) != self.num_outputs:
                raise ValueError(
                    f"process_noise must be one value or {self.num_outputs} (one per output), "
                    f"got {process_noise!r}"
                )
            densities = [check_positive("process_noise", q) for q in process_noise]
            self.process_noise: float | tuple[float, ...] = tuple(densities)
        else:
            self.process_noise = check_positive("process_noise", process_noise)
            densities = [self.process_noise] * self.num_outputs
        self.sensor = sensor
        noise_std = np.asarray(sensor.noise_std, dtype=np.float64).reshape(-1)
        if noise_std.shape != (sensor.dim,) or not np.all(np.isfinite(noise_std) & (noise_std > 0)):
            raise ValueError(
                f"sensor.noise_std must be {sensor.dim} positive finite values, got {noise_std!r}"
            )
        self.dim = self.n + self.num_outputs
        self._kf = ExtendedKalmanFilter(dim_x=self.dim, dim_z=sensor.dim)
        if self.num_outputs == 1:
            self._kf.F = transition_matrix(self.n, self.dt)
            self._kf.Q = process_noise_covariance(self.n, self.dt, densities[0])
        else:
            self._kf.F, self._kf.Q = block_model(self.flat_orders, self.dt, np.array(densities))
        # A jump of v at the start of the step, propagated: B = F E (the columns of F at v).
        self._kf.B = self._kf.F[:, self.n :].copy()
        self._kf.R = np.diag(noise_std**2)
        self.skipped_updates = 0
        self._last_v_input: float | FloatArray | None = None
        self._P0 = np.eye(self.dim)
        self.reset(np.zeros(self.dim) if s0 is None else s0, P0)
        self._P0 = self.P

    @property
    def F(self) -> FloatArray:
        """Transition matrix of one step, (n + p, n + p) (a copy)."""
        return self._kf.F.copy()

    @property
    def Q(self) -> FloatArray:
        """Process noise covariance of one step, (n + p, n + p) (a copy)."""
        return self._kf.Q.copy()

    @property
    def R(self) -> FloatArray:
        """Measurement noise covariance, (k, k) (a copy)."""
        return self._kf.R.copy()

    @property
    def s(self) -> FloatArray:
        """Current mean of :math:`[z, v]`, (n + p,) (a copy)."""
        return self._kf.x[:, 0].copy()

    @property
    def z(self) -> FloatArray:
        """Current mean of the flat state, (n,)."""
        return self._kf.x[: self.n, 0].copy()

    @property
    def v(self) -> float | FloatArray:
        """Current mean of the flat input: a float for one output, (p,) for several."""
        if self.num_outputs == 1:
            return float(self._kf.x[-1, 0])
        return self._kf.x[self.n :, 0].copy()

    @property
    def P(self) -> FloatArray:
        """Current covariance, (n + p, n + p) (a copy)."""
        return self._kf.P.copy()

    def reset(self, s0: ArrayLike, P0: ArrayLike | None = None) -> None:
        """Restart from mean ``s0`` (n + p,) and covariance ``P0`` (default: the constructor's).

        Also forgets the last nominal input and zeroes ``skipped_updates``.
        """
        mean = np.asarray(s0, dtype=np.float64)
        if mean.shape != (self.dim,) or not np.all(np.isfinite(mean)):
            raise ValueError(f"s0 must be {self.dim} finite values, got shape {mean.shape}")
        cov = self._P0 if P0 is None else np.asarray(P0, dtype=np.float64)
        if cov.shape != (self.dim, self.dim) or not np.all(np.isfinite(cov)):
            raise ValueError(f"P0 must be a finite ({self.dim}, {self.dim}) array")
        if not np.allclose(cov, cov.T) or np.linalg.eigvalsh(cov)[0] < 0.0:
            raise ValueError("P0 must be symmetric positive semi-definite")
        self._set_moments(mean, 0.5 * (cov + cov.T))
        self._last_v_input = None
        self.skipped_updates = 0

    @property
    def state(self) -> FilterState:
        """A snapshot of the filter (copies), for :meth:`restore`."""
        last = self._last_v_input
        return FilterState(
            s=self.s,
            P=self.P,
            last_v_input=last.copy() if isinstance(last, np.ndarray) else last,
            skipped_updates=self.skipped_updates,
        )

    def restore(self, state: FilterState) -> None:
        """Continue from ``state`` (e.g. one stepped by
        :class:`~flatgp_torch.batch_estimation.BatchFlatStateEKF`), as if this filter had made
        those steps itself."""
        mean = np.array(state.s, dtype=np.float64)
        cov = np.array(state.P, dtype=np.float64)
        if mean.shape != (self.dim,) or cov.shape != (self.dim, self.dim):
            raise ValueError(
                f"state must hold s ({self.dim},) and P ({self.dim}, {self.dim}), "
                f"got {mean.shape} and {cov.shape}"
            )
        self._set_moments(mean, cov)
        last = state.last_v_input
        self._last_v_input = (
            np.array(last, dtype=np.float64) if isinstance(last, np.ndarray) else last
        )
        self.skipped_updates = int(state.skipped_updates)

    def _set_moments(self, mean: FloatArray, cov: FloatArray) -> None:
        """Set the mean and covariance, as prior and posterior alike (a fresh start)."""
        self._kf.x = mean.reshape(self.dim, 1).copy()
        self._kf.P = cov.copy()
        self._kf.x_prior, self._kf.P_prior = self._kf.x.copy(), self._kf.P.copy()
        self._kf.x_post, self._kf.P_post = self._kf.x.copy(), self._kf.P.copy()

    def predict(self, v_input: float | ArrayLike | None = None) -> None:
        r"""Propagate over ``dt``: :math:`s \leftarrow F(s + E \Delta\nu)`, :math:`P \leftarrow FPF^\top + Q`.

        ``v_input`` is the nominal model's flat input :math:`\nu_k` over the coming step (a
        float, or ``(p,)`` for several outputs); :math:`\Delta\nu = \nu_k - \nu_{k-1}` (0 for
        the first input or ``None``).
        """
        if self.num_outputs > 1:
            self._predict_vector(v_input)
            return
        jump = 0.0
        if v_input is not None:
            nu = float(v_input)
            if not math.isfinite(nu):
                raise ValueError(f"v_input must be finite, got {v_input!r}")
            if self._last_v_input is not None:
                jump = nu - self._last_v_input
            self._last_v_input = nu
        # filterpy's predict is the linear x = F x + B u, exact for the integrator chain.
        self._kf.predict(u=jump)
        self._kf.P = 0.5 * (self._kf.P + self._kf.P.T)
        self._kf.P_prior = self._kf.P.copy()
        assert self._kf.x.shape == (self.dim, 1)

    def _predict_vector(self, v_input: ArrayLike | None) -> None:
        """:meth:`predict` for ``p > 1`` outputs: the jump is a ``(p, 1)`` column."""
        jump = np.zeros((self.num_outputs, 1))
        if v_input is not None:
            nu = np.array(v_input, dtype=np.float64).reshape(-1)
            if nu.shape != (self.num_outputs,) or not np.all(np.isfinite(nu)):
                raise ValueError(
                    f"v_input must be {self.num_outputs} finite values, got {v_input!r}"
                )
            if self._last_v_input is not None:
                jump[:, 0] = nu - self._last_v_input
            self._last_v_input = nu
        self._kf.predict(u=jump)
        self._kf.P = 0.5 * (self._kf.P + self._kf.P.T)
        self._kf.P_prior = self._kf.P.copy()
        assert self._kf.x.shape == (self.dim, 1)

    def update(self, y: ArrayLike | None) -> bool:
        """Correct with measurement ``y`` (k,); NaN channels are left out of the update.

        Returns ``False`` (and increments ``skipped_updates``) when ``y`` is ``None`` or every
        channel is NaN.
        """
        if y is None:
            return self._skip()
        meas = np.asarray(y, dtype=np.float64).reshape(-1)
        if meas.shape != (self.sensor.dim,):
            raise ValueError(f"y must have shape ({self.sensor.dim},), got {np.shape(y)}")
        valid = np.isfinite(meas)
        if not valid.any():
            return self._skip()

        def measure(x: FloatArray) -> FloatArray:
            h = np.asarray(self.sensor.h(x[:, 0]), dtype=np.float64).reshape(-1)
            assert h.shape == (self.sensor.dim,), f"sensor.h returned shape {h.shape}"
            return h[valid].reshape(-1, 1)

        def jacobian(x: FloatArray) -> FloatArray:
            H = np.asarray(self.sensor.jacobian(x[:, 0]), dtype=np.float64)
            assert H.shape == (self.sensor.dim, self.dim), f"sensor.jacobian gave {H.shape}"
            return H[valid]

        # filterpy's update uses the Joseph form P = (I - KH) P (I - KH)^T + K R K^T: it is a
        # sum of PSD terms, so P stays symmetric PSD under round-off and for the slightly
        # suboptimal gain of a linearised (EKF) update, where P - KHP can lose definiteness.
        self._kf.update(
            meas[valid].reshape(-1, 1), jacobian, measure, R=self._kf.R[np.ix_(valid, valid)]
        )
        self._kf.P = 0.5 * (self._kf.P + self._kf.P.T)
        self._kf.P_post = self._kf.P.copy()
        assert self._kf.x.shape == (self.dim, 1)
        return True

    def _skip(self) -> bool:
        self.skipped_updates += 1
        self._kf.x_post, self._kf.P_post = self._kf.x.copy(), self._kf.P.copy()
        return False

    def run(
        self,
        measurements: ArrayLike,
        v_inputs: ArrayLike | None = None,
        *,
        process_model: FlatSystem | None = None,
        inputs: ArrayLike | None = None,
    ) -> FilterResult:
        r"""Filter a whole record from the current state (the prior at sample 0).

        Sample 0 is only updated; every later sample is predicted, then updated.
        ``measurements`` is (T, k) (NaN = missing). The nominal flat input :math:`\nu_k` over
        :math:`[t_k, t_{k+1})` (see the module docstring) is either given, ``v_inputs`` (T,)
        (the last entry is not used), or computed from the filter's own estimate as
        :math:`\nu_k = \hat\psi(\hat z_{k|k}, u_k)` of ``process_model`` with the applied
        ``inputs`` (T,) -- what :func:`~flatgp_torch.simulation.simulate` does online. With
        ``p > 1`` outputs ``v_inputs`` is (T, p); with ``m > 1`` inputs ``inputs`` is (T, m).
        """
        ys = np.asarray(measurements, dtype=np.float64)
        if ys.ndim != 2 or ys.shape[1] != self.sensor.dim or ys.shape[0] < 1:
            raise ValueError(f"measurements must have shape (T, {self.sensor.dim}), got {ys.shape}")
        steps = ys.shape[0]
        if (process_model is None) != (inputs is None):
            raise ValueError("process_model and inputs must be given together")
        if process_model is not None and v_inputs is not None:
            raise ValueError("pass either v_inputs or process_model and inputs, not both")
        nus = None
        if v_inputs is not None:
            nus = np.asarray(v_inputs, dtype=np.float64)
            expected = (steps,) if self.num_outputs == 1 else (steps, self.num_outputs)
            if nus.shape != expected:
                raise ValueError(f"v_inputs must have shape {expected}, got {nus.shape}")
        us = None
        if inputs is not None:
            us = np.asarray(inputs, dtype=np.float64)
            m = getattr(process_model, "num_inputs", 1)
            expected = (steps,) if m == 1 else (steps, m)
            if us.shape != expected:
                raise ValueError(f"inputs must have shape {expected}, got {us.shape}")
        s = np.empty((steps, self.dim))
        P = np.empty((steps, self.dim, self.dim))
        s_pred, P_pred = np.empty_like(s), np.empty_like(P)
        F = np.broadcast_to(self.F, (steps, self.dim, self.dim)).copy()
        F[0] = np.eye(self.dim)
        updated = np.empty(steps, dtype=bool)
        nu: float | FloatArray | None = None
        scalar = self.num_outputs == 1
        for k in range(steps):
            if k > 0:
                self.predict(nu)
            s_pred[k], P_pred[k] = self.s, self.P
            updated[k] = self.update(ys[k])
            s[k], P[k] = self.s, self.P
            if nus is not None:
                nu = float(nus[k]) if scalar else nus[k]
            elif process_model is not None:
                flat_input = process_model.flat_input(self.z, us[k])
                nu = float(flat_input) if scalar else np.asarray(flat_input, dtype=np.float64)
        return FilterResult(
            s=s, P=P, s_pred=s_pred, P_pred=P_pred, F=F, updated=updated,
            num_outputs=self.num_outputs,
        )  # fmt: skip


def rts_smooth(result: FilterResult) -> FlatEstimate:
    r"""Rauch-Tung-Striebel smoothing of a :class:`FilterResult` (offline, backwards pass).

    .. math::

        C_k = P_{k|k} F_{k+1}^\top P_{k+1|k}^{-1}, \quad
        s_{k|T} = s_{k|k} + C_k (s_{k+1|T} - s_{k+1|k}), \quad
        P_{k|T} = P_{k|k} + C_k (P_{k+1|T} - P_{k+1|k}) C_k^\top.

    It uses the stored predictions :math:`s_{k+1|k}`, so it is exact with a nominal input
    (filterpy's ``rts_smoother`` recomputes them as :math:`F s_{k|k}` and would not be).
    """
    s, P = result.s.copy(), result.P.copy()
    for k in range(s.shape[0] - 2, -1, -1):
        # C_k^T = P_{k+1|k}^{-1} F_{k+1} P_{k|k}  (P_{k+1|k} and P_{k|k} symmetric)
        gain = np.linalg.solve(result.P_pred[k + 1], result.F[k + 1] @ result.P[k]).T
        s[k] = result.s[k] + gain @ (s[k + 1] - result.s_pred[k + 1])
        cov = result.P[k] + gain @ (P[k + 1] - result.P_pred[k + 1]) @ gain.T
        P[k] = 0.5 * (cov + cov.T)
    return FlatEstimate(s=s, P=P, num_outputs=result.num_outputs)
