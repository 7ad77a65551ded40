r"""Conversion of gpytorch modules into the numpy kernels and mean specs of the runtime.

A supported block kernel (RBF or Matern 1/2, 3/2, 5/2, bare or in a ``ScaleKernel``, ARD or not)
becomes a :class:`~flatgp_torch.gp.np_kernels.StationaryKernel`; a ``ZeroMean``, ``ConstantMean``
or :class:`~flatgp_torch.gp.means.AffineMean` becomes a
:class:`~flatgp_torch.gp.posterior_file.MeanSpec`. :func:`control_affine_gram` evaluates the
control-affine kernel (10) with those numpy blocks, the same arithmetic the runtime uses.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import numpy as np
import torch
from gpytorch.kernels import Kernel, MaternKernel, RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean, Mean, ZeroMean
from numpy.typing import NDArray

from flatgp_torch.gp.means import AffineMean
from flatgp_torch.gp.np_kernels import SUPPORTED_KERNELS_TEXT, StationaryKernel
from flatgp_torch.gp.posterior_file import MeanSpec

__all__ = ["control_affine_gram", "mean_from_gpytorch", "stationary_kernel_from_gpytorch"]

FloatArray = NDArray[np.float64]

_MATERN_PROFILES = {0.5: "matern12", 1.5: "matern32", 2.5: "matern52"}


def stationary_kernel_from_gpytorch(kernel: Kernel, state_dim: int, where: str) -> StationaryKernel:
    """Convert a supported gpytorch block kernel; anything else is refused with the supported list."""
    outer, base, outputscale = kernel, kernel, 1.0
    if type(kernel) is ScaleKernel:
        base = kernel.base_kernel
        scale = kernel.outputscale.detach().reshape(-1)
        if scale.numel() != 1:
            raise ValueError(
                f"{where}: batched kernels are not supported (outputscale {tuple(scale.shape)})"
            )
        outputscale = float(scale[0])
    if type(base) is RBFKernel:
        profile = "rbf"
    elif type(base) is MaternKernel and base.nu in _MATERN_PROFILES:
        profile = _MATERN_PROFILES[base.nu]
    else:
        name = type(base).__name__ + (f"(nu={base.nu})" if type(base) is MaternKernel else "")
        if base is not kernel:
            name = f"ScaleKernel({name})"
        raise ValueError(
            f"{where}: unsupported block kernel {name}; supported: {SUPPORTED_KERNELS_TEXT}"
        )
    lengthscale = base.lengthscale.detach().to(device="cpu", dtype=torch.float64).reshape(-1)
    if base.lengthscale.dim() > 2:
        raise ValueError(
            f"{where}: batched kernels are not supported (lengthscale {tuple(base.lengthscale.shape)})"
        )
    dims = None if outer.active_dims is None else tuple(int(d) for d in outer.active_dims.tolist())
    if (
        base is not outer
        and base.active_dims is not None
        and (dims is None or tuple(base.active_dims.tolist()) != dims)
    ):
        raise ValueError(
            f"{where}: set active_dims on the ScaleKernel, not only on its base kernel "
            "(ScaleKernel ignores the base kernel's active_dims)"
        )
    block = StationaryKernel(profile, lengthscale.numpy(), outputscale, dims)
    try:
        block.check_state_dim(state_dim)
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None
    return block


def mean_from_gpytorch(mean: Mean, inputs: torch.Tensor) -> tuple[MeanSpec, FloatArray]:
    """The spec of a supported mean module and its values at the training ``inputs``."""
    num_train = inputs.shape[0]
    if type(mean) is ZeroMean:
        return MeanSpec("zero"), np.zeros(num_train)
    if type(mean) is ConstantMean:
        constant = mean.constant.detach().to(dtype=torch.float64).reshape(-1)
        if constant.numel() != 1:
            raise ValueError(
                f"batched ConstantMean is not supported (constant {tuple(mean.constant.shape)})"
            )
        value = float(constant[0])
        return MeanSpec("constant", constant=value), np.full(num_train, value)
    if isinstance(mean, AffineMean):
        if mean.spec is not None:
            try:
                json.dumps(mean.spec, allow_nan=False)
            except (TypeError, ValueError) as error:
                raise TypeError(f"AffineMean.spec must be JSON-serialisable: {error}") from None
        with torch.no_grad():
            values = mean(inputs).detach().to(dtype=torch.float64).reshape(-1)
        return MeanSpec("affine", system=mean.spec), values.numpy().copy()
    raise TypeError(
        f"unsupported mean module {type(mean).__name__}; supported: ZeroMean, ConstantMean, AffineMean"
    )


def control_affine_gram(
    alpha_kernel: StationaryKernel,
    beta_kernels: Sequence[StationaryKernel],
    inputs1: FloatArray,
    inputs2: FloatArray,
    num_inputs: int,
) -> FloatArray:
    r""":math:`K_\alpha(Z_1, Z_2) + \sum_j (u_{1j} u_{2j}^\top) \odot K_{\beta_j}(Z_1, Z_2)` from inputs ``[z, u]``."""
    z1, u1 = inputs1[:, :-num_inputs], inputs1[:, -num_inputs:]
    z2, u2 = inputs2[:, :-num_inputs], inputs2[:, -num_inputs:]
    gram = alpha_kernel.gram(z1, z2)
    beta_grams = [beta.gram(z1, z2) for beta in beta_kernels]
    for j in range(num_inputs):
        beta_gram = beta_grams[0 if len(beta_grams) == 1 else j]
        gram += u1[:, j, None] * beta_gram * u2[None, :, j]
    return gram
