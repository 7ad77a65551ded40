r"""Half-space chance constraints on the flat state one control step ahead.

With ``p`` flat outputs stacked into the flat state :math:`z` (each output's integrator chain
one after the other) and the flat input :math:`v \in \mathbb{R}^p` held over one control period,
the next flat state is :math:`z^+ = A_d z + B_d v`. The GP predicts :math:`v \sim
\mathcal{N}(\mu(u), \mathrm{diag}(\sigma_i^2(u)))` with :math:`\mu_i(u) = c_i \cdot [1, u]` and
:math:`\sigma_i^2(u) = [1, u]^\top \Sigma_i [1, u]` (independent outputs), so
:math:`a^\top z^+` is Gaussian with mean :math:`a^\top A_d z + g \cdot \mu(u)` and variance
:math:`\sum_i g_i^2 \sigma_i^2(u)`, :math:`g = B_d^\top a`. The constraint
:math:`\Pr[a_j^\top z^+ \le b_j] \ge 1 - \epsilon_j` is then exactly the second-order cone

.. math::

    a_j^\top A_d z + g_j \cdot \mu(u) + \Phi^{-1}(1 - \epsilon_j)
    \sqrt{\textstyle\sum_i g_{ji}^2 \sigma_i^2(u)} \le b_j + s_j,

softened by its own slack :math:`s_j \ge 0`, which the filter penalises by
:math:`\rho_j s_j^2` (``slack_weight``; by default the CLF slack weight :math:`\rho` of the
paper, as the authors' MIMO filter weighs its stability and state slacks alike). The cone is
convex only for :math:`\Phi^{-1}(1 - \epsilon_j) \ge 0`, hence :math:`0 < \epsilon_j \le 1/2`.

Example:
    >>> a_d, b_d = discretised_integrator_chains((3, 3), dt=0.01)
    >>> below = ChanceConstraint(a=(1.0, 0, 0, 0, 0, 0), b=0.5, epsilon=0.05)  # x <= 0.5
    >>> constraints = FlatStateChanceConstraints(a_d, b_d, (below,))
    >>> round(float(constraints.quantiles[0]), 4)
    1.6449
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtri

from flatgp_torch.control.settings import FilterSettings

__all__ = ["ChanceConstraint", "FlatStateChanceConstraints", "discretised_integrator_chains"]

FloatArray = NDArray[np.float64]
_SPEC_KEYS = ("a", "b", "epsilon", "slack_weight")


@dataclass(frozen=True)
class ChanceConstraint:
    r"""One half-space :math:`a^\top z^+ \le b`, held with probability :math:`1 - \epsilon`.

    Attributes:
        a: the normal on the stacked flat state (length :math:`\sum_i n_i`), finite, not all 0.
        b: the offset, finite.
        epsilon: the allowed violation probability, :math:`0 < \epsilon \le 1/2`.
        slack_weight: :math:`\rho_j > 0`, the weight of the slack :math:`s_j` in the objective.
    """

    a: tuple[float, ...]
    b: float
    epsilon: float
    slack_weight: float = FilterSettings.rho

    def __post_init__(self) -> None:
        try:
            a = tuple(float(x) for x in self.a)
        except (TypeError, ValueError) as error:
            raise ValueError(f"a must be a list of numbers, got {self.a!r}") from error
        if not a or not all(math.isfinite(x) for x in a) or not any(a):
            raise ValueError(f"a must be a non-empty list of finite numbers, not all 0, got {a}")
        b, epsilon, weight = (_number(self, key) for key in ("b", "epsilon", "slack_weight"))
        if not math.isfinite(b):
            raise ValueError(f"b must be finite, got {b}")
        if not 0.0 < epsilon <= 0.5:
            raise ValueError(f"epsilon must satisfy 0 < epsilon <= 0.5, got {epsilon}")
        if not (math.isfinite(weight) and weight > 0.0):
            raise ValueError(f"slack_weight must be finite and > 0, got {weight}")
        for key, value in zip(_SPEC_KEYS, (a, b, epsilon, weight), strict=True):
            object.__setattr__(self, key, value)

    @classmethod
    def from_mapping(cls, spec: Mapping[str, Any]) -> ChanceConstraint:
        """Build from a config mapping with keys ``a``, ``b``, ``epsilon`` (and ``slack_weight``)."""
        unknown = sorted(set(spec) - set(_SPEC_KEYS))
        if unknown:
            raise ValueError(f"unknown chance-constraint key(s) {unknown}; valid: {_SPEC_KEYS}")
        missing = [key for key in _SPEC_KEYS[:3] if key not in spec]
        if missing:
            raise ValueError(f"chance constraint is missing key(s) {missing}")
        return cls(**spec)


def _number(constraint: ChanceConstraint, key: str) -> float:
    value = getattr(constraint, key)
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{key} must be a number, got {value!r}")
    return float(value)


def discretised_integrator_chains(
    orders: Sequence[int], dt: float
) -> tuple[FloatArray, FloatArray]:
    r"""Exact zero-order-hold discretisation of ``p`` integrator chains, :math:`(A_d, B_d)`.

    For one chain of order :math:`n` (state :math:`[y, \dot y, \dots, y^{(n-1)}]`, input
    :math:`y^{(n)}`), :math:`e^{A\,dt}` has entries :math:`dt^{l-k} / (l-k)!` for :math:`l \ge k`
    and :math:`B_d` entries :math:`dt^{n-k} / (n-k)!`; the chains are stacked block-diagonally,
    shapes ``(sum(orders), sum(orders))`` and ``(sum(orders), p)``.
    """
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    if not orders or any(isinstance(n, bool) or int(n) != n or n < 1 for n in orders):
        raise ValueError(f"orders must be positive integers, got {orders!r}")
    size = int(sum(orders))
    a_d = np.zeros((size, size))
    b_d = np.zeros((size, len(orders)))
    start = 0
    for output, order in enumerate(int(n) for n in orders):
        for k in range(order):
            for lag in range(order - k):
                a_d[start + k, start + k + lag] = dt**lag / math.factorial(lag)
            b_d[start + k, output] = dt ** (order - k) / math.factorial(order - k)
        start += order
    return a_d, b_d


@dataclass(frozen=True, eq=False)
class FlatStateChanceConstraints:
    r"""The chance constraints of one filter, reduced to per-step cone data.

    Args:
        A_d: ``(n_z, n_z)`` one-step transition of the stacked flat state.
        B_d: ``(n_z, p)`` one-step input matrix of the flat inputs.
        constraints: the :class:`ChanceConstraint` s, each ``a`` of length ``n_z``.

    Attributes (derived):
        input_weights: ``(J, p)`` rows :math:`g_j = B_d^\top a_j`.
        state_weights: ``(J, n_z)`` rows :math:`A_d^\top a_j`.
        offsets: ``(J,)`` :math:`b_j`; quantiles: ``(J,)`` :math:`\Phi^{-1}(1 - \epsilon_j)`;
        slack_weights: ``(J,)`` :math:`\rho_j`.
    """

    A_d: FloatArray
    B_d: FloatArray
    constraints: tuple[ChanceConstraint, ...]
    input_weights: FloatArray = field(init=False, repr=False)
    state_weights: FloatArray = field(init=False, repr=False)
    offsets: FloatArray = field(init=False, repr=False)
    quantiles: FloatArray = field(init=False, repr=False)
    slack_weights: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        a_d = np.array(self.A_d, dtype=np.float64)
        b_d = np.array(self.B_d, dtype=np.float64)
        if a_d.ndim != 2 or a_d.shape[0] != a_d.shape[1] or b_d.ndim != 2:
            raise ValueError(f"A_d must be square and B_d 2-D, got {a_d.shape} and {b_d.shape}")
        if b_d.shape[0] != a_d.shape[0] or not (np.isfinite(a_d).all() and np.isfinite(b_d).all()):
            raise ValueError(f"A_d {a_d.shape} and B_d {b_d.shape} must be finite with equal rows")
        constraints = tuple(self.constraints)
        if not all(isinstance(c, ChanceConstraint) for c in constraints):
            raise ValueError("constraints must be ChanceConstraint instances")
        for index, constraint in enumerate(constraints):
            if len(constraint.a) != a_d.shape[0]:
                raise ValueError(
                    f"chance constraint {index}: a has length {len(constraint.a)}, the flat "
                    f"state {a_d.shape[0]}"
                )
        normals = np.array([c.a for c in constraints]).reshape(len(constraints), a_d.shape[0])
        for name, value in (("A_d", a_d), ("B_d", b_d), ("constraints", constraints)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "input_weights", normals @ b_d)
        object.__setattr__(self, "state_weights", normals @ a_d)
        object.__setattr__(self, "offsets", np.array([c.b for c in constraints]))
        object.__setattr__(
            self, "quantiles", ndtri(1.0 - np.array([c.epsilon for c in constraints]))
        )
        object.__setattr__(self, "slack_weights", np.array([c.slack_weight for c in constraints]))

    @property
    def num_outputs(self) -> int:
        return int(self.B_d.shape[1])

    def __len__(self) -> int:
        return len(self.constraints)

    def state_terms(self, z: ArrayLike) -> FloatArray:
        r""":math:`a_j^\top A_d z - b_j` for the stacked flat state ``z`` (``(n_z,)``), shape ``(J,)``."""
        return self.state_weights @ np.asarray(z, dtype=np.float64) - self.offsets
