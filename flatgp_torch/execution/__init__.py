r"""Parallel and distributed execution of independent tasks (rollouts, per-seed fits).

:func:`run_tasks` runs picklable tasks in local worker processes or on a Ray cluster and
returns their results in task order, bit for bit equal to the serial loop.
"""

from __future__ import annotations

from flatgp_torch.execution.chunks import TaskFailed, WorkerLost
from flatgp_torch.execution.local import ProcessPool
from flatgp_torch.execution.tasks import BACKENDS, resolve_workers, run_tasks, usable_cores

__all__ = [
    "BACKENDS",
    "ProcessPool",
    "TaskFailed",
    "WorkerLost",
    "resolve_workers",
    "run_tasks",
    "usable_cores",
]
