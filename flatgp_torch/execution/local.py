r"""Local backend: chunks on a :class:`concurrent.futures.ProcessPoolExecutor`.

Start method ``spawn``: every worker is a fresh interpreter. ``fork`` copies the parent with
whatever threads it runs (torch's and OpenMP's thread pools, a BLAS pool, tqdm's monitor) in
an undefined state, which can deadlock or corrupt a child; ``forkserver`` avoids that too but
keeps a process-wide server whose environment and preloaded modules are fixed at its first use.
``spawn`` has no such shared state and is the start method on every platform (the only one on
Windows, the default on macOS). Its cost, importing the task's modules once per worker, is
paid once per call of :func:`run_local`, not per task.

Failures: a task's exception arrives as :class:`~flatgp_torch.execution.chunks.TaskFailed`; a
worker that dies (SIGKILL, the OOM killer) breaks the pool, reported as
:class:`~flatgp_torch.execution.chunks.WorkerLost`; on any exception in the parent (Ctrl-C
included) the pending chunks are cancelled and the workers terminated before it propagates.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from flatgp_torch.execution.chunks import Chunk, WorkerLost, run_chunk, unfinished_tasks
from flatgp_torch.execution.pinning import init_pool_worker
from flatgp_torch.execution.progress import Progress

START_METHOD = "spawn"
JOIN_TIMEOUT_S = 5.0


def _terminate(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started, then stop the workers that are running a chunk."""
    # The executor keeps its worker processes in ``_processes``; Python 3.14 exposes this as
    # ``terminate_workers``, earlier versions have no public way to stop a running task.
    workers = list((pool._processes or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in workers:
        process.terminate()
    for process in workers:
        process.join(JOIN_TIMEOUT_S)
        if process.is_alive():
            process.kill()
            process.join()


def run_local(
    fn: Callable[[Any], Any], chunks: list[Chunk], workers: int, progress: Progress
) -> list[list[Any]]:
    """Run ``chunks`` on ``workers`` spawned processes; the chunk results in chunk order."""
    context = multiprocessing.get_context(START_METHOD)
    pool = ProcessPoolExecutor(
        max_workers=min(workers, len(chunks)), mp_context=context, initializer=init_pool_worker
    )
    results: list[list[Any] | None] = [None] * len(chunks)
    try:
        futures: dict[Future, int] = {
            pool.submit(run_chunk, fn, chunk): index for index, chunk in enumerate(chunks)
        }
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in sorted(finished, key=futures.__getitem__):
                index = futures[future]
                try:
                    results[index] = future.result()
                except BrokenProcessPool as error:
                    raise WorkerLost(unfinished_tasks(chunks, results), str(error)) from None
                progress.advance(len(chunks[index][1]))
    except BaseException:
        _terminate(pool)
        raise
    pool.shutdown(wait=True)
    return results  # type: ignore[return-value]
