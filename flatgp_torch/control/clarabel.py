r"""The cvxpy models of the control path, solved by Clarabel: the filter SOCP and the bounded QP (14).

Both problems are built once with parameters (DPP, compiled once) and re-solved with new
parameter values at every control step; cvxpy is imported when one is built.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import Any

import numpy as np

from flatgp_torch._array import SCALAR_MATH
from flatgp_torch.control.filter_base import (
    FALLBACK_NO_INPUT_EFFECT,
    FALLBACK_NONFINITE_SOLUTION,
    FALLBACK_SOLVER_ERROR,
    RETRIED_SUFFIX,
    STATUS_INACCURATE,
    STATUS_OPTIMAL,
    FilterSolution,
    OneStepFilter,
    clipped_closed_form,
    slack,
)
from flatgp_torch.control.filter_coefficients import (
    INPUT_EFFECT_MIN,
    FilterCoefficients,
    flat_choice,
)
from flatgp_torch.control.settings import FilterSettings

__all__ = ["BoundedQuadratic", "SocpFilter"]

_CVXPY_INACCURATE_WARNING = "Solution may be inaccurate"
"""Start of the UserWarning cvxpy emits for ``*_inaccurate`` and ``user_limit`` solves,
silenced around :meth:`SocpFilter.solve`'s Clarabel call: ``FilterSolution.status`` reports them."""


class SocpFilter(OneStepFilter):
    r"""The filter SOCP as one persistent cvxpy problem, solved by Clarabel.

    Every product of data is folded into one parameter (DPP, compiled once):

    .. math::

        \min_{u, d}\; a u^2 + b u + \rho d^2 \quad\text{s.t.}\quad
        k u + g_0 + \lVert L [1, u]^\top \rVert_2 \le d, \qquad u_{min} \le u \le u_{max},

    with :math:`a = c_1^2 + \Sigma_{11}` (``nonneg``), :math:`b = 2 c_1 (c_0 - v_{des}) +
    2 \Sigma_{01}`, :math:`k = 2 w c_1`, :math:`g_0 = 2 w (c_0 - v_{nom}) - h` and
    :math:`L = 2 |w| \beta^{1/2} R`, :math:`R^\top R = \Sigma` the pivoted closed-form Cholesky
    factor of :func:`~flatgp_torch.control.filter_coefficients.sqrt_factor_2x2` (the objective drops
    the constant
    :math:`(c_0 - v_{des})^2 + \Sigma_{00}`). ``rho``, ``beta_half`` and the bounds are fixed per
    instance; an infinite bound is simply left out of the problem (no big-M stand-in).
    With :math:`w = 0` the CLF condition does not involve :math:`u`; the solution is then the
    clipped closed form of (14) with :math:`d = \max(-h, 0)`, returned without calling Clarabel
    (which was seen to stop at its iteration limit on that degenerate all-zero cone).

    Args:
        settings, u_min, u_max, beta_half, rho: as for
            :class:`~flatgp_torch.control.filter_base.OneStepFilter`.
        **clarabel_settings: passed to Clarabel through ``cvxpy.Problem.solve``
            (``tol_gap_abs``, ``tol_feas``, ``max_iter``, ...). A failed solve is retried once with
            ``equilibrate_enable=False`` (unless that is already set), then falls back.
    """

    def __init__(
        self,
        settings: FilterSettings | None = None,
        *,
        u_min: float | None = None,
        u_max: float | None = None,
        beta_half: float | None = None,
        rho: float | None = None,
        **clarabel_settings: Any,
    ) -> None:
        import cvxpy as cp

        super().__init__(settings, u_min=u_min, u_max=u_max, beta_half=beta_half, rho=rho)
        self._cp = cp
        self._attempts = [clarabel_settings]
        if clarabel_settings.get("equilibrate_enable", True):
            self._attempts.append({**clarabel_settings, "equilibrate_enable": False})
        self._u = cp.Variable(name="u")
        self._d = cp.Variable(name="d")
        self._a = cp.Parameter(nonneg=True, name="a")
        self._b = cp.Parameter(name="b")
        self._k = cp.Parameter(name="k")
        self._g0 = cp.Parameter(name="g0")
        self._L = cp.Parameter((2, 2), name="L")
        cone = self._k * self._u + self._g0 + cp.norm(self._L @ cp.hstack([1.0, self._u]))
        constraints = [cone <= self._d]
        if math.isfinite(self.u_min):
            constraints.append(self._u >= self.u_min)
        if math.isfinite(self.u_max):
            constraints.append(self._u <= self.u_max)
        objective = self._a * cp.square(self._u) + self._b * self._u + self.rho * cp.square(self._d)
        self.problem = cp.Problem(cp.Minimize(objective), constraints)
        if not self.problem.is_dpp():
            raise RuntimeError("the filter SOCP must be DPP, so that cvxpy compiles it only once")

    def _solve_finite(self, coef: FilterCoefficients, start: float) -> FilterSolution:
        if not coef.qa >= INPUT_EFFECT_MIN:
            return self._fallback(coef, FALLBACK_NO_INPUT_EFFECT, start)
        if coef.k == 0.0 and coef.s == 0.0:  # w = 0: the CLF condition does not involve u
            u = clipped_closed_form(coef, self.u_min, self.u_max, SCALAR_MATH)
            return FilterSolution(u, slack(coef, u), STATUS_OPTIMAL, time.perf_counter() - start)
        factor = np.array([[coef.r00, coef.r01], [coef.r10, coef.r11]])
        self._a.value = coef.qa
        self._b.value = coef.qb
        self._k.value = coef.k
        self._g0.value = coef.g0
        self._L.value = coef.s * factor
        failure = ""
        for attempt, settings in enumerate(self._attempts):
            failure = self._run_clarabel(settings)
            if failure:
                continue
            # Clarabel meets the bounds to its feasibility tolerance: clip, and the slack is the
            # one the returned input needs.
            u = min(max(float(self._u.value), self.u_min), self.u_max)
            u = flat_choice(coef, u, self.u_min, self.u_max, SCALAR_MATH)
            d = slack(coef, u)
            label = STATUS_OPTIMAL if self.problem.status == self._cp.OPTIMAL else STATUS_INACCURATE
            if attempt:
                label += RETRIED_SUFFIX
            return FilterSolution(u, d, label, time.perf_counter() - start)
        return self._fallback(coef, failure, start)

    def _run_clarabel(self, settings: dict[str, Any]) -> str:
        """Solve with the current parameters; return ``""`` or the fallback status of the failure."""
        try:
            with warnings.catch_warnings():
                # cvxpy warns on every inaccurate solve; the returned status reports it instead
                warnings.filterwarnings("ignore", _CVXPY_INACCURATE_WARNING, UserWarning)
                # warm_start=False: cvxpy would start Clarabel from the previous solution, and
                # after a degenerate instance (u ~ 1e82) the next regular one then fails once
                self.problem.solve(solver=self._cp.CLARABEL, warm_start=False, **settings)
        except self._cp.SolverError:
            return FALLBACK_SOLVER_ERROR
        if self.problem.status not in (self._cp.OPTIMAL, self._cp.OPTIMAL_INACCURATE):
            return f"fallback:{self.problem.status}"
        u, d = self._u.value, self._d.value
        if u is None or d is None or not (math.isfinite(u) and math.isfinite(d)):
            return FALLBACK_NONFINITE_SOLUTION
        return ""


class BoundedQuadratic:
    r"""The objective (14) of the closed form, :math:`\min_u a u^2 + b u` s.t.
    :math:`u_{min} \le u \le u_{max}`, as a persistent cvxpy problem (``a`` nonnegative).

    An infinite bound is left out of the problem.
    """

    def __init__(self, u_min: float, u_max: float) -> None:
        import cvxpy as cp

        self._u = cp.Variable()
        self._a = cp.Parameter(nonneg=True)
        self._b = cp.Parameter()
        constraints = [self._u >= u_min] if math.isfinite(u_min) else []
        constraints += [self._u <= u_max] if math.isfinite(u_max) else []
        objective = cp.Minimize(self._a * cp.square(self._u) + self._b * self._u)
        self._problem = cp.Problem(objective, constraints)
        if not self._problem.is_dpp():
            raise RuntimeError("the constrained QP must be DPP")
        self._solver, self._solver_error = cp.CLARABEL, cp.SolverError

    def solve(self, a: float, b: float) -> tuple[float | None, str]:
        """The minimiser (``None`` on failure) and the status: the cvxpy one, or ``solver_error``."""
        self._a.value, self._b.value = a, b
        try:
            self._problem.solve(solver=self._solver, warm_start=False)
        except self._solver_error:
            return None, "solver_error"
        status = str(self._problem.status)
        if status != "optimal" or self._u.value is None:
            return None, status
        return float(self._u.value), status
