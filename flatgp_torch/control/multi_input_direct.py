r"""The fast path of the multi-input filter: Clarabel's own API, one persistent solver, data updates.

The same problem as :mod:`~flatgp_torch.control.multi_input_cvxpy`, written by hand in
Clarabel's standard form :math:`\min \tfrac12 y^\top P y + q^\top y` s.t.
:math:`A y + s = b, s \in \mathcal{K}` on :math:`y = [u, d_0..d_J, t_0..t_J]`, with an epigraph
variable :math:`t_r \ge \lVert L_r x \rVert` per cone (slack and norm kept apart, as cvxpy
builds it: DESIGN §3 saw Clarabel cycle with the slack inside the cone):

* :math:`P = \mathrm{blkdiag}(2 Q, 2 \rho_0, \dots, 2 \rho_J, 0)`, :math:`q = [\text{gradient}, 0, 0]`
  (the constant :math:`G_{00}` dropped);
* nonnegative rows :math:`\kappa_{r,u} \cdot u + t_r - d_r \le -\kappa_{r,0}`;
* one second-order cone per row, :math:`(t_r, L_{r,0} + L_{r,u} u) \in \mathcal{Q}`
  (the rows as :meth:`~flatgp_torch.control.multi_input_problem.FilterData.scaled_rows` scales them);
* the finite bounds, nonnegative rows after the cones.

The sparsity pattern depends only on the structure, so one ``clarabel.DefaultSolver`` is built
per structure and settings; each step writes the numbers straight into the CSC data arrays
(positions precomputed here: the rows that change form one dense block ``[b, A_u]``) and
hands them to ``DefaultSolver.update``; no cvxpy. An update keeps the equilibration of the data
the solver was built on, so a kept solver that does not reach ``Solved`` is rebuilt on the
step's data (and kept instead) before the filter's retries.
"""

from __future__ import annotations

import math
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
from flatgp_torch.control.multi_input_problem import FilterData, FilterStructure

__all__ = ["DirectFilterProblem"]

FloatArray = NDArray[np.float64]
IndexArray = NDArray[np.intp]
_CLARABEL_STATUS = {"Solved": STATUS_OPTIMAL, "AlmostSolved": STATUS_INACCURATE}


def _csc_pattern(mask: NDArray[np.bool_]) -> tuple[sparse.csc_matrix, IndexArray]:
    """A CSC matrix of pattern ``mask`` and the ``mask``-shaped map from entry to index in its data."""
    cols, rows = np.nonzero(mask.T)  # column-major: the order of CSC data
    matrix = sparse.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=mask.shape)
    matrix.sort_indices()
    position = np.full(mask.shape, -1, dtype=np.intp)
    position[rows, cols] = np.arange(len(rows))
    return matrix, position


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
        width = m + 1
        self._m = m
        self._lower_index = np.flatnonzero(lower_finite)
        self._upper_index = np.flatnonzero(upper_finite)
        upper, lower = len(self._upper_index), len(self._lower_index)
        size = m + 2 * rows
        slack = np.arange(m, m + rows)
        epigraph = slack + rows
        # constraint rows: the nonnegative CLF / chance rows, one cone per row, then the bounds
        norm_rows = rows + (m + 2) * np.arange(rows)
        factor_rows = norm_rows[:, None] + 1 + np.arange(width)  # (rows, width)
        bounds_start = rows + rows * (m + 2)
        self._upper_rows = slice(bounds_start, bounds_start + upper)
        self._lower_rows = slice(bounds_start + upper, bounds_start + upper + lower)
        p_mask = np.zeros((size, size), dtype=bool)
        p_mask[:m, :m] = np.triu(np.ones((m, m), dtype=bool))
        p_mask[slack, slack] = True
        self._p_matrix, _ = _csc_pattern(p_mask)
        a_const = np.zeros((bounds_start + upper + lower, size))  # the entries that never change
        a_const[np.arange(rows), slack] = -1.0
        a_const[np.arange(rows), epigraph] = 1.0
        a_const[norm_rows, epigraph] = -1.0
        a_const[bounds_start + np.arange(upper), self._upper_index] = 1.0
        a_const[bounds_start + upper + np.arange(lower), self._lower_index] = -1.0
        # rows whose u-columns and b change: the nonnegative rows, then each cone's factor rows
        variable_rows = np.concatenate((np.arange(rows), factor_rows.ravel()))
        a_mask = a_const != 0.0
        a_mask[variable_rows, :m] = True
        self._a_matrix, a_position = _csc_pattern(a_mask)
        self._p_data = np.zeros(self._p_matrix.nnz)
        self._a_data = np.zeros(self._a_matrix.nnz)
        self._a_data[a_position[a_mask]] = a_const[a_mask]
        self._q = np.zeros(size)
        self._b = np.zeros(a_const.shape[0])
        # CSC order of P: the upper triangle of Q column by column, then the slack diagonal
        columns, rows_of = np.nonzero(np.triu(np.ones((m, m), dtype=bool)).T)
        self._hessian_entries = (rows_of + 1) * width + columns + 1  # flat indices into G
        self._num_hessian = len(columns)
        # [b, A_u] of the variable rows, written by FilterData.scaled_rows, signs applied in place
        self._rows_block = np.zeros((len(variable_rows), width))
        self._linear_block = self._rows_block[:rows]
        self._factor_block = self._rows_block[rows:].reshape(rows, width, width)
        self._signs = np.ones_like(self._rows_block)
        self._signs[:rows, 0] = -1.0  # kappa_u u + t - d <= -kappa_0
        self._signs[rows:, 1:] = -1.0  # (t, L_0 + L_u u): A = -L_u, b = L_0
        self._a_variable = a_position[variable_rows[:, None], np.arange(m)]  # (rows, m) of data
        self._b_variable = variable_rows
        self._cones = [clarabel.NonnegativeConeT(rows)]
        self._cones += [clarabel.SecondOrderConeT(m + 2) for _ in range(rows)]
        if upper + lower:
            self._cones.append(clarabel.NonnegativeConeT(upper + lower))
        self._solvers: dict[tuple[tuple[str, Any], ...], clarabel.DefaultSolver] = {}

    def _fill(self, data: FilterData, u_min: FloatArray, u_max: FloatArray) -> None:
        """Write the step's numbers into the CSC data, ``q`` and ``b`` (positions of ``__init__``)."""
        _, _, weights = data.scaled_rows(self._linear_block, self._factor_block)
        block = self._rows_block
        np.multiply(block, self._signs, out=block)
        self._a_data[self._a_variable] = block[:, 1:]
        self._b[self._b_variable] = block[:, 0]
        hessian = self._p_data[: self._num_hessian]
        np.take(data.gram, self._hessian_entries, out=hessian)
        hessian *= 2.0
        np.multiply(weights, 2.0, out=self._p_data[self._num_hessian :])
        np.multiply(data.gram[1:, 0], 2.0, out=self._q[: self._m])
        np.take(u_max, self._upper_index, out=self._b[self._upper_rows])
        np.negative(u_min[self._lower_index], out=self._b[self._lower_rows])

    def _solver(
        self, key: tuple[tuple[str, Any], ...], rebuild: bool = False
    ) -> clarabel.DefaultSolver:
        """The solver of ``key`` holding this step's data: the kept one, updated, or (none yet,
        or ``rebuild``) a new one built on this step's data."""
        solver = None if rebuild else self._solvers.get(key)
        if solver is not None:
            solver.update(P=self._p_data, q=self._q, A=self._a_data, b=self._b)
            return solver
        options = clarabel.DefaultSettings()
        options.verbose = False
        for name, value in key:
            setattr(options, name, value)
        self._p_matrix.data[:] = self._p_data
        self._a_matrix.data[:] = self._a_data
        solver = clarabel.DefaultSolver(
            self._p_matrix, self._q, self._a_matrix, self._b, self._cones, options
        )
        if not solver.is_data_update_allowed():
            raise RuntimeError("Clarabel refuses data updates for the filter (presolve enabled?)")
        self._solvers[key] = solver
        return solver

    def run(
        self,
        data: FilterData,
        u_min: FloatArray,
        u_max: FloatArray,
        settings: tuple[tuple[str, Any], ...],
    ) -> tuple[FloatArray | None, str]:
        """Solve one instance with Clarabel ``settings``, sorted ``(name, value)`` pairs of
        attributes of ``clarabel.DefaultSettings`` (the key of the solver built for them).

        Returns ``(u, "optimal" | "optimal_inaccurate")`` or ``(None, fallback status)``.
        """
        self._fill(data, u_min, u_max)
        try:
            kept = settings in self._solvers
            solution = self._solver(settings).solve()
            if kept and str(solution.status) != "Solved":
                # Clarabel's data updates keep the equilibration of the data the solver was built
                # on; far from it (seen after an infeasible instance) the solve can stall or end
                # inaccurate. Rebuilt on this step's data, the solver is kept in its place.
                solution = self._solver(settings, rebuild=True).solve()
        except Exception:  # e.g. a rejected data update: it must not stop the control loop
            return None, FALLBACK_SOLVER_ERROR
        label = _CLARABEL_STATUS.get(str(solution.status))
        if label is None:
            return None, _fallback_status(solution.status)
        x = solution.x[: self._m]  # a list of floats
        if not all(map(math.isfinite, x)):
            return None, FALLBACK_NONFINITE_SOLUTION
        return np.array(x), label
