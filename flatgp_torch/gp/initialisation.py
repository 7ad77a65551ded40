r"""Data-driven initialisation of the control-affine GP's hyperparameters.

With the residual :math:`r = y - m(x)` of the prior mean and its second moment
:math:`s^2 = \overline{r^2}` (the prior variance of a zero-mean GP should cover it),

.. math::

    \ell_{\alpha,d} = \ell_{\beta_j,d} = \operatorname{std}(z_d), \quad
    \sigma_\alpha^2 = \tfrac12 s^2, \quad
    \sigma_{\beta_j}^2 = \frac{s^2}{2 m\, \overline{u_j^2}}, \quad
    \sigma_\eta^2 = 10^{-2} s^2,

so that the prior variance :math:`k(x, x)` matches :math:`s^2` on average (a zero spread or
:math:`\overline{u_j^2} = 0` falls back to 1). Lengthscales and outputscales are bounded below
(:data:`~flatgp_torch.gp.defaults.LENGTHSCALE_LOWER_BOUND`,
:data:`~flatgp_torch.gp.defaults.OUTPUTSCALE_LOWER_BOUND`) by tightening gpytorch's default
``Positive`` constraint.
A block given an ``Interval`` constraint (e.g. the config's ``max_outputscale``) keeps it,
and a value above the midpoint of its bounds starts at the midpoint.
"""

from __future__ import annotations

import torch
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.kernels import Kernel, RBFKernel, ScaleKernel
from gpytorch.likelihoods import GaussianLikelihood, Likelihood
from gpytorch.means import Mean

from flatgp_torch.gp.defaults import (
    LENGTHSCALE_LOWER_BOUND,
    NOISE_LOWER_BOUND,
    OUTPUTSCALE_LOWER_BOUND,
)
from flatgp_torch.gp.kernels import ControlAffineKernel

__all__ = ["InitialisedFromData", "default_block", "default_likelihood", "initialise_from_data"]

_NOISE_FRACTION = 1e-2
_MIN_TARGET_SECOND_MOMENT = 1e-12


def default_block(num_flat: int, batch_shape: torch.Size) -> ScaleKernel:
    r"""``ScaleKernel(RBFKernel(ard_num_dims=n))``, the default :math:`k_\alpha` and :math:`k_{\beta_j}`."""
    return ScaleKernel(
        RBFKernel(ard_num_dims=num_flat, batch_shape=batch_shape), batch_shape=batch_shape
    )


def default_likelihood(batch_shape: torch.Size) -> GaussianLikelihood:
    r"""A ``GaussianLikelihood`` with noise bounded below by :data:`~flatgp_torch.gp.defaults.NOISE_LOWER_BOUND`."""
    return GaussianLikelihood(
        batch_shape=batch_shape, noise_constraint=GreaterThan(NOISE_LOWER_BOUND)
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
    r"""``value``, raised to twice a positive lower bound :math:`a` (at the bound the raw value
    is -inf), then lowered to the midpoint :math:`(a + b) / 2` of a finite upper bound :math:`b`
    (at :math:`b` it is +inf, and gpytorch's sigmoid is flat near it)."""
    lower = constraint.lower_bound.to(value)
    upper = constraint.upper_bound.to(value)
    raised = torch.where(lower > 0, torch.maximum(value, 2 * lower), value)
    return torch.where(torch.isfinite(upper), torch.minimum(raised, (lower + upper) / 2), raised)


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


def initialise_from_data(
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    *,
    kernel: ControlAffineKernel,
    mean_module: Mean,
    likelihood_module: Likelihood,
    alpha: bool = True,
    beta: bool = True,
    likelihood: bool = True,
) -> None:
    r"""Set the hyperparameters of the selected modules to the data-driven values above, in place.

    Each selected block must be a ``ScaleKernel`` around a kernel with a lengthscale (a non-ARD
    lengthscale gets the mean spread of ``z``); a shared :math:`k_\beta` uses the mean of
    :math:`\overline{u_j^2}` over the inputs; the likelihood must be a ``GaussianLikelihood``.

    :param train_x: ``(..., N, n + m)`` training inputs ``[z, u]``.
    :param train_y: ``(..., N)`` targets.
    :param kernel: the model's :class:`~flatgp_torch.gp.kernels.ControlAffineKernel`.
    :param mean_module: the model's prior mean (the residual is taken with respect to it).
    :param likelihood_module: the model's likelihood.
    :param alpha: initialise :math:`k_\alpha`.
    :param beta: initialise every :math:`k_{\beta_j}`.
    :param likelihood: initialise the noise variance.
    """
    m = kernel.num_inputs
    with torch.no_grad():
        z, u = train_x[..., :-m], train_x[..., -m:]
        spread = z.std(dim=-2) if z.size(-2) > 1 else torch.ones_like(z[..., 0, :])
        spread = torch.where(spread > 0, spread, torch.ones_like(spread))
        residual = train_y - mean_module(train_x)
        second_moment = residual.pow(2).mean(dim=-1).clamp_min(_MIN_TARGET_SECOND_MOMENT)
        u_second_moment = u.pow(2).mean(dim=-2)
        u_second_moment = torch.where(
            u_second_moment > 0, u_second_moment, torch.ones_like(u_second_moment)
        )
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
            if not isinstance(likelihood_module, GaussianLikelihood):
                raise TypeError(
                    f"likelihood must be a GaussianLikelihood to initialise its noise, "
                    f"got {type(likelihood_module).__name__}"
                )
            noise = (_NOISE_FRACTION * second_moment).clamp_min(10 * NOISE_LOWER_BOUND)
            likelihood_module.noise = noise.unsqueeze(-1)


class InitialisedFromData:
    """The :meth:`initialise_from_data` method of the control-affine models (exact and sparse):
    the rule of :func:`initialise_from_data` on the model's ``train_inputs[0]``,
    ``train_targets``, ``covar_module``, ``mean_module`` and ``likelihood``."""

    def initialise_from_data(
        self, *, alpha: bool = True, beta: bool = True, likelihood: bool = True
    ) -> None:
        r"""Set the hyperparameters of the selected modules to the data-driven values.

        The constructor calls this for the default modules only; call it to initialise
        user-supplied blocks the same way (see :func:`initialise_from_data` for the rule and
        what the blocks must be).
        """
        initialise_from_data(
            self.train_inputs[0],  # type: ignore[attr-defined]
            self.train_targets,  # type: ignore[attr-defined]
            kernel=self.covar_module,  # type: ignore[attr-defined]
            mean_module=self.mean_module,  # type: ignore[attr-defined]
            likelihood_module=self.likelihood,  # type: ignore[attr-defined]
            alpha=alpha,
            beta=beta,
            likelihood=likelihood,
        )
