r"""The multi-input stability filter reduced to solver-ready data, and its eliminated-slack objective.

Data (DESIGN §5): ``p`` flat outputs with independent GPs, ``m`` inputs, :math:`x = [1, u]`,
mean :math:`\mu_i(u) = c_i \cdot x`, variance :math:`\sigma_i^2(u) = x^\top \Sigma_i x`. The
filter with ``J`` flat-state chance constraints (:mod:`~flatgp_torch.control.chance_constraints`) is

.. math::

    \min_{u, d, s}\; x^\top G x + \rho d^2 + \textstyle\sum_j \rho_j s_j^2
    \quad\text{s.t.}\quad \kappa_r \cdot x + \sqrt{x^\top S_r x} \le d_r \;(r = 0..J),
    \quad u_{min} \le u \le u_{max},

with :math:`d_0 = d`, :math:`d_j = s_j` and the Gram matrix of the tracking objective

.. math::

    G = \textstyle\sum_i (c_i - v_{des,i} e_0)(c_i - v_{des,i} e_0)^\top + \sum_i \Sigma_i,

so that :math:`x^\top G x = \sum_i (\mu_i - v_{des,i})^2 + \sum_i \sigma_i^2` (DESIGN §5).
Every row :math:`r` has the form :math:`g_r \cdot \mu(u) + o_r + q_r \sqrt{\sum_i g_{ri}^2
\sigma_i^2(u)}`:

* the CLF row: :math:`g_0 = 2 w`, :math:`o_0 = -2 w \cdot v_{nom} - h`, :math:`q_0 = \beta^{1/2}`
  (so that :math:`q_0 \sqrt{\cdot} = 2 \beta^{1/2} \sqrt{\sum_i w_i^2 \sigma_i^2}`);
* chance row :math:`j`: :math:`g_j = B_d^\top a_j`, :math:`o_j = a_j^\top A_d z - b_j`,
  :math:`q_j = \Phi^{-1}(1 - \epsilon_j)`.

Hence :math:`\kappa_r = C^\top g_r + o_r e_0` and :math:`S_r = \sum_i q_r^2 g_{ri}^2 \Sigma_i`.
A conic solver needs a factor :math:`L_r^\top L_r = S_r` (:meth:`FilterData.cone_factors`,
the Cholesky factor, the eigen-factor of a singular :math:`S_r`); the shortcut of the fast
path and the slacks need none. Eliminating the slacks (:math:`d_r = \max(e_r(u), 0)` at the
optimum, so :math:`d, s_j \ge 0` hold without being imposed) gives the convex function that
:meth:`FilterData.objective` evaluates and an independent solver can minimise over the box.

:class:`FilterReduction` holds what depends only on the filter (``p``, ``m``, ``beta_half``,
``rho``, the chance constraints) and reduces each step's data into one reused
:class:`FilterData`: a dozen small numpy operations, no allocation of the data.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dpotrf

from flatgp_torch.control.chance_constraints import FlatStateChanceConstraints

__all__ = [
    "FilterData",
    "FilterReduction",
    "FilterStructure",
    "fallback_input",
    "filter_data",
    "psd_factor",
]

FloatArray = NDArray[np.float64]
FilterStructure = tuple[int, int, int, tuple[bool, ...], tuple[bool, ...]]
"""``(p, m, rows, lower_finite, upper_finite)``: what fixes the shape of a solver's problem."""


MAX_SCALED_CONSTANT = 100.0
r"""The largest constant :math:`|\kappa_{r,0}| + S_{r,00}^{1/2}` of a row as
:meth:`FilterData.scaled_rows` hands it to the conic solvers: a row that depends on :math:`u`
only weakly is scaled to unit dependence only as far as its constant stays below this. On the
planar quadrotor's stalled wall row (dependence 1e-5, constant -0.02) Clarabel solves at its first
attempt with any bound from 1 to 1000 (objective within 1e-13), and stalls with 1e4 as without one."""


def psd_factor(matrix: FloatArray) -> FloatArray:
    r"""An upper-triangular (or eigen-) factor :math:`L` with :math:`L^\top L = S` of a PSD ``matrix``.

    The Cholesky factor (LAPACK ``dpotrf``, reading the upper triangle) when it exists, else the
    eigen-factor :math:`\mathrm{diag}(\sqrt{\max(\lambda, 0)}) V^\top` of the symmetrised matrix
    (a singular :math:`S`: negative eigenvalues are round-off and dropped).
    """
    factor, info = dpotrf(matrix, lower=0, clean=1)
    if info == 0:
        return factor
    eigenvalues, eigenvectors = np.linalg.eigh(0.5 * (matrix + matrix.T))
    return np.sqrt(np.maximum(eigenvalues, 0.0))[:, None] * eigenvectors.T


class FilterData:
    r"""One instance of the filter, reduced (see the module docstring); filled by :class:`FilterReduction`.

    Attributes (views of one buffer, rewritten in place at every step):
        gram: ``(m + 1, m + 1)`` :math:`G`, objective :math:`x^\top G x`.
        linear: ``(J + 1, m + 1)`` :math:`\kappa_r`.
        cone_gram: ``(J + 1, m + 1, m + 1)`` :math:`S_r`, :math:`\lVert L_r x \rVert^2 = x^\top S_r x`.
        weights: ``(J + 1,)`` slack weights :math:`\rho, \rho_1, \dots, \rho_J`.
    """

    __slots__ = (
        "_buffer", "_cone_flat", "_kappa_u", "_u_diagonal", "_x", "cone_gram", "gram", "linear",
        "weights",
    )  # fmt: skip

    def __init__(self, num_inputs: int, rows: int, weights: FloatArray) -> None:
        width = num_inputs + 1
        sizes = np.cumsum([width * width, rows * width, rows * width * width])
        self._buffer = np.zeros(sizes[-1])
        self.gram = self._buffer[: sizes[0]].reshape(width, width)
        self.linear = self._buffer[sizes[0] : sizes[1]].reshape(rows, width)
        self.cone_gram = self._buffer[sizes[1] :].reshape(rows, width, width)
        self.weights = np.array(weights, dtype=np.float64)
        self._x = np.ones(width)  # [1, u], rewritten by excess
        self._u_diagonal = (width + 1) * np.arange(1, width)  # flat indices of S_uu's diagonal
        self._cone_flat = self.cone_gram.reshape(rows, width * width)
        self._kappa_u = self.linear[:, 1:]

    @property
    def hessian(self) -> FloatArray:
        r"""``(m, m)`` :math:`Q = G_{uu}`: the objective is :math:`u^\top Q u + \text{gradient} \cdot u + G_{00}`."""
        return self.gram[1:, 1:]

    @property
    def gradient(self) -> FloatArray:
        r"""``(m,)`` :math:`2 G_{u0}`."""
        return 2.0 * self.gram[1:, 0]

    def is_finite(self) -> bool:
        """Whether every reduced number is finite (NaN or infinity in any datum makes one of them not)."""
        return bool(np.isfinite(self._buffer).all())

    def excess(self, u: FloatArray) -> FloatArray:
        r""":math:`e_r(u) = \kappa_r \cdot x + \sqrt{x^\top S_r x}` of every row, shape ``(J + 1,)``."""
        x = self._x
        x[1:] = u
        variance = (self.cone_gram @ x) @ x
        return self.linear @ x + np.sqrt(np.maximum(variance, 0.0, out=variance), out=variance)

    def objective(self, u: FloatArray) -> float:
        r"""The filter objective at the optimal slacks: :math:`x^\top G x + \sum_r \rho_r \max(e_r, 0)^2`."""
        x = np.concatenate(([1.0], u))
        slack = np.maximum(self.excess(u), 0.0)
        return float(x @ self.gram @ x + self.weights @ (slack * slack))

    def cost_factor(self) -> FloatArray:
        r"""``(m + 1, m + 1)`` :math:`M` with :math:`M^\top M = G` (:func:`psd_factor`)."""
        return psd_factor(self.gram)

    def scaled_rows(
        self, linear: FloatArray | None = None, factors: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        r"""``(linear, factors, weights)`` of the rows as the conic solvers see them.

        Each row is divided by the size of its dependence on :math:`u`,
        :math:`s_r = \lVert [\kappa_{r,u}, L_{r,u}] \rVert_F = (\lVert \kappa_{r,u} \rVert^2 +
        \operatorname{tr} S_{r,uu})^{1/2}` (no factor needed), but by at least
        :math:`c_r / C` with :math:`c_r = |\kappa_{r,0}| + S_{r,00}^{1/2}` the size of its constant
        and :math:`C` = :data:`MAX_SCALED_CONSTANT`, and its slack weight multiplied by the
        square of that divisor: the same problem in the slack :math:`d_r / s_r`, but with cones
        of unit scale and constants of at most :math:`C` (unscaled, a CLF row with a tiny
        :math:`w` was seen to stop Clarabel at its iteration limit; scaled to unit dependence
        alone, a planar quadrotor's wall row, dependence 1e-5 and constant -0.02, became a
        constant of -2000 and stopped it with InsufficientProgress). The factor
        :math:`L_r / s_r` is :func:`psd_factor` of :math:`S_r / s_r^2`.
        A row that does not involve :math:`u` (:math:`s_r = 0`, or so small that its square
        underflows) has its slack fixed by the data, :math:`\max(e_r, 0)`, whatever the input; it is
        replaced by :math:`-1 + \lVert e_0^\top x \rVert \le d_r` (met with :math:`d_r = 0`, a
        non-degenerate cone), because an all-zero cone was seen to stall Clarabel too (DESIGN §3).
        The slacks returned to the caller are always those of :meth:`excess`.

        ``linear`` ``(J + 1, m + 1)`` and ``factors`` ``(J + 1, m + 1, m + 1)``: arrays to write
        into (new ones if ``None``).
        """
        rows, width = self.linear.shape
        linear = np.empty((rows, width)) if linear is None else linear
        factors = np.empty((rows, width, width)) if factors is None else factors
        kappa_u = self._kappa_u
        dependence = self._cone_flat[:, self._u_diagonal].sum(axis=1)
        dependence += (kappa_u * kappa_u).sum(axis=1)
        constant = np.abs(self.linear[:, 0]) + np.sqrt(np.maximum(self.cone_gram[:, 0, 0], 0.0))
        constant *= 1.0 / MAX_SCALED_CONSTANT
        scale2 = np.where(dependence > 0.0, np.maximum(dependence, constant * constant), 0.0)
        scale2 = scale2.tolist()
        for r, size2 in enumerate(scale2):
            if size2 > 0.0:
                np.divide(self.linear[r], math.sqrt(size2), out=linear[r])
                factors[r] = psd_factor(self.cone_gram[r] / size2)
            else:
                scale2[r] = 1.0
                linear[r] = 0.0
                linear[r, 0] = -1.0
                factors[r] = 0.0
                factors[r, 0, 0] = 1.0
        return linear, factors, self.weights * scale2


class FilterReduction:
    r"""What one filter's data reduction needs beyond the step's data, and the :class:`FilterData` it fills.

    Args:
        num_outputs: ``p``; num_inputs: ``m``; beta_half, rho: the filter's (validated) settings.
        chance: the flat-state chance constraints, or ``None``.
    """

    def __init__(
        self,
        num_outputs: int,
        num_inputs: int,
        *,
        beta_half: float,
        rho: float,
        chance: FlatStateChanceConstraints | None = None,
    ) -> None:
        p, width = num_outputs, num_inputs + 1
        chance = chance if chance is not None and len(chance) else None
        rows = 1 + (len(chance) if chance is not None else 0)
        self.p, self.m, self.rows = p, num_inputs, rows
        self.chance = chance
        self._clf_scale2 = 4.0 * beta_half * beta_half
        self._g = np.zeros((rows, p))
        self._s2 = np.zeros((rows, p))
        self._offsets = np.zeros(rows)
        self._shifted = np.zeros((p, width))
        self._sigma_sum = np.zeros((width, width))
        weights = [rho]
        if chance is not None:
            self._g[1:] = chance.input_weights
            self._s2[1:] = (chance.quantiles[:, None] * chance.input_weights) ** 2
            weights += chance.slack_weights.tolist()
        self.data = FilterData(num_inputs, rows, np.array(weights))
        # views written at every step (made once: a view costs about as much as the operation)
        self._clf_g, self._clf_s2 = self._g[0], self._s2[0]
        self._shifted_mean, self._linear_constant = self._shifted[:, 0], self.data.linear[:, 0]

    def reduce(
        self,
        c: FloatArray,
        sigma: FloatArray,
        v_des: FloatArray,
        v_nom: FloatArray,
        w: FloatArray,
        h: float,
        z: FloatArray | None = None,
    ) -> FilterData:
        r"""Fill and return :attr:`data` from ``c (p, m+1)``, symmetric PSD ``sigma (p, m+1, m+1)``,
        ``v_des``, ``v_nom``, ``w (p,)``, ``h`` and (with chance constraints) ``z``; no checks."""
        data, offsets, shifted = self.data, self._offsets, self._shifted
        np.multiply(w, 2.0, out=self._clf_g)
        np.multiply(w, w, out=self._clf_s2)
        self._clf_s2 *= self._clf_scale2
        offsets[0] = -float(self._clf_g @ v_nom) - h
        if self.chance is not None:
            np.subtract(self.chance.state_weights @ z, self.chance.offsets, out=offsets[1:])
        np.copyto(shifted, c)
        self._shifted_mean -= v_des
        np.matmul(shifted.T, shifted, out=data.gram)
        np.sum(sigma, axis=0, out=self._sigma_sum)
        data.gram += self._sigma_sum
        np.matmul(self._g, c, out=data.linear)
        self._linear_constant += offsets
        np.matmul(self._s2, sigma.reshape(self.p, -1), out=data._cone_flat)
        return data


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
    """Reduce finite arrays (``c`` (p, m+1), symmetric PSD ``sigma`` (p, m+1, m+1), ...) to a new :class:`FilterData`."""
    p, width = c.shape
    reduction = FilterReduction(p, width - 1, beta_half=beta_half, rho=rho, chance=chance)
    return reduction.reduce(c, sigma, v_des, v_nom, w, h, z)


def fallback_input(data: FilterData, u_min: FloatArray, u_max: FloatArray) -> FloatArray:
    r"""The unconstrained minimiser of the tracking objective, clipped to the bounds.

    :math:`\arg\min_u x^\top G x` solves :math:`2 Q u = -\text{gradient}`; with a singular
    :math:`Q` the least-squares (minimum-norm) solution is taken. For ``m = 1`` this is the
    clipped closed form of paper eq. (14).
    """
    target = np.linalg.lstsq(2.0 * data.hessian, -data.gradient, rcond=None)[0]
    return np.minimum(np.maximum(target, u_min), u_max)
