r"""The control-affine exact GP of Greeff, Hall & Schoellig (CDC 2021), eqs. (10)-(12).

.. math::

    v = \psi(z, u) + \eta, \qquad \psi \sim \mathcal{GP}\big(m(z, u),\,
    k_\alpha(z, z') + \textstyle\sum_j u_j k_{\beta_j}(z, z') u'_j\big),
    \qquad \eta \sim \mathcal{N}(0, \sigma_\eta^2).

Its hyperparameters are fitted by :func:`~flatgp_torch.gp.fit.fit_gp`; its posterior of
:math:`(\alpha(z), \beta(z))` is :meth:`ControlAffineGP.alpha_beta_posterior`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import gpytorch
import numpy as np
import torch
from gpytorch.kernels import Kernel
from gpytorch.likelihoods import Likelihood
from gpytorch.means import Mean, ZeroMean
from linear_operator.utils.cholesky import psd_safe_cholesky

from flatgp_torch.gp.initialisation import InitialisedFromData, default_block, default_likelihood
from flatgp_torch.gp.kernels import ControlAffineKernel
from flatgp_torch.gp.training_data import validated_training_data

__all__ = ["AlphaBetaPosterior", "ControlAffineGP"]


class AlphaBetaPosterior(NamedTuple):
    r"""Posterior of :math:`f(z) = (\alpha(z), \beta_1(z), \dots, \beta_m(z))` at each of a batch of states.

    :ivar mean: ``(..., B, m + 1)``, :math:`\mathbb E[f(z_b)]`.
    :ivar covariance: ``(..., B, m + 1, m + 1)``, :math:`\operatorname{Cov}[f(z_b)]` (joint over
        the components at one state; states are not correlated here).
    """

    mean: torch.Tensor
    covariance: torch.Tensor


class ControlAffineGP(InitialisedFromData, gpytorch.models.ExactGP):
    r"""Exact GP on :math:`x = [z, u]` with the control-affine kernel and an optional affine mean.

    Defaults: ``ScaleKernel(RBFKernel(ard_num_dims=n))`` for :math:`k_\alpha` and for each
    :math:`k_{\beta_j}` (one per input), :class:`~gpytorch.means.ZeroMean`, and a
    :class:`~gpytorch.likelihoods.GaussianLikelihood` whose noise is bounded below by
    :data:`~flatgp_torch.gp.defaults.NOISE_LOWER_BOUND`. Leading batch dimensions of
    ``train_x``/``train_y`` are independent GPs (the default modules get that batch shape; user
    modules must match it).

    The data are never transformed inside the model, so gpytorch's eval-mode predictions are
    exactly those an exporter reproduces from the hyperparameters. Instead, the *default* modules
    are initialised from the data by the rule of :mod:`~flatgp_torch.gp.initialisation`
    (user-supplied modules are left as given; :meth:`initialise_from_data` applies the same rule
    to them).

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
        train_x, train_y = validated_training_data(train_x, train_y, num_inputs)
        batch_shape = train_x.shape[:-2]
        num_flat = train_x.size(-1) - num_inputs
        is_default = {
            "alpha": alpha_kernel is None,
            "beta": beta_kernel is None,
            "likelihood": likelihood is None,
        }
        super().__init__(
            train_x, train_y, default_likelihood(batch_shape) if likelihood is None else likelihood
        )
        self.num_inputs = num_inputs
        self.mean_module = ZeroMean() if mean_module is None else mean_module
        if alpha_kernel is None:
            alpha_kernel = default_block(num_flat, batch_shape)
        if beta_kernel is None:
            beta_kernel = [default_block(num_flat, batch_shape) for _ in range(num_inputs)]
        self.covar_module = ControlAffineKernel(alpha_kernel, beta_kernel, num_inputs=num_inputs)
        self.to(train_x.dtype)
        self.initialise_from_data(**is_default)

    @property
    def batch_shape(self) -> torch.Size:
        """Batch shape of the independent GPs (leading dimensions of the training data)."""
        return self.train_inputs[0].shape[:-2]

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    def alpha_beta_posterior(self, z: torch.Tensor | np.ndarray) -> AlphaBetaPosterior:
        r"""Joint posterior of :math:`f = (\alpha, \beta_1, \dots, \beta_m)` at states ``z`` (eval mode).

        Under the prior the components are independent GPs, :math:`f_0 = \alpha \sim
        \mathcal{GP}(m(z, 0), k_\alpha)` and :math:`f_j = \beta_j \sim \mathcal{GP}(m(z, e_j) -
        m(z, 0), k_{\beta_j})`, and an observation :math:`y_i` of :math:`\psi(x_i)` has
        covariance :math:`c_0(z, x_i) = k_\alpha(z, z_i)`, :math:`c_j(z, x_i) = k_{\beta_j}(z,
        z_i) u_{ij}` with them. With :math:`K_y = k(X, X) + \sigma_\eta^2 I` (the likelihood's
        noise),

        .. math::

            \mathbb E[f_c(z)] = \bar f_c(z) + c_c(z, X) K_y^{-1} (y - m(X)), \qquad
            \operatorname{Cov}[f_c(z), f_d(z)] = \delta_{cd} k_c(z, z) - c_c(z, X) K_y^{-1} c_d(X, z),

        so that the posterior of :math:`\psi(z, u)` is :math:`\mathbb E = [1, u^\top]\,
        \mathbb E[f]` and :math:`\operatorname{Var} = [1, u^\top] \operatorname{Cov}[f]
        [1, u^\top]^\top`, gpytorch's own prediction at :math:`[z, u]`. The mean module must be
        affine in :math:`u` (``ZeroMean``, ``ConstantMean`` and
        :class:`~flatgp_torch.gp.means.AffineMean` are).

        :param z: ``(..., B, n)`` flat states (leading dimensions broadcast with the model's batch).
        :returns: an :class:`AlphaBetaPosterior`, mean ``(..., B, m + 1)`` and covariance
            ``(..., B, m + 1, m + 1)``, in the model's dtype.
        """
        if self.training:
            raise RuntimeError("alpha_beta_posterior needs eval mode: call model.eval() first")
        kernel = self.covar_module
        if kernel.active_dims is not None:
            raise ValueError("alpha_beta_posterior needs a ControlAffineKernel without active_dims")
        train_x, train_y = self.train_inputs[0], self.train_targets
        m = self.num_inputs
        z = torch.as_tensor(z, dtype=train_x.dtype, device=train_x.device)
        num_flat = train_x.size(-1) - m
        if z.dim() < 2 or z.size(-1) != num_flat:
            raise ValueError(
                f"z must have shape (..., B, n) with n = {num_flat}, got {tuple(z.shape)}"
            )
        basis = torch.cat([z.new_zeros(1, m), torch.eye(m, dtype=z.dtype, device=z.device)])
        x_basis = torch.cat(
            [
                z.unsqueeze(-3).expand(*z.shape[:-2], m + 1, *z.shape[-2:]),
                basis[:, None, :].expand(m + 1, z.size(-2), m),
            ],
            dim=-1,
        )  # (..., m + 1, B, n + m): [z, 0] then [z, e_j]
        prior = self.mean_module(x_basis)
        prior_mean = torch.cat([prior[..., :1, :], prior[..., 1:, :] - prior[..., :1, :]], dim=-2)
        x_star = x_basis[..., 0, :, :]
        beta_cross = kernel.beta_covar(x_star, train_x)
        beta_var = kernel.beta_covar(x_star, diag=True)
        if m == 1:
            beta_cross, beta_var = beta_cross.unsqueeze(-3), beta_var.unsqueeze(-2)
        u_train = train_x[..., -m:].transpose(-1, -2).unsqueeze(-2)  # (..., m, 1, N)
        cross = torch.cat(
            [kernel.alpha_covar(x_star, train_x).unsqueeze(-3), beta_cross * u_train], dim=-3
        )  # (..., m + 1, B, N)
        prior_var = torch.cat([kernel.alpha_covar(x_star, diag=True).unsqueeze(-2), beta_var], -2)
        noisy = self.likelihood(self.forward(train_x), train_x).covariance_matrix
        factor = psd_safe_cholesky(noisy)
        weights = torch.cholesky_solve((train_y - self.mean_module(train_x)).unsqueeze(-1), factor)
        mean = prior_mean + (cross @ weights.unsqueeze(-3)).squeeze(-1)
        whitened = torch.linalg.solve_triangular(
            factor.unsqueeze(-3), cross.transpose(-1, -2), upper=False
        )  # (..., m + 1, N, B)
        reduction = torch.einsum("...cnb,...dnb->...bcd", whitened, whitened)
        covariance = torch.diag_embed(prior_var.transpose(-1, -2)) - reduction
        return AlphaBetaPosterior(mean.transpose(-1, -2), covariance)
