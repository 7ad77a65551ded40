"""Differentially flat plants and their registry.

>>> from flatgp_torch.systems import make_system
>>> plant = make_system("quadrotor_1d")                      # the paper's true plant
>>> nominal = make_system("quadrotor_1d", variant="nominal")  # tau = 0.15, T = 7, gamma = 0
>>> make_system("quadrotor_1d", {"drag": 0.1}).params.drag
0.1
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from flatgp_torch.systems.base import FlatSystem
from flatgp_torch.systems.flexible_joint import FlexibleJoint, FlexibleJointParams
from flatgp_torch.systems.pendulum import Pendulum, PendulumParams
from flatgp_torch.systems.planar_quadrotor import PlanarQuadrotor, PlanarQuadrotorParams
from flatgp_torch.systems.quadrotor_1d import Quadrotor1D, Quadrotor1DParams
from flatgp_torch.systems.two_link_arm import TwoLinkArm, TwoLinkArmParams

SYSTEMS: dict[str, type[FlatSystem]] = {
    cls.name: cls for cls in (Quadrotor1D, Pendulum, FlexibleJoint, PlanarQuadrotor, TwoLinkArm)
}
VARIANTS = ("true", "nominal")

__all__ = [
    "SYSTEMS",
    "VARIANTS",
    "FlatSystem",
    "FlexibleJoint",
    "FlexibleJointParams",
    "Pendulum",
    "PendulumParams",
    "PlanarQuadrotor",
    "PlanarQuadrotorParams",
    "Quadrotor1D",
    "Quadrotor1DParams",
    "TwoLinkArm",
    "TwoLinkArmParams",
    "make_system",
]


def make_system(
    name: str,
    params: Mapping[str, float] | None = None,
    *,
    variant: str = "true",
    input_bounds: tuple[float, float] | None = None,
) -> FlatSystem:
    """Build a registered system from the ``variant``'s parameter set, overridden by ``params``.

    Args:
        name: registry key, one of :data:`SYSTEMS`.
        params: physical parameters replacing those of the variant (any subset of the
            fields of the system's ``Params`` dataclass).
        variant: ``"true"`` (the simulated plant) or ``"nominal"`` (the prior model).
        input_bounds: ``(u_min, u_max)`` of the actuator, or ``None`` (unbounded).

    Raises:
        ValueError: unknown ``name``, ``variant`` or parameter name, or an invalid value.
    """
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; valid systems: {', '.join(SYSTEMS)}")
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    cls = SYSTEMS[name]
    base = cls.TRUE_PARAMS if variant == "true" else cls.NOMINAL_PARAMS
    overrides = dict(params or {})
    valid = [field.name for field in dataclasses.fields(base)]
    unknown = [key for key in overrides if key not in valid]
    if unknown:
        raise ValueError(
            f"unknown parameter {unknown[0]!r} for system {name!r}; valid: {', '.join(valid)}"
        )
    return cls(dataclasses.replace(base, **overrides), input_bounds=input_bounds)
