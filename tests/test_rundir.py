"""Run directories: exclusive claims across processes, truthful state, paths that stay inside."""

from __future__ import annotations

import json
import multiprocessing
import os
import platform
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from flatgp_torch.rundir import (
    LOCK_FILE,
    RUN_INDEX,
    RunDirectory,
    RunDirectoryError,
    config_runs_dir,
    latest_run,
    read_manifest,
    run_state,
)

CLAIMANTS = 4
TRIALS = 100


def _claim(
    out: str | None, root: str, overwrite: bool, start: Any, done: Any, results: Any
) -> None:
    """One claimant: wait for all, try to claim, report, hold the claim until all have tried."""
    start.wait()
    try:
        run = RunDirectory.create(
            kind="train", config_name="cfg", runs_root=root, out=out, overwrite=overwrite
        )
    except RunDirectoryError as error:
        results.put(("lost", str(error)))
        done.wait()
        return
    results.put(("won", str(run.path)))
    done.wait()
    run.finish()


def _race(tmp_path: Path, out: Path | None, overwrite: bool) -> list[tuple[str, str]]:
    context = multiprocessing.get_context("fork")
    start, done = context.Barrier(CLAIMANTS), context.Barrier(CLAIMANTS)
    results = context.Queue()
    arguments = (None if out is None else str(out), str(tmp_path), overwrite, start, done, results)
    processes = [context.Process(target=_claim, args=arguments) for _ in range(CLAIMANTS)]
    for process in processes:
        process.start()
    outcomes = [results.get(timeout=60) for _ in processes]
    for process in processes:
        process.join(timeout=60)
        assert process.exitcode == 0
    return outcomes


@pytest.mark.parametrize("overwrite", [False, True])
def test_concurrent_claims_of_one_directory_have_exactly_one_winner(
    tmp_path: Path, overwrite: bool
) -> None:
    out = tmp_path / "out"
    for trial in range(TRIALS):
        if overwrite and trial == 0:  # an earlier complete run for the overwrites to replace
            RunDirectory.create(
                kind="train", config_name="cfg", runs_root=tmp_path, out=out
            ).finish()
        outcomes = _race(tmp_path, out, overwrite)
        winners = [detail for outcome, detail in outcomes if outcome == "won"]
        assert len(winners) == 1, (trial, outcomes)
        for outcome, detail in outcomes:
            if outcome == "lost":
                assert "held by another live run" in detail or "already holds files" in detail
        if not overwrite:  # the next trial races for an empty directory again
            shutil.rmtree(out)


def test_concurrent_fresh_runs_get_distinct_directories(tmp_path: Path) -> None:
    outcomes = _race(tmp_path, None, False)
    paths = [detail for outcome, detail in outcomes if outcome == "won"]
    assert len(paths) == CLAIMANTS
    assert len(set(paths)) == CLAIMANTS


def test_manifest_records_pid_host_and_a_live_heartbeat(tmp_path: Path) -> None:
    run = RunDirectory.create(
        kind="train", config_name="cfg", runs_root=tmp_path, heartbeat_interval_s=0.05
    )
    first = read_manifest(run.path)
    assert first["pid"] == os.getpid()
    assert first["host"] == socket.gethostname()
    assert first["platform"]["python"] == platform.python_version()
    assert first["status"] == "running"
    deadline = time.monotonic() + 10
    while read_manifest(run.path)["heartbeat"] == first["heartbeat"]:
        assert time.monotonic() < deadline, "heartbeat never updated"
        time.sleep(0.02)
    run.finish()
    final = read_manifest(run.path)
    time.sleep(0.2)
    assert read_manifest(run.path) == final  # the heartbeat stopped with the run
    assert run_state(final) == "complete"


def test_a_killed_run_is_dead_and_its_directory_is_free(tmp_path: Path) -> None:
    out = tmp_path / "out"
    code = (
        "import sys, time; from flatgp_torch.rundir import RunDirectory;"
        f" RunDirectory.create(kind='train', config_name='cfg', runs_root={str(tmp_path)!r},"
        f" out={str(out)!r}); print('claimed', flush=True); time.sleep(60)"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
    )
    assert child.stdout.readline().strip() == "claimed"
    with pytest.raises(RunDirectoryError, match="held by another live run"):
        RunDirectory.create(
            kind="train", config_name="cfg", runs_root=tmp_path, out=out, overwrite=True
        )
    assert run_state(read_manifest(out)) == "running"
    child.kill()
    child.wait()
    child.stdout.close()
    manifest = read_manifest(out)
    assert manifest["status"] == "running"
    assert run_state(manifest) == "dead"
    # The lock died with the process: an overwrite may now replace the dead run.
    RunDirectory.create(
        kind="train", config_name="cfg", runs_root=tmp_path, out=out, overwrite=True
    ).finish()
    assert read_manifest(out)["status"] == "complete"


def _fake_run(directory: Path, status: str, started: str, **extra: object) -> Path:
    directory.mkdir(parents=True)
    manifest = {"kind": "train", "status": status, "started": started, **extra}
    (directory / "run.json").write_text(json.dumps(manifest))
    (directory / "posterior.safetensors").write_bytes(b"x")
    return directory


def test_latest_run_skips_newer_dead_and_failed_runs_and_says_so(tmp_path: Path) -> None:
    finished = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    gone = int(finished.stdout)
    host = socket.gethostname()
    good = _fake_run(tmp_path / "cfg" / "a", "complete", "2026-01-01T10:00:00")
    _fake_run(tmp_path / "cfg" / "b", "failed", "2026-01-02T10:00:00")
    _fake_run(tmp_path / "cfg" / "c", "running", "2026-01-03T10:00:00", pid=gone, host=host)
    skipped: list[str] = []
    assert (
        latest_run(tmp_path, "cfg", kind="train", requires="posterior.safetensors", skipped=skipped)
        == good
    )
    assert len(skipped) == 2
    assert str(tmp_path / "cfg" / "b") in skipped[0] and skipped[0].endswith(": failed")
    assert skipped[1].endswith(": dead")


def test_latest_run_finds_a_run_written_elsewhere_through_the_index(tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere" / "my-run"
    run = RunDirectory.create(
        kind="train", config_name="cfg", runs_root=tmp_path / "runs", out=elsewhere
    )
    (elsewhere / "posterior.safetensors").write_bytes(b"x")
    run.finish()
    assert json.loads((tmp_path / "runs" / "cfg" / RUN_INDEX).read_text())["runs"] == [
        str(elsewhere.resolve())
    ]
    found = latest_run(tmp_path / "runs", "cfg", kind="train", requires="posterior.safetensors")
    assert found.resolve() == elsewhere.resolve()


def test_a_refused_claim_elsewhere_writes_no_index_entry(tmp_path: Path) -> None:
    """Bad input writes nothing: a claim of a foreign, non-empty ``--out`` directory that is
    refused leaves the runs root untouched (no index file, no config directory)."""
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not a run")
    with pytest.raises(RunDirectoryError, match="already holds files"):
        RunDirectory.create(
            kind="train", config_name="cfg", runs_root=tmp_path / "runs", out=foreign
        )
    assert not (tmp_path / "runs").exists()
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


def test_a_refused_claim_names_the_run_that_holds_the_directory(tmp_path: Path) -> None:
    out = tmp_path / "out"
    RunDirectory.create(kind="train", config_name="cfg", runs_root=tmp_path, out=out).finish()
    with pytest.raises(RunDirectoryError, match=r"a complete train run, pid \d+ on "):
        RunDirectory.create(kind="train", config_name="cfg", runs_root=tmp_path, out=out)


@pytest.mark.parametrize("name", ["/etc", "../outside", "a/b", "..", ""])
def test_config_names_cannot_escape_the_runs_root(tmp_path: Path, name: str) -> None:
    with pytest.raises(RunDirectoryError, match="plain directory name inside runs_root"):
        config_runs_dir(tmp_path, name)
    with pytest.raises(RunDirectoryError):
        RunDirectory.create(kind="train", config_name=name, runs_root=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_overwrite_refuses_a_directory_holding_an_input_of_the_run(tmp_path: Path) -> None:
    out = tmp_path / "out"
    RunDirectory.create(kind="train", config_name="cfg", runs_root=tmp_path, out=out).finish()
    (out / "posterior.safetensors").write_bytes(b"precious")
    with pytest.raises(RunDirectoryError, match="an input of this run"):
        RunDirectory.create(
            kind="evaluate",
            config_name="cfg",
            runs_root=tmp_path,
            out=out,
            overwrite=True,
            inputs=[out / "posterior.safetensors"],
        )
    assert (out / "posterior.safetensors").read_bytes() == b"precious"
    assert sorted(p.name for p in out.iterdir()) == [LOCK_FILE, "posterior.safetensors", "run.json"]
