"""The strict YAML reader against PyYAML's own safe_load: the same data except the four rules."""

from __future__ import annotations

import pytest
import yaml

from flatgp_torch.strict_yaml import load_strict

PLAIN = """
a: 1
b: [1.5, -2, .inf, null, true, 'x', "y"]
c: {d: {e: [ {f: 0x1f} ]}}
anchor: &x {k: 1}
alias: *x
merged: {<<: *x, k: 2, j: 3}
"""


def test_plain_documents_read_as_with_safe_load() -> None:
    assert load_strict(PLAIN) == yaml.safe_load(PLAIN)
    assert load_strict(PLAIN)["merged"] == {"k": 2, "j": 3}  # a merge key is not a duplicate


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("2021-12-15", "2021-12-15"),
        ("2001-12-14t21:59:43.10-05:00", "2001-12-14t21:59:43.10-05:00"),
        ("1e-3", 1e-3),
        ("-2E+5", -2e5),
        ("+.5e1", 5.0),
        ("1.5e3", 1.5e3),
    ],
)
def test_dates_stay_strings_and_yaml12_exponents_are_floats(text: str, value: object) -> None:
    assert load_strict(f"v: {text}") == {"v": value}
    assert load_strict(f"v: '{text}'") == {"v": text}  # quoted: always a string


@pytest.mark.parametrize(
    "text",
    [
        "v: !!set {a, b}",
        "v: !!binary aGVsbG8=",
        "v: !!omap [{a: 1}]",
        "v: !!pairs [{a: 1}]",
        "v: !!timestamp 2021-12-15",
        "a: 1\na: 2",
        "{a: 1, b: {c: 1, c: 2}}",
        "v: 1" + "0" * 5000,
    ],
)
def test_non_json_tags_and_duplicate_keys_are_yaml_errors(text: str) -> None:
    with pytest.raises(yaml.YAMLError) as caught:
        load_strict(text)
    assert caught.value.problem_mark is not None  # the position is reported
