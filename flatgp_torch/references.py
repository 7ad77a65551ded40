r"""Reference trajectories :math:`y_{ref}(t)` with exact derivatives of any order.

A flat tracking controller of order :math:`n` needs the reference flat state
:math:`z_{ref} = [y_{ref}, \dot y_{ref}, \dots, y_{ref}^{(n-1)}]` and the reference flat
input :math:`v_{ref} = y_{ref}^{(n)}`; :meth:`Reference.flat` returns both. All derivatives
are closed-form (no numerical differentiation) and vectorised over an array of times.

A system with :math:`p` flat outputs of orders :math:`(n_1, \dots, n_p)` tracks a
:class:`PerAxisReference`, one scalar reference per output (``num_outputs = p``): the planar
:class:`Circle`, :class:`FigureEight` and :class:`PerAxisTimeSine`. Its
:meth:`~PerAxisReference.flat` stacks the chains as the flat state of :class:`~flatgp_torch.systems.FlatSystem` does.

>>> ref = make_reference({"kind": "t_sin", "amplitude": 1.0, "omega": 1.0})
>>> z_ref, v_ref = ref.flat(0.5, n=3)
>>> circle = make_reference({"kind": "circle", "radius": 1.0, "omega": 0.5})
>>> z_ref, v_ref = circle.flat(0.5, n=(3, 3))     # (6,), (2,)
"""

from __future__ import annotations

import abc
import functools
import inspect
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.polynomial import Polynomial
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "REFERENCES",
    "Circle",
    "FigureEight",
    "PerAxisReference",
    "PerAxisTimeSine",
    "Reference",
    "Sinusoid",
    "SmoothStep",
    "SumOfSines",
    "TabulatedReference",
    "TimeSine",
    "make_reference",
]


def _finite(name: str, value: Any) -> float:
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return number


def _finite_vector(name: str, values: ArrayLike) -> FloatArray:
    array = np.atleast_1d(np.asarray(values, dtype=np.float64))
    if array.ndim != 1 or array.size == 0 or not np.all(np.isfinite(array)):
        raise ValueError(
            f"{name} must be a non-empty 1-D sequence of finite numbers, got {values!r}"
        )
    return array


def _check_order(order: int, name: str = "order") -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {order!r}")
    return int(order)


class Reference(abc.ABC):
    """A smooth scalar reference :math:`y_{ref}(t)` with closed-form derivatives."""

    num_outputs: int = 1

    @abc.abstractmethod
    def _derivatives(self, t: FloatArray, order: int) -> FloatArray:
        """``(..., order + 1)`` derivatives at validated float64 times ``t``."""

    def derivatives(self, t: ArrayLike, order: int) -> FloatArray:
        r""":math:`[y, \dot y, \dots, y^{(order)}]` at ``t``: shape ``t.shape + (order + 1,)``."""
        times = np.asarray(t, dtype=np.float64)
        if not np.isfinite(times).all():  # the method: ~4x cheaper than np.all for one t
            raise ValueError("t must be finite")
        return self._derivatives(times, _check_order(order))

    def flat(self, t: ArrayLike, n: int) -> tuple[FloatArray, FloatArray]:
        """Reference flat state ``z_ref`` ``(..., n)`` and flat input ``v_ref`` ``(...)``."""
        if _check_order(n, "n") < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        stacked = self.derivatives(t, n)
        return stacked[..., :n], stacked[..., n]


class SumOfSines(Reference):
    r""":math:`y(t) = c + \sum_i A_i \sin(\omega_i t + \varphi_i)`.

    .. math::

        y^{(k)}(t) = \sum_i A_i\, \omega_i^k \sin\!\big(\omega_i t + \varphi_i + k\pi/2\big)
        \quad (k \ge 1).

    Args:
        amplitudes: :math:`A_i`.
        omegas: angular frequencies :math:`\omega_i` [rad/s].
        phases: :math:`\varphi_i` [rad] (default all zero).
        offset: constant :math:`c`.
    """

    def __init__(
        self,
        amplitudes: Sequence[float],
        omegas: Sequence[float],
        phases: Sequence[float] | None = None,
        offset: float = 0.0,
    ) -> None:
        self.amplitudes = _finite_vector("amplitudes", amplitudes)
        self.omegas = _finite_vector("omegas", omegas)
        zeros = np.zeros_like(self.amplitudes)
        self.phases = zeros if phases is None else _finite_vector("phases", phases)
        self.offset = _finite("offset", offset)
        if not self.amplitudes.shape == self.omegas.shape == self.phases.shape:
            raise ValueError(
                "amplitudes, omegas and phases must have the same length, got "
                f"{self.amplitudes.size}, {self.omegas.size}, {self.phases.size}"
            )

    def _derivatives(self, t: FloatArray, order: int) -> FloatArray:
        k = np.arange(order + 1, dtype=np.float64)
        # (..., order + 1, components)
        angle = self.omegas * t[..., None, None] + self.phases + k[:, None] * (np.pi / 2)
        terms = self.amplitudes * self.omegas ** k[:, None] * np.sin(angle)
        result = terms.sum(axis=-1)
        result[..., 0] += self.offset
        return result


class Sinusoid(SumOfSines):
    r""":math:`y(t) = c + A \sin(\omega t + \varphi)`."""

    def __init__(
        self, amplitude: float, omega: float, phase: float = 0.0, offset: float = 0.0
    ) -> None:
        super().__init__(
            [_finite("amplitude", amplitude)],
            [_finite("omega", omega)],
            [_finite("phase", phase)],
            offset,
        )


class TimeSine(Reference):
    r"""The paper's training reference :math:`y(t) = A\, t \sin(\omega t)`.

    By Leibniz' rule with :math:`g = A \sin(\omega t)`,
    :math:`y^{(k)} = t\, g^{(k)} + k\, g^{(k-1)}`, where
    :math:`g^{(j)} = A \omega^j \sin(\omega t + j\pi/2)`.
    """

    def __init__(self, amplitude: float, omega: float) -> None:
        self.amplitude = _finite("amplitude", amplitude)
        self.omega = _finite("omega", omega)

    def _derivatives(self, t: FloatArray, order: int) -> FloatArray:
        k, scale, phase = self._constants(order)
        t_col = t[..., None]
        g = scale * np.sin(self.omega * t_col + phase)  # g^(j), j = -1 .. order
        # k * g^(k-1) vanishes at k = 0, whatever g^(-1) evaluates to.
        return t_col * g[..., 1:] + k * g[..., :-1]

    @functools.cache  # noqa: B019 (a few orders per instance, which lives as long as its run)
    def _constants(self, order: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        r"""``k = 0 .. order`` and, for :math:`j = -1 .. order`, :math:`A \omega^j` and
        :math:`j \pi / 2`: what every evaluation of ``order`` derivatives shares."""
        j = np.arange(-1, order + 1, dtype=np.float64)
        return j[1:], self.amplitude * self.omega**j, j * (np.pi / 2)


class SmoothStep(Reference):
    r"""A polynomial transition from ``offset`` to ``offset + height`` over ``[start, start + duration]``.

    .. math::

        y(t) = c + H\, S_m\!\Big(\frac{t - t_0}{\Delta}\Big), \qquad
        S_m(s) = s^{m+1} \sum_{j=0}^{m} \binom{m + j}{j} \binom{2m + 1}{m - j} (-s)^j
        \ \text{on } [0, 1],

    constant outside. :math:`S_m` is the unique polynomial of degree :math:`2m + 1` with
    :math:`S_m(0) = 0`, :math:`S_m(1) = 1` and vanishing derivatives of orders
    :math:`1, \dots, m` at both ends, so :math:`y` is :math:`C^m` (``smoothness = m``).
    Derivatives are exact at every order; those of order :math:`> m` jump at the ends.
    Pick ``smoothness >= n`` for a continuous :math:`v_{ref}` on a system of order
    :math:`n`.

    Args:
        height: :math:`H`.
        start: :math:`t_0` [s].
        duration: :math:`\Delta > 0` [s].
        offset: :math:`c`.
        smoothness: :math:`m \ge 1`.
    """

    def __init__(
        self,
        height: float,
        start: float,
        duration: float,
        offset: float = 0.0,
        smoothness: int = 6,
    ) -> None:
        self.height = _finite("height", height)
        self.start = _finite("start", start)
        self.duration = _finite("duration", duration)
        if self.duration <= 0:
            raise ValueError(f"duration must be > 0, got {duration!r}")
        self.offset = _finite("offset", offset)
        m = _check_order(smoothness, "smoothness")
        if m < 1:
            raise ValueError(f"smoothness must be >= 1, got {smoothness!r}")
        self.smoothness = m
        coefficients = np.zeros(2 * m + 2)
        for j in range(m + 1):
            coefficients[m + 1 + j] = (-1) ** j * math.comb(m + j, j) * math.comb(2 * m + 1, m - j)
        self._profile = Polynomial(coefficients)

    def _derivatives(self, t: FloatArray, order: int) -> FloatArray:
        s = (t - self.start) / self.duration
        inside = (s > 0.0) & (s < 1.0)
        clipped = np.clip(s, 0.0, 1.0)
        result = np.empty((*t.shape, order + 1))
        result[..., 0] = self.offset + self.height * self._profile(clipped)
        profile = self._profile
        for k in range(1, order + 1):
            profile = profile.deriv()
            value = self.height / self.duration**k * profile(clipped)
            result[..., k] = np.where(inside, value, 0.0)
        return result


class PerAxisReference(Reference):
    r"""A reference for :math:`p` flat outputs, one scalar :class:`Reference` per axis.

    :meth:`derivatives` is ``(..., p, order + 1)``; :meth:`flat` takes the orders
    :math:`(n_1, \dots, n_p)` (one int: the same order on every axis) and returns the stacked
    chains :math:`z_{ref} = [y_1, \dots, y_1^{(n_1 - 1)}, \dots, y_p, \dots, y_p^{(n_p - 1)}]`
    and :math:`v_{ref} = (y_1^{(n_1)}, \dots, y_p^{(n_p)})`, shape ``(..., p)``.
    """

    def __init__(self, axes: Sequence[Reference]) -> None:
        if len(axes) < 1 or any(axis.num_outputs != 1 for axis in axes):
            raise ValueError("a per-axis reference needs one or more scalar references")
        self.axes = tuple(axes)
        self.num_outputs = len(self.axes)

    def _derivatives(self, t: FloatArray, order: int) -> FloatArray:
        return np.stack([axis._derivatives(t, order) for axis in self.axes], axis=-2)

    def flat(self, t: ArrayLike, n: int | Sequence[int]) -> tuple[FloatArray, FloatArray]:
        orders = (n,) * self.num_outputs if isinstance(n, (int, np.integer)) else tuple(n)
        if len(orders) != self.num_outputs:
            raise ValueError(f"n must give {self.num_outputs} orders, got {n!r}")
        chains = [axis.flat(t, order) for axis, order in zip(self.axes, orders, strict=True)]
        z_ref = np.concatenate([z for z, _ in chains], axis=-1)
        return z_ref, np.stack([v for _, v in chains], axis=-1)


class Circle(PerAxisReference):
    r"""The circle :math:`(c_x + R\cos(\omega t + \varphi), c_z + R\sin(\omega t + \varphi))`.

    Each axis is a :class:`Sinusoid` (:math:`\cos a = \sin(a + \pi/2)`).
    """

    def __init__(
        self,
        radius: float,
        omega: float,
        phase: float = 0.0,
        center_x: float = 0.0,
        center_z: float = 0.0,
    ) -> None:
        phase = _finite("phase", phase)
        super().__init__(
            [
                Sinusoid(radius, omega, phase + np.pi / 2, center_x),
                Sinusoid(radius, omega, phase, center_z),
            ]
        )


class FigureEight(PerAxisReference):
    r"""The figure eight (1:2 Lissajous curve)
    :math:`(c_x + A_x \sin\omega t,\ c_z + A_z \sin 2\omega t)`, each axis a :class:`Sinusoid`."""

    def __init__(
        self,
        amplitude_x: float,
        amplitude_z: float,
        omega: float,
        center_x: float = 0.0,
        center_z: float = 0.0,
    ) -> None:
        omega = _finite("omega", omega)
        super().__init__(
            [
                Sinusoid(amplitude_x, omega, 0.0, center_x),
                Sinusoid(amplitude_z, 2.0 * omega, 0.0, center_z),
            ]
        )


class PerAxisTimeSine(PerAxisReference):
    r"""The paper's training reference on every axis: :math:`y_i(t) = A_i\, t \sin(\omega_i t)`."""

    def __init__(self, amplitudes: Sequence[float], omegas: Sequence[float]) -> None:
        amplitudes_array = _finite_vector("amplitudes", amplitudes)
        omegas_array = _finite_vector("omegas", omegas)
        if amplitudes_array.shape != omegas_array.shape:
            raise ValueError(
                f"amplitudes and omegas must have the same length, got "
                f"{amplitudes_array.size} and {omegas_array.size}"
            )
        super().__init__(
            [TimeSine(a, w) for a, w in zip(amplitudes_array, omegas_array, strict=True)]
        )


REFERENCES: dict[str, type[Reference]] = {
    "sin": Sinusoid,
    "t_sin": TimeSine,
    "smooth_step": SmoothStep,
    "sum_of_sines": SumOfSines,
    "circle": Circle,
    "figure_eight": FigureEight,
    "per_axis_t_sin": PerAxisTimeSine,
}


def make_reference(spec: Mapping[str, Any]) -> Reference:
    """Build a reference from ``{"kind": <key of REFERENCES>, **constructor arguments}``.

    Raises:
        ValueError: missing or unknown ``kind``, an unknown or missing argument, or an
            invalid value.
    """
    if not isinstance(spec, Mapping):
        raise TypeError(f"reference spec must be a mapping, got {type(spec).__name__}")
    arguments = dict(spec)
    kind = arguments.pop("kind", None)
    if kind not in REFERENCES:
        raise ValueError(f"reference kind must be one of {', '.join(REFERENCES)}, got {kind!r}")
    cls = REFERENCES[kind]
    signature = inspect.signature(cls.__init__)
    valid = [name for name in signature.parameters if name != "self"]
    unknown = [key for key in arguments if key not in valid]
    if unknown:
        raise ValueError(
            f"unknown parameter {unknown[0]!r} for reference {kind!r}; valid: {', '.join(valid)}"
        )
    missing = [
        name
        for name, parameter in signature.parameters.items()
        if name != "self" and parameter.default is inspect.Parameter.empty and name not in arguments
    ]
    if missing:
        raise ValueError(f"reference {kind!r} needs parameter {missing[0]!r}")
    return cls(**arguments)


class TabulatedReference(Reference):
    r"""``reference`` evaluated once on a time grid, for a loop that asks for it step by step.

    :meth:`flat` at a grid time ``t[k]`` with the tabulated ``orders`` returns copies of row
    ``k`` of ``reference.flat(t, orders)``, one vectorised evaluation made here; every other
    query (another time, order or shape) is ``reference``'s own. The closed forms of this
    module are element-wise, so a row equals the evaluation at ``t[k]`` alone bit for bit
    (tested); a controller asking for :math:`(z_{ref}, v_{ref})` at every control step then pays
    a dictionary lookup instead of a fresh evaluation (about 40 us per step for
    :class:`TimeSine` on this project's machine). Other attributes are ``reference``'s.
    """

    def __init__(self, reference: Reference, t: FloatArray, orders: int | Sequence[int]) -> None:
        self.reference = reference
        self.num_outputs = reference.num_outputs
        self._orders = orders if isinstance(orders, (int, np.integer)) else tuple(orders)
        self.table = reference.flat(t, orders)
        """``(z_ref (T, ...), v_ref (T, ...))`` on the grid."""
        self._rows = {time: k for k, time in enumerate(np.asarray(t, dtype=np.float64).tolist())}

    def __getattr__(self, name: str) -> Any:  # only for attributes this class does not have
        if name == "reference":  # not set yet (e.g. while unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.reference, name)

    def _derivatives(self, t: FloatArray, order: int) -> FloatArray:
        return self.reference._derivatives(t, order)

    def flat(self, t: ArrayLike, n: int | Sequence[int]) -> tuple[FloatArray, FloatArray]:
        orders = n if isinstance(n, (int, np.integer)) else tuple(n)
        k = self._rows.get(t) if isinstance(t, float) and orders == self._orders else None
        if k is None:
            return self.reference.flat(t, n)
        z_table, v_table = self.table
        v = v_table[k]
        return z_table[k].copy(), (v.copy() if isinstance(v, np.ndarray) else v)
