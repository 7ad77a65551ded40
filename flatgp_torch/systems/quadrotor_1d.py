r"""The paper's 1-D quadrotor: horizontal position driven by a first-order pitch loop.

State :math:`x = [p, \dot p, \theta]`, input :math:`u` = commanded pitch, output :math:`y = p`:

.. math::

    \ddot p = T \sin\theta - \gamma \dot p, \qquad \dot\theta = \frac{u - \theta}{\tau}.

It is flat of order :math:`n = 3` with :math:`z = [p, \dot p, \ddot p]` and
:math:`\sin\theta = (z_3 + \gamma z_2) / T`; differentiating :math:`\ddot p` once more,

.. math::

    v = \dddot p = \underbrace{-\frac{T}{\tau}\cos\theta\,\theta - \gamma z_3}_{\alpha(z)}
        + \underbrace{\frac{T}{\tau}\cos\theta}_{\beta(z)}\, u,
    \qquad \theta = \arcsin\frac{z_3 + \gamma z_2}{T},\ \cos\theta = \sqrt{1 - \sin^2\theta}.

Domain: the flat maps are defined for :math:`|z_3 + \gamma z_2| < T` (pitch within
:math:`\pm\pi/2`, where :math:`\beta > 0`). Outside :math:`|\theta| \le` ``PITCH_LIMIT``
(1.5 rad) the pitch recovered from :math:`z` is clipped to :math:`\pm` ``PITCH_LIMIT``, so
that :math:`\alpha`, :math:`\beta` and the inverse stay finite with :math:`\beta > 0` for
any :math:`z` — this matters for a nominal model (smaller :math:`T`) evaluated on states of
the true plant. :meth:`Quadrotor1D.state_to_flat` is exact for every state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from flatgp_torch.systems.base import FlatSystem, check_parameters, flat_map


@dataclass(frozen=True)
class Quadrotor1DParams:
    """Physical parameters of the 1-D quadrotor.

    Attributes:
        tau: time constant of the pitch loop [s].
        thrust: mass-normalised thrust :math:`T` [m/s^2].
        drag: linear drag coefficient :math:`\\gamma` [1/s].
    """

    tau: float
    thrust: float
    drag: float

    def __post_init__(self) -> None:
        check_parameters(self, positive=("tau", "thrust"), nonnegative=("drag",))


class Quadrotor1D(FlatSystem):
    """The 1-D quadrotor of Greeff, Hall & Schoellig (CDC 2021), Section V."""

    name: ClassVar[str] = "quadrotor_1d"
    state_dim: ClassVar[int] = 3
    flat_order: ClassVar[int] = 3
    input_units: ClassVar[tuple[str, ...]] = ("rad",)  # pitch command
    Params: ClassVar[type] = Quadrotor1DParams
    TRUE_PARAMS: ClassVar[Quadrotor1DParams] = Quadrotor1DParams(tau=0.2, thrust=10.0, drag=0.3)
    NOMINAL_PARAMS: ClassVar[Quadrotor1DParams] = Quadrotor1DParams(tau=0.15, thrust=7.0, drag=0.0)
    PITCH_LIMIT: ClassVar[float] = 1.5

    def vector_field(self, xp: Any, x: Sequence[Any], u: Any) -> list[Any]:
        _, velocity, pitch = x
        return [velocity, self._acceleration(xp, velocity, pitch), (u - pitch) / self.params.tau]

    @flat_map("x")
    def output(self, xp: Any, x: Sequence[Any]) -> Any:
        return x[0]

    @flat_map("x")
    def state_to_flat(self, xp: Any, x: Sequence[Any]) -> list[Any]:
        position, velocity, pitch = x
        return [position, velocity, self._acceleration(xp, velocity, pitch)]

    @flat_map("z")
    def flat_to_state(self, xp: Any, z: Sequence[Any]) -> list[Any]:
        return [z[0], z[1], xp.arcsin(self._sin_pitch(xp, z))]

    @flat_map("z")
    def alpha(self, xp: Any, z: Sequence[Any]) -> Any:
        sin_pitch = self._sin_pitch(xp, z)
        return -self._gain(xp, sin_pitch) * xp.arcsin(sin_pitch) - self.params.drag * z[2]

    @flat_map("z")
    def beta(self, xp: Any, z: Sequence[Any]) -> Any:
        return self._gain(xp, self._sin_pitch(xp, z))

    def _acceleration(self, xp: Any, velocity: Any, pitch: Any) -> Any:
        r""":math:`\ddot p = T \sin\theta - \gamma \dot p`."""
        p = self.params
        return p.thrust * xp.sin(pitch) - p.drag * velocity

    def _sin_pitch(self, xp: Any, z: Sequence[Any]) -> Any:
        r""":math:`\sin\theta = (z_3 + \gamma z_2)/T`, clipped to :math:`\pm\sin(\text{PITCH\_LIMIT})`."""
        limit = math.sin(self.PITCH_LIMIT)
        p = self.params
        return xp.clip((z[2] + p.drag * z[1]) / p.thrust, -limit, limit)

    def _gain(self, xp: Any, sin_pitch: Any) -> Any:
        r""":math:`\beta = \frac{T}{\tau} \cos\theta = \frac{T}{\tau}\sqrt{1 - \sin^2\theta}`."""
        p = self.params
        return p.thrust / p.tau * xp.sqrt(1.0 - sin_pitch * sin_pitch)
