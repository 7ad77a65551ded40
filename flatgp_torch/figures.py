r"""PNG figures of the runs: grouped bar charts, time-series plots, GP posterior bands and paths
in the plane.

The functions take plain arrays and labels (no knowledge of result rows), draw with
matplotlib's object-oriented API on an Agg canvas (no ``pyplot``, no global backend switch,
safe in a headless run) and write each file atomically with :mod:`flatgp_torch.atomic`.

Example::

    >>> import numpy as np, tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "bars.png"
    >>> bars = [BarSeries("SOCP", np.array([0.1, 0.2]), None, "tab:red")]
    >>> path = grouped_bar_chart(out, groups=["w = 0.3", "w = 0.5"], series=bars, ylabel="error")
    >>> path.read_bytes()[:4] == b"\x89PNG"
    True
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from flatgp_torch.atomic import atomic_path

__all__ = [
    "BandPanel",
    "BarSeries",
    "Line",
    "LinePanel",
    "XYSeries",
    "band_panels",
    "grouped_bar_chart",
    "line_panels",
    "line_plot",
    "path_plot",
    "xy_panels",
    "xy_plot",
]

_DPI = 100


@dataclass(frozen=True)
class BarSeries:
    """One bar per group: heights ``values`` (NaN = no bar) with optional error whiskers.

    ``errors`` is ``None`` (no whiskers) or a ``(2, G)`` array of lower and upper lengths
    (NaN = no whisker for that bar); ``color`` is one colour or one per bar.
    """

    label: str
    values: np.ndarray
    errors: np.ndarray | None
    color: str | Sequence[str]


@dataclass(frozen=True)
class Line:
    """One curve of a time-series plot."""

    label: str
    t: np.ndarray
    y: np.ndarray
    color: str


#: Width of a tick label's character at the default font size [pt] (an upper estimate).
_TICK_CHARACTER_PT = 6.0
#: Legend entries per column of a legend beside the axes (more entries: more columns).
_LEGEND_ROWS = 12
#: Inches a figure widens by for each legend column beyond the first.
_LEGEND_COLUMN_WIDTH = 2.0


def _side_legend(fig: Figure, *axes: Any, beside: Any = None) -> None:
    """One legend of every label of ``axes`` (once each, the first axes' style) to the right of
    ``beside`` (default: the last of ``axes``), where it hides no curve, in columns of at most
    :data:`_LEGEND_ROWS` entries (so that it never outgrows the figure's height); the figure
    widens by :data:`_LEGEND_COLUMN_WIDTH` per extra column."""
    entries: dict[str, Any] = {}
    for ax in axes:
        handles, labels = ax.get_legend_handles_labels()
        for label, handle in zip(labels, handles, strict=True):
            entries.setdefault(label, handle)
    columns = max(1, math.ceil(len(entries) / _LEGEND_ROWS))
    (axes[-1] if beside is None else beside).legend(
        list(entries.values()), list(entries), fontsize="small", loc="upper left",
        bbox_to_anchor=(1.01, 1.0), ncol=columns,
    )  # fmt: skip
    width, height = fig.get_size_inches()
    fig.set_size_inches(width + _LEGEND_COLUMN_WIDTH * (columns - 1), height)


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=_DPI)
    return path


def grouped_bar_chart(
    path: Path,
    *,
    groups: Sequence[str],
    series: Sequence[BarSeries],
    ylabel: str,
    title: str = "",
    log_scale: bool = False,
) -> Path:
    """Draw ``len(series)`` side-by-side bars in each of ``len(groups)`` groups (legend if > 1)."""
    if not series:
        raise ValueError("series: need at least one BarSeries")
    num_groups = len(groups)
    for s in series:
        if s.values.shape != (num_groups,):
            raise ValueError(
                f"series {s.label!r}: values shape {s.values.shape} != ({num_groups},) groups"
            )
        if s.errors is not None and s.errors.shape != (2, num_groups):
            raise ValueError(
                f"series {s.label!r}: errors shape {s.errors.shape} != (2, {num_groups})"
            )
    width = 0.8 / len(series)
    centres = np.arange(num_groups, dtype=np.float64)
    group_width = max(1.1, 0.5 + 0.3 * len(series))  # inches, room for two-line labels
    fig_width = min(16.0, max(4.0, group_width * num_groups + 2.5))
    fig = Figure(figsize=(fig_width, 3.6))
    ax = fig.add_subplot()
    # wrap each line of a group's label to the width a group gets (tick labels never overlap)
    characters = max(6, int((fig_width - 2.5) / num_groups * 72 / _TICK_CHARACTER_PT))
    labels = [
        "\n".join(textwrap.fill(line, characters, break_long_words=False) for line in g.split("\n"))
        for g in groups
    ]
    for k, s in enumerate(series):
        x = centres - 0.4 + width * (k + 0.5)
        drawn = np.isfinite(s.values)
        yerr = None if s.errors is None else np.nan_to_num(s.errors[:, drawn], nan=0.0)
        color = (
            s.color
            if isinstance(s.color, str)
            else [c for c, d in zip(s.color, drawn, strict=True) if d]
        )
        ax.bar(
            x[drawn], s.values[drawn], width=width, color=color, label=s.label, yerr=yerr, capsize=3
        )
    ax.set_xticks(centres, labels)
    ax.set_ylabel(ylabel)
    if log_scale:
        ax.set_yscale("log")
    if title:
        ax.set_title(title)
    if len(series) > 1:
        _side_legend(fig, ax)
    ax.grid(axis="y", alpha=0.3, which="both")
    return _save(fig, path)


@dataclass(frozen=True)
class LinePanel:
    """One panel of :func:`line_panels`: ``lines`` over time, optionally a dashed ``reference``
    and horizontal ``bounds``."""

    lines: Sequence[Line]
    ylabel: str
    reference: Line | None = None
    bounds: Sequence[float] = ()


def line_plot(
    path: Path,
    *,
    lines: Sequence[Line],
    ylabel: str,
    reference: Line | None = None,
    bounds: Sequence[float] = (),
    title: str = "",
) -> Path:
    """Plot ``lines`` over time, optionally a dashed ``reference`` and horizontal ``bounds``
    (:func:`line_panels` of one panel)."""
    return line_panels(path, [LinePanel(lines, ylabel, reference, tuple(bounds))], title=title)


def line_panels(path: Path, panels: Sequence[LinePanel], *, title: str = "") -> Path:
    """The ``panels`` stacked on one time axis, one legend (every label once) beside them.

    A panel's y-range follows its curves: a bound far outside them (more than half their span
    away) is not drawn but named in the legend, so that small inputs stay readable. The legend
    sits to the right of the axes, where it hides no curve.
    """
    if not panels or any(not panel.lines for panel in panels):
        raise ValueError("lines: need at least one Line in every panel")
    fig = Figure(figsize=(9.0, 1.0 + 2.4 * len(panels)))
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, panel in zip(axes, panels, strict=True):
        _draw_lines(ax, panel)
    axes[-1].set_xlabel("t [s]")
    if title:
        axes[0].set_title(title)
    _side_legend(fig, *axes, beside=axes[0])
    return _save(fig, path)


def _draw_lines(ax: Any, panel: LinePanel) -> None:
    """One :class:`LinePanel` on ``ax`` (bounds off the curves' range named, not drawn)."""
    if panel.reference is not None:
        reference = panel.reference
        ax.plot(reference.t, reference.y, "--", color=reference.color, label=reference.label)
    for line in panel.lines:
        ax.plot(line.t, line.y, color=line.color, label=line.label, linewidth=1.2)
    values = np.concatenate([line.y for line in panel.lines])
    values = values[np.isfinite(values)]
    low, high = (float(values.min()), float(values.max())) if values.size else (0.0, 0.0)
    margin = 0.5 * max(high - low, 1e-9)
    shown = [b for b in panel.bounds if low - margin <= b <= high + margin]
    hidden = [b for b in panel.bounds if b not in shown]
    for k, bound in enumerate(shown):
        ax.axhline(bound, color="black", linestyle=":", label="input bound" if k == 0 else None)
    if hidden:
        names = ", ".join(f"{b:g}" for b in hidden)
        ax.plot([], [], color="black", linestyle=":", label=f"input bound {names} (off the axis)")
    ax.set_ylabel(panel.ylabel)
    ax.grid(alpha=0.3)


@dataclass(frozen=True)
class BandPanel:
    r"""One panel of :func:`band_panels`: a GP mean with its :math:`\pm` ``band`` against the truth."""

    title: str
    t: np.ndarray
    mean: np.ndarray
    band: np.ndarray
    nominal: np.ndarray
    truth: np.ndarray
    band_label: str


def band_panels(path: Path, panels: Sequence[BandPanel], *, ylabel: str) -> Path:
    """One panel per entry, stacked: mean +- band (shaded), the nominal model, the truth."""
    if not panels:
        raise ValueError("panels: need at least one BandPanel")
    fig = Figure(figsize=(7.0, 3.0 * len(panels)))
    for row, panel in enumerate(panels, start=1):
        ax = fig.add_subplot(len(panels), 1, row)
        ax.fill_between(
            panel.t,
            panel.mean - panel.band,
            panel.mean + panel.band,
            color="tab:red",
            alpha=0.25,
            label=panel.band_label,
        )
        ax.plot(panel.t, panel.mean, "-", color="tab:red", linewidth=0.8, label="GP mean")
        ax.plot(panel.t, panel.nominal, "--", color="tab:gray", linewidth=0.8, label="nominal")
        ax.plot(panel.t, panel.truth, "k-", linewidth=0.8, label="truth")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(ylabel)
        ax.set_title(panel.title)
        ax.legend(fontsize="small")
        ax.grid(alpha=0.3)
    return _save(fig, path)


@dataclass(frozen=True)
class XYSeries:
    """One curve of :func:`xy_plot`: markers at ``(x, y)`` joined by a line (NaN = gap)."""

    label: str
    x: np.ndarray
    y: np.ndarray
    color: str


def xy_plot(
    path: Path,
    series: Sequence[XYSeries],
    *,
    xlabel: str,
    ylabel: str,
    title: str = "",
    log_x: bool = False,
    diagonal: bool = False,
) -> Path:
    """Plot each series as markers and lines; ``diagonal`` draws the line ``y = x`` (dashed)."""
    return xy_panels(
        path, [("", series)], xlabel=xlabel, ylabel=ylabel, title=title, log_x=log_x,
        diagonal=diagonal,
    )  # fmt: skip


def xy_panels(
    path: Path,
    panels: Sequence[tuple[str, Sequence[XYSeries]]],
    *,
    xlabel: str,
    ylabel: str,
    title: str = "",
    log_x: bool = False,
    diagonal: bool = False,
) -> Path:
    """:func:`xy_plot` of each ``(panel title, series)`` side by side, on one y-axis; the legend
    (every label once, the first panel's style) beside the last panel."""
    if not panels or any(not series for _, series in panels):
        raise ValueError("panels: need at least one panel, each with at least one XYSeries")
    fig = Figure(figsize=(6.0 + 3.6 * (len(panels) - 1), 3.6))
    axes = fig.subplots(1, len(panels), sharey=True, squeeze=False)[0]
    for ax, (panel_title, series) in zip(axes, panels, strict=True):
        if diagonal:
            values = np.concatenate([s.x for s in series])
            low, high = float(np.nanmin(values)), float(np.nanmax(values))
            ax.plot([low, high], [low, high], "--", color="black", label="y = x")
        for s in series:
            ax.plot(s.x, s.y, "o-", color=s.color, label=s.label, linewidth=1.2, markersize=4)
        if log_x:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        if panel_title:
            ax.set_title(panel_title, fontsize="medium")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(ylabel)
    if title:
        fig.suptitle(title)
    _side_legend(fig, *axes)
    return _save(fig, path)


def path_plot(
    path: Path,
    paths: Sequence[XYSeries],
    *,
    reference: XYSeries,
    xlabel: str,
    ylabel: str,
    title: str = "",
) -> Path:
    """Curves in the plane at equal scale on both axes: the dashed ``reference`` and one line
    per entry of ``paths`` (no markers; the reference's start marked)."""
    if not paths:
        raise ValueError("paths: need at least one XYSeries")
    fig = Figure(figsize=(6.0, 5.4))
    ax = fig.add_subplot()
    ax.plot(reference.x, reference.y, "--", color=reference.color, label=reference.label)
    ax.plot(reference.x[:1], reference.y[:1], "o", color=reference.color, label="start")
    for series in paths:
        ax.plot(series.x, series.y, "-", color=series.color, label=series.label, linewidth=1.1)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    _side_legend(fig, ax)
    ax.grid(alpha=0.3)
    return _save(fig, path)
