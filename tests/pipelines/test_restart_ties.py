"""Near-tied restarts: a restart within 1 nat (in all) of the best one with a hyperparameter
more than 2x apart is listed and warned about; gaps, ratios, caps and floors by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flatgp_torch.pipelines.restart_ties import near_tied_restarts, restart_tie_warnings


def _hyperparameters(lengthscales, beta_outputscale=30.0, noise=1e-6):
    return {
        "likelihood.noise_covar.noise": [noise],
        "covar_module.alpha_kernel.outputscale": 150.0,
        "covar_module.alpha_kernel.base_kernel.lengthscale": [list(lengthscales)],
        "covar_module.beta_kernels.0.outputscale": beta_outputscale,
    }


def _inputs(spreads, u_rms=0.2, points=250):
    """``points`` flat states whose coordinates span ``spreads``, inputs of RMS ``u_rms``."""
    z = np.outer(np.linspace(-0.5, 0.5, points), spreads)
    u = np.full(points, u_rms)
    return z, u


# synthetic: the final MLLs per point of seed 0's exact-target fit of the paper config (AVX-512),
# made-up hyperparameters (two groups of restarts, lengthscale of y 19.6x apart)
FIT = {
    "final_mll_per_point": [5.57062, 5.56554, 5.56371, 5.57058],
    "best_restart": 0,
    "restart_hyperparameters": [
        _hyperparameters([1603.0, 11.93, 10.66]),
        _hyperparameters([1600.0, 11.9, 10.7]),
        _hyperparameters([81.7, 8.8, 8.79]),
        _hyperparameters([81.7, 8.8, 8.79]),
    ],
}
WIDE = _inputs([200.0, 4.0, 3.0])  # y's cap 2000: neither of 1603 and 81.7 is capped


def test_only_a_restart_within_one_nat_and_elsewhere_is_listed() -> None:
    ties = near_tied_restarts(FIT, *WIDE)
    # gaps 250 x (5.57062 - x): restart 1 1.27 nats, 2 1.73, 3 0.01 -> only 3 is tied
    assert [tie["restart"] for tie in ties] == [3]
    (tie,) = ties
    assert tie["gap_nats"] == pytest.approx(250 * (5.57062 - 5.57058))
    assert tie["parameter"] == "alpha lengthscale of y"
    assert tie["ratio"] == pytest.approx(1603.0 / 81.7)
    # 1000 points: restart 3's gap is 0.04 nats, restart 1's 5.1: still only 3
    assert [t["restart"] for t in near_tied_restarts(FIT, *_inputs([200, 4, 3], points=1000))] == [
        3
    ]


def test_a_tied_restart_at_the_same_hyperparameters_is_not_listed() -> None:
    factors = (1.0, 1.5, 0.7, 1.9)  # every hyperparameter within 2x of the best's
    close = {
        **FIT,
        "restart_hyperparameters": [
            _hyperparameters([1603.0 * f, 11.93, 10.66], noise=1e-6 * f) for f in factors
        ],
    }
    assert near_tied_restarts(close, *WIDE) == []


def test_lengthscales_far_beyond_the_data_are_alike() -> None:
    """Restart 3's lengthscale of y (81.7) against the best's (1603): both beyond 10x a spread
    of 5, so both flat along y; the next largest ratio, y' 11.93 / 8.8, is below 2."""
    assert near_tied_restarts(FIT, *_inputs([5.0, 4.0, 3.0])) == []


def test_outputscales_of_negligible_variance_are_alike() -> None:
    """beta outputscales 1e-6 and 1.15e-4 with noise 0.17 and u of RMS 0.2: floors at
    0.01 x 0.17 / 0.04 = 0.0425, both below, alike; with noise 1e-6 the floor is 2.5e-7 and the
    115x apart is reported."""
    noisy = {
        **FIT,
        "restart_hyperparameters": [
            _hyperparameters([1603.0, 11.93, 10.66], beta_outputscale=s, noise=0.17)
            for s in (1e-6, 1e-6, 1e-6, 1.15e-4)
        ],
    }
    assert near_tied_restarts(noisy, *WIDE) == []
    exact = {
        **noisy,
        "restart_hyperparameters": [
            {**h, "likelihood.noise_covar.noise": [1e-6]} for h in noisy["restart_hyperparameters"]
        ],
    }
    (tie,) = near_tied_restarts(exact, *WIDE)
    assert tie["parameter"] == "beta_0 outputscale" and tie["ratio"] == pytest.approx(115.0)


def test_non_finite_and_unrecorded_restarts_are_left_out() -> None:
    broken = {**FIT, "final_mll_per_point": [5.57062, math.nan, -math.inf, 5.57058]}
    assert [t["restart"] for t in near_tied_restarts(broken, *WIDE)] == [3]
    assert near_tied_restarts({**FIT, "restart_hyperparameters": []}, *WIDE) == []
    assert near_tied_restarts({"final_mll_per_point": [1.0], "best_restart": 0}, *WIDE) == []


def test_one_warning_per_fit_names_each_tied_restart() -> None:
    (warning,) = restart_tie_warnings("the exact-target fit", near_tied_restarts(FIT, *WIDE), 0)
    assert warning.startswith(
        "the exact-target fit is not decided by the data: restart 3 (0.01 nats below it, alpha "
        "lengthscale of y 19.6x apart) within 1 nat of the best (restart 0);"
    )
    ties = [
        {"restart": 1, "gap_nats": 0.0182, "parameter": "p", "ratio": 5.19},
        {"restart": 2, "gap_nats": 0.0413, "parameter": "q", "ratio": 3.0},
    ]
    (both,) = restart_tie_warnings("fit", ties, 3)
    assert "restart 1 (0.018 nats below it, p 5.19x apart); restart 2 (0.041 nats" in both
    assert restart_tie_warnings("fit", [], 0) == []


def test_the_learned_model_table_names_the_near_tied_restarts() -> None:
    from flatgp_torch.report.evidence import learned_model_section

    fit = {**FIT, "optimizer": "lbfgs", "wall_time_s": 2.7}
    fit["near_tied_restarts"] = near_tied_restarts(FIT, *WIDE)
    untied = {**fit, "near_tied_restarts": []}
    older = {key: value for key, value in fit.items() if key != "near_tied_restarts"}
    lines = learned_model_section(
        {"0/exact": {"fit": fit}, "1/exact": {"fit": untied}, "0/ekf": {"fit": older}}
    )
    rows = {line.split(" | ")[0]: line for line in lines if line[:4] in ("| 0/", "| 1/")}
    assert rows["| 0/exact"].endswith("| 3 (0.01 nats, alpha lengthscale of y 19.6x) |")
    assert rows["| 1/exact"].endswith("| none |")
    assert rows["| 0/ekf"].endswith("| — |")  # a run from before the check


def test_one_beta_block_shared_by_two_inputs_is_floored_by_their_summed_power() -> None:
    """Inputs of power 0.25 each, noise 0.01: the shared block's floor is 0.01 x 0.01 / 0.5 =
    2e-4, so outputscales 2.5e-4 and 2.5e-3 stay 10x apart (input 0's power alone would floor
    at 4e-4 and give 6.25x)."""
    hyperparameters = [
        {"likelihood.noise_covar.noise": [0.01], "covar_module.beta_kernels.0.outputscale": value}
        for value in (2.5e-4, 2.5e-3)
    ]
    fit = {"final_mll_per_point": [1.0, 1.0], "best_restart": 0,
           "restart_hyperparameters": hyperparameters}  # fmt: skip
    z = np.linspace(0.0, 1.0, 100)[:, None]
    u = np.full((100, 2), 0.5)
    (tie,) = near_tied_restarts(fit, z, u)
    assert tie["parameter"] == "beta_0 outputscale" and tie["ratio"] == pytest.approx(10.0)
