"""sparse_posterior_arrays against gpytorch's predictive latent mean and variance of the same model."""

from __future__ import annotations

import gpytorch
import numpy as np
import pytest
import scipy.linalg
import torch
from gpytorch.kernels import MaternKernel, ScaleKernel

from flatgp_torch.gp.conversion import control_affine_gram
from flatgp_torch.gp.fit import fit_gp
from flatgp_torch.gp.means import AffineMean
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.sparse_arrays import sparse_posterior_arrays
from flatgp_torch.gp.sparse_model import SparseControlAffineGP
from tests.helpers.gp_models import control_affine_data


def _fitted(m: int, mean: bool, matern: bool) -> SparseControlAffineGP:
    x, y = control_affine_data(300, seed=10 + m, m=m)
    options = {}
    if mean:
        options["mean_module"] = AffineMean(
            lambda z: 0.5 * z[..., 0], lambda z: 1 + 0.1 * z[..., :m], num_inputs=m
        )
    if matern:
        options["alpha_kernel"] = ScaleKernel(MaternKernel(nu=1.5, ard_num_dims=2))
    model = SparseControlAffineGP(x, y, num_inducing=24, num_inputs=m, **options)
    if matern:
        model.initialise_from_data(alpha=True, beta=False, likelihood=False)
    fit_gp(model, iterations=60, lr=0.05, batch_size=100, progress=False)
    return model


def _numpy_prediction(arrays, x: np.ndarray, prior_mean: np.ndarray):
    m = arrays.num_inputs
    cross = control_affine_gram(
        arrays.alpha_kernel, arrays.beta_kernels, x, arrays.inducing_points, m
    )  # (B, M)
    prior_var = np.array(
        [
            control_affine_gram(arrays.alpha_kernel, arrays.beta_kernels, r, r, m)[0, 0]
            for r in x[:, None]
        ]
    )
    mean = prior_mean + cross @ arrays.mean_weights
    whitened = scipy.linalg.solve_triangular(arrays.cholesky, cross.T, lower=True)  # L^-1 k
    middle = arrays.variational_covariance - np.eye(len(whitened))  # S - I
    variance = prior_var + arrays.jitter + np.sum(whitened * (middle @ whitened), axis=0)
    return mean, variance


# The affine mean's beta_fn returns (..., N, m), so it is used with m = 2 only.
@pytest.mark.parametrize(("m", "mean", "matern"), [(1, False, False), (2, True, True)])
def test_mean_and_latent_variance_equal_gpytorch(m: int, mean: bool, matern: bool) -> None:
    model = _fitted(m, mean, matern).eval()
    arrays = sparse_posterior_arrays(model)
    rng = np.random.default_rng(20 + m)
    x = np.column_stack([rng.normal(size=(50, 2)) * 1.5, rng.uniform(-3, 3, (50, m))])
    with torch.no_grad():
        reference = model(torch.from_numpy(x))
        prior_mean = model.mean_module(torch.from_numpy(x)).numpy()
    predicted_mean, predicted_var = _numpy_prediction(arrays, x, prior_mean)
    np.testing.assert_allclose(predicted_mean, reference.mean, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(predicted_var, reference.variance, rtol=1e-8, atol=1e-10)


def test_arrays_are_the_documented_factorisations() -> None:
    model = _fitted(1, False, False)
    arrays = sparse_posterior_arrays(model)
    points = arrays.inducing_points
    gram = control_affine_gram(arrays.alpha_kernel, arrays.beta_kernels, points, points, 1)
    eye = np.eye(len(points))
    np.testing.assert_allclose(
        arrays.cholesky @ arrays.cholesky.T, gram + arrays.jitter * eye, rtol=1e-12, atol=1e-14
    )
    assert np.allclose(arrays.cholesky, np.tril(arrays.cholesky))
    inverse = scipy.linalg.inv(arrays.cholesky)
    np.testing.assert_allclose(
        arrays.mean_weights, inverse.T @ arrays.whitened_mean, rtol=1e-9, atol=1e-12
    )
    assert arrays.jitter == model.variational_strategy.jitter_val
    assert arrays.noise == pytest.approx(model.likelihood.noise.item(), rel=1e-12)


def test_other_models_are_refused() -> None:
    x, y = control_affine_data(20, seed=30)
    with pytest.raises(TypeError, match="must be a SparseControlAffineGP, got ControlAffineGP"):
        sparse_posterior_arrays(ControlAffineGP(x, y))
    model = SparseControlAffineGP(
        x, y, num_inducing=4, likelihood=gpytorch.likelihoods.StudentTLikelihood()
    )
    with pytest.raises(TypeError, match="GaussianLikelihood"):
        sparse_posterior_arrays(model)
