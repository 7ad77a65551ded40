r"""Statistics of result rows over seeds and runs: Figure 2's error tables, step times, guarantees.

Every error cell aggregates the runs of its (controller, scenario) over seeds
:math:`x_1, \dots, x_n` as the mean and the half-width of the two-sided 95% Student-t interval

.. math::

    \bar x \pm t_{0.975,\,n-1}\,\frac{s}{\sqrt n}, \qquad
    s^2 = \frac{1}{n-1}\sum_{i=1}^n (x_i - \bar x)^2,

which is undefined for :math:`n = 1` (the half-width is then ``None``). When the rows come
from two or more training seeds (posteriors), the :math:`x_i` are the training seeds' means
over their noise seeds (:func:`nested_interval`): the interval is over training seeds, with
the noise seeds nested inside; otherwise the :math:`x_i` are the noise seeds' values.
Per-step computation time is pooled over the runs :math:`r = 1..R` of a controller, each
with the same number of steps, from their means :math:`m_r` and standard deviations
:math:`s_r`:

.. math::

    \bar m = \frac1R \sum_r m_r, \qquad
    \sigma^2 = \frac1R \sum_r \left(s_r^2 + m_r^2\right) - \bar m^2 .
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from flatgp_torch.report.labels import bounds_sort_key, controller_order
from flatgp_torch.report.results import (
    STATE_FEEDBACK,
    Bounds,
    Scenario,
    is_timed,
    scenario_key,
    validated,
)

__all__ = [
    "CONFIDENCE",
    "ControllerError",
    "ErrorTable",
    "GuaranteeSummary",
    "SeedInterval",
    "TimeSummary",
    "controller_errors",
    "error_tables",
    "guarantee_summaries",
    "interval_unit",
    "nested_interval",
    "seed_interval",
    "time_summaries",
]

CONFIDENCE = 0.95


@dataclass(frozen=True)
class SeedInterval:
    r"""Mean over seeds with the half-width of its two-sided Student-t interval (``None`` if n = 1)."""

    mean: float
    half_width: float | None
    n: int


def seed_interval(values: Sequence[float], level: float = CONFIDENCE) -> SeedInterval:
    r"""Mean of ``values`` and the half-width :math:`t_{(1+\ell)/2,\,n-1}\,s/\sqrt n`.

    Equal values (a deterministic run repeated over seeds) give the mean itself and a half-width
    of exactly 0, not the rounding error of the floating-point mean and standard deviation.
    """
    sample = np.asarray(values, dtype=np.float64)
    if sample.ndim != 1 or sample.size == 0:
        raise ValueError(f"values: expected a non-empty 1-D sample, got shape {sample.shape}")
    n = sample.size
    if n == 1:
        return SeedInterval(float(sample[0]), None, 1)
    if np.all(sample == sample[0]):
        return SeedInterval(float(sample[0]), 0.0, n)
    quantile = stats.t.ppf(0.5 + level / 2.0, df=n - 1)
    half_width = quantile * sample.std(ddof=1) / math.sqrt(n)
    return SeedInterval(float(sample.mean()), float(half_width), n)


def _training_seeds(rows: Sequence[Mapping[str, object]]) -> set[object]:
    return {row.get("training_seed") for row in rows}


def interval_unit(rows: Sequence[Mapping[str, object]]) -> str:
    """What the intervals of ``rows`` run over: ``"training seeds"`` or ``"noise seeds"``."""
    return "training seeds" if len(_training_seeds(rows)) >= 2 else "noise seeds"


def nested_interval(
    rows: Sequence[Mapping[str, object]], key: str, level: float = CONFIDENCE
) -> SeedInterval:
    """:func:`seed_interval` of ``key`` over training seeds (each the mean of its rows) when
    ``rows`` hold two or more training seeds, else over the rows themselves."""
    if len(_training_seeds(rows)) < 2:
        return seed_interval([float(row[key]) for row in rows], level)
    by_seed: dict[object, list[float]] = {}
    for row in rows:
        by_seed.setdefault(row.get("training_seed"), []).append(float(row[key]))
    return seed_interval([float(np.mean(values)) for values in by_seed.values()], level)


@dataclass(frozen=True)
class ErrorTable:
    """Figure 2 (a) or (b): mean tracking error per scenario and controller, over seeds.

    ``saturation`` holds, per cell, the mean over seeds of the share of control steps whose
    input lay on a bound (always 0 without bounds).
    """

    state_feedback: str
    bounds: Bounds | None
    scenarios: tuple[Scenario, ...]
    controllers: tuple[str, ...]
    cells: Mapping[tuple[Scenario, str], SeedInterval]
    saturation: Mapping[tuple[Scenario, str], float]

    def average(self, controller: str, scenarios: Sequence[Scenario] | None = None) -> float:
        """Mean over ``scenarios`` (default: all this controller ran) of the per-scenario means."""
        chosen = self.scenarios if scenarios is None else scenarios
        means = [self.cells[s, controller].mean for s in chosen if (s, controller) in self.cells]
        return float(np.mean(means)) if means else math.nan

    @property
    def bounds_ever_active(self) -> bool:
        """Whether the input lay on a bound at any step of any run of this table."""
        return any(rate > 0.0 for rate in self.saturation.values())


@dataclass(frozen=True)
class TimeSummary:
    """Figure 2 (c): per-step decision time of one controller in one bound setting.

    ``median_s`` is the median over runs of each run's median step time, ``median_p10_s`` and
    ``median_p90_s`` the 10th and 90th percentiles of those run medians.
    """

    controller: str
    constrained: bool
    mean_s: float
    std_s: float
    seed_mean: SeedInterval
    median_s: float
    p99_s: float
    runs: int
    median_p10_s: float = math.nan
    median_p90_s: float = math.nan


@dataclass(frozen=True)
class GuaranteeSummary:
    """CLF decrease condition, fallbacks, saturation, slack activity and input smoothness of
    one controller in one bound setting (``slack_active_mean`` ``None``: no slack)."""

    controller: str
    constrained: bool
    clf_rate_mean: float
    clf_rate_min: float
    fallbacks: int
    saturation_mean: float
    runs: int
    slack_active_mean: float | None = None
    total_variation_mean: float | None = None
    rms_delta_u_mean: float | None = None


@dataclass(frozen=True)
class ControllerError:
    """Mean tracking error of one controller in one (feedback, bound) setting over all its
    scenarios, with the :func:`nested_interval`, and its median step time over its timed runs
    (``None``: none timed)."""

    state_feedback: str
    controller: str
    constrained: bool
    error: SeedInterval
    median_step_s: float | None


def error_tables(rows: Sequence[Mapping[str, object]]) -> list[ErrorTable]:
    """One :class:`ErrorTable` of ``mean_abs_error`` per (state feedback, bound setting)."""
    groups: dict[tuple[str, Bounds | None], dict[tuple[Scenario, str], list[Mapping]]] = {}
    for row in validated(rows):
        feedback, bounds, amplitude, omega = scenario_key(row)
        cells = groups.setdefault((feedback, bounds), {})
        cells.setdefault(((amplitude, omega), row["controller"]), []).append(row)
    tables = []
    for feedback, bounds in sorted(
        groups, key=lambda k: (STATE_FEEDBACK.index(k[0]), bounds_sort_key(k[1]))
    ):
        runs = groups[feedback, bounds]
        tables.append(
            ErrorTable(
                state_feedback=feedback,
                bounds=bounds,
                scenarios=tuple(sorted({scenario for scenario, _ in runs})),
                controllers=controller_order([controller for _, controller in runs]),
                cells={
                    key: nested_interval(group, "mean_abs_error") for key, group in runs.items()
                },
                saturation={
                    key: float(np.mean([row["saturation_rate"] for row in group]))
                    for key, group in runs.items()
                },
            )
        )
    return tables


def _seed_means(rows: Sequence[Mapping[str, object]], key: str) -> list[float]:
    by_seed: dict[int, list[float]] = {}
    for row in rows:
        by_seed.setdefault(row["seed"], []).append(row[key])
    return [float(np.mean(by_seed[seed])) for seed in sorted(by_seed)]


def _by_controller(
    rows: Sequence[Mapping[str, object]], state_feedback: str
) -> dict[tuple[str, bool], list[Mapping[str, object]]]:
    groups: dict[tuple[str, bool], list[Mapping[str, object]]] = {}
    for row in rows:
        if row["state_feedback"] == state_feedback:
            groups.setdefault((row["controller"], row["constrained"]), []).append(row)
    order = controller_order([controller for controller, _ in groups])
    return {key: groups[key] for key in sorted(groups, key=lambda k: (order.index(k[0]), k[1]))}


def time_summaries(rows: Sequence[Mapping[str, object]], state_feedback: str) -> list[TimeSummary]:
    """Pooled per-step time of each (controller, bound setting) run with ``state_feedback``,
    over its timed runs (none: no summary)."""
    summaries = []
    timed = [row for row in validated(rows) if is_timed(row)]
    for (controller, constrained), group in _by_controller(timed, state_feedback).items():
        means = np.array([row["step_time_mean_s"] for row in group])
        stds = np.array([row["step_time_std_s"] for row in group])
        pooled_mean = float(means.mean())
        pooled_var = float(np.mean(stds**2 + means**2)) - pooled_mean**2
        summaries.append(
            TimeSummary(
                controller=controller,
                constrained=constrained,
                mean_s=pooled_mean,
                std_s=math.sqrt(max(pooled_var, 0.0)),
                seed_mean=seed_interval(_seed_means(group, "step_time_mean_s")),
                median_s=float(np.median([row["step_time_median_s"] for row in group])),
                p99_s=float(max(row["step_time_p99_s"] for row in group)),
                runs=len(group),
                median_p10_s=float(np.percentile([r["step_time_median_s"] for r in group], 10)),
                median_p90_s=float(np.percentile([r["step_time_median_s"] for r in group], 90)),
            )
        )
    return summaries


def guarantee_summaries(
    rows: Sequence[Mapping[str, object]], state_feedback: str
) -> list[GuaranteeSummary]:
    """CLF-condition rate (mean and worst run), total fallbacks and mean saturation rate."""
    summaries = []
    for (controller, constrained), group in _by_controller(validated(rows), state_feedback).items():
        clf = [row["clf_condition_rate"] for row in group]
        summaries.append(
            GuaranteeSummary(
                controller=controller,
                constrained=constrained,
                clf_rate_mean=float(np.mean(clf)),
                clf_rate_min=float(min(clf)),
                fallbacks=sum(row["fallbacks"] for row in group),
                saturation_mean=float(np.mean([row["saturation_rate"] for row in group])),
                runs=len(group),
                slack_active_mean=_optional_mean(group, "slack_active_rate"),
                total_variation_mean=_optional_mean(group, "total_variation_u"),
                rms_delta_u_mean=_optional_mean(group, "rms_delta_u"),
            )
        )
    return summaries


def _optional_mean(rows: Sequence[Mapping[str, object]], key: str) -> float | None:
    """Mean of ``key`` over the rows that have it, ``None`` if none has."""
    values = [row[key] for row in rows if row.get(key) is not None]
    return float(np.mean(values)) if values else None


def _optional_median(rows: Sequence[Mapping[str, object]], key: str) -> float | None:
    """Median of ``key`` over the rows that have it, ``None`` if none has."""
    values = [row[key] for row in rows if row.get(key) is not None]
    return float(np.median(values)) if values else None


def controller_errors(rows: Sequence[Mapping[str, object]]) -> list[ControllerError]:
    """:class:`ControllerError` per (state feedback, controller, bound setting), report order."""
    clean = validated(rows)
    summaries = []
    for feedback in STATE_FEEDBACK:
        for (controller, constrained), group in _by_controller(clean, feedback).items():
            summaries.append(
                ControllerError(
                    state_feedback=feedback,
                    controller=controller,
                    constrained=constrained,
                    error=nested_interval(group, "mean_abs_error"),
                    median_step_s=_optional_median(group, "step_time_median_s"),
                )
            )
    return summaries
