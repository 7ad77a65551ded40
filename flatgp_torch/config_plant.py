r"""The plant-side sections of the config schema: the simulated plant and its nominal model, the
sensor, the EKF, the LQR outer loop (and CLF) and a reference trajectory. Re-exported by
:mod:`flatgp_torch.config_schema`, which holds the other sections.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from flatgp_torch.schema import ALL_POSITIVE, POSITIVE, check

__all__ = ["EkfConfig", "LqrConfig", "ReferenceConfig", "SensorConfig", "SystemConfig"]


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


@dataclass(frozen=True)
class ReferenceConfig:
    """A reference trajectory, ``references.make_reference({"kind", "amplitude", "omega"})``."""

    kind: str = "t_sin"
    amplitude: float = 1.0
    omega: float = field(default=1.0, metadata=POSITIVE)
