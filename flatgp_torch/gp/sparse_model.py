r"""The sparse variational control-affine GP (SVGP, Hensman et al. 2015) for large training sets.

:math:`M` inducing points :math:`Z = [Z_z, Z_u]` live in the joint :math:`(z, u)` input space and
carry a whitened variational distribution :math:`q(w) = \mathcal N(\mu, S)`, :math:`S = R R^\top`,
over :math:`w = L^{-1}(\psi(Z) - m(Z))` with :math:`L L^\top = K_{ZZ} + \epsilon I`
(:math:`\epsilon`: the strategy's jitter). The predictive latent distribution at :math:`x` is

.. math::

    \mathbb E[\psi(x)] = m(x) + k(x, Z) L^{-\top} \mu, \qquad
    \operatorname{Var}[\psi(x)] = k(x, x) + \epsilon - \lVert L^{-1} k(Z, x) \rVert^2
        + \lVert R^\top L^{-1} k(Z, x) \rVert^2,

and since :math:`k(x, Z) = k_\alpha(z, Z_z) + \sum_j u_j\, k_{\beta_j}(z, Z_z) \odot Z_{u_j}^\top`
is affine in :math:`u`, the mean stays affine and the variance quadratic in :math:`u`, as for the
exact GP. :func:`~flatgp_torch.gp.fit.fit_gp` maximises the evidence lower bound

.. math::

    \mathcal L = \sum_{i=1}^N \mathbb E_{q}\big[\log p(y_i \mid \psi(x_i))\big]
        - \operatorname{KL}\big(q(w)\,\Vert\,\mathcal N(0, I)\big)

per data point, on minibatches. Per-step cost :math:`O(b M^2 + M^3)` for a minibatch of
:math:`b` points, independent of :math:`N`.
"""

from __future__ import annotations

from collections.abc import Sequence

import gpytorch
import numpy as np
import torch
from gpytorch.kernels import Kernel
from gpytorch.likelihoods import Likelihood
from gpytorch.means import Mean, ZeroMean
from gpytorch.variational import CholeskyVariationalDistribution, VariationalStrategy

from flatgp_torch.gp.initialisation import InitialisedFromData, default_block, default_likelihood
from flatgp_torch.gp.kernels import ControlAffineKernel
from flatgp_torch.gp.training_data import validated_training_data

__all__ = ["DEFAULT_NUM_INDUCING", "SparseControlAffineGP"]

DEFAULT_NUM_INDUCING = 256
"""Default number of inducing points :math:`M`."""


class SparseControlAffineGP(InitialisedFromData, gpytorch.models.ApproximateGP):
    r"""SVGP on :math:`x = [z, u]` with the control-affine kernel, learned inducing points and a whitened
    ``CholeskyVariationalDistribution``.

    The defaults (kernels, zero mean, likelihood with bounded noise) and their data-driven
    initialisation are those of :class:`~flatgp_torch.gp.model.ControlAffineGP`. The
    :math:`M = \min(\text{num\_inducing}, N)` inducing points start at evenly spaced rows of
    ``train_x``, the variational distribution at the prior, :math:`\mu = 0`, :math:`S = I`.
    The likelihood is a submodule (``model.likelihood``), so :func:`~flatgp_torch.gp.fit.fit_gp`
    fits its noise with the rest. The training data are kept as ``train_inputs`` /
    ``train_targets`` (as on an ExactGP) for the fit; the model itself is not batched.

    :param train_x: ``(N, n + m)`` inputs, flat state :math:`z` then :math:`u`.
    :param train_y: ``(N,)`` observed flat inputs :math:`v`.
    :param num_inducing: :math:`M`, at most ``N`` are used.
    :param num_inputs: :math:`m`.
    :param alpha_kernel: :math:`k_\alpha` on :math:`z`, or ``None`` for the default.
    :param beta_kernel: one kernel shared by all inputs or a sequence of ``m``, or ``None``.
    :param mean_module: prior mean on ``[z, u]``, or ``None`` for zero.
    :param likelihood: a gpytorch likelihood, or ``None`` for the default.
    """

    def __init__(
        self,
        train_x: torch.Tensor | np.ndarray,
        train_y: torch.Tensor | np.ndarray,
        *,
        num_inducing: int = DEFAULT_NUM_INDUCING,
        num_inputs: int = 1,
        alpha_kernel: Kernel | None = None,
        beta_kernel: Kernel | Sequence[Kernel] | None = None,
        mean_module: Mean | None = None,
        likelihood: Likelihood | None = None,
    ) -> None:
        train_x, train_y = validated_training_data(train_x, train_y, num_inputs)
        if train_x.dim() != 2:
            raise ValueError(
                f"SparseControlAffineGP takes train_x of shape (N, n + m), got {tuple(train_x.shape)}"
            )
        if isinstance(num_inducing, bool) or not isinstance(num_inducing, int) or num_inducing < 1:
            raise ValueError(f"num_inducing must be a positive int, got {num_inducing!r}")
        num_data = train_x.size(0)
        rows = torch.linspace(0, num_data - 1, min(num_inducing, num_data)).round().long()
        inducing_points = train_x[rows].clone()
        distribution = CholeskyVariationalDistribution(inducing_points.size(0))
        strategy = VariationalStrategy(
            self, inducing_points, distribution, learn_inducing_locations=True
        )
        # The distribution starts at its construction values, mu = 0 and S = I (the whitened
        # prior). Marked initialised, gpytorch does not re-draw it, with random noise, at the
        # first call; that re-draw would also overwrite a fit copied in from a restart.
        strategy.variational_params_initialized.fill_(1)
        super().__init__(strategy)
        is_default = {
            "alpha": alpha_kernel is None,
            "beta": beta_kernel is None,
            "likelihood": likelihood is None,
        }
        num_flat = train_x.size(-1) - num_inputs
        no_batch = torch.Size()
        self.num_inputs = num_inputs
        self.likelihood = default_likelihood(no_batch) if likelihood is None else likelihood
        self.mean_module = ZeroMean() if mean_module is None else mean_module
        if alpha_kernel is None:
            alpha_kernel = default_block(num_flat, no_batch)
        if beta_kernel is None:
            beta_kernel = [default_block(num_flat, no_batch) for _ in range(num_inputs)]
        self.covar_module = ControlAffineKernel(alpha_kernel, beta_kernel, num_inputs=num_inputs)
        self.register_buffer("_train_x", train_x)
        self.register_buffer("_train_y", train_y)
        self.to(train_x.dtype)
        self.initialise_from_data(**is_default)

    @property
    def train_inputs(self) -> tuple[torch.Tensor]:
        """``(train_x,)``, as on a gpytorch ExactGP."""
        return (self._train_x,)

    @property
    def train_targets(self) -> torch.Tensor:
        """``train_y``."""
        return self._train_y

    @property
    def num_inducing(self) -> int:
        """:math:`M`, the number of inducing points."""
        return self.variational_strategy.inducing_points.size(-2)

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))
