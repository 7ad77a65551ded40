"""The report of several flat outputs: every section present and every number the one that
results.json gives (recomputed here from the file, with numpy)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from flatgp_torch import report
from flatgp_torch.report.labels import display_name, format_seconds
from flatgp_torch.report.plane import PlaneTrace, setting_text
from flatgp_torch.report.results import STEP_TIME_KEYS

CONTROLLERS = {"nominal_lqr": "nominal_lqr", "socp": "socp", "socp_clarabel": "socp"}
SCENARIOS = (("circle", 0.5, 0.5), ("figure_eight", 0.5, 0.5))
SETTINGS = (None, [None, [-0.26, 0.26]])
CONSTRAINTS = [{"a": [1.0, 0, 0, 0, 0, 0], "b": 0.55, "epsilon": 0.05}]
SEEDS = (0, 1)
CONTEXT = {
    "config": "planar",
    "warnings": [],
    "multi_output": {
        "flat_outputs": ["x", "z"],
        "num_inputs": 2,
        "controller_names": CONTROLLERS,
        "state_constraints": CONSTRAINTS,
    },
}


def _row(controller: str, scenario: tuple, bounds: list | None, seed: int) -> dict:
    kind, amplitude, omega = scenario
    scale = {"nominal_lqr": 3.0, "socp": 1.0, "socp_clarabel": 1.1}[controller]
    scale *= (1 + 0.2 * seed) * (2.0 if kind == "circle" else 1.0) * (1.5 if bounds else 1.0)
    return {
        "controller": controller,
        "constrained": bounds is not None,
        "u_min": None,
        "u_max": None,
        "omega": omega,
        "amplitude": amplitude,
        "seed": seed,
        "state_feedback": "ekf",
        "mean_abs_error": 0.01 * scale,
        "rms_error": 0.012 * scale,
        "max_abs_error": 0.03 * scale,
        "step_time_median_s": 1e-4 * scale,
        "step_time_mean_s": 1.1e-4 * scale,
        "step_time_std_s": 1e-5,
        "step_time_p99_s": 3e-4 * scale,
        "fallbacks": seed,
        "clf_condition_rate": 1.0 - 0.01 * scale,
        "saturation_rate": 0.1 if bounds else 0.0,
        "slack_active_rate": 0.05 * seed if CONTROLLERS[controller] == "socp" else None,
        "total_variation_u": 2.0 * scale,
        "rms_delta_u": 0.01 * scale,
        "reference": kind,
        "input_bounds": bounds,
        "output_mean_abs_errors": [0.006 * scale, 0.007 * scale],
        "output_rms_errors": [0.008 * scale, 0.009 * scale],
        "output_max_abs_errors": [0.02 * scale, 0.025 * scale],
        "input_mean_abs": [0.1 * scale, 0.05],
        "input_max_abs": [0.3 * scale, 0.2],
        "input_saturation_rates": [0.0, 0.1 if bounds else 0.0],
        "input_total_variation": [1.5 * scale, 0.5 * scale],
        "constraint_violation_rates": [0.01 * scale],
        "constraint_slack_active_rates": [0.1 * (1 + seed)]
        if CONTROLLERS[controller] == "socp"
        else None,
    }


def _trace(controller: str, scenario: tuple, bounds: list | None, seed: int) -> PlaneTrace:
    t = np.linspace(0.0, 2.0, 50)
    kind, amplitude, omega = scenario
    y_ref = np.column_stack([amplitude * np.cos(omega * t), amplitude * np.sin(omega * t)])
    u = np.column_stack([np.sin(t), np.clip(np.cos(t), -0.26, 0.26)])
    return PlaneTrace(
        controller=controller, reference=kind, omega=omega, amplitude=amplitude, seed=seed,
        state_feedback="ekf", t=t, y=y_ref + 0.01, y_ref=y_ref, u=u,
        input_bounds=None if bounds is None else tuple(None if b is None else tuple(b) for b in bounds),
    )  # fmt: skip


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict], str]:
    run = tmp_path_factory.mktemp("plane")
    cells = [
        (c, s, b, seed) for c in CONTROLLERS for s in SCENARIOS for b in SETTINGS for seed in SEEDS
    ]
    rows = [_row(*cell) for cell in cells]
    traces = [_trace(*cell) for cell in cells]
    report.write_results(run, rows)
    report.write_report(run, rows, traces, CONTEXT)
    stored = json.loads((run / "results.json").read_text())["rows"]
    return run, stored, (run / "report.md").read_text()


def _section(text: str, heading: str, setting: str) -> str:
    block = text.split(f"## state_feedback = ekf, {setting}\n", 1)[1].split("\n## ", 1)[0]
    return block.split(heading, 1)[1].split("\n### ", 1)[0]


def _cells(block: str, first: str) -> list[str]:
    line = next(line for line in block.splitlines() if line.startswith(f"| {first} |"))
    return [cell.strip() for cell in line.strip("|").split("|")]


def test_every_multi_output_section_is_present(written: tuple[Path, list[dict], str]) -> None:
    run, _, text = written
    for heading in (
        "## Verdict: SOCP filter vs nominal LQR",
        "### Euclidean tracking error",
        "### Mean absolute error of each flat output",
        "### Inputs per channel",
        "### Flat-state chance constraints: violation rate on the true plant",
        "### Guarantees and time per control step",
    ):
        assert text.count(heading) == (1 if heading.startswith("## V") else len(SETTINGS)), heading
    for bounds in SETTINGS:
        key = None if bounds is None else tuple(None if b is None else tuple(b) for b in bounds)
        assert f"## state_feedback = ekf, {setting_text(key)}" in text
    images = re.findall(r"!\[[^]]*\]\((figures/[^)]+)\)", text)
    assert images and all((run / image).is_file() for image in images)
    paths = [image for image in images if image.startswith("figures/path_")]
    inputs = [image for image in images if image.startswith("figures/input_")]
    assert len(paths) == len(SCENARIOS) * len(SETTINGS) and len(inputs) == 2 * len(paths)


def test_tables_are_the_means_of_results_json(written: tuple[Path, list[dict], str]) -> None:
    _, rows, text = written
    setting = setting_text(None)
    unbounded = [row for row in rows if row["input_bounds"] is None]
    euclidean = _section(text, "### Euclidean tracking error", setting)
    header = _cells(euclidean, "scenario")
    circle = _cells(euclidean, "circle (A = 0.5, omega = 0.5)")
    for controller in CONTROLLERS:
        values = [r["mean_abs_error"] for r in unbounded
                  if r["controller"] == controller and r["reference"] == "circle"]  # fmt: skip
        shown = circle[header.index(display_name(controller))]
        assert float(shown.split(" ± ")[0]) == pytest.approx(np.mean(values), rel=1e-3)
    per_output = _section(text, "### Mean absolute error of each flat output", setting)
    line = next(
        line
        for line in per_output.splitlines()
        if line.startswith("| figure_eight") and "| z |" in line
    )
    cells = [cell.strip() for cell in line.strip("|").split("|")]
    values = [r["output_mean_abs_errors"][1] for r in unbounded
              if r["controller"] == "socp" and r["reference"] == "figure_eight"]  # fmt: skip
    assert float(cells[2 + list(CONTROLLERS).index("socp")]) == pytest.approx(
        np.mean(values), rel=1e-3
    )
    constraints = _section(text, "### Flat-state chance constraints", setting)
    shown = _cells(constraints, display_name("nominal_lqr"))[1]
    rates = [
        r["constraint_violation_rates"][0] for r in unbounded if r["controller"] == "nominal_lqr"
    ]
    assert float(shown.split("%")[0]) == pytest.approx(100 * np.mean(rates), abs=0.005)
    assert f"worst {100 * max(rates):.2f}%" in shown
    assert _cells(constraints, display_name("nominal_lqr"))[2] == "—"
    slack = [r["constraint_slack_active_rates"][0] for r in unbounded if r["controller"] == "socp"]
    shown = _cells(constraints, display_name("socp"))[2]
    assert float(shown.rstrip("%")) == pytest.approx(100 * np.mean(slack))


def test_verdict_compares_every_socp_entry_with_the_nominal_lqr(
    written: tuple[Path, list[dict], str],
) -> None:
    _, rows, text = written
    verdict = text.split("## Verdict: SOCP filter vs nominal LQR", 1)[1].split("\n## ", 1)[0]
    body = [line for line in verdict.splitlines() if line.startswith("| ekf |")]
    assert len(body) == len(SCENARIOS) * len(SETTINGS) * 2  # two SOCP entries
    for line in body:
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        kind = cells[2].split(" ")[0]
        bounded = cells[1] != "no input bounds"

        means = {
            controller: float(
                np.mean(
                    [r["mean_abs_error"] for r in rows if r["controller"] == controller
                     and r["reference"] == kind and (r["input_bounds"] is not None) == bounded]
                )
            )
            for controller in CONTROLLERS
        }  # fmt: skip
        shown_names = {display_name(controller): controller for controller in CONTROLLERS}
        socp, nominal = means[shown_names[cells[3]]], means["nominal_lqr"]
        assert float(cells[4]) == pytest.approx(socp, rel=1e-3)
        assert float(cells[5]) == pytest.approx(nominal, rel=1e-3)
        assert cells[7] == ("SOCP better" if socp < nominal else "nominal LQR better")


def test_untimed_rows_are_left_out_of_the_times_and_named(tmp_path: Path) -> None:
    """Rows of later noise seeds without decision times: the time columns use the first
    seed's rows only, and each setting says which runs were timed."""
    cells = [
        (c, s, b, seed) for c in CONTROLLERS for s in SCENARIOS for b in SETTINGS for seed in SEEDS
    ]
    times = STEP_TIME_KEYS
    rows = [
        row if row["seed"] == SEEDS[0] else {**row, **dict.fromkeys(times)}
        for row in (_row(*cell) for cell in cells)
    ]
    text = report.write_report(tmp_path, rows, [], CONTEXT).read_text()
    assert text.count("Timed runs: ") == len(SETTINGS)
    assert f"(noise seed {SEEDS[0]}; " in text
    controller = next(iter(CONTROLLERS))
    timed = [
        r
        for r in rows
        if r["seed"] == SEEDS[0] and r["controller"] == controller and not r["constrained"]
    ]
    median = format_seconds(float(np.median([r["step_time_median_s"] for r in timed])))
    block = _section(text, "### Guarantees and time per control step", setting_text(None))
    assert median in _cells(block, display_name(controller))
