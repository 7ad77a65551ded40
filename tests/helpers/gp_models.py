"""Hand-built gpytorch models around a ControlAffineKernel and gpytorch's own predictions of them.

Shared by the tests of the export and of the posterior runtime: the reference is gpytorch's
exact eval-mode prediction, independent of :mod:`flatgp_torch.gp.model` and of the export.
"""

from __future__ import annotations

import gpytorch
import numpy as np
import torch
from gpytorch.kernels import MaternKernel, RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean, ZeroMean

from flatgp_torch.gp.kernels import ControlAffineKernel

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
