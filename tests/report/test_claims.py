"""Tests of flatgp_torch.report.claims: error changes and time ratios recomputed from the synthetic rows."""

from __future__ import annotations

import numpy as np
import pytest

from flatgp_torch.report.claims import claims
from tests.helpers.result_rows import OMEGAS, SEEDS, STEP_TIME, seed_error, synthetic_rows


def test_claims_percentages_and_ratios() -> None:
    measured = {c.topic: c for c in claims(synthetic_rows(), "true")}

    def change(bounded: bool, ours: str, theirs: str) -> float:
        mean = {
            c: np.mean([np.mean([seed_error(bounded, c, w, s) for s in SEEDS]) for w in OMEGAS])
            for c in (ours, theirs)
        }
        return 100.0 * (mean[ours] / mean[theirs] - 1.0)

    unbounded = measured["SOCP vs robust LQR, no input bounds"]
    assert unbounded.value == pytest.approx(change(False, "socp", "robust_lqr"), rel=1e-12)
    # Per-omega changes are seed-independent here: -50% at omega 0.3 and -90% at omega 0.9.
    assert (
        "from -90.0% (A = 0.2, omega = 0.9) to -50.0% (A = 0.2, omega = 0.3)" in unbounded.measured
    )
    assert unbounded.paper == "up to -90%"
    bounded = measured["SOCP vs robust LQR, -15 <= u <= 15"]
    assert bounded.value == pytest.approx(change(True, "socp", "robust_lqr"), rel=1e-12)
    assert "from -10.0% (A = 0.2, omega = 0.9) to +10.0% (A = 0.2, omega = 0.3)" in bounded.measured
    qp = measured["SOCP vs constrained QP, -15 <= u <= 15"]
    assert qp.value == pytest.approx(change(True, "socp", "constrained_qp"), rel=1e-12)
    nominal = measured["SOCP vs nominal LQR, no input bounds"]
    assert nominal.value == pytest.approx(change(False, "socp", "nominal_lqr"), rel=1e-12)

    seed_factor = np.mean([1.0 + 0.05 * s for s in SEEDS])
    socp_time = STEP_TIME["socp"] * seed_factor  # pooled over both bound settings
    qp_time = STEP_TIME["constrained_qp"] * seed_factor
    robust_time = STEP_TIME["robust_lqr"] * seed_factor
    assert measured["SOCP time / constrained QP time"].value == pytest.approx(socp_time / qp_time)
    assert measured["robust LQR time / SOCP time"].value == pytest.approx(robust_time / socp_time)
    assert measured["robust LQR time / SOCP time"].measured.startswith("160x")
    extra = measured["socp_clarabel time / SOCP time"]  # every extra controller is timed vs SOCP
    assert extra.value == pytest.approx(STEP_TIME["socp_clarabel"] / STEP_TIME["socp"])


def test_claims_without_baseline_say_not_measured() -> None:
    rows = [r for r in synthetic_rows() if r["controller"] not in ("robust_lqr", "constrained_qp")]
    measured = {c.topic: c for c in claims(rows, "true")}
    for topic in ("SOCP vs robust LQR, no input bounds", "robust LQR time / SOCP time"):
        assert measured[topic].value is None
        assert measured[topic].measured.startswith("not measured")
