r"""What a run records of the machine and the libraries its numbers came from.

Floating-point results depend on more than the code and the config: torch picks its CPU kernels
by the instruction set it finds (``torch.backends.cpu.get_cpu_capability()``: ``AVX2``,
``AVX512``, ...; the environment variable ``ATEN_CPU_CAPABILITY`` overrides it), and kernels of
different vector widths sum in different orders. A marginal likelihood with near-tied optima can
then end in another optimum on another machine (``docs/experiments.md``, session 8: the
exact-target fits of the paper config). :func:`platform_record` is the block a run writes next
to its results, so that a reader can tell which machine produced them:

* ``machine``, ``cpu`` (the model name of ``/proc/cpuinfo``, else ``platform.processor()``) and
  ``simd`` (the instruction-set extensions of :data:`SIMD_FLAGS` the CPU reports, Linux only);
* the versions of Python, numpy and scipy, and of torch with its CPU capability when torch is
  loaded in the process (the record never imports it);
* ``environment``: the variables of :data:`NUMERIC_ENVIRONMENT` that are set.
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np
import scipy

__all__ = ["NUMERIC_ENVIRONMENT", "SIMD_FLAGS", "cpu_description", "platform_record"]

#: Instruction-set extensions worth naming (x86 ``flags``, arm ``Features`` of /proc/cpuinfo).
SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "asimd", "sve")
#: Environment variables that change which kernels or how many threads the libraries use.
NUMERIC_ENVIRONMENT = (
    "ATEN_CPU_CAPABILITY",
    "MKL_CBWR",
    "MKL_ENABLE_INSTRUCTIONS",
    "OPENBLAS_CORETYPE",
    "NPY_DISABLE_CPU_FEATURES",
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
)
_CPUINFO = Path("/proc/cpuinfo")


def cpu_description(cpuinfo: str) -> tuple[str | None, list[str] | None]:
    """The CPU model name and the :data:`SIMD_FLAGS` it reports, read from the text of
    ``/proc/cpuinfo`` (``None`` for what the text does not say)."""
    model, flags = None, None
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if model is None and key == "model name":
            model = value.strip()
        elif flags is None and key in ("flags", "features"):
            present = set(value.split())
            flags = [flag for flag in SIMD_FLAGS if flag in present]
    return model, flags


def platform_record() -> dict[str, Any]:
    """The platform block of a run (module docstring)."""
    try:
        model, flags = cpu_description(_CPUINFO.read_text(encoding="utf-8", errors="replace"))
    except OSError:
        model, flags = None, None
    record: dict[str, Any] = {
        "machine": platform.machine(),
        "cpu": model or platform.processor() or None,
        "simd": flags,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }
    torch = sys.modules.get("torch")
    if torch is not None:
        record["torch"] = torch.__version__
        record["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    environment = {name: os.environ[name] for name in NUMERIC_ENVIRONMENT if name in os.environ}
    if environment:
        record["environment"] = environment
    return record
