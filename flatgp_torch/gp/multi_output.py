r"""Learning the flat input of :math:`p` outputs: one control-affine GP each, trained as one batch.

For a system with flat input :math:`v = (v_1, \dots, v_p)`, output :math:`i` gets its own
:class:`~flatgp_torch.gp.model.ControlAffineGP` on the shared inputs :math:`x_j = [z_j, u_j]`,
targets :math:`v_{j,i}` and hyperparameters :math:`\theta_i`, initialised from its own data
(:mod:`~flatgp_torch.gp.initialisation`). With :math:`R` restarts per output
(:mod:`~flatgp_torch.gp.restarts`, the same seed for every output), the :math:`p R` problems

.. math::

    \min_{\theta_{i,r}} \; -\frac1N \log \mathcal N\big(v_{:,i} - m_i(X);\ 0,\
        K_{\theta_{i,r}}(X, X) + \sigma_{i,r}^2 I\big)

are independent, so they are trained as ONE batched model (batch axis = outputs x restarts, in
chunks of :func:`~flatgp_torch.gp.restarts.restart_batch_size`) on the residuals
:math:`v_{:,i} - m_i(X)` of each output's prior mean (which therefore must have no trainable
parameters: ``ZeroMean`` or :class:`~flatgp_torch.gp.means.AffineMean`). Since the sum of
independent losses has each problem's own gradient and Adam is elementwise, each output follows
exactly the trajectory of :func:`~flatgp_torch.gp.fit.fit_gp` on that output alone with the same
restarts; the best restart of each output (lowest final loss) is written into its model. A
non-finite evaluation stops the whole chunk (see :func:`~flatgp_torch.gp.fit.fit_gp`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gpytorch
import numpy as np
import torch
from gpytorch.means import Mean

from flatgp_torch.gp.defaults import MAX_CHOLESKY_SIZE
from flatgp_torch.gp.fit import FitRecord, fit_gp
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.objectives import ExactObjective
from flatgp_torch.gp.restarts import restart_batch_size, restart_initialisations

__all__ = ["MultiOutputFit", "fit_multi_output"]


@dataclass(frozen=True)
class MultiOutputFit:
    """What :func:`fit_multi_output` returns.

    :ivar models: one fitted :class:`~flatgp_torch.gp.model.ControlAffineGP` per flat output
        (eval mode), with its own targets and prior mean: ``export_posterior(fit.models, path)``
        writes them to one file.
    :ivar final_loss: ``(p, R)`` final loss per data point of every output and restart.
    :ivar best: the restart kept for each output.
    :ivar records: the :class:`~flatgp_torch.gp.fit.FitRecord` of each batched chunk (its loss
        is the sum over the chunk's problems).
    """

    models: tuple[ControlAffineGP, ...]
    final_loss: np.ndarray
    best: tuple[int, ...]
    records: tuple[FitRecord, ...]


def fit_multi_output(
    train_x: torch.Tensor | np.ndarray,
    train_y: torch.Tensor | np.ndarray,
    *,
    num_inputs: int = 1,
    mean_modules: Sequence[Mean | None] | None = None,
    iterations: int = 200,
    lr: float = 0.05,
    restarts: int = 1,
    seed: int = 0,
    progress: bool = True,
    max_cholesky_size: int = MAX_CHOLESKY_SIZE,
) -> MultiOutputFit:
    r"""Fit one control-affine GP per flat output, all outputs and restarts in batched models.

    :param train_x: ``(N, n + m)`` inputs :math:`[z, u]`, shared by the outputs.
    :param train_y: ``(N, p)`` flat inputs :math:`v`, one column per output.
    :param num_inputs: :math:`m`.
    :param mean_modules: a prior mean per output (``None``: zero), without trainable parameters.
    :param restarts: restarts per output (perturbed as :func:`~flatgp_torch.gp.fit.fit_gp` does,
        with the same ``seed`` for every output).
    :returns: a :class:`MultiOutputFit`.

    ``iterations``, ``lr``, ``progress`` and ``max_cholesky_size`` are those of
    :func:`~flatgp_torch.gp.fit.fit_gp` (Adam).
    """
    train_x = torch.as_tensor(train_x)
    train_y = torch.as_tensor(train_y, dtype=train_x.dtype)
    if train_y.dim() != 2 or train_x.dim() != 2 or train_y.size(0) != train_x.size(0):
        raise ValueError(
            f"train_x must be (N, n + m) and train_y (N, p), got {tuple(train_x.shape)} and "
            f"{tuple(train_y.shape)}"
        )
    num_outputs = train_y.size(1)
    means = [None] * num_outputs if mean_modules is None else list(mean_modules)
    if len(means) != num_outputs:
        raise ValueError(f"mean_modules has {len(means)} entries for {num_outputs} outputs")
    models = tuple(
        ControlAffineGP(train_x, train_y[:, i], num_inputs=num_inputs, mean_module=mean)
        for i, mean in enumerate(means)
    )
    for i, model in enumerate(models):
        trainable = [name for name, _ in model.mean_module.named_parameters()]
        if trainable:
            raise ValueError(
                f"mean_modules[{i}] has trainable parameters ({', '.join(trainable)}); "
                "fit_multi_output trains on residuals and needs a fixed prior mean"
            )
    with torch.no_grad():
        residuals = [
            (model.train_targets - model.mean_module(train_x)).detach() for model in models
        ]
    problems = [
        (i, init)
        for i, model in enumerate(models)
        for init in restart_initialisations(model, restarts, seed)
    ]
    chunk = restart_batch_size(train_x.size(0), len(problems))
    fitted, losses, records = [], [], []
    for first in range(0, len(problems), chunk):
        part = problems[first : first + chunk]
        batched = _batched_model(train_x, [residuals[i] for i, _ in part], part, num_inputs)
        _, record = fit_gp(
            batched,
            iterations=iterations,
            lr=lr,
            progress=progress,
            max_cholesky_size=max_cholesky_size,
        )
        records.append(record)
        with torch.no_grad(), gpytorch.settings.max_cholesky_size(max_cholesky_size):
            batched.train()
            losses.extend(ExactObjective().full_loss(batched).reshape(-1).tolist())
            batched.eval()
        parameters = {name: p.detach() for name, p in batched.named_parameters()}
        fitted.extend(
            {name: p[k] if len(part) > 1 else p for name, p in parameters.items()}
            for k in range(len(part))
        )
    final_loss = np.array(losses).reshape(num_outputs, restarts)
    best = tuple(int(np.argmin(np.where(np.isfinite(row), row, np.inf))) for row in final_loss)
    for i, model in enumerate(models):
        with torch.no_grad():
            for name, parameter in model.named_parameters():
                parameter.copy_(fitted[i * restarts + best[i]][name])
        model.eval()
    return MultiOutputFit(models, final_loss, best, tuple(records))


def _batched_model(
    train_x: torch.Tensor,
    targets: list[torch.Tensor],
    problems: list[tuple[int, dict[str, torch.Tensor]]],
    num_inputs: int,
) -> ControlAffineGP:
    """A zero-mean ControlAffineGP holding ``problems`` (``(output, raw parameters)``) on their
    residual ``targets``: batched along a leading axis, or a plain model for one problem."""
    if len(problems) == 1:
        model = ControlAffineGP(train_x, targets[0], num_inputs=num_inputs)
    else:
        size = len(problems)
        model = ControlAffineGP(
            train_x.expand(size, *train_x.shape), torch.stack(targets), num_inputs=num_inputs
        )
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            values = [init[name] for _, init in problems]
            parameter.data = values[0].clone() if len(problems) == 1 else torch.stack(values)
    return model
