"""The exact loss's analytic backward pass against gpytorch's log_prob and autograd."""

from __future__ import annotations

import gpytorch
import torch

from flatgp_torch.gp.fit import fit_gp
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.objectives import ExactObjective, GaussianNll
from flatgp_torch.gp.restarts import restart_batch, restart_initialisations
from tests.helpers.gp_models import control_affine_data

DTYPE = torch.float64


def _covariance(batch: int, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(batch, n, n, generator=g, dtype=DTYPE)
    covariance = a @ a.transpose(-1, -2) / n + 0.1 * torch.eye(n, dtype=DTYPE)
    return covariance.requires_grad_(), torch.randn(
        batch, n, generator=g, dtype=DTYPE
    ).requires_grad_()


def test_value_and_gradients_equal_gpytorchs_log_prob_through_autograd() -> None:
    covariance, residual = _covariance(3, 12, seed=1)
    ours = GaussianNll.apply(covariance, residual)
    grad_k, grad_r = torch.autograd.grad(ours.sum(), (covariance, residual))
    with gpytorch.settings.max_cholesky_size(10**6):
        normal = gpytorch.distributions.MultivariateNormal(torch.zeros_like(residual), covariance)
        reference = -normal.log_prob(residual)
    ref_k, ref_r = torch.autograd.grad(reference.sum(), (covariance, residual))
    torch.testing.assert_close(ours, reference, rtol=1e-12, atol=1e-12)
    # the analytic dK is symmetric; autograd's may put a symmetric matrix's weight on one side
    torch.testing.assert_close(
        grad_k, 0.5 * (ref_k + ref_k.transpose(-1, -2)), rtol=1e-9, atol=1e-12
    )
    torch.testing.assert_close(grad_r, ref_r, rtol=1e-10, atol=1e-12)


def test_a_non_finite_batch_element_leaves_the_others_untouched() -> None:
    covariance, residual = _covariance(3, 8, seed=2)
    broken = covariance.detach().clone()
    broken[1, 0, 0] = torch.nan
    broken.requires_grad_()
    ours = GaussianNll.apply(broken, residual)
    assert torch.isnan(ours[1]) and torch.isfinite(ours[[0, 2]]).all()
    grad_k, grad_r = torch.autograd.grad(ours.nansum(), (broken, residual))
    assert (grad_k[1] == 0).all() and (grad_r[1] == 0).all()
    alone = GaussianNll.apply(covariance[[0, 2]], residual[[0, 2]])
    torch.testing.assert_close(ours[[0, 2]], alone, rtol=1e-14, atol=0.0)


def test_the_model_gradient_equals_autograd_through_gpytorchs_marginal_likelihood() -> None:
    x, y = control_affine_data(50, seed=3)
    model = ControlAffineGP(x, y)
    batch = restart_batch(model, restart_initialisations(model, 3, seed=4))
    batch.train()
    loss = ExactObjective().full_loss(batch)
    ours = torch.autograd.grad(loss.sum(), list(batch.parameters()))
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(batch.likelihood, batch)
    with gpytorch.settings.max_cholesky_size(10**6):
        reference = -mll(batch(x.expand(3, *x.shape)), y.expand(3, *y.shape))
    expected = torch.autograd.grad(reference.sum(), list(batch.parameters()))
    torch.testing.assert_close(loss, reference, rtol=1e-11, atol=1e-12)
    for name, (a, b) in zip(
        dict(batch.named_parameters()), zip(ours, expected, strict=True), strict=False
    ):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-11, msg=name)


def test_an_lbfgs_fit_ends_at_a_stationary_point_of_gpytorchs_marginal_likelihood() -> None:
    x, y = control_affine_data(60, seed=5)
    model, record = fit_gp(
        ControlAffineGP(x, y), iterations=300, lr=1.0, optimizer="lbfgs", progress=False
    )
    assert record.steps[0] < 300  # stopped by the tolerance, not the iteration cap
    model.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
    with gpytorch.settings.max_cholesky_size(10**6):
        loss = -mll(model(x), y)
    grads = torch.autograd.grad(loss, list(model.parameters()), allow_unused=True)
    largest = max(float(g.abs().max()) for g in grads if g is not None)
    assert largest < 1e-3
