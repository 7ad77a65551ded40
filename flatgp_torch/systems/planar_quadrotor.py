r"""A planar quadrotor with a first-order pitch loop and its thrust extended by one integrator.

State :math:`x = [p_x, \dot p_x, p_z, \dot p_z, \theta, T]` (horizontal and vertical position
and velocity, pitch, mass-normalised thrust), inputs :math:`u = (u_1, u_2)` = (thrust-rate
command, commanded pitch), flat outputs :math:`y = (p_x, p_z)`:

.. math::

    \ddot p_x = T \sin\theta - \gamma \dot p_x, \qquad
    \ddot p_z = T \cos\theta - g - \gamma \dot p_z, \qquad
    \dot\theta = \frac{u_2 - \theta}{\tau}, \qquad \dot T = k u_1 ,

with :math:`k` the gain of the thrust-rate actuator.

Both outputs have order 3, :math:`z = [p_x, \dot p_x, \ddot p_x, p_z, \dot p_z, \ddot p_z]`.
The acceleration equations give the thrust vector,

.. math::

    a \equiv T \sin\theta = z_3 + \gamma z_2, \qquad b \equiv T \cos\theta = z_6 + g + \gamma z_5,
    \qquad T = \sqrt{a^2 + b^2}, \qquad \theta = \operatorname{atan2}(a, b)
    = 2 \arctan\frac{a}{T + b},

(the half-angle form of atan2, exact for :math:`|\theta| < \pi`). Differentiating the
accelerations once more, with :math:`\dot\theta = (u_2 - \theta)/\tau` and :math:`\dot T = k u_1`,

.. math::

    \dddot p_x &= \dot T \sin\theta + T \cos\theta\, \dot\theta - \gamma \ddot p_x
        = -\frac{b\,\theta}{\tau} - \gamma z_3 + \frac{k a}{T} u_1 + \frac{b}{\tau} u_2, \\
    \dddot p_z &= \dot T \cos\theta - T \sin\theta\, \dot\theta - \gamma \ddot p_z
        = \frac{a\,\theta}{\tau} - \gamma z_6 + \frac{k b}{T} u_1 - \frac{a}{\tau} u_2,

so :math:`v = \alpha(z) + \beta(z) u` with

.. math::

    \alpha(z) = \begin{bmatrix} -b\theta/\tau - \gamma z_3 \\ a\theta/\tau - \gamma z_6
    \end{bmatrix}, \qquad
    \beta(z) = \begin{bmatrix} k\sin\theta & T\cos\theta/\tau \\ k\cos\theta & -T\sin\theta/\tau
    \end{bmatrix} = \begin{bmatrix} k a/T & b/\tau \\ k b/T & -a/\tau \end{bmatrix},
    \qquad \det\beta(z) = -\frac{k T}{\tau}.

The decoupling matrix is invertible exactly while :math:`T > 0`; the flat maps are defined for
:math:`a^2 + b^2 > 0` and :math:`|\theta| < \pi`. :meth:`PlanarQuadrotor.state_to_flat` is exact
for every state; :meth:`~PlanarQuadrotor.flat_to_state` recovers states with :math:`T > 0`.

The parameters follow the 1-D quadrotor: the true plant has :math:`\tau = 0.2` s and drag
0.3; the nominal model underestimates the pitch time constant (0.15 s) and the thrust response
(:math:`k` = 0.7 instead of 1, the analogue of the 1-D model's thrust of 7 instead of 10, now
that the thrust is a state) and ignores the drag.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from flatgp_torch.systems.base import FlatSystem, check_parameters, flat_map


@dataclass(frozen=True)
class PlanarQuadrotorParams:
    r"""Physical parameters of the planar quadrotor.

    Attributes:
        tau: time constant of the pitch loop [s].
        thrust_gain: gain :math:`k` of the thrust-rate actuator, :math:`\dot T = k u_1`.
        drag: linear drag coefficient :math:`\gamma` [1/s], on both axes.
        gravity: gravitational acceleration :math:`g` [m/s^2].
    """

    tau: float
    thrust_gain: float
    drag: float
    gravity: float

    def __post_init__(self) -> None:
        check_parameters(self, positive=("tau", "thrust_gain"), nonnegative=("drag", "gravity"))


class PlanarQuadrotor(FlatSystem):
    """The 2-D quadrotor with a thrust dynamic extension (flat outputs: the position)."""

    name: ClassVar[str] = "planar_quadrotor"
    state_dim: ClassVar[int] = 6
    flat_orders: ClassVar[tuple[int, ...]] = (3, 3)
    num_inputs: ClassVar[int] = 2
    input_units: ClassVar[tuple[str, ...]] = ("m/s^3", "rad")  # thrust rate, pitch command
    Params: ClassVar[type] = PlanarQuadrotorParams
    TRUE_PARAMS: ClassVar[PlanarQuadrotorParams] = PlanarQuadrotorParams(
        tau=0.2, thrust_gain=1.0, drag=0.3, gravity=9.81
    )
    NOMINAL_PARAMS: ClassVar[PlanarQuadrotorParams] = PlanarQuadrotorParams(
        tau=0.15, thrust_gain=0.7, drag=0.0, gravity=9.81
    )

    def vector_field(self, xp: Any, x: Sequence[Any], u: Any) -> list[Any]:
        _, vx, _, vz, pitch, thrust = x
        thrust_rate, pitch_command = u
        ax, az = self._accelerations(xp, vx, vz, pitch, thrust)
        p = self.params
        return [vx, ax, vz, az, (pitch_command - pitch) / p.tau, p.thrust_gain * thrust_rate]

    @flat_map("x")
    def output(self, xp: Any, x: Sequence[Any]) -> list[Any]:
        return [x[0], x[2]]

    @flat_map("x")
    def state_to_flat(self, xp: Any, x: Sequence[Any]) -> list[Any]:
        px, vx, pz, vz, pitch, thrust = x
        ax, az = self._accelerations(xp, vx, vz, pitch, thrust)
        return [px, vx, ax, pz, vz, az]

    @flat_map("z")
    def flat_to_state(self, xp: Any, z: Sequence[Any]) -> list[Any]:
        _, _, thrust, pitch = self._thrust_vector(xp, z)
        return [z[0], z[1], z[3], z[4], pitch, thrust]

    @flat_map("z")
    def alpha(self, xp: Any, z: Sequence[Any]) -> list[Any]:
        a, b, _, pitch = self._thrust_vector(xp, z)
        p = self.params
        return [-b * pitch / p.tau - p.drag * z[2], a * pitch / p.tau - p.drag * z[5]]

    @flat_map("z")
    def beta(self, xp: Any, z: Sequence[Any]) -> list[list[Any]]:
        a, b, thrust, _ = self._thrust_vector(xp, z)
        p = self.params
        gain = p.thrust_gain / thrust
        return [[gain * a, b / p.tau], [gain * b, -a / p.tau]]

    def _accelerations(self, xp: Any, vx: Any, vz: Any, pitch: Any, thrust: Any) -> tuple[Any, Any]:
        r""":math:`(T\sin\theta - \gamma \dot p_x,\ T\cos\theta - g - \gamma \dot p_z)`."""
        p = self.params
        return (
            thrust * xp.sin(pitch) - p.drag * vx,
            thrust * xp.cos(pitch) - p.gravity - p.drag * vz,
        )

    def _thrust_vector(self, xp: Any, z: Sequence[Any]) -> tuple[Any, Any, Any, Any]:
        r""":math:`(a, b, T, \theta)` = :math:`(T\sin\theta, T\cos\theta, T, \theta)` from ``z``."""
        p = self.params
        a = z[2] + p.drag * z[1]
        b = z[5] + p.gravity + p.drag * z[4]
        thrust = xp.sqrt(a * a + b * b)
        return a, b, thrust, 2.0 * xp.arctan(a / (thrust + b))
