r"""The control-affine exact GP and its marginal-likelihood fit with batched restarts.

:class:`ControlAffineGP` models the flat input :math:`v = \psi(z, u)` with the kernel of
:class:`~flatgp_torch.gp.kernels.ControlAffineKernel`; :func:`fit_gp` maximises the exact log
marginal likelihood per data point,

.. math::

    \frac{1}{N}\log p(y \mid X, \theta) = -\frac{1}{2N}\Big( (y - \mu)^\top K_\theta^{-1} (y - \mu)
        + \log\det K_\theta + N \log 2\pi \Big),
    \qquad K_\theta = k_\theta(X, X) + \sigma_\eta^2 I,

(plus the log densities of any hyperparameter priors, divided by :math:`N`), always by an
exact Cholesky factorisation of :math:`K_\theta` up to ``max_cholesky_size`` points.
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import gpytorch
import numpy as np
import torch
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.kernels import Kernel, RBFKernel, ScaleKernel
from gpytorch.likelihoods import GaussianLikelihood, Likelihood
from gpytorch.means import Mean, ZeroMean
from linear_operator.utils.errors import NanError, NotPSDError
from linear_operator.utils.warnings import NumericalWarning
from tqdm import tqdm

from flatgp_torch.gp.kernels import ControlAffineKernel

__all__ = [
    "LENGTHSCALE_LOWER_BOUND",
    "NOISE_LOWER_BOUND",
    "OUTPUTSCALE_LOWER_BOUND",
    "ControlAffineGP",
    "FitRecord",
    "fit_gp",
    "restart_batch_size",
]

NOISE_LOWER_BOUND = 1e-6
"""Lower bound of the default likelihood's noise variance :math:`\\sigma_\\eta^2` (gpytorch's own
default, 1e-4, is too large for flat inputs estimated from accurate sensors)."""

OUTPUTSCALE_LOWER_BOUND = 1e-6
"""Lower bound that :meth:`ControlAffineGP.initialise_from_data` gives every block's outputscale.

gpytorch's ``Positive`` constraint is a softplus, which underflows to exactly 0 for raw values
below about -745 (float64); one long L-BFGS step gets there and the exported posterior, whose
blocks need :math:`\\sigma^2 > 0`, is rejected."""

LENGTHSCALE_LOWER_BOUND = 1e-4
"""Lower bound that :meth:`ControlAffineGP.initialise_from_data` gives every block's lengthscale.

A lengthscale that underflows to 0 makes gpytorch's scaled distances ``inf - inf = NaN`` and the
Cholesky factorisation of the training covariance fails with a ``NanError``."""

_NOISE_FRACTION = 1e-2
_MIN_TARGET_SECOND_MOMENT = 1e-12
_JITTER_LADDER = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4)
_RESTART_LOG_SPREAD = math.log(10.0)
_RESTART_BATCH_BUDGET = 2**19
_LBFGS_MAX_EVALUATIONS = 25

ModelT = TypeVar("ModelT", bound=gpytorch.models.ExactGP)


def _as_float_tensor(value: torch.Tensor | np.ndarray, name: str) -> torch.Tensor:
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(value)
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(f"{name} must have a floating-point dtype, got {value.dtype}")
    return value


def _first_bad_row(bad: torch.Tensor) -> tuple[int, ...]:
    return tuple(int(i) for i in bad.nonzero()[0])


def _validated_training_data(
    train_x: torch.Tensor | np.ndarray, train_y: torch.Tensor | np.ndarray, num_inputs: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Check shapes and finiteness of ``train_x (..., N, n + m)``, ``train_y (..., N)``."""
    train_x = _as_float_tensor(train_x, "train_x")
    train_y = _as_float_tensor(train_y, "train_y").to(train_x.dtype)
    if train_x.dim() < 2:
        raise ValueError(f"train_x must have shape (..., N, n + m), got {tuple(train_x.shape)}")
    if train_x.size(-1) <= num_inputs:
        raise ValueError(
            f"train_x needs n + m columns with n >= 1 and m = num_inputs = {num_inputs}, "
            f"got {train_x.size(-1)} columns"
        )
    if train_x.size(-2) == 0:
        raise ValueError("train_x has no rows (N = 0)")
    if train_y.shape != train_x.shape[:-1]:
        raise ValueError(
            f"train_y must have shape {tuple(train_x.shape[:-1])} (train_x without its last axis), "
            f"got {tuple(train_y.shape)}"
        )
    bad_x = ~torch.isfinite(train_x).all(dim=-1)
    if bad_x.any():
        raise ValueError(f"train_x contains NaN or inf in row {_first_bad_row(bad_x)}")
    bad_y = ~torch.isfinite(train_y)
    if bad_y.any():
        raise ValueError(f"train_y contains NaN or inf at row {_first_bad_row(bad_y)}")
    return train_x, train_y


def _default_block(num_flat: int, batch_shape: torch.Size) -> ScaleKernel:
    return ScaleKernel(
        RBFKernel(ard_num_dims=num_flat, batch_shape=batch_shape), batch_shape=batch_shape
    )


def _bounded_below(module: Kernel, parameter_name: str, bound: float) -> Interval:
    r"""The constraint of ``module.<parameter_name>``, tightened to ``GreaterThan(bound)``.

    Only a constraint without an upper bound whose lower bound is below ``bound`` (gpytorch's
    default ``Positive``) is replaced; a stricter or an interval constraint is kept as given.
    """
    constraint = getattr(module, f"{parameter_name}_constraint")
    if torch.isfinite(constraint.upper_bound).all() or (constraint.lower_bound >= bound).all():
        return constraint
    tightened = GreaterThan(bound).to(getattr(module, parameter_name))
    module.register_constraint(parameter_name, tightened)
    return tightened


def _clear_of_bound(value: torch.Tensor, constraint: Interval) -> torch.Tensor:
    """``value``, raised to twice a positive lower bound (at the bound the raw value is -inf)."""
    lower = constraint.lower_bound.to(value)
    return torch.where(lower > 0, torch.maximum(value, 2 * lower), value)


def _initialise_block(
    block: Kernel, name: str, spread: torch.Tensor, outputscale: torch.Tensor
) -> None:
    """Lengthscales = spread of z (mean spread if not ARD), outputscale as given; both bounded below."""
    if not isinstance(block, ScaleKernel) or not block.base_kernel.has_lengthscale:
        raise TypeError(
            f"{name} must be a ScaleKernel around a kernel with a lengthscale to be initialised "
            f"from data, got {type(block).__name__}"
        )
    base = block.base_kernel
    ard = base.lengthscale.size(-1) > 1
    lengthscale = spread.unsqueeze(-2) if ard else spread.mean(dim=-1, keepdim=True).unsqueeze(-1)
    base.lengthscale = _clear_of_bound(
        lengthscale, _bounded_below(base, "raw_lengthscale", LENGTHSCALE_LOWER_BOUND)
    )
    block.outputscale = _clear_of_bound(
        outputscale, _bounded_below(block, "raw_outputscale", OUTPUTSCALE_LOWER_BOUND)
    )


class ControlAffineGP(gpytorch.models.ExactGP):
    r"""Exact GP on :math:`x = [z, u]` with the control-affine kernel and an optional affine mean.

    .. math::

        v = \psi(z, u) + \eta, \qquad \psi \sim \mathcal{GP}\big(m(z, u),\,
        k_\alpha(z, z') + \textstyle\sum_j u_j k_{\beta_j}(z, z') u'_j\big),
        \qquad \eta \sim \mathcal{N}(0, \sigma_\eta^2).

    Defaults: ``ScaleKernel(RBFKernel(ard_num_dims=n))`` for :math:`k_\alpha` and for each
    :math:`k_{\beta_j}` (one per input), :class:`~gpytorch.means.ZeroMean`, and a
    :class:`~gpytorch.likelihoods.GaussianLikelihood` whose noise is bounded below by
    :data:`NOISE_LOWER_BOUND`. Leading batch dimensions of ``train_x``/``train_y`` are
    independent GPs (the default modules get that batch shape; user modules must match it).

    The data are never transformed inside the model, so gpytorch's eval-mode predictions are
    exactly those an exporter reproduces from the hyperparameters. Instead, the *default* modules
    are initialised from the data (user-supplied modules are left as given): with the residual
    :math:`r = y - m(x)` and its second moment :math:`s^2 = \overline{r^2}` (the prior variance
    of a zero-mean GP should cover it),

    .. math::

        \ell_{\alpha,d} = \ell_{\beta_j,d} = \operatorname{std}(z_d), \quad
        \sigma_\alpha^2 = \tfrac12 s^2, \quad
        \sigma_{\beta_j}^2 = \frac{s^2}{2 m\, \overline{u_j^2}}, \quad
        \sigma_\eta^2 = 10^{-2} s^2,

    so that the prior variance :math:`k(x, x)` matches :math:`s^2` on average (a zero spread or
    :math:`\overline{u_j^2} = 0` falls back to 1). :meth:`initialise_from_data` applies the same
    rule to user-supplied modules.

    :param train_x: ``(..., N, n + m)`` inputs, flat state :math:`z` then :math:`u`.
    :param train_y: ``(..., N)`` observed flat inputs :math:`v`.
    :param likelihood: a gpytorch likelihood, or ``None`` for the default.
    :param num_inputs: :math:`m`.
    :param alpha_kernel: :math:`k_\alpha` on :math:`z`, or ``None`` for the default.
    :param beta_kernel: one kernel shared by all inputs or a sequence of ``m``, or ``None``.
    :param mean_module: prior mean on ``[z, u]`` (e.g. :class:`~flatgp_torch.gp.means.AffineMean`),
        or ``None`` for zero.
    """

    def __init__(
        self,
        train_x: torch.Tensor | np.ndarray,
        train_y: torch.Tensor | np.ndarray,
        likelihood: Likelihood | None = None,
        *,
        num_inputs: int = 1,
        alpha_kernel: Kernel | None = None,
        beta_kernel: Kernel | Sequence[Kernel] | None = None,
        mean_module: Mean | None = None,
    ) -> None:
        if isinstance(num_inputs, bool) or not isinstance(num_inputs, int) or num_inputs < 1:
            raise ValueError(f"num_inputs must be a positive int, got {num_inputs!r}")
        train_x, train_y = _validated_training_data(train_x, train_y, num_inputs)
        batch_shape = train_x.shape[:-2]
        num_flat = train_x.size(-1) - num_inputs
        default_likelihood = likelihood is None
        if default_likelihood:
            likelihood = GaussianLikelihood(
                batch_shape=batch_shape, noise_constraint=GreaterThan(NOISE_LOWER_BOUND)
            )
        super().__init__(train_x, train_y, likelihood)
        self.num_inputs = num_inputs
        self.mean_module = ZeroMean() if mean_module is None else mean_module
        default_alpha = alpha_kernel is None
        default_beta = beta_kernel is None
        if default_alpha:
            alpha_kernel = _default_block(num_flat, batch_shape)
        if default_beta:
            beta_kernel = [_default_block(num_flat, batch_shape) for _ in range(num_inputs)]
        self.covar_module = ControlAffineKernel(alpha_kernel, beta_kernel, num_inputs=num_inputs)
        self.to(train_x.dtype)
        self.initialise_from_data(
            alpha=default_alpha, beta=default_beta, likelihood=default_likelihood
        )

    @property
    def batch_shape(self) -> torch.Size:
        """Batch shape of the independent GPs (leading dimensions of the training data)."""
        return self.train_inputs[0].shape[:-2]

    def initialise_from_data(
        self, *, alpha: bool = True, beta: bool = True, likelihood: bool = True
    ) -> None:
        r"""Set the hyperparameters of the selected modules to the data-driven values above.

        The constructor calls this for the default modules only; call it to initialise
        user-supplied blocks the same way. Each selected block must be a ``ScaleKernel`` around a
        kernel with a lengthscale (a non-ARD lengthscale gets the mean spread of ``z``); a shared
        :math:`k_\beta` uses the mean of :math:`\overline{u_j^2}` over the inputs; the likelihood
        must be a ``GaussianLikelihood``.
        """
        train_x, train_y = self.train_inputs[0], self.train_targets
        m = self.num_inputs
        with torch.no_grad():
            z, u = train_x[..., :-m], train_x[..., -m:]
            spread = z.std(dim=-2) if z.size(-2) > 1 else torch.ones_like(z[..., 0, :])
            spread = torch.where(spread > 0, spread, torch.ones_like(spread))
            residual = train_y - self.mean_module(train_x)
            second_moment = residual.pow(2).mean(dim=-1).clamp_min(_MIN_TARGET_SECOND_MOMENT)
            u_second_moment = u.pow(2).mean(dim=-2)
            u_second_moment = torch.where(
                u_second_moment > 0, u_second_moment, torch.ones_like(u_second_moment)
            )
            kernel = self.covar_module
            blocks: list[tuple[str, Kernel, torch.Tensor]] = []
            if alpha:
                blocks.append(("alpha_kernel", kernel.alpha_kernel, second_moment / 2))
            if beta:
                scales = (
                    u_second_moment.mean(dim=-1, keepdim=True)
                    if kernel.shared_beta
                    else u_second_moment
                )
                for j, block in enumerate(kernel.beta_kernels):
                    blocks.append(
                        (f"beta_kernels[{j}]", block, second_moment / (2 * m * scales[..., j]))
                    )
            for name, block, outputscale in blocks:
                _initialise_block(block, name, spread, outputscale)
            if likelihood:
                if not isinstance(self.likelihood, GaussianLikelihood):
                    raise TypeError(
                        f"likelihood must be a GaussianLikelihood to initialise its noise, "
                        f"got {type(self.likelihood).__name__}"
                    )
                noise = (_NOISE_FRACTION * second_moment).clamp_min(10 * NOISE_LOWER_BOUND)
                self.likelihood.noise = noise.unsqueeze(-1)

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


@dataclass(frozen=True)
class FitRecord:
    """What :func:`fit_gp` did.

    :ivar loss_history: ``(R, iterations)`` negative log marginal likelihood per data point of
        each restart, evaluated before each optimiser step.
    :ivar final_loss: ``(R,)`` the same after the last step.
    :ivar best: index of the restart with the lowest ``final_loss`` (the one returned).
    :ivar batch_sizes: number of restarts trained together in each batched model, in order.
    :ivar steps: ``optimiser steps of each restart; fewer than ``iterations`` when its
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


def restart_batch_size(num_data: int, restarts: int) -> int:
    r"""How many restarts :func:`fit_gp` trains together as one batched model.

    Batching saves the per-iteration Python and dispatch overhead of each extra restart, but it
    does not reduce the arithmetic (elementwise kernel work, Cholesky and its backward pass, all
    O(N^2)-O(N^3) per restart) and it streams all :math:`b` covariance matrices and their gradients
    through memory at once. Once those no longer fit in cache, a batch is slower than the same
    restarts one after the other (measured here: 8 batched restarts took 14x one restart at
    N = 1000, sequential 8x; at N = 500 both took about the same). The rule keeps the batch's
    covariance entries within a fixed budget:

    .. math::

        b = \min\big(R,\ \max(1,\ \lfloor 2^{19} / N^2 \rfloor)\big),

    i.e. all 8 restarts batched for N <= 256, 4 for N <= 362, pairs for N <= 512, sequential above.
    """
    return min(restarts, max(1, _RESTART_BATCH_BUDGET // num_data**2))


class _JitterEscalation:
    """Bounded jitter escalation for the Cholesky factorisations of a fit.

    Each step runs with gpytorch's ``cholesky_jitter`` set to the current rung of the ladder and
    one try, so a factorisation that fails without jitter is retried once with that jitter. If it
    still fails (``NotPSDError``), the step is repeated on the next rung, which is kept for the rest
    of the fit; past the last rung a ``RuntimeError`` names N and the jitter values tried.
    """

    def __init__(self, dtype: torch.dtype, num_data: int) -> None:
        default = gpytorch.settings.cholesky_jitter.value(dtype)
        self.ladder = tuple(j for j in _JITTER_LADDER if j >= default) or (default,)
        self.num_data = num_data
        self.rung = 0
        self.used = 0.0

    def run(self, step: Callable[[], torch.Tensor]) -> torch.Tensor:
        while True:
            jitter = self.ladder[self.rung]
            try:
                with (
                    gpytorch.settings.cholesky_jitter(float_value=jitter, double_value=jitter),
                    gpytorch.settings.cholesky_max_tries(1),
                    warnings.catch_warnings(record=True) as caught,
                ):
                    warnings.simplefilter("always", NumericalWarning)
                    result = step()
            except NotPSDError as error:
                if self.rung == len(self.ladder) - 1:
                    tried = ", ".join(f"{j:.0e}" for j in self.ladder)
                    raise RuntimeError(
                        f"the training covariance of N={self.num_data} points is not positive definite "
                        f"even with diagonal jitter {tried}; check for duplicated inputs, a noise "
                        f"lower bound that is too small, or a kernel that is not PSD"
                    ) from error
                self.rung += 1
                continue
            for caught_warning in caught:
                if issubclass(caught_warning.category, NumericalWarning):
                    self.used = max(self.used, jitter)
                else:
                    warnings.warn(caught_warning.message, caught_warning.category, stacklevel=2)
            return result


def _negative_mll(model: gpytorch.models.ExactGP) -> torch.Tensor:
    r"""Negative log marginal likelihood (with log priors) per data point, one value per batch element.

    Unlike :class:`gpytorch.mlls.ExactMarginalLogLikelihood`, which adds the priors of *all*
    batch elements to each element, each batch element gets only its own prior terms, so a
    batch of restarts is exactly a set of independent problems.
    """
    train_x, train_y = model.train_inputs[0], model.train_targets
    log_likelihood = model.likelihood(model(train_x)).log_prob(train_y)
    batch = log_likelihood.shape
    for _, module, prior, closure, _ in model.named_priors():
        log_prior = prior.log_prob(closure(module))
        log_likelihood = log_likelihood + log_prior.reshape(*batch, -1).sum(dim=-1)
    return -log_likelihood / train_y.size(-1)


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
    model: gpytorch.models.ExactGP,
    *,
    restart_batched: bool,
    iterations: int,
    lr: float,
    optimizer_name: str,
    jitter: _JitterEscalation,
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
    parameters go back to the last point :math:`	heta_k` whose evaluation was finite (the start
    of this step, or of the previous one if the step's first evaluation failed), the fit stops
    there, and the rest of the history repeats the loss at :math:`	heta_k`. A non-finite loss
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
            loss = per_restart(_negative_mll(model))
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
        final = jitter.run(lambda: per_restart(_negative_mll(model)))
    progress.update(iterations - shown)
    padded = history + [final] * (iterations - steps)
    return torch.stack(padded, dim=-1).cpu().numpy(), final.cpu().numpy(), steps


def _perturbed(
    raw: torch.Tensor, constraint: Interval | None, generator: torch.Generator
) -> torch.Tensor:
    r"""Log-uniform perturbation :math:`\theta' = a + (\theta - a)\, e^{\epsilon}`,
    :math:`\epsilon \sim U(-\ln 10, \ln 10)`, of a parameter bounded below by :math:`a`.

    Unconstrained parameters and those without a finite lower bound are returned unchanged.
    """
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


def _restart_initialisations(
    model: gpytorch.models.ExactGP, restarts: int, seed: int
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


def _restart_batch(model: ModelT, initialisations: list[dict[str, torch.Tensor]]) -> ModelT:
    """A copy of ``model`` holding the given restarts.

    One restart: a plain copy with those parameter values, trained exactly like a single fit.
    Several: every parameter and training tensor gets a leading restart axis.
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


def fit_gp(
    model: ModelT,
    *,
    iterations: int = 200,
    lr: float = 0.05,
    restarts: int = 1,
    seed: int = 0,
    progress: bool = True,
    optimizer: str = "adam",
    max_cholesky_size: int = 8000,
    batch_size: int | None = None,
) -> tuple[ModelT, FitRecord]:
    r"""Maximise the exact marginal likelihood of an ExactGP (e.g. :class:`ControlAffineGP`).

    Minimises :math:`-\frac1N \log p(y \mid X, \theta)` (plus log priors / N) over all
    parameters of the model and its likelihood, with an exact Cholesky factorisation for up to
    ``max_cholesky_size`` training points (gpytorch's default switches to conjugate gradients
    above 800 points).

    ``restarts = R > 1`` fits R initialisations: the model as given and R - 1 copies whose
    lower-bounded hyperparameters (lengthscales, outputscales, noise) are perturbed log-uniformly
    by a factor in [1/10, 10] (seeded by ``seed``). Restarts are trained as batched models with a
    leading batch axis (one batched Cholesky per iteration), in chunks of
    :func:`restart_batch_size` restarts (or ``batch_size``) so that batching is never slower than
    fitting them one after the other; a chunk of one restart is an ordinary, unbatched fit. With Adam, a batch of restarts follows exactly the
    trajectories of separate fits, since the losses are independent and Adam is elementwise.
    The restart with the lowest final loss is written into ``model``.

    ``optimizer="lbfgs"`` takes ``iterations`` L-BFGS steps with a strong-Wolfe line search and
    initial step ``lr`` (1.0 is the usual choice); batched restarts then share the line search.

    Non-positive-definite covariances are retried with escalating diagonal jitter (1e-8 to 1e-4;
    float32 starts at 1e-6); past 1e-4 a ``RuntimeError`` names N and the jitter tried. An
    evaluation that is not finite (a NaN covariance, loss or gradient, e.g. at a line-search trial
    point far out along a flat direction) ends that chunk's fit at its last finite point
    (:attr:`FitRecord.steps` < ``iterations``; the rest of the loss history repeats its loss).

    :returns: ``(model, record)``: the same model object, fitted in place and left in eval mode,
        and a :class:`FitRecord`. For a model with its own batch dimensions (independent GPs),
        ``restarts`` must be 1 and the recorded loss is the sum over those GPs.
    """
    if not isinstance(model, gpytorch.models.ExactGP):
        raise TypeError(f"model must be a gpytorch ExactGP, got {type(model).__name__}")
    for name, value, minimum in (("iterations", iterations, 1), ("restarts", restarts, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    if batch_size is not None and (
        isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1
    ):
        raise ValueError(f"batch_size must be None or an int >= 1, got {batch_size!r}")
    if not (isinstance(lr, int | float) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be a positive finite number, got {lr!r}")
    if optimizer not in ("adam", "lbfgs"):
        raise ValueError(f"optimizer must be 'adam' or 'lbfgs', got {optimizer!r}")
    if (
        isinstance(max_cholesky_size, bool)
        or not isinstance(max_cholesky_size, int)
        or max_cholesky_size < 1
    ):
        raise ValueError(f"max_cholesky_size must be a positive int, got {max_cholesky_size!r}")
    train_x = model.train_inputs[0]
    if restarts > 1 and train_x.dim() > 2:
        raise ValueError(
            f"restarts > 1 needs a non-batched model; got training inputs of shape {tuple(train_x.shape)}"
        )
    num_data = train_x.size(-2)
    chunk = (
        restart_batch_size(num_data, restarts) if batch_size is None else min(batch_size, restarts)
    )
    jitter = _JitterEscalation(train_x.dtype, num_data)
    train_options = {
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
            initialisations = _restart_initialisations(model, restarts, seed)
            histories, finals, fitted, steps_taken = [], [], [], ()
            batch_sizes = tuple(min(chunk, restarts - s) for s in range(0, restarts, chunk))
            for first in range(0, restarts, chunk):
                chunk_inits = initialisations[first : first + chunk]
                copied = _restart_batch(model, chunk_inits)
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
