r"""The multi-input stability filter reduced to solver-ready data, and its eliminated-slack objective.

Data (DESIGN §5): ``p`` flat outputs with independent GPs, ``m`` inputs, :math:`x = [1, u]`,
mean :math:`\mu_i(u) = c_i \cdot x`, variance :math:`\sigma_i^2(u) = x^\top \Sigma_i x`. The
filter with ``J`` flat-state chance constraints (:mod:`~flatgp_torch.control.chance_constraints`) is

.. math::

    \min_{u, d, s}\; \lVert M x \rVert^2 + \rho d^2 + \textstyle\sum_j \rho_j s_j^2
    \quad\text{s.t.}\quad \kappa_r \cdot x + \lVert L_r x \rVert_2 \le d_r \;(r = 0..J),
    \quad u_{min} \le u \le u_{max},

with :math:`d_0 = d`, :math:`d_j = s_j`. Every row :math:`r` has the form
:math:`g_r \cdot \mu(u) + o_r + q_r \sqrt{\sum_i g_{ri}^2 \sigma_i^2(u)}`:

* the CLF row: :math:`g_0 = 2 w`, :math:`o_0 = -2 w \cdot v_{nom} - h`, :math:`q_0 = \beta^{1/2}`
  (so that :math:`q_0 \sqrt{\cdot} = 2 \beta^{1/2} \sqrt{\sum_i w_i^2 \sigma_i^2}`);
* chance row :math:`j`: :math:`g_j = B_d^\top a_j`, :math:`o_j = a_j^\top A_d z - b_j`,
  :math:`q_j = \Phi^{-1}(1 - \epsilon_j)`.

Hence :math:`\kappa_r = C^\top g_r + o_r e_0` and :math:`L_r` stacks :math:`q_r |g_{ri}| R_i` with
:math:`R_i^\top R_i = \Sigma_i` (the eigen-factor of the PSD-projected, symmetrised
:math:`\Sigma_i`, never a division by a variance); :math:`M` stacks the rows
:math:`c_i - v_{des,i} e_0` and the :math:`R_i`, so :math:`\lVert M x \rVert^2` is the objective
of DESIGN §5. Eliminating the slacks (:math:`d_r = \max(e_r(u), 0)` at the optimum, so
:math:`d, s_j \ge 0` hold without being imposed) gives the convex function that
:func:`objective` evaluates and an independent solver can minimise over the box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flatgp_torch.control.chance_constraints import FlatStateChanceConstraints

__all__ = [
    "FilterData",
    "FilterStructure",
    "fallback_input",
    "filter_data",
    "objective",
    "row_excess",
    "solver_rows",
]

FloatArray = NDArray[np.float64]
FilterStructure = tuple[int, int, int, tuple[bool, ...], tuple[bool, ...]]
"""``(p, m, rows, lower_finite, upper_finite)``: what fixes the shape of a solver's problem."""


@dataclass(frozen=True)
class FilterData:
    r"""One instance of the filter, reduced (see the module docstring).

    Attributes:
        cost_factor: ``(p (m + 2), m + 1)`` :math:`M`, objective :math:`\lVert M x \rVert^2`.
        hessian: ``(m, m)`` :math:`Q = (M^\top M)_{uu}`; gradient: ``(m,)`` :math:`2 (M^\top M)_{u0}`.
        linear: ``(J + 1, m + 1)`` :math:`\kappa_r`; factor: ``(J + 1, m + 1, m + 1)`` :math:`L_r`,
            the triangular QR factor of the stacked :math:`q_r |g_{ri}| R_i` (same norm of
            :math:`L_r x`, a cone of size :math:`m + 2` instead of :math:`p (m + 1) + 1`).
        weights: ``(J + 1,)`` slack weights :math:`\rho, \rho_1, \dots, \rho_J`.
        coupled: ``(J + 1,)`` whether row :math:`r` depends on :math:`u` at all.
    """

    cost_factor: FloatArray
    hessian: FloatArray
    gradient: FloatArray
    linear: FloatArray
    factor: FloatArray
    weights: FloatArray
    coupled: NDArray[np.bool_]


def _psd_factor(sigma: FloatArray) -> FloatArray:
    r""":math:`R_i` with :math:`R_i^\top R_i` the PSD projection of the symmetrised :math:`\Sigma_i`.

    The Cholesky factor when every :math:`\Sigma_i` is positive definite (the usual case, and
    cheaper), otherwise the eigen-factor :math:`\mathrm{diag}(\sqrt{\max(\lambda, 0)}) V^\top`.
    """
    symmetric = 0.5 * (sigma + np.swapaxes(sigma, -1, -2))
    try:
        return np.swapaxes(np.linalg.cholesky(symmetric), -1, -2)
    except np.linalg.LinAlgError:
        eigenvalues, eigenvectors = np.linalg.eigh(symmetric)
    return np.sqrt(np.maximum(eigenvalues, 0.0))[..., :, None] * np.swapaxes(eigenvectors, -1, -2)


def filter_data(
    c: FloatArray,
    sigma: FloatArray,
    *,
    v_des: FloatArray,
    v_nom: FloatArray,
    w: FloatArray,
    h: float,
    beta_half: float,
    rho: float,
    chance: FlatStateChanceConstraints | None = None,
    z: FloatArray | None = None,
) -> FilterData:
    """Reduce validated, finite arrays (``c`` (p, m+1), ``sigma`` (p, m+1, m+1), ...) to :class:`FilterData`."""
    p, width = c.shape
    root = _psd_factor(sigma)
    shifted = c.copy()
    shifted[:, 0] -= v_des
    cost_factor = np.concatenate([shifted, root.reshape(p * width, width)])
    gram = cost_factor.T @ cost_factor
    g = 2.0 * w[None]
    linear = g @ c
    linear[0, 0] -= 2.0 * (w @ v_nom) + h
    scale = beta_half * np.abs(g)
    weights = np.array([rho])
    if chance is not None and len(chance):
        g = np.concatenate([g, chance.input_weights])
        chance_linear = chance.input_weights @ c
        chance_linear[:, 0] += chance.state_terms(z)
        linear = np.concatenate([linear, chance_linear])
        scale = np.concatenate([scale, chance.quantiles[:, None] * np.abs(chance.input_weights)])
        weights = np.concatenate([weights, chance.slack_weights])
    stacked = (scale[:, :, None, None] * root[None]).reshape(len(g), p * width, width)
    factor = np.linalg.qr(stacked, mode="r")
    rows = len(g)
    coupled = np.concatenate([linear[:, 1:], factor[:, :, 1:].reshape(rows, -1)], axis=1).any(
        axis=1
    )
    return FilterData(
        cost_factor, gram[1:, 1:], 2.0 * gram[1:, 0], linear, factor, weights, coupled
    )


def solver_rows(data: FilterData) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""``(linear, factor, weights)`` of the rows as the conic solvers see them.

    Each row is divided by the size of its dependence on :math:`u`,
    :math:`s_r = \lVert [\kappa_{r,u}, L_{r,u}] \rVert_F`, and its slack weight multiplied by
    :math:`s_r^2`: the same problem in the slack :math:`d_r / s_r`, but with cones of unit scale
    (unscaled, a CLF row with a tiny :math:`w` was seen to stop Clarabel at its iteration
    limit). A row that does not involve :math:`u` (:math:`s_r = 0`) has its slack fixed by the
    data, :math:`\max(e_r, 0)`, whatever the input; it is replaced by
    :math:`-1 + \lVert e_0^\top x \rVert \le d_r` (met with :math:`d_r = 0`, a non-degenerate
    cone), because an all-zero cone was seen to stall Clarabel
    too (DESIGN §3). The slacks returned to the caller are always those of :func:`row_excess`.
    """
    rows = len(data.weights)
    dependence = np.concatenate(
        [data.linear[:, 1:], data.factor[:, :, 1:].reshape(rows, -1)], axis=1
    )
    scale = np.linalg.norm(dependence, axis=1)
    decoupled = ~data.coupled
    scale[decoupled] = 1.0
    linear = data.linear / scale[:, None]
    factor = data.factor / scale[:, None, None]
    if decoupled.any():
        linear[decoupled] = 0.0
        linear[decoupled, 0] = -1.0
        factor[decoupled] = 0.0
        factor[decoupled, 0, 0] = 1.0
    return linear, factor, data.weights * scale * scale


def row_excess(data: FilterData, u: FloatArray) -> FloatArray:
    r""":math:`e_r(u) = \kappa_r \cdot x + \lVert L_r x \rVert` of every row, shape ``(J + 1,)``."""
    x = np.concatenate([[1.0], u])
    return data.linear @ x + np.linalg.norm(data.factor @ x, axis=1)


def objective(data: FilterData, u: FloatArray) -> float:
    r"""The filter objective at the optimal slacks: :math:`\lVert M x \rVert^2 + \sum_r \rho_r \max(e_r, 0)^2`."""
    x = np.concatenate([[1.0], u])
    residual = data.cost_factor @ x
    slack = np.maximum(row_excess(data, u), 0.0)
    return float(residual @ residual + data.weights @ (slack * slack))


def fallback_input(data: FilterData, u_min: FloatArray, u_max: FloatArray) -> FloatArray:
    r"""The unconstrained minimiser of the tracking objective, clipped to the bounds.

    :math:`\arg\min_u \lVert M x \rVert^2` solves :math:`2 Q u = -\text{gradient}`; with a singular
    :math:`Q` the least-squares (minimum-norm) solution is taken. For ``m = 1`` this is the
    clipped closed form of paper eq. (14).
    """
    target = np.linalg.lstsq(2.0 * data.hessian, -data.gradient, rcond=None)[0]
    return np.minimum(np.maximum(target, u_min), u_max)
