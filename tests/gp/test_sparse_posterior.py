"""The exported sparse posterior: the numpy runtime against gpytorch's predictions of the same model,
and against the exact posterior when the inducing points are the training inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import safetensors.numpy
import torch
from gpytorch.kernels import MaternKernel, ScaleKernel

from flatgp_torch.gp.export import export_posterior
from flatgp_torch.gp.fit import fit_gp
from flatgp_torch.gp.means import AffineMean
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.posterior import AffinePosterior, load_posterior
from flatgp_torch.gp.posterior_file import read_posterior_file
from flatgp_torch.gp.sparse_model import SparseControlAffineGP
from tests.helpers.gp_models import control_affine_data
from tests.helpers.no_torch import run_without_torch

DTYPE = torch.float64


def _fitted(m: int, mean: bool, matern: bool) -> SparseControlAffineGP:
    x, y = control_affine_data(300, seed=40 + m, m=m)
    options = {}
    if mean:
        options["mean_module"] = AffineMean(
            lambda z: 0.5 * z[..., 0], lambda z: 1 + 0.1 * z[..., :m], num_inputs=m
        )
    if matern:
        options["alpha_kernel"] = ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=2))
    model = SparseControlAffineGP(x, y, num_inducing=24, num_inputs=m, **options)
    fit_gp(model, iterations=60, lr=0.05, batch_size=100, progress=False)
    return model


def _queries(m: int, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(count, 2)) * 1.5, rng.uniform(-3, 3, (count, m))


def _gpytorch_latent(model, z: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        prediction = model.eval()(torch.from_numpy(np.column_stack([z, u])))
    return prediction.mean.numpy(), prediction.variance.numpy()


# The affine mean's beta_fn returns (..., N, m), so it is used with m = 2 only.
@pytest.mark.parametrize(("m", "mean", "matern"), [(1, False, False), (2, True, True)])
def test_loaded_sparse_posterior_predicts_like_gpytorch(tmp_path, m, mean, matern) -> None:
    model = _fitted(m, mean, matern)
    prior_mean = None
    if mean:
        prior_mean = lambda z: (0.5 * z[:, 0], 1 + 0.1 * z[:, :m])  # noqa: E731
    posterior = load_posterior(
        export_posterior(model, tmp_path / "sparse.safetensors"), prior_mean=prior_mean
    )
    assert isinstance(posterior, AffinePosterior) and posterior.num_train == 24
    assert posterior.metadata["posterior"] == "sparse"
    z, u = _queries(m, 50, seed=3)
    reference_mean, reference_var = _gpytorch_latent(model, z, u)
    batch_mean, batch_var = posterior.predict(z, u)
    np.testing.assert_allclose(batch_mean, reference_mean, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(batch_var, reference_var, rtol=1e-8, atol=1e-10)
    for i in (0, 17, 49):  # the per-step path
        one_mean, one_var = posterior.predict(z[i], u[i])
        np.testing.assert_allclose(
            [one_mean, one_var], [reference_mean[i], reference_var[i]], rtol=1e-8, atol=1e-10
        )


def test_a_random_variational_distribution_is_reproduced_in_every_coefficient(tmp_path) -> None:
    r"""Random :math:`\mu` and a dense :math:`R`: each entry of :math:`(c, \Sigma)` against gpytorch
    at ``u = 0``, the unit vectors (:math:`\Sigma_{00}, \Sigma_{11}`) and ``u = 1``
    (:math:`2 \Sigma_{01}` by the polarisation of the quadratic)."""
    x, y = control_affine_data(200, seed=7)
    model = SparseControlAffineGP(x, y, num_inducing=30)
    generator = torch.Generator().manual_seed(8)
    distribution = model.variational_strategy._variational_distribution
    with torch.no_grad():
        distribution.variational_mean.copy_(torch.randn(30, generator=generator, dtype=DTYPE))
        factor = 0.7 * torch.eye(30, dtype=DTYPE) + 0.2 * torch.randn(
            30, 30, generator=generator, dtype=DTYPE
        ).tril(-1)
        distribution.chol_variational_covar.copy_(factor)
    posterior = load_posterior(export_posterior(model, tmp_path / "random.safetensors"))
    z, _ = _queries(1, 20, seed=9)
    gammas = posterior.gammas(z)
    mean_0, var_0 = _gpytorch_latent(model, z, np.zeros((20, 1)))
    mean_1, var_1 = _gpytorch_latent(model, z, np.ones((20, 1)))
    _, var_2 = _gpytorch_latent(model, z, np.full((20, 1), 2.0))
    np.testing.assert_allclose(gammas[:, 0], mean_0, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(gammas[:, 1], mean_1 - mean_0, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(gammas[:, 2], var_0, rtol=1e-8, atol=1e-10)
    # var(u) = g3 + g4 u + g5 u^2: g5 = (var(2) - 2 var(1) + var(0)) / 2, g4 = var(1) - var(0) - g5
    g5 = 0.5 * (var_2 - 2 * var_1 + var_0)
    np.testing.assert_allclose(gammas[:, 4], g5, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(gammas[:, 3], var_1 - var_0 - g5, rtol=1e-7, atol=1e-9)


def test_with_inducing_points_at_the_data_and_the_exact_q_it_is_the_exact_posterior(
    tmp_path,
) -> None:
    r"""M = N, Z = X and the optimal q of the exact model: the sparse posterior is the exact one.

    With :math:`L L^\top = K + \epsilon I` (the strategy's jitter) and :math:`K_y = K + \sigma^2 I`,
    :math:`\mu = L^\top K_y^{-1} y` and :math:`S = I - L^\top K_y^{-1} L` give the exact predictive
    mean :math:`k(x, X) K_y^{-1} y` and variance :math:`k(x, x) - k(x, X) K_y^{-1} k(X, x)`, plus
    :math:`\epsilon` (gpytorch adds it to the predictive variance), which goes to :math:`\Sigma_{00}`.
    Tolerance: 1e-8 absolute on every entry of :math:`(c, \Sigma)`, for both gpytorch and the
    exported exact posterior.
    """
    x, y = control_affine_data(60, seed=9)
    exact = ControlAffineGP(x, y).eval()
    sparse = SparseControlAffineGP(x, y, num_inducing=60)  # the same initial hyperparameters
    np.testing.assert_array_equal(sparse.variational_strategy.inducing_points.detach(), x)
    jitter = sparse.variational_strategy.jitter_val
    with torch.no_grad():
        gram = exact.covar_module(x).to_dense()
        noisy = gram + exact.likelihood.noise * torch.eye(60, dtype=DTYPE)
        factor = torch.linalg.cholesky(gram + jitter * torch.eye(60, dtype=DTYPE))
        whitened_mean = factor.T @ torch.linalg.solve(noisy, y)
        whitened_cov = torch.eye(60, dtype=DTYPE) - factor.T @ torch.linalg.solve(noisy, factor)
        distribution = sparse.variational_strategy._variational_distribution
        distribution.variational_mean.copy_(whitened_mean)
        distribution.chol_variational_covar.copy_(torch.linalg.cholesky(whitened_cov))
    z, u = _queries(1, 40, seed=10)
    with torch.no_grad():
        reference = exact(torch.from_numpy(np.column_stack([z, u])))
    sparse_posterior = load_posterior(export_posterior(sparse, tmp_path / "sparse.safetensors"))
    exact_posterior = load_posterior(export_posterior(exact, tmp_path / "exact.safetensors"))
    mean, var = sparse_posterior.predict(z, u)
    np.testing.assert_allclose(mean, reference.mean, atol=1e-8)
    np.testing.assert_allclose(var, reference.variance + jitter, atol=1e-8)
    c_sparse, sigma_sparse = sparse_posterior.affine_form(z)
    c_exact, sigma_exact = exact_posterior.affine_form(z)
    sigma_sparse[:, 0, 0] -= jitter
    np.testing.assert_allclose(c_sparse, c_exact, atol=1e-8)
    np.testing.assert_allclose(sigma_sparse, sigma_exact, atol=1e-8)


def test_an_unfitted_model_predicts_its_prior_like_gpytorch(tmp_path) -> None:
    r""":math:`\mu = 0`, :math:`S = I` (the construction values): :math:`S - I = 0` has no negative
    eigenvalue, and the variance is the prior's plus the jitter."""
    model = SparseControlAffineGP(*control_affine_data(40, seed=13), num_inducing=16).eval()
    posterior = load_posterior(export_posterior(model, tmp_path / "prior.safetensors"))
    z, u = _queries(1, 10, seed=14)
    reference_mean, reference_var = _gpytorch_latent(model, z, u)
    batch_mean, batch_var = posterior.predict(z, u)
    np.testing.assert_allclose(batch_mean, reference_mean, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(batch_var, reference_var, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(posterior.predict(z[3], u[3])[1], reference_var[3], rtol=1e-8)


def test_the_file_records_the_sparse_kind_and_refuses_a_mixed_one(tmp_path) -> None:
    model = _fitted(1, False, False)
    path = export_posterior(model, tmp_path / "sparse.safetensors", metadata={"run": 1})
    contents, header = read_posterior_file(path)
    assert header["posterior"] == "sparse" and header["num_train"] == 24
    assert header["cholesky"]["jitter"] == model.variational_strategy.jitter_val
    np.testing.assert_allclose(
        contents.train_inputs, model.variational_strategy.inducing_points.detach(), rtol=1e-7
    )
    factor = contents.variational_factor
    assert factor is not None and np.array_equal(factor, np.tril(factor))
    with torch.no_grad():
        covariance = model.variational_strategy.variational_distribution.covariance_matrix
    np.testing.assert_allclose(factor @ factor.T, covariance, rtol=1e-6, atol=1e-7)
    exact_path = export_posterior(
        ControlAffineGP(*control_affine_data(20, seed=1)), tmp_path / "e.safetensors"
    )
    assert read_posterior_file(exact_path)[0].variational_factor is None
    assert read_posterior_file(exact_path)[1]["posterior"] == "exact"
    with pytest.raises(ValueError, match="more than max_cholesky_size=10"):
        export_posterior(model, tmp_path / "big.safetensors", max_cholesky_size=10)
    assert not (tmp_path / "big.safetensors").exists()


def test_a_sparse_file_without_its_factor_is_refused(tmp_path) -> None:
    """Drop the factor and re-sign the checksum: the shape check, not the checksum, refuses it."""
    from flatgp_torch.gp.posterior_file import checksum

    path = export_posterior(_fitted(1, False, False), tmp_path / "sparse.safetensors")
    tensors = safetensors.numpy.load_file(path)
    _, header = read_posterior_file(path)
    del tensors["variational_factor"]
    header["sha256"] = checksum(header, tensors)
    broken = tmp_path / "broken.safetensors"
    safetensors.numpy.save_file(tensors, broken, metadata={"flatgp_torch": json.dumps(header)})
    with pytest.raises(ValueError, match="variational_factor"):
        load_posterior(broken)
    header["posterior"] = "exact"
    tensors = safetensors.numpy.load_file(path)
    header["sha256"] = checksum(header, tensors)
    safetensors.numpy.save_file(tensors, broken, metadata={"flatgp_torch": json.dumps(header)})
    with pytest.raises(ValueError, match="in a file of the exact kind"):
        load_posterior(broken)


def test_loading_a_sparse_posterior_never_imports_torch(tmp_path) -> None:
    model = _fitted(1, False, False)
    path = export_posterior(model, tmp_path / "sparse.safetensors")
    z, u = _queries(1, 5, seed=11)
    code = f"""
import flatgp_torch
posterior = flatgp_torch.load_posterior({str(path)!r})
mean, var = posterior.predict({z.tolist()!r}, {u.tolist()!r})
result = [mean.tolist(), var.tolist()]
"""
    mean, var = run_without_torch(code)
    reference_mean, reference_var = _gpytorch_latent(model, z, u)
    np.testing.assert_allclose(mean, reference_mean, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(var, reference_var, rtol=1e-8, atol=1e-10)


def _random_distribution(num_inducing: int, near_zero: bool, seed: int) -> SparseControlAffineGP:
    r"""A sparse model on ``M`` data points (its inducing points) with a random whitened :math:`\mu`
    and :math:`R = 0.5 I + \text{noise}` (:math:`S - I` of both signs), or :math:`R = 10^{-4} I`
    (:math:`S \approx 0`: the variance at an inducing point is of the order of the jitter)."""
    x, y = control_affine_data(num_inducing, seed=seed)
    model = SparseControlAffineGP(x, y, num_inducing=num_inducing)
    generator = torch.Generator().manual_seed(seed)
    eye = torch.eye(num_inducing, dtype=DTYPE)
    noise = torch.randn(num_inducing, num_inducing, generator=generator, dtype=DTYPE)
    factor = 1e-4 * eye if near_zero else 0.5 * eye + noise.tril(-1) / num_inducing**0.5
    distribution = model.variational_strategy._variational_distribution
    with torch.no_grad():
        distribution.variational_mean.copy_(
            torch.randn(num_inducing, generator=generator, dtype=DTYPE)
        )
        distribution.chol_variational_covar.copy_(factor)
    return model.eval()


@pytest.mark.parametrize("num_inducing", [512, 1024])
@pytest.mark.parametrize("near_zero", [False, True], ids=["random", "near_zero_variance"])
def test_many_inducing_points_predict_like_gpytorch(tmp_path, num_inducing, near_zero) -> None:
    r"""Large :math:`M`, where the stored :math:`Q = L^{-\top}(S - I)L^{-1}` lost up to 2e-7
    (:mod:`~flatgp_torch.gp.variance_factor`), batched and per step, against gpytorch; near-zero
    variance (:math:`S \approx 0`) at inducing points, where :math:`k(x, x) + k^\top Q k` cancels."""
    model = _random_distribution(num_inducing, near_zero, seed=num_inducing + near_zero)
    posterior = load_posterior(export_posterior(model, tmp_path / "sparse.safetensors"))
    if near_zero:
        inducing = model.variational_strategy.inducing_points.detach().numpy()
        rows = np.random.default_rng(1).choice(num_inducing, 40, replace=False)
        z, u = inducing[rows, :2], inducing[rows, 2:]
    else:
        z, u = _queries(1, 40, seed=12)
    reference_mean, reference_var = _gpytorch_latent(model, z, u)
    if near_zero:
        assert reference_var.max() < 1e-5
    batch_mean, batch_var = posterior.predict(z, u)
    np.testing.assert_allclose(batch_mean, reference_mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(batch_var, reference_var, rtol=1e-8, atol=1e-10)
    for i in (0, 21, 39):  # the per-step path
        one_mean, one_var = posterior.predict(z[i], u[i])
        np.testing.assert_allclose(one_mean, reference_mean[i], rtol=0, atol=1e-8)
        np.testing.assert_allclose(one_var, reference_var[i], rtol=1e-8, atol=1e-10)
