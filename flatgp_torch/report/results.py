r"""The results files of an evaluation run: the typed row :class:`ResultRow`, results.json / .csv.

A *row* summarises one closed-loop run: one controller on one scenario (reference
:math:`y_{ref} = A\,t\sin(\omega t)`, with or without input bounds) for one noise seed and one
state-feedback setting (``"ekf"``: sensors and the EKF in the loop; ``"true"``: the true flat
state, the paper's setting). A row is built and validated once, by :func:`make_row` (or
:func:`flatgp_torch.schema.build`), with the one schema mechanism of :mod:`flatgp_torch.schema`;
:data:`ROW_KEYS` lists its fields in the column order of results.csv.

Schema 2 adds the optional fields ``training_seed``, ``sweep`` (mapping of swept config keys to
their values), ``slack_active_rate``, ``total_variation_u`` and ``rms_delta_u`` to the fields
of schema 1, which :func:`read_results` still reads (the new fields are then ``None``).

A plant with several flat outputs or inputs (the planar quadrotor) fills the optional
multi-output fields as well (``None`` on single-output rows): the reference kind, the
per-input bound setting, per-output tracking errors, per-input statistics and the violation
rate of each flat-state chance constraint; its ``*_error`` fields are then those of the
Euclidean error :math:`\|y_t - y^{ref}_t\|_2` (for one output exactly :math:`|y_t - y^{ref}_t|`).
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from flatgp_torch.atomic import atomic_write_text
from flatgp_torch.schema import NON_NEGATIVE, SchemaError, build, check, join, to_data

__all__ = [
    "READABLE_SCHEMAS",
    "RESULTS_SCHEMA",
    "ROW_KEYS",
    "STATE_FEEDBACK",
    "STEP_TIME_KEYS",
    "Bounds",
    "ChannelBounds",
    "ResultRow",
    "Scenario",
    "ValidatedRows",
    "check_bounds",
    "is_timed",
    "make_row",
    "parse_rows",
    "read_results",
    "row_bounds",
    "scenario_key",
    "validate_rows",
    "validated",
    "write_results",
]

#: 3: the ``step_time_*`` fields may be ``None`` (a rollout that did not time its decisions).
RESULTS_SCHEMA = 3
#: Schema versions :func:`read_results` reads.
READABLE_SCHEMAS = (1, 2, 3)
STATE_FEEDBACK = ("ekf", "true")
#: The decision-time fields of a row: all set, or all ``None`` (an untimed rollout).
STEP_TIME_KEYS = ("step_time_median_s", "step_time_mean_s", "step_time_std_s", "step_time_p99_s")

Bounds = tuple[float | None, float | None]  # (u_min, u_max); None: no bound on that side
#: Per-input bounds of a multi-input row: one ``(u_min, u_max)`` or ``None`` (unbounded) per input.
ChannelBounds = tuple[tuple[float, float] | None, ...]
Scenario = tuple[float, float]  # (amplitude, omega) of the reference

_RATE = check("in [0, 1]", lambda value: 0.0 <= value <= 1.0)
_RATES = check("a list of values in [0, 1]", lambda v: all(0.0 <= x <= 1.0 for x in v))
_NON_NEGATIVES = check("a list of values >= 0", lambda v: all(x >= 0.0 for x in v))


def check_bounds(where: str, constrained: bool, u_min: float | None, u_max: float | None) -> None:
    """Raise :class:`~flatgp_torch.schema.SchemaError` (a ``ValueError``, key ``where``) unless
    the bounds agree with ``constrained``.

    A constrained run has at least one bound and ``u_min < u_max`` when both are set; an
    unconstrained run has neither.
    """
    if not constrained:
        if u_min is not None or u_max is not None:
            raise SchemaError(where, "constrained is False but u_min/u_max are set")
    elif u_min is None and u_max is None:
        raise SchemaError(where, "constrained is True but u_min and u_max are both None")
    elif u_min is not None and u_max is not None and not u_min < u_max:
        raise SchemaError(join(where, "u_min"), f"{u_min} is not below u_max = {u_max}")


@dataclass(frozen=True)
class ResultRow:
    r"""One closed-loop run and its metrics (errors in the flat output's unit, times in s).

    Attributes:
        controller: the controller's label; ``constrained``, ``u_min``, ``u_max``: its input
            bounds (``None``: no bound on that side); ``omega`` [rad/s], ``amplitude``: the
            reference; ``seed``: the noise seed; ``state_feedback``: ``"ekf"`` or ``"true"``.
        mean_abs_error, rms_error, max_abs_error: of :math:`y - y_{ref}`.
        step_time_*: the controller's decision time per step; ``None`` for a rollout that did
            not time it (``evaluation.timed_rollouts``; schema 3).
        fallbacks: steps on which the filter fell back to its safe input.
        clf_condition_rate: share of steps meeting the CLF decrease condition.
        saturation_rate: share of steps with the input on a bound.
        training_seed: seed of the training run of the posterior (schema 2).
        sweep: swept config keys and their values of this run (schema 2).
        slack_active_rate: share of steps with a positive CLF slack (schema 2).
        total_variation_u: :math:`\sum_k |u_{k+1} - u_k|` (schema 2).
        rms_delta_u: :math:`\sqrt{\mathrm{mean}_k (u_{k+1} - u_k)^2}` (schema 2).
        reference: the reference kind (multi-output rows).
        input_bounds: per-input bounds of a constrained multi-input row (``u_min``/``u_max``
            are then ``None``).
        output_mean_abs_errors, output_rms_errors, output_max_abs_errors: of each flat output.
        input_mean_abs, input_max_abs: :math:`|u_j|` per input; input_saturation_rates: share
            of steps with input :math:`j` on one of its bounds; input_total_variation:
            :math:`\sum_k |u_{j,k+1} - u_{j,k}|` per input.
        constraint_violation_rates: per ``state_constraints`` entry, the share of control
            steps at which the true flat state violated :math:`a^\top z \le b`.
        constraint_slack_active_rates: per entry, the share of steps with a positive chance
            slack (filters with chance constraints).
    """

    controller: str
    constrained: bool
    u_min: float | None
    u_max: float | None
    omega: float
    amplitude: float
    seed: int
    state_feedback: Literal["ekf", "true"]
    mean_abs_error: float = field(metadata=NON_NEGATIVE)
    rms_error: float = field(metadata=NON_NEGATIVE)
    max_abs_error: float = field(metadata=NON_NEGATIVE)
    step_time_median_s: float | None = field(metadata=NON_NEGATIVE)
    step_time_mean_s: float | None = field(metadata=NON_NEGATIVE)
    step_time_std_s: float | None = field(metadata=NON_NEGATIVE)
    step_time_p99_s: float | None = field(metadata=NON_NEGATIVE)
    fallbacks: int = field(metadata=NON_NEGATIVE)
    clf_condition_rate: float = field(metadata=_RATE)
    saturation_rate: float = field(metadata=_RATE)
    training_seed: int | None = field(default=None, metadata=NON_NEGATIVE)
    sweep: Mapping[str, Any] | None = None
    slack_active_rate: float | None = field(default=None, metadata=_RATE)
    total_variation_u: float | None = field(default=None, metadata=NON_NEGATIVE)
    rms_delta_u: float | None = field(default=None, metadata=NON_NEGATIVE)
    reference: str | None = None
    input_bounds: ChannelBounds | None = None
    output_mean_abs_errors: tuple[float, ...] | None = field(default=None, metadata=_NON_NEGATIVES)
    output_rms_errors: tuple[float, ...] | None = field(default=None, metadata=_NON_NEGATIVES)
    output_max_abs_errors: tuple[float, ...] | None = field(default=None, metadata=_NON_NEGATIVES)
    input_mean_abs: tuple[float, ...] | None = field(default=None, metadata=_NON_NEGATIVES)
    input_max_abs: tuple[float, ...] | None = field(default=None, metadata=_NON_NEGATIVES)
    input_saturation_rates: tuple[float, ...] | None = field(default=None, metadata=_RATES)
    input_total_variation: tuple[float, ...] | None = field(default=None, metadata=_NON_NEGATIVES)
    constraint_violation_rates: tuple[float, ...] | None = field(default=None, metadata=_RATES)
    constraint_slack_active_rates: tuple[float, ...] | None = field(default=None, metadata=_RATES)

    def __post_init__(self) -> None:
        times = [getattr(self, key) for key in STEP_TIME_KEYS]
        if any(value is None for value in times) and any(value is not None for value in times):
            raise SchemaError(
                "step_time_median_s", f"the fields {list(STEP_TIME_KEYS)} are all set or all None"
            )
        if self.input_bounds is None:
            check_bounds("", self.constrained, self.u_min, self.u_max)
            return
        if self.u_min is not None or self.u_max is not None or not self.constrained:
            raise SchemaError(
                "input_bounds", "a per-input row is constrained and has u_min = u_max = None"
            )
        if all(channel is None for channel in self.input_bounds):
            raise SchemaError("input_bounds", "every channel is None: the row is unconstrained")
        for index, channel in enumerate(self.input_bounds):
            if channel is not None and not channel[0] < channel[1]:
                raise SchemaError(f"input_bounds.{index}", f"{list(channel)}: needs u_min < u_max")

    @property
    def bounds(self) -> Bounds | None:
        """``(u_min, u_max)`` of a constrained row, ``None`` for an unconstrained one."""
        return (self.u_min, self.u_max) if self.constrained else None

    @property
    def scenario(self) -> tuple[str, Bounds | None, float, float]:
        """``(state_feedback, bounds, amplitude, omega)``: the run apart from controller and seed."""
        return (self.state_feedback, self.bounds, self.amplitude, self.omega)


ROW_KEYS: tuple[str, ...] = tuple(f.name for f in fields(ResultRow))


def is_timed(row: Mapping[str, object]) -> bool:
    """Whether the row's rollout timed its decisions (its ``step_time_*`` fields are set)."""
    return row["step_time_median_s"] is not None


def make_row(values: Mapping[str, object], where: str = "row") -> ResultRow:
    """Build and validate one row from its values (numpy scalars become plain Python numbers).

    Raises:
        SchemaError: naming ``where`` and the key, for a missing or unknown key, a value of the
            wrong type or range, or bounds inconsistent with ``constrained``.
    """
    return build(ResultRow, values, where)


def row_bounds(row: Mapping[str, object]) -> Bounds | None:
    """``(u_min, u_max)`` of a constrained row, ``None`` for an unconstrained one."""
    return (row["u_min"], row["u_max"]) if row["constrained"] else None  # type: ignore[return-value]


def scenario_key(row: Mapping[str, object]) -> tuple[str, Bounds | None, float, float]:
    """``(state_feedback, bounds, amplitude, omega)``: what a row's run was, apart from controller and seed."""
    return (row["state_feedback"], row_bounds(row), row["amplitude"], row["omega"])  # type: ignore[return-value]


def parse_rows(rows: Sequence[Mapping[str, object] | ResultRow]) -> list[ResultRow]:
    """Validate rows (mappings or :class:`ResultRow`) and check that no run appears twice.

    Raises:
        SchemaError: naming ``rows.<index>`` and the key of the first problem.
    """
    if isinstance(rows, (str, bytes)) or not isinstance(rows, Sequence):
        raise SchemaError("rows", f"expected a list of rows, got {type(rows).__name__}")
    parsed: list[ResultRow] = []
    seen: dict[tuple[object, ...], int] = {}
    for index, raw in enumerate(rows):
        row = make_row(raw, f"rows.{index}") if not isinstance(raw, ResultRow) else raw
        sweep = json.dumps(dict(row.sweep), sort_keys=True) if row.sweep is not None else None
        identity = (
            *row.scenario,
            row.reference,
            row.input_bounds,
            row.controller,
            row.seed,
            row.training_seed,
            sweep,
        )
        if identity in seen:
            raise SchemaError(
                f"rows.{index}",
                f"duplicates rows.{seen[identity]} (same controller, scenario, seeds, sweep)",
            )
        seen[identity] = index
        parsed.append(row)
    return parsed


class ValidatedRows(list):  # type: ignore[type-arg]
    """The rows :func:`validated` returns: already checked, passed through by :func:`validated`
    unchanged. Only the report's own chain (:func:`~flatgp_torch.report.write_report` and the
    tables and claims it builds) makes and reads them, so that it validates its rows once;
    :func:`validate_rows`, :func:`read_results` and :func:`write_results` always check."""


def validate_rows(rows: Sequence[Mapping[str, object] | ResultRow]) -> list[dict[str, object]]:
    """:func:`parse_rows` as plain-Python dicts with keys in :data:`ROW_KEYS` order."""
    return [to_data(row) for row in parse_rows(rows)]


def validated(rows: Sequence[Mapping[str, object] | ResultRow]) -> ValidatedRows:
    """:func:`validate_rows` as a :class:`ValidatedRows`; a :class:`ValidatedRows` is returned
    as it is (not checked again)."""
    if type(rows) is ValidatedRows:
        return rows
    return ValidatedRows(validate_rows(rows))


def _csv_cell(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (Mapping, list)):
        return json.dumps(value, sort_keys=True)
    return repr(value) if isinstance(value, float) else str(value)


def write_results(run_dir: Path, rows: Sequence[Mapping[str, object] | ResultRow]) -> None:
    """Write ``run_dir/results.json`` (``{"schema": RESULTS_SCHEMA, "rows": [...]}``) and ``results.csv``.

    Both hold the same validated rows; the CSV has the columns of :data:`ROW_KEYS`, an empty
    cell for ``None``, ``true``/``false`` for booleans and JSON for a ``sweep`` mapping. Each
    file is written atomically.
    """
    clean = validate_rows(rows)
    payload = {"schema": RESULTS_SCHEMA, "rows": clean}
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(ROW_KEYS)
    writer.writerows([_csv_cell(row[key]) for key in ROW_KEYS] for row in clean)
    run_dir = Path(run_dir)
    atomic_write_text(
        run_dir / "results.json", json.dumps(payload, indent=2, allow_nan=False) + "\n"
    )
    atomic_write_text(run_dir / "results.csv", buffer.getvalue())


def read_results(run_dir: Path) -> list[dict[str, object]]:
    """Read and validate the rows of ``run_dir/results.json`` (schema 1 or 2)."""
    path = Path(run_dir) / "results.json"
    try:
        payload = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: cannot read results ({error})") from None
    if not isinstance(payload, dict) or payload.get("schema") not in READABLE_SCHEMAS:
        raise ValueError(f"{path}: expected a results file with schema {READABLE_SCHEMAS}")
    try:
        return validate_rows(payload.get("rows", []))
    except SchemaError as error:
        raise ValueError(f"{path}: {error}") from None
