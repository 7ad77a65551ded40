r"""Training pipeline: training run -> EKF (+ RTS smoother) -> dataset -> GP fit -> posterior.

1. The nominal model's feedback-linearising LQR tracks the training reference on the TRUE
   plant with noisy sensors; the EKF (and smoother) estimate :math:`(\hat z, \hat v)`
   (:func:`flatgp_torch.pipelines.collect.collect_training_data`).
2. The last ``training.num_held_out`` samples, a contiguous block at the end of the run, are
   held out; ``training.num_points`` evenly spaced samples of the run before them train the GP.
3. For each entry of ``training.targets`` (``ekf``: the estimates; ``exact``: the simulator's
   true flat state and flat input at the same samples,
   :func:`~flatgp_torch.pipelines.collect.with_targets`) :func:`flatgp_torch.fit_gp` maximises
   the exact marginal likelihood of a :class:`~flatgp_torch.ControlAffineGP` (restarts in one
   batch), optionally with the nominal model as prior mean, and
   :func:`~flatgp_torch.export_posterior` writes it; when a config lists the robust LQR of [5],
   its inverse GP (:class:`~flatgp_torch.gp.inverse_model.InverseGP`, inputs :math:`(z, v)`,
   targets :math:`\hat\psi(z, u) - v`) is fitted on the same data with the same optimiser and
   written as the second posterior-file kind. File names:
   :mod:`~flatgp_torch.pipelines.run_posteriors`.
4. The exported (numpy) posterior is compared with the true flat input
   :math:`v = \psi(z, u)` of the plant on two sets of samples :math:`(z_i, u_i, v_i)`: the
   held-out block (``held_out``: the training reference, beyond the training data in time)
   and a noise-free rollout of the nominal LQR on the first evaluation reference
   (``evaluation_reference``: first scenario, first :math:`\omega`, unconstrained, true-state
   feedback, the evaluation's duration and rates). Each gets the RMSE of :math:`\mu` (and of
   the nominal model, for scale) and the coverage

   .. math:: \frac{1}{M} \sum_{i=1}^M \mathbb 1\big[|\mu(z_i, u_i) - v_i| \le
       \beta^{1/2} \sigma(z_i, u_i)\big], \qquad \beta^{1/2} = \text{the SOCP's beta\_half}

   (or, with ``gp.calibrate_beta``, the posterior's split-conformal value on the held-out block
   of its own targets: :func:`~flatgp_torch.pipelines.posterior_check.checked_beta_half`).
5. Each forward fit's restarts are compared with its best one: a restart within 1 nat of it
   with a hyperparameter more than 2x apart (:mod:`~flatgp_torch.pipelines.restart_ties`) is
   listed under the fit's ``near_tied_restarts`` and warned about.

Steps 1-5 run once per entry of ``training.seeds`` (each seed draws its own sensor noise and
GP initialisation), the seeds as parallel tasks of :func:`flatgp_torch.execution.run_tasks`:
a run holds one posterior per (training seed, target) pair, the first seed's at the top of the
run directory and seed ``s``'s in ``seed-<s>/`` (layout: :mod:`~flatgp_torch.pipelines.seed_runs`).

Every posterior gets both checks (the main one at the top level of the summary, the others
under ``by_targets``), every inverse GP the :mod:`~flatgp_torch.pipelines.inverse_check` on the
same samples (``inverse_gp``). The run directory receives ``dataset.npz``, the posterior files,
``summary.json`` (with
the :mod:`~flatgp_torch.pipelines.run_warnings` of both checks under ``warnings``, also printed
to stderr) and ``figures/`` (training data; GP mean with its :math:`\beta^{1/2}\sigma` band on
both sets).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from flatgp_torch.config import ExperimentConfig, from_dict
from flatgp_torch.data import TrainingData
from flatgp_torch.execution import run_tasks
from flatgp_torch.figures import BandPanel, Line, band_panels, line_plot
from flatgp_torch.gp.inverse_posterior_file import write_inverse_posterior_file
from flatgp_torch.pipelines.collect import collect_split, split_indices, with_targets
from flatgp_torch.pipelines.components import Components, build_components, reference_from_config
from flatgp_torch.pipelines.gp_fits import (
    check_multi_output_gp,
    fit_forward,
    fit_inverse,
    fit_multi_output_forward,
    fit_summary,
    hyperparameters,
    multi_output_fit_summary,
)
from flatgp_torch.pipelines.inverse_check import inverse_check, robust_settings
from flatgp_torch.pipelines.multi_output_summary import (
    check_outputs,
    output_name,
    pooled_check,
    training_figures,
)
from flatgp_torch.pipelines.posterior_check import (
    PosteriorCheck,
    checked_beta_half,
    evaluation_reference_rollout,
    evaluation_reference_spec,
)
from flatgp_torch.pipelines.restart_ties import near_tied_restarts, restart_tie_warnings
from flatgp_torch.pipelines.rollout_tasks import config_json
from flatgp_torch.pipelines.run_posteriors import (
    load_inverse_posterior,
    load_run_posterior,
    posterior_manifest,
    posterior_metadata,
    uses_inverse_gp,
)
from flatgp_torch.pipelines.run_warnings import (
    posterior_check_warnings,
    reference_feasibility_warnings,
)
from flatgp_torch.pipelines.seed_runs import (
    SEED_RUNS_KEY,
    SeedRun,
    config_for_seed,
    posterior_entry,
    seed_directory,
)
from flatgp_torch.platform_record import platform_record
from flatgp_torch.rundir import DATASET_FILE, POSTERIOR_FILE, SUMMARY_FILE, RunDirectory

__all__ = [
    "PosteriorCheck",
    "TrainingSetup",
    "evaluation_reference_rollout",
    "evaluation_reference_spec",
    "prepare_training",
    "run_training",
    "split_indices",
    "train_one_posterior",
]


@dataclass(frozen=True)
class TrainingSetup:
    """Checked inputs of a training run."""

    components: Components


def prepare_training(config: ExperimentConfig) -> TrainingSetup:
    """Build and cross-check everything the run needs (raises ConfigError, writes nothing)."""
    components = build_components(config)
    if components.plant.num_outputs > 1:
        check_multi_output_gp(config.gp)
    else:
        robust_settings(config)  # the inverse GP's check uses the robust LQR's settings
    return TrainingSetup(components)


def run_training(setup: TrainingSetup, run: RunDirectory) -> dict[str, Any]:
    """Train one posterior per ``training.seeds`` entry (layout: :mod:`.seed_runs`), the seeds
    as parallel tasks of :func:`flatgp_torch.execution.run_tasks` (``execution`` section).

    Returns (and writes) the first seed's summary, extended by the list of every seed's
    posterior under :data:`~flatgp_torch.pipelines.seed_runs.SEED_RUNS_KEY`.
    """
    config = setup.components.config
    seeds = config.training.training_seeds
    if len(seeds) == 1:
        return train_one_posterior(setup, run)
    execution = config.execution
    task = partial(_train_seed, config_json(config), str(run.path), run.manifest.get("config_hash"))
    with run.stage("fit seeds"):
        results = run_tasks(
            task,
            list(enumerate(seeds)),
            workers=execution.workers,
            backend=execution.backend,
            ray_address=execution.ray_address,
            label="training seeds",
        )
    for position, (seed, (_, timings)) in enumerate(zip(seeds, results, strict=True)):
        SeedRun(run.path, seed_directory(position, seed), seed, None).record_timings(run, timings)
    first = {
        **results[0][0],
        SEED_RUNS_KEY: {
            str(seed): posterior_entry(position, seed) for position, seed in enumerate(seeds)
        },
    }
    run.write_json(SUMMARY_FILE, first)
    return first


def _train_seed(
    config_text: str, run_path: str, config_hash: str | None, task: tuple[int, int]
) -> tuple[dict[str, Any], dict[str, float]]:
    """Task of :func:`run_training`: train seed ``task = (position, seed)`` into its directory;
    return its summary and stage times."""
    position, seed = task
    config = config_for_seed(from_dict(json.loads(config_text)), seed)
    seed_run = SeedRun(Path(run_path), seed_directory(position, seed), seed, config_hash)
    return train_one_posterior(prepare_training(config), seed_run), seed_run.timings


def train_one_posterior(setup: TrainingSetup, run: RunDirectory | SeedRun) -> dict[str, Any]:
    """Train the posterior of ``training.seed`` into ``run``; return (and write) its summary."""
    components = setup.components
    if components.plant.num_outputs > 1:
        return _train_multi_output(setup, run)
    config = components.config
    training = config.training
    targets = training.targets
    inverse_needed = uses_inverse_gp(config)
    with run.stage("collect"):
        full, data, held_out = collect_split(
            components, run.manifest.get("config_hash"), run.file(DATASET_FILE)
        )
    fitted: dict[str, tuple[Any, Any, Any]] = {}
    with run.stage("fit"):
        for name in targets:
            chosen = with_targets(data, name)
            model, record = fit_forward(components, chosen)
            inverse = fit_inverse(components, chosen) if inverse_needed else None
            fitted[name] = (model, record, inverse)
    manifest = posterior_manifest(targets, inverse_needed)
    with run.stage("export"):
        from flatgp_torch.gp.export import export_posterior
        from flatgp_torch.gp.inverse_model import inverse_posterior_arrays

        for name, (model, _, inverse) in fitted.items():
            metadata = posterior_metadata(components, run.manifest.get("config_hash"), name)
            export_posterior(
                model,
                run.file(manifest[name]["forward"]),
                max_cholesky_size=config.gp.max_cholesky_size,
                metadata=metadata,
            )
            if inverse is not None:
                write_inverse_posterior_file(
                    run.file(manifest[name]["inverse"]), inverse_posterior_arrays(inverse), metadata
                )
    with run.stage("validate"), threadpool_limits(limits=1):
        rollout = evaluation_reference_rollout(components)
        samples = {
            "held_out": (held_out.t, held_out.z_true, held_out.u, held_out.v_true),
            "evaluation_reference": (rollout.t, rollout.z_true, rollout.u, rollout.v_true),
        }
        by_targets: dict[str, dict[str, Any]] = {}
        all_checks: dict[str, dict[str, PosteriorCheck]] = {}
        for name in targets:
            posterior = load_run_posterior(run.file(manifest[name]["forward"]))
            beta_half = checked_beta_half(config, posterior, with_targets(held_out, name))
            checks = {
                key: PosteriorCheck.of(posterior, components.nominal, *arrays, beta_half)
                for key, arrays in samples.items()
            }
            all_checks[name] = checks
            model, record, _ = fitted[name]
            sparse = config.gp.inducing_points is not None
            fit = fit_summary(record, sparse, model)
            if not sparse:  # an ELBO's restarts are not compared (restart_ties)
                inputs = with_targets(data, name)
                fit["near_tied_restarts"] = near_tied_restarts(fit, inputs.z, inputs.u)
            by_targets[name] = {
                "files": manifest[name],
                "beta_half": beta_half,
                **{key: check.summary() for key, check in checks.items()},
                "fit": fit,
                "hyperparameters": hyperparameters(model),
            }
            if inverse_needed:
                inverse, _ = load_inverse_posterior(run.file(manifest[name]["inverse"]))
                by_targets[name]["inverse_gp"] = {
                    key: inverse_check(inverse, components, z, v, config)
                    for key, (_, z, _, v) in samples.items()
                }
        main = by_targets[targets[0]]
        summary = _seed_summary(
            config,
            full,
            data,
            by_targets,
            manifest,
            estimation_rmse=full.rmse,
            beta_half_source="conformal" if config.gp.calibrate_beta else "config",
        )
        if inverse_needed:
            summary["inverse_gp"] = main["inverse_gp"]
        summary["warnings"] = [
            *reference_feasibility_warnings(
                "training.reference",
                reference_from_config(training.reference, "training.reference"),
                components.plant,
                duration=training.duration,
                dt=training.control_dt,
            ),
            *posterior_check_warnings(
                {name: summary[name] for name in samples}, summary["beta_half"]
            ),
            *(
                warning
                for name in targets
                for warning in restart_tie_warnings(
                    f"the {name}-target fit",
                    by_targets[name]["fit"].get("near_tied_restarts", []),
                    by_targets[name]["fit"]["best_restart"],
                )
            ),
        ]
    with run.stage("figures"):
        _figures(run, full, all_checks[targets[0]])
    summary["wall_times_s"] = {key: round(value, 3) for key, value in run.timings.items()}
    run.write_json(SUMMARY_FILE, summary)
    _print_summary(run, summary)
    return summary


def _train_multi_output(setup: TrainingSetup, run: RunDirectory | SeedRun) -> dict[str, Any]:
    """:func:`train_one_posterior` of a plant with several flat outputs: one GP per output in
    one batched fit per targets entry, one posterior file each, the checks per output
    (:mod:`~flatgp_torch.pipelines.multi_output_summary`). The EKF pass runs only for ``ekf``
    targets."""
    components = setup.components
    config = components.config
    training = config.training
    targets = training.targets
    names = [output_name(config.system.name, i) for i in range(components.plant.num_outputs)]
    with run.stage("collect"):
        full, data, held_out = collect_split(
            components,
            run.manifest.get("config_hash"),
            run.file(DATASET_FILE),
            estimate="ekf" in targets,
        )
    with run.stage("fit"):
        fits = {name: fit_multi_output_forward(components, with_targets(data, name))
                for name in targets}  # fmt: skip
    manifest = posterior_manifest(targets, False)
    with run.stage("export"):
        from flatgp_torch.gp.export import export_posterior

        for name, fit in fits.items():
            export_posterior(
                list(fit.models),
                run.file(manifest[name]["forward"]),
                max_cholesky_size=config.gp.max_cholesky_size,
                metadata=posterior_metadata(components, run.manifest.get("config_hash"), name),
            )
    with run.stage("validate"), threadpool_limits(limits=1):
        rollout = evaluation_reference_rollout(components)
        samples = {
            "held_out": (held_out.t, held_out.z_true, held_out.u, held_out.v_true),
            "evaluation_reference": (rollout.t, rollout.z_true, rollout.u, rollout.v_true),
        }
        beta_half = checked_beta_half(config, None, held_out)
        by_targets: dict[str, dict[str, Any]] = {}
        checks = {}
        for name in targets:
            posterior = load_run_posterior(run.file(manifest[name]["forward"]))
            checks[name] = check_outputs(components, posterior, samples, beta_half)
            by_targets[name] = {
                "files": manifest[name],
                "beta_half": beta_half,
                **{key: pooled_check(found, names) for key, found in checks[name].items()},
                "fit": multi_output_fit_summary(fits[name]),
                "hyperparameters": dict(
                    zip(names, (hyperparameters(m) for m in fits[name].models), strict=True)
                ),
            }
        main = by_targets[targets[0]]
        estimated = "ekf" in targets
        summary = {
            **_seed_summary(
                config,
                full,
                data,
                by_targets,
                manifest,
                estimation_rmse=full.rmse if estimated else None,
                beta_half_source="config",
            ),
            "flat_outputs": names,
            "warnings": [
                *reference_feasibility_warnings(
                    "training.reference",
                    reference_from_config(training.reference, "training.reference"),
                    components.plant,
                    duration=training.duration,
                    dt=training.control_dt,
                ),
                *posterior_check_warnings(
                    {
                        f"{key}, output {name}": main[key]["outputs"][name]
                        for key in samples
                        for name in names
                    },
                    beta_half,
                ),
            ],
        }
    with run.stage("figures"):
        training_figures(run, full, checks[targets[0]], names, _CHECK_TITLES)
    summary["wall_times_s"] = {key: round(value, 3) for key, value in run.timings.items()}
    run.write_json(SUMMARY_FILE, summary)
    _print_summary(run, summary)
    return summary


def _seed_summary(
    config: ExperimentConfig,
    full: TrainingData,
    data: TrainingData,
    by_targets: dict[str, dict[str, Any]],
    manifest: dict[str, Any],
    *,
    estimation_rmse: dict[str, float] | None,
    beta_half_source: str,
) -> dict[str, Any]:
    """The part of a seed's ``summary.json`` every plant shares: the data, the main posterior's
    (first of ``training.targets``) checks, fit and hyperparameters at the top, the others' in
    ``by_targets``, and the :func:`~flatgp_torch.platform_record.platform_record` of the
    process that fitted them (with torch's CPU capability)."""
    targets = config.training.targets
    main = by_targets[targets[0]]
    return {
        "seed": config.training.seed,
        "num_train": data.num_points,
        "target_rmse": float(np.sqrt(np.mean(full.target_error() ** 2))),
        "estimation_rmse": estimation_rmse,
        "beta_half": main["beta_half"],
        "beta_half_source": beta_half_source,
        "targets": targets[0],
        "held_out": main["held_out"],
        "evaluation_reference": {
            "reference": evaluation_reference_spec(config),
            **main["evaluation_reference"],
        },
        "fit": main["fit"],
        "hyperparameters": main["hyperparameters"],
        "posteriors": manifest,
        "by_targets": {name: by_targets[name] for name in targets[1:]},
        "platform": platform_record(),
    }


_CHECK_TITLES = {
    "held_out": "held-out block of the training run",
    "evaluation_reference": "nominal LQR on the first evaluation reference",
}


def _figures(run: RunDirectory, data: TrainingData, checks: dict[str, PosteriorCheck]) -> None:
    """Training targets against the truth; GP mean with its beta^(1/2) sigma band per check."""
    line_plot(
        run.file("figures/training_data.png"),
        lines=[
            Line("v_hat (EKF target)", data.t, data.v, "tab:blue"),
            Line("u", data.t, data.u, "tab:green"),
        ],
        reference=Line("v true", data.t, data.v_true, "black"),
        ylabel="flat input v, input u",
        title="Training run: estimated targets, true flat input and applied input",
    )
    panels = [
        BandPanel(
            title=f"GP posterior: {_CHECK_TITLES[name]}",
            t=check.t,
            mean=check.mean,
            band=check.beta_half * check.sigma,
            nominal=check.nominal,
            truth=check.v_true,
            band_label=f"mean +- {check.beta_half:g} sigma",
        )
        for name, check in checks.items()
    ]
    band_panels(run.file("figures/gp_fit.png"), panels, ylabel="flat input v, truth psi(z, u)")


def _print_summary(run: RunDirectory, summary: dict[str, Any]) -> None:
    print(f"training run -> {run.path}")
    held_out = summary["held_out"]["num_points"]
    print(f"  training points        {summary['num_train']}  (held out: the last {held_out})")
    print(f"  target RMSE (v_hat)    {summary['target_rmse']:.4g}")
    for name in _CHECK_TITLES:
        check = summary[name]
        print(
            f"  {name:<22} RMSE(mu) {check['rmse']:.4g} (nominal {check['nominal_rmse']:.4g}),"
            f" {check['coverage']:.1%} within {summary['beta_half']:g} sigma"
        )
    times = ", ".join(f"{k} {v:.1f}s" for k, v in summary["wall_times_s"].items())
    print(f"  wall times             {times}")
    print(f"  posterior              {run.path / POSTERIOR_FILE}")
    for warning in summary["warnings"]:
        print(f"train: warning: {warning}", file=sys.stderr)
