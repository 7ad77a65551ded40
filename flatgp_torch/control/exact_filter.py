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
arrays (a batch), written once against ``xp`` (numpy, or :data:`~flatgp_torch._array.SCALAR_MATH`
for floats). :math:`\Sigma` is first
projected onto the PSD cone in closed form (:func:`flatgp_torch._psd.project_psd_2x2`, the
projection the posterior applies too); a problem without any predicted input effect
(:math:`q_a = 0`) is reported so that the caller can fall back.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from flatgp_torch._array import SCALAR_MATH
from flatgp_torch.control.filter_base import (
    FALLBACK_NO_CONVERGENCE,
    FALLBACK_NO_INPUT_EFFECT,
    STATUS_OPTIMAL,
    FilterSolution,
    OneStepFilter,
    slack,
)
from flatgp_torch.control.filter_coefficients import (
    INPUT_EFFECT_MIN,
    FilterCoefficients,
    clf_excess,
    filter_objective,
    flat_choice,
    residuals,
)

__all__ = [
    "CODE_DEGENERATE",
    "CODE_NOT_CONVERGED",
    "CODE_OPTIMAL",
    "EXACT_STATUS",
    "ExactFilter",
    "minimise",
]

CODE_OPTIMAL = 0
CODE_DEGENERATE = 1
CODE_NOT_CONVERGED = 2

_REL_SLOPE_TOL = 1e-14
_COLLAPSE_TOL = 4.0 * float(np.finfo(np.float64).eps)
_ABSOLUTE_COLLAPSE = 1e-3 * float(np.finfo(np.float64).eps)
_SUBNORMAL_SPACING = 4.0 * math.ulp(0.0)
_MAX_ITER = 200


def _slope_and_curvature(coef: FilterCoefficients, u: Any, xp: Any) -> tuple[Any, Any, Any]:
    r"""Return :math:`J'(u)`, :math:`J''(u)` and the magnitude of the terms of :math:`J'` (for tolerances).

    With :math:`r(u) = R [1, u]^\top = a + b u`: :math:`\sigma' = b^\top r / \sigma` and
    :math:`\sigma'' = (a_0 b_1 - a_1 b_0)^2 / \sigma^3`. At a kink of :math:`\sigma`
    (:math:`\sigma(u) = 0`, singular :math:`\Sigma`) the subgradient with :math:`\sigma' = 0`
    is used, which keeps :math:`J'` monotone.
    """
    qa, qb, _, r00, r01, r10, r11, k, s, g0, rho = coef  # unpacked once: the hot loop on floats
    first, second = residuals(coef, u)
    sigma = xp.sqrt(first * first + second * second)
    smooth = sigma * sigma * sigma > 0.0  # sigma^3 underflows only at a numerical kink
    safe_sigma = xp.where(smooth, sigma, 1.0)
    d_sigma = xp.where(smooth, (r01 * first + r11 * second) / safe_sigma, 0.0)
    cross = r00 * r11 - r10 * r01
    d2_sigma = xp.where(smooth, cross * cross / (safe_sigma * safe_sigma * safe_sigma), 0.0)
    excess = xp.maximum(k * u + s * sigma + g0, 0.0)
    g_slope = k + s * d_sigma
    quadratic_slope = 2.0 * qa * u + qb
    penalty_slope = 2.0 * rho * excess * g_slope
    active = xp.where(excess > 0.0, 1.0, 0.0)
    curvature = 2.0 * qa + 2.0 * rho * (active * g_slope * g_slope + excess * s * d2_sigma)
    scale = abs(2.0 * qa * u) + abs(qb) + abs(penalty_slope)
    return quadratic_slope + penalty_slope, curvature, scale


def _stationary(
    coef: FilterCoefficients, slope: Any, curvature: Any, scale: Any, u: Any, floor: Any, xp: Any
) -> Any:
    r"""Whether J'(u) = 0 to rounding: its terms' relative precision, or a few ulps of ``u``.

    The second test (the Newton step is below a few ulps of ``u``) is trusted only where J'
    changes sign within those ulps: next to a near-kink of :math:`\sigma` (a nearly singular
    :math:`\Sigma`) the curvature is huge and the Newton step tiny although J' keeps its sign.
    """
    precise = abs(slope) <= _REL_SLOPE_TOL * scale
    ulps = _COLLAPSE_TOL * (abs(u) + floor)
    near = xp.logical_not(precise) & (abs(slope) <= curvature * ulps)
    if not xp.any(near):
        return precise
    probe = u - xp.where(slope > 0.0, ulps, -ulps)
    crosses = _slope_and_curvature(coef, probe, xp)[0] * slope <= 0.0
    return precise | (near & crosses)


def minimise(coef: FilterCoefficients, u_min: Any, u_max: Any, xp: Any) -> tuple[Any, Any, Any]:
    r"""Minimise :math:`J` on :math:`[u_{min}, u_{max}]` (bounds may be :math:`\pm\infty`).

    Returns ``(u, d, code)`` with the optimal slack :math:`d = \max(g(u), 0)` and ``code`` one of
    :data:`CODE_OPTIMAL`, :data:`CODE_DEGENERATE` (no finite minimiser of :math:`q`: the GP
    predicts no effect of the input; ``u`` is then NaN) or :data:`CODE_NOT_CONVERGED` (iteration
    limit reached; not observed in testing). The coefficients must be finite. A curvature
    :math:`q_a` below :data:`~flatgp_torch.control.filter_coefficients.INPUT_EFFECT_MIN` is
    degenerate.
    """
    positive = coef.qa >= INPUT_EFFECT_MIN
    u_free = -coef.qb / (2.0 * xp.where(positive, coef.qa, 1.0))
    well_posed = positive & xp.isfinite(u_free)
    degenerate = xp.logical_not(well_posed)
    if not xp.all(well_posed):  # make the degenerate problems harmless; they are reported
        coef = coef._replace(
            qa=xp.where(degenerate, 1.0, coef.qa), qb=xp.where(degenerate, 0.0, coef.qb)
        )
        u_free = xp.where(degenerate, 0.0, u_free)
    qa = coef.qa
    u_clip = xp.minimum(xp.maximum(u_free, u_min), u_max)
    excess = clf_excess(coef, u_clip, xp)
    # J >= q with equality at u_clip when g(u_clip) <= 0; with w = 0 (k = s = 0) the penalty
    # rho max(g0, 0)^2 does not depend on u, so u_clip minimises J too.
    done = degenerate | (excess <= 0.0) | ((coef.k == 0.0) & (coef.s == 0.0))
    u = u_clip
    if not xp.all(done):
        q_min = coef.qc - 0.25 * coef.qb * coef.qb / qa
        reach = xp.sqrt(xp.maximum(filter_objective(coef, u_clip, xp) - q_min, 0.0) / qa)
        reach = 2.0 * reach + 1e-300  # doubled and > 0: J' has a strict sign beyond it
        slope, curvature, scale = _slope_and_curvature(coef, u_clip, xp)
        low = xp.where(slope < 0.0, u_clip, xp.maximum(u_min, u_free - reach))
        high = xp.where(slope > 0.0, u_clip, xp.minimum(u_max, u_free + reach))
        done = done | _stationary(coef, slope, curvature, scale, u_clip, 0.0, xp)
        # J' < 0 at u_clip as a lower end and beyond u_free - reach (> 0 at the upper ends): only
        # an end on a bound can already have the sign of optimality, J'(u_min) >= 0 or J'(u_max) <= 0
        at_low = xp.logical_not(done) & (slope > 0.0) & (low == u_min)
        if xp.any(at_low):
            at_low = at_low & (_slope_and_curvature(coef, low, xp)[0] >= 0.0)
        at_high = xp.logical_not(done | at_low) & (slope < 0.0) & (high == u_max)
        if xp.any(at_high):
            at_high = at_high & (_slope_and_curvature(coef, high, xp)[0] <= 0.0)
        u = xp.where(at_low, low, xp.where(at_high, high, u_clip))
        done = done | at_low | at_high
        step_before_last = step = high - low
        # for an optimum at u = 0 (a kink of sigma there), and never below the subnormal spacing
        floor = xp.maximum(_ABSOLUTE_COLLAPSE * step, _SUBNORMAL_SPACING)
        for _ in range(_MAX_ITER):
            if xp.all(done):
                break
            newton = u - slope / curvature
            bisect = (
                (newton <= low)
                | (newton >= high)
                | (abs(2.0 * slope) > abs(step_before_last * curvature))
                | xp.logical_not(xp.isfinite(curvature))
            )
            step_before_last = step
            u_next = xp.where(bisect, 0.5 * (low + high), newton)
            step = xp.where(done, step, u_next - u)
            u = xp.where(done, u, u_next)
            slope, curvature, scale = _slope_and_curvature(coef, u, xp)
            running = xp.logical_not(done)
            low = xp.where(running & (slope < 0.0), u, low)
            high = xp.where(running & (slope > 0.0), u, high)
            collapsed = high - low <= _COLLAPSE_TOL * xp.maximum(abs(low), abs(high)) + floor
            done = done | _stationary(coef, slope, curvature, scale, u, floor, xp) | collapsed
    slack = xp.maximum(clf_excess(coef, u, xp), 0.0)
    code = xp.where(done, CODE_OPTIMAL, CODE_NOT_CONVERGED)
    code = xp.where(degenerate, CODE_DEGENERATE, code)
    return xp.where(degenerate, math.nan, u), xp.where(degenerate, math.nan, slack), code


EXACT_STATUS = {
    CODE_OPTIMAL: STATUS_OPTIMAL,
    CODE_DEGENERATE: FALLBACK_NO_INPUT_EFFECT,
    CODE_NOT_CONVERGED: FALLBACK_NO_CONVERGENCE,
}
"""The :class:`~flatgp_torch.control.filter_base.FilterSolution` status of each :func:`minimise` code."""


class ExactFilter(OneStepFilter):
    r"""The filter solved exactly: slack eliminated, convex 1-D minimisation, no cvxpy.

    The per-step counterpart of :class:`SocpFilter` with the same :meth:`solve` interface; a
    solve runs :func:`~flatgp_torch.control.exact_filter.minimise` on the coefficients.

    Args: those of :class:`~flatgp_torch.control.filter_base.OneStepFilter`.
    """

    def _solve_finite(self, coef: FilterCoefficients, start: float) -> FilterSolution:
        u, d, code = minimise(coef, self.u_min, self.u_max, SCALAR_MATH)
        if code != CODE_OPTIMAL:
            return self._fallback(coef, EXACT_STATUS[code], start)
        chosen = flat_choice(coef, u, self.u_min, self.u_max, SCALAR_MATH)
        if chosen != u:
            u, d = chosen, slack(coef, chosen)
        return FilterSolution(u, d, STATUS_OPTIMAL, time.perf_counter() - start)
