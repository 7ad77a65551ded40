r"""A single-link flexible-joint arm (Spong's model), flat in the link angle with :math:`n = 4`.

State :math:`x = [q_1, \dot q_1, q_2, \dot q_2]` (link angle and rate, motor angle and
rate), input :math:`u` = motor torque, output :math:`y = q_1`:

.. math::

    I \ddot q_1 + b_1 \dot q_1 + M g L \sin q_1 + k (q_1 - q_2) &= 0, \\
    J \ddot q_2 + b_2 \dot q_2 - k (q_1 - q_2) &= u .

With :math:`z = [q_1, \dot q_1, \ddot q_1, q_1^{(3)}]` the link equation and its derivative
give the motor angle and rate,

.. math::

    q_2 = z_1 + \frac{I z_3 + b_1 z_2 + M g L \sin z_1}{k}, \qquad
    \dot q_2 = z_2 + \frac{I z_4 + b_1 z_3 + M g L \cos z_1\, z_2}{k},

and differentiating the link equation twice, with :math:`J \ddot q_2 = u - b_2 \dot q_2 +
k (q_1 - q_2)`,

.. math::

    v = q_1^{(4)} = \underbrace{\frac{1}{I}\Big(M g L (\sin z_1\, z_2^2 - \cos z_1\, z_3)
        - b_1 z_4 - k z_3 - \frac{k}{J}\big(b_2 \dot q_2 + I z_3 + b_1 z_2
        + M g L \sin z_1\big)\Big)}_{\alpha(z)}
        + \underbrace{\frac{k}{I J}}_{\beta}\, u .

Parameters are in normalised units (:math:`I = J = 1`, as in the textbook versions of
Spong's example), chosen so that the plant's own time scales -- gravity
:math:`\sqrt{M g L / I} \approx 2.2` rad/s, joint mode :math:`\sqrt{k/I + k/J} \approx 4.5`
rad/s -- are commensurate with the references (:math:`\omega \le 1` rad/s) and the 100 Hz
zero-order hold. With a stiff physical arm (:math:`I = 0.05, J = 0.02, k = 5`) the same
equations give :math:`\beta = 5000` and :math:`v \sim 10` as the difference of
:math:`\alpha` and :math:`\beta u` of order :math:`10^3`-:math:`10^4`: the hold alone then costs
:math:`10^{-1}` rad of tracking, a 30% model error is a :math:`10^3` error in :math:`v`, and
the GP residual dwarfs its targets.

The nominal model underestimates the joint stiffness and the link mass by 30% and omits
both dampings.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from flatgp_torch.systems.base import FlatSystem, check_parameters, flat_map


@dataclass(frozen=True)
class FlexibleJointParams:
    """Physical parameters of the flexible-joint arm.

    Attributes:
        link_inertia: link inertia about the joint :math:`I` [kg m^2].
        motor_inertia: rotor inertia :math:`J` [kg m^2].
        stiffness: joint spring constant :math:`k` [N m/rad].
        link_mass: link mass :math:`M` [kg].
        com_distance: joint-to-centre-of-mass distance :math:`L` [m].
        gravity: gravitational acceleration :math:`g` [m/s^2].
        link_damping: viscous friction on the link :math:`b_1` [N m s/rad].
        motor_damping: viscous friction on the rotor :math:`b_2` [N m s/rad].
    """

    link_inertia: float
    motor_inertia: float
    stiffness: float
    link_mass: float
    com_distance: float
    gravity: float
    link_damping: float
    motor_damping: float

    def __post_init__(self) -> None:
        check_parameters(
            self,
            positive=("link_inertia", "motor_inertia", "stiffness"),
            nonnegative=("link_mass", "com_distance", "gravity", "link_damping", "motor_damping"),
        )


class FlexibleJoint(FlatSystem):
    """Single-link robot arm with an elastic joint (Spong, 1987)."""

    name: ClassVar[str] = "flexible_joint"
    state_dim: ClassVar[int] = 4
    flat_order: ClassVar[int] = 4
    input_units: ClassVar[tuple[str, ...]] = ("",)  # motor torque, normalised units
    Params: ClassVar[type] = FlexibleJointParams
    TRUE_PARAMS: ClassVar[FlexibleJointParams] = FlexibleJointParams(
        link_inertia=1.0,
        motor_inertia=1.0,
        stiffness=10.0,
        link_mass=1.0,
        com_distance=0.5,
        gravity=9.81,
        link_damping=0.1,
        motor_damping=0.2,
    )
    NOMINAL_PARAMS: ClassVar[FlexibleJointParams] = FlexibleJointParams(
        link_inertia=1.0,
        motor_inertia=1.0,
        stiffness=7.0,
        link_mass=0.7,
        com_distance=0.5,
        gravity=9.81,
        link_damping=0.0,
        motor_damping=0.0,
    )

    @property
    def _mgl(self) -> float:
        p = self.params
        return p.link_mass * p.gravity * p.com_distance

    def vector_field(self, xp: Any, x: Sequence[Any], u: Any) -> list[Any]:
        q1, dq1, q2, dq2 = x
        p = self.params
        ddq2 = (u - p.motor_damping * dq2 + p.stiffness * (q1 - q2)) / p.motor_inertia
        return [dq1, self._link_acceleration(xp, q1, dq1, q2), dq2, ddq2]

    @flat_map("x")
    def output(self, xp: Any, x: Sequence[Any]) -> Any:
        return x[0]

    @flat_map("x")
    def state_to_flat(self, xp: Any, x: Sequence[Any]) -> list[Any]:
        q1, dq1, q2, dq2 = x
        p = self.params
        ddq1 = self._link_acceleration(xp, q1, dq1, q2)
        dddq1 = -(p.link_damping * ddq1 + self._mgl * xp.cos(q1) * dq1 + p.stiffness * (dq1 - dq2))
        return [q1, dq1, ddq1, dddq1 / p.link_inertia]

    @flat_map("z")
    def flat_to_state(self, xp: Any, z: Sequence[Any]) -> list[Any]:
        return [z[0], z[1], self._motor_angle(xp, z), self._motor_rate(xp, z)]

    @flat_map("z")
    def alpha(self, xp: Any, z: Sequence[Any]) -> Any:
        p = self.params
        z1, z2, z3, z4 = z
        gravity = self._mgl * (xp.sin(z1) * (z2 * z2) - xp.cos(z1) * z3)
        motor = (
            p.motor_damping * self._motor_rate(xp, z)
            + p.link_inertia * z3
            + p.link_damping * z2
            + self._mgl * xp.sin(z1)
        )
        return (
            gravity - p.link_damping * z4 - p.stiffness * z3 - p.stiffness / p.motor_inertia * motor
        ) / p.link_inertia

    @flat_map("z")
    def beta(self, xp: Any, z: Sequence[Any]) -> float:
        p = self.params
        return p.stiffness / (p.link_inertia * p.motor_inertia)

    def _link_acceleration(self, xp: Any, q1: Any, dq1: Any, q2: Any) -> Any:
        r""":math:`\ddot q_1 = -(b_1 \dot q_1 + M g L \sin q_1 + k (q_1 - q_2)) / I`."""
        p = self.params
        torque = p.link_damping * dq1 + self._mgl * xp.sin(q1) + p.stiffness * (q1 - q2)
        return -torque / p.link_inertia

    def _motor_angle(self, xp: Any, z: Sequence[Any]) -> Any:
        p = self.params
        link_torque = p.link_inertia * z[2] + p.link_damping * z[1]
        return z[0] + (link_torque + self._mgl * xp.sin(z[0])) / p.stiffness

    def _motor_rate(self, xp: Any, z: Sequence[Any]) -> Any:
        p = self.params
        link_torque_rate = p.link_inertia * z[3] + p.link_damping * z[2]
        gravity_rate = self._mgl * xp.cos(z[0]) * z[1]
        return z[1] + (link_torque_rate + gravity_rate) / p.stiffness
