"""The report's inverse-GP section: every posterior's check as a row, and one line per kind of
training targets whose pooled numbers are the medians and means computed here by hand."""

from __future__ import annotations

from flatgp_torch.report.inverse_gp import inverse_gp_section


def _check(points, rmse, learned, due, nonpositive, bound, at_cap):
    return {
        "num_points": points, "rmse": rmse, "denominator_median": learned,
        "denominator_true_median": due, "denominator_nonpositive": nonpositive,
        "bound_median": bound, "bound_at_cap": at_cap,
    }  # fmt: skip


SUMMARIES = {
    "0/ekf": {"inverse_gp": {
        "held_out": _check(125, 8.6, 0.2, 0.86, 0.0, 100.0, 0.8),
        "evaluation_reference": _check(1000, 6.7, -0.06, 0.93, 1.0, 100.0, 0.9),
    }},
    "1/ekf": {"inverse_gp": {"evaluation_reference": _check(1000, 8.1, -0.02, 0.95, 0.5, 100.0, 0.7)}},
    "2/ekf": {"inverse_gp": {"evaluation_reference": _check(1000, 8.0, 0.1, 0.91, 0.0, 90.0, 0.2)}},
    "0/exact": {"inverse_gp": {"evaluation_reference": _check(1000, 0.03, 0.92, 0.93, 0.0, 0.12, 0.0)}},
    "0/old": {"fit": {}},  # a posterior without an inverse GP
}  # fmt: skip


def test_rows_per_posterior_and_check_and_a_pooled_line_per_targets() -> None:
    lines = inverse_gp_section(SUMMARIES)
    assert lines[0] == "## The inverse GP of robust LQR [5]"
    rows = [line for line in lines if line.startswith("| 0/") or line.startswith("| 1/")]
    rows += [line for line in lines if line.startswith("| 2/")]
    assert len(rows) == 5  # 0/ekf twice, 1/ekf, 0/exact, 2/ekf; 0/old has no inverse GP
    assert "| 0/ekf | held-out block | 125 | 8.6 | 0.2 | 0.86 | 0.0% | 100 | 80.0% |" in rows
    # ekf: medians of (-0.06, -0.02, 0.1) and (0.93, 0.95, 0.91); means of (1, 0.5, 0), (0.9, 0.7, 0.2)
    ekf = next(line for line in lines if line.startswith("- ekf targets"))
    assert "(3 posteriors, evaluation reference (nominal LQR))" in ekf
    assert "learned 1 + dmu/dv -0.02 where 0.93 is due" in ekf
    assert "<= 0 at 50.0% of the points, the bound at its cap at 60.0%." in ekf
    exact = next(line for line in lines if line.startswith("- exact targets"))
    assert "(1 posterior," in exact and "0.92 where 0.93 is due" in exact


def test_no_section_without_an_inverse_gp() -> None:
    assert inverse_gp_section({"0/ekf": {"fit": {}}}) == []
    assert inverse_gp_section({}) == []
