r"""The one schema mechanism: frozen dataclasses, validated and built from plain data.

The experiment config (:mod:`flatgp_torch.config`), the result rows
(:mod:`flatgp_torch.report.results`) and the posterior file's JSON header
(:mod:`flatgp_torch.gp.posterior_file`) are each a tree of frozen dataclasses. :func:`build`
turns a mapping (YAML, JSON) into such a tree: every key must be a field (an unknown key is
named with the nearest valid one), every value must match the field's annotation, and a field's
:func:`check` metadata must hold for it (unless it is ``null`` where the annotation allows that). Cross-field rules live in the dataclass's ``__post_init__``
and raise :class:`SchemaError` with a key relative to that dataclass; :func:`build` prefixes the
path, so every error is one line naming the dotted key, e.g.
``controllers.4.params.rho: expected a number, string or boolean, got None (NoneType)``.
:func:`to_data` is the inverse: plain lists, dicts and scalars.

Supported annotations: ``bool``, ``int``, ``float`` (finite), ``str`` (non-empty), ``Any``,
``Literal[...]``, ``X | None``, ``float | str | bool``, ``tuple[X, ...]``, fixed ``tuple[X, Y]``,
``Mapping[str, X]`` (built as a read-only mapping) and nested dataclasses. Numpy scalars are
accepted and built as the plain Python type.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import numbers
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from typing import Any, Literal, TypeVar

import numpy as np

__all__ = [
    "ALL_POSITIVE",
    "NON_EMPTY",
    "NON_NEGATIVE",
    "POSITIVE",
    "SchemaError",
    "at_least",
    "build",
    "check",
    "describe",
    "join",
    "to_data",
    "unknown_message",
]

T = TypeVar("T")


class SchemaError(ValueError):
    """Invalid data for a schema; the message is one line naming the dotted key path."""

    def __init__(self, key: str, reason: str) -> None:
        self.key = key
        self.reason = reason
        super().__init__(f"{key}: {reason}" if key else reason)


def check(description: str, predicate: Callable[[Any], bool]) -> dict[str, Any]:
    """Field metadata: ``predicate(value)`` must hold, else ``"must be <description>"``."""
    return {"check": (description, predicate)}


def at_least(minimum: int) -> dict[str, Any]:
    """Field metadata: an integer ``>= minimum``."""
    return check(f">= {minimum}", lambda value: value >= minimum)


POSITIVE = check("> 0", lambda value: value > 0)
NON_NEGATIVE = check(">= 0", lambda value: value >= 0)
ALL_POSITIVE = check("a non-empty list of values > 0", lambda v: len(v) > 0 and min(v) > 0)
NON_EMPTY = check("a non-empty list", lambda value: len(value) > 0)


def join(path: str, key: str | int) -> str:
    """``path.key`` (just ``key`` at the root); a key that is empty or not printable (e.g. holds
    a newline) is written as its ``repr``, so that the path stays one line."""
    text = str(key)
    if not text or not text.isprintable():
        text = repr(text)
    return f"{path}.{text}" if path else text


def unknown_message(key: str, valid: Iterable[str], what: str = "key") -> str:
    """``unknown key 'x' (did you mean 'y'?)``, or the valid keys if none is close."""
    valid = sorted(valid)
    close = difflib.get_close_matches(key, valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else f" (valid: {', '.join(valid)})"
    return f"unknown {what} {key!r}{hint}"


def describe(value: Any) -> str:
    """``repr`` and type name of a value, for error messages."""
    try:
        text = repr(value)
    except ValueError:  # an int beyond Python's int-string conversion limit
        text = f"<{value.bit_length()}-bit integer>"
    return f"{text} ({type(value).__name__})"


def _is_bool(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_))


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not _is_bool(value)


def _is_finite_real(value: Any) -> bool:
    """A real number that is a finite float (an integer too large for a float is not)."""
    if not _is_real(value):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def _convert_scalar(annotation: Any, value: Any, path: str) -> Any:
    if annotation is bool:
        if not _is_bool(value):
            raise SchemaError(path, f"expected true or false, got {describe(value)}")
        return bool(value)
    if annotation is int:
        if _is_bool(value) or not isinstance(value, numbers.Integral):
            raise SchemaError(path, f"expected an integer, got {describe(value)}")
        return int(value)
    if annotation is float:
        if not _is_finite_real(value):
            raise SchemaError(path, f"expected a finite number, got {describe(value)}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str) or not value.strip():
            raise SchemaError(path, f"expected a non-empty string, got {describe(value)}")
        return value
    raise TypeError(f"schema: unsupported annotation {annotation!r} at {path!r}")


def _convert(annotation: Any, value: Any, path: str) -> Any:
    """Validate ``value`` against one type annotation of a schema and convert it."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:
        return value
    if dataclasses.is_dataclass(annotation):
        return build(annotation, value, path)
    if annotation == (float | str | bool):
        if not (isinstance(value, str) or _is_bool(value) or _is_real(value)):
            raise SchemaError(path, f"expected a number, string or boolean, got {describe(value)}")
        if _is_real(value) and not _is_finite_real(value):
            raise SchemaError(path, f"expected a finite number, got {describe(value)}")
        return value.item() if isinstance(value, np.generic) else value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = (arg for arg in args if arg is not type(None))
        return _convert(inner, value, path)
    if origin is Literal:
        if _is_bool(value) or not any(value == arg for arg in args):
            raise SchemaError(path, f"expected one of {list(args)}, got {value!r}")
        return next(arg for arg in args if value == arg)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise SchemaError(path, f"expected a list, got {describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], item, join(path, i)) for i, item in enumerate(value))
        if len(value) != len(args):
            raise SchemaError(path, f"expected a list of {len(args)} values, got {list(value)}")
        return tuple(
            _convert(arg, item, join(path, i))
            for i, (arg, item) in enumerate(zip(args, value, strict=True))
        )
    if origin is Mapping:
        if not isinstance(value, Mapping):
            raise SchemaError(path, f"expected a mapping, got {describe(value)}")
        converted = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise SchemaError(path, f"keys must be strings, got {describe(key)}")
            converted[key] = _convert(args[1], item, join(path, key))
        return types.MappingProxyType(converted)
    return _convert_scalar(annotation, value, path)


@functools.cache
def _fields_and_hints(cls: type) -> tuple[dict[str, dataclasses.Field[Any]], dict[str, Any]]:
    """The fields of dataclass ``cls`` by name and its resolved type hints (once per class)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    return fields, typing.get_type_hints(cls)


def build(cls: type[T], raw: Any, path: str = "") -> T:
    """Build dataclass ``cls`` from mapping ``raw``; missing keys take the field defaults.

    Raises:
        SchemaError: naming the dotted key path (prefixed by ``path``) of the first problem.
    """
    if isinstance(raw, cls):
        return raw
    if not isinstance(raw, Mapping):
        raise SchemaError(path, f"expected a mapping, got {describe(raw)}")
    fields, hints = _fields_and_hints(cls)
    kwargs = {}
    for key, value in raw.items():
        if key not in fields:
            raise SchemaError(join(path, str(key)), unknown_message(str(key), fields))
        converted = _convert(hints[key], value, join(path, key))
        rule = fields[key].metadata.get("check")
        if rule is not None and converted is not None and not rule[1](converted):
            raise SchemaError(join(path, key), f"must be {rule[0]}, got {value!r}")
        kwargs[key] = converted
    missing = [
        f.name
        for f in fields.values()
        if f.name not in kwargs
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise SchemaError(path, f"missing required key(s) {missing}")
    try:
        return cls(**kwargs)
    except SchemaError as error:
        raise SchemaError(join(path, error.key) if error.key else path, error.reason) from None


def to_data(value: Any) -> Any:
    """A schema object as plain YAML/JSON data (dataclasses and mappings -> dicts, tuples -> lists)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_data(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {key: to_data(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_data(item) for item in value]
    return value
