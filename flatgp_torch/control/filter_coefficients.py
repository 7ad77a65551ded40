r"""The filter problem reduced to a few coefficients, for the exact solver and Clarabel alike.

With the affine form :math:`\mu(u) = c_0 + c_1 u`, :math:`\sigma^2(u) = [1, u]\,\Sigma\,[1, u]^\top`
and the CLF terms :math:`w, h`, the objective of filter (17) at its optimal slack is

.. math::

    J(u) = q_a u^2 + q_b u + q_c + \rho \max(g(u), 0)^2, \qquad
    g(u) = k u + s \sigma(u) + g_0,

    q_a = c_1^2 + \Sigma_{11}, \quad q_b = 2 c_1 (c_0 - v_{des}) + 2 \Sigma_{01}, \quad
    k = 2 w c_1, \; s = 2 |w| \beta^{1/2}, \; g_0 = 2 w (c_0 - v_{nom}) - h,

with :math:`\sigma(u) = \lVert R [1, u]^\top \rVert` for the closed-form factor :math:`R^\top R = \Sigma`
of the PSD-projected :math:`\Sigma`. Every function takes ``xp``: numpy for arrays (a batch) or
:data:`~flatgp_torch._array.SCALAR_MATH` for Python floats (one control step).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from flatgp_torch._psd import project_psd_2x2

__all__ = [
    "FLAT_TOLERANCE",
    "INPUT_EFFECT_MIN",
    "FilterCoefficients",
    "clf_excess",
    "determinant_2x2",
    "filter_coefficients",
    "filter_objective",
    "flat_choice",
    "residuals",
    "sqrt_factor_2x2",
    "tracking_objective",
]

INPUT_EFFECT_MIN = float(np.finfo(np.float64).tiny)
r"""The smallest curvature :math:`q_a` (for several inputs: :math:`\operatorname{tr} Q`) that counts
as an effect of the input. Below the smallest normal float the curvature has lost its precision
(a subnormal carries fewer than 53 bits) and the minimiser :math:`-q_b / (2 q_a)` is rounding
noise (:math:`\Sigma = 5 \cdot 10^{-324} I` with :math:`c_1 = 10^{-200}` gave :math:`u \approx
10^{123}` unbounded); the problem is then one of no input effect, as :math:`q_a = 0`."""
FLAT_TOLERANCE = 64.0 * float(np.finfo(np.float64).eps)
r"""Objective values within this relative distance are equal to rounding: a flat objective (many
minimisers) without finite bounds then returns the clipped 0 if it is among the optimal inputs
(:func:`flat_choice`)."""
_SINGULAR_TOL = 16.0 * float(np.finfo(np.float64).eps)
_CANCELLATION = 2.0**-10
_VELTKAMP = 2.0**27 + 1.0


class FilterCoefficients(NamedTuple):
    r"""The filter problem reduced to :math:`J(u) = q_a u^2 + q_b u + q_c + \rho \max(g, 0)^2`.

    :math:`g(u) = k u + s \sigma(u) + g_0` with :math:`\sigma(u) = \lVert R [1, u]^\top \rVert_2`,
    :math:`R = [[r_{00}, r_{01}], [r_{10}, r_{11}]]` the factor of the PSD-projected :math:`\Sigma`
    from :func:`sqrt_factor_2x2`.
    """

    qa: Any
    qb: Any
    qc: Any
    r00: Any
    r01: Any
    r10: Any
    r11: Any
    k: Any
    s: Any
    g0: Any
    rho: Any


def _two_product(a: Any, b: Any) -> tuple[Any, Any]:
    r"""``(p, e)`` with :math:`p + e = a b` exactly, :math:`p = fl(a b)` (Dekker; Veltkamp splitting)."""
    product = a * b
    a_scaled, b_scaled = _VELTKAMP * a, _VELTKAMP * b
    a_high = a_scaled - (a_scaled - a)
    b_high = b_scaled - (b_scaled - b)
    a_low, b_low = a - a_high, b - b_high
    return product, ((a_high * b_high - product) + a_high * b_low + a_low * b_high) + a_low * b_low


def determinant_2x2(s00: Any, s01: Any, s11: Any, xp: Any) -> Any:
    r""":math:`\delta = \Sigma_{00}\Sigma_{11} - \Sigma_{01}^2`, accurate however much it cancels.

    The plain difference has an error of a few :math:`\epsilon\, \Sigma_{00}\Sigma_{11}`. Where
    that is more than :math:`2^{10}` ulps of :math:`\delta` (:math:`\delta \le 2^{-10}
    \Sigma_{00}\Sigma_{11}`), both products are split into exact sums of two floats
    (:func:`_two_product`); the difference of the leading parts is then exact (Sterbenz) and
    :math:`\delta` correct to a few ulps.
    """
    det = s00 * s11 - s01 * s01
    cancels = det <= _CANCELLATION * s00 * s11
    if not xp.any(cancels):
        return det
    p1, e1 = _two_product(s00, s11)
    p2, e2 = _two_product(s01, s01)
    exact = (p1 - p2) + (e1 - e2)
    return xp.where(cancels & xp.isfinite(exact), exact, det)


def sqrt_factor_2x2(s00: Any, s01: Any, s11: Any, xp: Any) -> tuple[Any, Any, Any, Any]:
    r"""A factor :math:`R` with :math:`R^\top R = \Sigma` of a PSD :math:`2 \times 2` matrix, in closed form.

    A Cholesky factor pivoted on the larger diagonal entry, so that it exists for every PSD
    :math:`\Sigma` (singular, :math:`\Sigma_{11} \to 0` or :math:`\Sigma_{00} \to 0`) without
    dividing by a small pivot. With :math:`\delta = \det\Sigma = \lambda_{min}\lambda_{max}`, set to
    0 when :math:`\lambda_{min} \le 16 \epsilon\, \lambda_{max}` (:math:`\delta \le 16 \epsilon\,
    \lambda_{max}^2`): an eigenvalue below the rounding level of :math:`\Sigma`'s entries is the
    rounding of a zero, so that a numerically rank-one :math:`\Sigma` has an exact kink:

    .. math::

        \Sigma_{11} \ge \Sigma_{00}:\; R = \begin{bmatrix} \Sigma_{01}/\sqrt{\Sigma_{11}} &
        \sqrt{\Sigma_{11}} \\ \sqrt{\delta / \Sigma_{11}} & 0 \end{bmatrix}, \qquad
        \text{else}\; R = \begin{bmatrix} \sqrt{\Sigma_{00}} & \Sigma_{01}/\sqrt{\Sigma_{00}} \\
        0 & \sqrt{\delta / \Sigma_{00}} \end{bmatrix}.

    :math:`\sigma(u) = \lVert R [1, u]^\top \rVert` is then a sum of squares, free of the
    cancellation of :math:`\Sigma_{00} + 2 \Sigma_{01} u + \Sigma_{11} u^2` near a kink, and
    :math:`\delta` is computed to a few ulps of itself (:func:`determinant_2x2`): near a kink
    :math:`\sigma` is dominated by the :math:`\sqrt{\delta}` row of :math:`R`.
    Returns ``(r00, r01, r10, r11)``.
    """
    pivot_on_u = s11 >= s00
    pivot = xp.where(pivot_on_u, s11, s00)
    nonzero = pivot > 0.0
    safe_pivot = xp.where(nonzero, pivot, 1.0)
    root = xp.sqrt(xp.maximum(pivot, 0.0))
    off_diagonal = xp.where(nonzero, s01 / xp.sqrt(safe_pivot), 0.0)
    det = determinant_2x2(s00, s01, s11, xp)
    trace = s00 + s11
    if xp.any(det <= _SINGULAR_TOL * trace * trace):  # lambda_max <= trace: else not singular
        lam_max = 0.5 * trace + xp.sqrt(0.25 * (s00 - s11) * (s00 - s11) + s01 * s01)
        det = xp.where(det <= _SINGULAR_TOL * lam_max * lam_max, 0.0, det)
    rest = xp.sqrt(det / safe_pivot)
    return (
        xp.where(pivot_on_u, off_diagonal, root),
        xp.where(pivot_on_u, root, off_diagonal),
        xp.where(pivot_on_u, rest, 0.0),
        xp.where(pivot_on_u, 0.0, rest),
    )


def filter_coefficients(
    c0: Any,
    c1: Any,
    s00: Any,
    s01: Any,
    s11: Any,
    *,
    v_des: Any,
    v_nom: Any,
    w: Any,
    h: Any,
    beta_half: float,
    rho: float,
    xp: Any,
) -> FilterCoefficients:
    """Reduce the filter data (``c``, the PSD-projected ``Sigma``, ...) to :class:`FilterCoefficients`."""
    projected = project_psd_2x2(s00, s01, s11, xp)
    r00, r01, r10, r11 = sqrt_factor_2x2(*projected, xp=xp)
    offset = c0 - v_des
    qa = c1 * c1 + r01 * r01 + r11 * r11
    qb = 2.0 * (c1 * offset + r00 * r01 + r10 * r11)
    qc = offset * offset + r00 * r00 + r10 * r10
    k = 2.0 * w * c1
    s = 2.0 * abs(w) * beta_half
    g0 = 2.0 * w * (c0 - v_nom) - h
    return FilterCoefficients(qa, qb, qc, r00, r01, r10, r11, k, s, g0, rho)  # positional: faster


def residuals(coef: FilterCoefficients, u: Any) -> tuple[Any, Any]:
    """The two components of :math:`R [1, u]^\top`."""
    return coef.r00 + coef.r01 * u, coef.r10 + coef.r11 * u


def _sigma(coef: FilterCoefficients, u: Any, xp: Any) -> Any:
    first, second = residuals(coef, u)
    return xp.sqrt(first * first + second * second)


def clf_excess(coef: FilterCoefficients, u: Any, xp: Any) -> Any:
    r""":math:`g(u)`: by how much input ``u`` violates the probabilistic CLF condition (16)."""
    return coef.k * u + coef.s * _sigma(coef, u, xp) + coef.g0


def flat_choice(
    coef: FilterCoefficients,
    u: Any,
    u_min: Any,
    u_max: Any,
    xp: Any,
    objective: Callable[[FilterCoefficients, Any, Any], Any] | None = None,
) -> Any:
    r"""``u``, or 0 clipped to the bounds if that is as good to rounding (:data:`FLAT_TOLERANCE`).

    A flat objective has many minimisers; solvers then disagree on ``u`` (an interior-point
    method stops anywhere in the flat valley, the exact solver at the minimiser of a curvature at
    the rounding level) while agreeing on :math:`J`. Of the optimal inputs the control engineer
    wants a bounded, small one: the clipped 0 when :math:`J(0) \le J(u) (1 + \text{tol})`. By
    convexity the whole segment between them is then optimal to rounding. Only for a problem
    with an infinite bound (the bound-free problem, where a flat objective let the solvers
    return inputs like :math:`10^{82}`): in a box every answer is bounded and a solver's exact
    bound solution stands, however little it gains over the clipped 0. And only for a move of at
    least one unit of the input: the objective then changes by less than its rounding per unit
    of input, a flat valley; a smaller move is the rounding of one minimiser, not a choice
    between many, and the solver's answer (an exact bound solution, say) stands. ``objective`` is
    :func:`filter_objective` (default) or, for a fallback input, :func:`tracking_objective`.
    """
    boxed = xp.isfinite(u_min) & xp.isfinite(u_max)
    if xp.all(boxed):  # the bounds already keep every answer bounded: the solver's stands
        return u
    objective = filter_objective if objective is None else objective
    zero = xp.minimum(xp.maximum(0.0, u_min), u_max)
    best = objective(coef, u, xp)
    flat = objective(coef, zero, xp) <= best + FLAT_TOLERANCE * abs(best)
    return xp.where(xp.logical_not(boxed) & flat & (abs(u - zero) >= 1.0), zero, u)


def tracking_objective(coef: FilterCoefficients, u: Any, xp: Any) -> Any:
    r""":math:`q(u) = q_a u^2 + q_b u + q_c`, the objective (14) without the CLF penalty (``xp`` unused)."""
    return (coef.qa * u + coef.qb) * u + coef.qc


def filter_objective(coef: FilterCoefficients, u: Any, xp: Any) -> Any:
    r""":math:`J(u) = q(u) + \rho \max(g(u), 0)^2`, the filter objective at the optimal slack."""
    excess = xp.maximum(clf_excess(coef, u, xp), 0.0)
    return tracking_objective(coef, u, xp) + coef.rho * excess * excess
