r"""Evaluation pipeline: every controller on every scenario on the TRUE plant -> results, report.

The grid is controller x input-bound setting x scenario (reference, :math:`\omega`) x state
feedback x seed. With ``state_feedback = "ekf"`` the controller sees the EKF's estimate of the
flat state from noisy sensors (one rollout per noise seed); with ``"true"`` it sees the true flat
state (the paper's setting), which involves no randomness, so it runs once (first seed).
Each panel reads the posterior trained for its setting (``true``: exact targets, ``ekf``: EKF
targets, when the training run has both; the robust LQR of [5] its inverse GP), as
:mod:`flatgp_torch.pipelines.run_posteriors` decides; the report names them.
Each rollout gives one result row (keys: :data:`flatgp_torch.report.ROW_KEYS`):

.. math::

    \text{mean\_abs\_error} = \frac1T \sum_t |y_t - y^{ref}_t|, \quad
    \text{rms\_error} = \Big(\frac1T \sum_t (y_t - y^{ref}_t)^2\Big)^{1/2}, \quad
    \text{max\_abs\_error} = \max_t |y_t - y^{ref}_t|,

the per-step decision time statistics (median, mean, std, 99th percentile of the controller's
``solve_time_s``), the number of fallbacks, the fraction of steps at which the CLF decrease
condition (7) held on the true plant, and the fraction of steps with the input on a bound.
All rows and traces are written at the end (``results.json``, ``results.csv``, ``report.md``,
``figures/``), each file atomically. BLAS is pinned to one thread while the loop runs.
Before anything runs, the memory the grid will hold (:mod:`flatgp_torch.pipelines.memory`) is
compared with the machine's available memory; a grid that cannot fit is refused.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from flatgp_torch import report
from flatgp_torch.config import ExperimentConfig
from flatgp_torch.control.clf import ClfDesign
from flatgp_torch.control.controllers import Controller
from flatgp_torch.gp.posterior import AffinePosterior, load_posterior
from flatgp_torch.pipelines.components import Components, build_components, reference_from_config
from flatgp_torch.pipelines.memory import (
    available_memory_bytes,
    diagnostics_bytes,
    estimate_memory,
)
from flatgp_torch.pipelines.provenance import experiment_metadata
from flatgp_torch.pipelines.run_posteriors import PanelModels, PosteriorSet
from flatgp_torch.pipelines.run_warnings import evaluation_warnings
from flatgp_torch.rundir import POSTERIOR_FILE, SUMMARY_FILE, RunDirectory, latest_run
from flatgp_torch.simulation import Rollout, simulate_batch

__all__ = [
    "ControllerBank",
    "EvaluationSetup",
    "RolloutSpec",
    "prepare_evaluation",
    "rollout_row",
    "rollout_specs",
    "run_evaluation",
]


@dataclass(frozen=True)
class EvaluationSetup:
    """Checked inputs of an evaluation: components, the posterior and where it came from.

    ``notes`` are lines for the user (e.g. newer training runs skipped as dead or failed);
    ``input_files`` the files the evaluation reads (kept safe from ``--overwrite``).
    """

    components: Components
    posterior: AffinePosterior
    posterior_path: Path
    training_summary: dict[str, Any]
    notes: tuple[str, ...] = ()
    posteriors: PosteriorSet | None = None

    @property
    def input_files(self) -> tuple[Path, ...]:
        models = self.posteriors.by_targets.values() if self.posteriors else ()
        siblings = [p for m in models for p in (m.path, m.inverse_path) if p is not None]
        return tuple(
            dict.fromkeys(
                [self.posterior_path, self.posterior_path.parent / SUMMARY_FILE, *siblings]
            )
        )

    def models(self, state_feedback: str) -> PanelModels:
        """The posterior(s) of a state-feedback panel (:mod:`~flatgp_torch.pipelines.run_posteriors`)."""
        if self.posteriors is None:
            return PanelModels("unknown", self.posterior_path, self.posterior)
        return self.posteriors.for_panel(state_feedback)


@dataclass(frozen=True)
class RolloutSpec:
    """One cell of the evaluation grid."""

    controller_index: int
    bounds: tuple[float, float] | None
    kind: str
    amplitude: float
    omega: float
    state_feedback: str
    seed: int


def prepare_evaluation(
    config: ExperimentConfig, posterior_path: str | Path | None = None
) -> EvaluationSetup:
    """Build the components, load the posterior and check that it belongs to this system.

    ``posterior_path`` defaults to the posterior of the latest complete training run of the
    config (``<runs_root>/<name>/*-train/posterior.safetensors``, or a run recorded in the
    config's run index).

    Raises:
        ValueError: invalid config, no training run, unreadable or tampered posterior file,
            a posterior trained on another system or flat-state dimension, or a grid whose
            estimated memory exceeds the available memory.
    """
    components = build_components(config)
    notes: list[str] = []
    if posterior_path is None:
        run = latest_run(
            config.output.runs_root,
            config.output.name,
            kind="train",
            requires=POSTERIOR_FILE,
            skipped=notes,
        )
        posterior_path = run / POSTERIOR_FILE
    path = Path(posterior_path)
    if path.is_dir():
        raise ValueError(
            f"--posterior {str(path)!r} is a directory; pass the file in it,"
            f" e.g. {str(path / POSTERIOR_FILE)!r}"
        )
    if not path.is_file():
        raise ValueError(f"posterior file {str(path)!r} does not exist")
    try:
        posterior = load_posterior(path)
    except (ValueError, OSError) as error:
        raise ValueError(f"cannot load posterior {str(path)!r}: {error}") from None
    system = experiment_metadata(posterior).get("system", {})
    name = config.system.name
    if system.get("name") != name:
        raise ValueError(
            f"posterior {str(path)!r} was trained on system {system.get('name')!r},"
            f" but the config's system.name is {name!r}"
        )
    if posterior.state_dim != components.flat_order:
        raise ValueError(
            f"posterior {str(path)!r} has flat-state dimension {posterior.state_dim},"
            f" but system {name!r} has flat order {components.flat_order}"
        )
    try:
        summary = json.loads((path.parent / SUMMARY_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        summary = {}
    posteriors = PosteriorSet.of_run(path, posterior, summary)
    diagnostics = [  # validates names and parameters; one step measures the diagnostics
        _first_step_diagnostics(
            components, index, posteriors.for_panel(feedback).model_for(entry.name)
        )
        for index, entry in enumerate(config.controllers)
        for feedback in config.evaluation.state_feedback
    ]
    _check_memory(config, components, max(diagnostics_bytes(d) for d in diagnostics))
    return EvaluationSetup(components, posterior, path, summary, tuple(notes), posteriors)


def _first_step_diagnostics(components: Components, index: int, posterior: Any) -> dict[str, Any]:
    """The diagnostics of controller ``index`` at ``t = 0`` on the reference's own state."""
    scenario = components.config.evaluation.scenarios[0]
    spec = {"kind": scenario.kind, "amplitude": scenario.amplitude, "omega": scenario.omegas[0]}
    reference = reference_from_config(spec, "evaluation.scenarios.0")
    z_ref, _ = reference.flat(0.0, components.flat_order)
    _, diagnostics = components.controller(index, posterior, None).compute(0.0, z_ref, reference)
    return dict(diagnostics)


def _check_memory(config: ExperimentConfig, components: Components, step_bytes: int) -> None:
    """Refuse a grid whose estimated memory exceeds the available memory."""
    evaluation = config.evaluation
    sensor_dim = components.sensor().dim if "ekf" in evaluation.state_feedback else 0
    estimate = estimate_memory(
        rollouts=sum(1 for _ in rollout_specs(config)),
        steps=round(evaluation.duration / evaluation.control_dt),
        batch=BATCH_SIZE,
        state_dim=components.plant.state_dim,
        flat_order=components.flat_order,
        sensor_dim=sensor_dim,
        step_diagnostics_bytes=step_bytes,
    )
    available = available_memory_bytes()
    if available is not None and estimate.total_bytes > available:
        raise ValueError(
            f"evaluation would need {estimate.describe()}, more than the"
            f" {available / 2**30:.3g} GiB available; shorten evaluation.duration or the grid"
        )


def rollout_specs(config: ExperimentConfig) -> Iterator[RolloutSpec]:
    """Every cell of the evaluation grid, in a fixed order."""
    evaluation = config.evaluation
    for index, entry in enumerate(config.controllers):
        seeds = [s for s in evaluation.seeds if entry.seeds is None or s in entry.seeds]
        for bounds in evaluation.input_bounds:
            for scenario in evaluation.scenarios:
                for omega in scenario.omegas:
                    for feedback in evaluation.state_feedback:
                        for seed in seeds[:1] if feedback == "true" else seeds:
                            yield RolloutSpec(
                                index,
                                bounds,
                                scenario.kind,
                                scenario.amplitude,
                                omega,
                                feedback,
                                seed,
                            )


def rollout_row(label: str, spec: RolloutSpec, rollout: Rollout) -> dict[str, Any]:
    """The result row of one rollout (see the module docstring for the metrics)."""
    error = rollout.z_true[:, 0] - rollout.z_ref[:, 0]
    times = np.asarray(rollout.diagnostics["solve_time_s"], dtype=np.float64)
    u_min, u_max = spec.bounds if spec.bounds is not None else (None, None)
    return {
        "controller": label,
        "constrained": spec.bounds is not None,
        "u_min": u_min,
        "u_max": u_max,
        "omega": spec.omega,
        "amplitude": spec.amplitude,
        "seed": spec.seed,
        "state_feedback": spec.state_feedback,
        "mean_abs_error": float(np.mean(np.abs(error))),
        "rms_error": float(np.sqrt(np.mean(error**2))),
        "max_abs_error": float(np.max(np.abs(error))),
        "step_time_median_s": float(np.median(times)),
        "step_time_mean_s": float(np.mean(times)),
        "step_time_std_s": float(np.std(times)),
        "step_time_p99_s": float(np.percentile(times, 99)),
        "fallbacks": int(np.sum(rollout.diagnostics["fallback"].astype(bool))),
        "clf_condition_rate": float(np.mean(rollout.clf_condition)),
        "saturation_rate": float(np.mean(rollout.diagnostics["saturated"].astype(bool))),
    }


def _trace(label: str, spec: RolloutSpec, rollout: Rollout) -> report.Trace:
    u_min, u_max = spec.bounds if spec.bounds is not None else (None, None)
    return report.Trace(
        controller=label,
        constrained=spec.bounds is not None,
        omega=spec.omega,
        amplitude=spec.amplitude,
        seed=spec.seed,
        state_feedback=spec.state_feedback,
        # Copies: a view would keep the whole batch's arrays alive until the report is written.
        t=rollout.t.copy(),
        y=rollout.z_true[:, 0].copy(),
        y_ref=rollout.z_ref[:, 0].copy(),
        u=rollout.u.copy(),
        u_min=u_min,
        u_max=u_max,
    )


class ControllerBank:
    """One controller per rollout, stepped in lockstep by :func:`simulation.simulate_batch`.

    Each rollout keeps its own controller (its kind, input bounds, held input and solver
    state), so a batched rollout equals a separate :func:`simulation.simulate` call; the plant
    of the whole batch is integrated at once. The simulator adds no saturation of its own:
    every controller clips its input to its bounds (``Controller.compute``). The per-step
    diagnostics (including ``solve_time_s``, timed inside each controller's ``compute``) are
    those of the rollout's own controller. Each controller carries its own CLF (:attr:`clfs`);
    the simulator checks condition (7) with :attr:`clf`, which exists only while they agree.
    """

    def __init__(self, controllers: list[Controller]) -> None:
        self.controllers = controllers
        self.clfs = [controller.clf for controller in controllers]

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

    def compute_batch(
        self, t: float, z_hat: np.ndarray, references: list[Any]
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        outputs = [
            controller.compute(t, z, reference)
            for controller, z, reference in zip(self.controllers, z_hat, references, strict=True)
        ]
        keys = dict.fromkeys(key for _, diagnostics in outputs for key in diagnostics)
        stacked = {
            key: np.array([diagnostics.get(key) for _, diagnostics in outputs], dtype=object)
            for key in keys
        }
        return np.array([u for u, _ in outputs], dtype=np.float64), stacked


#: Rollouts integrated together: large enough that the plant's RK4 costs little per rollout,
#: small enough for a responsive progress bar and bounded memory.
BATCH_SIZE = 48


def _batches(specs: list[RolloutSpec]) -> Iterator[list[RolloutSpec]]:
    """Chunks of at most :data:`BATCH_SIZE` specs sharing the state feedback (EKF or not)."""
    for feedback in dict.fromkeys(spec.state_feedback for spec in specs):
        group = [spec for spec in specs if spec.state_feedback == feedback]
        for start in range(0, len(group), BATCH_SIZE):
            yield group[start : start + BATCH_SIZE]


def _simulate_batch(setup: EvaluationSetup, specs: list[RolloutSpec]) -> list[Rollout]:
    components = setup.components
    evaluation = components.config.evaluation
    with_ekf = specs[0].state_feedback == "ekf"
    models = setup.models(specs[0].state_feedback)
    bank = ControllerBank(
        [
            components.controller(
                s.controller_index,
                models.model_for(components.config.controllers[s.controller_index].name),
                s.bounds,
            )
            for s in specs
        ]
    )
    references = [
        reference_from_config(
            {"kind": s.kind, "amplitude": s.amplitude, "omega": s.omega}, "evaluation.scenarios"
        )
        for s in specs
    ]
    return simulate_batch(
        components.plant,
        bank,
        references,
        duration=evaluation.duration,
        control_dt=evaluation.control_dt,
        sim_dt=evaluation.sim_dt,
        sensor=components.sensor() if with_ekf else None,
        estimators=[components.ekf(evaluation.control_dt) for _ in specs] if with_ekf else None,
        seeds=[s.seed for s in specs],
        input_bounds=None,  # each controller clips to its own bounds in Controller.compute
        process_model=components.nominal
        if with_ekf and components.config.ekf.nominal_input
        else None,
    )


def run_evaluation(setup: EvaluationSetup, run: RunDirectory) -> list[dict[str, Any]]:
    """Run the whole grid, then write results.json/csv, report.md and figures into ``run``."""
    config = setup.components.config
    specs = list(rollout_specs(config))
    rows: list[dict[str, Any]] = []
    traces: list[report.Trace] = []
    progress = tqdm(
        total=len(specs),
        desc="rollouts",
        unit="run",
        file=sys.stderr,
        disable=not sys.stderr.isatty(),
        leave=False,
    )
    with run.stage("rollouts"), threadpool_limits(limits=1), progress:
        for batch in _batches(specs):
            for spec, rollout in zip(batch, _simulate_batch(setup, batch), strict=True):
                label = config.controllers[spec.controller_index].label
                rows.append(rollout_row(label, spec, rollout))
                traces.append(_trace(label, spec, rollout))
            progress.update(len(batch))
    context = {
        "config": config.output.name,
        "config_hash": run.manifest.get("config_hash"),
        "posterior": str(setup.posterior_path),
        "models": [
            {"panel": feedback, **setup.models(feedback).describe()}
            for feedback in config.evaluation.state_feedback
        ],
        "rollouts": len(specs),
        "rollout_seconds": round(run.timings["rollouts"], 2),
        "training": setup.training_summary,
        "warnings": evaluation_warnings(config, setup.components, setup.training_summary),
    }
    with run.stage("report"):
        report.write_results(run.path, rows)
        report.write_report(run.path, rows, traces, context)
    _print_summary(run, rows)
    return rows


def _print_summary(run: RunDirectory, rows: list[dict[str, Any]]) -> None:
    """One screen: mean tracking error and median step time per controller and setting."""
    groups: dict[tuple[str, str, bool], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(
            (row["state_feedback"], row["controller"], row["constrained"]), []
        ).append(row)
    print(f"evaluation: {len(rows)} rollouts -> {run.path}")
    print(f"{'feedback':<8} {'controller':<16} {'bounds':<7} {'mean |e|':>10} {'median step':>12}")
    for (feedback, label, constrained), group in sorted(groups.items()):
        error = np.mean([r["mean_abs_error"] for r in group])
        step = np.median([r["step_time_median_s"] for r in group])
        print(
            f"{feedback:<8} {label:<16} {'yes' if constrained else 'no':<7} {error:>10.4f}"
            f" {step * 1e6:>10.1f}us"
        )
    print(f"report: {run.path / 'report.md'}")
