r"""A fully actuated two-link arm in a vertical plane, flat in its joint angles (orders 2 + 2).

State :math:`x = [q_1, \dot q_1, q_2, \dot q_2]` (shoulder and elbow angle and rate; :math:`q_1`
from the horizontal, :math:`q_2` relative to the first link), inputs :math:`u = (\tau_1,
\tau_2)` = joint torques, flat outputs :math:`y = (q_1, q_2)`:

.. math::

    M(q)\,\ddot q + C(q, \dot q)\,\dot q + G(q) + D \dot q = u,

with link masses :math:`m_i`, lengths :math:`l_i`, centre-of-mass distances :math:`c_i`,
inertias about the centres of mass :math:`I_i`, viscous joint friction :math:`D =
\operatorname{diag}(d_1, d_2)` and, writing :math:`h = m_2 l_1 c_2`,

.. math::

    M(q) &= \begin{bmatrix} I_1 + I_2 + m_1 c_1^2 + m_2 (l_1^2 + c_2^2) + 2 h \cos q_2 &
        I_2 + m_2 c_2^2 + h \cos q_2 \\ I_2 + m_2 c_2^2 + h \cos q_2 & I_2 + m_2 c_2^2
        \end{bmatrix}, \\
    C(q, \dot q)\,\dot q &= h \sin q_2 \begin{bmatrix} -2 \dot q_1 \dot q_2 - \dot q_2^2 \\
        \dot q_1^2 \end{bmatrix}, \qquad
    G(q) = g \begin{bmatrix} (m_1 c_1 + m_2 l_1) \cos q_1 + m_2 c_2 \cos(q_1 + q_2) \\
        m_2 c_2 \cos(q_1 + q_2) \end{bmatrix}.

The flat state is the state itself, :math:`z = [q_1, \dot q_1, q_2, \dot q_2]`, and the flat
input is :math:`v = \ddot q`:

.. math::

    v = \underbrace{-M(q)^{-1}\big(C(q, \dot q)\dot q + G(q) + D\dot q\big)}_{\alpha(z)}
        + \underbrace{M(q)^{-1}}_{\beta(z)}\, u .

:math:`M(q)` is symmetric positive definite for every :math:`q` (an inertia matrix), so the
decoupling matrix :math:`\beta = M^{-1}` is invertible everywhere; its 2 x 2 inverse is written
out, :math:`M^{-1} = \frac{1}{M_{11} M_{22} - M_{12}^2} \begin{bmatrix} M_{22} & -M_{12} \\
-M_{12} & M_{11} \end{bmatrix}`.

The nominal model underestimates the payload (the second link's mass by 30%) and ignores the
joint friction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from flatgp_torch.systems.base import FlatSystem, check_parameters, flat_map


@dataclass(frozen=True)
class TwoLinkArmParams:
    """Physical parameters of the two-link arm (SI units).

    Attributes:
        mass_1, mass_2: link masses :math:`m_i` [kg].
        length_1: length of the first link :math:`l_1` [m].
        com_1, com_2: joint-to-centre-of-mass distances :math:`c_i` [m].
        inertia_1, inertia_2: inertias about the centres of mass :math:`I_i` [kg m^2].
        friction_1, friction_2: viscous joint friction :math:`d_i` [N m s/rad].
        gravity: :math:`g` [m/s^2].
    """

    mass_1: float
    mass_2: float
    length_1: float
    com_1: float
    com_2: float
    inertia_1: float
    inertia_2: float
    friction_1: float
    friction_2: float
    gravity: float

    def __post_init__(self) -> None:
        check_parameters(
            self,
            positive=("mass_1", "mass_2", "length_1", "inertia_1", "inertia_2"),
            nonnegative=("com_1", "com_2", "friction_1", "friction_2", "gravity"),
        )


class TwoLinkArm(FlatSystem):
    """Fully actuated two-link arm under gravity (Spong, Hutchinson & Vidyasagar, ch. 7)."""

    name: ClassVar[str] = "two_link_arm"
    state_dim: ClassVar[int] = 4
    flat_orders: ClassVar[tuple[int, ...]] = (2, 2)
    num_inputs: ClassVar[int] = 2
    input_units: ClassVar[tuple[str, ...]] = ("N m", "N m")  # joint torques
    Params: ClassVar[type] = TwoLinkArmParams
    TRUE_PARAMS: ClassVar[TwoLinkArmParams] = TwoLinkArmParams(
        mass_1=1.0,
        mass_2=1.0,
        length_1=1.0,
        com_1=0.5,
        com_2=0.5,
        inertia_1=1.0 / 12.0,
        inertia_2=1.0 / 12.0,
        friction_1=0.1,
        friction_2=0.1,
        gravity=9.81,
    )
    NOMINAL_PARAMS: ClassVar[TwoLinkArmParams] = TwoLinkArmParams(
        mass_1=1.0,
        mass_2=0.7,
        length_1=1.0,
        com_1=0.5,
        com_2=0.5,
        inertia_1=1.0 / 12.0,
        inertia_2=0.7 / 12.0,
        friction_1=0.0,
        friction_2=0.0,
        gravity=9.81,
    )

    def vector_field(self, xp: Any, x: Sequence[Any], u: Any) -> list[Any]:
        (alpha_1, alpha_2), ((b11, b12), (b21, b22)) = self._alpha(xp, x), self._inverse_mass(xp, x)
        torque_1, torque_2 = u
        return [
            x[1],
            alpha_1 + b11 * torque_1 + b12 * torque_2,
            x[3],
            alpha_2 + b21 * torque_1 + b22 * torque_2,
        ]

    @flat_map("x")
    def output(self, xp: Any, x: Sequence[Any]) -> list[Any]:
        return [x[0], x[2]]

    @flat_map("x")
    def state_to_flat(self, xp: Any, x: Sequence[Any]) -> list[Any]:
        return list(x)

    @flat_map("z")
    def flat_to_state(self, xp: Any, z: Sequence[Any]) -> list[Any]:
        return list(z)

    @flat_map("z")
    def alpha(self, xp: Any, z: Sequence[Any]) -> list[Any]:
        return self._alpha(xp, z)

    @flat_map("z")
    def beta(self, xp: Any, z: Sequence[Any]) -> list[list[Any]]:
        return self._inverse_mass(xp, z)

    def _inverse_mass(self, xp: Any, z: Sequence[Any]) -> list[list[Any]]:
        r""":math:`M(q)^{-1}` as rows, by the explicit 2 x 2 inverse."""
        p = self.params
        coupling = p.mass_2 * p.length_1 * p.com_2 * xp.cos(z[2])
        m22 = p.inertia_2 + p.mass_2 * p.com_2 * p.com_2
        m11 = (
            p.inertia_1
            + p.mass_1 * p.com_1 * p.com_1
            + p.mass_2 * p.length_1 * p.length_1
            + m22
            + 2.0 * coupling
        )
        m12 = m22 + coupling
        determinant = m11 * m22 - m12 * m12
        return [
            [m22 / determinant, -m12 / determinant],
            [-m12 / determinant, m11 / determinant],
        ]

    def _alpha(self, xp: Any, z: Sequence[Any]) -> list[Any]:
        r""":math:`-M^{-1}(C \dot q + G + D \dot q)`."""
        p = self.params
        q1, dq1, q2, dq2 = z
        h_sin = p.mass_2 * p.length_1 * p.com_2 * xp.sin(q2)
        distal_gravity = p.gravity * p.mass_2 * p.com_2 * xp.cos(q1 + q2)
        proximal_gravity = p.gravity * (p.mass_1 * p.com_1 + p.mass_2 * p.length_1) * xp.cos(q1)
        bias_1 = (
            -h_sin * (2.0 * dq1 * dq2 + dq2 * dq2)
            + proximal_gravity
            + distal_gravity
            + p.friction_1 * dq1
        )
        bias_2 = h_sin * dq1 * dq1 + distal_gravity + p.friction_2 * dq2
        (b11, b12), (b21, b22) = self._inverse_mass(xp, z)
        return [-(b11 * bias_1 + b12 * bias_2), -(b21 * bias_1 + b22 * bias_2)]
