"""Tests of flatgp_torch.report: traces, report.md (Figure 2 tables, notes, context) and figures.

Expected numbers are computed here from the synthetic inputs with scipy / numpy directly
(``scipy.stats.t.interval``, means of the synthetic values), never from the module's own output.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from flatgp_torch import report
from flatgp_torch.report.results import STEP_TIME_KEYS
from flatgp_torch.report.statistics import SeedInterval
from tests.helpers.result_rows import (
    BASE_ERROR,
    OMEGAS,
    SEEDS,
    expected_interval,
    make_row,
    seed_error,
    seed_saturation,
    synthetic_rows,
)


def synthetic_traces(state_feedback: str = "true") -> list[report.Trace]:
    t = np.linspace(0.0, 2.0, 201)
    traces = []
    for bounded, controller in (
        (False, "socp"),
        (False, "robust_lqr"),
        (True, "socp"),
        (True, "constrained_qp"),
    ):
        for seed in (1, 0):
            traces.append(
                report.Trace(
                    controller=controller,
                    constrained=bounded,
                    omega=0.3,
                    amplitude=0.2,
                    seed=seed,
                    state_feedback=state_feedback,
                    t=t,
                    y=0.2 * t * np.sin(0.3 * t) + 0.01 * seed,
                    y_ref=0.2 * t * np.sin(0.3 * t),
                    u=20.0 * np.sin(3.0 * t),
                    u_min=-15.0 if bounded else None,
                    u_max=15.0 if bounded else None,
                )
            )
    return traces


@pytest.fixture(scope="module")
def written_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    run_dir = tmp_path_factory.mktemp("run")
    rows = synthetic_rows("true") + synthetic_rows("ekf", seeds=(0,))
    context = {
        "config": "quadrotor_1d",
        "system": "quadrotor_1d",
        "git_rev": "0123abc",
        "timings": {"train_s": 12.5, "evaluate_s": 40.25},
        "solver_timing": [
            {"method": "exact", "median_s": 1.4e-5},
            {"method": "clarabel", "median_s": 1.2e-3},
        ],
        "training": {"N": 250, "heldout": {"rmse": 0.31, "coverage": 0.9375}, "beta_half": 2.0},
    }
    path = report.write_report(
        run_dir, rows, synthetic_traces("true") + synthetic_traces("ekf"), context
    )
    return run_dir, path.read_text(encoding="utf-8")


def section(markdown: str, state_feedback: str) -> str:
    """The part of report.md under the heading of one state-feedback setting."""
    parts = re.split(r"^## ", markdown, flags=re.MULTILINE)
    (match,) = [p for p in parts if f"(state_feedback = {state_feedback})" in p.splitlines()[0]]
    return match


def panel(section_text: str, letter: str) -> str:
    """The Figure 2 panel ``letter`` of one section, up to the next ``###`` heading."""
    parts = re.split(r"^### ", section_text, flags=re.MULTILINE)
    (match,) = [p for p in parts if p.startswith(f"Figure 2 ({letter})")]
    return match


def test_trace_validates_shapes() -> None:
    t = np.linspace(0.0, 1.0, 11)
    trace = report.Trace("socp", False, 0.3, 0.2, 0, "ekf", t, t, t, t.astype(np.float32))
    assert trace.u.dtype == np.float64 and trace.bounds is None
    with pytest.raises(ValueError, match=r"Trace.y_ref: length 10 != len\(t\) = 11"):
        report.Trace("socp", False, 0.3, 0.2, 0, "ekf", t, t, t[:-1], t)
    with pytest.raises(ValueError, match=r"Trace.y: expected a 1-D array"):
        report.Trace("socp", False, 0.3, 0.2, 0, "ekf", t, t[None], t, t)
    with pytest.raises(ValueError, match="Trace: constrained is True but u_min and u_max"):
        report.Trace("socp", True, 0.3, 0.2, 0, "ekf", t, t, t, t)
    with pytest.raises(ValueError, match=r"Trace\.state_feedback"):
        report.Trace("socp", False, 0.3, 0.2, 0, "gps", t, t, t, t)


def test_format_interval() -> None:
    assert report.format_interval(SeedInterval(0.012345, 0.0045678, 3)) == "0.01235 ± 0.0046"
    assert report.format_interval(SeedInterval(0.012345, None, 1)) == "0.01235"


# ----------------------------------------------------------------------------- report.md


def test_report_tables_hold_means_and_half_widths(written_report: tuple[Path, str]) -> None:
    _, markdown = written_report
    paper_setting = section(markdown, "true")
    for bounded in (False, True):
        controllers = [c for (b, c, w) in BASE_ERROR if b == bounded and w == 0.3]
        for omega in OMEGAS:
            cells = []
            for controller in controllers:
                mean, half_width = expected_interval(
                    [seed_error(bounded, controller, omega, s) for s in SEEDS]
                )
                cells.append(f"{mean:.4g} ± {half_width:.2g}")
            assert f"| A = 0.2, omega = {omega:g} | " + " | ".join(cells) + " |" in paper_setting
    assert (
        "| scenario | nominal LQR | closed form | robust LQR | SOCP | SOCP (cvxpy) |"
        in paper_setting
    )
    assert "(n = 3 seeds per cell)" in paper_setting
    assert "-15 <= u <= 15" in paper_setting


def test_report_single_seed_section_says_no_interval(written_report: tuple[Path, str]) -> None:
    _, markdown = written_report
    ekf = section(markdown, "ekf")
    assert "(n = 1 seed per cell)" in ekf
    assert "A cell from a single seed (n = 1) has no interval" in ekf
    assert f"| A = 0.2, omega = 0.9 | {seed_error(False, 'nominal_lqr', 0.9, 0):.4g} |" in ekf


def test_report_renders_context_and_coverage(written_report: tuple[Path, str]) -> None:
    _, markdown = written_report
    assert "| git_rev | 0123abc |" in markdown
    assert "| evaluate_s | 40.25 |" in markdown
    assert "| clarabel | 0.0012 |" in markdown
    calibrated = f"{100 * math.erf(2 / math.sqrt(2)):.1f}%"
    assert "| posterior (targets) | beta^(1/2) | heldout | calibrated |" in markdown
    assert f"| main | 2 | 93.8% | {calibrated} |" in markdown
    assert "robust LQR time / SOCP (cvxpy) time**: 8x" in section(markdown, "true")
    assert "## The paper's claims: verdicts" in markdown


def test_figures_exist_and_are_png(written_report: tuple[Path, str]) -> None:
    run_dir, markdown = written_report
    linked = set(re.findall(r"\(figures/([^)]+\.png)\)", markdown))
    on_disk = {p.name for p in (run_dir / "figures").iterdir()}
    assert linked == on_disk  # every figure is linked and no temporary file is left behind
    expected = {
        "fig2a_error_true_unbounded.png",
        "fig2b_error_true_u-15_15.png",
        "fig2c_time_true.png",
        "trace_true_unbounded_A0.2_w0.3.png",
        "trace_true_u-15_15_A0.2_w0.3.png",
        "fig2c_time_ekf.png",
    }
    assert expected <= on_disk
    for name in on_disk:
        data = (run_dir / "figures" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        image = imread(run_dir / "figures" / name)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
    assert "| SOCP 0, robust LQR 0 |" not in markdown  # controllers appear in display order
    assert "| robust LQR 0, SOCP 0 |" in markdown  # lowest seed shown


def test_report_with_minimal_context(tmp_path: Path) -> None:
    rows = [make_row(controller="socp"), make_row(controller="nominal_lqr")]
    path = report.write_report(tmp_path, rows, [], {})
    markdown = path.read_text()
    assert "## True flat state" in markdown and "## Sensors" not in markdown
    assert "Learned model" not in markdown
    assert "not measured (needs rows of robust_lqr and socp_clarabel)" in markdown
    assert "SOCP vs robust LQR, no input bounds**: not measured (needs nonzero errors" in markdown


def test_write_report_rejects_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="rows: no result rows"):
        report.write_report(tmp_path, [], [], {})
    with pytest.raises(TypeError, match=r"traces\[0\]: expected a Trace"):
        report.write_report(tmp_path, [make_row()], [{"controller": "socp"}], {})
    with pytest.raises(TypeError, match="context: expected a dict"):
        report.write_report(tmp_path, [make_row()], [], None)
    assert list(tmp_path.iterdir()) == []


def test_bounded_panel_states_saturation_per_scenario_and_controller(
    written_report: tuple[Path, str],
) -> None:
    _, markdown = written_report
    bounded = panel(section(markdown, "true"), "b")
    controllers = [c for (b, c, w) in BASE_ERROR if b and w == OMEGAS[0]]
    assert "saturation rate, mean over seeds" in bounded
    assert "Bounds never active" not in bounded
    for omega in OMEGAS:
        cells = [
            f"{100 * np.mean([seed_saturation(True, c, omega, s) for s in SEEDS]):.1f}%"
            for c in controllers
        ]
        assert f"| A = 0.2, omega = {omega:g} | " + " | ".join(cells) + " |" in bounded
    unbounded = panel(section(markdown, "true"), "a")
    assert "saturation" not in unbounded and "Bounds never active" not in unbounded


def test_bounds_never_active_are_stated_next_to_panel_b(tmp_path: Path) -> None:
    bounds = {"constrained": True, "u_min": -15.0, "u_max": 15.0}
    rows = [
        make_row(controller=controller, omega=omega, mean_abs_error=error, **setting)
        for setting in ({}, bounds)
        for controller, error in (("socp", 0.01), ("robust_lqr", 0.03))
        for omega in OMEGAS
    ]
    markdown = report.write_report(tmp_path, rows, [], {}).read_text(encoding="utf-8")
    bounded = panel(markdown, "b")
    assert "Bounds never active: saturation rate 0 in every run" in bounded
    assert "saturation rate, mean over seeds" not in bounded
    assert "Bounds never active" not in panel(markdown, "a")
    # The note sits with its table: after the interval note, before the panel's figure.
    note = bounded.index("Bounds never active")
    assert (
        bounded.index("How to read this: each cell is the mean over noise seeds")
        < note
        < bounded.index("![Figure 2 (b)]")
    )


def test_bounds_are_shown_in_the_input_unit_with_degrees(tmp_path: Path) -> None:
    limit = math.radians(15.0)
    bounds = {"constrained": True, "u_min": -limit, "u_max": limit}
    rows = [
        make_row(controller=controller, omega=omega, mean_abs_error=error, **setting)
        for setting in ({}, bounds)
        for controller, error in (("socp", 0.01), ("constrained_qp", 0.03))
        for omega in OMEGAS
    ]
    context = {"input_units": ["rad"]}
    markdown = report.write_report(tmp_path, rows, [], context).read_text(encoding="utf-8")
    text = f"{-limit:g} <= u <= {limit:g} rad (-15 to 15 deg)"
    assert f"### Figure 2 (b): mean absolute tracking error, {text}" in markdown
    assert f"SOCP vs constrained QP, {text}" in markdown  # the verdict table's topic
    unitless = report.write_report(tmp_path / "plain", rows, [], {}).read_text(encoding="utf-8")
    assert "deg" not in unitless


def test_warnings_come_first_and_only_when_there_are_some(tmp_path: Path) -> None:
    rows = synthetic_rows("true")
    warned = ["GP worse than the nominal model on held_out: RMSE 2.06 vs nominal 0.17"]
    text = report.write_report(tmp_path / "a", rows, [], {"warnings": warned}).read_text()
    assert f"## Warnings\n\n- {warned[0]}\n" in text
    assert text.index("## Warnings") < text.index("## Run")
    assert "| warnings |" not in text  # not repeated as a context item
    plain = report.write_report(tmp_path / "b", rows, [], {"warnings": []}).read_text()
    assert "## Warnings" not in plain


def test_the_time_section_names_the_timed_runs(tmp_path: Path) -> None:
    times = STEP_TIME_KEYS
    rows = [
        row if row["seed"] == min(SEEDS) else {**row, **dict.fromkeys(times)}
        for row in synthetic_rows()
    ]
    timed = sum(row["seed"] == min(SEEDS) for row in rows)
    markdown = report.write_report(tmp_path, rows, [], {}).read_text(encoding="utf-8")
    assert f"Timed runs: {timed} of {len(rows)} (noise seed {min(SEEDS)};" in markdown
    everything = report.write_report(tmp_path / "all", synthetic_rows(), [], {}).read_text()
    assert "Timed runs:" not in everything


def test_the_coverage_table_has_a_row_per_posterior_of_the_first_seed() -> None:
    from flatgp_torch.report.context import training_section

    summary = {
        "targets": "ekf",
        "beta_half": 2.0,
        "held_out": {"rmse": 0.5, "coverage": 1.0},
        "evaluation_reference": {"rmse": 0.1, "coverage": 0.25},
        "by_targets": {
            "exact": {
                "beta_half": 3.0,
                "held_out": {"coverage": 0.24},
                "evaluation_reference": {"coverage": 0.5},
            }
        },
    }
    lines = training_section(summary)
    header = next(line for line in lines if line.startswith("| posterior"))
    assert header == (
        "| posterior (targets) | beta^(1/2) | held-out block | evaluation reference (nominal LQR)"
        " | calibrated |"
    )
    assert f"| ekf | 2 | 100.0% | 25.0% | {100 * math.erf(2 / math.sqrt(2)):.1f}% |" in lines
    assert f"| exact | 3 | 24.0% | 50.0% | {100 * math.erf(3 / math.sqrt(2)):.1f}% |" in lines
    assert training_section({"num_train": 250}) == []


def test_the_coverage_table_shows_each_flat_output_of_a_multi_output_posterior() -> None:
    from flatgp_torch.report.context import training_section

    summary = {
        "targets": "exact",
        "beta_half": 2.0,
        "held_out": {
            "coverage": 0.5,
            "outputs": {"x": {"coverage": 0.25}, "z": {"coverage": 0.75}},
        },
    }
    lines = training_section(summary)
    header = next(line for line in lines if line.startswith("| posterior"))
    assert "| held-out block | held-out block, output x | held-out block, output z |" in header
    assert any(line.startswith("| exact | 2 | 50.0% | 25.0% | 75.0% |") for line in lines)
