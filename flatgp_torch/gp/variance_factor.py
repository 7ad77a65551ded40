r"""The variance correction of a posterior as a difference of squares of one factor product.

Both kinds of posterior of :mod:`~flatgp_torch.gp.posterior` have a latent variance
:math:`\kappa + k^\top Q\, k` with the kernel vector :math:`k` of the query and

.. math::

    Q_{\text{exact}} = -L^{-\top} L^{-1} \quad (L L^\top = K + \sigma^2 I), \qquad
    Q_{\text{sparse}} = L^{-\top} (S - I) L^{-1} \quad (L L^\top = K_{ZZ} + \epsilon I,\ S = R R^\top).

With the eigendecomposition :math:`S - I = U D U^\top` (eigenvalues ascending) and
:math:`H = |D|^{1/2} U^\top L^{-1}`, split into the rows :math:`H_-` of the :math:`p` negative
eigenvalues and the rest :math:`H_+`,

.. math::

    Q = H_+^\top H_+ - H_-^\top H_-, \qquad
    k^\top Q\, k = \lVert H_+ k \rVert^2 - \lVert H_- k \rVert^2,

one product :math:`h = H k` per query (:math:`N^2` multiply-adds; the factors
:math:`\lVert R^\top L^{-1} k \rVert^2 - \lVert L^{-1} k \rVert^2` need two). The exact posterior
is the case :math:`H = H_- = L^{-1}`, :math:`p = N` (triangular, so a product can skip the zeros).

Why not the stored :math:`Q` itself: :math:`\kappa + k^\top Q k` cancels where the posterior
variance is small, and the rounding error of :math:`k^\top Q k` grows with
:math:`|k|^\top |Q|\, |k|`, that of the squares only with :math:`|h|` times :math:`|H|\,|k|`
(gpytorch itself evaluates :math:`(L^{-1}k)^\top (S - I) (L^{-1}k)`). Measured against gpytorch's
predictive variance, largest absolute error at :math:`M` = 256 / 512 / 1024 (random whitened
:math:`\mu` and dense :math:`R = 0.5 I + \dots`, variances 0.3-6; and :math:`S \approx 0` with
queries at inducing points, variances ~1e-6):

* inducing points at every one of :math:`M` data points (``tests/gp/test_sparse_posterior.py``):
  stored :math:`Q` 5.0e-8 / 7.1e-8 / 1.4e-7, near-zero 3.7e-8 / 7.6e-8 / 8.8e-8; this form
  5.2e-10 / 5.0e-10 / 6.9e-10 (the two-factor form's to two digits), near-zero below 1e-12;
* inducing points among :math:`4M` random inputs (``benchmarks/bench_sparse.py``): stored
  :math:`Q` 2.3e-11 / 2.9e-9 / 2.4e-8, near-zero 2.1e-10 / 4.7e-8 / 2.3e-7; this form 5e-13 /
  2e-11 / 4e-11, near-zero below 5e-12.

So this form stays within 1e-9 absolute (2e-9 relative) where the stored :math:`Q` breaks 1e-8.
Building :math:`H` (an eigendecomposition and a product, :math:`O(M^3)`) happens once, at load:
about 1.5 s at :math:`M = 1024` on one thread.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.blas import dtrmv
from scipy.linalg.lapack import dtrtri

__all__ = [
    "VarianceFactor",
    "exact_variance_factor",
    "lower_triangular_rows",
    "sparse_variance_factor",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class VarianceFactor:
    r""":math:`Q = H_+^\top H_+ - H_-^\top H_-` (module docstring).

    :ivar matrix: ``(N, N)`` :math:`H` in Fortran order (its ``.T`` is C-ordered, the right
        operand of one BLAS product per query), rows :math:`H_-` first.
    :ivar num_negative: :math:`p`, the number of rows of :math:`H_-`.
    :ivar triangular: whether :math:`H` is lower-triangular (the exact posterior's
        :math:`L^{-1}`, explicit zeros above the diagonal).
    """

    matrix: FloatArray
    num_negative: int
    triangular: bool


def lower_triangular_rows(factor: FloatArray, rows: FloatArray) -> FloatArray:
    r"""``rows (R, N)`` overwritten by :math:`(L\, r_j)^\top` for the lower-triangular Fortran-ordered
    ``factor`` :math:`L`, one BLAS ``dtrmv`` per row (returns ``rows``).

    For the few rows of one query this reads only the triangle and packs nothing, where the
    dense ``(R, N) @ (N, N)`` product packs the whole factor, zeros included (one thread: two
    rows 18 against 36 us at ``N = 250``, 62 against 160 at 500, equal at 100; three rows 29
    against 51 at 250); a batch of queries is faster as one GEMM or TRMM.
    """
    for j, row in enumerate(rows):  # in place for a contiguous row; assigned in any case
        rows[j] = dtrmv(factor, row, lower=1, overwrite_x=1)
    return rows


def exact_variance_factor(cholesky_factor: FloatArray) -> VarianceFactor:
    r""":math:`H = L^{-1}`, all rows negative: :math:`Q = -(K + \sigma^2 I)^{-1}`."""
    return VarianceFactor(_lower_triangular_inverse(cholesky_factor), len(cholesky_factor), True)


def sparse_variance_factor(
    cholesky_factor: FloatArray, variational_factor: FloatArray
) -> VarianceFactor:
    r""":math:`H = |D|^{1/2} U^\top L^{-1}` of :math:`S - I = U D U^\top`, :math:`S = R R^\top`
    (``variational_factor`` :math:`R`): :math:`Q = L^{-\top}(S - I) L^{-1}`."""
    middle = variational_factor @ variational_factor.T
    middle[np.diag_indices_from(middle)] -= 1.0
    eigenvalues, vectors = np.linalg.eigh(middle)
    matrix = np.sqrt(np.abs(eigenvalues))[:, None] * vectors.T
    matrix = np.asfortranarray(matrix @ _lower_triangular_inverse(cholesky_factor))
    return VarianceFactor(matrix, int(np.count_nonzero(eigenvalues < 0.0)), False)


def _lower_triangular_inverse(factor: FloatArray) -> FloatArray:
    """:math:`L^{-1}` (LAPACK ``dtrtri``) in Fortran order, strict upper triangle zeroed.

    Only the lower triangle of ``factor`` is read. The dense-product path of a query needs
    the explicit zeros; TRMM ignores them.
    """
    inverse, info = dtrtri(factor, lower=1)
    if info != 0:
        raise ValueError(f"cholesky_factor is singular (LAPACK dtrtri info={info})")
    for column in range(1, inverse.shape[1]):
        inverse[:column, column] = 0.0
    return inverse
