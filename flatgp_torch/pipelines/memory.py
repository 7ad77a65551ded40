r"""Up-front memory estimate of an evaluation, so that a run that cannot fit is refused at once.

An evaluation of :math:`R` rollouts of :math:`T` control steps keeps, until it writes its
results, one trace per rollout (:math:`t, y, y_{ref}, u`: 4 float64 per step) and, while a
batch of :math:`B` rollouts runs, every array of their :class:`~flatgp_torch.simulation.Rollout`
plus one diagnostics dict per step and rollout:

.. math::

    M = 8 \cdot 4\, R\, T + B\, T \big(8 (7 + d_x + 3 n + k) + 2 + D\big),

with :math:`d_x` the plant's state dimension, :math:`n` its flat order, :math:`k` the
sensor's channels (0 with true-state feedback), the 2 boolean arrays, and :math:`D` the bytes
of one step's diagnostics (the dict, its values and their slot in each stacked object array),
measured on one step of each configured controller.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["MemoryEstimate", "available_memory_bytes", "diagnostics_bytes", "estimate_memory"]

_FLOAT = 8
#: Float64 arrays of one Rollout with one value per step besides x, z_true, z_hat, z_ref and the
#: measurements: t, v_true, v_ref, u, u_commanded, v_hat, clf_condition.
_SCALAR_ARRAYS = 7
#: Boolean arrays of one Rollout (one byte per step): saturated, updated.
_BOOL_ARRAYS = 2
#: Float64 arrays of one trace kept for the report: t, y, y_ref, u.
_TRACE_ARRAYS = 4


def diagnostics_bytes(diagnostics: Mapping[str, Any]) -> int:
    """Bytes one step's diagnostics dict costs: the dict, its values, an object-array slot each."""
    values = sum(sys.getsizeof(value) for value in diagnostics.values())
    return sys.getsizeof(dict(diagnostics)) + values + _FLOAT * len(diagnostics)


@dataclass(frozen=True)
class MemoryEstimate:
    """The terms of the estimate (see the module docstring); :attr:`total_bytes` is :math:`M`."""

    rollouts: int
    steps: int
    batch: int
    bytes_per_batch_step: int

    @property
    def total_bytes(self) -> int:
        traces = _FLOAT * _TRACE_ARRAYS * self.rollouts * self.steps
        return traces + self.batch * self.steps * self.bytes_per_batch_step

    def describe(self) -> str:
        """One line: the total and how it is made up."""
        return (
            f"about {self.total_bytes / 2**30:.3g} GiB ({self.rollouts} rollouts x {self.steps}"
            f" steps x {_FLOAT * _TRACE_ARRAYS} B of traces + {self.batch} rollouts in flight x"
            f" {self.steps} steps x {self.bytes_per_batch_step} B)"
        )


def estimate_memory(
    *,
    rollouts: int,
    steps: int,
    batch: int,
    state_dim: int,
    flat_order: int,
    sensor_dim: int,
    step_diagnostics_bytes: int,
) -> MemoryEstimate:
    """The estimate :math:`M` of an evaluation grid (see the module docstring)."""
    floats = _SCALAR_ARRAYS + state_dim + 3 * flat_order + sensor_dim
    per_step = _FLOAT * floats + _BOOL_ARRAYS + step_diagnostics_bytes
    return MemoryEstimate(rollouts, steps, min(batch, rollouts), per_step)


def available_memory_bytes() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` (Linux), else free physical pages; None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        return None
