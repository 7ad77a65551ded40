r"""The per-step currency of the control path: the GP posterior at a flat state, affine in the input.

At a flat state :math:`z` the posterior of the flat input :math:`\psi(z, u)` has a mean affine in
:math:`u` and a variance quadratic in :math:`u` (paper eqs. (11)-(12)); with :math:`\bar u = [1, u]`,

.. math::

    \mathrm{mean}(u) = c^\top \bar u, \qquad \mathrm{var}(u) = \bar u^\top \Sigma\, \bar u .

:class:`AffineForm` holds ``c`` with shape ``(..., m + 1)`` and ``Sigma`` ``(..., m + 1, m + 1)``
for ``m`` inputs and any batch shape ``...``. It is a named tuple, so that
``c, Sigma = posterior.affine_form(z)`` unpacks it as before; a system with ``p`` flat outputs
adds one axis in front of the last (``c (..., p, m + 1)``, ``Sigma (..., p, m + 1, m + 1)``),
the same value with more axes.

For one state and one input the controllers and filters read the five numbers
:math:`(c_0, c_1, \Sigma_{00}, \Sigma_{01}, \Sigma_{11})` as Python floats, the fast path of a
control step: :class:`SingleInputForm`, made by :meth:`AffineForm.single_input`, the one place
the ``(2,)`` / ``(2, 2)`` shapes are checked (:func:`check_single_input`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["AffineForm", "SingleInputForm", "check_single_input"]

FloatArray = NDArray[np.float64]


def check_single_input(
    c: ArrayLike, Sigma: ArrayLike, batched: bool = False
) -> tuple[FloatArray, FloatArray]:
    """``c`` and ``Sigma`` as float arrays of shapes ``(2,)`` and ``(2, 2)`` (``batched``:
    ``(B, 2)`` and ``(B, 2, 2)``); raises ValueError naming both shapes otherwise."""
    c = np.asarray(c, dtype=np.float64)
    sigma = np.asarray(Sigma, dtype=np.float64)
    if not batched and c.shape == (2,) and sigma.shape == (2, 2):  # the per-step case, first
        return c, sigma
    if c.shape[-1:] != (2,):
        raise ValueError(
            f"the affine form supports one input (m = 1): c must have shape (..., 2), got {c.shape}"
        )
    batch = c.shape[:1] if batched else ()
    if c.shape != (*batch, 2) or sigma.shape != (*batch, 2, 2):
        raise ValueError(
            f"expected c {(*batch, 2)} and Sigma {(*batch, 2, 2)} of the affine form, got "
            f"{c.shape} and {sigma.shape}"
        )
    return c, sigma


class SingleInputForm(NamedTuple):
    r"""One state, one input: :math:`\mathrm{mean}(u) = c_0 + c_1 u`,
    :math:`\mathrm{var}(u) = s_{00} + 2 s_{01} u + s_{11} u^2`, as Python floats.

    In the paper's notation :math:`\gamma = (c_0, c_1, s_{00}, 2 s_{01}, s_{11})`.
    """

    c0: float
    c1: float
    s00: float
    s01: float
    s11: float

    def is_finite(self) -> bool:
        return all(map(math.isfinite, self))

    def mean(self, u: float) -> float:
        return self.c0 + self.c1 * u

    def variance(self, u: float) -> float:
        return self.s00 + (2.0 * self.s01 + self.s11 * u) * u

    def objective_14(self, v_des: float) -> tuple[float, float]:
        r"""Coefficients :math:`(a, b)` of objective (14), :math:`a u^2 + b u`,

        .. math:: a = \gamma_2^2 + \gamma_5, \qquad b = 2 \gamma_1 \gamma_2 - 2 \gamma_2 v_{des}
            + \gamma_4 .
        """
        c1 = self.c1
        return c1 * c1 + self.s11, 2.0 * (self.c0 * c1 - c1 * v_des + self.s01)


class AffineForm(NamedTuple):
    r"""``c (..., m + 1)`` and symmetric PSD ``Sigma (..., m + 1, m + 1)``: see the module docstring."""

    c: FloatArray
    Sigma: FloatArray

    @property
    def num_inputs(self) -> int:
        return int(np.shape(self.c)[-1]) - 1

    def tracking_objective(self, v_des: ArrayLike) -> tuple[FloatArray, FloatArray]:
        r"""Coefficients :math:`(H, g)` of the expected tracking error of one state,
        :math:`u^\top H u + g^\top u` + const, the multi-output objective (14).

        With ``c (p, m + 1)``, ``Sigma (p, m + 1, m + 1)`` (or the ``(m + 1,)`` and
        ``(m + 1, m + 1)`` of one output), :math:`\bar u = [1, u]` and the shifted means
        :math:`\tilde c_i = c_i - v_{des,i} e_0`,

        .. math::

            J(u) = \sum_i \mathbb E\bigl[(\psi_i(z, u) - v_{des,i})^2\bigr]
            = \sum_i (\tilde c_i^\top \bar u)^2 + \bar u^\top \Sigma_i \bar u
            = \bar u^\top G \bar u, \qquad
            G = \sum_i \tilde c_i \tilde c_i^\top + \tfrac12 (\Sigma_i + \Sigma_i^\top),

        so :math:`H = G_{uu}` (``(m, m)``, PSD) and :math:`g = 2 G_{u0}` (``(m,)``). For
        :math:`m = p = 1` these are :meth:`SingleInputForm.objective_14`'s :math:`(a, b)`.
        """
        c = np.asarray(self.c, dtype=np.float64)
        width = c.shape[-1]
        shifted = c.reshape(-1, width).copy()
        shifted[:, 0] -= np.asarray(v_des, dtype=np.float64).reshape(-1)
        sigma = np.asarray(self.Sigma, dtype=np.float64).reshape(-1, width, width)
        gram = shifted.T @ shifted + 0.5 * (sigma + np.swapaxes(sigma, -1, -2)).sum(axis=0)
        return gram[1:, 1:], 2.0 * gram[1:, 0]

    def single_input(self) -> SingleInputForm:
        r"""The five numbers of one state and one input as floats, :math:`\Sigma` symmetrised.

        Raises ValueError unless ``c`` is ``(2,)`` and ``Sigma`` ``(2, 2)``.
        """
        c, sigma = check_single_input(self.c, self.Sigma)
        (c0, c1), ((s00, s01), (s10, s11)) = c.tolist(), sigma.tolist()
        return SingleInputForm._make((c0, c1, s00, 0.5 * (s01 + s10), s11))  # _make: C-level
