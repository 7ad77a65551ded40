"""The sparse GP through the pipelines: config keys, a sparse training run, the large config end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flatgp_torch.cli import evaluate_main, train_main
from flatgp_torch.gp.posterior import load_posterior
from flatgp_torch.gp.posterior_file import read_posterior_file
from tests.helpers.cli_runs import (
    QUICK,
    REPO,
    TINY_EVALUATION,
    TINY_TRAINING,
    assert_one_line_error,
    snapshot,
)

LARGE = REPO / "configs" / "quadrotor_1d_large.yaml"
#: A sparse fit of the quick config: 16 inducing points, minibatches of 20 of the 30 points.
SPARSE = [
    "--set", "gp.inducing_points=16",
    "--set", "gp.batch_size=20",
    "--set", "gp.optimizer=adam",
    "--set", "gp.lr=0.05",
    "--set", "gp.iterations=40",
]  # fmt: skip


def _train(root: Path, *options: str) -> tuple[int, list[Path]]:
    code = train_main([str(QUICK), "--set", f"output.runs_root={root}", *options])
    return code, sorted((root / "quick").glob("*-train"))


def test_a_sparse_training_run_exports_a_sparse_posterior_and_reports_its_elbo(tmp_path) -> None:
    code, (run,) = _train(tmp_path, *TINY_TRAINING, *SPARSE)
    assert code == 0
    summary = json.loads((run / "summary.json").read_text())
    fit = summary["fit"]
    assert "final_mll_per_point" not in fit and len(fit["final_elbo_per_point"]) == 1
    trace = fit["elbo_per_point_trace"]
    assert trace["step"][0] == 0 and trace["step"][-1] == 39 and len(trace["elbo"]) == 40
    assert np.isfinite(trace["elbo"]).all() and np.mean(trace["elbo"][-5:]) > trace["elbo"][0]
    for check in ("held_out", "evaluation_reference"):
        assert 0.0 <= summary[check]["coverage"] <= 1.0 and summary[check]["rmse"] > 0
    assert summary["hyperparameters"] and not any(
        name.startswith("variational_strategy") for name in summary["hyperparameters"]
    )
    contents, header = read_posterior_file(run / "posterior.safetensors")
    assert header["posterior"] == "sparse" and contents.num_train == 16
    posterior = load_posterior(run / "posterior.safetensors")
    assert posterior.num_train == 16
    evaluate = ["--set", f"output.runs_root={tmp_path}", *TINY_EVALUATION]
    assert evaluate_main([str(QUICK), *evaluate]) == 0


@pytest.mark.parametrize(
    ("options", "fragment"),
    [
        (["gp.inducing_points=0"], "gp.inducing_points: must be >= 1"),
        (["gp.batch_size=20"], "gp.batch_size: minibatches need a sparse GP"),
        (
            ["gp.inducing_points=16", "gp.batch_size=20", "gp.optimizer=lbfgs"],
            "gp.batch_size: L-BFGS needs the full-data loss",
        ),
        (
            ["gp.inducing_points=600", "gp.max_cholesky_size=500"],
            "gp.inducing_points: 600 is more than max_cholesky_size=500",
        ),
        (["gp.batch_size=yes"], "gp.batch_size"),
    ],
)
def test_bad_sparse_settings_are_one_line_errors_and_write_nothing(
    tmp_path, capsys, options, fragment
) -> None:
    argv = [f"--set={option}" for option in options]
    code, runs = _train(tmp_path, *TINY_TRAINING, *argv)
    assert_one_line_error(capsys, code, fragment)
    assert runs == [] and snapshot(tmp_path) == {}


@pytest.mark.slow
def test_the_large_config_trains_sparse_on_100k_points_and_evaluates(tmp_path) -> None:
    """``configs/quadrotor_1d_large.yaml`` as a user runs it: collect 112k samples, fit, evaluate."""
    options = ["--set", f"output.runs_root={tmp_path}"]
    assert train_main([str(LARGE), *options]) == 0
    (run,) = (tmp_path / "quadrotor_1d_large").glob("*-train")
    summary = json.loads((run / "summary.json").read_text())
    assert summary["num_train"] == 100_000
    assert read_posterior_file(run / "posterior.safetensors")[1]["num_train"] == 256
    assert summary["held_out"]["coverage"] > 0.8
    assert evaluate_main([str(LARGE), *options]) == 0
    assert list((tmp_path / "quadrotor_1d_large").glob("*-evaluate"))
