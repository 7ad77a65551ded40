"""Fuzz of the config surface: any YAML document and any ``--set`` strings give a valid
ExperimentConfig (which survives dump and reload, and builds its components) or a one-line
ConfigError, never another exception.

The documents are YAML text built from the schema's own key vocabulary (so that deep, nearly
valid configs are reached), random keys, scalars of every YAML type, tags, anchors, aliases,
flow and block nesting, duplicate keys and broken syntax.
"""

from __future__ import annotations

import dataclasses
import tempfile
import typing
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from flatgp_torch import config as cfg
from flatgp_torch.pipelines.components import build_components
from tests.helpers.budget import examples


def _field_names(cls: type, found: set[str]) -> set[str]:
    for field in dataclasses.fields(cls):
        found.add(field.name)
        for inner in (
            typing.get_type_hints(cls)[field.name],
            *typing.get_args(typing.get_type_hints(cls)[field.name]),
        ):
            for candidate in (inner, *typing.get_args(inner)):
                if dataclasses.is_dataclass(candidate):
                    _field_names(candidate, found)
    return found


KEYS = sorted(_field_names(cfg.ExperimentConfig, set()))
NAMES = ["quadrotor_1d", "pendulum", "flexible_joint", "socp", "nominal_lqr", "t_sin", "rbf", "ekf"]
SCALARS = [
    "0",
    "1",
    "-1",
    "2",
    "3",
    "0.01",
    "0.001",
    "0.5",
    "1e-3",
    "-2.5e2",
    "1e400",
    ".inf",
    "-.inf",
    ".nan",
    "9223372036854775808",
    "1" + "0" * 400,  # an integer no float can hold
    "1" + "0" * 5000,  # beyond Python's int-string conversion limit
    "18446744073709551616",
    "1_000",
    "0x1f",
    "0o17",
    "1:30",
    "true",
    "false",
    "yes",
    "no",
    "on",
    "null",
    "~",
    "''",
    "'x'",
    '"a\\tb"',
    "2021-12-15",
    "2001-12-14t21:59:43.10-05:00",
    "!!set {a, b}",
    "!!binary aGVsbG8=",
    "!!str 1",
    "!!int 3",
    "!!float 1",
    "!!null ''",
    "!!timestamp 2021-12-15",
    "!!omap [{a: 1}]",
    "!!python/none ''",
    "*missing",
    "[",
    "]",
    "{",
    "}",
    ":",
    "- x",
    "&a 1",
    "/abs/path",
    "../up",
    "exact",
    "clarabel",
    "true_params",
    "[-0.26, 0.26]",
    "[0, 1, 2]",
    "[0, 0]",
    "[]",
    "{}",
]
SCALAR = (
    st.sampled_from(SCALARS)
    | st.sampled_from(NAMES)
    | st.integers(-5, 10**20).map(str)
    | (st.floats(allow_nan=False, allow_infinity=False).map(repr))
    | st.text(max_size=6)
)
KEY = st.sampled_from(KEYS) | st.sampled_from(["<<", "0", "x", "qq", "?"]) | st.text(max_size=4)


def _flow(depth: int) -> st.SearchStrategy[str]:
    """A YAML flow node: scalar, ``[a, b]`` or ``{k: v}`` nested ``depth`` levels."""
    if depth == 0:
        return SCALAR
    inner = _flow(depth - 1)
    return (
        SCALAR
        | st.lists(inner, max_size=3).map(lambda items: "[" + ", ".join(items) + "]")
        | st.lists(st.tuples(KEY, inner), max_size=4).map(
            lambda pairs: "{" + ", ".join(f"{k}: {v}" for k, v in pairs) + "}"
        )
        | inner.map(lambda node: f"&anchor {node}")
    )


SECTION = st.tuples(st.sampled_from(KEYS) | KEY, _flow(3))
DOCUMENT = st.lists(SECTION, max_size=6).map(
    lambda sections: "\n".join(f"{key}: {value}" for key, value in sections)
) | st.text(max_size=40)
DOTTED = st.lists(
    st.sampled_from(KEYS) | st.sampled_from(["0", "1", "5", "x"]), min_size=1, max_size=4
)
OVERRIDE = st.tuples(DOTTED, _flow(1)).map(
    lambda pair: ".".join(pair[0]) + "=" + pair[1]
) | st.text(max_size=12)


def _check(document: str, overrides: list[str]) -> None:
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / "fuzz.yaml"
        path.write_text(document, encoding="utf-8")
        try:
            config = cfg.load_config(path, overrides)
        except cfg.ConfigError as error:
            assert "\n" not in str(error)
            return
        dumped = Path(directory) / "dumped.yaml"
        dumped.write_text(cfg.dump_yaml(config), encoding="utf-8")
        assert cfg.load_config(dumped) == config
    try:
        build_components(config)
    except cfg.ConfigError as error:
        assert "\n" not in str(error)


@settings(max_examples=examples(400), deadline=None)
@given(document=DOCUMENT, overrides=st.lists(OVERRIDE, max_size=3))
def test_any_document_and_overrides_give_a_config_or_a_config_error(
    document: str, overrides: list[str]
) -> None:
    _check(document, overrides)


@settings(max_examples=examples(300), deadline=None)
@given(overrides=st.lists(OVERRIDE, min_size=1, max_size=4))
def test_overrides_of_a_valid_file_give_a_config_or_a_config_error(overrides: list[str]) -> None:
    _check("training: {num_points: 40}\nevaluation: {seeds: [0, 1]}", overrides)
