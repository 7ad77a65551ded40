r"""Evaluation pipeline: every controller on every scenario on the TRUE plant -> results, report.

The grid is sweep point x training seed x controller x input-bound setting x scenario
(reference, :math:`\omega`) x state feedback x noise seed. Every training seed of the training
run is evaluated (one posterior set per ``training.seeds`` entry,
:mod:`~flatgp_torch.pipelines.seed_runs`), on every point of ``evaluation.sweeps``
(:mod:`flatgp_torch.pipelines.sweeps`). With ``state_feedback = "ekf"`` the controller sees the
EKF's estimate of the flat state from noisy sensors (one rollout per noise seed); with ``"true"``
it sees the true flat state (the paper's setting), which involves no randomness, so it runs once
(first seed). Each panel of each training seed reads the posterior trained for its setting with
that seed (``true``: exact targets, ``ekf``: EKF targets, when the training run has both; the
robust LQR of [5] its inverse GP), as :mod:`flatgp_torch.pipelines.run_posteriors` decides; the
report names them.
Each rollout gives one result row (keys: :data:`flatgp_torch.report.ROW_KEYS`):

.. math::

    \text{mean\_abs\_error} = \frac1T \sum_t |y_t - y^{ref}_t|, \quad
    \text{rms\_error} = \Big(\frac1T \sum_t (y_t - y^{ref}_t)^2\Big)^{1/2}, \quad
    \text{max\_abs\_error} = \max_t |y_t - y^{ref}_t|,

the per-step decision time statistics (median, mean, std, 99th percentile of the controller's
``solve_time_s``; ``None`` for a rollout that ``evaluation.timed_rollouts`` does not time), the
number of fallbacks, the fraction of steps at which the CLF decrease
condition (7) held on the true plant, the fraction of steps with the input on a bound, the
share of steps with an active CLF slack (filters with a slack) and the input's total variation
and RMS step (:func:`~flatgp_torch.pipelines.rollout_tasks.rollout_row`). A training run with
``gp.calibrate_beta`` recorded a conformal :math:`\beta^{1/2}` per posterior; the SOCP entries
of a training seed then use that of its main (first) targets in both panels, in place of their
configured ``beta_half``.

The rollouts run in batches through :func:`flatgp_torch.execution.run_tasks`
(``execution.workers`` processes of ``execution.backend``), one task per batch; the rows are
identical for any worker count apart from the wall-clock step times. All rows and traces are
written at the end (``results.json``, ``results.csv``, ``calibration.json``, ``report.md``,
``figures/``), each file atomically. Before anything runs, the memory the grid will hold
(:mod:`flatgp_torch.pipelines.memory`) is compared with the machine's available memory; a grid
that cannot fit is refused.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

from flatgp_torch import report
from flatgp_torch.config import ExperimentConfig
from flatgp_torch.execution import run_tasks
from flatgp_torch.gp.posterior import AffinePosterior
from flatgp_torch.pipelines.calibration_records import (
    bound_coverage_record,
    calibration_record,
    posterior_key,
    posterior_summaries,
    trajectory_calibration,
)
from flatgp_torch.pipelines.components import Components, build_components, reference_from_config
from flatgp_torch.pipelines.memory import (
    available_memory_bytes,
    diagnostics_bytes,
    estimate_memory,
)
from flatgp_torch.pipelines.multi_output_summary import output_name
from flatgp_torch.pipelines.posterior_check import evaluation_reference_spec
from flatgp_torch.pipelines.provenance import experiment_metadata
from flatgp_torch.pipelines.rollout_tasks import (
    BATCH_SIZE,
    ControllerBank,
    PanelFiles,
    RolloutSpec,
    TaskContext,
    batches,
    config_json,
    rollout_row,
    run_batch,
)
from flatgp_torch.pipelines.run_posteriors import PanelModels, PosteriorSet, load_run_posterior
from flatgp_torch.pipelines.run_warnings import evaluation_warnings
from flatgp_torch.pipelines.seed_runs import seed_posteriors
from flatgp_torch.pipelines.sweeps import SweepPoint, apply_point, check_sweep, sweep_points
from flatgp_torch.platform_record import platform_record
from flatgp_torch.report.labels import display_name, plural
from flatgp_torch.report.statistics import controller_errors
from flatgp_torch.rundir import POSTERIOR_FILE, SUMMARY_FILE, RunDirectory, latest_run

__all__ = [
    "ControllerBank",
    "EvaluationSetup",
    "RolloutSpec",
    "calibrated_overrides",
    "prepare_evaluation",
    "rollout_row",
    "rollout_specs",
    "run_evaluation",
]

TrainingSeed = int | None


@dataclass(frozen=True)
class EvaluationSetup:
    """Checked inputs of an evaluation: components, the posteriors and where they came from.

    ``posterior``/``posterior_path``/``training_summary`` are those of the first training
    seed; ``posteriors`` and ``seed_summaries`` hold every seed's. ``points`` are the sweep
    points and ``configs`` the config of each (point index, training seed). ``notes`` are
    lines for the user (e.g. newer training runs skipped as dead or failed).
    """

    components: Components
    posterior: AffinePosterior
    posterior_path: Path
    training_summary: dict[str, Any]
    notes: tuple[str, ...] = ()
    posteriors: Mapping[TrainingSeed, Path] = field(default_factory=dict)
    seed_summaries: Mapping[TrainingSeed, dict[str, Any]] = field(default_factory=dict)
    points: tuple[SweepPoint, ...] = ({},)
    configs: Mapping[tuple[int, TrainingSeed], ExperimentConfig] = field(default_factory=dict)
    posterior_sets: Mapping[TrainingSeed, PosteriorSet] = field(default_factory=dict)

    @property
    def input_files(self) -> tuple[Path, ...]:
        """The files the evaluation reads (kept safe from ``--overwrite``)."""
        paths = self.posteriors.values() or (self.posterior_path,)
        summaries = [file for path in paths for file in (path, path.parent / SUMMARY_FILE)]
        models = [m for found in self.posterior_sets.values() for m in found.by_targets.values()]
        siblings = [p for m in models for p in (m.path, m.inverse_path) if p is not None]
        return tuple(dict.fromkeys([*summaries, *siblings]))

    def models(self, training_seed: TrainingSeed, state_feedback: str) -> PanelModels:
        """The posterior(s) a panel of one training seed reads
        (:mod:`~flatgp_torch.pipelines.run_posteriors`)."""
        return self.posterior_sets[training_seed].for_panel(state_feedback)


def _load_checked(path: Path, components: Components) -> AffinePosterior:
    """The posterior at ``path``, checked to belong to the config's system."""
    try:
        posterior = load_run_posterior(path)
    except (ValueError, OSError) as error:
        raise ValueError(f"cannot load posterior {str(path)!r}: {error}") from None
    system = experiment_metadata(posterior).get("system", {})
    name = components.config.system.name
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
    return posterior


def _read_summary(posterior_path: Path) -> dict[str, Any]:
    try:
        summary = json.loads((posterior_path.parent / SUMMARY_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return summary if isinstance(summary, dict) else {}


def calibrated_overrides(config: ExperimentConfig, summary: Mapping[str, Any]) -> dict[str, Any]:
    r"""``beta_half`` of every SOCP entry set to the seed's conformal :math:`\beta^{1/2}` (that of
    its main targets, the top of ``summary``), if its training run calibrated one
    (``beta_half_source == "conformal"``), else nothing."""
    if summary.get("beta_half_source") != "conformal":
        return {}
    return {
        f"controllers.{index}.params.beta_half": float(summary["beta_half"])
        for index, entry in enumerate(config.controllers)
        if entry.name == "socp"
    }


def prepare_evaluation(
    config: ExperimentConfig, posterior_path: str | Path | None = None
) -> EvaluationSetup:
    """Build the components, load every posterior and check that it belongs to this system.

    ``posterior_path`` defaults to the posterior of the latest complete training run of the
    config (``<runs_root>/<name>/*-train/posterior.safetensors``, or a run recorded in the
    config's run index); every training seed of that run is evaluated.

    Raises:
        ValueError: invalid config or sweep, no training run, unreadable or tampered posterior
            file, a posterior trained on another system or flat-state dimension, or a grid
            whose estimated memory exceeds the available memory.
    """
    components = build_components(config)
    std = config.evaluation.initial_state_std
    if std is not None and len(std) != components.flat_order:
        raise ValueError(
            f"evaluation.initial_state_std: needs {components.flat_order} entries (the flat"
            f" order of {config.system.name}), got {len(std)}"
        )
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
    posterior = _load_checked(path, components)
    summary = _read_summary(path)
    paths = seed_posteriors(path, summary)
    posteriors = {seed: _load_checked(file, components) for seed, file in paths.items()}
    summaries = {seed: _read_summary(file) for seed, file in paths.items()}
    sweeps = [check_sweep(key, values) for key, values in config.evaluation.sweeps.items()]
    points = tuple(sweep_points(sweeps))
    configs = {
        (index, seed): apply_point(
            apply_point(config, calibrated_overrides(config, summaries[seed])), point
        )
        for index, point in enumerate(points)
        for seed in paths
    }
    sets = {seed: PosteriorSet.of_run(paths[seed], posteriors[seed], summaries[seed])
            for seed in paths}  # fmt: skip
    step_bytes = 0
    for (_, seed), variant in configs.items():  # validates names and parameters of every point
        variant_components = build_components(variant) if variant is not config else components
        for index, entry in enumerate(variant.controllers):
            for feedback in variant.evaluation.state_feedback:
                model = sets[seed].for_panel(feedback).model_for(entry.name)
                diagnostics = _first_step_diagnostics(variant_components, index, model)
                step_bytes = max(step_bytes, diagnostics_bytes(diagnostics))
    setup = EvaluationSetup(
        components, posterior, path, summary, tuple(notes), paths, summaries, points, configs, sets
    )
    _check_memory(config, components, step_bytes, len(setup_specs(setup)))
    return setup


def _first_step_diagnostics(components: Components, index: int, posterior: Any) -> dict[str, Any]:
    """The diagnostics of controller ``index`` at ``t = 0`` on the reference's own state."""
    spec = evaluation_reference_spec(components.config)
    reference = reference_from_config(spec, "evaluation.scenarios.0")
    z_ref, _ = reference.flat(0.0, components.flat_orders)
    _, diagnostics = components.controller(index, posterior, None).compute(0.0, z_ref, reference)
    return dict(diagnostics)


def _check_memory(
    config: ExperimentConfig, components: Components, step_bytes: int, rollouts: int
) -> None:
    """Refuse a grid whose estimated memory exceeds the available memory."""
    evaluation = config.evaluation
    sensor_dim = components.sensor().dim if "ekf" in evaluation.state_feedback else 0
    estimate = estimate_memory(
        rollouts=rollouts,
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


def rollout_specs(
    config: ExperimentConfig,
    training_seeds: Sequence[TrainingSeed] = (None,),
    points: Sequence[SweepPoint] = ({},),
) -> Iterator[RolloutSpec]:
    """Every cell of the evaluation grid, in a fixed order (sweep point, training seed, ...);
    timed as ``evaluation.timed_rollouts`` says."""
    for point_index, point in enumerate(points):
        evaluation = apply_point(config, point).evaluation
        every_timed = evaluation.timed_rollouts == "all"
        swept = tuple(point.items())
        for rank, training_seed in enumerate(training_seeds):
            for index, entry in enumerate(config.controllers):
                if entry.max_training_seeds is not None and rank >= entry.max_training_seeds:
                    continue
                seeds = [s for s in evaluation.seeds if entry.seeds is None or s in entry.seeds]
                for bounds in evaluation.input_bounds:
                    for scenario in evaluation.scenarios:
                        for omega in scenario.omegas:
                            for feedback in evaluation.state_feedback:
                                for seed in seeds[:1] if feedback == "true" else seeds:
                                    timed = every_timed or (rank == 0 and seed == seeds[0])
                                    yield RolloutSpec(
                                        index, bounds, scenario.kind, scenario.amplitude,
                                        omega, feedback, seed, training_seed, point_index, swept,
                                        scenario.amplitudes, scenario.omega_ratios, timed,
                                    )  # fmt: skip


def setup_specs(setup: EvaluationSetup) -> list[RolloutSpec]:
    """The grid of ``setup``: every sweep point and training seed."""
    config = setup.components.config
    return list(rollout_specs(config, tuple(setup.posteriors), setup.points))


def run_evaluation(setup: EvaluationSetup, run: RunDirectory) -> list[dict[str, Any]]:
    """Run the whole grid, then write results.json/csv, report.md and figures into ``run``."""
    config = setup.components.config
    execution = config.execution
    tasks = list(batches(setup_specs(setup)))
    specs = [spec for task in tasks for spec in task]
    context = TaskContext(
        configs={key: config_json(variant) for key, variant in setup.configs.items()},
        panels={
            (seed, feedback): PanelFiles.of(setup.models(seed, feedback))
            for seed in setup.posteriors
            for feedback in config.evaluation.state_feedback
        },
    )
    print(
        f"evaluate: {plural(len(specs), 'rollout')} ({plural(len(setup.posteriors), 'training seed')},"
        f" {plural(len(setup.points), 'sweep point')}) in {plural(len(tasks), 'batch')},"
        f" workers {execution.workers}, backend {execution.backend}",
        file=sys.stderr,
    )
    with run.stage("rollouts"):
        results = run_tasks(
            partial(run_batch, context),
            tasks,
            workers=execution.workers,
            backend=execution.backend,
            ray_address=execution.ray_address,
            label="rollout batches",
        )
    outcomes = [outcome for result in results for outcome in result]
    rows = [outcome.row for outcome in outcomes]
    traces = [outcome.trace for outcome in outcomes]
    summaries = posterior_summaries(setup.seed_summaries)
    keys = [posterior_key(s.training_seed, setup.models(s.training_seed, s.state_feedback).targets)
            for s in specs]  # fmt: skip
    calibration = calibration_record(summaries, trajectory_calibration(keys, outcomes))
    bounds = bound_coverage_record(outcomes)
    context_section = {
        "config": config.output.name,
        "input_units": list(setup.components.plant.input_units),
        "config_hash": run.manifest.get("config_hash"),
        "posterior": str(setup.posterior_path),
        "models": [
            {"panel": feedback, **setup.models(seed, feedback).describe()}
            for seed in setup.posteriors
            for feedback in config.evaluation.state_feedback
        ],
        "training_seeds": [seed for seed in setup.posteriors if seed is not None],
        "rollouts": len(specs),
        "rollout_seconds": round(run.timings["rollouts"], 2),
        "execution": {"workers": execution.workers, "backend": execution.backend},
        "platform": platform_record(),
        "training_platform": setup.training_summary.get("platform", {}),
        "training": setup.training_summary,
        "posterior_summaries": summaries,
        "calibration": calibration,
        "bound_coverage": bounds,
        "warnings": evaluation_warnings(config, setup.components, setup.seed_summaries),
    }
    if setup.components.multivariable:
        plant = setup.components.plant
        context_section["multi_output"] = {
            "flat_outputs": [output_name(config.system.name, i) for i in range(plant.num_outputs)],
            "num_inputs": plant.num_inputs,
            "controller_names": {entry.label: entry.name for entry in config.controllers},
            "state_constraints": [entry.mapping() for entry in config.state_constraints],
        }
    print("evaluate: writing results, report and figures", file=sys.stderr)
    with run.stage("report"):
        report.write_results(run.path, rows)
        run.write_json("calibration.json", {"posteriors": calibration, "bounds": bounds})
        report.write_report(run.path, rows, traces, context_section)
    _print_summary(run, rows)
    return rows


def _print_summary(run: RunDirectory, rows: list[dict[str, Any]]) -> None:
    """One screen: mean tracking error (95% interval over training seeds, else noise seeds)
    and median step time per controller and setting, in report order."""
    print(f"evaluation: {len(rows)} rollouts -> {run.path}")
    print(
        f"{'feedback':<8} {'controller':<28} {'bounds':<7} {'mean |e|':>22}"
        f" {'median step':>12} {'n':>3}"
    )
    for summary in controller_errors(rows):
        interval = summary.error
        spread = f" +- {interval.half_width:.4f}" if interval.half_width is not None else ""
        print(
            f"{summary.state_feedback:<8} {display_name(summary.controller):<28}"
            f" {'yes' if summary.constrained else 'no':<7} {interval.mean:>12.4f}{spread:<10}"
            f" {_microseconds(summary.median_step_s):>12} {interval.n:>3}"
        )
    print(f"report: {run.path / 'report.md'}")


def _microseconds(seconds: float | None) -> str:
    return "not timed" if seconds is None else f"{seconds * 1e6:.1f}us"
