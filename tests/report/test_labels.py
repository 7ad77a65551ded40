"""Tests of flatgp_torch.report.labels: the report's names and order of controllers, bounds, scenarios."""

from __future__ import annotations

import math

import pytest

from flatgp_torch.report import labels


def test_display_names() -> None:
    assert labels.display_name("constrained_qp") == "constrained QP"
    assert labels.display_name("socp_clarabel") == "SOCP (cvxpy)"
    assert labels.display_name("my_label") == "my_label"


def test_controller_order_puts_the_papers_controllers_first() -> None:
    names = ["socp_b", "socp", "socp_a", "nominal_lqr", "socp_b", "robust_lqr"]
    assert labels.controller_order(names) == (
        "nominal_lqr",
        "robust_lqr",
        "socp",
        "socp_b",
        "socp_a",
    )


def test_bounds_sort_and_text() -> None:
    settings = [(-1.0, None), None, (None, 2.0), (-1.0, 1.0)]
    assert sorted(settings, key=labels.bounds_sort_key) == [
        None,
        (None, 2.0),
        (-1.0, 1.0),
        (-1.0, None),
    ]
    assert [labels.bounds_text(b) for b in settings] == [
        "-1 <= u",
        "no input bounds",
        "u <= 2",
        "-1 <= u <= 1",
    ]
    assert labels.scenario_text((0.2, 0.35)) == "A = 0.2, omega = 0.35"


def test_bounds_text_names_the_unit_and_degrees_for_angles() -> None:
    fifteen = math.radians(15.0)
    assert labels.bounds_text((-fifteen, fifteen), "rad") == (
        f"{-fifteen:g} <= u <= {fifteen:g} rad (-15 to 15 deg)"
    )
    assert labels.bounds_text((None, math.pi / 2), "rad") == f"u <= {math.pi / 2:g} rad (90 deg)"
    assert labels.bounds_text((-2.0, 2.0), "N m") == "-2 <= u <= 2 N m"
    assert labels.bounds_text(None, "rad") == "no input bounds"


@pytest.mark.parametrize(
    ("seconds", "text"),
    [(1.234e-5, "12.3 us"), (5e-4, "500 us"), (0.04567, "45.7 ms"), (12.345, "12.3 s")],
)
def test_format_seconds(seconds: float, text: str) -> None:
    assert labels.format_seconds(seconds) == text
