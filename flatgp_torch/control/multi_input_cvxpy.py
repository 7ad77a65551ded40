r"""The reference path of the multi-input filter: one cvxpy problem per structure, solved by Clarabel.

The problem of :mod:`~flatgp_torch.control.multi_input_problem`,

.. math::

    \min_{u, d}\; \lVert M x \rVert^2 + \textstyle\sum_r \rho_r d_r^2 \quad\text{s.t.}\quad
    \kappa_r \cdot x + \lVert L_r x \rVert_2 \le d_r, \quad u_k \ge u_{min,k}\ (\text{finite}),
    \quad u_k \le u_{max,k}\ (\text{finite}),

:math:`x = [1, u]`, :math:`M^\top M = G`, :math:`L_r^\top L_r = S_r` (the factors of
:class:`~flatgp_torch.control.multi_input_problem.FilterData`), is built once per structure
(``p``, ``m``, number of rows, which bounds are finite) with every datum a
:class:`cvxpy.Parameter` (:math:`M`, :math:`\kappa_r`,
:math:`L_r`, :math:`\rho_r` ``nonneg``, the finite bounds); it is DPP (asserted), so cvxpy
compiles it once and each solve only substitutes parameter values.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flatgp_torch.control.filter_base import (
    FALLBACK_NONFINITE_SOLUTION,
    FALLBACK_SOLVER_ERROR,
    STATUS_INACCURATE,
    STATUS_OPTIMAL,
)
from flatgp_torch.control.multi_input_problem import FilterData, FilterStructure

__all__ = ["CvxpyFilterProblem"]

_CVXPY_INACCURATE_WARNING = "Solution may be inaccurate"


class CvxpyFilterProblem:
    r"""The persistent cvxpy problem of one :data:`FilterStructure`.

    Args:
        structure: ``(p, m, rows, lower_finite, upper_finite)``, ``rows = 1 + J``.
    """

    def __init__(self, structure: FilterStructure) -> None:
        import cvxpy as cp

        _, m, rows, lower_finite, upper_finite = structure
        width = m + 1
        self._cp = cp
        self._lower_index = np.flatnonzero(lower_finite)
        self._upper_index = np.flatnonzero(upper_finite)
        self._u = cp.Variable(m, name="u")
        self._slack = cp.Variable(rows, name="slack")
        self._cost = cp.Parameter((width, width), name="cost_factor")
        self._weights = cp.Parameter(rows, nonneg=True, name="weights")
        self._linear = cp.Parameter((rows, width), name="linear")
        self._factors = [cp.Parameter((width, width), name=f"factor_{r}") for r in range(rows)]
        self._lower = cp.Parameter(len(self._lower_index), name="u_min")
        self._upper = cp.Parameter(len(self._upper_index), name="u_max")
        x = cp.hstack([np.ones(1), self._u])
        objective = cp.sum_squares(self._cost @ x) + cp.sum(
            cp.multiply(self._weights, cp.square(self._slack))
        )
        constraints = [
            self._linear[r] @ x + cp.norm(self._factors[r] @ x) <= self._slack[r]
            for r in range(rows)
        ]
        if len(self._lower_index):
            constraints.append(self._u[self._lower_index] >= self._lower)
        if len(self._upper_index):
            constraints.append(self._u[self._upper_index] <= self._upper)
        self.problem = cp.Problem(cp.Minimize(objective), constraints)
        if not self.problem.is_dpp():
            raise RuntimeError("the multi-input filter must be DPP, so that cvxpy compiles it once")

    def run(
        self,
        data: FilterData,
        u_min: NDArray[np.float64],
        u_max: NDArray[np.float64],
        settings: tuple[tuple[str, Any], ...],
    ) -> tuple[NDArray[np.float64] | None, str]:
        """Solve one instance with Clarabel ``settings``, ``(name, value)`` pairs passed through
        ``cvxpy.Problem.solve``.

        Returns ``(u, "optimal" | "optimal_inaccurate")`` or ``(None, fallback status)``.
        """
        linear, factor, weights = data.scaled_rows()
        self._cost.value = data.cost_factor()
        self._weights.value = weights
        self._linear.value = linear
        for parameter, value in zip(self._factors, factor, strict=True):
            parameter.value = value
        self._lower.value = u_min[self._lower_index]
        self._upper.value = u_max[self._upper_index]
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", _CVXPY_INACCURATE_WARNING, UserWarning)
                # no warm start from a previous (possibly degenerate) solution: see clarabel.py
                self.problem.solve(solver=self._cp.CLARABEL, warm_start=False, **dict(settings))
        except self._cp.SolverError:
            return None, FALLBACK_SOLVER_ERROR
        status = self.problem.status
        if status not in (self._cp.OPTIMAL, self._cp.OPTIMAL_INACCURATE):
            return None, f"fallback:{status}"
        u = self._u.value
        if u is None or not np.isfinite(u).all():
            return None, FALLBACK_NONFINITE_SOLUTION
        return np.asarray(u, dtype=np.float64), (
            STATUS_OPTIMAL if status == self._cp.OPTIMAL else STATUS_INACCURATE
        )
