r"""The exact minimiser of a convex quadratic over a box, by enumerating the active sets.

.. math::

    \min_u\; u^\top H u + g^\top u \quad\text{s.t.}\quad u_{min} \le u \le u_{max},
    \qquad H \succeq 0,\ u \in \mathbb R^m .

At the optimum every input is either strictly inside its bounds (*free*) or on one of them;
for a given pattern :math:`(F, L, U)` of free, lower and upper inputs the minimiser over the
face :math:`\{u_L = u_{min,L},\ u_U = u_{max,U}\}` solves the stationarity condition of the free
inputs,

.. math::

    2 H_{FF}\, u_F = -\bigl(g_F + 2 H_{F\bar F}\, u_{\bar F}\bigr),

(the minimum-norm least-squares solution when :math:`H_{FF}` is singular). The optimum is the
face minimiser of lowest objective among those that lie in the box: the problem is convex, so the
global minimiser is the minimiser of the face in whose relative interior it lies (a set of
minimisers of a singular :math:`H` that is a line or plane also meets a lower face, on which it is
found). There are at most :math:`3^m` faces (an infinite bound has no face): 9 for a planar
quadrotor's two inputs, each a solve of at most :math:`m \times m`; no iterative solver, no
tolerance but the feasibility check's :math:`10^{-12}` relative to the bounds.

Example:
    >>> u = box_qp(np.eye(2), np.array([-4.0, 2.0]), np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    >>> u.tolist()
    [1.0, -1.0]
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["box_qp"]

FloatArray = NDArray[np.float64]
_FEASIBILITY_RTOL = 1e-12


def box_qp(H: FloatArray, g: FloatArray, u_min: FloatArray, u_max: FloatArray) -> FloatArray:
    r"""The minimiser of :math:`u^\top H u + g^\top u` over ``u_min <= u <= u_max`` (module docstring).

    Args:
        H: ``(m, m)`` symmetric PSD; g: ``(m,)``.
        u_min, u_max: ``(m,)`` bounds, ``-inf`` / ``inf`` where a side is unbounded.

    Returns:
        The ``(m,)`` minimiser (clipped to the box). When :math:`(H, g/2)` are blocks of one PSD
        matrix, as :meth:`~flatgp_torch.control.affine_form.AffineForm.tracking_objective`'s
        are, :math:`g` lies in the range of :math:`H`, the objective is bounded below and the
        free face (the unconstrained minimiser) or another face always gives a point in the box;
        otherwise (unbounded below along an unbounded input) the result may be NaN.
    """
    m = len(g)
    choices = [
        [
            side
            for side, bound in (("free", 0.0), ("lower", lo), ("upper", hi))
            if math.isfinite(bound) or side == "free"
        ]
        for lo, hi in zip(u_min.tolist(), u_max.tolist(), strict=True)
    ]
    slack = _FEASIBILITY_RTOL * (1.0 + np.abs(np.where(np.isfinite(u_min), u_min, 0.0)))
    slack_upper = _FEASIBILITY_RTOL * (1.0 + np.abs(np.where(np.isfinite(u_max), u_max, 0.0)))
    best, best_value = np.full(m, math.nan), math.inf
    for pattern in itertools.product(*choices):
        u = np.zeros(m)
        free = np.array([side == "free" for side in pattern])
        for j, side in enumerate(pattern):
            if side != "free":
                u[j] = u_min[j] if side == "lower" else u_max[j]
        if free.any():
            rhs = -(g[free] + 2.0 * H[np.ix_(free, ~free)] @ u[~free])
            u[free] = np.linalg.lstsq(2.0 * H[np.ix_(free, free)], rhs, rcond=None)[0]
        if not (np.all(u >= u_min - slack) and np.all(u <= u_max + slack_upper)):
            continue
        value = float(u @ H @ u + g @ u)
        if value < best_value:
            best, best_value = u, value
    return np.minimum(np.maximum(best, u_min), u_max)
