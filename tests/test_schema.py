"""The one schema mechanism: conversion per annotation, checks, dotted error paths, to_data."""

from __future__ import annotations

import math
import sys
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatgp_torch.schema import POSITIVE, SchemaError, at_least, build, to_data
from tests.helpers.budget import examples


@dataclass(frozen=True)
class Inner:
    rate: float = field(default=1.0, metadata=POSITIVE)
    count: int | None = field(default=None, metadata=at_least(2))

    def __post_init__(self) -> None:
        if self.count == 3:
            raise SchemaError("count", "three is refused by the cross-field rule")


@dataclass(frozen=True)
class Outer:
    name: str
    kind: Literal["a", "b", 0.5] = "a"
    inner: Inner = field(default_factory=Inner)
    items: tuple[Inner, ...] = ()
    pair: tuple[float, int] = (0.0, 0)
    table: Mapping[str, float | str | bool] = field(default_factory=dict)
    anything: Any = None


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({}, "missing required key(s) ['name']"),
        ({"name": ""}, "name: expected a non-empty string, got '' (str)"),
        ({"name": "x", "nmae": 1}, "nmae: unknown key 'nmae' (did you mean 'name'?)"),
        ({"name": "x", "zzz": 1}, "zzz: unknown key 'zzz' (valid: anything, inner, items,"),
        ({"name": "x", "a\nb": 1}, "'a\\nb': unknown key 'a\\nb' (valid:"),
        ({"name": "x", "inner": {"": 1}}, "inner.'': unknown key ''"),
        ({"name": "x", "kind": True}, "kind: expected one of ['a', 'b', 0.5], got True"),
        ({"name": "x", "inner": {"rate": 0}}, "inner.rate: must be > 0, got 0"),
        ({"name": "x", "inner": {"rate": math.inf}}, "inner.rate: expected a finite number"),
        ({"name": "x", "inner": {"rate": True}}, "inner.rate: expected a finite number"),
        ({"name": "x", "inner": {"rate": 10**400}}, "inner.rate: expected a finite number"),
        ({"name": "x", "table": {"k": -(10**400)}}, "table.k: expected a finite number"),
        ({"name": "x", "inner": {"count": 2.0**0.5}}, "inner.count: expected an integer"),
        (
            {"name": "x", "inner": {"rate": 10**5000}},
            f"inner.rate: expected a finite number, got <{(10**5000).bit_length()}-bit integer>",
        ),
        ({"name": "x", "inner": {"count": 1.0}}, "inner.count: expected an integer"),
        ({"name": "x", "inner": {"count": 1}}, "inner.count: must be >= 2, got 1"),
        ({"name": "x", "items": [{}, {"count": 3}]}, "items.1.count: three is refused"),
        ({"name": "x", "items": {"a": 1}}, "items: expected a list, got {'a': 1} (dict)"),
        ({"name": "x", "pair": [1.0]}, "pair: expected a list of 2 values, got [1.0]"),
        ({"name": "x", "pair": [1.0, 2.5]}, "pair.1: expected an integer, got 2.5 (float)"),
        ({"name": "x", "table": {1: 2}}, "table: keys must be strings, got 1 (int)"),
        ({"name": "x", "table": {"k": None}}, "table.k: expected a number, string or boolean"),
        ({"name": "x", "table": {"k": math.nan}}, "table.k: expected a finite number"),
        ("name", "expected a mapping, got 'name' (str)"),
    ],
)
def test_errors_are_one_line_with_the_dotted_path(raw: Any, message: str) -> None:
    with pytest.raises(SchemaError) as caught:
        build(Outer, raw)
    assert str(caught.value).startswith(message) and "\n" not in str(caught.value)


def test_a_path_prefix_is_prepended() -> None:
    with pytest.raises(SchemaError, match=r"^rows\.3\.inner\.rate: must be > 0"):
        build(Outer, {"name": "x", "inner": {"rate": -1.0}}, "rows.3")


def test_values_are_converted_to_plain_python_and_back() -> None:
    raw = {
        "name": "x",
        "kind": 0.5,
        "inner": {"rate": np.float32(0.5), "count": np.int64(4)},
        "items": [{"count": None}],
        "pair": [np.int16(2), 3],
        "table": {"a": np.bool_(True), "b": 2, "c": "s"},
        "anything": {"free": [1, "form"]},
    }
    built = build(Outer, raw)
    assert built == Outer(
        "x",
        0.5,
        Inner(0.5, 4),
        (Inner(),),
        (2.0, 3),
        {"a": True, "b": 2, "c": "s"},
        {"free": [1, "form"]},
    )
    assert type(built.inner.count) is int and type(built.pair[0]) is float
    assert type(built.table["a"]) is bool and isinstance(built.table, types.MappingProxyType)
    data = to_data(built)
    assert data["table"] == {"a": True, "b": 2, "c": "s"} and data["items"] == [
        {"rate": 1.0, "count": None}
    ]
    assert build(Outer, data) == built
    assert build(Outer, built) is built  # an already-built object passes through


@settings(max_examples=examples(200), deadline=None)
@given(
    rate=st.floats(allow_nan=True, allow_infinity=True)
    | st.integers()
    | st.integers(10**300, 10**400)
    | st.booleans()
    | st.none()
    | st.text(max_size=3)
)
def test_a_float_field_takes_exactly_the_finite_positive_reals(rate: Any) -> None:
    real = isinstance(rate, (int, float)) and not isinstance(rate, bool)
    accepted = real and rate == rate and abs(rate) <= sys.float_info.max and rate > 0
    try:
        built = build(Inner, {"rate": rate})
    except SchemaError:
        assert not accepted
    else:
        assert accepted and built.rate == float(rate)
