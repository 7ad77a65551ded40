"""flatgp_torch.execution against the serial loop it must equal: bitwise results for numpy-heavy
tasks and real closed-loop rollouts, task order, errors naming the task, a killed worker, and
no orphan processes after Ctrl-C or SIGTERM (checked from outside, in a separate process)."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import textwrap
import time
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from threadpoolctl import threadpool_info, threadpool_limits

from flatgp_torch.control.clf import lqr_clf
from flatgp_torch.control.controllers import NominalLQR
from flatgp_torch.estimation import FlatStateEKF
from flatgp_torch.execution import ProcessPool, TaskFailed, WorkerLost, run_tasks
from flatgp_torch.execution.chunks import CHUNKS_PER_WORKER, chunk_tasks
from flatgp_torch.execution.pinning import SINGLE_THREAD_ENV
from flatgp_torch.execution.progress import Progress
from flatgp_torch.references import TimeSine
from flatgp_torch.sensors import FlatStateSensor
from flatgp_torch.simulation import Rollout, simulate
from flatgp_torch.systems import make_system
from tests.helpers.budget import examples
from tests.helpers.cli_runs import interruptible

ROOT = Path(__file__).resolve().parents[1]
ROLLOUT_FIELDS = tuple(Rollout.__dataclass_fields__)
# Wall-clock measurements differ between any two runs, serial ones included.
WALL_CLOCK_DIAGNOSTICS = {"solve_time_s"}


def linear_algebra(seed: int) -> dict[str, np.ndarray]:
    """BLAS/LAPACK-heavy work whose rounding depends on how reductions are split."""
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((160, 160))
    spd = a @ a.T + 160 * np.eye(160)
    b = rng.standard_normal((160, 7))
    return {
        "solve": np.linalg.solve(spd, b),
        "cholesky": np.linalg.cholesky(spd),
        "eigvalsh": np.linalg.eigvalsh(spd),
        "power": np.linalg.matrix_power(a / 16.0, 5),
        "sum": np.array([np.sum(a * a, dtype=np.float64)]),
    }


def quadrotor_rollout(seed: int, duration: float = 2.0) -> Rollout:
    """The nominal LQR on the true 1-D quadrotor, position measured with noise, EKF in the loop."""
    plant = make_system("quadrotor_1d")
    nominal = make_system("quadrotor_1d", variant="nominal")
    controller = NominalLQR(nominal, lqr_clf(3, np.diag([20.0, 15.0, 5.0]), 0.1))
    sensor = FlatStateSensor([0], 1e-3, n=3)
    estimator = FlatStateEKF(3, 0.01, sensor, process_noise=10.0)
    return simulate(
        plant,
        controller,
        TimeSine(0.2, 0.5),
        duration=duration,
        control_dt=0.01,
        sim_dt=0.001,
        sensor=sensor,
        estimator=estimator,
        seed=seed,
    )


def sleep_then_return(task: tuple[int, float]) -> int:
    index, seconds = task
    time.sleep(seconds)
    return index


def fail_on(bad: int, task: int) -> int:
    if task == bad:
        raise ZeroDivisionError(f"planted failure in task {task}")
    return task


def kill_self_on(bad: int, task: int) -> int:
    if task == bad:
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.05)
    return task


def worker_pid(task: int) -> tuple[int, int]:
    time.sleep(0.05)
    return task, os.getpid()


def thread_settings(task: int) -> tuple[list[int], dict[str, str | None]]:
    return (
        [pool["num_threads"] for pool in threadpool_info()],
        {name: os.environ.get(name) for name in SINGLE_THREAD_ENV},
    )


def _serial(fn, tasks):
    with threadpool_limits(limits=1):
        return [fn(task) for task in tasks]


def _assert_bitwise(left: np.ndarray, right: np.ndarray) -> None:
    assert left.dtype == right.dtype and left.shape == right.shape
    if left.dtype == object:  # the bytes of an object array are pointers
        assert left.tolist() == right.tolist()
    else:
        assert left.tobytes() == right.tobytes()


def _assert_same_rollout(left: Rollout, right: Rollout) -> None:
    for field in ROLLOUT_FIELDS:
        value = getattr(left, field)
        if isinstance(value, np.ndarray):
            _assert_bitwise(value, getattr(right, field))
    assert left.diagnostics.keys() == right.diagnostics.keys()
    for key in left.diagnostics.keys() - WALL_CLOCK_DIAGNOSTICS:
        _assert_bitwise(left.diagnostics[key], right.diagnostics[key])


@pytest.mark.parametrize("workers", [1, 2])
def test_numpy_heavy_tasks_equal_the_serial_loop_bitwise(workers: int) -> None:
    seeds = list(range(8))
    expected = _serial(linear_algebra, seeds)
    got = run_tasks(linear_algebra, seeds, workers=workers, progress=False)
    assert len(got) == len(expected)
    for left, right in zip(got, expected, strict=True):
        assert left.keys() == right.keys()
        for key in left:
            _assert_bitwise(left[key], right[key])


def test_rollouts_on_two_workers_equal_one_worker_bitwise() -> None:
    seeds = [0, 1, 2, 3, 4, 5]
    one = run_tasks(quadrotor_rollout, seeds, workers=1, progress=False)
    two = run_tasks(quadrotor_rollout, seeds, workers=2, progress=False, chunksize=1)
    for left, right in zip(one, two, strict=True):
        _assert_same_rollout(left, right)
    # The seeds matter (different noise), so equal rows are not equal by accident.
    assert one[0].measurements.tobytes() != one[1].measurements.tobytes()


def test_results_follow_task_order_not_completion_order() -> None:
    tasks = [(index, 0.05 * (5 - index)) for index in range(6)]  # later tasks finish first
    assert run_tasks(sleep_then_return, tasks, workers=2, chunksize=1, progress=False) == list(
        range(6)
    )


def test_workers_are_pinned_to_one_thread() -> None:
    for counts, env in run_tasks(thread_settings, [0, 1], workers=2, chunksize=1, progress=False):
        assert counts and set(counts) == {1}
        assert env == SINGLE_THREAD_ENV


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_task_is_named_with_the_worker_traceback(workers: int) -> None:
    with pytest.raises(TaskFailed) as caught:
        run_tasks(partial(fail_on, 5), list(range(8)), workers=workers, progress=False)
    assert caught.value.index == 5
    assert "task 5 failed: ZeroDivisionError: planted failure in task 5" in str(caught.value)
    assert "in fail_on" in caught.value.traceback_text
    assert 'raise ZeroDivisionError(f"planted failure' in caught.value.traceback_text


def test_a_worker_killed_by_the_os_is_a_clear_error_not_a_hang() -> None:
    start = time.monotonic()
    with pytest.raises(WorkerLost, match="killed by the OS") as caught:
        run_tasks(partial(kill_self_on, 3), list(range(8)), workers=2, chunksize=1, progress=False)
    assert 3 in caught.value.unfinished
    assert time.monotonic() - start < 60


INTERRUPTED_RUN = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from flatgp_torch.execution import run_tasks

    def record_and_sleep(task):
        Path(sys.argv[1], str(os.getpid())).touch()
        time.sleep(600)

    if __name__ == "__main__":
        run_tasks(record_and_sleep, list(range(8)), workers=2, chunksize=1, progress=False)
    """
)


def _alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/stat").read_text().split(") ")[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return status != "Z"


@pytest.mark.parametrize(
    ("signum", "exit_code"), [(signal.SIGINT, -signal.SIGINT), (signal.SIGTERM, 143)]
)
def test_interrupt_cancels_the_run_and_leaves_no_worker_behind(
    tmp_path: Path, signum: int, exit_code: int
) -> None:
    script = tmp_path / "run.py"
    script.write_text(INTERRUPTED_RUN)
    pids = tmp_path / "pids"
    pids.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    command = [sys.executable, str(script), str(pids)]
    with interruptible(command, env=env, stderr=subprocess.PIPE) as parent:
        deadline = time.monotonic() + 60
        while len(list(pids.iterdir())) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        workers = [int(path.name) for path in pids.iterdir()]
        assert len(workers) == 2 and all(_alive(pid) for pid in workers)
        parent.send_signal(signum)
        _, stderr = parent.communicate(timeout=30)
    assert parent.returncode == exit_code, stderr
    if signum == signal.SIGINT:
        assert "KeyboardInterrupt" in stderr
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(pid) for pid in workers)
    assert len(list(pids.iterdir())) == 2  # the pending tasks never started


def test_a_pool_serves_several_calls_and_closes_after_a_failure() -> None:
    with ProcessPool(2) as pool:
        pool.start()
        first = run_tasks(worker_pid, list(range(6)), pool=pool, chunksize=1, progress=False)
        again = run_tasks(linear_algebra, [3, 4], pool=pool, chunksize=1, progress=False)
        second = run_tasks(worker_pid, list(range(6)), pool=pool, chunksize=1, progress=False)
        assert [task for task, _ in first] == list(range(6))
        pids = {pid for _, pid in first}
        assert pids == {pid for _, pid in second} and os.getpid() not in pids
        for left, right in zip(again, _serial(linear_algebra, [3, 4]), strict=True):
            for key in left:
                _assert_bitwise(left[key], right[key])
        with pytest.raises(TaskFailed):
            run_tasks(partial(fail_on, 1), [0, 1, 2], pool=pool, chunksize=1, progress=False)
        assert not any(_alive(pid) for pid in pids)
        with pytest.raises(RuntimeError, match="this ProcessPool is closed"):
            run_tasks(abs, [1, 2], pool=pool, progress=False)


@settings(max_examples=examples(200), deadline=None)
@given(
    size=st.integers(0, 300),
    workers=st.integers(1, 16),
    chunksize=st.one_of(st.none(), st.integers(1, 50)),
)
def test_chunks_partition_the_tasks_in_order(
    size: int, workers: int, chunksize: int | None
) -> None:
    tasks = list(range(size))
    chunks = chunk_tasks(tasks, workers, chunksize)
    assert [task for _, part in chunks for task in part] == tasks
    assert all(start == part[0] for start, part in chunks)
    if chunksize is None and size:
        assert len(chunks) <= CHUNKS_PER_WORKER * workers
        assert max(len(part) for _, part in chunks) == -(-size // (CHUNKS_PER_WORKER * workers))


def test_progress_off_a_tty_writes_one_line_per_tenth_with_an_estimate() -> None:
    stream = io.StringIO()
    with Progress(20, "rollouts", stream=stream) as progress:
        for _ in range(20):
            progress.advance(1)
    lines = stream.getvalue().splitlines()
    assert [line.split(",")[0] for line in lines] == [
        f"rollouts: {2 * k}/20 ({10 * k}%)" for k in range(1, 11)
    ]
    assert all(" elapsed, about " in line and line.endswith(" left") for line in lines)
    assert lines[-1].endswith("about 0.0 s left")


def test_progress_writes_a_heartbeat_line_while_no_task_completes() -> None:
    stream = io.StringIO()
    with Progress(3, "rollouts", stream=stream, interval=0.05):
        time.sleep(0.5)  # a long first task: nothing completes
    lines = stream.getvalue().splitlines()
    assert len(lines) >= 3
    assert all(line.startswith("rollouts: 0/3 (0%), ") for line in lines)
    assert all(line.endswith(" elapsed, no estimate yet") for line in lines)
    time.sleep(0.2)  # the thread stopped with the block: no line after it
    assert stream.getvalue().splitlines() == lines


def test_progress_heartbeat_is_off_when_disabled_and_on_a_tty() -> None:
    for stream, enabled in ((io.StringIO(), False), (_Terminal(), True)):
        with Progress(3, "rollouts", stream=stream, enabled=enabled, interval=0.02) as progress:
            time.sleep(0.15)
            assert progress._heartbeat is None
        assert "elapsed" not in stream.getvalue()


def test_progress_estimate_scales_the_elapsed_time() -> None:
    progress = Progress(10, "fits", enabled=False)
    progress.done = 4
    assert progress.line(8.0) == "fits: 4/10 (40%), 8.0 s elapsed, about 12.0 s left"
    progress.done = 1
    assert progress.line(20.0).endswith("about 3 min 00 s left")


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_on_a_tty_is_a_tqdm_bar() -> None:
    stream = _Terminal()
    with Progress(4, "rollouts", stream=stream) as progress:
        assert progress.bar is not None
        progress.advance(4)
        assert progress.bar.n == 4
    assert "rollouts" in stream.getvalue() and "elapsed" not in stream.getvalue()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"workers": 0}, "execution.workers must be 'auto' or a positive integer, got 0"),
        ({"workers": "many"}, "got 'many'"),
        ({"workers": True}, "got True"),
        ({"backend": "slurm"}, "execution.backend must be one of ['local', 'ray'], got 'slurm'"),
        ({"chunksize": 0}, "chunksize must be a positive integer, got 0"),
    ],
)
def test_invalid_settings_are_one_clear_line(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=r"^.*$") as caught:
        run_tasks(abs, [1, 2], progress=False, **kwargs)
    assert message in str(caught.value) and "\n" not in str(caught.value)


def test_auto_uses_the_usable_cores() -> None:
    assert run_tasks(abs, [-1, -2, -3], workers="auto", progress=False) == [1, 2, 3]
    assert run_tasks(abs, [], workers=2) == []


def test_missing_ray_is_one_line_naming_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r"pip install 'flatgp_torch\[ray\]'"):
        run_tasks(abs, [1], backend="ray", progress=False)


@pytest.mark.slow
def test_a_local_ray_runtime_gives_the_rows_of_one_local_worker() -> None:
    pytest.importorskip("ray")
    seeds = [0, 1, 2, 3]
    local = run_tasks(quadrotor_rollout, seeds, workers=1, progress=False)
    distributed = run_tasks(quadrotor_rollout, seeds, workers=2, backend="ray", progress=False)
    for left, right in zip(local, distributed, strict=True):
        _assert_same_rollout(left, right)
    with pytest.raises(TaskFailed) as caught:
        run_tasks(partial(fail_on, 2), [0, 1, 2, 3], workers=2, backend="ray", progress=False)
    assert caught.value.index == 2 and "in fail_on" in caught.value.traceback_text
    with pytest.raises(WorkerLost, match="killed by the OS"):
        run_tasks(partial(kill_self_on, 1), [0, 1, 2, 3], workers=2, backend="ray", progress=False)
