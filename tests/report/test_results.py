"""Tests of flatgp_torch.report.results: the row schema, its validation, results.json / results.csv."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from flatgp_torch.report import results
from tests.helpers.result_rows import make_row, synthetic_rows


def test_results_json_and_csv_round_trip(tmp_path: Path) -> None:
    rows = synthetic_rows()
    rows[0]["seed"] = np.int64(7)  # numpy scalars are accepted and written as plain numbers
    rows[0]["mean_abs_error"] = np.float64(0.125)
    results.write_results(tmp_path, rows)
    payload = json.loads((tmp_path / "results.json").read_text())
    assert payload["schema"] == 1
    assert payload["rows"][0]["seed"] == 7 and payload["rows"][0]["mean_abs_error"] == 0.125
    assert payload["rows"][1:] == rows[1:]
    assert results.read_results(tmp_path) == payload["rows"]

    with open(tmp_path / "results.csv", newline="") as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames) == results.ROW_KEYS
        parsed = list(reader)
    assert len(parsed) == len(rows)
    for text, row in zip(parsed, payload["rows"], strict=True):
        for key, value in row.items():
            if value is None:
                assert text[key] == ""
            elif isinstance(value, bool):
                assert text[key] == str(value).lower()
            elif isinstance(value, float):
                assert float(text[key]) == value  # repr round-trips exactly
            else:
                assert text[key] == str(value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.csv", "results.json"]


@pytest.mark.parametrize(
    ("index", "change", "message"),
    [
        (1, {"seed": 1.5}, r"rows\[1\]\['seed'\]: expected an int"),
        (0, {"constrained": 1}, r"rows\[0\]\['constrained'\]: expected a bool"),
        (0, {"omega": "0.3"}, r"rows\[0\]\['omega'\]: expected a finite float"),
        (0, {"omega": math.nan}, r"rows\[0\]\['omega'\]"),
        (0, {"state_feedback": "kf"}, r"rows\[0\]\['state_feedback'\]: expected 'ekf' or 'true'"),
        (
            0,
            {"clf_condition_rate": 1.5},
            r"rows\[0\]\['clf_condition_rate'\]: expected a float in \[0, 1\]",
        ),
        (0, {"rms_error": -0.1}, r"rows\[0\]\['rms_error'\]: expected a finite float >= 0"),
        (0, {"fallbacks": -1}, r"rows\[0\]\['fallbacks'\]: expected an int >= 0"),
        (0, {"controller": ""}, r"rows\[0\]\['controller'\]"),
        (0, {"solver": "x"}, r"rows\[0\]: unknown key 'solver'"),
        (0, {"u_min": -15.0}, r"rows\[0\]: constrained is False but u_min/u_max are set"),
        (
            0,
            {"constrained": True},
            r"rows\[0\]: constrained is True but u_min and u_max are both None",
        ),
        (
            0,
            {"constrained": True, "u_min": 1.0, "u_max": -1.0},
            r"rows\[0\]\['u_min'\]: 1.0 is not below",
        ),
    ],
)
def test_invalid_rows_name_index_and_key(index: int, change: dict, message: str) -> None:
    rows = [make_row(seed=0), make_row(seed=1)]
    rows[index].update(change)
    with pytest.raises(ValueError, match=message):
        results.validate_rows(rows)


def test_missing_key_and_duplicate_run_are_rejected(tmp_path: Path) -> None:
    row = make_row()
    del row["saturation_rate"]
    with pytest.raises(ValueError, match=r"rows\[0\]: missing key 'saturation_rate'"):
        results.write_results(tmp_path, [row])
    with pytest.raises(ValueError, match=r"rows\[1\]: duplicates rows\[0\]"):
        results.write_results(tmp_path, [make_row(), make_row(mean_abs_error=0.5)])
    with pytest.raises(ValueError, match=r"rows\[0\]: expected a dict"):
        results.validate_rows([("controller", "socp")])
    assert list(tmp_path.iterdir()) == []


def test_read_results_rejects_other_schema(tmp_path: Path) -> None:
    (tmp_path / "results.json").write_text(json.dumps({"schema": 2, "rows": []}))
    with pytest.raises(ValueError, match="schema 1"):
        results.read_results(tmp_path)
