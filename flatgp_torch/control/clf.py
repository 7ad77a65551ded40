r"""The control Lyapunov function of a flat system's integrator chain, from the Riccati equation.

In flat coordinates the tracking error :math:`e = z - z_{ref}` of an order-:math:`n` flat system
obeys the integrator chain

.. math::

    \dot e = A e + B (v - v_{ref}), \qquad
    A = \begin{bmatrix} 0 & I_{n-1} \\ 0 & 0 \end{bmatrix}, \quad
    B = \begin{bmatrix} 0 \\ 1 \end{bmatrix},

with :math:`v = y^{(n)}` the flat input. For weights :math:`Q \succ 0`, :math:`R > 0`, the
stabilising solution :math:`P \succ 0` of the continuous algebraic Riccati equation

.. math::

    A^\top P + P A - P B R^{-1} B^\top P + Q = 0

gives the LQR gain :math:`K = R^{-1} B^\top P`, the nominal flat input
:math:`v_{nom} = v_{ref} - K e` (paper eq. (6)), and the CLF :math:`V(e) = e^\top P e`, which
certifies exponential tracking with :math:`\dot V \le -c_3 V`,

.. math::

    S = Q + K^\top R K, \qquad c_3 = \frac{\lambda_{min}(S)}{\lambda_{max}(P)} .

For any flat input :math:`v` the Riccati equation gives the identity used by the stability
filter (paper Sec. IV-B), with :math:`w = e^\top P B`:

.. math::

    \dot V = 2 e^\top P \bigl(A e + B (v - v_{ref})\bigr) = -e^\top S e + 2 w (v - v_{nom}),

so the decrease condition :math:`\dot V \le -c_3 V` (paper eq. (7)) reads
:math:`2 w (v - v_{nom}) \le h` with :math:`h = e^\top (S - c_3 P) e`.

Example:
    >>> clf = lqr_clf(3, Q=[20.0, 15.0, 5.0], R=0.1)
    >>> e = np.array([0.1, -0.2, 0.05])
    >>> v = clf.v_nominal(e, v_ref=0.0)
    >>> bool(clf.decrease_holds(e, clf.A @ e + clf.B[:, 0] * v))
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

__all__ = ["ClfDesign", "ClfTerms", "integrator_chain", "lqr_clf"]

FloatArray = NDArray[np.float64]


class ClfTerms(NamedTuple):
    r"""What the CLF says about one tracking error :math:`e = z - z_{ref}`, the per-step value.

    ``v_nom`` :math:`= v_{ref} - K e` (the outer loop's desired flat input, paper eq. (6)),
    ``w`` :math:`= e^\top P B` and ``h`` :math:`= e^\top (S - c_3 P) e` of the filter
    condition (16); all Python floats.
    """

    e: FloatArray
    v_nom: float
    w: float
    h: float


def integrator_chain(n: int) -> tuple[FloatArray, FloatArray]:
    r"""Return :math:`(A, B)` of the order-``n`` integrator chain, shapes ``(n, n)`` and ``(n, 1)``."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer (the flat order), got {n!r}")
    a = np.eye(n, k=1)
    b = np.zeros((n, 1))
    b[-1, 0] = 1.0
    return a, b


@dataclass(frozen=True, eq=False)
class ClfDesign:
    r"""LQR gain and CLF :math:`V(e) = e^\top P e` for the order-:math:`n` integrator chain.

    All error arguments are arrays of shape ``(..., n)`` (a single error or a batch); the methods
    return one value per error, shape ``(...)``.

    Attributes:
        A: ``(n, n)`` integrator chain.
        B: ``(n, 1)`` input matrix.
        Q: ``(n, n)`` state weight, symmetric positive definite.
        R: ``(1, 1)`` input weight, positive.
        K: ``(1, n)`` LQR gain :math:`R^{-1} B^\top P`.
        P: ``(n, n)`` stabilising solution of the Riccati equation.
        S: ``(n, n)`` :math:`Q + K^\top R K`.
        c3: decay rate :math:`\lambda_{min}(S) / \lambda_{max}(P)` of the CLF condition.

    :attr:`PB` and :attr:`H` (the data of :math:`w` and :math:`h`) are computed once, on first use.
    """

    A: FloatArray
    B: FloatArray
    Q: FloatArray
    R: FloatArray
    K: FloatArray
    P: FloatArray
    S: FloatArray
    c3: float

    @property
    def n(self) -> int:
        """Flat order (length of the flat state)."""
        return self.A.shape[0]

    def _errors(self, e: ArrayLike, name: str = "e") -> FloatArray:
        e = np.asarray(e, dtype=np.float64)
        if e.ndim == 0 or e.shape[-1] != self.n:
            raise ValueError(f"{name} must have shape (..., {self.n}), got {e.shape}")
        return e

    def error(self, z: ArrayLike, z_ref: ArrayLike) -> FloatArray:
        r"""Tracking error :math:`e = z - z_{ref}`, shape ``(..., n)``."""
        return self._errors(z, "z") - self._errors(z_ref, "z_ref")

    def lyapunov(self, e: ArrayLike) -> FloatArray:
        r""":math:`V(e) = e^\top P e`."""
        e = self._errors(e)
        return np.einsum("...i,ij,...j->...", e, self.P, e)

    @cached_property
    def PB(self) -> FloatArray:
        r""":math:`P B` as an ``(n,)`` vector, so that :math:`w = e^\top P B` is ``e @ PB``."""
        return _read_only(self.P @ self.B[:, 0])

    @cached_property
    def H(self) -> FloatArray:
        r"""``(n, n)`` :math:`H = S - c_3 P`, so that :math:`h = e^\top H e`; PSD by the choice of :math:`c_3`."""
        return _read_only(self.S - self.c3 * self.P)

    @cached_property
    def _step_gains(self) -> FloatArray:
        r"""``(2, n)`` rows :math:`K` and :math:`(P B)^\top`: one product gives :math:`K e` and :math:`w`."""
        return _read_only(np.vstack([self.K[0], self.PB]))

    def w(self, e: ArrayLike) -> FloatArray:
        r""":math:`w = e^\top P B`, the sensitivity of :math:`\dot V / 2` to the flat input."""
        return self._errors(e) @ self.PB

    def h(self, e: ArrayLike) -> FloatArray:
        r""":math:`h = e^\top (S - c_3 P) e`, the right-hand side of the filter condition (16)."""
        e = self._errors(e)
        return np.einsum("...i,ij,...j->...", e, self.H, e)

    def terms(self, e: FloatArray, v_ref: float) -> ClfTerms:
        r"""The per-step :class:`ClfTerms` of one error, as Python floats: the controllers' path.

        Equal to :meth:`v_nominal`, :meth:`w` and :meth:`h` of a single error, with two BLAS
        products and no validation: ``e`` must be a float64 array of shape ``(n,)``.
        """
        k_e, w = (self._step_gains @ e).tolist()
        return ClfTerms._make((e, float(v_ref) - k_e, w, float(self.H.dot(e).dot(e))))

    def v_nominal(self, e: ArrayLike, v_ref: ArrayLike) -> FloatArray:
        r"""Nominal flat input :math:`v_{nom} = v_{ref} - K e` (paper eq. (6))."""
        return np.asarray(v_ref, dtype=np.float64) - self._errors(e) @ self.K[0]

    def decrease_holds(
        self, e: ArrayLike, e_dot: ArrayLike, tol: float = 0.0, rtol: float = 0.0
    ) -> NDArray[np.bool_]:
        r"""Whether the CLF decrease condition (paper eq. (7)) holds, up to a tolerance.

        ``e_dot`` is the error derivative, e.g. :math:`A e + B (v - v_{ref})` for the true flat
        input :math:`v`. With :math:`\dot V = 2 e^\top P \dot e` and :math:`V = e^\top P e`,

        .. math::

            \dot V \le -c_3 V + \mathrm{tol} + \mathrm{rtol}\,\bigl(|\dot V| + c_3 V\bigr),

        an absolute tolerance ``tol`` and one ``rtol`` relative to the size of both sides
        (for values computed in floating point from large errors).

        Raises:
            ValueError: ``tol`` or ``rtol`` negative or not finite.
        """
        for name, value in (("tol", tol), ("rtol", rtol)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        e = self._errors(e)
        e_dot = self._errors(e_dot, "e_dot")
        v_dot = 2.0 * np.einsum("...i,ij,...j->...", e, self.P, e_dot)
        decay = self.c3 * self.lyapunov(e)
        return v_dot <= -decay + tol + rtol * (np.abs(v_dot) + decay)


def _state_weight(Q: ArrayLike, n: int) -> FloatArray:
    q = np.asarray(Q, dtype=np.float64)
    if q.shape == (n,):
        q = np.diag(q)
    if q.shape != (n, n):
        raise ValueError(f"Q must be ({n}, {n}) or a length-{n} diagonal, got shape {q.shape}")
    if not np.all(np.isfinite(q)) or not np.allclose(q, q.T, rtol=1e-12, atol=0.0):
        raise ValueError("Q must be finite and symmetric")
    if np.linalg.eigvalsh(q)[0] <= 0.0:
        raise ValueError(
            f"Q must be positive definite, its eigenvalues are {np.linalg.eigvalsh(q)}"
        )
    return q


def _input_weight(R: Any) -> FloatArray:
    r = np.asarray(R, dtype=np.float64)
    if r.size != 1 or r.ndim > 2:
        raise ValueError(f"R must be a positive scalar (one input), got shape {r.shape}")
    if not np.isfinite(r.item()) or r.item() <= 0.0:
        raise ValueError(f"R must be positive and finite, got {r.item()}")
    return r.reshape(1, 1)


def lqr_clf(n: int, Q: ArrayLike, R: float | ArrayLike) -> ClfDesign:
    r"""Design the LQR gain and CLF of the order-``n`` integrator chain.

    Args:
        n: flat order (length of :math:`z`).
        Q: ``(n, n)`` symmetric positive definite state weight, or its length-``n`` diagonal.
        R: positive input weight (scalar or ``(1, 1)``).

    Returns:
        The :class:`ClfDesign` with :math:`P` from :func:`scipy.linalg.solve_continuous_are`.
    """
    a, b = integrator_chain(n)
    q = _state_weight(Q, n)
    r = _input_weight(R)
    p = scipy.linalg.solve_continuous_are(a, b, q, r)
    p = 0.5 * (p + p.T)
    k = np.linalg.solve(r, b.T @ p)
    s = q + k.T @ r @ k
    c3 = float(np.linalg.eigvalsh(s)[0] / np.linalg.eigvalsh(p)[-1])
    for matrix in (a, b, q, r, k, p, s):
        _read_only(matrix)
    return ClfDesign(A=a, B=b, Q=q, R=r, K=k, P=p, S=s, c3=c3)


def _read_only(matrix: FloatArray) -> FloatArray:
    """``matrix``, made read-only in place."""
    matrix.setflags(write=False)
    return matrix
