r"""Freed memory kept in the process (glibc's ``mallopt``) for the numeric loops of a run.

glibc serves an allocation above ``M_MMAP_THRESHOLD`` (128 KiB at start, raised by the frees
it sees) with a fresh ``mmap``, unmapped again when it is freed, and returns the top of the
heap to the kernel beyond ``M_TRIM_THRESHOLD`` (128 KiB). The temporaries of a batched GP query
(``(m + 1) x B x N`` arrays of a few MiB) or of a Cholesky in training then page-fault in,
4 KiB at a time, on every call, and page faults are expensive on a virtual machine. Measured
on this project's 2-core VM (one BLAS thread, same inputs, separate processes):

====================================================  ===============  =====================
work                                                  glibc defaults   retain_freed_memory()
====================================================  ===============  =====================
1,000 ``AffinePosterior.predict`` queries, N = 250    18.6-19.0 ms     8.9 ms
48 fast-path rollouts of the paper config (a batch)   5.55-5.74 s      5.02-5.46 s
training one seed of ``configs/quadrotor_1d.yaml``     13.5-13.9 s      12.3-12.4 s
====================================================  ===============  =====================

:func:`retain_freed_memory` fixes ``M_MMAP_THRESHOLD`` at :data:`MMAP_THRESHOLD_BYTES` and
``M_TRIM_THRESHOLD`` at :data:`TRIM_THRESHOLD_BYTES`, so a process keeps up to that much freed
heap for its next allocations. The execution layer calls it in every worker it starts (for
the Ray backend: in the worker processes of the cluster, which keep the setting for their
life) and the command-line programs in their own process; a library user's own process is left
alone. It does nothing where the C library is not glibc, has no ``mallopt`` or cannot be
loaded, and reports ``False`` where glibc refuses a value (a 32-bit build caps the mmap
threshold below 32 MiB).
"""

from __future__ import annotations

import functools
import platform

__all__ = ["MMAP_THRESHOLD_BYTES", "TRIM_THRESHOLD_BYTES", "retain_freed_memory"]

#: Allocations up to this size come from the heap, not from a fresh ``mmap`` (glibc's maximum
#: of its own dynamic threshold on 64-bit systems).
MMAP_THRESHOLD_BYTES = 32 * 2**20
#: Free memory at the top of the heap up to this size stays with the process.
TRIM_THRESHOLD_BYTES = 256 * 2**20
# glibc's <malloc.h> parameter numbers.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


@functools.cache
def retain_freed_memory() -> bool:
    """Keep freed memory in this process (module docstring); whether glibc accepted both
    settings (``False`` on another C library). Once per process: later calls return the first
    answer."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        import ctypes

        mallopt = ctypes.CDLL(None).mallopt  # the C library the interpreter already runs on
    except (ImportError, OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    mmap = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
    trim = mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    return mmap == 1 and trim == 1
