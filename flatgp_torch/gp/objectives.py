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
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import gpytorch
import torch

__all__ = ["ElboObjective", "ExactObjective", "Objective"]

_FULL_DATA_CHUNK = 4096
"""Rows per chunk when the ELBO is evaluated on all the data (bounds the k(Z, X) block in memory)."""


def _log_prior(model: gpytorch.Module, batch: torch.Size) -> torch.Tensor | float:
    total: torch.Tensor | float = 0.0
    for _, module, prior, closure, _ in model.named_priors():
        log_prior = prior.log_prob(closure(module))
        total = total + log_prior.reshape(*batch, -1).sum(dim=-1)
    return total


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
        log_likelihood = model.likelihood(model(train_x)).log_prob(train_y)
        return -(log_likelihood + _log_prior(model, log_likelihood.shape)) / train_y.size(-1)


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
