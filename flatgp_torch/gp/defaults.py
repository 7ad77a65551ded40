r"""Defaults of the GP side that other layers read too (torch-free, so the config can import it).

``MAX_CHOLESKY_SIZE``: the largest training set that is factorised exactly (Cholesky of the
:math:`N \times N` Gram matrix) by :func:`~flatgp_torch.gp.models.fit_gp`, by
:func:`~flatgp_torch.gp.export.export_posterior` and by the config's ``gp.max_cholesky_size``.
gpytorch's own default leaves Cholesky for conjugate gradients above 800 points, which made its
posterior variance wrong by up to 50% at N = 1000; here a larger set is refused, never
approximated.
"""

MAX_CHOLESKY_SIZE = 4000
