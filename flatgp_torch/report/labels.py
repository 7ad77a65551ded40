"""How the report names and orders what it shows: controllers, bound settings, scenarios, durations,
the samples a posterior was checked on, flat-state coordinates and GP hyperparameters.

The five controllers of the paper and the variants the shipped configs run next to them (the
exact-bound robust LQR, and the cvxpy + Clarabel timing entries by their labels
``constrained_qp_clarabel`` and ``socp_clarabel``) come first, in :data:`DISPLAY_NAMES` order
(each variant after its controller, as the configs list them), then any other controller label
in the order it first appears, shown as given.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from flatgp_torch.report.results import Bounds, Scenario

__all__ = [
    "CHECK_TITLES",
    "DISPLAY_NAMES",
    "bounds_sort_key",
    "bounds_text",
    "controller_order",
    "coordinate_name",
    "display_name",
    "format_seconds",
    "hyperparameter_name",
    "hyperparameter_rows",
    "plural",
    "scenario_text",
]

DISPLAY_NAMES = {
    "nominal_lqr": "nominal LQR",
    "closed_form": "closed form",
    "constrained_qp": "constrained QP",
    "constrained_qp_clarabel": "constrained QP (cvxpy)",
    "robust_lqr": "robust LQR",
    "robust_lqr_exact": "robust LQR exact",
    "socp": "SOCP",
    "socp_clarabel": "SOCP (cvxpy)",
}


#: The samples a posterior is checked on (training summary keys, and the trajectories of the
#: evaluation), by their titles.
CHECK_TITLES = {
    "held_out": "held-out block",
    "evaluation_reference": "evaluation reference (nominal LQR)",
    "trajectories": "evaluation trajectories (mean over rollouts)",
}


def display_name(controller: str) -> str:
    """The report's name of a controller key; unknown keys are shown as given."""
    return DISPLAY_NAMES.get(controller, controller)


def controller_order(names: Sequence[str]) -> tuple[str, ...]:
    """The distinct ``names``: the paper's controllers first, then the others as first given."""
    known = [name for name in DISPLAY_NAMES if name in names]
    extras = [name for name in dict.fromkeys(names) if name not in DISPLAY_NAMES]
    return (*known, *extras)


def bounds_sort_key(bounds: Bounds | None) -> tuple[int, float, float]:
    """Sort key: no bounds first, then by lower and upper bound (a missing one is infinite)."""
    if bounds is None:
        return (0, 0.0, 0.0)
    low, high = bounds
    return (1, -math.inf if low is None else low, math.inf if high is None else high)


def bounds_text(bounds: Bounds | None, unit: str = "") -> str:
    """``no input bounds``, ``u <= 1``, ``-1 <= u`` or ``-1 <= u <= 1``, followed by the input's
    ``unit`` when given; an angle in ``rad`` also in degrees: ``-0.261799 <= u <= 0.261799 rad
    (-15 to 15 deg)``."""
    if bounds is None:
        return "no input bounds"
    low, high = bounds
    if low is None:
        text = f"u <= {high:g}"
    elif high is None:
        text = f"{low:g} <= u"
    else:
        text = f"{low:g} <= u <= {high:g}"
    if not unit:
        return text
    if unit != "rad":
        return f"{text} {unit}"
    degrees = [f"{math.degrees(b):.4g}" for b in (low, high) if b is not None]
    return f"{text} rad ({' to '.join(degrees)} deg)"


def scenario_text(scenario: Scenario) -> str:
    """``A = 0.2, omega = 0.3`` for the scenario ``(0.2, 0.3)``."""
    return f"A = {scenario[0]:g}, omega = {scenario[1]:g}"


def format_seconds(seconds: float) -> str:
    """Three significant digits in us, ms or s."""
    if seconds < 1e-3:
        return f"{seconds * 1e6:.3g} us"
    if seconds < 1.0:
        return f"{seconds * 1e3:.3g} ms"
    return f"{seconds:.3g} s"


def plural(count: int, noun: str) -> str:
    """``1 scenario``, ``2 scenarios``, ``2 batches``: the count and the noun, plural unless
    ``count == 1``."""
    if count == 1:
        return f"{count} {noun}"
    return f"{count} {noun}es" if noun.endswith(("s", "ch", "sh", "x")) else f"{count} {noun}s"


def coordinate_name(index: int) -> str:
    """Flat-state coordinate ``index`` of :math:`z = (y, y', y'', \\dots)`: ``y``, ``y'``, ..."""
    return "y" + "'" * index if index < 4 else f"y^({index})"


def hyperparameter_name(key: str) -> str:
    """A readable name of a GPyTorch parameter path, e.g. ``alpha outputscale``."""
    if key.startswith("likelihood"):
        return "noise variance"
    parts = [p for p in key.split(".") if p not in ("covar_module", "base_kernel")]
    parts = [p.replace("_kernels", "").replace("_kernel", "") for p in parts]
    if len(parts) >= 2 and parts[1].isdigit():  # beta_kernels.0 -> beta_0
        parts = [f"{parts[0]}_{parts[1]}", *parts[2:]]
    return " ".join(parts)


def hyperparameter_rows(hyperparameters: Mapping[str, object]) -> dict[str, float]:
    """Hyperparameters by readable name, one entry per element (``alpha lengthscale of y'``)."""
    rows: dict[str, float] = {}
    for key, value in hyperparameters.items():
        flat = np.ravel(np.asarray(value, dtype=np.float64))
        name = hyperparameter_name(key)
        if flat.size == 1:
            rows[name] = float(flat[0])
        else:
            rows.update({f"{name} of {coordinate_name(i)}": float(v) for i, v in enumerate(flat)})
    return rows
