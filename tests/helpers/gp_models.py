"""Hand-built gpytorch models around a ControlAffineKernel and gpytorch's own predictions of them.

Shared by the tests of the export and of the posterior runtime: the reference is gpytorch's
exact eval-mode prediction, independent of :mod:`flatgp_torch.gp.model` and of the export.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import gpytorch
import numpy as np
import scipy.linalg
import torch
from gpytorch.kernels import MaternKernel, RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean, ZeroMean

from flatgp_torch.gp.kernels import ControlAffineKernel

if TYPE_CHECKING:
    from flatgp_torch.gp.model import ControlAffineGP

BIG = 10**6  # gpytorch.settings.max_cholesky_size: never CG / Lanczos in the reference


class ExactGPModel(gpytorch.models.ExactGP):
    """The plainest ExactGP around a ControlAffineKernel (independent of ControlAffineGP)."""

    def __init__(self, x, y, kernel, mean):
        super().__init__(x, y, gpytorch.likelihoods.GaussianLikelihood())
        self.covar_module = kernel
        self.mean_module = mean

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def block(profile: str, ard_dims: int | None, scaled: bool, active_dims=None):
    kwargs = {"ard_num_dims": ard_dims, "active_dims": active_dims}
    base = RBFKernel(**kwargs) if profile == "rbf" else MaternKernel(nu=profile, **kwargs)
    return ScaleKernel(base) if scaled else base


def randomise(model: ExactGPModel, rng: np.random.Generator) -> None:
    """Random hyperparameters: lengthscales in [0.5, 2], outputscales in [0.5, 2], noise 1e-3..1e-1."""
    for module in model.modules():
        if isinstance(module, RBFKernel | MaternKernel):
            module.lengthscale = torch.from_numpy(rng.uniform(0.5, 2.0, module.lengthscale.shape))
        if isinstance(module, ScaleKernel):
            module.outputscale = float(rng.uniform(0.5, 2.0))
        if isinstance(module, ConstantMean):
            module.constant = float(rng.normal())
    model.likelihood.noise = float(10 ** rng.uniform(-3, -1))


def make_model(
    rng, *, n=2, m=1, N=60, alpha_kernel=None, beta_kernel=None, mean=None
) -> ExactGPModel:
    x = torch.from_numpy(rng.uniform(-2, 2, (N, n + m)))
    y = torch.from_numpy(np.sin(x[:, 0].numpy()) + x[:, -1].numpy() * np.cos(x[:, 1 % n].numpy()))
    y = y + 0.05 * torch.from_numpy(rng.standard_normal(N))
    kernel = ControlAffineKernel(
        alpha_kernel if alpha_kernel is not None else block("rbf", n, True),
        beta_kernel if beta_kernel is not None else block("rbf", n, True),
        num_inputs=m,
    )
    model = ExactGPModel(x, y, kernel, mean if mean is not None else ZeroMean()).double()
    randomise(model, rng)
    return model


def gpytorch_predict(
    model: ExactGPModel, z: np.ndarray, u: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """gpytorch eval-mode latent mean / variance at [z, u] with exact Cholesky."""
    model.eval()
    x = torch.from_numpy(np.concatenate([z, u], axis=-1))
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(BIG):
        posterior = model(x)
        return posterior.mean.numpy(), posterior.variance.numpy()


def assert_matches_gpytorch(model, posterior, rng, batch=40) -> None:
    n, m = posterior.state_dim, posterior.num_inputs
    z = rng.uniform(-2.5, 2.5, (batch, n))
    u = rng.uniform(-2, 2, (batch, m))
    mean_ref, var_ref = gpytorch_predict(model, z, u)
    mean, var = posterior.predict(z, u)
    np.testing.assert_allclose(mean, mean_ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(var, var_ref, rtol=1e-8, atol=1e-10)
    single_mean, single_var = posterior.predict(z[3], u[3])
    assert single_mean.shape == () and single_var.shape == ()
    np.testing.assert_allclose(
        [single_mean, single_var], [mean_ref[3], var_ref[3]], rtol=1e-8, atol=1e-10
    )


def control_affine_data(num_data: int, seed: int, noise_std: float = 0.05, m: int = 1):
    r""":math:`v = \sin z_0 + 0.5 z_1 + (1 + 0.5 \cos z_0) \sum_j u_j` + noise, z ~ N(0, I), u ~ U(-2, 2)^m."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(num_data, 2))
    u = rng.uniform(-2, 2, size=(num_data, m))
    v = np.sin(z[:, 0]) + 0.5 * z[:, 1] + (1 + 0.5 * np.cos(z[:, 0])) * u.sum(axis=-1)
    v = v + noise_std * rng.normal(size=num_data)
    return torch.from_numpy(np.column_stack([z, u])), torch.from_numpy(v)


def numpy_rbf(
    z1: np.ndarray, z2: np.ndarray, lengthscale: np.ndarray, outputscale: float
) -> np.ndarray:
    d = (z1[:, None, :] - z2[None, :, :]) / lengthscale
    return outputscale * np.exp(-0.5 * np.sum(d**2, axis=-1))


def hyperparameters(model: ControlAffineGP) -> dict[str, np.ndarray]:
    alpha, beta = model.covar_module.alpha_kernel, model.covar_module.beta_kernel_for(0)
    return {
        "alpha_lengthscale": alpha.base_kernel.lengthscale.detach().numpy().reshape(-1),
        "alpha_outputscale": alpha.outputscale.item(),
        "beta_lengthscale": beta.base_kernel.lengthscale.detach().numpy().reshape(-1),
        "beta_outputscale": beta.outputscale.item(),
        "noise": model.likelihood.noise.item(),
    }


def numpy_negative_mll(x: np.ndarray, y: np.ndarray, h: dict[str, np.ndarray]) -> float:
    r"""Independent :math:`\frac{1}{2N}(y^\top K^{-1} y + \log\det K + N\log 2\pi)` (m = 1, zero mean)."""
    z, u = x[:, :-1], x[:, -1]
    k = numpy_rbf(z, z, h["alpha_lengthscale"], h["alpha_outputscale"])
    k += u[:, None] * numpy_rbf(z, z, h["beta_lengthscale"], h["beta_outputscale"]) * u[None, :]
    k += h["noise"] * np.eye(len(y))
    factor = scipy.linalg.cho_factor(k, lower=True)
    quadratic = y @ scipy.linalg.cho_solve(factor, y)
    logdet = 2 * np.sum(np.log(np.diag(factor[0])))
    return 0.5 * (quadratic + logdet + len(y) * math.log(2 * math.pi)) / len(y)
