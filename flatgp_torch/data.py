r"""The GP training set and its file format (``dataset.npz``): arrays plus a JSON header, no pickle.

:class:`TrainingData` holds the samples :math:`(\hat z_k, u_{k-1}, \hat v_k)` the training
experiment (:mod:`flatgp_torch.pipelines.collect`) produced, with the simulator's truth at the
same samples for diagnostics; :func:`evenly_spaced_indices` is the one subsampling rule of the
dataset and of the training split.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flatgp_torch.atomic import atomic_write_bytes

__all__ = ["SCHEMA_VERSION", "TrainingData", "evenly_spaced_indices"]

FloatArray = NDArray[np.float64]

SCHEMA_VERSION = 1
"""Version of the stored dataset layout (``"schema_version"`` of the file's JSON header)."""

_ARRAYS = ("t", "z", "u", "v", "z_true", "v_true")


@dataclass(frozen=True, eq=False)
class TrainingData:
    r"""GP training set :math:`\{(\hat z_i, u_i), \hat v_i\}_{i=1}^N` with its diagnostics.

    Attributes:
        t: ``(N,)`` sample times :math:`t_k` [s].
        z: ``(N, n)`` estimated flat states :math:`\hat z_k` (GP inputs, with ``u``).
        u: ``(N,)`` inputs :math:`u_{k-1}` applied over the step before each sample
            (``(N, m)`` for :math:`m > 1` inputs).
        v: ``(N,)`` estimated flat inputs (GP targets; ``(N, p)`` for :math:`p > 1` flat outputs).
        z_true, v_true: the simulator's truth at the same samples (diagnostics only).
        rmse: offline estimation errors over samples ``1 .. T - 1`` of the run (not only the
            kept ones), keys as in :func:`flatgp_torch.pipelines.collect.collect_training_data`.
        provenance: JSON-serialisable description of how the data were made.
    """

    t: FloatArray
    z: FloatArray
    u: FloatArray
    v: FloatArray
    z_true: FloatArray
    v_true: FloatArray
    rmse: dict[str, float] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in _ARRAYS:
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        size = self.t.shape[0] if self.t.ndim == 1 else -1
        if size < 1:
            raise ValueError(f"t must be a non-empty 1-D array, got shape {self.t.shape}")
        if self.z.ndim != 2 or self.z.shape[0] != size or self.z_true.shape != self.z.shape:
            raise ValueError(
                f"z and z_true must have shape ({size}, n), got {self.z.shape} and {self.z_true.shape}"
            )
        for name in ("u", "v", "v_true"):
            array = getattr(self, name)
            if array.shape[:1] != (size,) or array.ndim > 2 or 0 in array.shape:
                raise ValueError(
                    f"{name} must have shape ({size},) or ({size}, k), got {array.shape}"
                )
        if self.v_true.shape != self.v.shape:
            raise ValueError(f"v_true has shape {self.v_true.shape}, v {self.v.shape}")

    @property
    def num_points(self) -> int:
        """Number of training points :math:`N`."""
        return self.t.shape[0]

    @property
    def num_inputs(self) -> int:
        """``m``."""
        return 1 if self.u.ndim == 1 else self.u.shape[1]

    @property
    def num_outputs(self) -> int:
        """``p``, the number of flat outputs (columns of the targets)."""
        return 1 if self.v.ndim == 1 else self.v.shape[1]

    @property
    def train_x(self) -> FloatArray:
        """GP inputs ``[z, u]``, ``(N, n + m)``."""
        return np.column_stack([self.z, self.u])

    @property
    def train_y(self) -> FloatArray:
        """GP targets ``v``, ``(N,)`` (``(N, p)`` for several flat outputs)."""
        return self.v

    def target_error(self) -> FloatArray:
        r""":math:`\hat v_i - \psi(z_{true,i}, u_i)`, the noise the GP sees on its targets."""
        return self.v - self.v_true

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write an ``.npz`` (arrays + provenance/rmse as a JSON string) atomically; no pickle."""
        header = {
            "schema_version": SCHEMA_VERSION,
            "rmse": self.rmse,
            "provenance": self.provenance,
        }
        buffer = io.BytesIO()
        np.savez(
            buffer, header=np.array(json.dumps(header)), **{k: getattr(self, k) for k in _ARRAYS}
        )
        return atomic_write_bytes(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> TrainingData:
        """Read a dataset written by :meth:`save` (``allow_pickle=False``)."""
        with np.load(Path(path), allow_pickle=False) as archive:
            missing = [k for k in ("header", *_ARRAYS) if k not in archive.files]
            if missing:
                raise ValueError(f"{path} is not a training-data file: missing {missing}")
            header = json.loads(str(archive["header"]))
            arrays = {k: archive[k] for k in _ARRAYS}
        if header.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(
                f"{path}: schema_version {header.get('schema_version')!r}, expected {SCHEMA_VERSION}"
            )
        return cls(**arrays, rmse=header["rmse"], provenance=header["provenance"])


def evenly_spaced_indices(available: int, num_points: int | None) -> NDArray[np.intp]:
    """``num_points`` indices of ``range(available)`` evenly spaced in time, first and last
    included (all of them for ``None``), sorted and unique."""
    if num_points is None:
        return np.arange(available)
    if isinstance(num_points, bool) or not isinstance(num_points, (int, np.integer)):
        raise TypeError(f"num_points must be an integer or None, got {num_points!r}")
    if not 1 <= num_points <= available:
        raise ValueError(f"num_points must be in [1, {available}] for this run, got {num_points}")
    return np.unique(np.round(np.linspace(0, available - 1, num_points)).astype(np.intp))
