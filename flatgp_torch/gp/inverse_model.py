r"""The inverse GP of [5] (training side): its training set, the model, and its runtime arrays.

Greeff & Schoellig's robust LQR learns the error of the nominal model's inverse in flat-input
units. In the authors' code (utiasDSL/fmpc_socp, ``testing/testing_gp_jacobians.py``, "Train the
nonlinear term GP (z,v) -> u") the inputs are the flat state and the measured flat input,
:math:`x = (z, v)`, and the target is the commanded minus the measured flat input,

.. math::

    g_i = v_{cmd,i} - v_i = \hat\psi(z_i, u_i) - v_i,

where :math:`\hat\psi(z, u) = \hat\alpha(z) + \hat\beta(z) u` is the flat input the nominal model
predicts for the applied input (the nominal LQR's :math:`v_{des}`, since
:math:`u = \hat\psi^{-1}(z, v_{des})`). At run time the controller commands
:math:`u = \hat\psi^{-1}(z, v_{des} + \mu(z, v_{des}) + v_{rob})`
(``quad_1D/controllers.py``, ``RobustLQR.compute_feedback_input``). Their GP is GPy's
``RBF(ARD=True)`` with zero mean; here it is the same kernel, ``ScaleKernel(RBFKernel(ARD))``
in GPyTorch, with zero or constant mean, fitted with :func:`flatgp_torch.fit_gp`.

When :math:`v_i` is an estimate :math:`\hat v_i` (EKF data), it is both an input and a part of
the target: an errors-in-variables problem. Input noise in :math:`v` pulls the learned slope
:math:`\partial g/\partial v` towards :math:`-1` (the target contains :math:`-\hat v`), so
:math:`1 + \partial\mu/\partial v` can collapse towards 0 (see ``docs/robust_lqr.md``).
"""

from __future__ import annotations

import gpytorch
import numpy as np
import torch
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean, ZeroMean
from numpy.typing import ArrayLike, NDArray

from flatgp_torch.gp.inverse_posterior import InversePosterior
from flatgp_torch.systems.base import FlatSystem

FloatArray = NDArray[np.float64]


def inverse_training_set(
    z: ArrayLike, u: ArrayLike, v: ArrayLike, nominal: FlatSystem
) -> tuple[FloatArray, FloatArray]:
    r"""Inputs :math:`[z_i, v_i]` ``(N, n + 1)`` and targets :math:`\hat\psi(z_i, u_i) - v_i` ``(N,)``.

    ``z`` ``(N, n)``, ``u`` ``(N,)`` and ``v`` ``(N,)`` are the forward training set (e.g.
    :class:`flatgp_torch.data.TrainingData`'s ``z, u, v`` or ``z_true, u, v_true``).
    """
    z = np.asarray(z, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if z.ndim != 2 or u.shape != (z.shape[0],) or v.shape != (z.shape[0],):
        raise ValueError(f"need z (N, n), u (N,), v (N,); got {z.shape}, {u.shape}, {v.shape}")
    targets = np.asarray(nominal.flat_input(z, u), dtype=np.float64) - v
    return np.column_stack([z, v]), targets


class InverseGP(gpytorch.models.ExactGP):
    r"""ExactGP of :math:`g(z, v)` with ``ScaleKernel(RBFKernel(ard_num_dims=n + 1))``.

    Args:
        train_x: ``(N, n + 1)`` inputs :math:`(z, v)`.
        train_y: ``(N,)`` targets :math:`g`.
        constant_mean: a learned constant mean instead of the authors' zero mean.
    """

    def __init__(
        self, train_x: torch.Tensor, train_y: torch.Tensor, *, constant_mean: bool = False
    ) -> None:
        if train_x.dim() != 2 or train_y.shape != train_x.shape[:1]:
            raise ValueError(
                f"need train_x (N, n + 1) and train_y (N,); got {tuple(train_x.shape)}, "
                f"{tuple(train_y.shape)}"
            )
        super().__init__(train_x, train_y, gpytorch.likelihoods.GaussianLikelihood())
        self.mean_module = ConstantMean() if constant_mean else ZeroMean()
        self.covar_module = ScaleKernel(RBFKernel(ard_num_dims=train_x.shape[-1]))
        with torch.no_grad():
            spread = train_x.std(dim=0).clamp_min(1e-3)
            self.covar_module.base_kernel.lengthscale = spread.to(train_x.dtype)
            self.covar_module.outputscale = train_y.var().clamp_min(1e-6)

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def inverse_posterior_arrays(model: InverseGP) -> dict[str, FloatArray]:
    r"""The arrays of :class:`~flatgp_torch.gp.inverse_posterior.InversePosterior`, in float64.

    ``train_inputs`` :math:`X`, ``weights`` :math:`\alpha = (K + \sigma_n^2 I)^{-1}(y - m)`,
    ``cholesky`` :math:`L` (lower), ``lengthscale`` :math:`\ell`, ``outputscale`` :math:`s` and
    ``mean_constant`` :math:`m` and ``noise_variance`` :math:`\sigma_n^2` (shape ``()``), computed with an exact Cholesky factorisation.
    """
    with torch.no_grad():
        x = model.train_inputs[0].detach().to(torch.float64)
        y = model.train_targets.detach().to(torch.float64)
        base = model.covar_module.base_kernel
        lengthscale = base.lengthscale.detach().to(torch.float64).reshape(-1)
        outputscale = model.covar_module.outputscale.detach().to(torch.float64)
        noise = model.likelihood.noise.detach().to(torch.float64).reshape(())
        scaled = x / lengthscale
        gram = outputscale * torch.exp(
            -0.5 * (scaled[:, None, :] - scaled[None, :, :]).square().sum(dim=-1)
        )
        factor = torch.linalg.cholesky(gram + noise * torch.eye(x.shape[0], dtype=x.dtype))
        mean = (
            model.mean_module.constant.detach().to(torch.float64).reshape(())
            if isinstance(model.mean_module, ConstantMean)
            else torch.zeros((), dtype=torch.float64)
        )
        weights = torch.cholesky_solve((y - mean).unsqueeze(-1), factor).squeeze(-1)
    return {
        "train_inputs": np.ascontiguousarray(x.numpy()),
        "weights": weights.numpy(),
        "cholesky": np.ascontiguousarray(factor.numpy()),
        "lengthscale": lengthscale.numpy(),
        "outputscale": outputscale.numpy().reshape(()),
        "mean_constant": mean.numpy(),
        "noise_variance": noise.numpy(),
    }


def inverse_posterior(model: InverseGP) -> InversePosterior:
    """The numpy runtime of a fitted :class:`InverseGP`."""
    arrays = inverse_posterior_arrays(model)
    return InversePosterior(
        arrays["train_inputs"],
        arrays["weights"],
        arrays["cholesky"],
        arrays["lengthscale"],
        float(arrays["outputscale"]),
        float(arrays["mean_constant"]),
        float(arrays["noise_variance"]),
    )
