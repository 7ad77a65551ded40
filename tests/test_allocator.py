"""retain_freed_memory: the kernel's page-fault counter shows freed temporaries reused, in a fresh
process and in every pool worker."""

from __future__ import annotations

import os
import platform
import resource
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from flatgp_torch.execution import run_tasks

pytestmark = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only"
)


def _faults_of_temporaries(_: object = None) -> int:
    """Minor page faults of 20 rounds of four 2 MiB temporaries alive at once (after one
    round to warm up): what a chunk of a batched posterior query allocates."""

    def work() -> float:
        arrays = [np.ones(2**18) for _ in range(4)]
        return sum(float(a[0]) for a in arrays)

    work()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        work()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


_PROBE = textwrap.dedent(
    """
    import sys
    from tests.test_allocator import _faults_of_temporaries
    from flatgp_torch.execution.allocator import retain_freed_memory
    applied = retain_freed_memory() if sys.argv[1] == "retain" else None
    print(applied, _faults_of_temporaries())
    """
)


REPO = Path(__file__).resolve().parents[1]


def _probe(mode: str) -> tuple[str, int]:
    """Run the probe in a fresh interpreter with glibc's defaults (no ``MALLOC_*`` tuning)."""
    env = {
        key: value
        for key, value in os.environ.items()
        if not key.startswith("MALLOC_") and key != "GLIBC_TUNABLES"
    }
    done = subprocess.run(
        [sys.executable, "-c", _PROBE, mode],
        capture_output=True,
        text=True,
        check=True,
        cwd=REPO,
        env=env,
    )
    applied, faults = done.stdout.split()
    return applied, int(faults)


def test_glibc_defaults_fault_every_page_in_again_and_retention_faults_none() -> None:
    pages = 20 * 4 * (2 * 2**20 // resource.getpagesize())
    applied, default = _probe("default")
    assert applied == "None" and default > 0.5 * pages  # each round maps its pages anew
    applied, retained = _probe("retain")
    assert applied == "True" and retained < 0.01 * pages


def _worker_faults(_: object) -> tuple[int, int]:
    return os.getpid(), _faults_of_temporaries()


def test_pool_workers_keep_freed_memory() -> None:
    pages = 20 * 4 * (2 * 2**20 // resource.getpagesize())
    results = run_tasks(_worker_faults, [0, 1], workers=2, label="probe", progress=False)
    assert all(pid != os.getpid() for pid, _ in results)  # measured in the workers
    assert max(faults for _, faults in results) < 0.01 * pages, results
