r"""The evaluation report: ``report.md`` and its figures, rebuilt from result rows and traces.

Per state-feedback setting the report shows Figure 2 of the paper -- (a) and (b) the mean
tracking error per scenario and controller without and with input bounds, next to (b) how often
the input lay on a bound, (c) the time per control step -- then the paper's claims measured
(:mod:`flatgp_torch.report.claims`), the guarantee checks, and tracking / input plots of one run per
controller and scenario. The statistics are those of :mod:`flatgp_torch.report.statistics`.

The results-file API (:data:`ROW_KEYS`, :func:`validate_rows`, :func:`write_results`,
:func:`read_results`) lives in :mod:`flatgp_torch.report.results`; :mod:`flatgp_torch.report`
re-exports both.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flatgp_torch.atomic import atomic_write_text
from flatgp_torch.figures import BarSeries, Line, LinePanel, grouped_bar_chart, line_panels
from flatgp_torch.report.claims import Claim, claims, verdict_table
from flatgp_torch.report.context import context_section, training_section, warnings_section
from flatgp_torch.report.evidence import (
    bound_coverage_section,
    calibration_section,
    guarantee_section,
    learned_model_section,
    seed_count_note,
    sweep_section,
    timing_note,
)
from flatgp_torch.report.inverse_gp import inverse_gp_section
from flatgp_torch.report.labels import (
    bounds_sort_key,
    bounds_text,
    controller_order,
    display_name,
    format_seconds,
    scenario_text,
)
from flatgp_torch.report.markdown import table as markdown_table
from flatgp_torch.report.plane import PlaneTrace, write_plane_report
from flatgp_torch.report.results import (
    STATE_FEEDBACK,
    Bounds,
    Scenario,
    ValidatedRows,
    check_bounds,
    validated,
)
from flatgp_torch.report.statistics import (
    ErrorTable,
    SeedInterval,
    TimeSummary,
    error_tables,
    guarantee_summaries,
    interval_unit,
    time_summaries,
)

__all__ = ["Trace", "format_interval", "write_report"]

_COLORS = {
    "nominal_lqr": "tab:gray",
    "closed_form": "tab:orange",
    "constrained_qp": "tab:green",
    "robust_lqr": "tab:blue",
    "socp": "tab:red",
}
_EXTRA_COLORS = ("tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
_FEEDBACK_TITLES = {
    "ekf": "Sensors and EKF in the loop (state_feedback = ekf)",
    "true": "True flat state, the paper's setting (state_feedback = true)",
}


@dataclass(frozen=True, eq=False)
class Trace:
    """Time series of one closed-loop run, for the tracking and input plots.

    ``t``, ``y`` (plant output), ``y_ref`` and ``u`` (applied input) are 1-D arrays of one
    length, stored as float64; ``u_min``/``u_max`` are the input bounds (``None``: unbounded).
    """

    controller: str
    constrained: bool
    omega: float
    amplitude: float
    seed: int
    state_feedback: str
    t: np.ndarray
    y: np.ndarray
    y_ref: np.ndarray
    u: np.ndarray
    u_min: float | None = None
    u_max: float | None = None
    training_seed: int | None = None
    sweep: Mapping[str, object] | None = None

    def __post_init__(self) -> None:
        if self.state_feedback not in STATE_FEEDBACK:
            raise ValueError(
                f"Trace.state_feedback: expected 'ekf' or 'true', got {self.state_feedback!r}"
            )
        check_bounds("Trace", self.constrained, self.u_min, self.u_max)
        length = None
        for name in ("t", "y", "y_ref", "u"):
            array = np.asarray(getattr(self, name), dtype=np.float64)
            if array.ndim != 1:
                raise ValueError(f"Trace.{name}: expected a 1-D array, got shape {array.shape}")
            if length is not None and array.shape[0] != length:
                raise ValueError(f"Trace.{name}: length {array.shape[0]} != len(t) = {length}")
            length = array.shape[0]
            object.__setattr__(self, name, array)

    @property
    def bounds(self) -> Bounds | None:
        return (self.u_min, self.u_max) if self.constrained else None


def format_interval(interval: SeedInterval) -> str:
    """``mean ± half-width`` (4 and 2 significant digits), or the mean alone when n = 1."""
    if interval.half_width is None:
        return f"{interval.mean:.4g}"
    return f"{interval.mean:.4g} ± {interval.half_width:.2g}"


def _slug(bounds: Bounds | None) -> str:
    if bounds is None:
        return "unbounded"
    return "u" + "_".join("inf" if b is None else f"{b:g}" for b in bounds)


def _color(controller: str, order: Sequence[str]) -> str:
    if controller in _COLORS:
        return _COLORS[controller]
    extras = [name for name in order if name not in _COLORS]
    return _EXTRA_COLORS[extras.index(controller) % len(_EXTRA_COLORS)]


def _setting_label(constrained: bool) -> str:
    return "bounded" if constrained else "unbounded"


def _interval_note(ns: Sequence[int], unit: str) -> str:
    counts = sorted(set(ns))
    seeds = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
    nested = " (each the mean over its noise seeds)" if unit == "training seeds" else ""
    note = (
        f"How to read this: each cell is the mean over {unit}{nested} ± the half-width of the "
        f"two-sided 95% Student-t interval over them (n = {seeds}"
        f" {'seed' if counts == [1] else 'seeds'} per cell); errors in the "
        "flat output's unit, lower is better."
    )
    if counts[0] == 1:
        note += " A cell from a single seed (n = 1) has no interval and shows the mean alone."
    return note


def _scenario_rows(table: ErrorTable, text: Callable[[Scenario, str], str]) -> list[list[str]]:
    """One row per scenario: its name, then ``text(scenario, controller)`` per controller (``—``
    where the controller did not run)."""
    return [
        [scenario_text(s)]
        + [text(s, c) if (s, c) in table.cells else "—" for c in table.controllers]
        for s in table.scenarios
    ]


def _saturation_note(table: ErrorTable) -> list[str]:
    """How often the input bounds of panel (b) were active, per scenario and controller."""
    if not table.bounds_ever_active:
        return [
            "Bounds never active: saturation rate 0 in every run (no control step had its input "
            "on a bound), which is why this table can repeat panel (a).",
            "",
        ]
    body = _scenario_rows(table, lambda s, c: f"{100 * table.saturation[s, c]:.1f}%")
    return [
        "Share of control steps with the input on a bound (saturation rate, mean over seeds):",
        "",
        *markdown_table(["scenario", *map(display_name, table.controllers)], body),
    ]


def _error_section(table: ErrorTable, figures_dir: Path, unit: str, input_unit: str) -> list[str]:
    panel = "a" if table.bounds is None else "b"
    body = _scenario_rows(table, lambda s, c: format_interval(table.cells[s, c]))
    body.append(["average over scenarios"] + [f"{table.average(c):.4g}" for c in table.controllers])
    series = []
    for controller in table.controllers:
        cells = [table.cells.get((s, controller)) for s in table.scenarios]
        means = np.array([math.nan if c is None else c.mean for c in cells])
        half = np.array(
            [math.nan if c is None or c.half_width is None else c.half_width for c in cells]
        )
        color = _color(controller, table.controllers)
        series.append(BarSeries(display_name(controller), means, np.vstack([half, half]), color))
    name = f"fig2{panel}_error_{table.state_feedback}_{_slug(table.bounds)}.png"
    grouped_bar_chart(
        figures_dir / name,
        groups=[f"A = {a:g}\nω = {w:g}" for a, w in table.scenarios],
        series=series,
        ylabel="mean |y - y_ref|",
        title=f"Figure 2 ({panel}): {bounds_text(table.bounds, input_unit)} ({table.state_feedback})",
    )
    return [
        f"### Figure 2 ({panel}): mean absolute tracking error, "
        f"{bounds_text(table.bounds, input_unit)}",
        "",
        *markdown_table(["scenario", *map(display_name, table.controllers)], body),
        _interval_note([cell.n for cell in table.cells.values()], unit),
        "",
        *([] if table.bounds is None else _saturation_note(table)),
        f"![Figure 2 ({panel})](figures/{name})",
        "",
    ]


def _time_section(
    summaries: Sequence[TimeSummary], note: Sequence[str], feedback: str, figures_dir: Path
) -> list[str]:
    heading = ["### Figure 2 (c): computation time per control step", ""]
    if not summaries:
        return [*heading, *note] if note else []
    body = []
    for s in summaries:
        interval = format_seconds(s.seed_mean.mean)
        if s.seed_mean.half_width is not None:
            interval += f" ± {format_seconds(s.seed_mean.half_width)}"
        body.append(
            [
                display_name(s.controller),
                _setting_label(s.constrained),
                f"{format_seconds(s.mean_s)} ± {format_seconds(s.std_s)}",
                interval,
                format_seconds(s.median_s),
                format_seconds(s.p99_s),
                str(s.runs),
            ]
        )
    medians = np.array([s.median_s for s in summaries])
    whiskers = np.vstack(
        [
            medians - [s.median_p10_s for s in summaries],
            [s.median_p90_s for s in summaries] - medians,
        ]
    )
    order = controller_order([s.controller for s in summaries])
    name = f"fig2c_time_{feedback}.png"
    grouped_bar_chart(
        figures_dir / name,
        groups=[
            f"{display_name(s.controller)}\n{_setting_label(s.constrained)}" for s in summaries
        ],
        series=[
            BarSeries(
                "median over runs, p10-p90 of the run medians",
                medians,
                whiskers,
                [_color(s.controller, order) for s in summaries],
            )
        ],
        ylabel="time per step [s], median (p10-p90)",
        title=f"Figure 2 (c): computation time ({feedback})",
        log_scale=True,
    )
    header = ["controller", "bounds", "mean ± std per step", "mean over seeds (95% interval)"]
    return [
        *heading,
        *markdown_table([*header, "median of run medians", "worst run p99", "runs"], body),
        *note,
        "How to read this: wall-clock time of the controller's decision per control step on "
        "this machine. Mean and std pool every step of every timed run (runs of equal length); the "
        "interval is over the per-seed mean step times (none when n = 1). The chart shows the "
        "median over runs of each run's median step, whiskers from the 10th to the 90th "
        "percentile of the run medians.",
        "",
        f"![Figure 2 (c)](figures/{name})",
        "",
    ]


def _claims_section(measured: Sequence[Claim]) -> list[str]:
    return [
        "### The paper's claims, measured",
        "",
        *(f"- **{c.topic}**: {c.measured} (paper: {c.paper})" for c in measured),
        "",
    ]


def _curves(
    chosen: Sequence[Trace], order: Sequence[str], values: Callable[[Trace], np.ndarray]
) -> list[Line]:
    """One curve of ``values`` per trace, in report order and colours."""
    return [
        Line(display_name(tr.controller), tr.t, values(tr), _color(tr.controller, order))
        for tr in chosen
    ]


def _trace_section(
    traces: Sequence[Trace], feedback: str, figures_dir: Path, input_unit: str
) -> list[str]:
    scenarios: dict[tuple[object, ...], dict[str, Trace]] = {}
    for trace in sorted(traces, key=lambda tr: (tr.training_seed or 0, tr.seed), reverse=True):
        key = (trace.bounds, trace.amplitude, trace.omega)
        scenarios.setdefault(key, {})[trace.controller] = trace  # keeps the lowest seeds
    if not scenarios:
        return []
    body = []
    for bounds, amplitude, omega in sorted(
        scenarios, key=lambda k: (bounds_sort_key(k[0]), k[1], k[2])
    ):
        by_controller = scenarios[bounds, amplitude, omega]
        order = controller_order(list(by_controller))
        chosen = [by_controller[c] for c in order]
        stem = f"{feedback}_{_slug(bounds)}_A{amplitude:g}_w{omega:g}"
        title = f"A = {amplitude:g}, ω = {omega:g}, {bounds_text(bounds, input_unit)} ({feedback})"
        first = chosen[0]

        line_panels(
            figures_dir / f"trace_{stem}.png",
            [
                LinePanel(
                    _curves(chosen, order, lambda tr: tr.y),
                    "y",
                    Line("y_ref", first.t, first.y_ref, "black"),
                ),
                LinePanel(_curves(chosen, order, lambda tr: tr.y - tr.y_ref), "y - y_ref"),
                LinePanel(
                    _curves(chosen, order, lambda tr: tr.u),
                    f"u [{input_unit}]" if input_unit else "u",
                    bounds=[b for b in bounds or () if b is not None],
                ),
            ],
            title=title,
        )
        seeds = ", ".join(
            f"{display_name(tr.controller)} {tr.seed}"
            + ("" if tr.training_seed is None else f" (training {tr.training_seed})")
            for tr in chosen
        )
        body.append(
            [
                f"{scenario_text((amplitude, omega))}, {bounds_text(bounds, input_unit)}",
                f"[y, y - y_ref, u](figures/trace_{stem}.png)",
                seeds,
            ]
        )
    return [
        "### Tracking and input plots",
        "",
        *markdown_table(["scenario", "plot", "seed shown"], body),
    ]


def _input_unit(context: Mapping[str, object]) -> str:
    """The unit of a single-input plant's input, ``context["input_units"]`` (``""`` if absent)."""
    units = context.get("input_units")
    if isinstance(units, (list, tuple)) and len(units) == 1 and isinstance(units[0], str):
        return units[0]
    return ""


def write_report(
    run_dir: Path, rows: list[dict], traces: list[Trace] | list[PlaneTrace], context: dict
) -> Path:
    """Write ``run_dir/report.md`` and ``run_dir/figures/*.png``; return the report's path.

    The report holds, per state-feedback setting present in ``rows``: Figure 2 (a) and (b) as
    tables of mean tracking error with 95% intervals over seeds and as bar charts (each (b)
    with its saturation rates per scenario and controller, or the note that its bounds were
    never active), Figure 2 (c)
    (time per step, log axis, std whiskers), the paper's claims restated as measured numbers,
    the guarantee checks, and tracking / input plots of ``traces`` (lowest seed per controller
    and scenario). ``context`` (run metadata; ``context["training"]`` a training summary with
    held-out bound coverage; ``context["warnings"]`` lines shown first; ``context["input_units"]``
    the plant's input units, shown with every bound) is rendered as far as it goes. Every file is
    written atomically, the figures before the report. Rows of several flat outputs (all with a
    ``reference``) and their :class:`~flatgp_torch.report.plane.PlaneTrace` s get the report of
    :mod:`flatgp_torch.report.plane` instead.
    """
    clean = validated(rows)
    if not clean:
        raise ValueError("rows: no result rows to report")
    if not isinstance(context, Mapping):
        raise TypeError(f"context: expected a dict, got {type(context).__name__}")
    if all(row["reference"] is not None for row in clean):
        for index, trace in enumerate(traces):
            if not isinstance(trace, PlaneTrace):
                raise TypeError(
                    f"traces[{index}]: expected a PlaneTrace, got {type(trace).__name__}"
                )
        return write_plane_report(run_dir, clean, traces, context)
    for index, trace in enumerate(traces):
        if not isinstance(trace, Trace):
            raise TypeError(f"traces[{index}]: expected a Trace, got {type(trace).__name__}")
    run_dir = Path(run_dir)
    figures_dir = run_dir / "figures"
    lines = [
        "# Evaluation report",
        "",
        "Figure 2 of Greeff, Hall and Schoellig, *Learning a Stability Filter for Uncertain "
        "Differentially Flat Systems using Gaussian Processes* (CDC 2021), rebuilt from this "
        "run's `results.json`. Tracking error: the run's mean of |y - y_ref| on the true plant.",
        "",
        *warnings_section(list(context.get("warnings", ()))),
        *context_section(context),
    ]
    training = context.get("training")
    if isinstance(training, Mapping) and training:
        lines += training_section(training)
    summaries = context.get("posterior_summaries")
    if isinstance(summaries, Mapping):
        lines += learned_model_section(summaries)
    calibration = context.get("calibration")
    if isinstance(calibration, Mapping):
        lines += calibration_section(calibration, figures_dir)
    lines += bound_coverage_section(context.get("bound_coverage") or [])
    if isinstance(summaries, Mapping):
        lines += inverse_gp_section(summaries)
    headline = ValidatedRows(row for row in clean if row["sweep"] in (None, clean[0]["sweep"]))
    if len(headline) < len(clean):
        point = ", ".join(f"{k} = {v}" for k, v in clean[0]["sweep"].items())
        lines += [f"The tables below are those of the first sweep point ({point}); the sweep "
                  "is summarised in its own section at the end.", ""]  # fmt: skip
    unit = interval_unit(headline)
    input_unit = _input_unit(context)
    lines += seed_count_note(headline)
    settings = [f for f in STATE_FEEDBACK if any(row["state_feedback"] == f for row in headline)]
    measured = {f: claims(headline, f, input_unit) for f in settings}
    lines += [
        "## The paper's claims: verdicts",
        "",
        f"How to read this: every number is computed from the cells of the tables below (each "
        f"the mean over {unit}); a verdict's reason states the comparison it rests on.",
        "",
        *verdict_table({f"{f} feedback": measured[f] for f in settings}),
    ]
    tables = error_tables(headline)
    for feedback in STATE_FEEDBACK:
        if not any(row["state_feedback"] == feedback for row in headline):
            continue
        lines += [f"## {_FEEDBACK_TITLES[feedback]}", ""]
        for table in tables:
            if table.state_feedback == feedback:
                lines += _error_section(table, figures_dir, unit, input_unit)
        lines += _time_section(
            time_summaries(headline, feedback),
            timing_note(headline, feedback),
            feedback,
            figures_dir,
        )
        lines += _claims_section(measured[feedback])
        lines += guarantee_section(guarantee_summaries(headline, feedback))
        lines += _trace_section(
            [
                t
                for t in traces
                if t.state_feedback == feedback and t.sweep in (None, clean[0]["sweep"])
            ],
            feedback,
            figures_dir,
            input_unit,
        )
    lines += sweep_section(clean, figures_dir)
    return atomic_write_text(run_dir / "report.md", "\n".join(lines))
