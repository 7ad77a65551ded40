"""The data-driven initialisation of the GP hyperparameters, against values computed from the data."""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import torch
from gpytorch.constraints import GreaterThan, Interval, Positive
from gpytorch.kernels import RBFKernel, ScaleKernel

from flatgp_torch.gp.defaults import (
    LENGTHSCALE_LOWER_BOUND,
    NOISE_LOWER_BOUND,
    OUTPUTSCALE_LOWER_BOUND,
)
from flatgp_torch.gp.means import AffineMean
from flatgp_torch.gp.model import ControlAffineGP
from tests.helpers.gp_models import (
    control_affine_data,
    hyperparameters,
)

DTYPE = torch.float64


def test_default_initialisation_follows_the_data() -> None:
    x, y = control_affine_data(60, seed=0)
    model = ControlAffineGP(x, y)
    z, u = x[:, :2].numpy(), x[:, 2].numpy()
    second_moment = np.mean(y.numpy() ** 2)
    h = hyperparameters(model)
    np.testing.assert_allclose(h["alpha_lengthscale"], z.std(axis=0, ddof=1), rtol=1e-10)
    np.testing.assert_allclose(h["beta_lengthscale"], z.std(axis=0, ddof=1), rtol=1e-10)
    np.testing.assert_allclose(h["alpha_outputscale"], second_moment / 2, rtol=1e-10)
    np.testing.assert_allclose(
        h["beta_outputscale"], second_moment / (2 * np.mean(u**2)), rtol=1e-10
    )
    np.testing.assert_allclose(h["noise"], 1e-2 * second_moment, rtol=1e-8)
    assert float(model.likelihood.noise_covar.raw_noise_constraint.lower_bound) == pytest.approx(
        NOISE_LOWER_BOUND
    )
    for block in (model.covar_module.alpha_kernel, model.covar_module.beta_kernel_for(0)):
        # gpytorch stores constraint bounds in the default dtype (float32): compare to 1e-7
        outputscale_bound = float(block.raw_outputscale_constraint.lower_bound)
        assert outputscale_bound == pytest.approx(OUTPUTSCALE_LOWER_BOUND, rel=1e-7)
        lengthscale_bound = float(block.base_kernel.raw_lengthscale_constraint.lower_bound)
        assert lengthscale_bound == pytest.approx(LENGTHSCALE_LOWER_BOUND, rel=1e-7)
    assert isinstance(model.mean_module, gpytorch.means.ZeroMean)
    assert model.covar_module.num_inputs == 1 and model.covar_module.shared_beta
    assert model.train_inputs[0] is not None and torch.equal(model.train_inputs[0], x)


def test_initialisation_uses_the_residual_of_the_prior_mean_and_keeps_user_kernels() -> None:
    x, y = control_affine_data(40, seed=1)
    mean = AffineMean(lambda z: torch.sin(z[..., 0]), lambda z: 1.0 + 0 * z[..., 0])
    user_alpha = ScaleKernel(RBFKernel()).to(DTYPE)
    model = ControlAffineGP(x, y, mean_module=mean, alpha_kernel=user_alpha)
    residual = y.numpy() - np.sin(x[:, 0].numpy()) - x[:, 2].numpy()
    assert model.covar_module.alpha_kernel.outputscale.item() == pytest.approx(math.log(2))
    np.testing.assert_allclose(
        hyperparameters(model)["noise"], 1e-2 * np.mean(residual**2), rtol=1e-8
    )


def test_initialise_from_data_sets_user_blocks_and_rejects_unsupported_ones() -> None:
    rng = np.random.default_rng(21)
    x = torch.from_numpy(rng.normal(size=(50, 4)) * [1.0, 3.0, 0.5, 2.0])
    y = torch.from_numpy(rng.normal(size=50))
    alpha = ScaleKernel(gpytorch.kernels.MaternKernel(nu=2.5)).to(DTYPE)  # not ARD
    shared_beta = ScaleKernel(RBFKernel(ard_num_dims=2)).to(DTYPE)
    model = ControlAffineGP(x, y, num_inputs=2, alpha_kernel=alpha, beta_kernel=shared_beta)
    model.initialise_from_data()
    spread = x[:, :2].numpy().std(axis=0, ddof=1)
    second_moment = np.mean(y.numpy() ** 2)
    u_sq = np.mean(x[:, 2:].numpy() ** 2, axis=0).mean()
    assert alpha.base_kernel.lengthscale.item() == pytest.approx(spread.mean(), rel=1e-10)
    assert alpha.outputscale.item() == pytest.approx(second_moment / 2, rel=1e-10)
    np.testing.assert_allclose(shared_beta.base_kernel.lengthscale.detach().numpy()[0], spread)
    assert shared_beta.outputscale.item() == pytest.approx(second_moment / (4 * u_sq), rel=1e-10)
    plain = ControlAffineGP(x, y, num_inputs=2, alpha_kernel=RBFKernel().to(DTYPE))
    with pytest.raises(TypeError, match="alpha_kernel must be a ScaleKernel"):
        plain.initialise_from_data()
    plain.initialise_from_data(alpha=False)


def test_two_inputs_get_one_default_beta_block_each() -> None:
    rng = np.random.default_rng(2)
    x = torch.from_numpy(rng.normal(size=(30, 4)))
    y = torch.from_numpy(rng.normal(size=30))
    model = ControlAffineGP(x, y, num_inputs=2)
    assert len(model.covar_module.beta_kernels) == 2
    u_sq = np.mean(x[:, 2:].numpy() ** 2, axis=0)
    for j in range(2):
        outputscale = model.covar_module.beta_kernel_for(j).outputscale.item()
        assert outputscale == pytest.approx(np.mean(y.numpy() ** 2) / (4 * u_sq[j]), rel=1e-10)


def test_initialise_from_data_tightens_positive_constraints_and_keeps_stricter_ones() -> None:
    x, y = control_affine_data(30, seed=22)
    alpha = ScaleKernel(RBFKernel(ard_num_dims=2)).to(DTYPE)  # gpytorch's Positive() constraints
    strict = RBFKernel(ard_num_dims=2, lengthscale_constraint=GreaterThan(5.0))
    beta = ScaleKernel(strict, outputscale_constraint=Interval(0.0, 1e3)).to(DTYPE)
    model = ControlAffineGP(x, y, alpha_kernel=alpha, beta_kernel=beta)
    assert isinstance(alpha.raw_outputscale_constraint, Positive)  # user blocks left as given
    model.initialise_from_data()
    outputscale_bound = float(alpha.raw_outputscale_constraint.lower_bound)
    assert outputscale_bound == pytest.approx(OUTPUTSCALE_LOWER_BOUND, rel=1e-7)
    lengthscale_bound = float(alpha.base_kernel.raw_lengthscale_constraint.lower_bound)
    assert lengthscale_bound == pytest.approx(LENGTHSCALE_LOWER_BOUND, rel=1e-7)
    assert float(strict.raw_lengthscale_constraint.lower_bound) == 5.0
    assert isinstance(beta.raw_outputscale_constraint, Interval)
    assert float(beta.raw_outputscale_constraint.upper_bound) == 1e3
    # the data spread (~1) is below the stricter bound: the lengthscale starts at twice it
    np.testing.assert_allclose(strict.lengthscale.detach().numpy(), [[10.0, 10.0]], rtol=1e-12)
    np.testing.assert_allclose(
        alpha.base_kernel.lengthscale.detach().numpy()[0], x[:, :2].numpy().std(axis=0, ddof=1)
    )


def test_a_value_above_the_midpoint_of_an_interval_starts_at_the_midpoint() -> None:
    x, y = control_affine_data(30, seed=25)
    upper = 1e-2  # far below the data-driven beta outputscale
    beta = ScaleKernel(RBFKernel(ard_num_dims=2), outputscale_constraint=Interval(1e-6, upper))
    model = ControlAffineGP(x, y, beta_kernel=beta.to(DTYPE))
    model.initialise_from_data()
    expected = (OUTPUTSCALE_LOWER_BOUND + upper) / 2
    assert model.covar_module.beta_kernel_for(0).outputscale.item() == pytest.approx(expected)
    assert torch.isfinite(beta.raw_outputscale).all()
