r"""The :class:`FlatSystem` interface: a control-affine plant that is flat in its outputs.

A system :math:`\dot x = f(x, u)` is differentially flat in :math:`y = h(x)` of order
:math:`n` when the flat state :math:`z = [y, \dot y, \dots, y^{(n-1)}]` determines the state,
:math:`x = \phi(z)`, and the flat input :math:`v = y^{(n)}` is control-affine,

.. math::

    v = \psi(z, u) = \alpha(z) + \beta(z)\, u, \qquad \dot z = A z + B v,

with :math:`(A, B)` the integrator chain of length :math:`n`. Feedback linearisation inverts
:math:`\psi`: :math:`u = (v - \alpha(z)) / \beta(z)`.

With :math:`p` flat outputs :math:`y = (y_1, \dots, y_p)` of orders
:math:`(n_1, \dots, n_p)` and :math:`m` inputs, ``flat_orders`` is that tuple, the flat state
stacks the integrator chains, :math:`z = [y_1, \dots, y_1^{(n_1 - 1)}, \dots, y_p, \dots,
y_p^{(n_p - 1)}]` of length ``flat_order`` :math:`= \sum_i n_i`, and
:math:`v = (y_1^{(n_1)}, \dots, y_p^{(n_p)}) = \alpha(z) + \beta(z) u` with
:math:`\alpha(z) \in \mathbb R^p` and the decoupling matrix :math:`\beta(z) \in
\mathbb R^{p \times m}`; for :math:`p = m` and :math:`\beta` invertible,
:math:`u = \beta(z)^{-1} (v - \alpha(z))`. A single-output, single-input system keeps the
scalar shapes below.

Every map accepts numpy arrays and torch tensors (dispatch in :mod:`flatgp_torch._array`)
and is vectorised over leading batch dimensions: ``x`` is ``(..., state_dim)``, ``z`` is
``(..., n)``, ``u`` and ``v`` are ``(...)`` (``(..., m)`` and ``(..., p)`` with several inputs and
outputs; ``beta`` is then ``(..., p, m)``). A subclass writes each map once, as a formula on
the components of its argument decorated with :func:`flat_map`, which evaluates it on numpy
arrays, on torch tensors (autograd-safe), or -- for one numpy state, the per-step call of the
control loop -- on Python floats, 2-8x cheaper and bit-identical to the same row of a batch.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import numpy as np

from flatgp_torch._array import (
    SCALAR_MATH,
    as_arrays,
    from_floats,
    is_tensor,
    one_state,
    stack_last,
)

Formula = Callable[[Any, Any, Sequence[Any]], Any]
"""``formula(system, xp, components) -> value | list of components`` (see :func:`flat_map`)."""


def check_parameters(
    params: Any, *, positive: tuple[str, ...] = (), nonnegative: tuple[str, ...] = ()
) -> None:
    """Validate a parameter dataclass: every field finite, the named ones > 0 or >= 0."""
    for field in dataclasses.fields(params):
        value = getattr(params, field.name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"parameter {field.name!r} must be a real number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"parameter {field.name!r} must be finite, got {value!r}")
        if field.name in positive and value <= 0:
            raise ValueError(f"parameter {field.name!r} must be > 0, got {value!r}")
        if field.name in nonnegative and value < 0:
            raise ValueError(f"parameter {field.name!r} must be >= 0, got {value!r}")


def check_last_dim(value: Any, size: int, name: str) -> None:
    """Raise a ValueError naming ``name`` unless ``value.shape[-1] == size``."""
    shape = tuple(value.shape)
    if not shape or shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}), got {shape}")


InputBounds = tuple[float, float] | tuple[tuple[float, float], ...] | None
"""``(u_min, u_max)`` of one input, ``m`` such pairs of ``m`` inputs, or ``None`` (unbounded)."""


def check_input_bounds(bounds: Any, num_inputs: int = 1) -> InputBounds:
    """Validate ``(u_min, u_max)`` with ``u_min < u_max`` (``None`` means unbounded).

    With ``num_inputs`` :math:`m > 1`, ``bounds`` is ``None`` or a sequence of ``m`` channels, each
    ``(u_min, u_max)`` or ``None`` (that channel unbounded, returned as ``(-inf, inf)``).
    """
    if bounds is None:
        return None
    if num_inputs == 1:
        return _bound_pair(bounds, "input_bounds")
    channels = list(bounds)
    if len(channels) != num_inputs:
        raise ValueError(
            f"input_bounds must give one (u_min, u_max) pair or None per input "
            f"({num_inputs} inputs), got {bounds!r}"
        )
    return tuple(
        (-math.inf, math.inf) if channel is None else _bound_pair(channel, f"input_bounds[{j}]")
        for j, channel in enumerate(channels)
    )


def _bound_pair(bounds: Any, name: str) -> tuple[float, float]:
    try:
        lower, upper = (float(b) for b in bounds)
    except (TypeError, ValueError) as error:
        raise ValueError(
            f"{name} must be (u_min, u_max) with u_min < u_max, got {bounds!r}"
        ) from error
    if math.isnan(lower) or math.isnan(upper) or not lower < upper:
        raise ValueError(f"{name} must be (u_min, u_max) with u_min < u_max, got {bounds!r}")
    return lower, upper


def flat_map(argument: str) -> Callable[[Formula], Callable[[Any, Any], Any]]:
    r"""Turn ``formula(self, xp, components)`` into the map ``method(self, value)``.

    ``argument`` is ``"x"`` (``value`` is ``(..., state_dim)``) or ``"z"`` (``(..., n)``).
    The formula receives the array module ``xp`` and the list of the ``size`` components
    ``value[..., i]``, and returns one value per state (a map to ``(...)``) or a list of
    components (a map to ``(..., k)``, stacked along the last axis) or a list of rows of
    components (a map to ``(..., p, m)``, the decoupling matrix of a multi-input system). It is
    evaluated

    * on Python floats with ``xp =`` :data:`~flatgp_torch._array.SCALAR_MATH` when ``value``
      is one numpy state (shape ``(size,)`` or ``(1, ..., 1, size)``); the result is
      returned as float64 with the shape the array path would give;
    * on numpy arrays or torch tensors otherwise (torch when ``value`` is a tensor, whose
      autograd graph is kept).

    Use only the operations all three share (arithmetic, the
    :data:`~flatgp_torch._array.SHARED_FUNCTIONS`, ``clip``; write :math:`a^2` as ``a * a``,
    which numpy's ``a ** 2`` is while a float's is ``pow``), so that one formula gives the
    same bits on every path. A value that does not depend on the state (a constant input
    gain) may be returned as a plain float: it is broadcast to the batch.
    """
    sizes = {"x": "state_dim", "z": "flat_order"}
    if argument not in sizes:
        raise ValueError(f"argument must be 'x' or 'z', got {argument!r}")
    size_attribute = sizes[argument]

    def decorate(formula: Formula) -> Callable[[Any, Any], Any]:
        def flat_map_method(self: Any, value: Any) -> Any:
            size = getattr(self, size_attribute)
            single = one_state(value, size)
            if single is not None:
                components, batch_shape = single
                return from_floats(formula(self, SCALAR_MATH, components), batch_shape)
            xp, (array,) = as_arrays(value)
            check_last_dim(array, size, argument)
            result = formula(self, xp, [array[..., i] for i in range(size)])
            if isinstance(result, list) and isinstance(result[0], list):
                return _stack_matrix(xp, result)
            if isinstance(result, list):
                return stack_last(xp, result)
            if isinstance(result, (int, float)):
                return result * xp.ones_like(array[..., 0])
            return result

        flat_map_method.__name__ = formula.__name__
        flat_map_method.__qualname__ = formula.__qualname__
        flat_map_method.__doc__ = formula.__doc__
        flat_map_method.formula = formula  # type: ignore[attr-defined]  # see _of_floats
        return flat_map_method

    return decorate


def _stack_matrix(xp: Any, rows: list[list[Any]]) -> Any:
    """Broadcast the entries of ``rows`` (``p`` lists of ``m``), stack them to ``(..., p, m)``."""
    stacked = stack_last(xp, [entry for row in rows for entry in row])
    return stacked.reshape(*stacked.shape[:-1], len(rows), len(rows[0]))


class FlatSystem(abc.ABC):
    r"""A control-affine plant, flat in its outputs :math:`y` of orders ``flat_orders``.

    Subclasses set the class attributes (``flat_order`` for one output, or ``flat_orders``
    :math:`(n_1, \dots, n_p)` for several; the other follows), the parameter dataclass
    ``Params`` with its ``TRUE_PARAMS`` and ``NOMINAL_PARAMS`` instances, and implement :meth:`vector_field`
    (from which :meth:`dynamics` follows) and the five maps below it (best as formulas
    decorated with :func:`flat_map`); :meth:`flat_input` and :meth:`inverse` follow from
    :meth:`alpha` and :meth:`beta`.

    Args:
        params: physical parameters (an instance of ``Params``); default ``TRUE_PARAMS``.
        input_bounds: ``(u_min, u_max)`` of the actuator, or ``None`` (unbounded); for
            ``m > 1`` inputs one such pair (or ``None``) per input (:func:`check_input_bounds`).
            The simulator saturates each input channel to its bounds.
    """

    name: ClassVar[str]
    state_dim: ClassVar[int]
    flat_order: ClassVar[int]
    flat_orders: ClassVar[tuple[int, ...]]
    num_outputs: ClassVar[int]
    num_inputs: ClassVar[int] = 1
    Params: ClassVar[type]
    TRUE_PARAMS: ClassVar[Any]
    NOMINAL_PARAMS: ClassVar[Any]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Derive ``flat_order`` from ``flat_orders`` (or the converse) and ``num_outputs``."""
        super().__init_subclass__(**kwargs)
        if "flat_orders" in cls.__dict__:
            cls.flat_order = sum(cls.flat_orders)
        elif "flat_order" in cls.__dict__:
            cls.flat_orders = (cls.flat_order,)
        if hasattr(cls, "flat_orders"):
            cls.num_outputs = len(cls.flat_orders)

    @property
    def output_indices(self) -> tuple[int, ...]:
        """Position of each output :math:`y_i` in the flat state: the start of its chain."""
        return tuple(sum(self.flat_orders[:i]) for i in range(self.num_outputs))

    def __init__(self, params: Any = None, *, input_bounds: InputBounds = None) -> None:
        params = self.TRUE_PARAMS if params is None else params
        if not isinstance(params, self.Params):
            raise TypeError(
                f"params of {self.name!r} must be a {self.Params.__name__}, "
                f"got {type(params).__name__}"
            )
        self.params = params
        self.input_bounds = check_input_bounds(input_bounds, self.num_inputs)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params!r}, input_bounds={self.input_bounds!r})"

    def to_spec(self) -> dict[str, Any]:
        """``{"system": name, "params": {...}}``; ``make_system(spec["system"], spec["params"])`` rebuilds it."""
        return {"system": self.name, "params": dataclasses.asdict(self.params)}

    def dynamics(self, x: Any, u: Any) -> Any:
        r""":math:`\dot x = f(x, u)`, shape ``(..., state_dim)``; ``u`` is ``(...)`` for one
        input, ``(..., m)`` for several (then passed to :meth:`vector_field` as its ``m``
        components)."""
        xp, (x, u) = as_arrays(x, u)
        check_last_dim(x, self.state_dim, "x")
        if self.num_inputs > 1:
            check_last_dim(u, self.num_inputs, "u")
            u = [u[..., j] for j in range(self.num_inputs)]
        return stack_last(xp, self.vector_field(xp, [x[..., i] for i in range(self.state_dim)], u))

    @abc.abstractmethod
    def vector_field(self, xp: Any, x: Sequence[Any], u: Any) -> list[Any]:
        r"""The components of :math:`f(x, u)` from the components ``x[i]`` of the state.

        ``u`` is the input, or the list of its ``m`` components for several inputs.
        ``xp`` provides the elementary functions: numpy or torch (then ``x[i]`` and ``u``
        are broadcastable arrays) or :data:`~flatgp_torch._array.SCALAR_MATH` (Python
        floats: the simulator's unbatched fast path). One formula serves every number
        type, with the same floating-point operations, so a state integrated as floats is
        bit-identical to the same state as a row of a batch.
        """

    @abc.abstractmethod
    def output(self, x: Any) -> Any:
        """The flat output :math:`y = h(x)`, shape ``(...)`` (``(..., p)`` for several)."""

    @abc.abstractmethod
    def state_to_flat(self, x: Any) -> Any:
        r"""The flat state :math:`z = [y, \dot y, \dots, y^{(n-1)}]`, shape ``(..., n)``."""

    @abc.abstractmethod
    def flat_to_state(self, z: Any) -> Any:
        r"""The state :math:`x = \phi(z)`, shape ``(..., state_dim)``."""

    @abc.abstractmethod
    def alpha(self, z: Any) -> Any:
        r"""Drift of the flat input, :math:`\alpha(z) = y^{(n)}\big|_{u=0}`, shape ``(...)``
        (``(..., p)`` for several outputs)."""

    @abc.abstractmethod
    def beta(self, z: Any) -> Any:
        r"""Input gain of the flat input, :math:`\beta(z) = \partial y^{(n)} / \partial u`,
        shape ``(...)`` (the decoupling matrix ``(..., p, m)`` for several inputs or outputs)."""

    def alpha_beta_of_floats(self, z: Sequence[float]) -> tuple[Any, Any]:
        r""":math:`(\alpha(z), \beta(z))` of ONE flat state given as its ``n`` components (floats).

        Two floats for one output and one input; for several, the list of ``p`` floats and the
        ``p`` rows of ``m`` floats. The per-step path of the controllers and of the GP prior
        mean: the :func:`flat_map` formulas evaluated directly on the floats, bit-identical to
        :meth:`alpha` and :meth:`beta` of the same state, without their dispatch.
        """
        return _of_floats(type(self).alpha, self, z), _of_floats(type(self).beta, self, z)

    def flat_input(self, z: Any, u: Any) -> Any:
        r""":math:`v = \psi(z, u) = \alpha(z) + \beta(z) u`, broadcasting ``z[..., 0]`` with ``u``
        (``u (..., m)`` and ``v (..., p)`` for a multi-input system)."""
        if self._is_multivariable:
            _, (z, u) = as_arrays(z, u)
            check_last_dim(u, self.num_inputs, "u")
            return self.alpha(z) + (self.beta(z) @ u[..., None])[..., 0]
        alpha, beta, u, batch_shape = self._affine_terms(z, u)
        v = alpha + beta * u
        return v if batch_shape is None else from_floats(v, batch_shape)

    def inverse(self, z: Any, v: Any) -> Any:
        r"""The feedback-linearising input :math:`u = (v - \alpha(z)) / \beta(z)`.

        A multi-input system with :math:`p = m` solves :math:`\beta(z) u = v - \alpha(z)`
        (``v (..., p)``, ``u (..., m)``)."""
        if self._is_multivariable:
            if self.num_outputs != self.num_inputs:
                raise ValueError(
                    f"inverse needs as many inputs as outputs, {self.name!r} has "
                    f"m={self.num_inputs} and p={self.num_outputs}"
                )
            xp, (z, v) = as_arrays(z, v)
            check_last_dim(v, self.num_outputs, "v")
            return xp.linalg.solve(self.beta(z), (v - self.alpha(z))[..., None])[..., 0]
        alpha, beta, v, batch_shape = self._affine_terms(z, v)
        u = (v - alpha) / beta
        return u if batch_shape is None else from_floats(u, batch_shape)

    @property
    def _is_multivariable(self) -> bool:
        return self.num_inputs > 1 or self.num_outputs > 1

    def _affine_terms(self, z: Any, w: Any) -> tuple[Any, Any, Any, tuple[int, ...] | None]:
        """``alpha(z), beta(z), w`` as floats and their broadcast shape, for one numpy state
        and one number ``w``; else as arrays (numpy, or torch with a tensor among them) and
        ``None``."""
        if not is_tensor(w):
            single = one_state(z, self.flat_order)
            scalar = np.asarray(w, dtype=np.float64)
            if single is not None and scalar.size == 1:
                components, z_batch = single
                batch_shape = (1,) * max(len(z_batch), scalar.ndim)
                return *self.alpha_beta_of_floats(components), scalar.item(), batch_shape
        _, (z, w) = as_arrays(z, w)
        return self.alpha(z), self.beta(z), w, None


def _of_floats(method: Callable[[Any, Any], Any], system: FlatSystem, z: Sequence[float]) -> Any:
    """``method(system, z)`` of one state given as floats: its :func:`flat_map` formula on the
    floats, or (a map written without :func:`flat_map`) the method on the state as an array;
    a float, or (several outputs or inputs) the nested lists of floats."""
    formula = getattr(method, "formula", None)
    if formula is None:
        value = method(system, np.array(z, dtype=np.float64))
        return float(value) if np.ndim(value) == 0 else np.asarray(value).tolist()
    value = formula(system, SCALAR_MATH, z)
    return value if isinstance(value, list) else float(value)
