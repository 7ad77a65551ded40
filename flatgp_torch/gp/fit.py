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
from flatgp_torch.gp.lbfgs import LBFGS_TOLERANCE, minimise
from flatgp_torch.gp.objectives import ElboObjective, ExactObjective, Objective
from flatgp_torch.gp.restarts import restart_batch, restart_batch_size, restart_initialisations
from flatgp_torch.gp.sparse_model import SparseControlAffineGP

__all__ = ["FitRecord", "fit_gp"]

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
        fit converged (L-BFGS) or stopped at a non-finite evaluation (Adam; see :func:`fit_gp`).
    :ivar wall_time_s: total wall time of the fit.
    :ivar jitter: largest diagonal jitter that had to be added to a Cholesky factorisation
        (0.0 if none was needed).
    :ivar optimizer: ``"adam"`` or ``"lbfgs"``.
    :ivar restart_parameters: the raw parameters (name -> array) each restart ended with, in
        restart order; empty for a single Adam restart (the returned model's are its own).
    """

    loss_history: np.ndarray
    final_loss: np.ndarray
    best: int
    batch_sizes: tuple[int, ...]
    steps: tuple[int, ...]
    wall_time_s: float
    jitter: float
    optimizer: str
    restart_parameters: tuple[dict[str, np.ndarray], ...] = ()


class _NonFiniteEvaluation(RuntimeError):
    """The marginal likelihood or its gradient could not be evaluated to a finite number."""


def _parameter_values(model: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.parameters()]


def _set_parameter_values(model: torch.nn.Module, values: list[torch.Tensor]) -> None:
    with torch.no_grad():
        for parameter, value in zip(model.parameters(), values, strict=True):
            parameter.copy_(value)


def _per_member(loss: torch.Tensor, restart_batched: bool) -> torch.Tensor:
    """One loss per restart: the model's own batch elements (independent GPs) are summed."""
    return loss if restart_batched else loss.sum().reshape(1)


def _train_adam(
    model: gpytorch.models.GP,
    *,
    objective: Objective,
    restart_batched: bool,
    iterations: int,
    lr: float,
    jitter: JitterEscalation,
    progress: tqdm,
) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    r"""Adam on ``model`` in place; return the loss history ``(b, iterations)``, the final loss
    ``(b,)`` and the steps of each restart.

    Adam is elementwise, so a batch of restarts follows exactly the trajectories of separate
    fits. A non-finite evaluation at :math:`\theta_{k+1}` (a ``NanError`` of the Cholesky
    factorisation, or a non-finite loss or gradient) stops the fit at :math:`\theta_k`, the last
    point whose evaluation was finite; the rest of the history repeats its loss. A non-finite
    loss at the initial point raises a ``RuntimeError``.
    """
    model.train()
    optimizer = torch.optim.Adam(list(model.parameters()), lr=lr)
    history: list[torch.Tensor] = []

    def step() -> torch.Tensor:
        optimizer.zero_grad()
        try:
            loss = _per_member(objective.step_loss(model), restart_batched)
        except NanError as error:
            raise _NonFiniteEvaluation(str(error).splitlines()[0]) from error
        if not torch.isfinite(loss).all():
            raise _NonFiniteEvaluation(f"loss {loss.detach().tolist()}")
        loss.sum().backward()
        if not all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None):
            raise _NonFiniteEvaluation("non-finite gradient")
        return loss.detach()

    previous = _parameter_values(model)
    for _ in range(iterations):
        objective.new_step()
        current = _parameter_values(model)
        try:
            loss = jitter.run(step)
        except _NonFiniteEvaluation as error:
            if not history:
                raise RuntimeError(
                    f"the marginal likelihood is not finite at the initial hyperparameters ({error})"
                ) from error
            _set_parameter_values(model, previous)  # the step from there led here
            history.pop()
            break
        optimizer.step()
        history.append(loss)
        previous = current
        progress.update(1)
        progress.set_postfix(loss=f"{loss.min().item():.4f}", refresh=False)
    steps = len(history)
    with torch.no_grad():
        final = jitter.run(lambda: _per_member(objective.full_loss(model), restart_batched))
    progress.update(iterations - steps)
    padded = history + [final] * (iterations - steps)
    count = int(final.numel())
    return torch.stack(padded, dim=-1).cpu().numpy(), final.cpu().numpy(), (steps,) * count


class _Members:
    r"""The restarts of one chunk as flat parameter vectors ``(b, P)``, and the batched copies of
    the model (:func:`~flatgp_torch.gp.restarts.restart_batch`) that evaluate any subset."""

    def __init__(self, model: gpytorch.models.GP, objective: Objective) -> None:
        self.model, self.objective = model, objective
        self.shapes = [(name, p.shape) for name, p in model.named_parameters()]
        self.copies: dict[tuple[int, ...], gpytorch.models.GP] = {}

    def flatten(self, values: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.cat([values[name].reshape(-1) for name, _ in self.shapes])

    def unflatten(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        values, offset = {}, 0
        for name, shape in self.shapes:
            size = shape.numel()
            values[name] = x[offset : offset + size].reshape(shape)
            offset += size
        return values

    def copy_for(self, x: torch.Tensor, members: tuple[int, ...]) -> gpytorch.models.GP:
        """The batched copy holding ``members`` at the points ``x`` ``(b, P)``."""
        copied = self.copies.get(members)
        if copied is None:
            if len(self.copies) >= _CACHED_COPIES:
                self.copies.clear()
            copied = restart_batch(self.model, [self.unflatten(row) for row in x])
            copied.train()
            self.copies[members] = copied
        with torch.no_grad():
            for name, parameter in copied.named_parameters():
                stacked = torch.stack([self.unflatten(row)[name] for row in x])
                parameter.copy_(stacked if len(members) > 1 else stacked[0])
        return copied

    def evaluate(
        self, x: torch.Tensor, members: tuple[int, ...]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Losses ``(b,)`` and gradients ``(b, P)`` (NaN where not finite)."""
        copied = self.copy_for(x, members)
        batched = len(members) > 1
        for parameter in copied.parameters():
            parameter.grad = None
        try:
            loss = _per_member(self.objective.step_loss(copied), batched)
        except NanError:
            return torch.full((len(members),), torch.nan, dtype=x.dtype), torch.full_like(
                x, torch.nan
            )
        loss.sum().backward()
        grads = [
            torch.zeros_like(p) if p.grad is None else p.grad for _, p in copied.named_parameters()
        ]
        flat = torch.cat([g.reshape(len(members), -1) for g in grads], dim=-1)
        return loss.detach(), flat

    def final_loss(self, x: torch.Tensor) -> torch.Tensor:
        members = tuple(range(x.shape[0]))
        copied = self.copy_for(x, members)
        with torch.no_grad():
            return _per_member(self.objective.full_loss(copied), len(members) > 1)


_CACHED_COPIES = 8


def _train_lbfgs(
    model: gpytorch.models.GP,
    initialisations: list[dict[str, torch.Tensor]],
    *,
    objective: Objective,
    iterations: int,
    lr: float,
    tolerance: float,
    jitter: JitterEscalation,
    progress: tqdm,
) -> tuple[np.ndarray, np.ndarray, tuple[int, ...], list[dict[str, torch.Tensor]]]:
    """The restarts ``initialisations`` of ``model`` by :func:`~flatgp_torch.gp.lbfgs.minimise`:
    the loss history ``(b, iterations)``, the final loss ``(b,)``, the steps and the fitted raw
    parameters of each restart."""
    members = _Members(model, objective)
    x0 = torch.stack([members.flatten(init) for init in initialisations])

    done = [0]

    def on_step(iteration: int) -> None:
        objective.new_step()
        progress.update(len(initialisations) * (iteration - done[0]))
        done[0] = iteration

    objective.new_step()
    try:
        result = minimise(
            lambda x, subset: jitter.run(lambda: members.evaluate(x, subset)),
            x0,
            iterations=iterations,
            lr=lr,
            tolerance=tolerance,
            on_step=on_step,
        )
    except ValueError as error:
        raise RuntimeError(
            f"the marginal likelihood is not finite at the initial hyperparameters ({error})"
        ) from error
    final = jitter.run(lambda: members.final_loss(result.x))
    progress.update(len(initialisations) * (iterations - done[0]))
    history = np.array(
        [
            list(h) + [float(f)] * (iterations - len(h))
            for h, f in zip(result.history, final, strict=True)
        ]
    )
    fitted = [members.unflatten(row) for row in result.x]
    return history, final.cpu().numpy(), result.steps, fitted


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
    tolerance: float = LBFGS_TOLERANCE,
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

    ``optimizer="lbfgs"``: :func:`~flatgp_torch.gp.lbfgs.minimise`, at most ``iterations``
    L-BFGS steps per restart with a backtracking line search from the step ``lr`` (1.0 is the
    usual choice), each restart of a batch with its own memory, line search and stop, so that
    a batched restart follows the iterates of its separate fit. A restart stops when its loss
    per data point changes by at most ``tolerance`` (relative to ``max(1, |loss|)``) in a step
    (:attr:`FitRecord.steps`: the steps it took); converged restarts leave the batch. A trial
    point whose loss or gradient is not finite (e.g. far out along a flat direction) is rejected
    like one that does not decrease the loss.

    Non-positive-definite covariances are retried with escalating diagonal jitter
    (:mod:`~flatgp_torch.gp.jitter`: 1e-8 to 1e-4; float32 starts at 1e-6); past 1e-4 a
    ``RuntimeError`` names N and the jitter tried. With Adam an evaluation that is not finite
    (a NaN covariance, loss or gradient) ends that chunk's fit at its last finite point
    (:attr:`FitRecord.steps` < ``iterations``; the rest of the loss history repeats its loss).

    :param restart_chunk: restarts per batched model (default: the rule of
        :func:`~flatgp_torch.gp.restarts.restart_batch_size`; exact GPs only).
    :param batch_size: minibatch size of a sparse GP's ELBO (an ExactGP always uses all N points).
    :param tolerance: the L-BFGS stopping rule's loss change (default
        :data:`~flatgp_torch.gp.lbfgs.LBFGS_TOLERANCE`; Adam always takes ``iterations`` steps).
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
    if not (isinstance(tolerance, int | float) and math.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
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
    start = time.perf_counter()
    fitted: list[dict[str, torch.Tensor]] = []
    with (
        gpytorch.settings.max_cholesky_size(max_cholesky_size),
        tqdm(total=restarts * iterations, desc="fit_gp", disable=not progress) as bar,
    ):
        if optimizer == "adam" and restarts == 1:
            history, final, steps_taken = _train_adam(
                model, objective=objective, restart_batched=False, iterations=iterations,
                lr=lr, jitter=jitter, progress=bar,
            )  # fmt: skip
            batch_sizes: tuple[int, ...] = (1,)
        else:
            initialisations = restart_initialisations(model, restarts, seed)
            histories, finals, steps_taken = [], [], ()
            batch_sizes = tuple(min(chunk, restarts - s) for s in range(0, restarts, chunk))
            for first in range(0, restarts, chunk):
                chunk_inits = initialisations[first : first + chunk]
                if optimizer == "lbfgs":
                    chunk_history, chunk_final, chunk_steps, chunk_fitted = _train_lbfgs(
                        model, chunk_inits, objective=objective, iterations=iterations, lr=lr,
                        tolerance=tolerance, jitter=jitter, progress=bar,
                    )  # fmt: skip
                else:
                    copied = restart_batch(model, chunk_inits)
                    batched = len(chunk_inits) > 1
                    chunk_history, chunk_final, chunk_steps = _train_adam(
                        copied, objective=objective, restart_batched=batched,
                        iterations=iterations, lr=lr, jitter=jitter, progress=bar,
                    )  # fmt: skip
                    parameters = {name: p.detach() for name, p in copied.named_parameters()}
                    chunk_fitted = [
                        {name: p[i] if batched else p for name, p in parameters.items()}
                        for i in range(len(chunk_inits))
                    ]
                steps_taken += chunk_steps
                histories.append(chunk_history)
                finals.append(chunk_final)
                fitted.extend(chunk_fitted)
            history, final = np.concatenate(histories), np.concatenate(finals)
        best = int(np.argmin(np.where(np.isfinite(final), final, np.inf)))
        if fitted:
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
        restart_parameters=tuple(
            {name: value.detach().cpu().numpy().copy() for name, value in restart.items()}
            for restart in fitted
        ),
    )
    return model, record
