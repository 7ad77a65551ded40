r"""Restarts of a fit: perturbed initialisations and the batched copies that train them together.

Restart 0 is the model as given; restart :math:`r > 0` perturbs every hyperparameter with a
finite lower bound :math:`a` (lengthscales, outputscales, noise) log-uniformly,

.. math::

    \theta' = a + (\theta - a)\, e^{\epsilon}, \qquad \epsilon \sim U(-\ln 10, \ln 10),

kept below an upper bound :math:`b` if there is one (at most :math:`b - 10^{-3}(b - a)`).
"""

from __future__ import annotations

import copy
import math
from typing import TypeVar

import gpytorch
import torch
from gpytorch.constraints import Interval

__all__ = ["restart_batch", "restart_batch_size", "restart_initialisations"]

_RESTART_LOG_SPREAD = math.log(10.0)
_RESTART_BATCH_BUDGET = 2**19

ModelT = TypeVar("ModelT", bound=gpytorch.models.GP)


def restart_batch_size(num_data: int, restarts: int) -> int:
    r"""How many restarts :func:`~flatgp_torch.gp.fit.fit_gp` trains together as one batched model.

    Batching saves the per-iteration Python and dispatch overhead of each extra restart, but it
    does not reduce the arithmetic (elementwise kernel work, Cholesky and its backward pass, all
    O(N^2)-O(N^3) per restart) and it streams all :math:`b` covariance matrices and their gradients
    through memory at once. Once those no longer fit in cache, a batch is slower than the same
    restarts one after the other (``benchmarks/bench_training.py`` measures both). The rule keeps
    the batch's covariance entries within a fixed budget:

    .. math::

        b = \min\big(R,\ \max(1,\ \lfloor 2^{19} / N^2 \rfloor)\big),

    i.e. all 8 restarts batched for N <= 256, 4 for N <= 362, pairs for N <= 512, sequential above.
    """
    return min(restarts, max(1, _RESTART_BATCH_BUDGET // num_data**2))


def _perturbed(
    raw: torch.Tensor, constraint: Interval | None, generator: torch.Generator
) -> torch.Tensor:
    r"""The log-uniform perturbation above of a raw parameter (unchanged without a finite lower bound)."""
    if constraint is None or not torch.isfinite(constraint.lower_bound).all():
        return raw.clone()
    lower, upper = constraint.lower_bound.to(raw), constraint.upper_bound.to(raw)
    value = constraint.transform(raw)
    epsilon = (
        2 * torch.rand(raw.shape, generator=generator, dtype=raw.dtype) - 1
    ) * _RESTART_LOG_SPREAD
    new_value = lower + (value - lower) * torch.exp(epsilon)
    if torch.isfinite(upper).all():
        new_value = torch.minimum(new_value, upper - 1e-3 * (upper - lower))
    return constraint.inverse_transform(new_value)


def restart_initialisations(
    model: gpytorch.models.GP, restarts: int, seed: int
) -> list[dict[str, torch.Tensor]]:
    """Raw parameter values of each restart: restart 0 is the model as given, the others perturbed."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        initialisations = [{name: p.detach().clone() for name, p in model.named_parameters()}]
        for _ in range(1, restarts):
            initialisations.append(
                {
                    name: _perturbed(p.detach(), constraint, generator)
                    for name, p, constraint in model.named_parameters_and_constraints()
                }
            )
    return initialisations


def restart_batch(model: ModelT, initialisations: list[dict[str, torch.Tensor]]) -> ModelT:
    """A copy of ``model`` holding the given restarts.

    One restart: a plain copy with those parameter values, trained exactly like a single fit.
    Several (exact GPs only): every parameter and training tensor gets a leading restart axis.
    """
    copied = copy.deepcopy(model)
    size = len(initialisations)
    with torch.no_grad():
        for name, parameter in copied.named_parameters():
            values = [init[name] for init in initialisations]
            parameter.data = values[0].clone() if size == 1 else torch.stack(values)
    if size > 1:
        train_x, train_y = model.train_inputs[0], model.train_targets
        copied.set_train_data(
            inputs=train_x.expand(size, *train_x.shape),
            targets=train_y.expand(size, *train_y.shape),
            strict=False,
        )
    return copied
