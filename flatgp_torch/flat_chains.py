r"""The process model of the flat-state estimator: integrator chains discretised exactly.

One flat output of order :math:`n` with its flat input appended, :math:`c = [y, \dot y, \dots,
y^{(n-1)}, v]`, is the integrator chain of order :math:`n + 1` driven by white noise on
:math:`\dot v`; :func:`transition_matrix` and :func:`process_noise_covariance` discretise it
exactly over a step. Several outputs are independent chains, stacked by :func:`block_model` in
the order of :math:`s = [z, v]` that :mod:`flatgp_torch.estimation` uses
(:func:`chain_permutation`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "block_model",
    "chain_permutation",
    "check_order",
    "check_orders",
    "check_positive",
    "process_noise_covariance",
    "transition_matrix",
]

FloatArray = NDArray[np.float64]


def check_positive(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value


def check_order(n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n (flat order) must be an integer >= 1, got {n!r}")
    return int(n)


def check_orders(orders: int | Sequence[int]) -> tuple[int, ...]:
    """The flat orders as a tuple (one int: one output), each an integer >= 1."""
    if not isinstance(orders, Sequence):
        return (check_order(orders),)
    if not orders:
        raise ValueError("flat orders must be a non-empty sequence of integers >= 1, got ()")
    return tuple(check_order(order) for order in orders)


def chain_permutation(orders: Sequence[int]) -> NDArray[np.intp]:
    r""":math:`\Pi` as an index array: ``s[perm]`` is the chain order
    :math:`[y_1, \dots, y_1^{(n_1-1)}, v_1, \dots, y_p, \dots, y_p^{(n_p-1)}, v_p]` of
    :math:`s = [z, v]` (the identity for one output)."""
    n, perm, start = sum(orders), [], 0
    for output, order in enumerate(orders):
        perm.extend([*range(start, start + order), n + output])
        start += order
    return np.array(perm, dtype=np.intp)


def block_model(
    orders: tuple[int, ...], dt: float, densities: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``(F, Q)`` of the per-output chains in the order of ``s = [z, v]`` (module docstring)."""
    dim = sum(orders) + len(orders)
    f_c, q_c = np.zeros((dim, dim)), np.zeros((dim, dim))
    start = 0
    for order, density in zip(orders, densities.tolist(), strict=True):
        block = slice(start, start + order + 1)
        f_c[block, block] = transition_matrix(order, dt)
        q_c[block, block] = process_noise_covariance(order, dt, density)
        start += order + 1
    perm = chain_permutation(orders)
    f, q = np.empty_like(f_c), np.empty_like(q_c)
    f[np.ix_(perm, perm)] = f_c
    q[np.ix_(perm, perm)] = q_c
    return f, q


def transition_matrix(n: int, dt: float) -> FloatArray:
    r"""Exact transition matrix of the integrator chain of order ``n + 1`` over ``dt``.

    .. math::

        F = e^{A \Delta t}, \qquad F_{ij} = \frac{\Delta t^{\,j-i}}{(j-i)!} \ (j \ge i),
        \quad 0 \text{ otherwise}.

    Returns an ``(n + 1, n + 1)`` upper-triangular array.
    """
    dim = check_order(n) + 1
    dt = check_positive("dt", dt)
    lag = np.arange(dim)[None, :] - np.arange(dim)[:, None]  # lag[i, j] = j - i
    entries = np.array(
        [dt**p / math.factorial(p) if p >= 0 else 0.0 for p in lag.ravel()], dtype=np.float64
    )
    return entries.reshape(dim, dim)


def process_noise_covariance(n: int, dt: float, spectral_density: float) -> FloatArray:
    r"""Exact discretisation of white noise of density :math:`q` on the last derivative.

    .. math::

        Q = q \int_0^{\Delta t} e^{A\tau} e_n e_n^\top e^{A^\top \tau}\, d\tau, \qquad
        Q_{ij} = q\, \frac{\Delta t^{\,p_i + p_j + 1}}{(p_i + p_j + 1)\, p_i!\, p_j!},
        \quad p_i = n - i,

    the general form of filterpy's ``Q_continuous_white_noise`` (which stops at 4 states).
    """
    dim = check_order(n) + 1
    dt = check_positive("dt", dt)
    q = check_positive("spectral_density", spectral_density)
    powers = n - np.arange(dim)
    total = np.add.outer(powers, powers) + 1
    factorials = np.array([math.factorial(p) for p in powers], dtype=np.float64)
    return q * dt**total / (total * np.outer(factorials, factorials))
