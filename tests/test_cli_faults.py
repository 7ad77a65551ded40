"""The CLIs under faults: signals, closed pipes, internal errors, inputs in the way, big grids.

Every case ends cleanly: a one-line message, the documented exit code, a run directory whose
``run.json`` tells the truth, and no earlier file lost.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flatgp_torch.cli import evaluate_main, train_main
from flatgp_torch.rundir import ERROR_FILE, read_manifest
from tests.helpers.cli_runs import (
    QUICK,
    REPO,
    TINY_EVALUATION,
    TINY_TRAINING,
    assert_one_line_error,
    snapshot,
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete tiny training run of quick.yaml, written with --out outside the runs root."""
    base = tmp_path_factory.mktemp("faults")
    out = base / "elsewhere" / "training"
    argv = [str(QUICK), "--set", f"output.runs_root={base / 'runs'}", "--out", str(out)]
    assert train_main([*argv, *TINY_TRAINING]) == 0
    return out


def _runs_root(trained: Path) -> Path:
    return trained.parents[1] / "runs"


def test_evaluate_config_finds_a_training_run_written_with_out(
    trained: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _runs_root(trained)
    argv = [str(QUICK), "--set", f"output.runs_root={root}", *TINY_EVALUATION]
    assert evaluate_main(argv) == 0
    capsys.readouterr()
    (evaluation,) = [p for p in (root / "quick").iterdir() if p.name.endswith("-evaluate")]
    assert read_manifest(evaluation)["posterior"] == str(
        trained.resolve() / "posterior.safetensors"
    )


def test_overwrite_refuses_the_directory_holding_the_posterior(
    trained: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = snapshot(trained)
    posterior = trained / "posterior.safetensors"
    argv = [str(QUICK), "--posterior", str(posterior), "--out", str(trained), "--overwrite"]
    assert_one_line_error(capsys, evaluate_main([*argv, *TINY_EVALUATION]), "an input of this run")
    assert snapshot(trained) == before


def test_a_directory_as_posterior_gets_a_precise_message(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [str(QUICK), "--posterior", str(trained), "--out", str(tmp_path / "out")]
    assert_one_line_error(capsys, evaluate_main(argv), "is a directory", "posterior.safetensors")
    assert not (tmp_path / "out").exists()


def test_every_output_file_gets_the_same_mode(trained: Path) -> None:
    modes = {
        path.name: path.stat().st_mode & 0o777
        for path in trained.rglob("*")
        if path.is_file() and not path.name.startswith(".")
    }
    assert "posterior.safetensors" in modes
    assert len(set(modes.values())) == 1, modes


def test_training_summary_records_warnings(trained: Path) -> None:
    summary = json.loads((trained / "summary.json").read_text())
    assert isinstance(summary["warnings"], list)
    for name in ("held_out", "evaluation_reference"):
        worse = summary[name]["rmse"] > summary[name]["nominal_rmse"]
        assert worse == any(f"nominal model on {name}" in w for w in summary["warnings"])


def test_references_beyond_the_bandwidth_are_warned_about_in_the_report(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    argv = [str(QUICK), "--posterior", str(trained / "posterior.safetensors"), "--out", str(out)]
    fast = "evaluation.scenarios=[{kind: t_sin, amplitude: 0.2, omegas: [0.5, 20.0]}]"
    assert evaluate_main([*argv, *TINY_EVALUATION, "--set", fast]) == 0
    capsys.readouterr()
    report = (out / "report.md").read_text()
    assert "## Warnings" in report
    warned = [line for line in report.splitlines() if "beyond the controller's bandwidth" in line]
    assert len(warned) == 1 and "omega 20 rad/s" in warned[0]


@pytest.mark.parametrize("error", [RuntimeError("solver exploded"), MemoryError()])
def test_an_internal_error_is_one_line_exit_1_and_a_failed_run(
    trained: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    error: BaseException,
) -> None:
    from flatgp_torch.pipelines import evaluate as evaluate_pipeline

    def explode(*args: object) -> None:
        raise error

    monkeypatch.setattr(evaluate_pipeline, "run_evaluation", explode)
    out = tmp_path / "out"
    argv = [str(QUICK), "--posterior", str(trained / "posterior.safetensors"), "--out", str(out)]
    code = evaluate_main([*argv, *TINY_EVALUATION])
    captured = capsys.readouterr()
    assert code == 1
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err
    assert type(error).__name__ in lines[0] and ERROR_FILE in lines[0]
    assert read_manifest(out)["status"] == "failed"
    assert "Traceback" in (out / ERROR_FILE).read_text()
    with pytest.raises(type(error)):
        evaluate_main([*argv, *TINY_EVALUATION, "--out", str(tmp_path / "debug"), "--debug"])
    assert read_manifest(tmp_path / "debug")["status"] == "failed"


def test_an_evaluation_too_big_for_memory_is_refused_up_front(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    argv = [str(QUICK), "--posterior", str(trained / "posterior.safetensors"), "--out", str(out)]
    huge = ["--set", "evaluation.duration=1000000.0"]
    assert_one_line_error(capsys, evaluate_main([*argv, *TINY_EVALUATION, *huge]), "GiB", "steps")
    assert not out.exists()


def _train_process(out: Path, *extra: str, **popen: object) -> subprocess.Popen[str]:
    command = [sys.executable, str(REPO / "train.py"), str(QUICK), "--out", str(out), *extra]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(command, text=True, env=env, **popen)  # type: ignore[call-overload]


def test_sigterm_marks_the_run_interrupted(tmp_path: Path) -> None:
    out = tmp_path / "run"
    slow = ["--set", "gp.iterations=100000", "--set", "gp.restarts=1"]
    process = _train_process(out, *slow, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not (out / "dataset.npz").exists():  # the fit has started
        assert process.poll() is None
        assert time.monotonic() < deadline
        time.sleep(0.1)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 128 + signal.SIGTERM, stderr
    assert "Traceback" not in stderr
    manifest = read_manifest(out)
    assert manifest["status"] == "interrupted" and manifest["signal"] == "SIGTERM"


def test_a_closed_stdout_never_changes_the_outcome(tmp_path: Path) -> None:
    out = tmp_path / "run"
    process = _train_process(out, *TINY_TRAINING, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    process.stdout.close()  # the reader is gone before the first line (`| head -0`)
    stderr = process.stderr.read()
    process.wait(timeout=120)
    process.stderr.close()
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr and "BrokenPipe" not in stderr
    assert read_manifest(out)["status"] == "complete"


def test_evaluate_config_skips_newer_failed_and_dead_runs_and_says_so(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    gone = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    parent = tmp_path / "runs" / "quick"
    manifest = read_manifest(trained)
    for name, status, extra in (
        ("a-train", "complete", {}),
        ("b-train", "failed", {}),
        ("c-train", "running", {"pid": int(gone.stdout)}),
    ):
        shutil.copytree(trained, parent / name)
        started = f"{manifest['started']}{name[0]}"  # b and c are newer than a
        updated = {**manifest, "status": status, "started": started, **extra}
        (parent / name / "run.json").write_text(json.dumps(updated))
    argv = [str(QUICK), "--set", f"output.runs_root={tmp_path / 'runs'}", *TINY_EVALUATION]
    assert evaluate_main(argv) == 0
    err = capsys.readouterr().err
    assert f"skipped train run {str(parent / 'b-train')!r}: failed" in err
    assert f"skipped train run {str(parent / 'c-train')!r}: dead" in err
    (evaluation,) = [p for p in parent.iterdir() if p.name.endswith("-evaluate")]
    assert read_manifest(evaluation)["posterior"] == str(
        parent / "a-train" / "posterior.safetensors"
    )


def test_overwrite_of_a_directory_a_live_run_holds_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "run"
    slow = ["--set", "gp.iterations=100000", "--set", "gp.restarts=1"]
    first = _train_process(out, *slow, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while (read_manifest(out) or {}).get("pid") != first.pid:
        assert first.poll() is None
        assert time.monotonic() < deadline
        time.sleep(0.05)
    second = _train_process(
        out, *TINY_TRAINING, "--overwrite", stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    _, stderr = second.communicate(timeout=120)
    assert second.returncode == 2
    assert len(stderr.strip().splitlines()) == 1 and "held by another live run" in stderr
    assert f"pid {first.pid}" in stderr
    assert read_manifest(out)["pid"] == first.pid and read_manifest(out)["status"] == "running"
    first.send_signal(signal.SIGTERM)
    first.communicate(timeout=60)
    assert read_manifest(out)["status"] == "interrupted"
