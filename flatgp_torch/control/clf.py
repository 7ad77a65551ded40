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

**Several flat outputs.** With :math:`p` outputs of orders :math:`(n_1, \dots, n_p)` the error
stacks the chains, :math:`e = [e_1, \dots, e_p]` (length :math:`n = \sum_i n_i`), and the
dynamics are block diagonal,

.. math::

    A = \operatorname{blkdiag}(A_{n_1}, \dots, A_{n_p}) \in \mathbb R^{n \times n}, \qquad
    B = \operatorname{blkdiag}(b_{n_1}, \dots, b_{n_p}) \in \mathbb R^{n \times p},

with :math:`v \in \mathbb R^p` and :math:`R \in \mathbb R^{p \times p}` (a scalar or a diagonal
of length :math:`p`). The same Riccati equation, gain :math:`K = R^{-1} B^\top P \in
\mathbb R^{p \times n}`, :math:`S` and :math:`c_3` hold verbatim, and with :math:`w = B^\top P e
\in \mathbb R^p` the identity becomes

.. math::

    \dot V = -e^\top S e + 2\, w \cdot (v - v_{nom}), \qquad v_{nom} = v_{ref} - K e .

The Riccati equation is solved for the whole system; with a block-diagonal :math:`Q` and a
diagonal :math:`R` its solution is block diagonal, the SISO design of each output.

Example:
    >>> clf = lqr_clf(3, Q=[20.0, 15.0, 5.0], R=0.1)
    >>> e = np.array([0.1, -0.2, 0.05])
    >>> v = clf.v_nominal(e, v_ref=0.0)
    >>> bool(clf.decrease_holds(e, clf.A @ e + clf.B[:, 0] * v))
    True
"""

from __future__ import annotations

import math
from collections.abc import Sequence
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
    ``w`` :math:`= B^\top P e` and ``h`` :math:`= e^\top (S - c_3 P) e` of the filter
    condition (16); Python floats for one flat output, ``v_nom`` and ``w`` arrays of shape
    ``(p,)`` for :math:`p > 1` (``h`` is always a float).
    """

    e: FloatArray
    v_nom: float | FloatArray
    w: float | FloatArray
    h: float


def integrator_chain(n: int | Sequence[int]) -> tuple[FloatArray, FloatArray]:
    r"""Return :math:`(A, B)` of the order-``n`` integrator chain, shapes ``(n, n)`` and ``(n, 1)``.

    For a sequence of orders :math:`(n_1, \dots, n_p)`, the block-diagonal chains of the module
    docstring, shapes ``(n, n)`` and ``(n, p)`` with :math:`n = \sum_i n_i`.
    """
    orders = _orders(n)
    size = sum(orders)
    a = np.zeros((size, size))
    b = np.zeros((size, len(orders)))
    start = 0
    for output, order in enumerate(orders):
        a[start : start + order, start : start + order] = np.eye(order, k=1)
        b[start + order - 1, output] = 1.0
        start += order
    return a, b


def _orders(n: int | Sequence[int]) -> tuple[int, ...]:
    """``n`` as the tuple of flat orders (one int: one output)."""
    orders = (n,) if not isinstance(n, Sequence) else tuple(n)
    if not orders or any(
        isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1 for k in orders
    ):
        raise ValueError(
            f"n must be a positive integer (the flat order) or a non-empty sequence of them, got {n!r}"
        )
    return tuple(int(k) for k in orders)


@dataclass(frozen=True, eq=False)
class ClfDesign:
    r"""LQR gain and CLF :math:`V(e) = e^\top P e` for the (block-diagonal) integrator chains.

    All error arguments are arrays of shape ``(..., n)`` (a single error or a batch); the methods
    return one value per error, shape ``(...)`` (``(..., p)`` for the flat-input-sized values
    :meth:`w` and :meth:`v_nominal` of :math:`p > 1` outputs).

    Attributes:
        A: ``(n, n)`` integrator chain(s).
        B: ``(n, p)`` input matrix.
        Q: ``(n, n)`` state weight, symmetric positive definite.
        R: ``(p, p)`` input weight, symmetric positive definite.
        K: ``(p, n)`` LQR gain :math:`R^{-1} B^\top P`.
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

    @property
    def p(self) -> int:
        """Number of flat outputs (length of the flat input)."""
        return self.B.shape[1]

    @cached_property
    def flat_orders(self) -> tuple[int, ...]:
        r"""The orders :math:`(n_1, \dots, n_p)` of the chains, read from where :math:`B` has its ones."""
        ends = np.argmax(self.B, axis=0) + 1
        return tuple(np.diff(np.concatenate([[0], ends])).tolist())

    @property
    def reference_orders(self) -> int | tuple[int, ...]:
        """What ``Reference.flat(t, orders)`` takes: ``n`` for one output, else :attr:`flat_orders`."""
        return self.n if self.p == 1 else self.flat_orders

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
        r""":math:`P B` as an ``(n,)`` vector (``(n, p)`` for :math:`p > 1`), so that
        :math:`w = e^\top P B` is ``e @ PB``."""
        return _read_only(self.P @ self.B[:, 0] if self.p == 1 else self.P @ self.B)

    @cached_property
    def H(self) -> FloatArray:
        r"""``(n, n)`` :math:`H = S - c_3 P`, so that :math:`h = e^\top H e`; PSD by the choice of :math:`c_3`."""
        return _read_only(self.S - self.c3 * self.P)

    @cached_property
    def _step_gains(self) -> FloatArray:
        r"""``(2 p, n)`` rows :math:`K` and :math:`(P B)^\top`: one product gives :math:`K e` and :math:`w`."""
        return _read_only(np.vstack([self.K, self.PB.reshape(self.n, self.p).T]))

    def w(self, e: ArrayLike) -> FloatArray:
        r""":math:`w = B^\top P e`, the sensitivity of :math:`\dot V / 2` to the flat input."""
        return self._errors(e) @ self.PB

    def h(self, e: ArrayLike) -> FloatArray:
        r""":math:`h = e^\top (S - c_3 P) e`, the right-hand side of the filter condition (16)."""
        e = self._errors(e)
        return np.einsum("...i,ij,...j->...", e, self.H, e)

    def terms(self, e: FloatArray, v_ref: float) -> ClfTerms:
        r"""The per-step :class:`ClfTerms` of one error, as Python floats: the controllers' path.

        Equal to :meth:`v_nominal`, :meth:`w` and :meth:`h` of a single error, with two BLAS
        products and no validation: ``e`` must be a float64 array of shape ``(n,)`` (and
        ``v_ref`` of shape ``(p,)`` for :math:`p > 1`; then ``v_nom`` and ``w`` are ``(p,)``).
        """
        h = float(self.H.dot(e).dot(e))
        if self.p == 1:
            k_e, w = (self._step_gains @ e).tolist()
            return ClfTerms._make((e, float(v_ref) - k_e, w, h))
        k_e, w = np.split(self._step_gains @ e, 2)
        return ClfTerms._make((e, np.asarray(v_ref, dtype=np.float64) - k_e, w, h))

    def v_nominal(self, e: ArrayLike, v_ref: ArrayLike) -> FloatArray:
        r"""Nominal flat input :math:`v_{nom} = v_{ref} - K e` (paper eq. (6)); ``(..., p)`` for :math:`p > 1`."""
        gain = self.K[0] if self.p == 1 else self.K.T
        return np.asarray(v_ref, dtype=np.float64) - self._errors(e) @ gain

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


def _input_weight(R: Any, p: int) -> FloatArray:
    r = np.asarray(R, dtype=np.float64)
    if p == 1:
        if r.size != 1 or r.ndim > 2:
            raise ValueError(f"R must be a positive scalar (one input), got shape {r.shape}")
        if not np.isfinite(r.item()) or r.item() <= 0.0:
            raise ValueError(f"R must be positive and finite, got {r.item()}")
        return r.reshape(1, 1)
    if r.ndim == 0 or r.shape == (p,):
        r = np.diag(np.broadcast_to(r, (p,)))
    if r.shape != (p, p):
        raise ValueError(f"R must be a scalar, a length-{p} diagonal or ({p}, {p}), got {r.shape}")
    if not np.all(np.isfinite(r)) or not np.allclose(r, r.T, rtol=1e-12, atol=0.0):
        raise ValueError("R must be finite and symmetric")
    if np.linalg.eigvalsh(r)[0] <= 0.0:
        raise ValueError(
            f"R must be positive definite, its eigenvalues are {np.linalg.eigvalsh(r)}"
        )
    return r


def lqr_clf(n: int | Sequence[int], Q: ArrayLike, R: float | ArrayLike) -> ClfDesign:
    r"""Design the LQR gain and CLF of the order-``n`` integrator chain (or chains).

    Args:
        n: flat order (length of :math:`z`), or the orders :math:`(n_1, \dots, n_p)` of
            :math:`p` flat outputs (block-diagonal chains, module docstring); a length-1
            sequence is the same design as its int.
        Q: ``(n, n)`` symmetric positive definite state weight, or its length-``n`` diagonal
            (:math:`n = \sum_i n_i`).
        R: positive input weight (scalar or ``(1, 1)``); for :math:`p > 1` a scalar (the same
            for every output), a length-``p`` diagonal or a ``(p, p)`` SPD matrix.

    Returns:
        The :class:`ClfDesign` with :math:`P` from :func:`scipy.linalg.solve_continuous_are`.
    """
    orders = _orders(n)
    a, b = integrator_chain(orders)
    q = _state_weight(Q, a.shape[0])
    r = _input_weight(R, len(orders))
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
