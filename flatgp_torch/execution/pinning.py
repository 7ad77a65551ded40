r"""One BLAS/OpenMP thread per worker process.

Parallel workers each running a multi-threaded BLAS oversubscribe the cores, and a reduction
split over a different number of threads can round differently, so a result would depend on
the worker count. Every task therefore runs with one thread, in a worker and in the serial
path alike:

* the environment variables below are set in the worker before the task's own imports, so a
  library loaded later (numpy or torch imported by the task) starts single-threaded;
* :mod:`threadpoolctl` limits the libraries already loaded (those the process start imported).
"""

from __future__ import annotations

import os
import signal

from threadpoolctl import threadpool_limits

from flatgp_torch.execution.allocator import retain_freed_memory

SINGLE_THREAD_ENV: dict[str, str] = {
    name: "1"
    for name in (
        "OMP_NUM_THREADS",
        "OPENBLAS_NUM_THREADS",
        "MKL_NUM_THREADS",
        "VECLIB_MAXIMUM_THREADS",
        "BLIS_NUM_THREADS",
        "NUMEXPR_NUM_THREADS",
    )
}

# Held for the life of the worker: the limits stay in force until the process exits.
_limits: list[threadpool_limits] = []


def pin_threads() -> None:
    """Set :data:`SINGLE_THREAD_ENV` and limit every loaded thread pool to one thread."""
    os.environ.update(SINGLE_THREAD_ENV)
    _limits.append(threadpool_limits(limits=1))


def init_pool_worker() -> None:
    """Initializer of a local pool worker: pin threads, keep freed memory
    (:func:`~flatgp_torch.execution.allocator.retain_freed_memory`) and leave Ctrl-C to the
    parent.

    The terminal delivers SIGINT to the whole process group; the parent cancels the run and
    terminates its workers, so a worker ignores it rather than dying with its own traceback.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    pin_threads()
    retain_freed_memory()
