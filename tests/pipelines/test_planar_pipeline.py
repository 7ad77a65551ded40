"""configs/planar_quadrotor.yaml end to end: a tiny grid in the default suite, the full config
as a slow test (the issue's 10-minute budget and the SOCP-vs-nominal verdict)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from flatgp_torch import load_posterior, report
from flatgp_torch.cli import evaluate_main, train_main
from flatgp_torch.config import load_config
from flatgp_torch.data import TrainingData
from flatgp_torch.gp.export import export_posterior
from flatgp_torch.gp.posterior_file import read_payload
from flatgp_torch.pipelines.components import build_components
from flatgp_torch.pipelines.gp_fits import fit_multi_output_forward
from flatgp_torch.pipelines.run_posteriors import load_run_posterior

PLANAR = Path(__file__).resolve().parents[2] / "configs" / "planar_quadrotor.yaml"
#: Train on 1.5 s, 60 points, 10 Adam steps; evaluate 1.5 s of one circle, both bound settings,
#: one worker.
TINY = [
    "training.duration=1.5",
    "training.num_points=60",
    "gp.iterations=10",
    "gp.restarts=1",
    "evaluation.duration=1.5",
    "evaluation.scenarios=[{kind: circle, amplitude: 0.5, omegas: [1.0]}]",
    "execution.workers=1",
]
#: Rows of the tiny grid: 5 controller entries x 2 bound settings x 1 scenario x 2 state-feedback
#: settings (one EKF seed, one true-state run).
TINY_ROWS = 20


def _options(root: Path, overrides: list[str]) -> list[str]:
    return ["--set", f"output.runs_root={root}", *(f"--set={o}" for o in overrides)]


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("runs")
    assert train_main([str(PLANAR), *_options(root, TINY)]) == 0
    assert evaluate_main([str(PLANAR), *_options(root, TINY)]) == 0
    (train,) = (root / "planar_quadrotor").glob("*-train")
    (evaluate,) = (root / "planar_quadrotor").glob("*-evaluate")
    return train, evaluate


def test_training_exports_one_file_of_both_flat_outputs(tiny_runs: tuple[Path, Path]) -> None:
    train, _ = tiny_runs
    for name in ("posterior.safetensors", "posterior_exact.safetensors"):  # ekf, exact targets
        header, _ = read_payload(train / name)
        assert header["num_outputs"] == 2
        posterior = load_run_posterior(train / name)
        assert (posterior.num_outputs, posterior.num_inputs, posterior.state_dim) == (2, 2, 6)
    summary = json.loads((train / "summary.json").read_text())
    assert summary["targets"] == "ekf" and set(summary["by_targets"]) == {"exact"}
    assert set(summary["by_targets"]["exact"]["held_out"]["outputs"]) == {"x", "z"}
    # the EKF's per-entry RMSE of s = [z, v]: six flat-state entries and two flat inputs
    assert {f"smoothed_z{i}" for i in range(6)} | {"smoothed_v0", "smoothed_v1"} <= set(
        summary["estimation_rmse"]
    )
    assert summary["flat_outputs"] == ["x", "z"]
    for key in ("held_out", "evaluation_reference"):
        outputs = summary[key]["outputs"]
        assert set(outputs) == {"x", "z"}
        # the pooled RMSE over (output, sample) pairs of equally many samples per output
        pooled = np.sqrt(np.mean([outputs[name]["rmse"] ** 2 for name in outputs]))
        assert summary[key]["rmse"] == pytest.approx(pooled, rel=1e-12)
        assert 0.0 <= summary[key]["coverage"] <= 1.0
    data = TrainingData.load(train / "dataset.npz")
    assert data.u.shape == (60, 2) and data.v.shape == (60, 2) and data.z.shape == (60, 6)
    # the dataset holds the EKF/RTS estimates, the truth beside them
    assert data.provenance["estimated"] and not np.array_equal(data.v, data.v_true)
    smoothed_v = [summary["estimation_rmse"][f"smoothed_v{i}"] for i in range(2)]
    assert all(value > 0.0 for value in smoothed_v)
    assert {"training_data.png", "gp_fit_x.png", "gp_fit_z.png"} <= {
        p.name for p in (train / "figures").iterdir()
    }


def test_per_output_prior_mean_posterior_equals_gpytorch(tmp_path: Path) -> None:
    components = build_components(load_config(PLANAR, ["gp.iterations=30"]))
    rng = np.random.default_rng(3)
    z = np.column_stack([rng.normal(0, 0.3, (40, 2)), rng.normal(0, 0.5, (40, 1)),
                         rng.normal(0, 0.3, (40, 2)), rng.normal(0, 0.5, (40, 1))])  # fmt: skip
    u = rng.normal(0, 0.2, (40, 2))
    v = components.plant.flat_input(z, u)
    data = TrainingData(t=np.arange(40.0), z=z, u=u, v=v, z_true=z, v_true=v)
    fit = fit_multi_output_forward(components, data)
    export_posterior(list(fit.models), tmp_path / "p.safetensors")
    posterior = load_posterior(tmp_path / "p.safetensors")  # the public loader, no helper
    z_test = z[:10] + 0.05
    u_test = u[:10] - 0.05
    mean, var = posterior.predict(z_test, u_test)
    x = torch.as_tensor(np.column_stack([z_test, u_test]))
    for i, model in enumerate(fit.models):
        with torch.no_grad():
            prediction = model(x)
        np.testing.assert_allclose(mean[:, i], prediction.mean.numpy(), atol=1e-8)
        np.testing.assert_allclose(var[:, i], prediction.variance.numpy(), rtol=1e-6, atol=1e-10)
        # the prior mean is output i's nominal alpha_i + beta_i u, not the whole alpha
        prior = model.mean_module(x).detach().numpy()
        np.testing.assert_allclose(prior, components.nominal.flat_input(z_test, u_test)[:, i])


def test_results_hold_every_multi_output_field(tiny_runs: tuple[Path, Path]) -> None:
    _, evaluate = tiny_runs
    rows = report.read_results(evaluate)
    assert len(rows) == TINY_ROWS
    config = load_config(PLANAR, TINY)
    assert {row["controller"] for row in rows} == {e.label for e in config.controllers}
    assert {row["state_feedback"] for row in rows} == {"ekf", "true"}
    for row in rows:
        assert row["reference"] == "circle"
        assert len(row["output_mean_abs_errors"]) == 2 and len(row["input_mean_abs"]) == 2
        assert len(row["constraint_violation_rates"]) == len(config.state_constraints)
        # mean ||e|| >= mean |e_i| (triangle inequality per step) and max ||e|| >= max |e_i|
        assert row["mean_abs_error"] >= max(row["output_mean_abs_errors"]) - 1e-15
        assert row["max_abs_error"] >= max(row["output_max_abs_errors"]) - 1e-15
        assert row["constrained"] == (row["input_bounds"] is not None)
        if row["constrained"]:
            thrust_rate, pitch = row["input_bounds"]
            assert thrust_rate is None and row["input_max_abs"][1] <= pitch[1] + 1e-12
    text = (evaluate / "report.md").read_text()
    assert "## Verdict: SOCP filter vs nominal LQR" in text
    assert text.count("![path](figures/path_") == 4  # one scenario per bound and feedback setting


@pytest.mark.slow
def test_full_planar_run_within_ten_minutes_and_socp_beats_nominal(tmp_path: Path) -> None:
    start = time.perf_counter()
    assert train_main([str(PLANAR), *_options(tmp_path, [])]) == 0
    assert evaluate_main([str(PLANAR), *_options(tmp_path, [])]) == 0
    assert time.perf_counter() - start < 600.0
    (evaluate,) = (tmp_path / "planar_quadrotor").glob("*-evaluate")
    rows = report.read_results(evaluate)
    cells: dict[tuple, dict[str, float]] = {}
    for row in rows:
        key = (row["reference"], row["omega"], json.dumps(row["input_bounds"]))
        cells.setdefault(key, {})[row["controller"]] = row["mean_abs_error"]
    for key, errors in cells.items():
        assert errors["socp"] < errors["nominal_lqr"], key
