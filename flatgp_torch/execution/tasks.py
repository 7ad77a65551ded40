r"""``run_tasks``: independent tasks in worker processes, results in task order.

``run_tasks(fn, tasks)`` equals ``[fn(task) for task in tasks]`` bit for bit, whatever the
worker count and backend:

* every task runs with one BLAS/OpenMP thread (:mod:`~flatgp_torch.execution.pinning`), in
  the serial path too, so no reduction depends on how many threads split it;
* results come back through pickle, which is exact for floats and arrays;
* results are placed by task index, not by completion order.

``fn`` and the tasks must be picklable for ``workers > 1`` (a module-level function or a
:func:`functools.partial` of one; no lambdas or closures) and must not depend on state of
the parent process other than their arguments (a seed travels in the task, not in a global
generator).

``workers``: a positive integer, or ``"auto"`` for the cores this process may use
(:func:`os.sched_getaffinity`; with the Ray backend, the CPUs of the cluster). With the local
backend ``workers=1`` runs in-process, without a pool.

Interrupts: while a pool runs, SIGTERM is turned into the same cleanup as Ctrl-C (pending
tasks cancelled, workers terminated) and then ends the process with ``SystemExit(143)``
(128 + SIGTERM, the shell's convention).
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from types import FrameType
from typing import Literal, TextIO, TypeVar

from threadpoolctl import threadpool_limits

from flatgp_torch.execution.chunks import chunk_tasks, run_chunk
from flatgp_torch.execution.local import ProcessPool
from flatgp_torch.execution.progress import Progress
from flatgp_torch.execution.ray_backend import run_ray

Task = TypeVar("Task")
Result = TypeVar("Result")
Workers = int | Literal["auto"]
Backend = Literal["local", "ray"]
BACKENDS: tuple[str, ...] = ("local", "ray")


class _Terminated(BaseException):
    """SIGTERM received while a pool runs (a BaseException, like KeyboardInterrupt)."""


def usable_cores() -> int:
    """The number of cores this process may run on (its CPU affinity, not the machine's)."""
    return len(os.sched_getaffinity(0))


def resolve_workers(workers: Workers) -> int | None:
    """The worker count ``workers`` stands for, ``None`` for ``"auto"``; ``ValueError`` if invalid."""
    if workers == "auto":
        return None
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"execution.workers must be 'auto' or a positive integer, got {workers!r}")
    return workers


@contextmanager
def _sigterm_as_exception() -> Iterator[None]:
    """Raise :class:`_Terminated` on SIGTERM inside the block (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        raise _Terminated

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    except _Terminated:
        raise SystemExit(128 + signal.SIGTERM) from None
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_tasks(
    fn: Callable[[Task], Result],
    tasks: Sequence[Task],
    *,
    workers: Workers = 1,
    backend: Backend = "local",
    ray_address: str | None = None,
    progress: bool = True,
    label: str = "tasks",
    stream: TextIO | None = None,
    chunksize: int | None = None,
    pool: ProcessPool | None = None,
) -> list[Result]:
    """``[fn(task) for task in tasks]``, run on ``workers`` processes of ``backend``.

    Args:
        fn: called once per task; picklable when ``workers > 1`` or ``backend="ray"``.
        tasks: the independent inputs; picklable likewise.
        workers: a positive integer or ``"auto"`` (see the module docstring).
        backend: ``"local"`` (a process pool on this machine) or ``"ray"``.
        ray_address: the Ray cluster to connect to; default ``RAY_ADDRESS``, else a local
            Ray runtime.
        progress: report completed tasks on ``stream`` (see :mod:`.progress`).
        label: the name of the tasks in the progress output.
        stream: where progress goes; default ``sys.stderr``.
        chunksize: tasks per worker round trip; default from
            :func:`~flatgp_torch.execution.chunks.chunk_tasks`.
        pool: run on these already started local workers (``workers`` is then ignored);
            default a pool of ``workers`` processes for this call alone.

    Returns:
        The results, ``results[i] = fn(tasks[i])``.

    Raises:
        TaskFailed: a task raised; names its index and carries the worker's traceback text.
        WorkerLost: a worker process died (killed by the OS) before its tasks completed.
        ImportError: ``backend="ray"`` without ray installed.
        ValueError: an invalid ``workers``, ``backend`` or ``chunksize``.
    """
    if backend not in BACKENDS:
        raise ValueError(f"execution.backend must be one of {list(BACKENDS)}, got {backend!r}")
    requested = resolve_workers(workers)
    with Progress(len(tasks), label, enabled=progress, stream=stream) as reporter:
        if backend == "ray":
            with _sigterm_as_exception():
                results = run_ray(fn, tasks, requested, reporter, ray_address, chunksize)
            return _flatten(results)
        count = pool.workers if pool is not None else requested or usable_cores()
        chunks = chunk_tasks(tasks, count, chunksize)
        if pool is None and (count == 1 or len(chunks) <= 1):
            with threadpool_limits(limits=1):
                results = []
                for chunk in chunks:
                    results.append(run_chunk(fn, chunk))
                    reporter.advance(len(chunk[1]))
        elif pool is not None:
            with _sigterm_as_exception():
                results = pool.run(fn, chunks, reporter)
        else:
            with _sigterm_as_exception(), ProcessPool(min(count, len(chunks))) as own:
                results = own.run(fn, chunks, reporter)
    return _flatten(results)


def _flatten(chunk_results: list[list[Result]]) -> list[Result]:
    return [result for results in chunk_results for result in results]
