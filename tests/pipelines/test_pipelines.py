"""The pipelines: the quick config end to end, the evaluation grid, batched = separate rollouts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flatgp_torch import report
from flatgp_torch.cli import evaluate_main, train_main
from flatgp_torch.config import config_hash, load_config
from flatgp_torch.control.affine_form import AffineForm
from flatgp_torch.control.controllers import NominalLQR
from flatgp_torch.data import TrainingData
from flatgp_torch.gp.posterior import load_posterior
from flatgp_torch.gp.posterior_file import read_posterior_file
from flatgp_torch.pipelines.components import build_components, reference_from_config
from flatgp_torch.pipelines.evaluate import (
    ControllerBank,
    RolloutSpec,
    rollout_row,
    rollout_specs,
)
from flatgp_torch.pipelines.run_posteriors import PosteriorSet
from flatgp_torch.pipelines.train import PosteriorCheck, split_indices
from flatgp_torch.report.results import RESULTS_SCHEMA
from flatgp_torch.rundir import read_manifest
from flatgp_torch.simulation import simulate, simulate_batch

REPO = Path(__file__).resolve().parents[2]
QUICK = REPO / "configs" / "quick.yaml"
#: quick.yaml's fit is Adam (lr 0.3, 60 steps, as its comment says); the default is L-BFGS.
QUICK_FIT = ["gp.optimizer=adam"]


@pytest.fixture(scope="module")
def quick_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Train and evaluate configs/quick.yaml as a user would; return both run directories."""
    root = tmp_path_factory.mktemp("runs")
    options = ["--set", f"output.runs_root={root}", *(f"--set={o}" for o in QUICK_FIT)]
    assert train_main([str(QUICK), *options]) == 0
    assert evaluate_main([str(QUICK), *options]) == 0
    (train,) = (root / "quick").glob("*-train")
    (evaluate,) = (root / "quick").glob("*-evaluate")
    return train, evaluate


#: Rows of configs/quick.yaml, counted from the file: 5 controllers x 2 bounds x 2 omegas x
#: (1 EKF seed + 1 true-state run); socp_clarabel's ``seeds: [0]`` is the only seed anyway.
QUICK_ROWS = 40
#: Rows of configs/quadrotor_1d.yaml per training seed: 6 controller entries x 2 bounds x
#: 4 omegas x (3 EKF seeds + 1 true-state run), and the 2 cvxpy timing entries on noise seed 0
#: only, 2 bounds x 4 omegas x (1 + 1), on the first training seed.
PAPER_ROWS = 6 * 2 * 4 * 4 + 2 * 2 * 4 * 2
#: Training seeds of configs/quadrotor_1d.yaml.
PAPER_TRAINING_SEEDS = 5
#: (controller, constrained, omega, seed, state_feedback) of socp_clarabel in quick.yaml.
QUICK_CLARABEL_CELLS = {
    ("socp_clarabel", False, 0.3, 0, "ekf"),
    ("socp_clarabel", False, 0.3, 0, "true"),
    ("socp_clarabel", False, 0.9, 0, "ekf"),
    ("socp_clarabel", False, 0.9, 0, "true"),
    ("socp_clarabel", True, 0.3, 0, "ekf"),
    ("socp_clarabel", True, 0.3, 0, "true"),
    ("socp_clarabel", True, 0.9, 0, "ekf"),
    ("socp_clarabel", True, 0.9, 0, "true"),
}


def grid_cells(config, specs) -> list[tuple]:
    """The (controller, constrained, omega, seed, state_feedback) cell of every spec."""
    return [
        (
            config.controllers[s.controller_index].label,
            s.bounds is not None,
            s.omega,
            s.seed,
            s.state_feedback,
        )
        for s in specs
    ]


def test_training_run_directory_is_complete(quick_runs: tuple[Path, Path]) -> None:
    train, _ = quick_runs
    config = load_config(QUICK, QUICK_FIT)
    manifest = read_manifest(train)
    assert manifest["status"] == "complete" and manifest["kind"] == "train"
    assert set(manifest["timings_s"]) == {"collect", "fit", "export", "validate", "figures"}
    # The resolved config repeats the run (the hash leaves out only the output section).
    assert config_hash(load_config(train / "config.yaml")) == config_hash(config)
    assert manifest["config_hash"] == config_hash(config)
    summary = json.loads((train / "summary.json").read_text())
    assert summary["num_train"] == config.training.num_points
    assert len(summary["fit"]["final_mll_per_point"]) == config.gp.restarts
    # every restart's hyperparameters, the best one's those of the exported model
    restarts = summary["fit"]["restart_hyperparameters"]
    assert len(restarts) == config.gp.restarts
    assert restarts[summary["fit"]["best_restart"]] == summary["hyperparameters"]
    assert isinstance(summary["fit"]["near_tied_restarts"], list)
    # the fit's platform names torch's CPU kernels (they decide near-tied optima)
    import torch

    assert summary["platform"]["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert manifest["platform"]["machine"] == summary["platform"]["machine"]
    # The held-out block is the last second of the 5 s run: 100 (0.2 x 499) of the 499 samples
    # at t = 0.01 ... 4.99 s, all after the last training sample.
    held_out = summary["held_out"]
    assert held_out["num_points"] == 100
    dataset = TrainingData.load(train / "dataset.npz")
    assert held_out["t_start_s"] > dataset.t[-1] and held_out["t_end_s"] == pytest.approx(4.99)
    reference = summary["evaluation_reference"]
    assert reference["reference"] == {"kind": "t_sin", "amplitude": 0.2, "omega": 0.3}
    assert reference["num_points"] == 300  # 3 s at 10 ms
    for check in (held_out, reference):
        assert check["rmse"] > 0.0
        assert 0.5 <= check["coverage"] <= 1.0  # a 2-sigma band that misses most points is a bug
    # the nominal model's error grows with the training reference's amplitude A t
    assert held_out["rmse"] < held_out["nominal_rmse"]
    posterior = load_posterior(train / "posterior.safetensors")
    assert posterior.state_dim == 3 and posterior.num_train == config.training.num_points
    for figure in ("training_data.png", "gp_fit.png"):
        assert (train / "figures" / figure).read_bytes()[:4] == b"\x89PNG"


def test_results_are_complete_and_socp_beats_nominal_lqr(quick_runs: tuple[Path, Path]) -> None:
    _, evaluate = quick_runs
    config = load_config(QUICK)
    document = json.loads((evaluate / "results.json").read_text())
    assert document["schema"] == RESULTS_SCHEMA
    rows = document["rows"]
    assert all(set(row) == set(report.ROW_KEYS) for row in rows)
    cells = {
        (r["controller"], r["constrained"], r["omega"], r["seed"], r["state_feedback"])
        for r in rows
    }
    assert len(rows) == len(cells) == QUICK_ROWS
    assert {c for c in cells if c[0] == "socp_clarabel"} == QUICK_CLARABEL_CELLS
    assert report.read_results(evaluate) == report.validate_rows(rows)  # results.csv agrees

    def mean_error(label: str, feedback: str) -> float:
        return float(
            np.mean(
                [
                    r["mean_abs_error"]
                    for r in rows
                    if r["controller"] == label and r["state_feedback"] == feedback
                ]
            )
        )

    for feedback in config.evaluation.state_feedback:
        assert mean_error("socp", feedback) < mean_error("nominal_lqr", feedback)
    # Both SOCP solvers are timed in the same run, and cvxpy/Clarabel is the slower path.
    median = {r["controller"]: r["step_time_median_s"] for r in rows if r["seed"] == 0}
    assert median["socp"] < median["socp_clarabel"]
    text = (evaluate / "report.md").read_text()
    assert "socp_clarabel" in text
    # the report names the platforms of the evaluation and of the training fit
    assert "### platform\n" in text and "### training_platform\n" in text
    assert "| torch_cpu_capability |" in text.split("### training_platform")[1]
    # robust_lqr's inverse GP against the truth, in the report (errors in variables)
    inverse = text.split("## The inverse GP of robust LQR [5]")[1].split("\n## ")[0]
    assert "- ekf targets (1 posterior," in inverse and "| 0/exact | held-out block |" in inverse
    assert read_manifest(evaluate)["posterior"].endswith("posterior.safetensors")


def test_each_panel_reads_the_posterior_of_its_setting(quick_runs: tuple[Path, Path]) -> None:
    """quick.yaml trains on EKF and on exact targets: the ``true`` panel reads the exact
    posterior, the ``ekf`` panel the EKF one, each with its inverse GP, and the report says so."""
    train, evaluate = quick_runs
    summary = json.loads((train / "summary.json").read_text())
    assert summary["posteriors"] == {
        "ekf": {"forward": "posterior.safetensors", "inverse": "inverse_posterior.safetensors"},
        "exact": {
            "forward": "posterior_exact.safetensors",
            "inverse": "inverse_posterior_exact.safetensors",
        },
    }
    dataset = TrainingData.load(train / "dataset.npz")
    exact, _ = read_posterior_file(train / "posterior_exact.safetensors")
    np.testing.assert_array_equal(exact.train_inputs[:, :3], dataset.z_true)  # the truth
    ekf, _ = read_posterior_file(train / "posterior.safetensors")
    np.testing.assert_array_equal(ekf.train_inputs[:, :3], dataset.z)  # the estimates
    for name in ("ekf", "exact"):
        check = (
            summary["inverse_gp"] if name == "ekf" else summary["by_targets"][name]["inverse_gp"]
        )
        assert 0.0 <= check["held_out"]["bound_at_cap"] <= 1.0
    text = (evaluate / "report.md").read_text()
    assert f"| true | {train / 'posterior_exact.safetensors'} | exact | 0 |" in text
    assert f"| ekf | {train / 'posterior.safetensors'} | ekf | 0 |" in text
    assert "## The paper's claims: verdicts" in text
    rows = json.loads((evaluate / "results.json").read_text())["rows"]
    assert {r["state_feedback"] for r in rows if r["controller"] == "robust_lqr"} == {"ekf", "true"}


def test_posterior_set_of_a_run(quick_runs: tuple[Path, Path]) -> None:
    """Each panel's models from the run's summary, whichever of its posteriors is passed."""
    train, _ = quick_runs
    summary = json.loads((train / "summary.json").read_text())
    exact = train / "posterior_exact.safetensors"
    main = train / "posterior.safetensors"
    for path in (main, exact):
        found = PosteriorSet.of_run(path, load_posterior(path), summary)
        assert found.for_panel("ekf").path == main
        assert found.for_panel("true").path == exact
        assert found.for_panel("true").inverse_path == train / "inverse_posterior_exact.safetensors"
        true = found.for_panel("true")
        assert true.model_for("robust_lqr") is true.inverse
        assert true.model_for("socp") is true.posterior
    alone = PosteriorSet.of_run(exact, load_posterior(exact), {})  # no summary: one posterior
    assert alone.for_panel("ekf").path == alone.for_panel("true").path == exact
    with pytest.raises(ValueError, match="needs the inverse GP"):
        alone.for_panel("true").model_for("robust_lqr")


def test_rollout_specs_cover_the_grid_once() -> None:
    quick = load_config(QUICK)
    cells = grid_cells(quick, rollout_specs(quick))
    assert len(cells) == len(set(cells)) == QUICK_ROWS
    assert {c for c in cells if c[0] == "socp_clarabel"} == QUICK_CLARABEL_CELLS
    paper = load_config(REPO / "configs" / "quadrotor_1d.yaml")
    cells = grid_cells(paper, rollout_specs(paper))
    assert len(cells) == len(set(cells)) == PAPER_ROWS
    # EKF runs for every seed, the noise-free true-state run for the first one only
    assert {c for c in cells if c[:3] == ("socp", True, 0.3)} == {
        ("socp", True, 0.3, 0, "ekf"),
        ("socp", True, 0.3, 1, "ekf"),
        ("socp", True, 0.3, 2, "ekf"),
        ("socp", True, 0.3, 0, "true"),
    }
    assert {c[3] for c in cells if c[0] == "socp_clarabel"} == {0}  # the timing entry: seed 0


def test_a_controller_limited_to_training_seeds_runs_on_the_first_ones() -> None:
    paper = load_config(REPO / "configs" / "quadrotor_1d.yaml")
    labels = [entry.label for entry in paper.controllers]
    order = (3, 1, 4, 0, 2)  # a run's posteriors in its own training.seeds order
    by_label: dict[str, set] = {}
    for spec in rollout_specs(paper, training_seeds=order):
        by_label.setdefault(labels[spec.controller_index], set()).add(spec.training_seed)
    timed = {"socp_clarabel", "constrained_qp_clarabel"}
    assert all(by_label[label] == {3} for label in timed)
    assert all(seeds == set(order) for label, seeds in by_label.items() if label not in timed)
    # a posterior without a training seed (an explicit --posterior) runs every controller
    assert {s.controller_index for s in rollout_specs(paper)} == set(range(len(labels)))


def test_controller_bank_batch_equals_separate_rollouts() -> None:
    """simulate_batch with one controller per rollout == one simulate() call per rollout.

    The batch mixes input bounds (one tight enough to saturate) and seeds; the separate runs
    let the simulator saturate, the batch relies on each controller's own clipping.
    """
    config = load_config(QUICK, ["controllers=[{name: nominal_lqr}]", "evaluation.duration=1.0"])
    components = build_components(config)
    dt = config.evaluation.control_dt
    specs = [
        RolloutSpec(0, bounds, "t_sin", 0.2, omega, "ekf", seed)
        for bounds, omega, seed in (
            (None, 0.3, 0),
            ((-0.02, 0.02), 0.9, 1),
            ((-15.0, 15.0), 0.9, 2),
        )
    ]
    references = [
        reference_from_config({"kind": "t_sin", "amplitude": 0.2, "omega": s.omega}, "ref")
        for s in specs
    ]
    common = {
        "duration": config.evaluation.duration,
        "control_dt": dt,
        "sim_dt": config.evaluation.sim_dt,
        "sensor": components.sensor(),
        "process_model": components.nominal,
    }
    batch = simulate_batch(
        components.plant,
        ControllerBank([components.controller(0, None, s.bounds) for s in specs]),
        references,
        estimators=[components.ekf(dt) for _ in specs],
        seeds=[s.seed for s in specs],
        **common,
    )
    saturation = []
    for spec, reference, batched in zip(specs, references, batch, strict=True):
        alone = simulate(
            components.plant,
            components.controller(0, None, spec.bounds),
            reference,
            estimator=components.ekf(dt),
            seed=spec.seed,
            input_bounds=spec.bounds,
            **common,
        )
        np.testing.assert_array_equal(batched.u, alone.u)
        np.testing.assert_array_equal(batched.z_true, alone.z_true)
        assert batched.diagnostics.keys() == alone.diagnostics.keys()
        for key, value in batched.diagnostics.items():  # same kinds of array, same values
            assert value.dtype == alone.diagnostics[key].dtype, key
            if key != "solve_time_s":  # wall clock
                np.testing.assert_array_equal(value, alone.diagnostics[key])
        row, row_alone = rollout_row("x", spec, batched), rollout_row("x", spec, alone)
        assert row["mean_abs_error"] == row_alone["mean_abs_error"] > 0
        saturation.append(row["saturation_rate"])
    assert saturation[0] == 0.0 and saturation[1] > 0.5


def test_rollout_row_metrics_are_the_definitions() -> None:
    config = load_config(QUICK, ["controllers=[{name: nominal_lqr}]"])
    components = build_components(config)
    spec = RolloutSpec(0, None, "t_sin", 0.2, 0.5, "true", 0)
    reference = reference_from_config({"kind": "t_sin", "amplitude": 0.2, "omega": 0.5}, "ref")
    rollout = simulate(
        components.plant,
        components.controller(0, None, None),
        reference,
        duration=1.0,
        control_dt=0.01,
        sim_dt=0.002,
    )
    row = rollout_row("nominal_lqr", spec, rollout)
    y_ref = reference.derivatives(rollout.t, 0)[:, 0]
    error = rollout.x[:, 0] - y_ref  # the quadrotor's output is its position x
    assert row["mean_abs_error"] == pytest.approx(np.mean(np.abs(error)), rel=1e-12)
    assert row["rms_error"] == pytest.approx(np.sqrt(np.mean(error**2)), rel=1e-12)
    assert row["max_abs_error"] == pytest.approx(np.max(np.abs(error)), rel=1e-12)
    times = np.array(rollout.diagnostics["solve_time_s"], dtype=float)
    assert row["step_time_p99_s"] == pytest.approx(np.percentile(times, 99))
    assert row["constrained"] is False and row["u_min"] is None
    assert 0.0 <= row["clf_condition_rate"] <= 1.0


@pytest.mark.parametrize(("available", "num_train", "num_held_out"), [(499, 250, 100), (10, 9, 1)])
def test_split_holds_out_the_last_block_and_trains_evenly_before_it(
    available: int, num_train: int, num_held_out: int
) -> None:
    train, held_out = split_indices(available, num_train, num_held_out)
    np.testing.assert_array_equal(held_out, np.arange(available - num_held_out, available))
    assert len(train) == num_train and train[0] == 0 and train[-1] == available - num_held_out - 1
    assert np.ptp(np.diff(train)) <= 1  # evenly spaced


@pytest.mark.parametrize(
    ("num_train", "num_held_out", "message"),
    [
        (90, 20, r"num_train must be in \[2, 80\], got 90"),
        (1, 20, r"num_train must be in \[2, 80\], got 1"),
        (5, 0, r"num_held_out must be in \[1, 98\], got 0"),
    ],
)
def test_split_rejects_impossible_sizes(num_train: int, num_held_out: int, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        split_indices(100, num_train, num_held_out)


class _KnownPosterior:
    """A stand-in posterior with a hand-chosen mean and variance at every point."""

    def __init__(self, mean: np.ndarray, var: np.ndarray) -> None:
        self.mean, self.var = mean, var

    def predict(self, z: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.mean, self.var

    def affine_form(self, z: np.ndarray) -> AffineForm:
        """Input gain +1 at the first point, -1 at the others."""
        gain = np.where(np.arange(len(z)) == 0, 1.0, -1.0)
        return AffineForm(np.stack([np.zeros(len(z)), gain], axis=1), np.zeros((len(z), 2, 2)))


def test_posterior_check_summary_by_hand() -> None:
    """Errors 0, 1, -3, 0.5 with sigma 1, 1, 1, 0.2 and beta^(1/2) = 2: within the band for the
    first two only; RMSE sqrt((0 + 1 + 9 + 0.25) / 4); the nominal RMSE from alpha + beta u."""
    components = build_components(load_config(QUICK))
    z = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, 0.3], [-0.1, 0.0, 0.5], [0.2, -0.1, -0.2]])
    u = np.array([0.0, 0.01, 0.02, 0.03])
    v_true = np.array([1.0, 2.0, 3.0, 4.0])
    posterior = _KnownPosterior(
        v_true + np.array([0.0, 1.0, -3.0, 0.5]), np.array([1.0, 1.0, 1.0, 0.04])
    )
    check = PosteriorCheck.of(
        posterior, components.nominal, np.arange(4.0), z, u, v_true, beta_half=2.0
    )
    summary = check.summary()
    assert summary["num_points"] == 4 and (summary["t_start_s"], summary["t_end_s"]) == (0, 3)
    assert summary["rmse"] == pytest.approx(np.sqrt(10.25 / 4), rel=1e-14)
    assert summary["coverage"] == 0.5
    nominal = components.nominal
    expected = [
        nominal.alpha(zi) + nominal.beta(zi) * ui - vi
        for zi, ui, vi in zip(z, u, v_true, strict=True)
    ]
    assert summary["nominal_rmse"] == pytest.approx(np.sqrt(np.mean(np.square(expected))))
    assert all(nominal.beta(zi) > 0 for zi in z)  # the quadrotor's gain near hover
    assert summary["input_gain_sign_agreement"] == 0.25  # the first point's +1 only


def test_evaluation_reference_check_is_the_nominal_lqr_on_the_first_reference(
    quick_runs: tuple[Path, Path],
) -> None:
    """Rebuild the evaluation-reference check from its definition: the plant under the nominal
    LQR on y_ref = 0.2 t sin(0.3 t), true state, 3 s; the exported posterior at (z, u) vs the
    plant's own psi(z, u)."""
    train, _ = quick_runs
    components = build_components(load_config(QUICK))
    reference = reference_from_config({"kind": "t_sin", "amplitude": 0.2, "omega": 0.3}, "ref")
    controller = NominalLQR(components.nominal, components.clf, None)
    rollout = simulate(
        components.plant, controller, reference, duration=3.0, control_dt=0.01, sim_dt=0.002
    )
    psi = components.plant.flat_input(rollout.z_true, rollout.u)
    mean, var = load_posterior(train / "posterior.safetensors").predict(rollout.z_true, rollout.u)
    summary = json.loads((train / "summary.json").read_text())["evaluation_reference"]
    assert summary["rmse"] == pytest.approx(np.sqrt(np.mean((mean - psi) ** 2)), rel=1e-9)
    within = np.abs(mean - psi) <= 2.0 * np.sqrt(var)
    assert summary["coverage"] == pytest.approx(np.mean(within), abs=1e-12)


def test_evaluation_side_never_imports_torch() -> None:
    code = (
        "import sys\n"
        "import flatgp_torch.cli, flatgp_torch.config, flatgp_torch.rundir\n"
        "import flatgp_torch.pipelines.evaluate, flatgp_torch.pipelines.components\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


@pytest.mark.slow
def test_paper_run_completes(tmp_path: Path) -> None:
    """The default paper run end to end (train + evaluate, every controller, both settings, five
    training seeds x 3 noise seeds); its wall time is measured by benchmarks/bench_paper_run.py."""
    paper = REPO / "configs" / "quadrotor_1d.yaml"
    assert train_main([str(paper), "--set", f"output.runs_root={tmp_path}"]) == 0
    assert evaluate_main([str(paper), "--set", f"output.runs_root={tmp_path}"]) == 0
    (evaluate,) = (tmp_path / "quadrotor_1d").glob("*-evaluate")
    rows = json.loads((evaluate / "results.json").read_text())["rows"]
    timing_rows = 2 * 2 * 4 * 2  # on the first training seed only
    assert len(rows) == (PAPER_ROWS - timing_rows) * PAPER_TRAINING_SEEDS + timing_rows
    assert {row["training_seed"] for row in rows} == set(range(PAPER_TRAINING_SEEDS))


@pytest.mark.parametrize("restarts", [1, 2])
def test_quick_config_trains_and_exports_with_lbfgs(tmp_path: Path, restarts: int) -> None:
    """On these 80 points L-BFGS used to drive the beta outputscale to exactly 0 (one restart;
    the exporter rejected it) or a lengthscale to 0, whose NaN covariance killed the fit (two)."""
    overrides = ["gp.optimizer=lbfgs", "gp.lr=1.0", f"gp.restarts={restarts}"]
    args = [str(QUICK), "--out", str(tmp_path / "run"), "--set", f"output.runs_root={tmp_path}"]
    assert train_main(args + [f"--set={o}" for o in overrides]) == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert np.isfinite(summary["fit"]["final_mll_per_point"]).all()
    hyperparameters = summary["hyperparameters"]
    assert hyperparameters["covar_module.beta_kernels.0.outputscale"] > 0
    posterior = load_posterior(tmp_path / "run" / "posterior.safetensors")
    mean, var = posterior.predict(np.zeros((4, 3)), np.linspace(-0.2, 0.2, 4))
    assert np.isfinite(mean).all() and np.all(var >= 0)


def test_a_non_finite_line_search_on_real_data_no_longer_kills_the_fit(
    quick_runs: tuple[Path, Path],
) -> None:
    """The quick run's data with gpytorch's unbounded (``Positive``) blocks: two batched L-BFGS
    restarts reached a NaN covariance in a line search (``NanError``); now the fit stops at the
    last finite point, where the loss is gpytorch's own exact marginal likelihood."""
    import gpytorch
    import torch

    from flatgp_torch.data import TrainingData
    from flatgp_torch.gp.fit import fit_gp
    from flatgp_torch.gp.means import AffineMean
    from flatgp_torch.gp.model import ControlAffineGP

    train, _ = quick_runs
    data = TrainingData.load(train / "dataset.npz")
    components = build_components(load_config(QUICK))
    x, y = torch.as_tensor(data.train_x), torch.as_tensor(data.train_y)
    blocks = [
        gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=3)) for _ in "ab"
    ]
    model = ControlAffineGP(
        x,
        y,
        alpha_kernel=blocks[0].double(),
        beta_kernel=blocks[1].double(),
        mean_module=AffineMean.from_system(components.nominal),
    )
    model, record = fit_gp(
        model, iterations=60, lr=1.0, optimizer="lbfgs", restarts=2, progress=False
    )
    assert all(torch.isfinite(p).all() for p in model.parameters())
    model.train()
    with gpytorch.settings.max_cholesky_size(10_000), torch.no_grad():
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
        expected = -mll(model(x), y).item()
    assert record.final_loss[record.best] == pytest.approx(expected, rel=1e-9)


def test_the_posterior_check_counts_input_gains_of_the_nominal_sign() -> None:
    """A posterior whose gain c_1(z) = z_0 against a nominal beta(z) = 1 + z_1: the share of
    samples with sign(z_0) == sign(1 + z_1), counted by hand."""

    class Linear:
        def predict(self, z, u):
            return z[:, 0] * u, np.ones(len(u))

        def affine_form(self, z):
            c = np.stack([np.zeros(len(z)), z[:, 0]], axis=1)
            return AffineForm(c, np.tile(np.eye(2), (len(z), 1, 1)))

    class Nominal:
        def beta(self, z):
            return 1.0 + z[:, 1]

        def flat_input(self, z, u):
            return self.beta(z) * u

    z = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [2.0, -3.0, 0.0], [-2.0, -3.0, 0.0]])
    u = np.ones(4)
    check = PosteriorCheck.of(Linear(), Nominal(), np.arange(4.0), z, u, z[:, 0], 2.0)
    assert check.summary()["input_gain_sign_agreement"] == 0.5  # rows 0 and 3 agree
