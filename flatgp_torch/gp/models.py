r"""The training side's public names in one import: the model, its fit and the lower bounds.

The concepts live in their own modules: :mod:`~flatgp_torch.gp.model` (:class:`ControlAffineGP`),
:mod:`~flatgp_torch.gp.initialisation`, :mod:`~flatgp_torch.gp.fit` (:func:`fit_gp`,
:class:`FitRecord`), :mod:`~flatgp_torch.gp.jitter`, :mod:`~flatgp_torch.gp.restarts` and
:mod:`~flatgp_torch.gp.defaults` (the bounds).
"""

from __future__ import annotations

from flatgp_torch.gp.defaults import (
    LENGTHSCALE_LOWER_BOUND,
    NOISE_LOWER_BOUND,
    OUTPUTSCALE_LOWER_BOUND,
)
from flatgp_torch.gp.fit import FitRecord, fit_gp
from flatgp_torch.gp.model import AlphaBetaPosterior, ControlAffineGP
from flatgp_torch.gp.restarts import restart_batch_size

__all__ = [
    "LENGTHSCALE_LOWER_BOUND",
    "NOISE_LOWER_BOUND",
    "OUTPUTSCALE_LOWER_BOUND",
    "AlphaBetaPosterior",
    "ControlAffineGP",
    "FitRecord",
    "fit_gp",
    "restart_batch_size",
]
