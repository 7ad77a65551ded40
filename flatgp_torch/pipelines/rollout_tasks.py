r"""Rollout batches as picklable tasks for :func:`flatgp_torch.execution.run_tasks`.

A task is one batch of :class:`RolloutSpec` sharing sweep point, training seed and state
feedback, so :func:`simulation.simulate_batch` integrates it at once. The task carries only
plain data (the config as JSON, and per training seed and panel the :class:`PanelFiles` of
:meth:`~flatgp_torch.pipelines.run_posteriors.PosteriorSet.for_panel`): each worker builds the
components, the models and the controllers itself (solver objects need not pickle) and caches
them per config and file, so a worker pays for them once. A task returns one :class:`RolloutOutcome` per spec.

Beyond the tracking metrics of :func:`rollout_row`, each rollout measures the posterior's
calibration along its own trajectory: :func:`flatgp_torch.report.calibration.calibration` of
:math:`\mu, \sigma` at the true flat states and applied inputs against the plant's true flat
input. A controller with a flat-input error bound :math:`c_t` (the two robust LQRs:
diagnostics ``bound``, ``v_rob``, ``bound_attained``) also gets its :class:`BoundCheck`: the
empirical coverage on the true plant,

.. math:: \frac1T \sum_t \mathbb 1\big[|\psi(z_t, u_t) - (v_{des,t} + v_{rob,t})| \le c_t\big],

to compare with the probability :math:`\sqrt{1-\delta}` it was computed for, and the share of
steps at which :math:`c_t` sat at its cap :math:`c_0` (a capped bound covers trivially often).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flatgp_torch import report
from flatgp_torch.config import ExperimentConfig, from_dict, to_dict
from flatgp_torch.config_plant import InputBounds
from flatgp_torch.control.clf import ClfDesign
from flatgp_torch.control.controllers import Controller
from flatgp_torch.control.robust_settings import RobustSettings
from flatgp_torch.gp.inverse_posterior import InversePosterior
from flatgp_torch.gp.posterior import AffinePosterior
from flatgp_torch.pipelines.components import Components, build_components, reference_from_config
from flatgp_torch.pipelines.row_metrics import decision_fields, error_fields, multi_output_fields
from flatgp_torch.pipelines.run_posteriors import (
    PanelModels,
    load_inverse_posterior,
    load_run_posterior,
)
from flatgp_torch.pipelines.shared_queries import SharedQueries
from flatgp_torch.report.calibration import Calibration, calibration
from flatgp_torch.schema import to_data
from flatgp_torch.simulation import Rollout, simulate_batch

__all__ = [
    "BATCH_SIZE",
    "SLACK_CONTROLLERS",
    "BoundCheck",
    "ControllerBank",
    "PanelFiles",
    "RolloutOutcome",
    "RolloutSpec",
    "TaskContext",
    "batches",
    "bound_check",
    "initial_states",
    "multi_output_row",
    "plane_trace",
    "rollout_row",
    "run_batch",
    "trace",
]

#: Rollouts integrated together: large enough that the plant's RK4 costs little per rollout,
#: small enough for responsive progress and bounded memory.
BATCH_SIZE = 48
#: Controller names whose decision has a CLF slack :math:`d` (``slack_active_rate``).
SLACK_CONTROLLERS = ("socp",)


@dataclass(frozen=True)
class RolloutSpec:
    """One cell of the evaluation grid (``sweep``: the swept keys and values of its point;
    ``amplitudes``/``omega_ratios``: those of a plane reference, see
    :class:`~flatgp_torch.config_plant.ReferenceConfig`; ``timed``: whether the rollout times
    its controller's decisions, see :func:`run_batch`)."""

    controller_index: int
    bounds: InputBounds
    kind: str
    amplitude: float
    omega: float
    state_feedback: str
    seed: int
    training_seed: int | None = None
    point: int = 0
    sweep: tuple[tuple[str, Any], ...] = ()
    amplitudes: tuple[float, ...] | None = None
    omega_ratios: tuple[float, ...] | None = None
    timed: bool = True

    def reference_spec(self) -> dict[str, Any]:
        """The reference as :func:`~flatgp_torch.pipelines.components.reference_from_config`
        reads it."""
        spec = {"kind": self.kind, "amplitude": self.amplitude, "omega": self.omega}
        plane = {"amplitudes": self.amplitudes, "omega_ratios": self.omega_ratios}
        return {**spec, **{key: value for key, value in plane.items() if value is not None}}


@dataclass(frozen=True)
class PanelFiles:
    """The files of a :class:`~flatgp_torch.pipelines.run_posteriors.PanelModels`, as plain data."""

    targets: str
    forward: str
    inverse: str | None

    @classmethod
    def of(cls, models: PanelModels) -> PanelFiles:
        inverse = None if models.inverse_path is None else str(models.inverse_path)
        return cls(models.targets, str(models.path), inverse)

    def load(self) -> PanelModels:
        """The models, read once per worker (cached per file)."""
        inverse = None if self.inverse is None else _inverse(self.inverse)
        inverse_path = None if self.inverse is None else Path(self.inverse)
        return PanelModels(
            self.targets, Path(self.forward), _posterior(self.forward), inverse_path, inverse
        )


@dataclass(frozen=True)
class TaskContext:
    """What every task needs, as plain data: per (sweep point, training seed) the config as
    JSON, and per (training seed, state feedback) the panel's model files."""

    configs: Mapping[tuple[int, int | None], str]
    panels: Mapping[tuple[int | None, str], PanelFiles]


@dataclass(frozen=True)
class BoundCheck:
    r"""A robust controller's flat-input bound over one rollout on the true plant.

    Attributes:
        coverage: share of steps with :math:`|\psi(z_t, u_t) - (v_{des,t} + v_{rob,t})| \le
            c_t` (module docstring).
        at_cap: share of steps whose bound did not reach its probability and was used at the
            cap :math:`c_0` (``bound_attained`` false).
        probability: the probability :math:`\sqrt{1 - \delta}` the bound was computed for.
    """

    coverage: float
    at_cap: float
    probability: float


@dataclass(frozen=True)
class RolloutOutcome:
    """The row, the trace and the trajectory calibration of one rollout, and the bound check
    of a robust controller."""

    row: dict[str, Any]
    trace: report.Trace
    calibration: Calibration
    bound: BoundCheck | None = None


class ControllerBank:
    """One controller per rollout, stepped in lockstep by :func:`simulation.simulate_batch`.

    Each rollout keeps its own controller (its kind, input bounds, held input and solver
    state), so a batched rollout equals a separate :func:`simulation.simulate` call; the plant
    of the whole batch is integrated at once. The simulator adds no saturation of its own:
    every controller clips its input to its bounds (``Controller.compute``). The per-step
    diagnostics (including ``solve_time_s``, timed inside each controller's ``compute``) are
    those of the rollout's own controller. Before the controllers decide, each of ``shared``
    (:class:`~flatgp_torch.pipelines.shared_queries.SharedQueries`) queries its posterior once
    for the states of the rollouts that read it. Each controller carries its own CLF (:attr:`clfs`);
    the simulator checks condition (7) with :attr:`clf`, which exists only while they agree.
    """

    def __init__(self, controllers: list[Controller], shared: Sequence[SharedQueries] = ()) -> None:
        self.controllers = controllers
        self.clfs = [controller.clf for controller in controllers]
        self.shared = tuple(shared)

    @property
    def clf(self) -> ClfDesign:
        """The CLF of every controller of the bank (a ValueError if they differ)."""
        first = self.clfs[0]
        if any(clf is not first for clf in self.clfs):
            raise ValueError("the controllers of one batch carry different CLFs")
        return first

    def reset(self) -> None:
        for controller in self.controllers:
            controller.reset()
        for shared in self.shared:
            shared.reset()

    def compute_batch(
        self, t: float, z_hat: np.ndarray, references: list[Any]
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        for shared in self.shared:
            shared.prepare(z_hat)
        outputs = [
            controller.compute(t, z, reference)
            for controller, z, reference in zip(self.controllers, z_hat, references, strict=True)
        ]
        keys = dict.fromkeys(key for _, diagnostics in outputs for key in diagnostics)
        stacked = {
            key: _column([diagnostics.get(key) for _, diagnostics in outputs]) for key in keys
        }
        return np.array([u for u, _ in outputs], dtype=np.float64), stacked


def _column(values: list[Any]) -> np.ndarray:
    """One diagnostic of the batch's rollouts: a numeric array when every value is a number
    (or a per-channel array of one shape), which the simulator stacks for the whole batch at
    once; an object array otherwise (strings, booleans, a missing value), stacked per rollout."""
    try:
        array = np.array(values)
    except ValueError:  # values of different shapes
        return np.array(values, dtype=object)
    return array if array.dtype.kind in "iuf" else np.array(values, dtype=object)


def batches(specs: Sequence[RolloutSpec]) -> Iterator[list[RolloutSpec]]:
    r"""Batches of at most :data:`BATCH_SIZE` specs sharing sweep point, training seed and
    state feedback (one CLF, EKF or not), groups in the order of ``specs``.

    A group of :math:`G` specs is dealt out round-robin over :math:`B = \lceil G /
    \text{BATCH\_SIZE} \rceil` batches (spec :math:`j` of the group into batch
    :math:`j \bmod B`), so that every batch holds the same mix of controllers: a grid lists
    the specs controller by controller, and a controller whose decision goes through cvxpy costs
    tens of times what the LQR costs, so contiguous batches would differ as much in cost and the
    last one would keep one worker busy long after the others. A rollout's row does not depend
    on its batch (:class:`ControllerBank`), only the order of the rows does.
    """
    groups: dict[tuple[int, int | None, str], list[RolloutSpec]] = {}
    for spec in specs:
        groups.setdefault((spec.point, spec.training_seed, spec.state_feedback), []).append(spec)
    for group in groups.values():
        count = -(-len(group) // BATCH_SIZE)
        for first in range(count):
            yield group[first::count]


def _grid_fields(
    label: str,
    spec: RolloutSpec,
    rollout: Rollout,
    has_slack: bool,
    u_min: float | None,
    u_max: float | None,
) -> dict[str, Any]:
    """The row fields every rollout has: its grid cell and the controller's decision statistics."""
    return {
        "controller": label,
        "constrained": spec.bounds is not None,
        "u_min": u_min,
        "u_max": u_max,
        "omega": spec.omega,
        "amplitude": spec.amplitude,
        "seed": spec.seed,
        "state_feedback": spec.state_feedback,
        **decision_fields(rollout, has_slack, timed=spec.timed),
        "training_seed": spec.training_seed,
        "sweep": dict(spec.sweep) if spec.sweep else None,
    }


def rollout_row(
    label: str, spec: RolloutSpec, rollout: Rollout, has_slack: bool = False
) -> dict[str, Any]:
    r"""The result row of one rollout (metrics: :mod:`flatgp_torch.pipelines.evaluate`).

    Input smoothness: with :math:`\Delta u_k = u_{k+1} - u_k`,
    ``total_variation_u`` :math:`= \sum_k |\Delta u_k|` and ``rms_delta_u``
    :math:`= (\mathrm{mean}_k\, \Delta u_k^2)^{1/2}`; ``slack_active_rate`` (``has_slack``
    only) is the share of steps with a positive CLF slack :math:`d`.
    """
    error = rollout.z_true[:, 0] - rollout.z_ref[:, 0]
    delta_u = np.diff(rollout.u)
    u_min, u_max = spec.bounds if spec.bounds is not None else (None, None)
    return {
        **_grid_fields(label, spec, rollout, has_slack, u_min, u_max),
        **error_fields(np.abs(error)),
        "total_variation_u": float(np.sum(np.abs(delta_u))),
        "rms_delta_u": float(np.sqrt(np.mean(delta_u**2))) if delta_u.size else 0.0,
    }


def multi_output_row(
    label: str,
    spec: RolloutSpec,
    rollout: Rollout,
    components: Components,
    has_slack: bool = False,
) -> dict[str, Any]:
    """The result row of a rollout of a plant with several flat outputs or inputs
    (:func:`~flatgp_torch.pipelines.row_metrics.multi_output_fields`)."""
    constraints = [(entry.a, entry.b) for entry in components.config.state_constraints]
    return {
        **_grid_fields(label, spec, rollout, has_slack, None, None),
        "reference": spec.kind,
        "input_bounds": None if spec.bounds is None else [to_data(b) for b in spec.bounds],
        **multi_output_fields(rollout, components.plant.output_indices, spec.bounds, constraints),
    }


def plane_trace(label: str, spec: RolloutSpec, rollout: Rollout, components: Components) -> Any:
    """The plotted time series of a multi-output rollout (copies)."""
    index = list(components.plant.output_indices)
    return report.PlaneTrace(
        controller=label,
        reference=spec.kind,
        omega=spec.omega,
        amplitude=spec.amplitude,
        seed=spec.seed,
        state_feedback=spec.state_feedback,
        t=rollout.t.copy(),
        y=rollout.z_true[:, index].copy(),
        y_ref=rollout.z_ref[:, index].copy(),
        u=np.asarray(rollout.u, dtype=np.float64).reshape(rollout.t.size, -1).copy(),
        input_bounds=spec.bounds,
        training_seed=spec.training_seed,
        sweep=dict(spec.sweep) if spec.sweep else None,
    )


def trace(label: str, spec: RolloutSpec, rollout: Rollout) -> report.Trace:
    """The plotted time series of one rollout (copies: a view would keep the batch alive)."""
    u_min, u_max = spec.bounds if spec.bounds is not None else (None, None)
    return report.Trace(
        controller=label,
        constrained=spec.bounds is not None,
        omega=spec.omega,
        amplitude=spec.amplitude,
        seed=spec.seed,
        state_feedback=spec.state_feedback,
        t=rollout.t.copy(),
        y=rollout.z_true[:, 0].copy(),
        y_ref=rollout.z_ref[:, 0].copy(),
        u=rollout.u.copy(),
        u_min=u_min,
        u_max=u_max,
        training_seed=spec.training_seed,
        sweep=dict(spec.sweep) if spec.sweep else None,
    )


#: Second word of the random-generator seed of the initial states, so that they do not reuse
#: the sensor-noise stream of the same noise seed.
INITIAL_STATE_STREAM = 1


def initial_states(
    components: Components, references: Sequence[Any], seeds: Sequence[int]
) -> np.ndarray | None:
    r"""Plant states :math:`x_0 = \Phi^{-1}(z_{ref}(0) + \sigma \odot \xi)`, one per rollout,
    with :math:`\xi \sim N(0, I)` drawn from ``default_rng((seed, INITIAL_STATE_STREAM))`` and
    :math:`\sigma` = ``evaluation.initial_state_std`` (``None`` when it is off: the simulator
    then starts on the reference)."""
    std = components.config.evaluation.initial_state_std
    if std is None:
        return None
    n = components.flat_order
    states = []
    for reference, seed in zip(references, seeds, strict=True):
        z_ref, _ = reference.flat(0.0, components.flat_orders)
        offset = np.random.default_rng((seed, INITIAL_STATE_STREAM)).normal(size=n)
        z0 = np.asarray(z_ref, dtype=np.float64) + np.asarray(std) * offset
        states.append(components.plant.flat_to_state(z0))
    return np.array(states, dtype=np.float64)


def config_json(config: ExperimentConfig) -> str:
    """The config as canonical JSON, the form a task carries it in."""
    return json.dumps(to_dict(config), sort_keys=True)


@functools.lru_cache(maxsize=64)
def _components(config_text: str) -> Components:
    return build_components(from_dict(json.loads(config_text)))


@functools.lru_cache(maxsize=64)
def _posterior(path: str) -> AffinePosterior:
    return load_run_posterior(path)


@functools.lru_cache(maxsize=64)
def _inverse(path: str) -> InversePosterior:
    return load_inverse_posterior(path)[0]


def run_batch(context: TaskContext, specs: Sequence[RolloutSpec]) -> list[RolloutOutcome]:
    """Simulate one batch (see :func:`batches`) and measure every rollout.

    The controller of a ``timed`` spec queries its posterior itself, so its per-step time is
    its whole decision. The controllers of the other specs that read the forward posterior
    share one batched query per step
    (:class:`~flatgp_torch.pipelines.shared_queries.SharedQueries`), and their rows record no
    decision time.
    """
    first = specs[0]
    components = _components(context.configs[first.point, first.training_seed])
    models = context.panels[first.training_seed, first.state_feedback].load()
    posterior = models.posterior
    config = components.config
    evaluation = config.evaluation
    with_ekf = first.state_feedback == "ekf"
    shared = SharedQueries(posterior)
    controllers = []
    for index, spec in enumerate(specs):
        model = models.model_for(config.controllers[spec.controller_index].name)
        if not spec.timed and model is posterior:
            model = shared.row(index)
        controllers.append(components.controller(spec.controller_index, model, spec.bounds))
    bank = ControllerBank(controllers, [shared] if shared.has_members else [])
    references = [reference_from_config(s.reference_spec(), "evaluation.scenarios") for s in specs]
    rollouts = simulate_batch(
        components.plant,
        bank,
        references,
        duration=evaluation.duration,
        control_dt=evaluation.control_dt,
        sim_dt=evaluation.sim_dt,
        sensor=components.sensor() if with_ekf else None,
        estimators=[components.ekf(evaluation.control_dt) for _ in specs] if with_ekf else None,
        seeds=[s.seed for s in specs],
        x0=initial_states(components, references, [s.seed for s in specs]),
        input_bounds=None,  # each controller clips to its own bounds in Controller.compute
        process_model=components.nominal if with_ekf and config.ekf.nominal_input else None,
    )
    outcomes = []
    for spec, rollout, controller in zip(specs, rollouts, bank.controllers, strict=True):
        entry = config.controllers[spec.controller_index]
        mean, var = posterior.predict(rollout.z_true, rollout.u)
        has_slack = entry.name in SLACK_CONTROLLERS
        if components.multivariable:
            row = multi_output_row(entry.label, spec, rollout, components, has_slack)
            plotted = plane_trace(entry.label, spec, rollout, components)
        else:
            row = rollout_row(entry.label, spec, rollout, has_slack)
            plotted = trace(entry.label, spec, rollout)
        outcomes.append(
            RolloutOutcome(
                row,
                plotted,
                calibration(mean, np.sqrt(var), rollout.v_true),
                bound_check(rollout, controller),
            )
        )
    return outcomes


def bound_check(rollout: Rollout, controller: Controller) -> BoundCheck | None:
    """The :class:`BoundCheck` of a rollout of a robust controller (one with
    :class:`~flatgp_torch.control.robust_settings.RobustSettings` and the diagnostics ``bound``,
    ``v_rob``, ``bound_attained``), over the steps with a finite bound; ``None`` otherwise."""
    settings = getattr(controller, "settings", None)
    diagnostics = rollout.diagnostics
    if not isinstance(settings, RobustSettings) or "bound" not in diagnostics:
        return None
    bound = np.asarray(diagnostics["bound"], dtype=np.float64)
    valid = np.isfinite(bound)
    if not np.any(valid):
        return None
    target = np.asarray(diagnostics["v_des"], dtype=np.float64) + np.asarray(
        diagnostics["v_rob"], dtype=np.float64
    )
    attained = np.asarray(diagnostics["bound_attained"], dtype=np.float64)
    return BoundCheck(
        coverage=float(np.mean(np.abs(rollout.v_true - target)[valid] <= bound[valid])),
        at_cap=float(np.mean(attained[valid] == 0.0)),
        probability=settings.probability,
    )
