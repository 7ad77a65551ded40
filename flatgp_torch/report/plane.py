r"""The report of a plant with several flat outputs or inputs (the planar quadrotor).

Rows of such a run carry the multi-output fields of :mod:`~flatgp_torch.report.results`; a
*scenario* is a reference kind at one :math:`\omega` (and amplitude), a *setting* a state
feedback and one per-input bound setting. Per setting ``report.md`` holds: the Euclidean
tracking error :math:`\mathrm{mean}_t \|y_t - y^{ref}_t\|_2` per scenario and controller (mean
and 95% interval over seeds, :func:`~flatgp_torch.report.statistics.nested_interval`), the mean
absolute error of each flat output, per-input statistics (mean and max :math:`|u_j|`, share of
steps on a bound, total variation), the violation rate of each flat-state chance constraint on
the true plant, the CLF condition rate, fallbacks and slack activity, and the time per control
step; then a 2-D path plot (reference against every controller) and one input plot per channel
of each scenario. The first section is the verdict per scenario: every ``socp`` entry against
the nominal LQR on the Euclidean error.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flatgp_torch.atomic import atomic_write_text
from flatgp_torch.figures import BarSeries, Line, XYSeries, grouped_bar_chart, line_plot, path_plot
from flatgp_torch.report.context import context_section, training_section, warnings_section
from flatgp_torch.report.evidence import timing_note
from flatgp_torch.report.labels import controller_order, display_name, format_seconds
from flatgp_torch.report.markdown import table
from flatgp_torch.report.results import STATE_FEEDBACK, ChannelBounds, is_timed
from flatgp_torch.report.statistics import SeedInterval, nested_interval

__all__ = ["PlaneTrace", "plane_verdicts", "scenario_of", "setting_text", "write_plane_report"]

#: A scenario of a multi-output row: (reference kind, amplitude, omega).
PlaneScenario = tuple[str, float, float]
_COLORS = ("tab:gray", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:blue")
_NOMINAL = "nominal_lqr"


@dataclass(frozen=True, eq=False)
class PlaneTrace:
    """Time series of one multi-output run: ``t (T,)``, ``y``/``y_ref`` ``(T, p)`` (the flat
    outputs), ``u (T, m)``; ``input_bounds`` one ``(u_min, u_max)`` or ``None`` per input."""

    controller: str
    reference: str
    omega: float
    amplitude: float
    seed: int
    state_feedback: str
    t: np.ndarray
    y: np.ndarray
    y_ref: np.ndarray
    u: np.ndarray
    input_bounds: ChannelBounds | None = None
    training_seed: int | None = None
    sweep: Mapping[str, object] | None = None

    def __post_init__(self) -> None:
        if self.state_feedback not in STATE_FEEDBACK:
            raise ValueError(f"PlaneTrace.state_feedback: got {self.state_feedback!r}")
        length = np.asarray(self.t).shape[0]
        for name, ndim in (("t", 1), ("y", 2), ("y_ref", 2), ("u", 2)):
            array = np.asarray(getattr(self, name), dtype=np.float64)
            if array.ndim != ndim or array.shape[0] != length:
                raise ValueError(f"PlaneTrace.{name}: shape {array.shape} for {length} times")
            object.__setattr__(self, name, array)
        if self.y.shape != self.y_ref.shape:
            raise ValueError(f"PlaneTrace: y {self.y.shape} and y_ref {self.y_ref.shape} differ")


def scenario_of(row: Mapping[str, Any]) -> PlaneScenario:
    """``(reference, amplitude, omega)`` of a row or trace mapping."""
    return (str(row["reference"]), float(row["amplitude"]), float(row["omega"]))


def _bounds_key(bounds: Any) -> tuple[Any, ...] | None:
    return None if bounds is None else tuple(None if b is None else tuple(b) for b in bounds)


def setting_text(bounds: tuple[Any, ...] | None) -> str:
    """``no input bounds`` or ``-0.262 <= u2 <= 0.262`` (the bounded channels)."""
    if bounds is None:
        return "no input bounds"
    parts = [
        f"{low:.3g} <= u{j + 1} <= {high:.3g}"
        for j, channel in enumerate(bounds)
        if channel is not None
        for low, high in [channel]
    ]
    return ", ".join(parts)


def _scenario_text(scenario: PlaneScenario) -> str:
    kind, amplitude, omega = scenario
    return f"{kind} (A = {amplitude:g}, omega = {omega:g})"


def _slug(*parts: object) -> str:
    """A file-name stem: letters, digits, ``-`` and ``.``, one ``_`` for every other run."""
    text = "_".join(str(part) for part in parts)
    return re.sub(r"[^A-Za-z0-9.-]+", "_", text).strip("_")


def _interval(value: SeedInterval) -> str:
    spread = f" ± {value.half_width:.3g}" if value.half_width is not None else ""
    return f"{value.mean:.4g}{spread}"


Setting = tuple[str, tuple[Any, ...] | None]


def _groups(
    rows: Sequence[Mapping[str, Any]],
) -> dict[Setting, dict[PlaneScenario, dict[str, list[Mapping[str, Any]]]]]:
    """Rows by setting (feedback, bounds), scenario and controller."""
    groups: dict[Setting, dict[PlaneScenario, dict[str, list[Mapping[str, Any]]]]] = {}
    for row in rows:
        setting = (row["state_feedback"], _bounds_key(row["input_bounds"]))
        cells = groups.setdefault(setting, {}).setdefault(scenario_of(row), {})
        cells.setdefault(row["controller"], []).append(row)
    order = sorted(groups, key=lambda k: (STATE_FEEDBACK.index(k[0]), k[1] is not None, str(k[1])))
    return {key: groups[key] for key in order}


def _mean_of(rows: Sequence[Mapping[str, Any]], key: str, index: int | None = None) -> float:
    values = [row[key] if index is None else row[key][index] for row in rows]
    return float(np.mean(values))


def plane_verdicts(
    rows: Sequence[Mapping[str, Any]], names: Mapping[str, str]
) -> list[tuple[Setting, PlaneScenario, str, float, float]]:
    """Per setting, scenario and ``socp`` entry (``names``: label -> controller name):
    ``(setting, scenario, label, its mean Euclidean error, the nominal LQR's)``."""
    found = []
    for setting, scenarios in _groups(rows).items():
        for scenario, cells in scenarios.items():
            if _NOMINAL not in cells:
                continue
            nominal = nested_interval(cells[_NOMINAL], "mean_abs_error").mean
            for label, group in cells.items():
                if names.get(label, label) == "socp":
                    error = nested_interval(group, "mean_abs_error").mean
                    found.append((setting, scenario, label, error, nominal))
    return found


def _verdict_section(rows: Sequence[Mapping[str, Any]], names: Mapping[str, str]) -> list[str]:
    body = [
        [
            feedback,
            setting_text(bounds),
            _scenario_text(scenario),
            display_name(label),
            f"{error:.4g}",
            f"{nominal:.4g}",
            f"{error / nominal:.3g}" if nominal > 0 else "—",
            "SOCP better" if error < nominal else "nominal LQR better",
        ]
        for (feedback, bounds), scenario, label, error, nominal in plane_verdicts(rows, names)
    ]
    if not body:
        return []
    better = sum(1 for cells in body if cells[-1] == "SOCP better")
    return [
        "## Verdict: SOCP filter vs nominal LQR",
        "",
        f"Mean Euclidean tracking error per scenario; the SOCP is better on {better} of "
        f"{len(body)} (setting, scenario, solver) cells.",
        "",
        *table(
            ["feedback", "bounds", "scenario", "SOCP entry", "SOCP error", "nominal LQR error",
             "ratio", "verdict"],
            body,
        ),
    ]  # fmt: skip


def _setting_tables(
    scenarios: Mapping[PlaneScenario, Mapping[str, list[Mapping[str, Any]]]],
    outputs: Sequence[str],
    constraints: Sequence[Mapping[str, Any]],
) -> list[str]:
    controllers = controller_order([c for cells in scenarios.values() for c in cells])
    by_controller = {
        c: [row for cells in scenarios.values() for row in cells.get(c, [])] for c in controllers
    }
    lines = ["### Euclidean tracking error mean ||y - y_ref||", ""]
    lines += table(
        ["scenario", *map(display_name, controllers)],
        [
            [_scenario_text(s), *(_interval(nested_interval(cells[c], "mean_abs_error"))
                                  if c in cells else "—" for c in controllers)]
            for s, cells in scenarios.items()
        ],
    )  # fmt: skip
    lines += ["### Mean absolute error of each flat output", ""]
    lines += table(
        ["scenario", "output", *map(display_name, controllers)],
        [
            [_scenario_text(s), name,
             *(f"{_mean_of(cells[c], 'output_mean_abs_errors', i):.4g}" if c in cells else "—"
               for c in controllers)]
            for s, cells in scenarios.items()
            for i, name in enumerate(outputs)
        ],
    )  # fmt: skip
    channels = len(next(iter(by_controller.values()))[0]["input_mean_abs"])
    lines += ["### Inputs per channel (mean over the scenarios)", ""]
    lines += table(
        ["controller", "input", "mean abs(u)", "max abs(u)", "on a bound", "total variation"],
        [
            [display_name(c), f"u{j + 1}", f"{_mean_of(group, 'input_mean_abs', j):.4g}",
             f"{max(row['input_max_abs'][j] for row in group):.4g}",
             f"{100 * _mean_of(group, 'input_saturation_rates', j):.1f}%",
             f"{_mean_of(group, 'input_total_variation', j):.4g}"]
            for c, group in by_controller.items()
            for j in range(channels)
        ],
    )  # fmt: skip
    if constraints:
        lines += [
            "### Flat-state chance constraints: violation rate on the true plant",
            "",
            "Share of control steps at which the true flat state violated a^T z <= b (mean "
            "over the scenarios, and the worst scenario); the filter asks for at most epsilon. "
            "Slack active: share of steps on which the filter's chance slack was positive (it "
            "could not hold the constraint with probability 1 - epsilon under the GP).",
            "",
        ]
        header = ["controller"]
        for k in constraints:
            name = f"a = {list(k['a'])}, b = {k['b']:g}, epsilon = {k['epsilon']:g}"
            header += [f"violated: {name}", "slack active"]
        body = []
        for c, group in by_controller.items():
            cells = [display_name(c)]
            for j in range(len(constraints)):
                worst = max(r["constraint_violation_rates"][j] for r in group)
                cells.append(
                    f"{100 * _mean_of(group, 'constraint_violation_rates', j):.2f}% (worst"
                    f" {100 * worst:.2f}%)"
                )
                slack = [r["constraint_slack_active_rates"] for r in group]
                active = None if any(s is None for s in slack) else np.mean([s[j] for s in slack])
                cells.append("—" if active is None else f"{100 * active:.1f}%")
            body.append(cells)
        lines += table(header, body)
    lines += ["### Guarantees and time per control step", ""]
    lines += table(
        ["controller", "CLF condition (mean)", "CLF condition (worst run)", "fallbacks",
         "slack active", "median step", "p99 step"],
        [
            [display_name(c), f"{100 * _mean_of(group, 'clf_condition_rate'):.1f}%",
             f"{100 * min(r['clf_condition_rate'] for r in group):.1f}%",
             str(sum(r["fallbacks"] for r in group)),
             "—" if group[0]["slack_active_rate"] is None
             else f"{100 * _mean_of(group, 'slack_active_rate'):.1f}%",
             *_step_times(group)]
            for c, group in by_controller.items()
        ],
    )  # fmt: skip
    return lines


def _timed(rows: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The rows that timed their decisions (``evaluation.timed_rollouts``)."""
    return [row for row in rows if is_timed(row)]


def _step_times(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Median of the run medians and worst run p99 of the timed rows, or "not timed"."""
    timed = _timed(rows)
    if not timed:
        return ["not timed", "not timed"]
    return [
        format_seconds(float(np.median([r["step_time_median_s"] for r in timed]))),
        format_seconds(max(r["step_time_p99_s"] for r in timed)),
    ]


def _time_figure(
    scenarios: Mapping[PlaneScenario, Mapping[str, list[Mapping[str, Any]]]], path: Path
) -> bool:
    """Bar chart of each controller's median step over its timed runs; ``False`` (no figure)
    when no run was timed."""
    controllers = controller_order([c for cells in scenarios.values() for c in cells])
    timed = {c: _timed([r for cells in scenarios.values() for r in cells.get(c, [])])
             for c in controllers}  # fmt: skip
    medians = {c: float(np.median([r["step_time_median_s"] for r in rows]))
               for c, rows in timed.items() if rows}  # fmt: skip
    if not medians:
        return False
    series = [
        BarSeries(
            display_name(c),
            np.array([value * 1e6]),
            None,
            _COLORS[controllers.index(c) % len(_COLORS)],
        )
        for c, value in medians.items()
    ]
    grouped_bar_chart(path, groups=["median step"], series=series, ylabel="time per step [us]")
    return True


def _trace_figures(
    traces: Sequence[PlaneTrace], setting: Setting, outputs: Sequence[str], figures: Path
) -> list[str]:
    feedback, bounds = setting
    chosen: dict[PlaneScenario, dict[str, PlaneTrace]] = {}
    for trace in sorted(traces, key=lambda t: t.seed):
        if trace.state_feedback != feedback or _bounds_key(trace.input_bounds) != bounds:
            continue
        scenario = (trace.reference, trace.amplitude, trace.omega)
        chosen.setdefault(scenario, {}).setdefault(trace.controller, trace)
    lines = []
    for scenario, runs in chosen.items():
        order = controller_order(list(runs))
        colors = {c: _COLORS[k % len(_COLORS)] for k, c in enumerate(order)}
        first = runs[order[0]]
        stem = _slug(feedback, setting_text(bounds), *scenario)
        path_plot(
            figures / f"path_{stem}.png",
            [XYSeries(display_name(c), runs[c].y[:, 0], runs[c].y[:, 1], colors[c]) for c in order],
            reference=XYSeries("reference", first.y_ref[:, 0], first.y_ref[:, 1], "black"),
            xlabel=f"{outputs[0]} [m]",
            ylabel=f"{outputs[1]} [m]" if len(outputs) > 1 else "",
            title=f"{_scenario_text(scenario)}, {setting_text(bounds)}",
        )
        images = [f"![path](figures/path_{stem}.png)"]
        for j in range(first.u.shape[1]):
            channel = None if first.input_bounds is None else first.input_bounds[j]
            line_plot(
                figures / f"input_{stem}_u{j + 1}.png",
                lines=[Line(display_name(c), runs[c].t, runs[c].u[:, j], colors[c]) for c in order],
                ylabel=f"u{j + 1}",
                bounds=() if channel is None else tuple(channel),
                title=f"input u{j + 1}: {_scenario_text(scenario)}",
            )
            images.append(f"![u{j + 1}](figures/input_{stem}_u{j + 1}.png)")
        lines += [f"#### {_scenario_text(scenario)} (seed {first.seed})", "", *images, ""]
    return lines


def write_plane_report(
    run_dir: Path,
    rows: Sequence[Mapping[str, Any]],
    traces: Sequence[PlaneTrace],
    context: Mapping[str, Any],
) -> Path:
    """Write ``report.md`` and ``figures/`` of validated multi-output ``rows`` (module docstring);
    ``context["multi_output"]`` names the flat outputs, the controllers and the constraints."""
    extra = context.get("multi_output") or {}
    outputs = list(
        extra.get("flat_outputs")
        or [f"y{i + 1}" for i in range(len(rows[0]["output_mean_abs_errors"]))]
    )
    names = dict(extra.get("controller_names") or {})
    constraints = list(extra.get("state_constraints") or [])  # fmt: skip
    figures = Path(run_dir) / "figures"
    lines = [
        "# Evaluation report: several flat outputs",
        "",
        f"Flat outputs {', '.join(outputs)}; tracking error is the Euclidean distance "
        "||y - y_ref|| on the true plant, averaged over the run.",
        "",
        *warnings_section(list(context.get("warnings", ()))),
        *_verdict_section(rows, names),
        *context_section({k: v for k, v in context.items() if k != "multi_output"}),
    ]
    training = context.get("training")
    if isinstance(training, Mapping) and training:
        lines += training_section(training)
    for setting, scenarios in _groups(rows).items():
        feedback, bounds = setting
        lines += [f"## state_feedback = {feedback}, {setting_text(bounds)}", ""]
        lines += _setting_tables(scenarios, outputs, constraints)
        setting_rows = [
            row for cells in scenarios.values() for runs in cells.values() for row in runs
        ]
        lines += timing_note(setting_rows, feedback)
        stem = _slug("time", feedback, setting_text(bounds))
        if _time_figure(scenarios, figures / f"{stem}.png"):
            lines += [f"![time per step](figures/{stem}.png)", ""]
        lines += _trace_figures(traces, setting, outputs, figures)
    return atomic_write_text(Path(run_dir) / "report.md", "\n".join(lines))
