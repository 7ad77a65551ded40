r"""The single owner of every stability-filter default: :class:`FilterSettings`.

The filter (17) of the paper,

.. math::

    \min_{u, d}\ (\mathrm{mean}(u) - v_{des})^2 + \mathrm{var}(u) + \rho d^2
    \ \ \text{s.t.}\ \ 2 w (\mathrm{mean}(u) - v_{nom}) + 2 |w| \beta^{1/2}
    \sqrt{\mathrm{var}(u)} \le h + d, \quad u_{min} \le u \le u_{max},

has four settings: the confidence scale :math:`\beta^{1/2}` of Theorem 2 (paper: 2), the slack
weight :math:`\rho` (paper: 625), the input bounds and the solver. The config schema, the
controllers, :func:`~flatgp_torch.control.solve_filter` and the training-side coverage check
all read their defaults from here and nowhere else.

Example:

>>> s = FilterSettings()
>>> (s.beta_half, s.rho, s.method, s.u_min, s.u_max)
(2.0, 625.0, 'exact', -inf, inf)
>>> FilterSettings(rho=1e4, input_bounds=(-0.26, 0.26)).u_max
0.26
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

FilterMethod = Literal["exact", "clarabel"]
FILTER_METHODS: tuple[FilterMethod, ...] = ("exact", "clarabel")
"""``exact``: this project's exact solver (eliminates the slack, 1-D convex minimisation);
``clarabel``: the generic conic solver path (cvxpy + Clarabel, problem built once, DPP)."""


@dataclass(frozen=True)
class FilterSettings:
    r"""Settings of the stability filter, validated on construction.

    Args:
        beta_half: :math:`\beta^{1/2} \ge 0`, the confidence scale of the GP error bound
            (0: the certainty-equivalent filter). Paper: 2.
        rho: slack weight :math:`\rho > 0` of the CLF constraint. Paper: 625.
        input_bounds: ``(u_min, u_max)`` with ``u_min <= u_max`` (either may be infinite), or
            ``None`` for no bounds (``(-inf, inf)`` is stored as ``None``).
        method: ``"exact"`` or ``"clarabel"`` (:data:`FILTER_METHODS`).
    """

    beta_half: float = 2.0
    rho: float = 625.0
    input_bounds: tuple[float, float] | None = None
    method: FilterMethod = "exact"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.beta_half) and self.beta_half >= 0.0):
            raise ValueError(f"beta_half must be finite and >= 0, got {self.beta_half!r}")
        if not (math.isfinite(self.rho) and self.rho > 0.0):
            raise ValueError(f"rho must be finite and > 0, got {self.rho!r}")
        if self.method not in FILTER_METHODS:
            raise ValueError(f"method must be one of {FILTER_METHODS}, got {self.method!r}")
        if self.input_bounds is not None:
            u_min, u_max = (float(b) for b in self.input_bounds)
            if math.isnan(u_min) or math.isnan(u_max) or u_min > u_max:
                raise ValueError(
                    f"u_min must be <= u_max and not NaN, got input_bounds={self.input_bounds!r}"
                )
            unbounded = u_min == -math.inf and u_max == math.inf  # one representation of "none"
            object.__setattr__(self, "input_bounds", None if unbounded else (u_min, u_max))
        object.__setattr__(self, "beta_half", float(self.beta_half))
        object.__setattr__(self, "rho", float(self.rho))

    @property
    def u_min(self) -> float:
        return -math.inf if self.input_bounds is None else self.input_bounds[0]

    @property
    def u_max(self) -> float:
        return math.inf if self.input_bounds is None else self.input_bounds[1]
