"""ControlAffineGP: batches of independent GPs, and alpha_beta_posterior against gpytorch's own predictions and
an independent numpy posterior."""

from __future__ import annotations

import gpytorch
import numpy as np
import pytest
import torch
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean
from hypothesis import given, settings
from hypothesis import strategies as st

from flatgp_torch.gp.means import AffineMean
from flatgp_torch.gp.model import ControlAffineGP
from tests.helpers.budget import examples
from tests.helpers.gp_models import BIG, control_affine_data, randomise

DTYPE = torch.float64


def _data(rng: np.random.Generator, num_data: int, n: int, m: int):
    z = rng.uniform(-2, 2, (num_data, n))
    u = rng.uniform(-2, 2, (num_data, m))
    v = np.sin(z[:, 0]) + (u * (1 + 0.5 * np.cos(z[:, [0]]))).sum(axis=-1)
    v = v + 0.05 * rng.standard_normal(num_data)
    return torch.from_numpy(np.column_stack([z, u])), torch.from_numpy(v)


def _model(seed: int, *, n: int = 2, m: int = 1, shared: bool = False, mean: str = "zero"):
    rng = np.random.default_rng(seed)
    x, y = _data(rng, 40, n, m)
    beta = ScaleKernel(RBFKernel(ard_num_dims=n)) if shared else None
    mean_module = {
        "zero": None,
        "constant": ConstantMean(),
        "affine": AffineMean(
            lambda z: 0.3 * z[..., 0],
            (lambda z: 1 + 0.1 * z[..., 1])
            if m == 1
            else (lambda z: z[..., :1] ** 2 + torch.arange(m, dtype=z.dtype)),
            num_inputs=m,
        ),
    }[mean]
    model = ControlAffineGP(x, y, num_inputs=m, beta_kernel=beta, mean_module=mean_module)
    randomise(model, rng)
    return model.to(DTYPE).eval(), rng


@settings(max_examples=examples(25), deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    m=st.integers(1, 3),
    shared=st.booleans(),
    mean=st.sampled_from(["zero", "constant", "affine"]),
)
def test_mean_and_variance_at_any_u_equal_gpytorch(
    seed: int, m: int, shared: bool, mean: str
) -> None:
    model, rng = _model(seed, m=m, shared=shared, mean=mean)
    z = torch.from_numpy(rng.uniform(-2.5, 2.5, (7, 2)))
    with torch.no_grad():
        posterior = model.alpha_beta_posterior(z)
    assert posterior.mean.shape == (7, m + 1) and posterior.covariance.shape == (7, m + 1, m + 1)
    for _ in range(4):
        u = torch.from_numpy(rng.uniform(-3, 3, (7, m)))
        features = torch.cat([torch.ones(7, 1, dtype=DTYPE), u], dim=-1)
        with torch.no_grad(), gpytorch.settings.max_cholesky_size(BIG):
            reference = model(torch.cat([z, u], dim=-1))
        mean_u = (features * posterior.mean).sum(-1)
        var_u = torch.einsum("bc,bcd,bd->b", features, posterior.covariance, features)
        np.testing.assert_allclose(mean_u, reference.mean, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(var_u, reference.variance, rtol=1e-8, atol=1e-10)
    symmetric = posterior.covariance.transpose(-1, -2)
    np.testing.assert_allclose(posterior.covariance, symmetric, rtol=0, atol=1e-12)
    assert (torch.linalg.eigvalsh(posterior.covariance) > -1e-10).all()


def _numpy_rbf(z1, z2, block) -> np.ndarray:
    lengthscale = block.base_kernel.lengthscale.detach().numpy().reshape(-1)
    d = (z1[:, None, :] - z2[None, :, :]) / lengthscale
    return block.outputscale.item() * np.exp(-0.5 * np.sum(d**2, axis=-1))


def test_joint_posterior_equals_an_independent_numpy_gaussian_conditioning() -> None:
    r"""Condition the stacked prior of :math:`(\alpha(z_*), \beta(z_*), y)` in numpy (m = 1)."""
    model, rng = _model(3)
    x = model.train_inputs[0].numpy()
    y = model.train_targets.numpy()
    z_train, u_train = x[:, :2], x[:, 2]
    z = rng.uniform(-2.5, 2.5, (5, 2))
    alpha, beta = model.covar_module.alpha_kernel, model.covar_module.beta_kernel
    noise = model.likelihood.noise.item()
    k_y = _numpy_rbf(z_train, z_train, alpha) + np.outer(u_train, u_train) * _numpy_rbf(
        z_train, z_train, beta
    )
    k_y += noise * np.eye(len(y))
    cross = np.concatenate(
        [_numpy_rbf(z, z_train, alpha), _numpy_rbf(z, z_train, beta) * u_train[None, :]]
    )  # (2 * 5, N): alpha rows, then beta rows
    prior = np.zeros((10, 10))
    prior[:5, :5], prior[5:, 5:] = _numpy_rbf(z, z, alpha), _numpy_rbf(z, z, beta)
    mean = cross @ np.linalg.solve(k_y, y)
    covariance = prior - cross @ np.linalg.solve(k_y, cross.T)
    with torch.no_grad():
        posterior = model.alpha_beta_posterior(torch.from_numpy(z))
    np.testing.assert_allclose(posterior.mean[:, 0], mean[:5], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(posterior.mean[:, 1], mean[5:], rtol=1e-8, atol=1e-10)
    for b in range(5):
        block = covariance[np.ix_([b, 5 + b], [b, 5 + b])]
        np.testing.assert_allclose(posterior.covariance[b], block, rtol=1e-8, atol=1e-10)


def test_batched_alpha_beta_posterior_equals_independent_models() -> None:
    rng = np.random.default_rng(5)
    (x0, y0), (x1, y1) = _data(rng, 30, 2, 1), _data(rng, 30, 2, 1)
    batched = ControlAffineGP(torch.stack([x0, x1]), torch.stack([y0, y1])).eval()
    z = torch.from_numpy(rng.uniform(-2, 2, (6, 2)))
    with torch.no_grad():
        joint = batched.alpha_beta_posterior(z)
        for i, (x, y) in enumerate([(x0, y0), (x1, y1)]):
            single = ControlAffineGP(x, y).eval().alpha_beta_posterior(z)
            np.testing.assert_allclose(joint.mean[i], single.mean, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(
                joint.covariance[i], single.covariance, rtol=1e-9, atol=1e-12
            )


def test_bad_calls_raise_clear_errors() -> None:
    model, _ = _model(7)
    z = torch.zeros(3, 2, dtype=DTYPE)
    with pytest.raises(RuntimeError, match="eval mode"):
        model.train().alpha_beta_posterior(z)
    model.eval()
    with pytest.raises(ValueError, match=r"z must have shape \(\.\.\., B, n\) with n = 2"):
        model.alpha_beta_posterior(torch.zeros(3, 3, dtype=DTYPE))


def test_batched_model_predicts_like_independent_models() -> None:
    xs, ys = zip(*(control_affine_data(25, seed=s) for s in (3, 4)), strict=True)
    batched = ControlAffineGP(torch.stack(xs), torch.stack(ys)).eval()
    x_test = torch.stack([control_affine_data(7, seed=s)[0] for s in (5, 6)])
    assert batched.batch_shape == torch.Size([2])
    with torch.no_grad():
        joint = batched(x_test)
        for i in range(2):
            single = ControlAffineGP(xs[i], ys[i]).eval()
            prediction = single(x_test[i])
            torch.testing.assert_close(joint.mean[i], prediction.mean)
            torch.testing.assert_close(joint.variance[i], prediction.variance)
