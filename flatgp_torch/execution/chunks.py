r"""Tasks cut into contiguous chunks, and the worker-side loop that runs one chunk.

A chunk is ``(start, tasks)``: the tasks with indices ``start, start + 1, ...``. One chunk is
one round trip to a worker, so the per-task overhead (pickling ``fn``, queueing, the result
transfer) is paid once per chunk. With :data:`CHUNKS_PER_WORKER` chunks per worker the
workers take the next chunk as they finish, so at the end of a run at most one chunk per
worker is still running: the last worker to finish idles the others for at most one chunk,
about :math:`1/\text{CHUNKS\_PER\_WORKER}` of its share. The pipelines' tasks (rollout
batches, training seeds) take seconds each, against a round trip of about a millisecond, so
fine chunks cost nothing and keep both workers busy to the end (a run of fewer than
``CHUNKS_PER_WORKER * workers`` tasks gets one task per chunk).
"""

from __future__ import annotations

import math
import traceback
from collections.abc import Callable, Sequence
from typing import Any

CHUNKS_PER_WORKER = 16


class TaskFailed(RuntimeError):
    r"""Task ``index`` raised; the message carries the worker's traceback text."""

    def __init__(self, index: int, error: str, traceback_text: str) -> None:
        super().__init__(f"task {index} failed: {error}\n\nworker traceback:\n{traceback_text}")
        self.index, self.error, self.traceback_text = index, error, traceback_text

    def __reduce__(self) -> tuple[type[TaskFailed], tuple[int, str, str]]:
        return TaskFailed, (self.index, self.error, self.traceback_text)


class WorkerLost(RuntimeError):
    r"""A worker process died (killed by the OS, e.g. out of memory) before tasks completed."""

    def __init__(self, unfinished: list[int], detail: str) -> None:
        shown = ", ".join(map(str, unfinished[:10])) + (", ..." if len(unfinished) > 10 else "")
        super().__init__(
            f"a worker process died (killed by the OS, e.g. out of memory?); "
            f"{len(unfinished)} tasks did not complete: {shown} ({detail})"
        )
        self.unfinished, self.detail = unfinished, detail

    def __reduce__(self) -> tuple[type[WorkerLost], tuple[list[int], str]]:
        return WorkerLost, (self.unfinished, self.detail)


Chunk = tuple[int, list[Any]]


def chunk_tasks(tasks: Sequence[Any], workers: int, chunksize: int | None = None) -> list[Chunk]:
    r"""Contiguous chunks of ``chunksize`` tasks; default
    :math:`\lceil N / (\text{CHUNKS\_PER\_WORKER} \cdot \text{workers}) \rceil`."""
    if chunksize is None:
        chunksize = max(1, math.ceil(len(tasks) / (CHUNKS_PER_WORKER * workers)))
    if chunksize < 1:
        raise ValueError(f"chunksize must be a positive integer, got {chunksize}")
    return [
        (start, list(tasks[start : start + chunksize])) for start in range(0, len(tasks), chunksize)
    ]


def run_chunk(fn: Callable[[Any], Any], chunk: Chunk) -> list[Any]:
    """``[fn(task) for task in chunk]``; an exception becomes :class:`TaskFailed` of its index."""
    start, tasks = chunk
    results = []
    for offset, task in enumerate(tasks):
        try:
            results.append(fn(task))
        except Exception as error:
            raise TaskFailed(
                start + offset, f"{type(error).__name__}: {error}", traceback.format_exc()
            ) from error
    return results


def unfinished_tasks(chunks: list[Chunk], results: list[list[Any] | None]) -> list[int]:
    """The task indices of the chunks whose ``results`` entry is still ``None``, in order."""
    return [
        start + offset
        for (start, tasks), result in zip(chunks, results, strict=True)
        if result is None
        for offset in range(len(tasks))
    ]
