"""Synthetic result rows shared by the tests of results, statistics, claims and the report.

Each quantity is a closed-form function of (bound setting, controller, omega, seed), so that
the tests can compute expected aggregates directly with numpy / scipy.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

OMEGAS = (0.3, 0.9)
SEEDS = (0, 1, 2)
# Base mean tracking errors per (bounded, controller, omega); seed s scales them by (1 + 0.1 s^2).
BASE_ERROR = {
    (False, "nominal_lqr", 0.3): 0.05,
    (False, "nominal_lqr", 0.9): 0.30,
    (False, "closed_form", 0.3): 0.02,
    (False, "closed_form", 0.9): 0.08,
    (False, "robust_lqr", 0.3): 0.04,
    (False, "robust_lqr", 0.9): 0.20,
    (False, "socp", 0.3): 0.02,
    (False, "socp", 0.9): 0.02,
    (False, "socp_clarabel", 0.3): 0.021,
    (False, "socp_clarabel", 0.9): 0.019,
    (True, "nominal_lqr", 0.3): 0.06,
    (True, "nominal_lqr", 0.9): 0.50,
    (True, "constrained_qp", 0.3): 0.05,
    (True, "constrained_qp", 0.9): 0.45,
    (True, "robust_lqr", 0.3): 0.03,
    (True, "robust_lqr", 0.9): 0.40,
    (True, "socp", 0.3): 0.033,
    (True, "socp", 0.9): 0.36,
}
STEP_TIME = {  # controller -> mean decision time per step [s]
    "nominal_lqr": 2e-6,
    "closed_form": 2e-5,
    "constrained_qp": 4e-5,
    "robust_lqr": 8e-3,
    "socp": 5e-5,
    "socp_clarabel": 1e-3,
}


def seed_error(bounded: bool, controller: str, omega: float, seed: int) -> float:
    return BASE_ERROR[bounded, controller, omega] * (1.0 + 0.1 * seed**2)


def seed_saturation(bounded: bool, controller: str, omega: float, seed: int) -> float:
    """Share of steps on a bound: 0 without bounds, else distinct per controller, omega, seed."""
    return 0.01 * len(controller) * omega * (1 + seed) if bounded else 0.0


def make_row(**overrides: object) -> dict:
    row = {
        "controller": "socp",
        "constrained": False,
        "u_min": None,
        "u_max": None,
        "omega": 0.3,
        "amplitude": 0.2,
        "seed": 0,
        "state_feedback": "true",
        "mean_abs_error": 0.01,
        "rms_error": 0.012,
        "max_abs_error": 0.03,
        "step_time_median_s": 4e-5,
        "step_time_mean_s": 5e-5,
        "step_time_std_s": 1e-5,
        "step_time_p99_s": 9e-5,
        "fallbacks": 0,
        "clf_condition_rate": 0.98,
        "saturation_rate": 0.0,
    }
    row.update(overrides)
    return row


def synthetic_rows(state_feedback: str = "true", seeds: tuple[int, ...] = SEEDS) -> list[dict]:
    rows = []
    for bounded, controller, omega in BASE_ERROR:
        for seed in seeds:
            mean_time = STEP_TIME[controller] * (1.0 + 0.05 * seed)
            rows.append(
                make_row(
                    controller=controller,
                    constrained=bounded,
                    u_min=-15.0 if bounded else None,
                    u_max=15.0 if bounded else None,
                    omega=omega,
                    seed=seed,
                    state_feedback=state_feedback,
                    mean_abs_error=seed_error(bounded, controller, omega, seed),
                    step_time_median_s=0.9 * mean_time,
                    step_time_mean_s=mean_time,
                    step_time_std_s=0.2 * mean_time,
                    step_time_p99_s=(2.0 + seed) * mean_time,
                    fallbacks=seed if controller == "socp" else 0,
                    clf_condition_rate=1.0 - 0.01 * seed,
                    saturation_rate=seed_saturation(bounded, controller, omega, seed),
                )
            )
    return rows


def expected_interval(values: list[float]) -> tuple[float, float]:
    """Mean and 95% half-width from ``scipy.stats.t.interval``."""
    low, high = stats.t.interval(
        0.95, len(values) - 1, loc=np.mean(values), scale=stats.sem(values)
    )
    return float(np.mean(values)), float((high - low) / 2.0)
