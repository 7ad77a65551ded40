"""Tests of flatgp_torch.figures: PNG output and one-line errors on inconsistent data."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from flatgp_torch import figures


def test_figure_functions_reject_inconsistent_data(tmp_path: Path) -> None:
    bars = figures.BarSeries("SOCP", np.array([0.1, 0.2, 0.3]), None, "tab:red")
    with pytest.raises(ValueError, match=r"series 'SOCP': values shape \(3,\) != \(2,\) groups"):
        figures.grouped_bar_chart(tmp_path / "a.png", groups=["x", "y"], series=[bars], ylabel="e")
    whiskers = figures.BarSeries("SOCP", np.array([0.1, 0.2]), np.zeros((2, 3)), "tab:red")
    with pytest.raises(ValueError, match=r"errors shape \(2, 3\) != \(2, 2\)"):
        figures.grouped_bar_chart(
            tmp_path / "a.png", groups=["x", "y"], series=[whiskers], ylabel="e"
        )
    with pytest.raises(ValueError, match="lines: need at least one Line"):
        figures.line_plot(tmp_path / "b.png", lines=[], ylabel="u")
    one = figures.LinePanel([figures.Line("u", np.zeros(2), np.zeros(2), "k")], "u")
    with pytest.raises(ValueError, match="lines: need at least one Line in every panel"):
        figures.line_panels(tmp_path / "c.png", [one, figures.LinePanel([], "e")])
    with pytest.raises(ValueError, match="lines: need at least one Line"):
        figures.line_panels(tmp_path / "c.png", [])
    assert list(tmp_path.iterdir()) == []


def test_figures_are_png_and_tolerate_missing_bars_and_far_bounds(tmp_path: Path) -> None:
    bars = figures.BarSeries(
        "SOCP", np.array([0.1, np.nan]), np.array([[0.01, np.nan], [0.02, np.nan]]), ["r", "b"]
    )
    t = np.linspace(0.0, 1.0, 50)
    paths = [
        figures.grouped_bar_chart(
            tmp_path / "bars.png", groups=["x", "y"], series=[bars], ylabel="e", log_scale=True
        ),
        figures.line_plot(
            tmp_path / "lines.png",
            lines=[figures.Line("u", t, np.sin(t), "tab:red")],
            reference=figures.Line("ref", t, t, "black"),
            bounds=[-1.0, 100.0],
            ylabel="u",
        ),
    ]
    lines = [figures.Line("u", t, np.sin(t), "tab:red"), figures.Line("v", t, t, "tab:blue")]
    stacked = figures.line_panels(
        tmp_path / "panels.png",
        [figures.LinePanel(lines, "y"), figures.LinePanel(lines[:1], "u", bounds=(-1.0, 100.0))],
        title="three on one time axis",
    )
    single = imread(paths[1])
    assert imread(stacked).shape[0] > 1.5 * single.shape[0]  # two panels, one above the other
    paths.append(stacked)
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert imread(path).ndim == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bars.png", "lines.png", "panels.png"]


def test_many_series_get_a_legend_in_columns_that_fits_the_figure(tmp_path: Path) -> None:
    """31 labelled curves over three panels: the legend beside the last panel in three columns,
    every label once, and tight_layout still applies (it warns when a legend outgrows the figure)."""
    x = np.array([0.68, 0.95, 0.997])
    series = [figures.XYSeries(f"{k}/ekf", x, x - 0.01 * k, f"C{k % 10}") for k in range(30)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        path = figures.xy_panels(
            tmp_path / "panels.png",
            [("a", series), ("b", series), ("c", series)],
            xlabel="level",
            ylabel="coverage",
            diagonal=True,
        )
    single = figures.xy_plot(tmp_path / "one.png", series[:3], xlabel="level", ylabel="coverage")
    height, width = imread(path).shape[:2]
    assert imread(single).shape[0] == height and width > 2.5 * imread(single).shape[1]
    with pytest.raises(ValueError, match="each with at least one XYSeries"):
        figures.xy_panels(tmp_path / "x.png", [("a", series), ("b", [])], xlabel="", ylabel="")
    assert not (tmp_path / "x.png").exists()
