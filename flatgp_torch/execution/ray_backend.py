r"""Ray backend: the same chunks as Ray tasks, for sweeps that outgrow one machine.

``ray.init(address=...)`` with the address given, else ``RAY_ADDRESS``, else a local runtime
with ``workers`` CPUs (started here and shut down afterwards; a runtime that is already
initialised is used as it is and left running). Each chunk is one ``ray.remote`` task with
``num_cpus=1`` that pins its BLAS/OpenMP threads like a local worker and then runs
:func:`~flatgp_torch.execution.chunks.run_chunk`; ``fn`` is put into the object store once.
Tasks are not retried: a worker the OS kills is reported as
:class:`~flatgp_torch.execution.chunks.WorkerLost`, not silently run again. On a cluster, the
nodes need ``flatgp_torch`` importable (installed, or shipped with a Ray ``runtime_env``).

Ray is optional: ``pip install 'flatgp_torch[ray]'``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

from flatgp_torch.execution.allocator import retain_freed_memory
from flatgp_torch.execution.chunks import (
    Chunk,
    TaskFailed,
    WorkerLost,
    chunk_tasks,
    run_chunk,
    unfinished_tasks,
)
from flatgp_torch.execution.pinning import pin_threads
from flatgp_torch.execution.progress import Progress


def import_ray() -> ModuleType:
    """The ``ray`` module, or one line saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ImportError(
            "execution backend 'ray' needs the optional dependency ray: "
            "pip install 'flatgp_torch[ray]'"
        ) from None
    return ray


def _pinned_chunk(fn: Callable[[Any], Any], chunk: Chunk) -> list[Any]:
    pin_threads()
    retain_freed_memory()
    return run_chunk(fn, chunk)


def _connect(ray: ModuleType, address: str | None, workers: int) -> bool:
    """Initialise Ray unless it already is; whether this call started it."""
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address is None:
        ray.init(num_cpus=workers, include_dashboard=False, configure_logging=False)
    else:
        ray.init(address=address, configure_logging=False)
    return True


def run_ray(
    fn: Callable[[Any], Any],
    tasks: Sequence[Any],
    workers: int | None,
    progress: Progress,
    address: str | None,
    chunksize: int | None = None,
) -> list[list[Any]]:
    """Run ``tasks`` in chunks as Ray tasks; the chunk results in chunk order.

    ``workers=None`` sizes the chunks for the cluster's CPUs (and starts a local runtime
    with all usable cores).
    """
    ray = import_ray()
    started = _connect(ray, address, workers or len(os.sched_getaffinity(0)))
    remote = ray.remote(num_cpus=1, max_retries=0)(_pinned_chunk)
    refs: list[Any] = []
    try:
        cpus = workers or int(ray.cluster_resources().get("CPU", 1))
        chunks = chunk_tasks(tasks, cpus, chunksize)
        results: list[list[Any] | None] = [None] * len(chunks)
        fn_ref = ray.put(fn)
        refs = [remote.remote(fn_ref, chunk) for chunk in chunks]
        position = {ref: index for index, ref in enumerate(refs)}
        pending = list(refs)
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            index = position[finished[0]]
            try:
                results[index] = ray.get(finished[0])
            except ray.exceptions.RayTaskError as error:
                if isinstance(error.cause, TaskFailed):
                    raise error.cause from None
                raise
            except (
                ray.exceptions.WorkerCrashedError,
                ray.exceptions.NodeDiedError,
                ray.exceptions.OutOfMemoryError,
            ) as error:
                lost = unfinished_tasks(chunks, results)
                raise WorkerLost(lost, type(error).__name__) from None
            progress.advance(len(chunks[index][1]))
    except BaseException:
        for ref in refs:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
    return results  # type: ignore[return-value]
