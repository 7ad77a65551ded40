"""Evaluation over training seeds and sweep points, on 1 or 2 workers (and Ray, slow)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flatgp_torch.cli import evaluate_main, train_main
from flatgp_torch.data import TrainingData
from flatgp_torch.gp.posterior import load_posterior
from flatgp_torch.gp.posterior_file import read_posterior_file
from flatgp_torch.pipelines.provenance import experiment_metadata
from flatgp_torch.report.results import STEP_TIME_KEYS, read_results

REPO = Path(__file__).resolve().parents[2]
QUICK = REPO / "configs" / "quick.yaml"
#: A small grid: two training seeds, one scenario frequency, short runs, a short fit.
SMALL = [
    "training.seeds=[0, 1]",
    "training.duration=2.0",
    "training.num_points=40",
    "gp.iterations=20",
    "evaluation.duration=1.0",
    "evaluation.scenarios=[{kind: t_sin, amplitude: 0.2, omegas: [0.5]}]",
]
WALL_CLOCK = STEP_TIME_KEYS


def _options(root: Path, *extra: str) -> list[str]:
    return [f"--set={option}" for option in (f"output.runs_root={root}", *SMALL, *extra)]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("runs")
    assert train_main([str(QUICK), *_options(root)]) == 0
    return root


def _evaluate(root: Path, out: Path, *extra: str) -> list[dict]:
    assert evaluate_main([str(QUICK), *_options(root, *extra), "--out", str(out)]) == 0
    return read_results(out)


def _without_wall_clock(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in WALL_CLOCK} for row in rows]


def test_every_training_seed_is_evaluated_and_rows_match_for_1_and_2_workers(
    trained: Path, tmp_path: Path
) -> None:
    (train,) = (trained / "quick").glob("*-train")
    listed = json.loads((train / "summary.json").read_text())["training_seeds"]
    assert sorted(listed) == ["0", "1"] and (train / listed["1"]).is_file()
    serial = _evaluate(trained, tmp_path / "one", "execution.workers=1")
    parallel = _evaluate(trained, tmp_path / "two", "execution.workers=2")
    assert {row["training_seed"] for row in serial} == {0, 1}
    assert _without_wall_clock(serial) == _without_wall_clock(parallel)
    # The two posteriors differ, so the learned controllers' rows do too.
    closed_form = {r["training_seed"]: r["mean_abs_error"] for r in serial
                   if r["controller"] == "closed_form" and not r["constrained"]
                   and r["state_feedback"] == "true"}  # fmt: skip
    assert closed_form[0] != closed_form[1]
    calibration = json.loads((tmp_path / "one" / "calibration.json").read_text())["posteriors"]
    # One posterior per (training seed, targets); each panel's rollouts read their targets'.
    assert set(calibration) == {"0/ekf", "0/exact", "1/ekf", "1/exact"}
    for record in calibration.values():
        coverage = record["trajectories"]["coverage"]
        assert 0.0 <= coverage["1"] <= coverage["2"] <= coverage["3"] <= 1.0


def test_a_sweep_repeats_the_grid_per_value_and_applies_it(trained: Path, tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    sweep = ["--sweep", "controllers.3.params.rho=[1.0, 1e6]"]  # the CLI form of DESIGN §5
    assert evaluate_main([str(QUICK), *_options(trained), *sweep, "--out", str(out)]) == 0
    rows = read_results(out)
    plain = _evaluate(trained, tmp_path / "plain")
    assert len(rows) == 2 * len(plain)
    values = {row["sweep"]["controllers.3.params.rho"] for row in rows}
    assert values == {1.0, 1000000.0}

    # rho enters only the SOCP (controllers.3): its rows change with rho, the others do not.
    def errors(controller: str, rho: float) -> list[float]:
        return [r["mean_abs_error"] for r in rows if r["controller"] == controller
                and r["sweep"]["controllers.3.params.rho"] == rho]  # fmt: skip

    assert errors("nominal_lqr", 1.0) == errors("nominal_lqr", 1000000.0)
    assert errors("socp", 1.0) != errors("socp", 1000000.0)
    assert all(r["slack_active_rate"] is not None for r in rows if r["controller"] == "socp")
    assert all(r["slack_active_rate"] is None for r in rows if r["controller"] == "closed_form")


def test_a_sweep_of_a_section_evaluation_does_not_read_is_one_line(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = evaluate_main(
        [
            str(QUICK),
            *_options(trained, "evaluation.sweeps={gp.lr: [0.1, 1.0]}"),
            "--out",
            str(tmp_path / "bad"),
        ]
    )
    assert code == 2 and not (tmp_path / "bad" / "results.json").exists()
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "gp.lr" in line and "evaluation does not read" in line


@pytest.mark.slow
def test_the_ray_backend_gives_the_rows_of_local_workers(trained: Path, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    local = _evaluate(trained, tmp_path / "local", "execution.workers=1")
    distributed = _evaluate(
        trained, tmp_path / "ray", "execution.workers=2", "execution.backend=ray"
    )
    assert _without_wall_clock(local) == _without_wall_clock(distributed)


def test_each_training_seed_trains_every_target_and_each_panel_reads_its_own(
    trained: Path, tmp_path: Path
) -> None:
    """Seed 1's directory holds its EKF and exact posteriors (the exact one fitted to that
    seed's true flat states), and its ``true`` panel reads its own exact posterior."""
    (train,) = (trained / "quick").glob("*-train")
    seed_dir = train / "seed-1"
    summary = json.loads((seed_dir / "summary.json").read_text())
    assert summary["seed"] == 1 and set(summary["posteriors"]) == {"ekf", "exact"}
    dataset = TrainingData.load(seed_dir / "dataset.npz")
    exact, _ = read_posterior_file(seed_dir / "posterior_exact.safetensors")
    np.testing.assert_array_equal(exact.train_inputs[:, :3], dataset.z_true)
    metadata = experiment_metadata(load_posterior(seed_dir / "posterior_exact.safetensors"))
    assert metadata["training"] == {"targets": "exact", "seed": 1}
    _evaluate(trained, tmp_path / "panels")
    text = (tmp_path / "panels" / "report.md").read_text()
    for seed, directory in ((0, train), (1, seed_dir)):
        assert f"| true | {directory / 'posterior_exact.safetensors'} | exact | {seed} |" in text
        assert f"| ekf | {directory / 'posterior.safetensors'} | ekf | {seed} |" in text


@pytest.mark.parametrize(
    ("sweeps", "named"),
    [
        (["gp.lr=[0.1, 1.0]"], "gp.lr"),
        (["controllers.3.params.rho=[]"], "controllers.3.params.rho"),
        (["controllers.3.params.rho=625"], "controllers.3.params.rho"),
        (["evaluation.duration=[1.0]", "evaluation.duration=[2.0]"], "--sweep"),
    ],
)
def test_a_bad_sweep_option_is_one_line_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], sweeps: list[str], named: str
) -> None:
    options = [part for text in sweeps for part in ("--sweep", text)]
    code = evaluate_main([str(QUICK), *_options(tmp_path / "runs"), *options])
    assert code == 2 and not (tmp_path / "runs").exists()
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert named in line
