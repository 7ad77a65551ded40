r"""Local backend: chunks on a :class:`concurrent.futures.ProcessPoolExecutor`.

Start method ``spawn``: every worker is a fresh interpreter. ``fork`` copies the parent with
whatever threads it runs (torch's and OpenMP's thread pools, a BLAS pool, tqdm's monitor) in
an undefined state, which can deadlock or corrupt a child; ``forkserver`` avoids that too but
keeps a process-wide server whose environment and preloaded modules are fixed at its first use.
``spawn`` has no such shared state and is the start method on every platform (the only one on
Windows, the default on macOS). Its cost, importing the task's modules once per worker, is
paid once per :class:`ProcessPool` (one per call of ``run_tasks`` unless a pool is
passed in), not per task.

Failures: a task's exception arrives as :class:`~flatgp_torch.execution.chunks.TaskFailed`; a
worker that dies (SIGKILL, the OOM killer) breaks the pool, reported as
:class:`~flatgp_torch.execution.chunks.WorkerLost`; on any exception in the parent (Ctrl-C
included) the pending chunks are cancelled and the workers terminated before it propagates.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from flatgp_torch.execution.chunks import Chunk, WorkerLost, run_chunk, unfinished_tasks
from flatgp_torch.execution.pinning import init_pool_worker
from flatgp_torch.execution.progress import Progress

START_METHOD = "spawn"
JOIN_TIMEOUT_S = 5.0


class ProcessPool:
    r"""``workers`` spawned worker processes, kept for several :func:`run_tasks` calls.

    A context manager. Starting the workers (a fresh interpreter importing the task's modules
    each) is the fixed cost of a parallel call; a pipeline that opens one pool for a whole run
    (per-seed fits, then the rollouts) pays it once. A call that fails or is interrupted
    terminates the pool's workers; the pool is closed afterwards.
    """

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.executor: ProcessPoolExecutor | None = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context(START_METHOD),
            initializer=init_pool_worker,
        )

    def start(self) -> ProcessPool:
        """Start every worker now (otherwise they start with the first tasks)."""
        wait([self._live().submit(os.getpid) for _ in range(self.workers)])
        return self

    def _live(self) -> ProcessPoolExecutor:
        if self.executor is None:
            raise RuntimeError("this ProcessPool is closed (shut down, or a run on it failed)")
        return self.executor

    def terminate(self) -> None:
        """Cancel what has not started, then stop the workers that are running a chunk."""
        if self.executor is None:
            return
        executor, self.executor = self.executor, None
        # The executor keeps its worker processes in ``_processes``; Python 3.14 exposes this
        # as ``terminate_workers``, earlier versions have no public way to stop a running task.
        workers = list((executor._processes or {}).values())
        executor.shutdown(wait=False, cancel_futures=True)
        for process in workers:
            process.terminate()
        for process in workers:
            process.join(JOIN_TIMEOUT_S)
            if process.is_alive():
                process.kill()
                process.join()

    def close(self) -> None:
        """Let the workers exit once idle, and wait for them."""
        if self.executor is not None:
            executor, self.executor = self.executor, None
            executor.shutdown(wait=True)

    def __enter__(self) -> ProcessPool:
        return self

    def __exit__(self, *exc_info: object) -> None:
        if exc_info[0] is None:
            self.close()
        else:
            self.terminate()

    def run(
        self, fn: Callable[[Any], Any], chunks: list[Chunk], progress: Progress
    ) -> list[list[Any]]:
        """Run ``chunks`` on the workers; the chunk results in chunk order."""
        executor = self._live()
        results: list[list[Any] | None] = [None] * len(chunks)
        try:
            futures: dict[Future, int] = {
                executor.submit(run_chunk, fn, chunk): index for index, chunk in enumerate(chunks)
            }
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in sorted(finished, key=futures.__getitem__):
                    index = futures[future]
                    try:
                        results[index] = future.result()
                    except BrokenProcessPool as error:
                        lost = unfinished_tasks(chunks, results)
                        raise WorkerLost(lost, str(error)) from None
                    progress.advance(len(chunks[index][1]))
        except BaseException:
            self.terminate()
            raise
        return results  # type: ignore[return-value]
