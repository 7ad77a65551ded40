r"""flatgp_torch: learning-based tracking control of differentially flat systems.

A control-affine Gaussian process learns the flat input
:math:`v = y^{(n)} = \psi(z, u) = \alpha(z) + \beta(z) u`; its exported posterior drives a
probabilistic feedback-linearising controller with a CLF stability filter solved as an SOCP.

Public names are imported lazily (PEP 562), so that ``import flatgp_torch`` and the numpy-only
runtime (:func:`load_posterior`, the controllers) never import torch; the ``TYPE_CHECKING``
block below declares the same names statically for type checkers and IDEs
(``tests/test_layers.py`` checks that it and ``_EXPORTS`` agree).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from flatgp_torch._version import __version__

if TYPE_CHECKING:
    from flatgp_torch import (
        config,
        control,
        data,
        estimation,
        figures,
        gp,
        pipelines,
        references,
        report,
        sensors,
        simulation,
        systems,
    )
    from flatgp_torch.estimation import FlatStateEKF
    from flatgp_torch.gp.export import export_posterior
    from flatgp_torch.gp.fit import FitRecord, fit_gp
    from flatgp_torch.gp.kernels import ControlAffineKernel
    from flatgp_torch.gp.means import AffineMean
    from flatgp_torch.gp.model import ControlAffineGP
    from flatgp_torch.gp.multi_output_posterior import load_posterior
    from flatgp_torch.gp.posterior import AffinePosterior
    from flatgp_torch.gp.sparse_model import SparseControlAffineGP
    from flatgp_torch.simulation import Rollout, simulate, simulate_batch


_EXPORTS: dict[str, str] = {
    "ControlAffineKernel": "flatgp_torch.gp.kernels",
    "AffineMean": "flatgp_torch.gp.means",
    "ControlAffineGP": "flatgp_torch.gp.model",
    "SparseControlAffineGP": "flatgp_torch.gp.sparse_model",
    "fit_gp": "flatgp_torch.gp.fit",
    "FitRecord": "flatgp_torch.gp.fit",
    "export_posterior": "flatgp_torch.gp.export",
    "load_posterior": "flatgp_torch.gp.multi_output_posterior",
    "AffinePosterior": "flatgp_torch.gp.posterior",
    "FlatStateEKF": "flatgp_torch.estimation",
    "simulate": "flatgp_torch.simulation",
    "Rollout": "flatgp_torch.simulation",
    "simulate_batch": "flatgp_torch.simulation",
}
_SUBMODULES = {
    "control",
    "systems",
    "references",
    "sensors",
    "simulation",
    "estimation",
    "data",
    "config",
    "report",
    "figures",
    "gp",
    "pipelines",
}

__all__ = [
    "AffineMean",
    "AffinePosterior",
    "ControlAffineGP",
    "ControlAffineKernel",
    "FitRecord",
    "FlatStateEKF",
    "Rollout",
    "SparseControlAffineGP",
    "__version__",
    "config",
    "control",
    "data",
    "estimation",
    "export_posterior",
    "figures",
    "fit_gp",
    "gp",
    "load_posterior",
    "pipelines",
    "references",
    "report",
    "sensors",
    "simulate",
    "simulate_batch",
    "simulation",
    "systems",
]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
