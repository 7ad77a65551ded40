r"""The single owner of the robust LQRs' defaults: :class:`RobustSettings`.

Both robust LQRs (:class:`~flatgp_torch.control.robust_inverse.InverseRobustLQR`, the baseline
of [5], and :class:`~flatgp_torch.control.robust_lqr.RobustLQR`, this project's variant) add

.. math:: v_{rob} = -c\,\varsigma(w), \qquad \Pr\{|\text{flat-input error}| \le c\} = \sqrt{1 - \delta},

with :math:`c \in [0, c_0]` (at the cap :math:`c_0` when no smaller bound reaches the
probability) and :math:`\varsigma(w) = \mathrm{sign}(w)` (the authors' code) or
:math:`\mathrm{clip}(w / \varepsilon, -1, 1)` with a boundary layer :math:`\varepsilon > 0`.
The paper's values: :math:`\delta = 0.05`, :math:`c_0 = 100`.

Example:

>>> s = RobustSettings()
>>> (s.delta, s.max_bound, s.boundary_layer, round(s.probability, 6))
(0.05, 100.0, 0.0, 0.974679)
>>> RobustSettings(boundary_layer=0.1).direction(0.025)
0.25
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from flatgp_torch.control.ratio_bound import DEFAULT_CAP

__all__ = ["DEFAULT_BOUNDARY_LAYER", "DEFAULT_DELTA", "RobustSettings"]

#: The paper's failure probability :math:`\delta` of the bound.
DEFAULT_DELTA = 0.05
#: No boundary layer: the authors' :math:`\mathrm{sign}(w)`.
DEFAULT_BOUNDARY_LAYER = 0.0


@dataclass(frozen=True)
class RobustSettings:
    r"""Tuning of a robust LQR (module docstring).

    Attributes:
        delta: failure probability, the bound holds with probability :math:`\sqrt{1 - \delta}`.
        max_bound: the cap :math:`c_0` of the bound.
        boundary_layer: :math:`\varepsilon` of :math:`\mathrm{clip}(w / \varepsilon, -1, 1)`;
            0 is the authors' :math:`\mathrm{sign}(w)`.
    """

    delta: float = DEFAULT_DELTA
    max_bound: float = DEFAULT_CAP
    boundary_layer: float = DEFAULT_BOUNDARY_LAYER

    def __post_init__(self) -> None:
        if not 0.0 < self.delta < 1.0:
            raise ValueError(f"delta must lie in (0, 1), got {self.delta!r}")
        if not (math.isfinite(self.max_bound) and self.max_bound > 0.0):
            raise ValueError(f"max_bound must be finite and > 0, got {self.max_bound!r}")
        if not (math.isfinite(self.boundary_layer) and self.boundary_layer >= 0.0):
            raise ValueError(f"boundary_layer must be finite and >= 0, got {self.boundary_layer!r}")

    @property
    def probability(self) -> float:
        r""":math:`\sqrt{1 - \delta}`."""
        return math.sqrt(1.0 - self.delta)

    def direction(self, w: float) -> float:
        r""":math:`\varsigma(w)`: :math:`\mathrm{sign}(w)` or :math:`\mathrm{clip}(w/\varepsilon, -1, 1)`;
        NaN for a non-finite :math:`w` (either way)."""
        if not math.isfinite(w):
            return math.nan
        if self.boundary_layer > 0.0:
            return min(max(w / self.boundary_layer, -1.0), 1.0)
        return math.copysign(1.0, w) if w != 0.0 else 0.0
