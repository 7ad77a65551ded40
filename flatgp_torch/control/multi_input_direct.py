r"""The fast path of the multi-input filter: Clarabel's own API, one persistent solver, data updates.

The same problem as :mod:`~flatgp_torch.control.multi_input_cvxpy`, written by hand in
Clarabel's standard form :math:`\min \tfrac12 y^\top P y + q^\top y` s.t.
:math:`A y + s = b, s \in \mathcal{K}` on :math:`y = [u, d_0..d_J, t_0..t_J]`, with an epigraph
variable :math:`t_r \ge \lVert L_r x \rVert` per cone (slack and norm kept apart, as cvxpy
builds it: DESIGN §3 saw Clarabel cycle with the slack inside the cone):

* :math:`P = \mathrm{blkdiag}(2 Q, 2 \rho_0, \dots, 2 \rho_J, 0)`, :math:`q = [\text{gradient}, 0, 0]`
  (the constant :math:`\lVert M e_0 \rVert^2` dropped);
* nonnegative rows :math:`\kappa_{r,u} \cdot u + t_r - d_r \le -\kappa_{r,0}` and the finite bounds;
* one second-order cone per row, :math:`(t_r, L_{r,0} + L_{r,u} u) \in \mathcal{Q}`.

The sparsity pattern depends only on the structure, so one ``clarabel.DefaultSolver`` is built
per structure and each solve only replaces the numbers (``DefaultSolver.update``); no cvxpy.
"""

from __future__ import annotations

import re
from typing import Any

import clarabel
import numpy as np
import scipy.sparse as sparse
from numpy.typing import NDArray

from flatgp_torch.control.filter_base import (
    FALLBACK_NONFINITE_SOLUTION,
    FALLBACK_SOLVER_ERROR,
    STATUS_INACCURATE,
    STATUS_OPTIMAL,
)
from flatgp_torch.control.multi_input_problem import FilterData, FilterStructure, solver_rows

__all__ = ["DirectFilterProblem"]

FloatArray = NDArray[np.float64]
_CLARABEL_STATUS = {"Solved": STATUS_OPTIMAL, "AlmostSolved": STATUS_INACCURATE}


def _csc_pattern(mask: NDArray[np.bool_]) -> tuple[sparse.csc_matrix, NDArray[np.intp]]:
    """A CSC matrix of pattern ``mask`` and, in CSC order, the flat (row-major) indices of its entries."""
    cols, rows = np.nonzero(mask.T)  # column-major: the order of CSC data
    matrix = sparse.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=mask.shape)
    matrix.sort_indices()
    return matrix, rows * mask.shape[1] + cols


def _fallback_status(status: Any) -> str:
    """``fallback:<Clarabel status in snake case>``, e.g. ``fallback:max_iterations``."""
    return "fallback:" + re.sub(r"(?<!^)(?=[A-Z])", "_", str(status)).lower()


class DirectFilterProblem:
    r"""The persistent Clarabel problem of one :data:`~flatgp_torch.control.multi_input_problem.FilterStructure`.

    A solver is built lazily for each distinct settings mapping (at most two: the given settings
    and the retry without equilibration) and reused with data updates.
    """

    def __init__(self, structure: FilterStructure) -> None:
        _, m, rows, lower_finite, upper_finite = structure
        cone_size = m + 2
        self._m, self._rows = m, rows
        self._lower_index = np.flatnonzero(lower_finite)
        self._upper_index = np.flatnonzero(upper_finite)
        bounds = len(self._lower_index) + len(self._upper_index)
        size = m + 2 * rows
        slack = np.arange(m, m + rows)
        self._slack_diagonal = (slack, slack)
        epigraph = slack + rows
        self._p_dense = np.zeros((size, size))
        p_mask = np.zeros((size, size), dtype=bool)
        p_mask[:m, :m] = np.triu(np.ones((m, m), dtype=bool))
        p_mask[slack, slack] = True
        self._p_matrix, self._p_order = _csc_pattern(p_mask)
        cones_start = rows + bounds
        a_dense = np.zeros((cones_start + rows * cone_size, size))
        a_dense[np.arange(rows), slack] = -1.0
        a_dense[np.arange(rows), epigraph] = 1.0
        a_dense[rows + np.arange(len(self._upper_index)), self._upper_index] = 1.0
        a_dense[
            rows + len(self._upper_index) + np.arange(len(self._lower_index)), self._lower_index
        ] = -1.0
        norm_rows = cones_start + cone_size * np.arange(rows)
        a_dense[norm_rows, epigraph] = -1.0
        factor_rows = (norm_rows[:, None] + 1 + np.arange(cone_size - 1)).ravel()
        a_mask = a_dense != 0.0
        a_mask[:rows, :m] = True
        a_mask[factor_rows, :m] = True
        self._a_dense = a_dense
        self._a_matrix, self._a_order = _csc_pattern(a_mask)
        self._b = np.zeros(a_dense.shape[0])
        # views of the cone rows, one (cone_size, ...) block per row: basic slicing per step
        self._a_cones = a_dense[cones_start:].reshape(rows, cone_size, size)
        self._b_cones = self._b[cones_start:].reshape(rows, cone_size)
        self._q = np.zeros(size)
        self._cones = [clarabel.NonnegativeConeT(cones_start)] + [
            clarabel.SecondOrderConeT(cone_size) for _ in range(rows)
        ]
        self._solvers: dict[tuple[tuple[str, Any], ...], clarabel.DefaultSolver] = {}

    def _fill(self, data: FilterData, u_min: FloatArray, u_max: FloatArray) -> None:
        m, rows = self._m, self._rows
        linear, factor, weights = solver_rows(data)
        self._p_dense[:m, :m] = 2.0 * data.hessian
        self._p_dense[self._slack_diagonal] = 2.0 * weights
        self._a_dense[:rows, :m] = linear[:, 1:]
        np.negative(factor[:, :, 1:], out=self._a_cones[:, 1:, :m])
        self._q[:m] = data.gradient
        self._b[:rows] = -linear[:, 0]
        upper = len(self._upper_index)
        self._b[rows : rows + upper] = u_max[self._upper_index]
        self._b[rows + upper : rows + upper + len(self._lower_index)] = -u_min[self._lower_index]
        self._b_cones[:, 1:] = factor[:, :, 0]

    def _solver(self, settings: dict[str, Any]) -> clarabel.DefaultSolver:
        key = tuple(sorted(settings.items()))
        solver = self._solvers.get(key)
        p_data = self._p_dense.ravel()[self._p_order]
        a_data = self._a_dense.ravel()[self._a_order]
        if solver is not None:
            solver.update(P=p_data, q=self._q, A=a_data, b=self._b)
            return solver
        options = clarabel.DefaultSettings()
        options.verbose = False
        for name, value in settings.items():
            setattr(options, name, value)
        self._p_matrix.data[:] = p_data
        self._a_matrix.data[:] = a_data
        solver = clarabel.DefaultSolver(
            self._p_matrix, self._q, self._a_matrix, self._b, self._cones, options
        )
        if not solver.is_data_update_allowed():
            raise RuntimeError("Clarabel refuses data updates for the filter (presolve enabled?)")
        self._solvers[key] = solver
        return solver

    def run(
        self, data: FilterData, u_min: FloatArray, u_max: FloatArray, settings: dict[str, Any]
    ) -> tuple[FloatArray | None, str]:
        """Solve one instance with Clarabel ``settings`` (attributes of ``clarabel.DefaultSettings``).

        Returns ``(u, "optimal" | "optimal_inaccurate")`` or ``(None, fallback status)``.
        """
        self._fill(data, u_min, u_max)
        try:
            solution = self._solver(settings).solve()
        except Exception:  # e.g. a rejected data update: it must not stop the control loop
            return None, FALLBACK_SOLVER_ERROR
        label = _CLARABEL_STATUS.get(str(solution.status))
        if label is None:
            return None, _fallback_status(solution.status)
        u = np.array(solution.x[: self._m])
        if not np.isfinite(u).all():
            return None, FALLBACK_NONFINITE_SOLUTION
        return u, label
