r"""The plant-side sections of the config schema: the simulated plant and its nominal model, the
sensor, the EKF, the LQR outer loop (and CLF) and a reference trajectory. Re-exported by
:mod:`flatgp_torch.config_schema`, which holds the other sections.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from flatgp_torch.schema import (
    ALL_POSITIVE,
    NON_EMPTY,
    POSITIVE,
    SchemaError,
    check,
    describe,
    to_data,
)

__all__ = [
    "PLANE_REFERENCES",
    "EkfConfig",
    "InputBounds",
    "LqrConfig",
    "ReferenceConfig",
    "SensorConfig",
    "StateConstraintConfig",
    "SystemConfig",
    "input_bound_setting",
    "is_per_channel",
    "max_omega",
    "reference_arguments",
]


@dataclass(frozen=True)
class SystemConfig:
    """The plant: ``systems.make_system(name, params, variant=...)`` for both parameter sets.

    ``true_params`` parameterise the simulated plant, ``nominal_params`` the prior model used
    by the nominal LQR, the GP's prior mean and the robust baseline; an empty mapping means the
    system's own defaults for that variant.
    """

    name: str = "quadrotor_1d"
    true_params: Mapping[str, float] = field(default_factory=dict)
    nominal_params: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class SensorConfig:
    """Measurement model ``sensors.make_sensor(kind, ...)`` on the flat state ``s = [z, v]``.

    ``noise_std`` is one standard deviation per measured channel; ``indices`` (kind
    ``flat_state`` only) selects the measured entries of ``s`` (``null``: the whole flat state
    ``z``, entries ``0 .. n-1``); ``dropout`` is the probability that a sample is lost (NaN).
    The defaults are the paper's quadrotor sensor: position, velocity and acceleration with
    standard deviations 0.005, 0.01, 0.05.
    """

    kind: str = "flat_state"
    noise_std: tuple[float, ...] = field(default=(0.005, 0.01, 0.05), metadata=ALL_POSITIVE)
    indices: tuple[int, ...] | None = None
    dropout: float = field(default=0.0, metadata=check("in [0, 1)", lambda v: 0 <= v < 1))


@dataclass(frozen=True)
class EkfConfig:
    r"""Flat-state EKF: white noise of intensity ``process_noise`` drives :math:`\dot v`.

    ``smooth`` uses the RTS-smoothed training targets; ``nominal_input`` feeds the nominal
    model's flat input to the prediction, so the filter tracks only the model error.
    """

    process_noise: float = field(default=100.0, metadata=POSITIVE)
    smooth: bool = True
    nominal_input: bool = False


@dataclass(frozen=True)
class LqrConfig:
    r"""Weights of the integrator-chain LQR :math:`\dot e = A e + B v`; ``Q`` is its diagonal.

    The same design gives the CLF :math:`V(e) = e^\top P e` (CARE solution) of every controller.
    """

    Q: tuple[float, ...] = field(default=(20.0, 15.0, 5.0), metadata=ALL_POSITIVE)
    R: float = field(default=0.1, metadata=POSITIVE)


#: The plane references of :mod:`flatgp_torch.references` (one scalar reference per flat output),
#: which :func:`reference_arguments` maps from the config's ``amplitude``/``omega`` form.
PLANE_REFERENCES = ("circle", "figure_eight", "per_axis_t_sin")


@dataclass(frozen=True)
class ReferenceConfig:
    r"""A reference trajectory, ``references.make_reference(reference_arguments(...))``.

    For a single flat output ``kind``, ``amplitude`` and ``omega`` are the reference's own
    arguments. The plane references (:data:`PLANE_REFERENCES`) read them as: ``circle`` of
    radius ``amplitude``; ``figure_eight`` with axis amplitudes ``amplitudes``
    (:math:`A_x, A_z`; ``null``: ``amplitude`` on both); ``per_axis_t_sin``
    :math:`y_i = A_i\, t \sin(\omega r_i t)` with :math:`A_i` = ``amplitudes`` (one per flat
    output, required) and :math:`r_i` = ``omega_ratios`` (``null``: 1 on every axis).
    """

    kind: str = "t_sin"
    amplitude: float = 1.0
    omega: float = field(default=1.0, metadata=POSITIVE)
    amplitudes: tuple[float, ...] | None = None
    omega_ratios: tuple[float, ...] | None = field(default=None, metadata=ALL_POSITIVE)

    def __post_init__(self) -> None:
        reference_arguments(to_data(self))

    @property
    def max_omega(self) -> float:
        r"""The highest angular frequency of the reference (the figure eight's :math:`z` axis
        runs at :math:`2\omega`), for the Nyquist check."""
        return max_omega(to_data(self))


def _plane_fields(spec: Mapping[str, Any]) -> tuple[Any, Any]:
    return spec.get("amplitudes"), spec.get("omega_ratios")


def reference_arguments(spec: Mapping[str, Any]) -> dict[str, Any]:
    """The ``make_reference`` arguments of a reference spec ``{kind, amplitude, omega,
    amplitudes, omega_ratios}`` (the last two optional, see :class:`ReferenceConfig`).

    Raises:
        ConfigError: ``amplitudes``/``omega_ratios`` given for a kind that does not read them,
            or of inconsistent lengths.
    """
    kind, amplitude, omega = spec["kind"], spec["amplitude"], spec["omega"]
    amplitudes, ratios = _plane_fields(spec)
    if kind not in PLANE_REFERENCES or kind == "circle":
        for key, value in (("amplitudes", amplitudes), ("omega_ratios", ratios)):
            if value is not None:
                raise SchemaError(key, f"is not read by reference kind {kind!r}: leave it out")
        if kind == "circle":
            return {"kind": kind, "radius": amplitude, "omega": omega}
        return {"kind": kind, "amplitude": amplitude, "omega": omega}
    if kind == "figure_eight":
        if ratios is not None:
            raise SchemaError("omega_ratios", "is not read by reference kind 'figure_eight'")
        pair = (amplitude, amplitude) if amplitudes is None else tuple(amplitudes)
        if len(pair) != 2:
            raise SchemaError("amplitudes", f"figure_eight needs 2 (A_x, A_z), got {list(pair)}")
        return {"kind": kind, "amplitude_x": pair[0], "amplitude_z": pair[1], "omega": omega}
    if amplitudes is None:
        raise SchemaError("amplitudes", "per_axis_t_sin needs one amplitude per flat output")
    scale = (1.0,) * len(amplitudes) if ratios is None else tuple(ratios)
    if len(scale) != len(amplitudes):
        raise SchemaError(
            "omega_ratios",
            f"needs {len(amplitudes)} entries (one per amplitude), got {list(scale)}",
        )
    return {
        "kind": kind,
        "amplitudes": list(amplitudes),
        "omegas": [omega * ratio for ratio in scale],
    }


def max_omega(spec: Mapping[str, Any]) -> float:
    r"""The highest angular frequency [rad/s] of a reference spec (see :class:`ReferenceConfig`)."""
    _, ratios = _plane_fields(spec)
    factor = 2.0 if spec["kind"] == "figure_eight" else max(ratios or (1.0,))
    return float(spec["omega"]) * factor


@dataclass(frozen=True)
class StateConstraintConfig:
    r"""A half-space chance constraint on the next flat state, :math:`a^\top z^+ \le b` with
    probability :math:`1 - \epsilon` (:class:`~flatgp_torch.control.chance_constraints.ChanceConstraint`).

    ``a`` has one entry per flat-state coordinate (length :math:`n`); ``slack_weight``
    (``null``: the CLF slack weight :math:`\rho` of the filter defaults) weighs its slack.
    """

    a: tuple[float, ...] = field(metadata=NON_EMPTY)
    b: float
    epsilon: float = field(metadata=check("in (0, 0.5]", lambda v: 0.0 < v <= 0.5))
    slack_weight: float | None = field(default=None, metadata=POSITIVE)

    def __post_init__(self) -> None:
        if not any(self.a):
            raise SchemaError("a", "must not be all zeros")

    def mapping(self) -> dict[str, Any]:
        """The mapping :meth:`ChanceConstraint.from_mapping` reads (no ``slack_weight`` key
        when it is ``null``)."""
        data = {"a": list(self.a), "b": self.b, "epsilon": self.epsilon}
        return data if self.slack_weight is None else {**data, "slack_weight": self.slack_weight}


#: One input-bound setting: ``None`` (unbounded), ``(u_min, u_max)`` of a single input, or one
#: ``(u_min, u_max)`` pair (or ``None``: that channel unbounded) per input of a multi-input plant.
InputBounds = tuple[float, float] | tuple[tuple[float, float] | None, ...] | None


def _pair(key: str, value: Any) -> tuple[float, float]:
    """A ``[u_min, u_max]`` pair of finite numbers with ``u_min < u_max``."""
    if not isinstance(value, (list, tuple)):
        raise SchemaError(key, f"expected a list, got {describe(value)}")
    if len(value) != 2:
        raise SchemaError(key, f"expected a list of 2 values, got {list(value)}")
    for index, item in enumerate(value):
        if not (_is_number(item) and math.isfinite(item)):
            raise SchemaError(f"{key}.{index}", f"expected a finite number, got {describe(item)}")
    low, high = float(value[0]), float(value[1])
    if not low < high:
        raise SchemaError(key, f"needs u_min < u_max, got {[low, high]}")
    return low, high


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def input_bound_setting(key: str, value: Any) -> InputBounds:
    """One entry of ``evaluation.input_bounds``, normalised (see :data:`InputBounds`): ``null``,
    ``[u_min, u_max]``, or a list of per-channel ``[u_min, u_max]`` / ``null`` entries."""
    if value is None:
        return None
    if isinstance(value, (list, tuple)) and value and all(_is_number(v) for v in value):
        return _pair(key, value)
    if not isinstance(value, (list, tuple)) or not value:
        raise SchemaError(
            key, f"expected null, [u_min, u_max] or a list of per-input pairs, got {value!r}"
        )
    channels = tuple(
        None if item is None else _pair(f"{key}.{index}", item) for index, item in enumerate(value)
    )
    if all(channel is None for channel in channels):
        raise SchemaError(key, "every channel is null: write null for no input bounds")
    return channels


def is_per_channel(bounds: InputBounds) -> bool:
    """Whether an input-bound setting lists one entry per input (a multi-input plant)."""
    return bounds is not None and not _is_number(bounds[0])
