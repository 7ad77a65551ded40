r"""Tracking controllers for flat systems: the Riccati CLF, the SOCP stability filter, baselines.

Names are imported lazily (PEP 562): ``import flatgp_torch.control`` imports neither cvxpy nor
torch; cvxpy is imported only when the Clarabel path of the filter is first used. The
``TYPE_CHECKING`` block declares the same names statically for type checkers and IDEs.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from flatgp_torch.control.affine_form import AffineForm, SingleInputForm
    from flatgp_torch.control.chance_constraints import (
        ChanceConstraint,
        FlatStateChanceConstraints,
        discretised_integrator_chains,
    )
    from flatgp_torch.control.clarabel import SocpFilter
    from flatgp_torch.control.clf import ClfDesign, ClfTerms, integrator_chain, lqr_clf
    from flatgp_torch.control.controllers import (
        CONTROLLERS,
        ClosedForm,
        ConstrainedQP,
        Controller,
        NominalLQR,
        RobustLQR,
        SocpController,
        make_controller,
    )
    from flatgp_torch.control.exact_filter import ExactFilter
    from flatgp_torch.control.filter_base import FilterSolution
    from flatgp_torch.control.multi_input_filter import (
        MultiInputFilter,
        MultiInputSolution,
        solve_multi_input_filter,
    )
    from flatgp_torch.control.settings import FILTER_METHODS, FilterSettings
    from flatgp_torch.control.socp import solve_filter, solve_filter_batch

_EXPORTS: dict[str, str] = {
    "AffineForm": "flatgp_torch.control.affine_form",
    "SingleInputForm": "flatgp_torch.control.affine_form",
    "ClfDesign": "flatgp_torch.control.clf",
    "ClfTerms": "flatgp_torch.control.clf",
    "integrator_chain": "flatgp_torch.control.clf",
    "lqr_clf": "flatgp_torch.control.clf",
    "FilterSolution": "flatgp_torch.control.filter_base",
    "SocpFilter": "flatgp_torch.control.clarabel",
    "ExactFilter": "flatgp_torch.control.exact_filter",
    "FilterSettings": "flatgp_torch.control.settings",
    "FILTER_METHODS": "flatgp_torch.control.settings",
    "solve_filter": "flatgp_torch.control.socp",
    "solve_filter_batch": "flatgp_torch.control.socp",
    "Controller": "flatgp_torch.control.controllers",
    "NominalLQR": "flatgp_torch.control.controllers",
    "ClosedForm": "flatgp_torch.control.controllers",
    "ConstrainedQP": "flatgp_torch.control.controllers",
    "SocpController": "flatgp_torch.control.controllers",
    "RobustLQR": "flatgp_torch.control.controllers",
    "make_controller": "flatgp_torch.control.controllers",
    "CONTROLLERS": "flatgp_torch.control.controllers",
    "MultiInputFilter": "flatgp_torch.control.multi_input_filter",
    "MultiInputSolution": "flatgp_torch.control.multi_input_filter",
    "solve_multi_input_filter": "flatgp_torch.control.multi_input_filter",
    "ChanceConstraint": "flatgp_torch.control.chance_constraints",
    "FlatStateChanceConstraints": "flatgp_torch.control.chance_constraints",
    "discretised_integrator_chains": "flatgp_torch.control.chance_constraints",
}

__all__ = [
    "CONTROLLERS",
    "FILTER_METHODS",
    "AffineForm",
    "ChanceConstraint",
    "ClfDesign",
    "ClfTerms",
    "ClosedForm",
    "ConstrainedQP",
    "Controller",
    "ExactFilter",
    "FilterSettings",
    "FilterSolution",
    "FlatStateChanceConstraints",
    "MultiInputFilter",
    "MultiInputSolution",
    "NominalLQR",
    "RobustLQR",
    "SingleInputForm",
    "SocpController",
    "SocpFilter",
    "discretised_integrator_chains",
    "integrator_chain",
    "lqr_clf",
    "make_controller",
    "solve_filter",
    "solve_filter_batch",
    "solve_multi_input_filter",
]


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
