r"""The arrays a numpy runtime needs to evaluate a fitted :class:`~flatgp_torch.gp.sparse_model.SparseControlAffineGP`.

With the inducing points :math:`Z` (``M`` rows ``[z, u]``), the strategy's jitter
:math:`\epsilon`, :math:`L L^\top = K_{ZZ} + \epsilon I`, the whitened variational mean
:math:`\mu` and factor :math:`R` (:math:`S = R R^\top`), gpytorch's predictive latent
distribution at :math:`x = [z, u]`, with :math:`k = k(Z, x)`, is

.. math::

    \mathbb E[\psi(x)] = m(x) + k^\top w, \quad w = L^{-\top} \mu, \qquad
    \operatorname{Var}[\psi(x)] = k(x, x) + \epsilon + k^\top Q\, k, \quad
    Q = L^{-\top} (S - I) L^{-1},

i.e. :math:`k(x, x) + \epsilon - \lVert L^{-1} k \rVert^2 + \lVert R^\top L^{-1} k \rVert^2`.
As :math:`k = a_0(z) + \sum_j u_j a_j(z)` with :math:`a_0 = k_\alpha(Z_z, z)` and
:math:`a_j = k_{\beta_j}(Z_z, z) \odot Z_{u_j}`, the affine form of the exact posterior carries
over: mean coefficients :math:`c_0 = m_\alpha(z) + a_0^\top w`, :math:`c_j = m_{\beta_j}(z) +
a_j^\top w`, and :math:`\Sigma_{cd} = \delta_{cd}\, \kappa_c + \delta_{c0}\delta_{d0}\,\epsilon
+ a_c^\top Q\, a_d` with :math:`\kappa_0 = k_\alpha(z, z)`, :math:`\kappa_j = k_{\beta_j}(z, z)`:
per query :math:`O(M n + M^2 m^2)` (the runtime evaluates :math:`a_c^\top Q\, a_d` through a factor of
:math:`Q`, :mod:`~flatgp_torch.gp.variance_factor`). :math:`K_{ZZ}` is rebuilt with the numpy kernels of
:mod:`~flatgp_torch.gp.np_kernels`, so a runtime that evaluates :math:`k` with them evaluates
exactly the kernel the factor was built from.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import torch
from gpytorch.likelihoods import GaussianLikelihood
from numpy.typing import NDArray

from flatgp_torch.gp.conversion import (
    control_affine_gram,
    mean_from_gpytorch,
    stationary_kernel_from_gpytorch,
)
from flatgp_torch.gp.np_kernels import StationaryKernel
from flatgp_torch.gp.posterior_file import MeanSpec
from flatgp_torch.gp.sparse_model import SparseControlAffineGP

__all__ = ["SparsePosteriorArrays", "sparse_posterior_arrays"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SparsePosteriorArrays:
    r"""Everything the formulas above need, in float64.

    :ivar inducing_points: ``(M, n + m)`` :math:`Z`.
    :ivar num_inputs: :math:`m`.
    :ivar alpha_kernel: :math:`k_\alpha` as a numpy kernel.
    :ivar beta_kernels: :math:`k_{\beta_j}` (one shared, or ``m``).
    :ivar mean: the prior mean :math:`m`.
    :ivar noise: the likelihood's noise variance :math:`\sigma_\eta^2` (not part of the latent variance).
    :ivar jitter: :math:`\epsilon`.
    :ivar cholesky: ``(M, M)`` lower :math:`L`.
    :ivar whitened_mean: ``(M,)`` :math:`\mu`.
    :ivar variational_covariance: ``(M, M)`` :math:`S = R R^\top`.
    :ivar mean_weights: ``(M,)`` :math:`w = L^{-\top}\mu`.
    """

    inducing_points: FloatArray
    num_inputs: int
    alpha_kernel: StationaryKernel
    beta_kernels: tuple[StationaryKernel, ...]
    mean: MeanSpec
    noise: float
    jitter: float
    cholesky: FloatArray
    whitened_mean: FloatArray
    variational_covariance: FloatArray
    mean_weights: FloatArray


def sparse_posterior_arrays(model: SparseControlAffineGP) -> SparsePosteriorArrays:
    r"""The :class:`SparsePosteriorArrays` of a fitted sparse model (read in a float64 copy of it).

    :raises TypeError: for another model type or a likelihood that is not a ``GaussianLikelihood``.
    :raises ValueError: for unsupported block kernels or mean modules (as the exact export), or
        if :math:`K_{ZZ} + \epsilon I` is not positive definite.
    """
    if not isinstance(model, SparseControlAffineGP):
        raise TypeError(f"model must be a SparseControlAffineGP, got {type(model).__name__}")
    if type(model.likelihood) is not GaussianLikelihood:
        raise TypeError(
            f"model.likelihood must be a GaussianLikelihood, got {type(model.likelihood).__name__}"
        )
    model = copy.deepcopy(model).to(torch.float64)
    kernel, strategy = model.covar_module, model.variational_strategy
    num_inputs = kernel.num_inputs
    inducing = strategy.inducing_points.detach().cpu()
    state_dim = inducing.size(-1) - num_inputs
    alpha = stationary_kernel_from_gpytorch(kernel.alpha_kernel, state_dim, "alpha_kernel")
    betas = tuple(
        stationary_kernel_from_gpytorch(beta, state_dim, f"beta_kernels[{j}]")
        for j, beta in enumerate(kernel.beta_kernels)
    )
    mean, _ = mean_from_gpytorch(model.mean_module, inducing)
    points = inducing.numpy()
    jitter = float(strategy.jitter_val)
    gram = control_affine_gram(alpha, betas, points, points, num_inputs)
    gram[np.diag_indices_from(gram)] += jitter
    try:
        cholesky = np.linalg.cholesky(gram)
    except np.linalg.LinAlgError:
        raise ValueError(
            f"K_ZZ + {jitter:g} I of the M={len(points)} inducing points is not positive definite"
        ) from None
    with torch.no_grad():
        distribution = strategy.variational_distribution
        whitened_mean = distribution.mean.cpu().numpy().copy()
        covariance = distribution.covariance_matrix.cpu().numpy().copy()
    mean_weights = scipy.linalg.solve_triangular(cholesky, whitened_mean, lower=True, trans="T")
    return SparsePosteriorArrays(
        inducing_points=points.copy(),
        num_inputs=num_inputs,
        alpha_kernel=alpha,
        beta_kernels=betas,
        mean=mean,
        noise=float(model.likelihood.noise.detach().reshape(-1)[0]),
        jitter=jitter,
        cholesky=cholesky,
        whitened_mean=whitened_mean,
        variational_covariance=covariance,
        mean_weights=mean_weights,
    )
