r"""A torque-driven damped pendulum, flat in its angle with order :math:`n = 2`.

State :math:`x = [\theta, \dot\theta]` (:math:`\theta = 0` hanging down), input :math:`u` =
torque, output :math:`y = \theta`:

.. math::

    m l^2 \ddot\theta = u - b \dot\theta - m g l \sin\theta .

The flat state is the state itself, :math:`z = x`, and

.. math::

    v = \ddot\theta = \underbrace{-\frac{b z_2 + m g l \sin z_1}{m l^2}}_{\alpha(z)}
        + \underbrace{\frac{1}{m l^2}}_{\beta}\, u .

The nominal model underestimates the mass by 30% and omits the damping.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from flatgp_torch.systems.base import FlatSystem, check_parameters, flat_map


@dataclass(frozen=True)
class PendulumParams:
    """Physical parameters of the pendulum (point mass on a massless rod).

    Attributes:
        mass: bob mass :math:`m` [kg].
        length: rod length :math:`l` [m].
        damping: viscous joint friction :math:`b` [N m s/rad].
        gravity: gravitational acceleration :math:`g` [m/s^2].
    """

    mass: float
    length: float
    damping: float
    gravity: float

    def __post_init__(self) -> None:
        check_parameters(self, positive=("mass", "length"), nonnegative=("damping", "gravity"))


class Pendulum(FlatSystem):
    """Torque-driven damped pendulum."""

    name: ClassVar[str] = "pendulum"
    state_dim: ClassVar[int] = 2
    flat_order: ClassVar[int] = 2
    input_units: ClassVar[tuple[str, ...]] = ("N m",)  # joint torque
    Params: ClassVar[type] = PendulumParams
    TRUE_PARAMS: ClassVar[PendulumParams] = PendulumParams(
        mass=1.0, length=0.5, damping=0.1, gravity=9.81
    )
    NOMINAL_PARAMS: ClassVar[PendulumParams] = PendulumParams(
        mass=0.7, length=0.5, damping=0.0, gravity=9.81
    )

    def vector_field(self, xp: Any, x: Sequence[Any], u: Any) -> list[Any]:
        angle, rate = x
        p = self.params
        torque = u - p.damping * rate - self._gravity_torque(xp, angle)
        return [rate, torque / self._inertia]

    @flat_map("x")
    def output(self, xp: Any, x: Sequence[Any]) -> Any:
        return x[0]

    @flat_map("x")
    def state_to_flat(self, xp: Any, x: Sequence[Any]) -> list[Any]:
        return list(x)

    @flat_map("z")
    def flat_to_state(self, xp: Any, z: Sequence[Any]) -> list[Any]:
        return list(z)

    @flat_map("z")
    def alpha(self, xp: Any, z: Sequence[Any]) -> Any:
        return -(self.params.damping * z[1] + self._gravity_torque(xp, z[0])) / self._inertia

    @flat_map("z")
    def beta(self, xp: Any, z: Sequence[Any]) -> float:
        return 1.0 / self._inertia

    @property
    def _inertia(self) -> float:
        """:math:`m l^2`."""
        return self.params.mass * self.params.length**2

    def _gravity_torque(self, xp: Any, angle: Any) -> Any:
        r""":math:`m g l \sin\theta`."""
        p = self.params
        return p.mass * p.gravity * p.length * xp.sin(angle)
