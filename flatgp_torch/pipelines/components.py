"""Runtime objects built from an :class:`~flatgp_torch.config.ExperimentConfig`.

Shared by the train and evaluate pipelines, numpy only. Every builder turns the library's
``ValueError``/``TypeError`` about a bad value into a :class:`~flatgp_torch.config.ConfigError`
naming the config key it came from, so the CLIs report e.g.
``system.true_params: unknown parameter 'mass' for system 'quadrotor_1d'; valid: tau, ...``.

One route from config to components: each typed section is handed to its library builder in
one place (:func:`reference_from_config`, :meth:`Components.sensor`, :meth:`Components.ekf`,
:meth:`Components.controller`), and the one CLF of the experiment, :attr:`Components.clf`
(from ``lqr.Q`` and ``lqr.R``), is what every controller receives. The SOCP entries' filter
parameters are checked against :class:`~flatgp_torch.control.settings.FilterSettings` by
:func:`build_components`, before any run starts.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from flatgp_torch.config import ConfigError, ControllerConfig, ExperimentConfig, ReferenceConfig
from flatgp_torch.config_plant import InputBounds, is_per_channel, reference_arguments
from flatgp_torch.control.chance_constraints import ChanceConstraint
from flatgp_torch.control.clf import ClfDesign, lqr_clf
from flatgp_torch.control.controllers import CONTROLLERS, Controller, Posterior, make_controller
from flatgp_torch.control.settings import FilterSettings
from flatgp_torch.estimation import FlatStateEKF
from flatgp_torch.references import Reference, make_reference
from flatgp_torch.schema import to_data, unknown_message
from flatgp_torch.sensors import Sensor, make_sensor
from flatgp_torch.systems import SYSTEMS, FlatSystem, make_system

__all__ = ["Components", "build_components", "reference_from_config"]

T = TypeVar("T")


def _keyed(key: str, build: Callable[[], T]) -> T:
    """Call ``build``; re-raise its ValueError/TypeError as a ConfigError at ``key``."""
    try:
        return build()
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:
        raise ConfigError(key, str(error).splitlines()[0]) from None


def reference_from_config(spec: ReferenceConfig | Mapping[str, Any], key: str) -> Reference:
    """``references.make_reference`` of a reference section (or spec mapping ``{kind, amplitude,
    omega}`` plus the optional plane-reference keys) found at ``key``."""
    data = dict(to_data(spec))
    return _keyed(key, lambda: make_reference(reference_arguments(data)))


#: The SOCP parameters that are filter settings (the input bounds come from the evaluation).
_FILTER_PARAMETERS = tuple(
    f.name for f in dataclasses.fields(FilterSettings) if f.name != "input_bounds"
)


def _check_filter_parameters(index: int, entry: ControllerConfig) -> None:
    """An ``socp`` entry's ``params`` must be valid :class:`FilterSettings` fields."""
    key = f"controllers.{index}.params"
    for name in entry.params:
        if name not in _FILTER_PARAMETERS:
            raise ConfigError(
                f"{key}.{name}", unknown_message(name, _FILTER_PARAMETERS, "parameter")
            )
    _keyed(key, lambda: FilterSettings(**entry.params))


@dataclass(frozen=True)
class Components:
    """The plant, its nominal model and the CLF design shared by every controller."""

    config: ExperimentConfig
    plant: FlatSystem
    nominal: FlatSystem
    clf: ClfDesign

    @property
    def flat_order(self) -> int:
        """``n``, the length of the flat state."""
        return self.plant.flat_order

    @property
    def flat_orders(self) -> int | tuple[int, ...]:
        r"""What the CLF, the EKF and the references take: ``n`` for one flat output, else the
        orders :math:`(n_1, \dots, n_p)`."""
        return self.plant.flat_orders if self.multivariable else self.plant.flat_order

    @property
    def multivariable(self) -> bool:
        """Whether the plant has several inputs or several flat outputs."""
        return self.plant.num_inputs > 1 or self.plant.num_outputs > 1

    def state_constraints(self) -> list[dict[str, Any]]:
        """The ``state_constraints`` section as the mappings the SOCP controller reads."""
        return [entry.mapping() for entry in self.config.state_constraints]

    def sensor(self) -> Sensor:
        """A fresh sensor of the config's ``sensor`` section for the plant.

        A ``flat_state`` sensor without ``indices`` measures the whole flat state ``z``.
        """
        section = self.config.sensor
        spec: dict[str, Any] = {
            "kind": section.kind,
            "noise_std": list(section.noise_std),
            "dropout": section.dropout,
        }
        if section.indices is not None:
            spec["indices"] = list(section.indices)
        return _keyed("sensor", lambda: make_sensor(spec, self.plant))

    def controller(self, index: int, posterior: Posterior, input_bounds: InputBounds) -> Controller:
        """Controller ``controllers[index]`` of the config, for one input-bound setting; the
        ``socp`` entries also get the ``state_constraints`` (when there are any), one
        ``evaluation.control_dt`` ahead."""
        entry = self.config.controllers[index]
        extra: dict[str, Any] = {}
        if entry.name == "socp" and self.config.state_constraints:
            extra["state_constraints"] = self.state_constraints()
            extra["control_dt"] = self.config.evaluation.control_dt
        return _keyed(
            f"controllers.{index}.params",
            lambda: make_controller(
                entry.name,
                clf=self.clf,
                nominal=self.nominal,
                posterior=posterior,
                input_bounds=input_bounds,
                **entry.params,
                **extra,
            ),
        )

    def ekf(self, dt: float) -> FlatStateEKF:
        """A fresh flat-state EKF sampling every ``dt`` seconds."""
        return _keyed(
            "ekf",
            lambda: FlatStateEKF(
                self.flat_orders, dt, self.sensor(), process_noise=self.config.ekf.process_noise
            ),
        )


def build_components(config: ExperimentConfig) -> Components:
    """Build and cross-check the plant, nominal model, CLF and sensor of ``config``.

    Controller names are checked here; their parameters need the posterior and are checked
    by :meth:`Components.controller` when the evaluation is prepared.

    Raises:
        ConfigError: unknown system, parameter or controller, ``lqr.Q`` not of length ``n``,
            a sensor that does not fit the system, an invalid reference, ...
    """
    section = config.system
    if section.name not in SYSTEMS:
        raise ConfigError(
            "system.name", f"unknown system {section.name!r}; valid: {', '.join(SYSTEMS)}"
        )
    plant = _keyed(
        "system.true_params",
        lambda: make_system(section.name, section.true_params, variant="true"),
    )
    nominal = _keyed(
        "system.nominal_params",
        lambda: make_system(section.name, section.nominal_params, variant="nominal"),
    )
    n = plant.flat_order
    if len(config.lqr.Q) != n:
        raise ConfigError(
            "lqr.Q",
            f"needs {n} weights (the flat order of {section.name!r}), got {list(config.lqr.Q)}",
        )
    multivariable = plant.num_inputs > 1 or plant.num_outputs > 1
    orders = plant.flat_orders if multivariable else n
    clf = _keyed("lqr", lambda: lqr_clf(orders, config.lqr.Q, config.lqr.R))
    for index, entry in enumerate(config.controllers):
        if entry.name not in CONTROLLERS:
            close = difflib.get_close_matches(entry.name, CONTROLLERS, n=1)
            hint = f"did you mean {close[0]!r}?" if close else f"valid: {', '.join(CONTROLLERS)}"
            raise ConfigError(
                f"controllers.{index}.name", f"unknown controller {entry.name!r} ({hint})"
            )
        if multivariable and not CONTROLLERS[entry.name].multi_input:
            raise ConfigError(
                f"controllers.{index}.name",
                f"{entry.name} bounds one scalar flat input and is not defined for"
                f" {section.name!r} (m = {plant.num_inputs} inputs, p = {plant.num_outputs}"
                " flat outputs)",
            )
        if entry.name == "socp":
            _check_filter_parameters(index, entry)
    components = Components(config=config, plant=plant, nominal=nominal, clf=clf)
    if "ekf" in config.training.targets or "ekf" in config.evaluation.state_feedback:
        components.ekf(config.training.control_dt)  # validates the sensor and EKF sections
    _check_references(config, plant)
    _check_input_bounds(config, plant)
    _check_state_constraints(config, n)
    return components


def _check_references(config: ExperimentConfig, plant: FlatSystem) -> None:
    """Every reference builds and has one axis per flat output of the plant."""
    found = [(config.training.reference, "training.reference")]
    for index, scenario in enumerate(config.evaluation.scenarios):
        found += [
            (reference, f"evaluation.scenarios.{index}") for reference in scenario.references()
        ]
    for spec, key in found:
        axes = reference_from_config(spec, key).num_outputs
        if axes != plant.num_outputs:
            raise ConfigError(
                f"{key}.kind",
                f"reference {spec.kind!r} has {axes} axes but {config.system.name!r} has"
                f" {plant.num_outputs} flat outputs",
            )


def _check_input_bounds(config: ExperimentConfig, plant: FlatSystem) -> None:
    """``[u_min, u_max]`` settings for one input, one entry per input for several."""
    m = plant.num_inputs
    for index, bounds in enumerate(config.evaluation.input_bounds):
        if bounds is None:
            continue
        key = f"evaluation.input_bounds.{index}"
        if m == 1 and is_per_channel(bounds):
            raise ConfigError(key, f"{config.system.name!r} has one input: write [u_min, u_max]")
        if m > 1 and (not is_per_channel(bounds) or len(bounds) != m):
            raise ConfigError(
                key,
                f"needs {m} entries, one [u_min, u_max] or null per input of"
                f" {config.system.name!r}, got {to_data(bounds)}",
            )


def _check_state_constraints(config: ExperimentConfig, n: int) -> None:
    """Each ``state_constraints`` entry is a valid chance constraint on the ``n`` flat states."""
    for index, entry in enumerate(config.state_constraints):
        key = f"state_constraints.{index}"
        if len(entry.a) != n:
            raise ConfigError(
                f"{key}.a",
                f"needs {n} entries (the flat state of {config.system.name!r}), got {len(entry.a)}",
            )
        _keyed(key, lambda entry=entry: ChanceConstraint.from_mapping(entry.mapping()))
