"""Tests of flatgp_torch.report.claims: error changes, time ratios and verdicts recomputed from the
synthetic rows with numpy, independently of the module's own rules."""

from __future__ import annotations

import numpy as np
import pytest

from flatgp_torch.report.claims import (
    COMPARABLE_FACTOR,
    NEARLY_AS_GOOD,
    SIGNIFICANTLY_BETTER,
    TWO_ORDERS,
    claims,
    verdict_table,
)
from tests.helpers.result_rows import (
    OMEGAS,
    SEEDS,
    STEP_TIME,
    make_row,
    seed_error,
    synthetic_rows,
)

QP_CLARABEL_TIME = 7e-4


def _change(bounded: bool, ours: str, theirs: str) -> float:
    mean = {
        c: np.mean([np.mean([seed_error(bounded, c, w, s) for s in SEEDS]) for w in OMEGAS])
        for c in (ours, theirs)
    }
    return 100.0 * (mean[ours] / mean[theirs] - 1.0)


def _rows() -> list[dict]:
    extra = [
        make_row(
            controller="constrained_qp_clarabel",
            constrained=bounded,
            u_min=-15.0 if bounded else None,
            u_max=15.0 if bounded else None,
            omega=0.3,
            step_time_mean_s=QP_CLARABEL_TIME,
        )
        for bounded in (False, True)
    ]
    return synthetic_rows() + extra


def _verdict(holds: bool) -> str:
    return "reproduced" if holds else "not reproduced"


def test_error_claims_percentages_and_verdicts() -> None:
    measured = {c.topic: c for c in claims(_rows(), "true")}
    unbounded = measured["SOCP vs robust LQR, no input bounds"]
    change = _change(False, "socp", "robust_lqr")
    assert unbounded.value == pytest.approx(change, rel=1e-12)
    assert unbounded.verdict == _verdict(change < 0)
    # Per-omega changes are seed-independent here: -50% at omega 0.3 and -90% at omega 0.9.
    assert (
        "from -90.0% (A = 0.2, omega = 0.9) to -50.0% (A = 0.2, omega = 0.3)" in unbounded.measured
    )
    assert unbounded.paper == "up to -90%"
    bounded = measured["SOCP vs robust LQR, -15 <= u <= 15"]
    change = _change(True, "socp", "robust_lqr")
    assert bounded.value == pytest.approx(change, rel=1e-12)
    assert bounded.verdict == _verdict(change <= NEARLY_AS_GOOD)
    assert "SOCP on the bound on" in bounded.reason
    qp = measured["SOCP vs constrained QP, -15 <= u <= 15"]
    change = _change(True, "socp", "constrained_qp")
    assert qp.value == pytest.approx(change, rel=1e-12)
    assert qp.verdict == _verdict(change <= SIGNIFICANTLY_BETTER)
    nominal = measured["SOCP vs nominal LQR, no input bounds"]
    assert nominal.verdict == _verdict(_change(False, "socp", "nominal_lqr") < 0)


def test_time_claims_use_the_generic_solver_pair() -> None:
    measured = {c.topic: c for c in claims(_rows(), "true")}
    seed_factor = np.mean([1.0 + 0.05 * s for s in SEEDS])
    clarabel_socp = STEP_TIME["socp_clarabel"] * seed_factor  # pooled over both bound settings
    pair = measured["SOCP (cvxpy) time / constrained QP (cvxpy) time"]
    ratio = clarabel_socp / QP_CLARABEL_TIME
    assert pair.value == pytest.approx(ratio)
    assert pair.verdict == _verdict(1 / COMPARABLE_FACTOR <= ratio <= COMPARABLE_FACTOR)
    robust = measured["robust LQR time / SOCP (cvxpy) time"]
    ratio = STEP_TIME["robust_lqr"] * seed_factor / clarabel_socp
    assert robust.value == pytest.approx(ratio)
    assert robust.verdict == _verdict(ratio >= TWO_ORDERS)
    assert robust.measured.startswith("8x")
    fast = measured["SOCP time / constrained QP time"]  # the fast path, no verdict
    assert fast.value == pytest.approx(STEP_TIME["socp"] / STEP_TIME["constrained_qp"])
    assert fast.verdict == "not comparable" and "not a claim" in fast.reason


def test_bounded_claims_without_an_active_bound_are_not_comparable() -> None:
    rows = [{**r, "saturation_rate": 0.0} for r in _rows()]
    measured = {c.topic: c for c in claims(rows, "true")}
    for topic in ("SOCP vs robust LQR, -15 <= u <= 15", "SOCP vs constrained QP, -15 <= u <= 15"):
        assert measured[topic].verdict == "not comparable"
        assert measured[topic].reason == "bound inactive on all SOCP steps"
        assert measured[topic].value is not None
    assert measured["SOCP vs robust LQR, no input bounds"].verdict == "reproduced"


def test_claims_without_baseline_say_not_measured() -> None:
    rows = [r for r in _rows() if r["controller"] not in ("robust_lqr", "constrained_qp")]
    measured = {c.topic: c for c in claims(rows, "true")}
    for topic in ("SOCP vs robust LQR, no input bounds", "robust LQR time / SOCP (cvxpy) time"):
        assert measured[topic].value is None
        assert measured[topic].measured.startswith("not measured")
        assert measured[topic].verdict == "not comparable"


def test_verdict_table_has_one_row_per_claim_and_a_column_per_setting() -> None:
    true_claims = claims(_rows(), "true")
    ekf_rows = [r for r in synthetic_rows("ekf") if r["controller"] != "robust_lqr"]
    lines = verdict_table({"true": true_claims, "ekf": claims(ekf_rows, "ekf")})
    assert lines[0] == "| claim | paper | true | ekf |"
    body = [line for line in lines[2:] if line]
    assert len(body) == len({c.topic for c in true_claims})
    unbounded = next(line for line in body if line.startswith("| SOCP vs robust LQR, no input"))
    cells = [cell.strip() for cell in unbounded.strip("|").split("|")]
    change = _change(False, "socp", "robust_lqr")
    assert cells[2].startswith(f"{change:+.1f}%: **reproduced**")
    assert cells[3].startswith("n/a: **not comparable**")
