"""numpy / torch / Python-float dispatch for functions that must accept several number types.

The flat maps of :mod:`flatgp_torch.systems` are called with numpy arrays by the control
runtime and with torch tensors (possibly requiring grad) by the GP prior mean. They are
written once against the functions numpy and torch share (``sin``, ``cos``, ``arcsin``,
``sqrt``, ``clip``, ``stack(seq, -1)``, ...), with the module chosen here. torch is never
imported by this module: if ``torch`` is absent from :data:`sys.modules`, no tensor can
exist, so the numpy path runs without it.

The same formulas are also evaluated on plain Python floats, with :data:`SCALAR_MATH` as
their "module": the plant's vector field in the simulator's RK4 loop, and every flat map
called on one state (:func:`one_state`), as the controllers, the simulator, the EKF and the
GP prior mean do at every step -- there numpy's per-call overhead on 0-d or 1-element arrays
(~1 us per operation) would dominate the arithmetic.
"""

from __future__ import annotations

import math
import operator
import sys
from collections.abc import Callable
from types import ModuleType, SimpleNamespace
from typing import Any

import numpy as np

SHARED_FUNCTIONS = (
    "sin", "cos", "tan", "arcsin", "arccos", "arctan",
    "sinh", "cosh", "tanh", "exp", "log", "sqrt", "abs",
)  # fmt: skip
"""Elementwise functions with the same name in numpy and torch: what a vector field may use."""


def _on_floats(ufunc: np.ufunc) -> Callable[[float], float]:
    def function(value: float) -> float:
        return float(ufunc(value))

    function.__name__ = ufunc.__name__
    return function


def _clip_float(value: float, lower: float, upper: float) -> float:
    """``numpy.clip`` of one float: NaN stays NaN (``max``/``min`` return their first argument)."""
    return min(max(value, lower), upper)


_EXACT = {"sqrt": math.sqrt, "abs": abs}
"""Correctly rounded operations: Python's are bit-identical to numpy's, and faster on a float."""


def _where_float(condition: bool, if_true: Any, if_false: Any) -> Any:
    return if_true if condition else if_false


SCALAR_MATH = SimpleNamespace(
    **{name: _on_floats(getattr(np, name)) for name in SHARED_FUNCTIONS if name not in _EXACT},
    **_EXACT,
    clip=_clip_float,
    where=_where_float,
    maximum=max,
    minimum=min,
    isfinite=math.isfinite,
    logical_not=operator.not_,
    all=bool,
    any=bool,
)
"""The array-module stand-in for Python floats, the one scalar/array namespace of the package.

Formulas written against ``xp`` run on numpy arrays with ``xp = numpy`` and on Python floats
with ``xp = SCALAR_MATH``: the :data:`SHARED_FUNCTIONS`, ``clip`` and the numpy names
``where``, ``maximum``, ``minimum``, ``isfinite``, ``logical_not``, ``all``, ``any`` (on a
``bool`` condition). ``sqrt`` and ``abs`` are Python's (correctly rounded, hence bit-identical
to numpy's); ``maximum``/``minimum`` are ``max``/``min``.

Each function is numpy's own ufunc converted back to ``float``, not :mod:`math`'s: numpy's
SIMD transcendental functions can differ from the C library's by an ulp (``arcsin`` does on
AVX-512), and a state integrated or mapped as floats must match, bit for bit, the same state
as a row of a batch. A numpy ufunc on a float costs ~65 ns, a ufunc on an array ~1 us.
``clip(value, lower, upper)`` (numpy and torch have it too) is exact, so plain ``min``/``max``.
"""


def is_tensor(value: Any) -> bool:
    """True when ``value`` is a ``torch.Tensor`` (without importing torch)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(value, torch.Tensor)


def as_arrays(*values: Any) -> tuple[ModuleType, tuple[Any, ...]]:
    """Return the array module and ``values`` converted to it.

    Without a tensor among ``values``, the module is numpy and every value becomes a float64
    ``ndarray``. With at least one tensor, the module is torch and every value becomes a
    tensor with the dtype and device of the first floating-point tensor (float64 if none
    is floating); tensors already of that dtype are returned unchanged, so autograd graphs
    are preserved.
    """
    tensors = [value for value in values if is_tensor(value)]
    if not tensors:
        return np, tuple(np.asarray(value, dtype=np.float64) for value in values)
    torch = sys.modules["torch"]
    floating = [tensor for tensor in tensors if tensor.is_floating_point()]
    dtype = floating[0].dtype if floating else torch.float64
    device = (floating or tensors)[0].device
    converted = tuple(
        value.to(dtype=dtype, device=device)
        if is_tensor(value)
        else torch.as_tensor(value, dtype=dtype, device=device)
        for value in values
    )
    return torch, converted


def stack_last(xp: ModuleType, values: list[Any]) -> Any:
    """Broadcast ``values`` against each other and stack them along a new last axis."""
    if xp is not np:
        return xp.stack(xp.broadcast_tensors(*values), -1)
    # filling a preallocated array is ~5x cheaper than np.stack(np.broadcast_arrays(...))
    shape = np.broadcast(*values).shape
    stacked = np.empty((*shape, len(values)))
    for i, value in enumerate(values):
        stacked[..., i] = value
    return stacked


def one_state(value: Any, size: int) -> tuple[list[float], tuple[int, ...]] | None:
    """The components and batch shape of ``value`` if it is ONE state of ``size`` numbers.

    Returns ``(components, batch_shape)`` for a non-tensor of shape ``(size,)``, ``(1, size)``,
    ``(1, 1, size)``, ... (``batch_shape`` is ``value.shape[:-1]``, all ones), with the
    components as Python floats; ``None`` for a tensor, a batch of several states, or a wrong
    shape (which the array path then reports).
    """
    if is_tensor(value):
        return None
    array = np.asarray(value, dtype=np.float64)
    if array.size != size or array.shape[-1:] != (size,):
        return None
    return array.ravel().tolist(), array.shape[:-1]


def from_floats(result: float | list[float], batch_shape: tuple[int, ...]) -> Any:
    """A formula's float ``result`` (one value or a list of components) as a float64 array.

    The shape is ``batch_shape`` (a ``numpy.float64`` when it is ``()``) for one value and
    ``(*batch_shape, len(result))`` for components: what the array path returns for a batch
    of ``batch_shape`` states.
    """
    if not batch_shape:
        return np.array(result) if isinstance(result, list) else np.float64(result)
    array = np.array(result, dtype=np.float64)
    return array.reshape(*batch_shape, *array.shape)
