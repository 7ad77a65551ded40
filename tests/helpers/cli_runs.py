"""Shared pieces of the CLI tests: the quick config, tiny runs, file snapshots, error checks."""

from __future__ import annotations

import contextlib
import hashlib
import signal
import subprocess
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
QUICK = REPO / "configs" / "quick.yaml"

#: A training run of a few seconds: 1 s of data, 30 points, 5 optimiser steps.
TINY_TRAINING = [
    "--set", "training.duration=1.0",
    "--set", "training.num_points=30",
    "--set", "gp.iterations=5",
    "--set", "gp.restarts=1",
]  # fmt: skip
#: An evaluation of a fraction of a second: one controller, one scenario.
TINY_EVALUATION = [
    "--set", "controllers=[{name: nominal_lqr}]",
    "--set", "evaluation.scenarios=[{kind: t_sin, amplitude: 0.2, omegas: [0.5]}]",
    "--set", "evaluation.input_bounds=[null]",
    "--set", "evaluation.duration=0.5",
    "--set", "evaluation.state_feedback=[ekf]",
]  # fmt: skip


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@contextlib.contextmanager
def interruptible(command: Sequence[str], **options: Any) -> Iterator[subprocess.Popen[str]]:
    """``subprocess.Popen(command)`` whose SIGINT works and which never outlives the test.

    A shell's background job inherits SIGINT ignored, and a Python started with SIGINT ignored
    never raises KeyboardInterrupt: the child gets the default disposition back before it
    starts. On leaving the block the child is killed if it still runs (a failed assertion
    would otherwise leave e.g. a 100,000-step fit behind).
    """
    process = subprocess.Popen(command, text=True, preexec_fn=_default_sigint, **options)
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()


def snapshot(root: Path) -> dict[str, str]:
    """Relative path -> SHA-256 of every file under ``root``."""
    if not root.exists():
        return {}
    return {
        str(path.relative_to(root)): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(root.rglob("*"))
        if path.is_file()
    }


def assert_one_line_error(capsys: pytest.CaptureFixture[str], code: int, *fragments: str) -> str:
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert "Traceback" not in captured.err
    for fragment in fragments:
        assert fragment in lines[0]
    return lines[0]
