r"""Export of a fitted control-affine GP (gpytorch) to a posterior file.

The model's hyperparameters are converted into the numpy block kernels of
:mod:`flatgp_torch.gp.np_kernels`, with which

.. math::

    K = K_\alpha + \sum_{j=1}^m (u_j u_j^\top) \odot K_{\beta_j}, \qquad
    L L^\top = K + \sigma^2 I, \qquad a = (K + \sigma^2 I)^{-1} (y - m(X))

are rebuilt in float64 at the training inputs, so that the runtime
(:class:`flatgp_torch.gp.posterior.AffinePosterior`) evaluates exactly the kernels the factor was
built from. The file layout is :mod:`flatgp_torch.gp.posterior_file`. This module, unlike the
runtime, imports torch and gpytorch.
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gpytorch.likelihoods import GaussianLikelihood
from gpytorch.models import ExactGP

from flatgp_torch.gp.conversion import (
    control_affine_gram,
    mean_from_gpytorch,
    stationary_kernel_from_gpytorch,
)
from flatgp_torch.gp.defaults import MAX_CHOLESKY_SIZE
from flatgp_torch.gp.kernels import ControlAffineKernel
from flatgp_torch.gp.multi_output_file import write_multi_output_file
from flatgp_torch.gp.posterior_file import PosteriorFile, write_posterior_file
from flatgp_torch.gp.sparse_export import export_sparse_posterior
from flatgp_torch.gp.sparse_model import SparseControlAffineGP

__all__ = ["export_posterior", "posterior_contents"]

#: Relative jitters (times the mean of diag(K + sigma^2 I)) tried after a failed Cholesky.
_JITTERS = (1e-10, 1e-9, 1e-8, 1e-7, 1e-6)


def export_posterior(
    model: ExactGP | SparseControlAffineGP | Sequence[ExactGP],
    path: str | os.PathLike[str],
    *,
    metadata: Mapping[str, Any] | None = None,
    max_cholesky_size: int = MAX_CHOLESKY_SIZE,
) -> Path:
    r"""Write the exact float64 posterior of a fitted control-affine GP to a safetensors file.

    ``model`` may also be a sequence of such models, one per flat output (e.g.
    :attr:`~flatgp_torch.gp.multi_output.MultiOutputFit.models`): one model is written as itself;
    :math:`p \ge 2` go to ONE file, one section per output
    (:mod:`~flatgp_torch.gp.multi_output_file`), each exported as below.

    :math:`K + \sigma^2 I` is rebuilt in float64 (from a float64 copy of the model, whatever its
    dtype) from the model's hyperparameters with the same
    numpy kernels the runtime evaluates, factorised by an exact Cholesky decomposition
    (``torch.linalg.cholesky_ex``; on failure a jitter of
    :math:`10^{-10}, \dots, 10^{-6}` times the mean diagonal is added, and the one used is
    recorded under ``"cholesky"`` in the metadata) and :math:`a = (K + \sigma^2 I)^{-1}(y - m(X))`
    is solved with it. No conjugate gradients, whatever ``gpytorch.settings`` say.
    A :class:`~flatgp_torch.gp.sparse_model.SparseControlAffineGP` is written as a sparse posterior
    by :func:`~flatgp_torch.gp.sparse_export.export_sparse_posterior` (``max_cholesky_size`` then
    bounds its :math:`M` inducing points).

    :param model: a :class:`~flatgp_torch.gp.sparse_model.SparseControlAffineGP`, or a non-batched ``ExactGP`` whose ``covar_module`` is a
        :class:`~flatgp_torch.ControlAffineKernel` with supported block kernels (RBF, Matern
        1/2, 3/2, 5/2, each bare or in a ``ScaleKernel``, ARD or not), a ``GaussianLikelihood``
        and a ``ZeroMean``, ``ConstantMean`` or :class:`~flatgp_torch.AffineMean`.
    :param path: destination, written atomically (temporary file, fsync, rename).
    :param metadata: JSON-serialisable user metadata stored under ``"user"``.
    :param max_cholesky_size: largest number of training points to factorise (the factor takes
        :math:`8 N^2` bytes; default :data:`~flatgp_torch.gp.defaults.MAX_CHOLESKY_SIZE`, the
        config passes ``gp.max_cholesky_size``); larger models are refused rather than approximated.
    :returns: ``path`` as a :class:`~pathlib.Path`.
    """
    user_metadata = _json_metadata(metadata)
    if isinstance(model, SparseControlAffineGP):
        return export_sparse_posterior(
            model, path, user_metadata=user_metadata, max_cholesky_size=max_cholesky_size
        )
    outputs = list(model) if isinstance(model, Sequence) else [model]
    if len(outputs) == 1:
        contents = posterior_contents(outputs[0], user_metadata, max_cholesky_size)
        return write_posterior_file(path, contents)
    sections = [posterior_contents(output, {}, max_cholesky_size) for output in outputs]
    return write_multi_output_file(path, sections, user_metadata)


def posterior_contents(
    model: ExactGP, user_metadata: Mapping[str, Any], max_cholesky_size: int
) -> PosteriorFile:
    """The :class:`~flatgp_torch.gp.posterior_file.PosteriorFile` of one model (see
    :func:`export_posterior`)."""
    # Transformed hyperparameters (softplus of the raw values) are evaluated in float64 too.
    model = copy.deepcopy(model).to(torch.float64)
    kernel = model.covar_module
    if not isinstance(kernel, ControlAffineKernel):
        raise TypeError(
            f"model.covar_module must be a ControlAffineKernel, got {type(kernel).__name__}"
        )
    likelihood = model.likelihood
    if type(likelihood) is not GaussianLikelihood:
        raise TypeError(
            f"model.likelihood must be a GaussianLikelihood, got {type(likelihood).__name__}"
        )
    inputs = model.train_inputs[0].detach().to(device="cpu", dtype=torch.float64)
    targets = model.train_targets.detach().to(device="cpu", dtype=torch.float64)
    if inputs.dim() != 2 or targets.dim() != 1:
        raise ValueError(
            f"export_posterior needs a non-batched model, got train inputs of shape {tuple(inputs.shape)}; "
            "select one GP of the batch first"
        )
    num_train, width = inputs.shape
    finite = torch.isfinite(inputs).all(dim=-1) & torch.isfinite(targets)
    if not bool(finite.all()):
        row = int(torch.nonzero(~finite)[0, 0])
        raise ValueError(f"training data contain NaN or inf (first at row {row})")
    if num_train > max_cholesky_size:
        raise ValueError(
            f"the model has N={num_train} training points, more than max_cholesky_size={max_cholesky_size}"
        )
    if kernel.active_dims is not None and kernel.active_dims.tolist() != list(range(width)):
        raise ValueError(
            f"ControlAffineKernel.active_dims={kernel.active_dims.tolist()} is not supported: "
            "export a model whose train inputs are exactly [z, u]"
        )
    num_inputs = kernel.num_inputs
    state_dim = width - num_inputs
    alpha_kernel = stationary_kernel_from_gpytorch(kernel.alpha_kernel, state_dim, "alpha_kernel")
    beta_kernels = tuple(
        stationary_kernel_from_gpytorch(beta, state_dim, f"beta_kernels[{j}]")
        for j, beta in enumerate(kernel.beta_kernels)
    )
    noise = likelihood.noise.detach().to(torch.float64).reshape(-1)
    if noise.numel() != 1:
        raise ValueError(
            f"likelihood.noise must be a single value, got shape {tuple(likelihood.noise.shape)}"
        )
    mean, prior_mean_train = mean_from_gpytorch(model.mean_module, inputs)
    train_inputs = inputs.numpy()
    gram = control_affine_gram(alpha_kernel, beta_kernels, train_inputs, train_inputs, num_inputs)
    gram[np.diag_indices(num_train)] += float(noise[0])
    factor, jitter = _cholesky_with_jitter(torch.from_numpy(gram))
    residual = targets - torch.from_numpy(prior_mean_train)
    weights = torch.cholesky_solve(residual[:, None], factor)[:, 0]
    return PosteriorFile(
        train_inputs=train_inputs,
        num_inputs=num_inputs,
        weights=weights.numpy(),
        cholesky_factor=factor.numpy(),
        prior_mean_train=prior_mean_train,
        noise=float(noise[0]),
        alpha_kernel=alpha_kernel,
        beta_kernels=beta_kernels,
        mean=mean,
        jitter=jitter,
        user_metadata=user_metadata,
    )


def _cholesky_with_jitter(matrix: torch.Tensor) -> tuple[torch.Tensor, float]:
    """Lower Cholesky factor of ``matrix`` (float64) and the jitter that was needed (0.0 if none)."""
    scale = float(torch.diagonal(matrix).mean())
    tried = []
    for relative in (0.0, *_JITTERS):
        jitter = relative * scale
        shifted = (
            matrix + jitter * torch.eye(matrix.shape[0], dtype=matrix.dtype) if jitter else matrix
        )
        factor, info = torch.linalg.cholesky_ex(shifted)
        if int(info) == 0:
            return factor, jitter
        tried.append(jitter)
    raise ValueError(
        f"K + sigma^2 I (N={matrix.shape[0]}) is not positive definite even with jitter "
        f"{tried[-1]:.3g} (tried {', '.join(f'{t:.3g}' for t in tried)})"
    )


def _json_metadata(metadata: Mapping[str, Any] | None) -> dict[str, Any]:
    """``metadata`` as a dict, refused (TypeError) unless it is JSON-serialisable without NaN."""
    user_metadata = dict(metadata or {})
    try:
        json.dumps(user_metadata, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise TypeError(f"metadata must be JSON-serialisable: {error}") from None
    return user_metadata
