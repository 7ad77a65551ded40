r"""Measurement models on the augmented flat state :math:`s = [z, v]` (:math:`n + 1` entries;
:math:`n + p` for :math:`p` flat outputs, the stacked chains :math:`z` then :math:`v \in \mathbb R^p`).

A sensor returns :math:`y = h(s) + \varepsilon`, :math:`\varepsilon \sim \mathcal N(0,
\operatorname{diag}(\sigma^2))`; with probability ``dropout`` a whole sample is lost and
returned as NaN (the estimator then skips its update). :meth:`Sensor.jacobian` gives
:math:`\partial h / \partial s` for the EKF. ``h``, ``jacobian`` and ``measure`` accept one
state ``(n + 1,)`` or a batch ``(..., n + 1)``.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatgp_torch.systems import FlatSystem

FloatArray = NDArray[np.float64]

__all__ = ["SENSORS", "FlatStateSensor", "PendulumTipSensor", "Sensor", "make_sensor"]


def _noise_vector(noise_std: ArrayLike, dim: int) -> FloatArray:
    std = np.asarray(noise_std, dtype=np.float64)
    if std.ndim == 0 or std.shape == (1,):
        std = np.full(dim, float(std.reshape(())))
    if std.shape != (dim,) or not np.all(np.isfinite(std)) or np.any(std < 0):
        raise ValueError(
            f"noise_std must be one value or {dim} finite values >= 0, got {np.asarray(noise_std).tolist()}"
        )
    return std


def _probability(dropout: float) -> float:
    value = float(dropout)
    if not 0.0 <= value < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout!r}")
    return value


class Sensor(abc.ABC):
    """A measurement model :math:`y = h(s) + \\varepsilon` with i.i.d. sample dropout.

    Attributes:
        dim: number of measured channels :math:`k`.
        noise_std: ``(k,)`` standard deviations :math:`\\sigma`.
        dropout: probability that a sample is lost (all channels NaN).
    """

    dim: int
    noise_std: FloatArray
    dropout: float

    @abc.abstractmethod
    def h(self, s: ArrayLike) -> FloatArray:
        """Noise-free measurement, ``(..., k)``."""

    @abc.abstractmethod
    def jacobian(self, s: ArrayLike) -> FloatArray:
        r""":math:`\partial h / \partial s`, ``(..., k, n + p)``."""

    def _parameters(self) -> tuple[Any, ...] | None:
        """What defines the model besides its type, for ``==``; ``None``: only itself."""
        return None

    def __eq__(self, other: object) -> bool:
        if self is other:
            return True
        if not isinstance(other, Sensor) or type(other) is not type(self):
            return NotImplemented
        key = self._parameters()
        return key is not None and key == other._parameters()

    def __hash__(self) -> int:
        key = self._parameters()
        return id(self) if key is None else hash((type(self), key))

    def measure(self, s_true: ArrayLike, rng: np.random.Generator) -> FloatArray:
        """``h(s_true)`` plus Gaussian noise; NaN for a dropped sample.

        The noise and the dropout draws are always taken from ``rng`` (``k`` normals, then
        one uniform per sample), so the random stream does not depend on ``dropout``.
        """
        clean = self.h(s_true)
        return self._corrupt(clean, rng.standard_normal(clean.shape), rng.random(clean.shape[:-1]))

    def measure_each(self, s_true: ArrayLike, rngs: Sequence[np.random.Generator]) -> FloatArray:
        """Row ``i`` of ``s_true`` (B, n + p) measured with ``rngs[i]``, (B, k): ``h`` evaluated
        once for the batch, then each row's draws in :meth:`measure`'s order, so row ``i`` is
        ``measure(s_true[i], rngs[i])`` for an ``h`` that treats rows alone (the shipped ones)."""
        clean = self.h(s_true)
        if clean.shape != (len(rngs), self.dim):
            raise ValueError(f"s_true must have one row per generator, got {np.shape(s_true)}")
        normals = np.empty(clean.shape)
        uniforms = np.empty(len(rngs))
        for i, rng in enumerate(rngs):
            rng.standard_normal(out=normals[i])
            uniforms[i] = rng.random()
        return self._corrupt(clean, normals, uniforms)

    def _corrupt(self, clean: FloatArray, normals: FloatArray, uniforms: ArrayLike) -> FloatArray:
        """Noise ``noise_std * normals`` added to ``clean``; NaN where ``uniforms < dropout``."""
        noisy = clean + self.noise_std * normals
        dropped = np.asarray(uniforms) < self.dropout
        return np.where(dropped[..., None], np.nan, noisy)


def _flat_states(s: ArrayLike, size: int | None = None) -> FloatArray:
    array = np.asarray(s, dtype=np.float64)
    if array.ndim == 0 or (size is not None and array.shape[-1] != size):
        expected = "n + 1" if size is None else str(size)
        raise ValueError(f"s must have shape (..., {expected}), got {array.shape}")
    return array


class FlatStateSensor(Sensor):
    r"""Direct, linear measurement of selected entries of :math:`s = [z, v]`: :math:`h(s) = s_I`.

    Args:
        indices: measured entries of ``s`` (0 is the flat output :math:`y`, ``n`` is :math:`v`;
            with ``p`` outputs, ``s = [z, v]`` has the stacked chains first, the ``p`` flat
            inputs at ``n .. n + p - 1``).
        noise_std: one standard deviation per index (a single value is broadcast).
        n: flat order of the system (:math:`\sum_i n_i`), so that ``s`` has ``n + p`` entries.
        dropout: probability that a sample is lost.
        num_outputs: ``p``, the number of flat outputs (of flat inputs in ``s``).
    """

    def __init__(
        self,
        indices: Sequence[int],
        noise_std: ArrayLike,
        n: int,
        dropout: float = 0.0,
        num_outputs: int = 1,
    ) -> None:
        for name, value in (("n", n), ("num_outputs", num_outputs)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        self.n, self.num_outputs = int(n), int(num_outputs)
        size = self.n + self.num_outputs
        selected = [int(i) for i in np.atleast_1d(indices)]
        if not selected or len(set(selected)) != len(selected):
            raise ValueError(f"indices must be non-empty and distinct, got {indices!r}")
        if any(not 0 <= i < size for i in selected):
            entries = "n + 1" if self.num_outputs == 1 else "n + p"
            raise ValueError(
                f"indices must lie in [0, {size - 1}] (s has {entries} entries), got {indices!r}"
            )
        self.indices = tuple(selected)
        self.dim = len(selected)
        self.noise_std = _noise_vector(noise_std, self.dim)
        self.dropout = _probability(dropout)
        self._size = size
        self._columns = np.array(self.indices)
        self._selection = np.eye(size)[self._columns]

    def _parameters(self) -> tuple[Any, ...]:
        return (self.indices, self.n, self.num_outputs, tuple(self.noise_std), self.dropout)

    def h(self, s: ArrayLike) -> FloatArray:
        return _flat_states(s, self._size)[..., self._columns]

    def jacobian(self, s: ArrayLike) -> FloatArray:
        result = np.empty((*_flat_states(s, self._size).shape[:-1], self.dim, self._size))
        result[...] = self._selection
        return result


class PendulumTipSensor(Sensor):
    r"""Position of a pendulum's tip, :math:`h(s) = (l \sin z_1,\ -l \cos z_1)`.

    The angle :math:`z_1 = \theta` is measured from the downward vertical; only the first
    entry of ``s`` enters :math:`h`, so the Jacobian has two non-zero entries,
    :math:`(l \cos z_1,\ l \sin z_1)` in column 0, and as many columns as ``s`` has entries.

    Args:
        length: distance from the pivot to the measured point [m].
        noise_std: one value or two, for the horizontal and vertical coordinates.
        dropout: probability that a sample is lost.
    """

    dim = 2

    def __init__(self, length: float, noise_std: ArrayLike, dropout: float = 0.0) -> None:
        self.length = float(length)
        if not (math.isfinite(self.length) and self.length > 0):
            raise ValueError(f"length must be finite and > 0, got {length!r}")
        self.noise_std = _noise_vector(noise_std, self.dim)
        self.dropout = _probability(dropout)

    def _parameters(self) -> tuple[Any, ...]:
        return (self.length, tuple(self.noise_std), self.dropout)

    def h(self, s: ArrayLike) -> FloatArray:
        angle = _flat_states(s)[..., 0]
        return self.length * np.stack([np.sin(angle), -np.cos(angle)], axis=-1)

    def jacobian(self, s: ArrayLike) -> FloatArray:
        states = _flat_states(s)
        angle = states[..., 0]
        result = np.zeros((*states.shape[:-1], self.dim, states.shape[-1]))
        result[..., 0, 0] = self.length * np.cos(angle)
        result[..., 1, 0] = self.length * np.sin(angle)
        return result


SENSORS: dict[str, frozenset[str]] = {
    "flat_state": frozenset({"indices", "noise_std", "dropout"}),
    "pendulum_tip": frozenset({"length", "noise_std", "dropout"}),
}
"""Sensor kinds understood by :func:`make_sensor` and the keys each accepts."""


def make_sensor(spec: Mapping[str, Any], system: FlatSystem) -> Sensor:
    """Build a sensor for ``system`` from ``{"kind": ..., "noise_std": ..., ...}``.

    Kinds:
        ``"flat_state"``: :class:`FlatStateSensor` with ``indices`` (default: the whole flat
        state, entries ``0 .. n-1``) on ``n = system.flat_order`` and the system's
        ``num_outputs`` flat inputs.
        ``"pendulum_tip"``: :class:`PendulumTipSensor`; only for the ``pendulum`` system,
        ``length`` defaults to the system's rod length.

    Both take ``noise_std`` (required) and ``dropout`` (default 0).

    Raises:
        ValueError: unknown ``kind`` or key, missing ``noise_std``, or a kind that does not
            fit ``system``.
    """
    arguments = dict(spec)
    kind = arguments.pop("kind", None)
    if kind not in SENSORS:
        raise ValueError(f"sensor kind must be one of {', '.join(SENSORS)}, got {kind!r}")
    unknown = sorted(set(arguments) - SENSORS[kind])
    if unknown:
        raise ValueError(
            f"unknown parameter {unknown[0]!r} for sensor {kind!r}; valid: {', '.join(sorted(SENSORS[kind]))}"
        )
    if "noise_std" not in arguments:
        raise ValueError(f"sensor {kind!r} needs parameter 'noise_std'")
    dropout = arguments.get("dropout", 0.0)
    if kind == "flat_state":
        indices = arguments.get("indices", range(system.flat_order))
        return FlatStateSensor(
            indices, arguments["noise_std"], system.flat_order, dropout, system.num_outputs
        )
    if system.name != "pendulum":
        raise ValueError(f"sensor 'pendulum_tip' needs the pendulum system, got {system.name!r}")
    length = arguments.get("length", system.params.length)
    return PendulumTipSensor(length, arguments["noise_std"], dropout)
