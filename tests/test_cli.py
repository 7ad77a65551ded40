"""End-to-end tests of train.py / evaluate.py on bad input, reruns and interrupts.

Bad input must give one line on stderr, exit code 2, no traceback, and write nothing (earlier
runs untouched). An interrupted run must leave no half-written file and exit with 130.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flatgp_torch.cli import evaluate_main, train_main
from flatgp_torch.rundir import RunDirectoryError, latest_run, read_manifest
from tests.helpers.cli_runs import (
    QUICK,
    REPO,
    TINY_EVALUATION,
    TINY_TRAINING,
    assert_one_line_error,
    interruptible,
    snapshot,
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """runs root holding one complete tiny training run of quick.yaml."""
    root = tmp_path_factory.mktemp("runs")
    code = train_main([str(QUICK), "--set", f"output.runs_root={root}", *TINY_TRAINING])
    assert code == 0
    return root


@pytest.fixture
def posterior(trained: Path) -> Path:
    (run,) = [p for p in (trained / "quick").iterdir() if p.name.endswith("-train")]
    return run / "posterior.safetensors"


@pytest.mark.parametrize(
    ("make_config", "fragments"),
    [
        (lambda d: d / "missing.yaml", ["cannot read config", "missing.yaml"]),
        (lambda d: d, ["cannot read config"]),  # a directory: unreadable as a file
        (lambda d: _write(d, "gp: {iterations: [1,\n"), ["invalid YAML", "line 2"]),
        (
            lambda d: _write(d, "gp: {iteratons: 5}\n"),
            ["gp.iteratons", "did you mean 'iterations'"],
        ),
        (lambda d: _write(d, "gp: {iterations: five}\n"), ["gp.iterations: expected an integer"]),
        (lambda d: _write(d, "lqr: {Q: [1.0, 2.0]}\n"), ["lqr.Q: needs 3 weights"]),
        (lambda d: _write(d, "system: {name: quadcopter}\n"), ["system.name: unknown system"]),
        (lambda d: _write(d, "controllers: [{name: sop}]\n"), ["controllers.0.name", "'socp'"]),
        (lambda d: _write(d, "sensor: {kind: sonar}\n"), ["sensor: sensor kind must be one of"]),
        (
            lambda d: _write(d, "system: {true_params: {mass: 1.0}}\n"),
            ["system.true_params", "'mass'"],
        ),
    ],
)
@pytest.mark.parametrize("main", [train_main, evaluate_main], ids=["train", "evaluate"])
def test_bad_config_is_one_line_exit_2_nothing_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], main, make_config, fragments
) -> None:
    root = tmp_path / "runs"
    code = main([str(make_config(tmp_path)), "--set", f"output.runs_root={root}"])
    assert_one_line_error(capsys, code, *fragments)
    assert not root.exists()


def _write(directory: Path, text: str) -> Path:
    path = directory / "config.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        ([str(QUICK), "--bogus"], "unrecognized arguments: --bogus"),
        ([], "the following arguments are required: config"),
        ([str(QUICK), "--set", "gp.lr"], "--set: expected dotted.key=value"),
        ([str(QUICK), "--set", "evaluation.seeds=[0, 0]"], "evaluation.seeds: must be"),
    ],
)
def test_bad_arguments(capsys: pytest.CaptureFixture[str], argv: list[str], fragment: str) -> None:
    assert_one_line_error(capsys, train_main(argv), fragment)


def test_evaluate_without_training_run_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = evaluate_main([str(QUICK), "--set", f"output.runs_root={tmp_path}"])
    assert_one_line_error(capsys, code, "no complete train run of config 'quick'")
    assert snapshot(tmp_path) == {}


def test_posterior_of_another_system_is_refused(
    trained: Path, posterior: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = snapshot(trained)
    pendulum = REPO / "configs" / "pendulum.yaml"
    argv = [str(pendulum), "--posterior", str(posterior), "--set", f"output.runs_root={trained}"]
    assert_one_line_error(
        capsys, evaluate_main(argv), "trained on system 'quadrotor_1d'", "'pendulum'"
    )
    assert snapshot(trained) == before


def test_posterior_of_another_state_dimension_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    torch = pytest.importorskip("torch")
    from flatgp_torch import ControlAffineGP, export_posterior

    generator = torch.Generator().manual_seed(0)
    x = torch.randn(20, 3, generator=generator, dtype=torch.float64)  # n = 2 flat states + u
    model = ControlAffineGP(x, x.sum(-1)).eval()
    path = export_posterior(
        model,
        tmp_path / "posterior.safetensors",
        metadata={"experiment": {"system": {"name": "quadrotor_1d"}, "state_dim": 2}},
    )
    argv = [str(QUICK), "--posterior", str(path), "--set", f"output.runs_root={tmp_path}/runs"]
    assert_one_line_error(capsys, evaluate_main(argv), "flat-state dimension 2", "flat order 3")
    assert not (tmp_path / "runs").exists()


def test_tampered_posterior_is_refused(
    tmp_path: Path, posterior: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = bytearray(posterior.read_bytes())
    data[-8] ^= 0xFF  # flip bits inside the tensor payload
    tampered = tmp_path / "posterior.safetensors"
    tampered.write_bytes(bytes(data))
    argv = [str(QUICK), "--posterior", str(tampered), "--set", f"output.runs_root={tmp_path}/runs"]
    assert_one_line_error(capsys, evaluate_main(argv), "cannot load posterior", str(tampered))
    assert not (tmp_path / "runs").exists()


def test_output_directory_of_another_run_is_kept_unless_overwrite(
    trained: Path, posterior: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = trained / "evaluation-out"
    argv = [str(QUICK), "--posterior", str(posterior), "--out", str(out), *TINY_EVALUATION]
    assert evaluate_main(argv) == 0
    capsys.readouterr()
    before = snapshot(trained)
    assert {"run.json", "config.yaml", "results.json", "results.csv", "report.md"} <= set(
        snapshot(out)
    )
    assert_one_line_error(capsys, evaluate_main(argv), "already holds files", "--overwrite")
    assert snapshot(trained) == before
    assert evaluate_main([*argv, "--overwrite"]) == 0
    assert read_manifest(out)["status"] == "complete"


def test_overwrite_never_deletes_a_directory_that_is_not_a_run(
    tmp_path: Path, posterior: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "precious.txt").write_text("keep me")
    argv = [str(QUICK), "--posterior", str(posterior), "--out", str(tmp_path), "--overwrite"]
    assert_one_line_error(capsys, evaluate_main([*argv, *TINY_EVALUATION]), "no run.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["precious.txt"]  # not even a lock
    assert (tmp_path / "precious.txt").read_text() == "keep me"


def test_rerun_keeps_earlier_runs_and_resolved_config_repeats_the_run(
    trained: Path, posterior: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [str(QUICK), "--set", f"output.runs_root={trained}", *TINY_EVALUATION]
    assert evaluate_main(argv) == 0  # default posterior: the latest training run of quick.yaml
    before = snapshot(trained)
    runs = sorted(p for p in (trained / "quick").iterdir() if p.name.endswith("-evaluate"))
    first = runs[-1]
    assert read_manifest(first)["posterior"] == str(posterior)
    # The run directory's resolved config repeats the run: same config hash, new directory.
    assert evaluate_main([str(first / "config.yaml")]) == 0
    capsys.readouterr()
    after = sorted(p for p in (trained / "quick").iterdir() if p.name.endswith("-evaluate"))
    assert len(after) == len(runs) + 1
    assert read_manifest(after[-1])["config_hash"] == read_manifest(first)["config_hash"]
    assert {k: v for k, v in snapshot(trained).items() if k in before} == before


def test_sigint_leaves_no_half_written_files(tmp_path: Path) -> None:
    out = tmp_path / "run"
    command = [
        sys.executable, str(REPO / "train.py"), str(QUICK), "--out", str(out),
        "--set", "gp.iterations=100000", "--set", "gp.restarts=1",
    ]  # fmt: skip
    with interruptible(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE) as process:
        deadline = time.monotonic() + 120
        while not (out / "dataset.npz").exists():  # the fit has started
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.1)
        time.sleep(1.0)
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert read_manifest(out)["status"] == "interrupted"
    leftovers = [p.name for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == []
    assert not (out / "posterior.safetensors").exists()
    assert not (out / "summary.json").exists()
    assert os.path.getsize(out / "dataset.npz") > 0


def test_latest_run_is_the_newest_complete_training_run_with_a_posterior(tmp_path: Path) -> None:
    def make(name: str, kind: str, status: str, started: str, posterior: bool = True) -> Path:
        directory = tmp_path / "cfg" / name
        directory.mkdir(parents=True)
        manifest = {"kind": kind, "status": status, "started": started}
        (directory / "run.json").write_text(json.dumps(manifest))
        if posterior:
            (directory / "posterior.safetensors").write_bytes(b"x")
        return directory

    make("a", "train", "complete", "2026-01-01T10:00:00")
    expected = make("b", "train", "complete", "2026-01-02T10:00:00")
    make("c", "train", "interrupted", "2026-01-03T10:00:00")
    make("d", "evaluate", "complete", "2026-01-04T10:00:00")
    make("e", "train", "complete", "2026-01-05T10:00:00", posterior=False)
    assert latest_run(tmp_path, "cfg", kind="train", requires="posterior.safetensors") == expected
    with pytest.raises(RunDirectoryError, match="no complete train run of config 'other'"):
        latest_run(tmp_path, "other", kind="train", requires="posterior.safetensors")
