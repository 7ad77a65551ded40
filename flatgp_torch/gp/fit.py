r"""The fit of a GP's hyperparameters, with batched restarts.

For an exact GP :func:`fit_gp` maximises the exact log marginal likelihood per data point,

.. math::

    \frac{1}{N}\log p(y \mid X, \theta) = -\frac{1}{2N}\Big( (y - \mu)^\top K_\theta^{-1} (y - \mu)
        + \log\det K_\theta + N \log 2\pi \Big),
    \qquad K_\theta = k_\theta(X, X) + \sigma_\eta^2 I,

(plus the log densities of any hyperparameter priors, divided by :math:`N`), always by an
exact Cholesky factorisation of :math:`K_\theta` up to ``max_cholesky_size`` points; for a
:class:`~flatgp_torch.gp.sparse_model.SparseControlAffineGP` the evidence lower bound per data
point, on minibatches (:mod:`~flatgp_torch.gp.objectives`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TypeVar

import gpytorch
import numpy as np
import torch
from linear_operator.utils.errors import NanError
from tqdm import tqdm

from flatgp_torch.gp.defaults import MAX_CHOLESKY_SIZE
from flatgp_torch.gp.jitter import JitterEscalation
from flatgp_torch.gp.objectives import ElboObjective, ExactObjective, Objective
from flatgp_torch.gp.restarts import restart_batch, restart_batch_size, restart_initialisations
from flatgp_torch.gp.sparse_model import SparseControlAffineGP

__all__ = ["FitRecord", "fit_gp"]

_LBFGS_MAX_EVALUATIONS = 25

ModelT = TypeVar("ModelT", bound=gpytorch.models.ExactGP | SparseControlAffineGP)


@dataclass(frozen=True)
class FitRecord:
    """What :func:`fit_gp` did.

    :ivar loss_history: ``(R, iterations)`` loss per data point of each restart, evaluated before
        each optimiser step: the negative log marginal likelihood of an exact GP, the minibatch
        estimate of the negative ELBO of a sparse one.
    :ivar final_loss: ``(R,)`` the loss after the last step (a sparse GP's on all the data).
    :ivar best: index of the restart with the lowest ``final_loss`` (the one returned).
    :ivar batch_sizes: number of restarts trained together in each batched model, in order.
    :ivar steps: optimiser steps of each restart; fewer than ``iterations`` when its
        fit stopped at a non-finite evaluation (see :func:`fit_gp`).
    :ivar wall_time_s: total wall time of the fit.
    :ivar jitter: largest diagonal jitter that had to be added to a Cholesky factorisation
        (0.0 if none was needed).
    :ivar optimizer: ``"adam"`` or ``"lbfgs"``.
    """

    loss_history: np.ndarray
    final_loss: np.ndarray
    best: int
    batch_sizes: tuple[int, ...]
    steps: tuple[int, ...]
    wall_time_s: float
    jitter: float
    optimizer: str


def _make_optimizer(name: str, parameters: list[torch.nn.Parameter], lr: float):
    if name == "adam":
        return torch.optim.Adam(parameters, lr=lr)
    # One quasi-Newton iteration per step. max_eval must be set explicitly: torch's default,
    # max_iter * 5 // 4 = 1, makes every step after the first stall with a zero step length.
    return torch.optim.LBFGS(
        parameters,
        lr=lr,
        max_iter=1,
        max_eval=_LBFGS_MAX_EVALUATIONS,
        line_search_fn="strong_wolfe",
    )


class _NonFiniteEvaluation(RuntimeError):
    """The marginal likelihood or its gradient could not be evaluated to a finite number."""


def _parameter_values(model: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.parameters()]


def _set_parameter_values(model: torch.nn.Module, values: list[torch.Tensor]) -> None:
    with torch.no_grad():
        for parameter, value in zip(model.parameters(), values, strict=True):
            parameter.copy_(value)


def _train(
    model: gpytorch.models.GP,
    *,
    objective: Objective,
    restart_batched: bool,
    iterations: int,
    lr: float,
    optimizer_name: str,
    jitter: JitterEscalation,
    progress: tqdm,
) -> tuple[np.ndarray, np.ndarray, int]:
    r"""Optimise ``model`` in place; return the loss history ``(b, iterations)``, the final loss
    ``(b,)`` and the number of optimiser steps taken.

    ``restart_batched``: the leading batch dimension holds restarts (one loss each); otherwise
    the losses of the model's own independent batch elements are summed into one.

    Non-finite evaluations stop the fit at the last finite point. Every evaluation (Adam's one
    per step, or L-BFGS's first one and its line-search trials) must give a finite loss and
    gradient without a ``NanError`` from the Cholesky factorisation. When one does not, typically
    a trial point far out along a flat direction of the likelihood, the step is abandoned: the
    parameters go back to the last point :math:`\theta_k` whose evaluation was finite (the start
    of this step, or of the previous one if the step's first evaluation failed), the fit stops
    there, and the rest of the history repeats the loss at :math:`\theta_k`. A non-finite loss
    at the initial point raises a ``RuntimeError``.
    """

    def per_restart(loss: torch.Tensor) -> torch.Tensor:
        return loss if restart_batched else loss.sum().reshape(1)

    model.train()
    optimizer = _make_optimizer(optimizer_name, list(model.parameters()), lr)
    evaluations: list[torch.Tensor] = []

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        try:
            loss = per_restart(objective.step_loss(model))
        except NanError as error:
            raise _NonFiniteEvaluation(str(error).splitlines()[0]) from error
        if not torch.isfinite(loss).all():
            raise _NonFiniteEvaluation(f"loss {loss.detach().tolist()}")
        loss.sum().backward()
        if not all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None):
            raise _NonFiniteEvaluation("non-finite gradient")
        evaluations.append(loss.detach())
        return loss.sum()

    history: list[torch.Tensor] = []
    start_of_step = start_of_previous_step = _parameter_values(model)

    def step() -> torch.Tensor:
        # A retry with more jitter restarts the step from where it began (an interrupted line
        # search leaves the parameters at its trial point).
        _set_parameter_values(model, start_of_step)
        evaluations.clear()
        return optimizer.step(closure)

    shown = 0
    for _ in range(iterations):
        objective.new_step()
        try:
            jitter.run(step)
        except _NonFiniteEvaluation as error:
            if not evaluations and not history:
                raise RuntimeError(
                    f"the marginal likelihood is not finite at the initial hyperparameters ({error})"
                ) from error
            if evaluations:
                _set_parameter_values(model, start_of_step)
            else:
                _set_parameter_values(model, start_of_previous_step)
                history.pop()
            break
        history.append(evaluations[0])
        start_of_previous_step, start_of_step = start_of_step, _parameter_values(model)
        shown += 1
        progress.update(1)
        progress.set_postfix(loss=f"{evaluations[0].min().item():.4f}", refresh=False)
    steps = len(history)
    with torch.no_grad():
        final = jitter.run(lambda: per_restart(objective.full_loss(model)))
    progress.update(iterations - shown)
    padded = history + [final] * (iterations - steps)
    return torch.stack(padded, dim=-1).cpu().numpy(), final.cpu().numpy(), steps


def _check_int(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")


def fit_gp(
    model: ModelT,
    *,
    iterations: int = 200,
    lr: float = 0.05,
    restarts: int = 1,
    seed: int = 0,
    progress: bool = True,
    optimizer: str = "adam",
    max_cholesky_size: int = MAX_CHOLESKY_SIZE,
    restart_chunk: int | None = None,
    batch_size: int | None = None,
) -> tuple[ModelT, FitRecord]:
    r"""Fit an ExactGP (e.g. :class:`~flatgp_torch.gp.model.ControlAffineGP`) or a
    :class:`~flatgp_torch.gp.sparse_model.SparseControlAffineGP`.

    An ExactGP: minimises :math:`-\frac1N \log p(y \mid X, \theta)` (plus log priors / N) over
    all parameters of the model and its likelihood, with an exact Cholesky factorisation for up to
    ``max_cholesky_size`` training points (default
    :data:`~flatgp_torch.gp.defaults.MAX_CHOLESKY_SIZE`; gpytorch's own default switches to
    conjugate gradients above 800 points).

    A sparse GP: minimises the negative ELBO per data point (:mod:`~flatgp_torch.gp.objectives`)
    over the hyperparameters, the inducing points and the variational distribution, each step on
    a minibatch of ``batch_size`` rows drawn without replacement (seeded by ``seed``; ``None``:
    all rows). Its loss history holds the minibatch estimates, its final loss the ELBO on all the
    data. Restarts are fitted one after the other (chunks of one).

    ``restarts = R > 1`` fits R initialisations: the model as given and R - 1 copies whose
    lower-bounded hyperparameters (lengthscales, outputscales, noise) are perturbed log-uniformly
    by a factor in [1/10, 10] (seeded by ``seed``; see :mod:`~flatgp_torch.gp.restarts`).
    Restarts are trained as batched models with a leading batch axis (one batched Cholesky per
    iteration), in chunks of :func:`~flatgp_torch.gp.restarts.restart_batch_size` restarts (or
    ``restart_chunk``) so that batching is never slower than fitting them one after the other; a
    chunk of one restart is an ordinary, unbatched fit. With Adam, a batch of restarts follows
    exactly the trajectories of separate fits, since the losses are independent and Adam is
    elementwise. The restart with the lowest final loss is written into ``model``.

    ``optimizer="lbfgs"`` takes ``iterations`` L-BFGS steps with a strong-Wolfe line search and
    initial step ``lr`` (1.0 is the usual choice); batched restarts then share the line search.

    Non-positive-definite covariances are retried with escalating diagonal jitter
    (:mod:`~flatgp_torch.gp.jitter`: 1e-8 to 1e-4; float32 starts at 1e-6); past 1e-4 a
    ``RuntimeError`` names N and the jitter tried. An evaluation that is not finite (a NaN
    covariance, loss or gradient, e.g. at a line-search trial point far out along a flat
    direction) ends that chunk's fit at its last finite point (:attr:`FitRecord.steps` <
    ``iterations``; the rest of the loss history repeats its loss).

    :param restart_chunk: restarts per batched model (default: the rule of
        :func:`~flatgp_torch.gp.restarts.restart_batch_size`; exact GPs only).
    :param batch_size: minibatch size of a sparse GP's ELBO (an ExactGP always uses all N points).
    :returns: ``(model, record)``: the same model object, fitted in place and left in eval mode,
        and a :class:`FitRecord`. For a model with its own batch dimensions (independent GPs),
        ``restarts`` must be 1 and the recorded loss is the sum over those GPs.
    """
    sparse = isinstance(model, SparseControlAffineGP)
    if not (sparse or isinstance(model, gpytorch.models.ExactGP)):
        raise TypeError(
            f"model must be a gpytorch ExactGP or a SparseControlAffineGP, got {type(model).__name__}"
        )
    _check_int("iterations", iterations, 1)
    _check_int("restarts", restarts, 1)
    _check_int("max_cholesky_size", max_cholesky_size, 1)
    if restart_chunk is not None:
        _check_int("restart_chunk", restart_chunk, 1)
        if sparse and restart_chunk > 1:
            raise ValueError("restart_chunk > 1 needs an ExactGP: sparse restarts run one by one")
    if batch_size is not None:
        _check_int("batch_size", batch_size, 1)
        if not sparse:
            raise ValueError(
                "batch_size (a minibatch size) applies to a SparseControlAffineGP; "
                "an ExactGP is fitted on all N points"
            )
    if not (isinstance(lr, int | float) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be a positive finite number, got {lr!r}")
    if optimizer not in ("adam", "lbfgs"):
        raise ValueError(f"optimizer must be 'adam' or 'lbfgs', got {optimizer!r}")
    train_x = model.train_inputs[0]
    if restarts > 1 and train_x.dim() > 2:
        raise ValueError(
            f"restarts > 1 needs a non-batched model; got training inputs of shape {tuple(train_x.shape)}"
        )
    num_data = train_x.size(-2)
    if sparse:
        chunk = 1
        generator = torch.Generator().manual_seed(seed)
        objective: Objective = ElboObjective(num_data, batch_size, generator)
    else:
        chunk = restart_batch_size(num_data, restarts) if restart_chunk is None else restart_chunk
        objective = ExactObjective()
    chunk = min(chunk, restarts)
    jitter = JitterEscalation(train_x.dtype, num_data)
    train_options = {
        "objective": objective,
        "iterations": iterations,
        "lr": lr,
        "optimizer_name": optimizer,
        "jitter": jitter,
    }
    start = time.perf_counter()
    with (
        gpytorch.settings.max_cholesky_size(max_cholesky_size),
        tqdm(total=restarts * iterations, desc="fit_gp", disable=not progress) as bar,
    ):
        if restarts == 1:
            history, final, steps = _train(
                model, restart_batched=False, progress=bar, **train_options
            )
            batch_sizes: tuple[int, ...] = (1,)
            steps_taken: tuple[int, ...] = (steps,)
        else:
            initialisations = restart_initialisations(model, restarts, seed)
            histories, finals, fitted, steps_taken = [], [], [], ()
            batch_sizes = tuple(min(chunk, restarts - s) for s in range(0, restarts, chunk))
            for first in range(0, restarts, chunk):
                chunk_inits = initialisations[first : first + chunk]
                copied = restart_batch(model, chunk_inits)
                batched = len(chunk_inits) > 1
                chunk_history, chunk_final, chunk_steps = _train(
                    copied, restart_batched=batched, progress=bar, **train_options
                )
                steps_taken += (chunk_steps,) * len(chunk_inits)
                histories.append(chunk_history)
                finals.append(chunk_final)
                parameters = {name: p.detach() for name, p in copied.named_parameters()}
                fitted.extend(
                    {name: p[i] if batched else p for name, p in parameters.items()}
                    for i in range(len(chunk_inits))
                )
            history, final = np.concatenate(histories), np.concatenate(finals)
        best = int(np.argmin(np.where(np.isfinite(final), final, np.inf)))
        if restarts > 1:
            with torch.no_grad():
                for name, parameter in model.named_parameters():
                    parameter.copy_(fitted[best][name])
    model.eval()
    record = FitRecord(
        loss_history=history,
        final_loss=final,
        best=best,
        batch_sizes=batch_sizes,
        steps=steps_taken,
        wall_time_s=time.perf_counter() - start,
        jitter=jitter.used,
        optimizer=optimizer,
    )
    return model, record
