r"""Export of a fitted :class:`~flatgp_torch.gp.sparse_model.SparseControlAffineGP` to a posterior file.

The file is of the sparse kind of :mod:`~flatgp_torch.gp.posterior_file`: the inducing points
:math:`Z`, :math:`w = L^{-\top}\mu`, :math:`L L^\top = K_{ZZ} + \epsilon I` (rebuilt in float64 by
:func:`~flatgp_torch.gp.sparse_arrays.sparse_posterior_arrays` with the numpy kernels the runtime
evaluates), :math:`m(Z)`, the strategy's jitter :math:`\epsilon` and the lower-triangular
:math:`R` of the whitened variational covariance :math:`S = R R^\top`, the model's own Cholesky
parameter (no refactorisation of :math:`S`, which may be singular). The runtime,
:class:`~flatgp_torch.gp.posterior.AffinePosterior`, then evaluates gpytorch's predictive latent
mean and variance (without the likelihood's noise) in the affine form.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gpytorch.variational import CholeskyVariationalDistribution

from flatgp_torch.gp.conversion import mean_from_gpytorch
from flatgp_torch.gp.posterior_file import PosteriorFile, write_posterior_file
from flatgp_torch.gp.sparse_arrays import sparse_posterior_arrays
from flatgp_torch.gp.sparse_model import SparseControlAffineGP

__all__ = ["export_sparse_posterior"]


def export_sparse_posterior(
    model: SparseControlAffineGP,
    path: str | os.PathLike[str],
    *,
    user_metadata: Mapping[str, Any],
    max_cholesky_size: int,
) -> Path:
    r"""Write the sparse posterior of ``model`` to ``path`` (atomically); return the path.

    :param user_metadata: JSON-serialisable metadata, stored under ``"user"`` (checked by the caller,
        :func:`~flatgp_torch.gp.export.export_posterior`).
    :param max_cholesky_size: the largest number :math:`M` of inducing points to factorise.
    :raises ValueError: for more than ``max_cholesky_size`` inducing points, non-finite
        variational parameters, or what :func:`~flatgp_torch.gp.sparse_arrays.sparse_posterior_arrays`
        refuses.
    """
    if model.num_inducing > max_cholesky_size:
        raise ValueError(
            f"the model has M={model.num_inducing} inducing points, more than "
            f"max_cholesky_size={max_cholesky_size}"
        )
    arrays = sparse_posterior_arrays(model)
    distribution = model.variational_strategy._variational_distribution
    if not isinstance(distribution, CholeskyVariationalDistribution):
        raise TypeError(
            "the variational distribution must be a CholeskyVariationalDistribution, got "
            f"{type(distribution).__name__}"
        )
    factor = distribution.chol_variational_covar.detach().to("cpu", torch.float64).tril()
    variational_factor = factor.numpy().copy()
    _, prior_mean_inducing = mean_from_gpytorch(
        copy.deepcopy(model.mean_module).to(torch.float64),
        torch.from_numpy(arrays.inducing_points),
    )
    for name, value in (("mean", arrays.mean_weights), ("covariance factor", variational_factor)):
        if not np.all(np.isfinite(value)):
            raise ValueError(f"the variational {name} of the sparse model is not finite")
    contents = PosteriorFile(
        train_inputs=arrays.inducing_points,
        num_inputs=arrays.num_inputs,
        weights=arrays.mean_weights,
        cholesky_factor=arrays.cholesky,
        prior_mean_train=prior_mean_inducing,
        noise=arrays.noise,
        alpha_kernel=arrays.alpha_kernel,
        beta_kernels=arrays.beta_kernels,
        mean=arrays.mean,
        jitter=arrays.jitter,
        user_metadata=user_metadata,
        variational_factor=variational_factor,
    )
    return write_posterior_file(path, contents)
