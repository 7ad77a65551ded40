r"""Defaults of the GP side that other layers read too (torch-free, so the config can import it).

Each value is defined here once: :func:`~flatgp_torch.gp.fit.fit_gp`,
:func:`~flatgp_torch.gp.export.export_posterior`, the data-driven initialisation of
:mod:`~flatgp_torch.gp.initialisation` and the config read these names.

``MAX_CHOLESKY_SIZE``: the largest training set that is factorised exactly (Cholesky of the
:math:`N \times N` Gram matrix) by the fit, by the export and by the config's
``gp.max_cholesky_size``. gpytorch's own default leaves Cholesky for conjugate gradients above
800 points, which made its posterior variance wrong by up to 50% at N = 1000; here a larger set is
refused, never approximated.
"""

__all__ = [
    "LENGTHSCALE_LOWER_BOUND",
    "MAX_CHOLESKY_SIZE",
    "NOISE_LOWER_BOUND",
    "OUTPUTSCALE_LOWER_BOUND",
]

MAX_CHOLESKY_SIZE = 4000

NOISE_LOWER_BOUND = 1e-6
r"""Lower bound of the default likelihood's noise variance :math:`\sigma_\eta^2` (gpytorch's own
default, 1e-4, is too large for flat inputs estimated from accurate sensors)."""

OUTPUTSCALE_LOWER_BOUND = 1e-6
r"""Lower bound that the data-driven initialisation gives every block's outputscale.

gpytorch's ``Positive`` constraint is a softplus, which underflows to exactly 0 for raw values
below about -745 (float64); one long L-BFGS step gets there and the exported posterior, whose
blocks need :math:`\sigma^2 > 0`, is rejected."""

LENGTHSCALE_LOWER_BOUND = 1e-4
r"""Lower bound that the data-driven initialisation gives every block's lengthscale (and the
config's ``min_lengthscale: null``).

A lengthscale that underflows to 0 makes gpytorch's scaled distances ``inf - inf = NaN`` and the
Cholesky factorisation of the training covariance fails with a ``NanError``."""
