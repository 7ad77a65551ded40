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
    assert payload["schema"] == results.RESULTS_SCHEMA
    assert payload["rows"][0]["seed"] == 7 and payload["rows"][0]["mean_abs_error"] == 0.125
    assert payload["rows"][1:] == [{**row, **NEW_FIELDS} for row in rows[1:]]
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
        (1, {"seed": 1.5}, r"rows\.1\.seed: expected an integer"),
        (0, {"constrained": 1}, r"rows\.0\.constrained: expected true or false"),
        (0, {"omega": "0.3"}, r"rows\.0\.omega: expected a finite number"),
        (0, {"omega": math.nan}, r"rows\.0\.omega: expected a finite number"),
        (
            0,
            {"state_feedback": "kf"},
            r"rows\.0\.state_feedback: expected one of \['ekf', 'true'\]",
        ),
        (0, {"clf_condition_rate": 1.5}, r"rows\.0\.clf_condition_rate: must be in \[0, 1\]"),
        (0, {"rms_error": -0.1}, r"rows\.0\.rms_error: must be >= 0"),
        (0, {"fallbacks": -1}, r"rows\.0\.fallbacks: must be >= 0"),
        (0, {"fallbacks": True}, r"rows\.0\.fallbacks: expected an integer"),
        (0, {"controller": ""}, r"rows\.0\.controller: expected a non-empty string"),
        (0, {"solver": "x"}, r"rows\.0\.solver: unknown key 'solver'"),
        (0, {"sweeps": {}}, r"rows\.0\.sweeps: unknown key 'sweeps' \(did you mean 'sweep'\?\)"),
        (0, {"slack_active_rate": -0.5}, r"rows\.0\.slack_active_rate: must be in \[0, 1\]"),
        (0, {"u_min": -15.0}, r"rows\.0: constrained is False but u_min/u_max are set"),
        (
            0,
            {"constrained": True},
            r"rows\.0: constrained is True but u_min and u_max are both None",
        ),
        (
            0,
            {"constrained": True, "u_min": 1.0, "u_max": -1.0},
            r"rows\.0\.u_min: 1.0 is not below",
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
    with pytest.raises(
        ValueError, match=r"rows\.0: missing required key\(s\) \['saturation_rate'\]"
    ):
        results.write_results(tmp_path, [row])
    with pytest.raises(ValueError, match=r"rows\.1: duplicates rows\.0"):
        results.write_results(tmp_path, [make_row(), make_row(mean_abs_error=0.5)])
    with pytest.raises(ValueError, match=r"rows\.0: expected a mapping"):
        results.validate_rows([("controller", "socp")])
    assert list(tmp_path.iterdir()) == []


def test_a_typed_row_is_validated_once_and_passes_through() -> None:
    row = results.make_row(make_row(seed=np.int64(3), omega=np.float64(0.9)))
    assert type(row.seed) is int and type(row.omega) is float
    assert row.bounds is None and row.scenario == ("true", None, 0.2, 0.9)
    assert results.parse_rows([row])[0] is row
    assert results.validate_rows([row]) == [{**make_row(seed=3, omega=0.9), **NEW_FIELDS}]


def test_the_report_chain_validates_once_and_the_public_api_always_checks(
    tmp_path: Path,
) -> None:
    clean = results.validated([make_row(seed=0), make_row(seed=1)])
    assert isinstance(clean, results.ValidatedRows)
    assert results.validated(clean) is clean  # the report's tables and claims: no second check
    clean[1]["seed"] = 0  # a changed row: the public functions still find the duplicate
    for check in (results.validate_rows, lambda rows: results.write_results(tmp_path, rows)):
        with pytest.raises(ValueError, match=r"rows\.1: duplicates rows\.0"):
            check(clean)
    assert list(tmp_path.iterdir()) == []
    results.write_results(tmp_path, [make_row(seed=0)])
    assert type(results.read_results(tmp_path)) is list  # a user's rows are plain rows


#: The optional multi-output fields, ``None`` on a single-output row.
MULTI_OUTPUT_FIELDS = {
    "reference": None,
    "input_bounds": None,
    "output_mean_abs_errors": None,
    "output_rms_errors": None,
    "output_max_abs_errors": None,
    "input_mean_abs": None,
    "input_max_abs": None,
    "input_saturation_rates": None,
    "input_total_variation": None,
    "constraint_violation_rates": None,
    "constraint_slack_active_rates": None,
}
NEW_FIELDS = {
    "training_seed": None,
    "sweep": None,
    "slack_active_rate": None,
    "total_variation_u": None,
    "rms_delta_u": None,
    **MULTI_OUTPUT_FIELDS,
}


def test_schema_2_fields_round_trip_and_schema_1_files_are_read(tmp_path: Path) -> None:
    swept = make_row(training_seed=4, sweep={"lqr.R": 0.5}, slack_active_rate=0.25)
    results.write_results(tmp_path, [swept])
    assert json.loads((tmp_path / "results.json").read_text())["schema"] == results.RESULTS_SCHEMA
    (row,) = results.read_results(tmp_path)
    assert row["sweep"] == {"lqr.R": 0.5} and row["training_seed"] == 4
    with open(tmp_path / "results.csv", newline="") as handle:
        assert json.loads(next(csv.DictReader(handle))["sweep"]) == {"lqr.R": 0.5}
    version_1 = make_row()  # the schema-1 fields only
    (tmp_path / "results.json").write_text(json.dumps({"schema": 1, "rows": [version_1]}))
    assert results.read_results(tmp_path) == [{**version_1, **NEW_FIELDS}]


def test_read_results_rejects_other_schema(tmp_path: Path) -> None:
    (tmp_path / "results.json").write_text(json.dumps({"schema": 4, "rows": []}))
    with pytest.raises(ValueError, match=r"schema \(1, 2, 3\)"):
        results.read_results(tmp_path)


def test_schema_3_rows_without_decision_times_round_trip(tmp_path: Path) -> None:
    """A rollout that did not time its decisions (``evaluation.timed_rollouts``) has ``None``
    step times; a negative one is still refused."""
    times = results.STEP_TIME_KEYS
    untimed = make_row(**dict.fromkeys(times))
    results.write_results(tmp_path, [untimed, make_row(seed=1)])
    (row, timed) = results.read_results(tmp_path)
    assert all(row[key] is None for key in times)
    assert all(isinstance(timed[key], float) for key in times)
    with open(tmp_path / "results.csv", newline="") as handle:
        assert next(csv.DictReader(handle))["step_time_median_s"] == ""
    with pytest.raises(ValueError, match="step_time_p99_s"):
        results.validate_rows([make_row(step_time_p99_s=-1.0)])
    with pytest.raises(ValueError, match="all set or all None"):
        results.validate_rows([make_row(step_time_p99_s=None)])
