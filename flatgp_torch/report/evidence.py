r"""Report sections on the evidence behind the headline tables.

* :func:`learned_model_section`: the learned hyperparameters of every posterior (training seed
  and targets, ``"<seed>/<targets>"``), named by
  block and flat-state coordinate :math:`z = (y, y', y'', \dots)`, and each fit's wall time and
  final marginal log-likelihood per data point of every restart.
* :func:`calibration_section`: coverage of :math:`\mu \pm k\sigma` for :math:`k = 1, 2, 3`
  against the Gaussian levels (:mod:`flatgp_torch.report.calibration`) on the held-out block,
  the evaluation reference and along the evaluation trajectories that read it, per posterior,
  with the :math:`\beta^{1/2}` of its checks, and a calibration plot.
* :func:`sweep_section`: tracking error, CLF-condition rate and slack activity against each
  swept config value (means over everything else at that value).
* :func:`guarantee_section`: CLF condition (7), slack activity, fallbacks, saturation and
  input smoothness per controller.
* :func:`seed_count_note`: which controllers ran on fewer seeds than the others.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from flatgp_torch.figures import XYSeries, xy_panels, xy_plot
from flatgp_torch.report.calibration import COVERAGE_SCALES, nominal_level
from flatgp_torch.report.labels import (
    CHECK_TITLES,
    controller_order,
    display_name,
    hyperparameter_rows,
    plural,
)
from flatgp_torch.report.markdown import cell_text, percent_text, table
from flatgp_torch.report.results import is_timed
from flatgp_torch.report.statistics import GuaranteeSummary

__all__ = [
    "bound_coverage_section",
    "calibration_section",
    "guarantee_section",
    "learned_model_section",
    "seed_count_note",
    "sweep_section",
    "timing_note",
]

#: One colour per series (matplotlib's ten "tab" colours), repeating only beyond ten.
_SERIES_COLORS = (
    "tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
    "tab:gray", "tab:olive", "tab:cyan",
)  # fmt: skip


def learned_model_section(summaries: Mapping[str, Mapping[str, object]]) -> list[str]:
    """Hyperparameters (one column per posterior, named ``"<training seed>/<targets>"``) and
    the fits' bookkeeping."""
    if not summaries:
        return []
    seeds = list(summaries)
    values = {
        seed: hyperparameter_rows(s.get("hyperparameters", {})) for seed, s in summaries.items()
    }
    names = list(dict.fromkeys(name for rows in values.values() for name in rows))
    body = [[name, *(cell_text(values[seed].get(name)) for seed in seeds)] for name in names]
    fits = []
    for seed, summary in summaries.items():
        fit = summary.get("fit", {})
        if not isinstance(fit, Mapping):
            continue
        mll = ", ".join(f"{v:.4g}" for v in fit.get("final_mll_per_point", []))
        ties = fit.get("near_tied_restarts")
        tied = (
            "—"
            if ties is None
            else "; ".join(
                f"{t['restart']} ({t['gap_nats']:.2g} nats, {t['parameter']} {t['ratio']:.3g}x)"
                for t in ties
            )
            or "none"
        )
        fits.append([seed, str(fit.get("optimizer", "—")), cell_text(fit.get("wall_time_s")),
                     cell_text(fit.get("best_restart")), mll, tied])  # fmt: skip
    return [
        "## Learned model",
        "",
        "How to read this: the kernel hyperparameters each posterior's fit reached (posteriors "
        "named training seed/targets) "
        "(constrained values; lengthscales in the unit of their flat-state coordinate, "
        "outputscales and the noise variance in squared flat-input units), then each fit's "
        "wall time and final marginal log-likelihood per data point of every restart "
        "(restarts run as one batch, so the time is the batch's), and the restarts that end "
        "within 1 nat (in all) of the best with a hyperparameter more than 2x apart: the data "
        "do not decide between them, and the posterior away from the training data depends on "
        "which one wins (the largest ratio is named).",
        "",
        *table(["hyperparameter", *seeds], body),
        *table(
            [
                "posterior",
                "optimizer",
                "fit time [s]",
                "best restart",
                "final MLL per point, per restart",
                "near-tied restarts",
            ],
            fits,
        ),
    ]


def calibration_section(record: Mapping[str, Mapping[str, object]], figures_dir: Path) -> list[str]:
    """Coverage per k and set, per posterior (``"<training seed>/<targets>"``), and the
    calibration plot."""
    if not record:
        return []
    levels = [nominal_level(k) for k in COVERAGE_SCALES]
    header = [
        "posterior (seed/targets)",
        "samples",
        *(f"k = {k} ({100 * lv:.1f}%)" for k, lv in zip(COVERAGE_SCALES, levels, strict=True)),
    ]
    bodies: dict[str, list[list[str]]] = {name: [] for name in CHECK_TITLES}
    series: dict[str, list[XYSeries]] = {name: [] for name in CHECK_TITLES}
    for position, (seed, entry) in enumerate(record.items()):
        for name in CHECK_TITLES:
            check = entry.get(name)
            if not isinstance(check, Mapping):
                continue
            coverage = check["coverage"]
            count = check.get("num_points", check.get("rollouts"))
            bodies[name].append([seed, cell_text(count),
                                 *(f"{100 * coverage[str(k)]:.1f}%" for k in COVERAGE_SCALES)])  # fmt: skip
            color = _SERIES_COLORS[position % len(_SERIES_COLORS)]
            series[name].append(XYSeries(seed, np.array(levels),
                                         np.array([coverage[str(k)] for k in COVERAGE_SCALES]),
                                         color))  # fmt: skip
    betas = ", ".join(
        f"{seed}: {cell_text(e.get('beta_half'))} ({e.get('beta_half_source')})"
        for seed, e in record.items()
    )
    lines = [
        "## GP calibration",
        "",
        "How to read this: the share of samples with |mu - psi| <= k sigma (latent posterior "
        "variance, no likelihood noise; psi the plant's true flat input), against the share a "
        "calibrated Gaussian posterior gives (column headers). Below the level: the posterior "
        "is overconfident and the SOCP's bound beta^(1/2) sigma is too tight.",
        "",
        f"beta^(1/2) of each posterior's checks (the SOCP uses its training seed's main-targets"
        f" value when calibrated): {betas}.",
        "",
    ]
    for name, title in CHECK_TITLES.items():
        if bodies[name]:
            lines += [f"### {title}", "", *table(header, bodies[name])]
    panels = [(title, series[name]) for name, title in CHECK_TITLES.items() if series[name]]
    if panels:
        xy_panels(figures_dir / "calibration.png", panels, xlabel="nominal level 2 Phi(k) - 1",
                  ylabel="empirical coverage", title="GP calibration, k = 1, 2, 3 (per posterior,"
                  " seed/targets)", diagonal=True)  # fmt: skip
        lines += ["![GP calibration](figures/calibration.png)", ""]
    return lines


_SWEPT_METRICS = {
    "mean_abs_error": "mean |y - y_ref|",
    "clf_condition_rate": "CLF condition (7) rate",
    "slack_active_rate": "slack-active rate",
}


def sweep_section(rows: Sequence[Mapping[str, object]], figures_dir: Path) -> list[str]:
    """Per swept key and state feedback: each metric against the swept value, per controller."""
    swept = [r for r in rows if r.get("sweep")]
    if not swept:
        return []
    keys = list(dict.fromkeys(k for r in swept for k in r["sweep"]))  # type: ignore[union-attr]
    lines = [
        "## Sweeps",
        "",
        "How to read this: every metric is the mean over all rollouts at that value of the "
        "swept key (training seeds, noise seeds, scenarios, bound settings and the other swept "
        "keys); a controller the key does not affect gives a flat line.",
        "",
    ]
    for key in keys:
        for feedback in dict.fromkeys(r["state_feedback"] for r in swept):
            group = [r for r in swept if r["state_feedback"] == feedback]
            values = sorted({r["sweep"][key] for r in group}, key=float)  # type: ignore[index]
            controllers = controller_order([str(r["controller"]) for r in group])
            body, figures = [], []
            for metric, label in _SWEPT_METRICS.items():
                series = []
                for position, controller in enumerate(controllers):
                    means = []
                    for value in values:
                        cell = [float(r[metric]) for r in group if r["controller"] == controller
                                and r["sweep"][key] == value and r.get(metric) is not None]  # type: ignore[index]  # fmt: skip
                        means.append(float(np.mean(cell)) if cell else np.nan)
                    if not np.all(np.isnan(means)):
                        color = _SERIES_COLORS[position % len(_SERIES_COLORS)]
                        series.append(
                            XYSeries(
                                display_name(controller),
                                np.array(values, dtype=float),
                                np.array(means),
                                color,
                            )
                        )
                        body.append(
                            [label, display_name(controller), *(cell_text(m) for m in means)]
                        )
                if series:
                    name = f"sweep_{key.replace('.', '_')}_{metric}_{feedback}.png"
                    positive = min(float(v) for v in values) > 0
                    spread = (
                        max(float(v) for v in values) / min(float(v) for v in values)
                        if positive
                        else 0
                    )
                    xy_plot(figures_dir / name, series, xlabel=key, ylabel=label,
                            title=f"{label} against {key} ({feedback})", log_x=spread >= 100)  # fmt: skip
                    figures.append(f"![{label} against {key}](figures/{name})")
            header = ["metric", "controller", *(f"{v:g}" for v in values)]
            lines += [f"### `{key}` ({feedback})", "", *table(header, body), *figures, ""]
    return lines


def guarantee_section(summaries: Sequence[GuaranteeSummary]) -> list[str]:
    """The guarantee checks of one state-feedback setting, one row per controller and bounds."""
    body = [
        [
            display_name(s.controller),
            "bounded" if s.constrained else "unbounded",
            f"{100 * s.clf_rate_mean:.1f}%",
            f"{100 * s.clf_rate_min:.1f}%",
            percent_text(s.slack_active_mean),
            str(s.fallbacks),
            f"{100 * s.saturation_mean:.1f}%",
            "—" if s.total_variation_mean is None else f"{s.total_variation_mean:.3g}",
            "—" if s.rms_delta_u_mean is None else f"{s.rms_delta_u_mean:.3g}",
            str(s.runs),
        ]
        for s in summaries
    ]
    header = ["controller", "bounds", "CLF condition (7) held: mean", "worst run"]
    header += ["CLF slack active: mean", "solver fallbacks (total)", "steps saturated: mean"]
    header += ["total variation of u", "RMS step of u", "runs"]
    return [
        "### Guarantee checks",
        "",
        *table(header, body),
        "How to read this: CLF condition (7) is evaluated on the true plant at every control "
        "step (share of steps it held: mean over runs and the worst run); the slack d > 0 "
        "marks steps where the filter relaxed the probabilistic CLF constraint (filters with "
        "a slack only). Input smoothness, mean over runs, in the input's unit: total variation "
        "sum |u_{k+1} - u_k| and RMS step (mean (u_{k+1} - u_k)^2)^(1/2).",
        "",
    ]


def bound_coverage_section(records: Sequence[Mapping[str, object]]) -> list[str]:
    """Empirical coverage of each robust controller's flat-input bound on the true plant, and
    how often the bound sat at its cap."""
    if not records:
        return []
    body = [
        [display_name(str(r["controller"])), str(r["state_feedback"]), cell_text(r["rollouts"]),
         percent_text(r["coverage"]), percent_text(r["worst_rollout"]), percent_text(r.get("at_cap")),
         percent_text(r["probability"])]
        for r in records
    ]  # fmt: skip
    return [
        "## Robust bounds on the true plant",
        "",
        "How to read this: the share of control steps at which the true flat input lay within "
        "the controller's bound c of its target v_des + v_rob (mean over rollouts and the worst "
        "rollout), against the probability the bound was computed for; and the share of steps "
        "at which no bound up to the cap c0 reached that probability, so that c was the cap "
        "(mean over rollouts). A bound at its cap covers because it is wide, not because the "
        "posterior is calibrated.",
        "",
        *table(
            [
                "controller",
                "feedback",
                "rollouts",
                "coverage: mean",
                "worst rollout",
                "c at the cap c0",
                "target probability",
            ],
            body,
        ),
    ]


def seed_count_note(rows: Sequence[Mapping[str, object]]) -> list[str]:
    """A line per controller that ran on fewer (training seed, noise seed) pairs than another."""
    pairs: dict[str, set[tuple[object, object]]] = {}
    for row in rows:
        if row["state_feedback"] == "ekf":
            pairs.setdefault(str(row["controller"]), set()).add(
                (row.get("training_seed"), row["seed"])
            )
    if not pairs:
        return []
    most = max(len(p) for p in pairs.values())
    notes = []
    for controller in controller_order(list(pairs)):
        count = len(pairs[controller])
        if count < most:
            training = len({t for t, _ in pairs[controller]})
            noise = len({s for _, s in pairs[controller]})
            notes.append(
                f"- {display_name(controller)} ran on {plural(count, 'seed pair')} "
                f"({plural(training, 'training seed')} x {plural(noise, 'noise seed')}), "
                f"the others on up to {most}: its cells average fewer runs (e.g. a timing-only "
                "entry)."
            )
    return ["Runs per controller (EKF in the loop):", "", *notes, ""] if notes else []


def timing_note(rows: Sequence[Mapping[str, object]], feedback: str) -> list[str]:
    """Which runs with ``feedback`` timed their decisions, when some did not
    (``evaluation.timed_rollouts: first_seeds``); nothing when every run was timed."""
    runs = [row for row in rows if row["state_feedback"] == feedback]
    timed = [row for row in runs if is_timed(row)]
    if len(timed) == len(runs):
        return []
    pairs = sorted(
        {(row.get("training_seed"), row["seed"]) for row in timed},
        key=lambda pair: (-1 if pair[0] is None else pair[0], pair[1]),
    )
    named = "; ".join(
        ("" if training is None else f"training seed {training}, ") + f"noise seed {noise}"
        for training, noise in pairs
    )
    return [
        f"Timed runs: {len(timed)} of {len(runs)} ({named or 'none'}; "
        "`evaluation.timed_rollouts: first_seeds`). The other runs were not timed: those of "
        "controllers that read the forward GP shared one batched posterior query per control "
        "step between the rollouts of a batch, so their decision time would not be one "
        "controller's latency.",
        "",
    ]
