r"""Exact solver of the one-input stability-filter SOCP, by eliminating the slack.

For one input the filter (paper eq. (17)) is, with the GP's affine form
:math:`\mu(u) = c_0 + c_1 u` and :math:`\sigma^2(u) = [1, u]\,\Sigma\,[1, u]^\top`,

.. math::

    \min_{u, d}\; (\mu(u) - v_{des})^2 + \sigma^2(u) + \rho d^2 \quad\text{s.t.}\quad
    g(u) \le d, \; u_{min} \le u \le u_{max}, \qquad
    g(u) = 2 w (\mu(u) - v_{nom}) + 2 |w| \beta^{1/2} \sigma(u) - h .

For fixed :math:`u` the optimal slack is :math:`d^*(u) = \max(g(u), 0)`, which leaves the convex
one-dimensional problem :math:`\min_{u \in [u_{min}, u_{max}]} J(u)`,

.. math::

    J(u) = q(u) + \rho \max(g(u), 0)^2, \qquad
    q(u) = (\mu(u) - v_{des})^2 + \sigma^2(u) = q_a u^2 + q_b u + q_c,

    q_a = c_1^2 + \Sigma_{11}, \quad q_b = 2 c_1 (c_0 - v_{des}) + 2 \Sigma_{01}, \quad
    g(u) = k u + s \sigma(u) + g_0, \quad k = 2 w c_1, \; s = 2 |w| \beta^{1/2}, \;
    g_0 = 2 w (c_0 - v_{nom}) - h .

:math:`g` is convex (:math:`\sigma(u) = \lVert R [1, u]^\top \rVert` with :math:`R^\top R = \Sigma`),
so :math:`\max(g, 0)^2` and :math:`J` are convex and :math:`J'` is non-decreasing:

.. math::

    J'(u) = 2 q_a u + q_b + 2 \rho\, g_+(u)\, g'(u), \qquad
    g'(u) = k + s \frac{\Sigma_{01} + \Sigma_{11} u}{\sigma(u)}, \qquad
    g''(u) = s \frac{\Sigma_{00}\Sigma_{11} - \Sigma_{01}^2}{\sigma(u)^3} \ge 0 .

Algorithm: the clipped minimiser :math:`u_c` of the quadratic :math:`q` (the closed form of
paper eq. (14), Theorem 1) is optimal whenever :math:`g(u_c) \le 0`, since :math:`J \ge q`. Otherwise
the optimum satisfies :math:`q(u^*) \le J(u^*) \le J(u_c)`, so it lies in the finite interval
:math:`|u - u_q| \le \sqrt{(J(u_c) - q(u_q)) / q_a}` around the unconstrained minimiser
:math:`u_q = -q_b / (2 q_a)`; intersected with the bounds and cut at :math:`u_c` by the sign of
:math:`J'(u_c)`, this is a bracket of the root of the monotone :math:`J'`, found by safeguarded
Newton (bisection whenever a Newton step leaves the bracket or does not halve the step before
last), or the optimum is the bracket end where :math:`J'` already has the sign of optimality.
Only an end on a bound can: at :math:`u_c` the sign is known, and beyond twice the radius
above :math:`J > J(u_c) \ge J(u^*)`, so :math:`J'` has the strict sign of the bracket there.

Iteration stops when :math:`|J'(u)|` is at its rounding level (relative to its terms, or a few
ulps of :math:`u` times :math:`J''`) or the bracket has collapsed (an optimum at a kink of
:math:`\sigma`, where :math:`J'` jumps across zero).

The same algorithm runs on Python floats (one problem, no numpy call on the hot path) and on numpy
arrays (a batch), written once over the small namespace :class:`_Ops`. :math:`\Sigma` is first
projected onto the PSD cone in closed form (:func:`flatgp_torch._psd.project_psd_2x2`, the
projection the posterior applies too); a problem without any predicted input effect
(:math:`q_a = 0`) is reported so that the caller can fall back.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from flatgp_torch._psd import project_psd_2x2

__all__ = [
    "ARRAY_OPS",
    "CODE_DEGENERATE",
    "CODE_NOT_CONVERGED",
    "CODE_OPTIMAL",
    "SCALAR_OPS",
    "FilterCoefficients",
    "clf_excess",
    "filter_coefficients",
    "filter_objective",
    "minimise",
    "sqrt_factor_2x2",
]

CODE_OPTIMAL = 0
CODE_DEGENERATE = 1
CODE_NOT_CONVERGED = 2

_REL_SLOPE_TOL = 1e-14
_COLLAPSE_TOL = 4.0 * float(np.finfo(np.float64).eps)
_SINGULAR_TOL = 16.0 * float(np.finfo(np.float64).eps)
_ABSOLUTE_COLLAPSE = 1e-3 * float(np.finfo(np.float64).eps)
_SUBNORMAL_SPACING = 4.0 * math.ulp(0.0)
_MAX_ITER = 200


class _Ops(NamedTuple):
    """The few operations that differ between Python floats and numpy arrays."""

    where: Callable[[Any, Any, Any], Any]
    sqrt: Callable[[Any], Any]
    maximum: Callable[[Any, Any], Any]
    minimum: Callable[[Any, Any], Any]
    isfinite: Callable[[Any], Any]
    negate: Callable[[Any], Any]
    all: Callable[[Any], bool]
    any: Callable[[Any], bool]


SCALAR_OPS = _Ops(
    where=lambda cond, a, b: a if cond else b,
    sqrt=math.sqrt,
    maximum=max,
    minimum=min,
    isfinite=math.isfinite,
    negate=operator.not_,
    all=bool,
    any=bool,
)
ARRAY_OPS = _Ops(
    where=np.where,
    sqrt=np.sqrt,
    maximum=np.maximum,
    minimum=np.minimum,
    isfinite=np.isfinite,
    negate=np.logical_not,
    all=np.all,
    any=np.any,
)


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


def sqrt_factor_2x2(s00: Any, s01: Any, s11: Any, ops: _Ops) -> tuple[Any, Any, Any, Any]:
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
    cancellation of :math:`\Sigma_{00} + 2 \Sigma_{01} u + \Sigma_{11} u^2` near a kink.
    Returns ``(r00, r01, r10, r11)``.
    """
    pivot_on_u = s11 >= s00
    pivot = ops.where(pivot_on_u, s11, s00)
    nonzero = pivot > 0.0
    safe_pivot = ops.where(nonzero, pivot, 1.0)
    root = ops.sqrt(ops.maximum(pivot, 0.0))
    off_diagonal = ops.where(nonzero, s01 / ops.sqrt(safe_pivot), 0.0)
    lam_max = 0.5 * (s00 + s11) + ops.sqrt(0.25 * (s00 - s11) * (s00 - s11) + s01 * s01)
    det = s00 * s11 - s01 * s01
    det = ops.where(det <= _SINGULAR_TOL * lam_max * lam_max, 0.0, det)
    rest = ops.sqrt(det / safe_pivot)
    return (
        ops.where(pivot_on_u, off_diagonal, root),
        ops.where(pivot_on_u, root, off_diagonal),
        ops.where(pivot_on_u, rest, 0.0),
        ops.where(pivot_on_u, 0.0, rest),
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
    ops: _Ops,
) -> FilterCoefficients:
    """Reduce the filter data (``c``, the PSD-projected ``Sigma``, ...) to :class:`FilterCoefficients`."""
    projected = project_psd_2x2(s00, s01, s11, ops.sqrt, ops.where)
    r00, r01, r10, r11 = sqrt_factor_2x2(*projected, ops=ops)
    offset = c0 - v_des
    qa = c1 * c1 + r01 * r01 + r11 * r11
    qb = 2.0 * (c1 * offset + r00 * r01 + r10 * r11)
    qc = offset * offset + r00 * r00 + r10 * r10
    k = 2.0 * w * c1
    s = 2.0 * abs(w) * beta_half
    g0 = 2.0 * w * (c0 - v_nom) - h
    return FilterCoefficients(qa, qb, qc, r00, r01, r10, r11, k, s, g0, rho)  # positional: faster


def _residuals(coef: FilterCoefficients, u: Any) -> tuple[Any, Any]:
    """The two components of :math:`R [1, u]^\top`."""
    return coef.r00 + coef.r01 * u, coef.r10 + coef.r11 * u


def _sigma(coef: FilterCoefficients, u: Any, ops: _Ops) -> Any:
    first, second = _residuals(coef, u)
    return ops.sqrt(first * first + second * second)


def clf_excess(coef: FilterCoefficients, u: Any, ops: _Ops) -> Any:
    r""":math:`g(u)`: by how much input ``u`` violates the probabilistic CLF condition (16)."""
    return coef.k * u + coef.s * _sigma(coef, u, ops) + coef.g0


def filter_objective(coef: FilterCoefficients, u: Any, ops: _Ops) -> Any:
    r""":math:`J(u) = q(u) + \rho \max(g(u), 0)^2`, the filter objective at the optimal slack."""
    excess = ops.maximum(clf_excess(coef, u, ops), 0.0)
    return (coef.qa * u + coef.qb) * u + coef.qc + coef.rho * excess * excess


def _slope_and_curvature(coef: FilterCoefficients, u: Any, ops: _Ops) -> tuple[Any, Any, Any]:
    r"""Return :math:`J'(u)`, :math:`J''(u)` and the magnitude of the terms of :math:`J'` (for tolerances).

    With :math:`r(u) = R [1, u]^\top = a + b u`: :math:`\sigma' = b^\top r / \sigma` and
    :math:`\sigma'' = (a_0 b_1 - a_1 b_0)^2 / \sigma^3`. At a kink of :math:`\sigma`
    (:math:`\sigma(u) = 0`, singular :math:`\Sigma`) the subgradient with :math:`\sigma' = 0`
    is used, which keeps :math:`J'` monotone.
    """
    qa, qb, _, r00, r01, r10, r11, k, s, g0, rho = coef  # unpacked once: the hot loop on floats
    first, second = _residuals(coef, u)
    sigma = ops.sqrt(first * first + second * second)
    smooth = sigma * sigma * sigma > 0.0  # sigma^3 underflows only at a numerical kink
    safe_sigma = ops.where(smooth, sigma, 1.0)
    d_sigma = ops.where(smooth, (r01 * first + r11 * second) / safe_sigma, 0.0)
    cross = r00 * r11 - r10 * r01
    d2_sigma = ops.where(smooth, cross * cross / (safe_sigma * safe_sigma * safe_sigma), 0.0)
    excess = ops.maximum(k * u + s * sigma + g0, 0.0)
    g_slope = k + s * d_sigma
    quadratic_slope = 2.0 * qa * u + qb
    penalty_slope = 2.0 * rho * excess * g_slope
    active = ops.where(excess > 0.0, 1.0, 0.0)
    curvature = 2.0 * qa + 2.0 * rho * (active * g_slope * g_slope + excess * s * d2_sigma)
    scale = abs(2.0 * qa * u) + abs(qb) + abs(penalty_slope)
    return quadratic_slope + penalty_slope, curvature, scale


def _stationary(
    coef: FilterCoefficients, slope: Any, curvature: Any, scale: Any, u: Any, floor: Any, ops: _Ops
) -> Any:
    r"""Whether J'(u) = 0 to rounding: its terms' relative precision, or a few ulps of ``u``.

    The second test (the Newton step is below a few ulps of ``u``) is trusted only where J'
    changes sign within those ulps: next to a near-kink of :math:`\sigma` (a nearly singular
    :math:`\Sigma`) the curvature is huge and the Newton step tiny although J' keeps its sign.
    """
    precise = abs(slope) <= _REL_SLOPE_TOL * scale
    ulps = _COLLAPSE_TOL * (abs(u) + floor)
    near = ops.negate(precise) & (abs(slope) <= curvature * ulps)
    if not ops.any(near):
        return precise
    probe = u - ops.where(slope > 0.0, ulps, -ulps)
    crosses = _slope_and_curvature(coef, probe, ops)[0] * slope <= 0.0
    return precise | (near & crosses)


def minimise(coef: FilterCoefficients, u_min: Any, u_max: Any, ops: _Ops) -> tuple[Any, Any, Any]:
    r"""Minimise :math:`J` on :math:`[u_{min}, u_{max}]` (bounds may be :math:`\pm\infty`).

    Returns ``(u, d, code)`` with the optimal slack :math:`d = \max(g(u), 0)` and ``code`` one of
    :data:`CODE_OPTIMAL`, :data:`CODE_DEGENERATE` (no finite minimiser of :math:`q`: the GP
    predicts no effect of the input; ``u`` is then NaN) or :data:`CODE_NOT_CONVERGED` (iteration
    limit reached; not observed in testing). The coefficients must be finite.
    """
    positive = coef.qa > 0.0
    u_free = -coef.qb / (2.0 * ops.where(positive, coef.qa, 1.0))
    well_posed = positive & ops.isfinite(u_free)
    degenerate = ops.negate(well_posed)
    if not ops.all(well_posed):  # make the degenerate problems harmless; they are reported
        coef = coef._replace(
            qa=ops.where(degenerate, 1.0, coef.qa), qb=ops.where(degenerate, 0.0, coef.qb)
        )
        u_free = ops.where(degenerate, 0.0, u_free)
    qa = coef.qa
    u_clip = ops.minimum(ops.maximum(u_free, u_min), u_max)
    excess = clf_excess(coef, u_clip, ops)
    # J >= q with equality at u_clip when g(u_clip) <= 0; with w = 0 (k = s = 0) the penalty
    # rho max(g0, 0)^2 does not depend on u, so u_clip minimises J too.
    done = degenerate | (excess <= 0.0) | ((coef.k == 0.0) & (coef.s == 0.0))
    u = u_clip
    if not ops.all(done):
        q_min = coef.qc - 0.25 * coef.qb * coef.qb / qa
        reach = ops.sqrt(ops.maximum(filter_objective(coef, u_clip, ops) - q_min, 0.0) / qa)
        reach = 2.0 * reach + 1e-300  # doubled and > 0: J' has a strict sign beyond it
        slope, curvature, scale = _slope_and_curvature(coef, u_clip, ops)
        low = ops.where(slope < 0.0, u_clip, ops.maximum(u_min, u_free - reach))
        high = ops.where(slope > 0.0, u_clip, ops.minimum(u_max, u_free + reach))
        done = done | _stationary(coef, slope, curvature, scale, u_clip, 0.0, ops)
        # J' < 0 at u_clip as a lower end and beyond u_free - reach (> 0 at the upper ends): only
        # an end on a bound can already have the sign of optimality, J'(u_min) >= 0 or J'(u_max) <= 0
        at_low = ops.negate(done) & (slope > 0.0) & (low == u_min)
        if ops.any(at_low):
            at_low = at_low & (_slope_and_curvature(coef, low, ops)[0] >= 0.0)
        at_high = ops.negate(done | at_low) & (slope < 0.0) & (high == u_max)
        if ops.any(at_high):
            at_high = at_high & (_slope_and_curvature(coef, high, ops)[0] <= 0.0)
        u = ops.where(at_low, low, ops.where(at_high, high, u_clip))
        done = done | at_low | at_high
        step_before_last = step = high - low
        # for an optimum at u = 0 (a kink of sigma there), and never below the subnormal spacing
        floor = ops.maximum(_ABSOLUTE_COLLAPSE * step, _SUBNORMAL_SPACING)
        for _ in range(_MAX_ITER):
            if ops.all(done):
                break
            newton = u - slope / curvature
            bisect = (
                (newton <= low)
                | (newton >= high)
                | (abs(2.0 * slope) > abs(step_before_last * curvature))
                | ops.negate(ops.isfinite(curvature))
            )
            step_before_last = step
            u_next = ops.where(bisect, 0.5 * (low + high), newton)
            step = ops.where(done, step, u_next - u)
            u = ops.where(done, u, u_next)
            slope, curvature, scale = _slope_and_curvature(coef, u, ops)
            running = ops.negate(done)
            low = ops.where(running & (slope < 0.0), u, low)
            high = ops.where(running & (slope > 0.0), u, high)
            collapsed = high - low <= _COLLAPSE_TOL * ops.maximum(abs(low), abs(high)) + floor
            done = done | _stationary(coef, slope, curvature, scale, u, floor, ops) | collapsed
    slack = ops.maximum(clf_excess(coef, u, ops), 0.0)
    code = ops.where(done, CODE_OPTIMAL, CODE_NOT_CONVERGED)
    code = ops.where(degenerate, CODE_DEGENERATE, code)
    return ops.where(degenerate, math.nan, u), ops.where(degenerate, math.nan, slack), code
