r"""The losses :func:`~flatgp_torch.gp.fit.fit_gp` minimises, per data point and per batch element.

* Exact GP: the negative log marginal likelihood,
  :math:`-\frac1N \big(\log \mathcal N(y; \mu, K_\theta + \sigma_\eta^2 I) + \log p(\theta)\big)`.
* Sparse GP (:class:`~flatgp_torch.gp.sparse_model.SparseControlAffineGP`): the negative evidence
  lower bound, :math:`-\frac1N \big(\sum_i \mathbb E_q[\log p(y_i \mid \psi(x_i))] -
  \operatorname{KL}(q \Vert p) + \log p(\theta)\big)`; on a minibatch :math:`B` of the data the
  sum is estimated without bias by :math:`\frac{N}{|B|} \sum_{i \in B}`.

Each batch element gets only its own prior terms (unlike gpytorch's
``ExactMarginalLogLikelihood``, which adds the priors of *all* batch elements to each), so a
batch of restarts is exactly a set of independent problems.

Up to gpytorch's ``max_cholesky_size`` the exact loss is :class:`GaussianNll` of the dense
covariance: with :math:`K = L L^\top` and :math:`a = K^{-1} r`, :math:`r = y - \mu`,

.. math::

    \ell = \tfrac12 r^\top a + \textstyle\sum_i \log L_{ii} + \tfrac N2 \log 2\pi, \qquad
    \frac{\partial \ell}{\partial K} = \tfrac12 \big(K^{-1} - a a^\top\big), \qquad
    \frac{\partial \ell}{\partial r} = a,

so its backward pass is one ``cholesky_inverse`` instead of autograd through the Cholesky
factorisation and the triangular solves (the same value and gradient, to rounding). A batch
element whose covariance or residual is not finite gets a NaN loss and a zero gradient, without
touching the others.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any

import gpytorch
import torch
from linear_operator.utils.cholesky import psd_safe_cholesky

__all__ = ["ElboObjective", "ExactObjective", "GaussianNll", "Objective"]

_FULL_DATA_CHUNK = 4096
"""Rows per chunk when the ELBO is evaluated on all the data (bounds the k(Z, X) block in memory)."""


def _log_prior(model: gpytorch.Module, batch: torch.Size) -> torch.Tensor | float:
    total: torch.Tensor | float = 0.0
    for _, module, prior, closure, _ in model.named_priors():
        log_prior = prior.log_prob(closure(module))
        total = total + log_prior.reshape(*batch, -1).sum(dim=-1)
    return total


class GaussianNll(torch.autograd.Function):
    r""":math:`-\log \mathcal N(r; 0, K)` per batch element, with the analytic backward pass
    above (the Cholesky factorisation honours gpytorch's ``cholesky_jitter`` settings)."""

    @staticmethod
    def forward(ctx: Any, covariance: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        finite = torch.isfinite(covariance).all(dim=(-1, -2)) & torch.isfinite(residual).all(-1)
        if not bool(finite.all()):
            eye = torch.eye(covariance.size(-1), dtype=covariance.dtype)
            covariance = torch.where(finite[..., None, None], covariance, eye)
            residual = torch.where(finite[..., None], residual, 0.0)
        factor = psd_safe_cholesky(covariance)
        weights = torch.cholesky_solve(residual.unsqueeze(-1), factor).squeeze(-1)
        log_det = factor.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        value = 0.5 * (residual * weights).sum(-1) + log_det
        value = value + 0.5 * residual.size(-1) * math.log(2 * math.pi)
        ctx.save_for_backward(factor, weights, finite)
        return torch.where(finite, value, torch.nan)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        factor, weights, finite = ctx.saved_tensors
        grad = torch.where(finite, grad, 0.0)
        outer = weights.unsqueeze(-1) * weights.unsqueeze(-2)
        grad_covariance = 0.5 * (torch.cholesky_inverse(factor) - outer)
        return grad[..., None, None] * grad_covariance, grad[..., None] * weights


class Objective(ABC):
    r"""A loss per data point: :meth:`step_loss` for an optimiser step, :meth:`full_loss` for the record."""

    @abstractmethod
    def new_step(self) -> None:
        """Draw what the next step's evaluations share (a minibatch)."""

    @abstractmethod
    def step_loss(self, model: gpytorch.models.GP) -> torch.Tensor:
        """The loss the next optimiser step minimises, one value per batch element."""

    @abstractmethod
    def full_loss(self, model: gpytorch.models.GP) -> torch.Tensor:
        """The loss on all the data, one value per batch element."""


class ExactObjective(Objective):
    """Negative exact log marginal likelihood (with log priors) per data point."""

    def new_step(self) -> None:
        """Nothing to draw: every step sees all the data."""

    def step_loss(self, model: gpytorch.models.GP) -> torch.Tensor:
        return self.full_loss(model)

    def full_loss(self, model: gpytorch.models.GP) -> torch.Tensor:
        train_x, train_y = model.train_inputs[0], model.train_targets
        marginal = model.likelihood(model(train_x))
        if train_y.size(-1) <= gpytorch.settings.max_cholesky_size.value():
            nll = GaussianNll.apply(marginal.covariance_matrix, train_y - marginal.mean)
        else:
            nll = -marginal.log_prob(train_y)
        return (nll - _log_prior(model, nll.shape)) / train_y.size(-1)


class ElboObjective(Objective):
    r"""Negative ELBO (with log priors) per data point, on minibatches of ``batch_size`` rows.

    :param num_data: :math:`N`.
    :param batch_size: rows per minibatch, or ``None`` for all of them in every step.
    :param generator: draws each step's minibatch (rows without replacement).
    """

    def __init__(self, num_data: int, batch_size: int | None, generator: torch.Generator) -> None:
        self.num_data = num_data
        self.batch_size = None if batch_size is None or batch_size >= num_data else batch_size
        self.generator = generator
        self.rows: torch.Tensor | None = None

    def new_step(self) -> None:
        if self.batch_size is not None:
            permutation = torch.randperm(self.num_data, generator=self.generator)
            self.rows = permutation[: self.batch_size]

    def _expected_log_likelihood(self, model, rows: torch.Tensor | slice) -> torch.Tensor:
        train_x, train_y = model.train_inputs[0], model.train_targets
        return model.likelihood.expected_log_prob(train_y[rows], model(train_x[rows])).sum(-1)

    def _loss(self, model, expected_log_likelihood: torch.Tensor) -> torch.Tensor:
        kl = model.variational_strategy.kl_divergence()
        elbo = expected_log_likelihood - kl + _log_prior(model, kl.shape)
        return -elbo.reshape(-1) / self.num_data

    def step_loss(self, model: gpytorch.models.GP) -> torch.Tensor:
        if self.rows is None:
            return self.full_loss(model)
        scale = self.num_data / self.rows.numel()
        return self._loss(model, scale * self._expected_log_likelihood(model, self.rows))

    def full_loss(self, model: gpytorch.models.GP) -> torch.Tensor:
        chunks = range(0, self.num_data, _FULL_DATA_CHUNK)
        expected = sum(
            self._expected_log_likelihood(model, slice(s, s + _FULL_DATA_CHUNK)) for s in chunks
        )
        return self._loss(model, expected)
