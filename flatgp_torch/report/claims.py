r"""The paper's Section V claims: the measured number and a verdict per claim and setting.

Error changes are relative: :math:`100\,(\bar e_a / \bar e_b - 1)` percent, where
:math:`\bar e` averages the per-scenario mean errors over the scenarios both controllers ran.
Time ratios divide the mean step times pooled over every timed run of each controller (both
bound settings, weighted by the number of runs; ``evaluation.timed_rollouts``). The paper timed its SOCP and QP with a generic conic
solver, so the time claims compare the cvxpy + Clarabel pair (labels :data:`GENERIC_SOLVER`);
the exact 1-D solvers are reported as *fast path* rows (not in the paper).

Each claim gets a verdict computed from the numbers (:data:`VERDICTS`) with a one-line reason:

=====================================  ========================================================
claim (paper)                          reproduced when
=====================================  ========================================================
SOCP vs nominal LQR: lower             the average change is < 0
SOCP vs robust LQR, no bounds: up to   the average change is < 0 (the SOCP is better)
-90%
SOCP vs robust LQR, bounded: nearly    the average change is <= :data:`NEARLY_AS_GOOD` percent
as good, up to -85%
SOCP vs constrained QP, bounded:       the average change is <= :data:`SIGNIFICANTLY_BETTER`
significantly better                   percent
SOCP time / QP time: comparable        the ratio is within a factor :data:`COMPARABLE_FACTOR`
robust LQR time / SOCP time: two       the ratio is >= :data:`TWO_ORDERS` (closer to 100 than
orders of magnitude                    to 10 on a log scale)
=====================================  ========================================================

A bounded claim is *not comparable* when the SOCP's input never lay on the bound in that table
("bound inactive on all SOCP steps": for it the bounded and the unbounded problem coincide); any
claim is *not comparable* when a controller it needs did not run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from flatgp_torch.report.labels import (
    bounds_text,
    display_name,
    format_seconds,
    scenario_text,
)
from flatgp_torch.report.markdown import table as markdown_table
from flatgp_torch.report.results import validated
from flatgp_torch.report.statistics import ErrorTable, TimeSummary, error_tables, time_summaries

__all__ = [
    "COMPARABLE_FACTOR",
    "GENERIC_SOLVER",
    "NEARLY_AS_GOOD",
    "SIGNIFICANTLY_BETTER",
    "TWO_ORDERS",
    "VERDICTS",
    "Claim",
    "claims",
    "verdict_table",
]

#: Verdicts.
VERDICTS = ("reproduced", "not reproduced", "not comparable")
#: "Nearly as good": at most this many percent more tracking error.
NEARLY_AS_GOOD = 10.0
#: "Significantly better": at least this many percent less tracking error.
SIGNIFICANTLY_BETTER = -10.0
#: "Comparable" times: within this factor of each other.
COMPARABLE_FACTOR = 3.0
#: "Two orders of magnitude": a ratio of at least 10^1.5.
TWO_ORDERS = 10.0**1.5
#: The result labels of the generic-solver (cvxpy + Clarabel) runs of a controller, as the
#: paper timed them.
GENERIC_SOLVER = {"socp": "socp_clarabel", "constrained_qp": "constrained_qp_clarabel"}


@dataclass(frozen=True)
class Claim:
    """A statement of the paper with the measured value (``None``: not measurable) and verdict."""

    topic: str
    measured: str
    paper: str
    value: float | None
    verdict: str = "not comparable"
    reason: str = ""
    value_text: str = "n/a"


def _not_comparable(topic: str, paper: str, needs: str) -> Claim:
    return Claim(topic, f"not measured (needs {needs})", paper, None, VERDICTS[2], needs)


def _error_claim(
    table: ErrorTable,
    ours: str,
    theirs: str,
    paper: str,
    threshold: float | None,
    input_unit: str,
) -> Claim:
    r"""``ours`` vs ``theirs`` in ``table``; reproduced when the change is ``< 0`` (threshold
    ``None``) or ``<= threshold`` percent."""
    bounds = bounds_text(table.bounds, input_unit)
    topic = f"{display_name(ours)} vs {display_name(theirs)}, {bounds}"
    shared = [
        s
        for s in table.scenarios
        if (s, ours) in table.cells
        and (s, theirs) in table.cells
        and table.cells[s, theirs].mean > 0
    ]
    if not shared:
        return _not_comparable(topic, paper, f"nonzero errors of {ours} and {theirs}")
    change = 100.0 * (table.average(ours, shared) / table.average(theirs, shared) - 1.0)
    per_scenario = {
        s: 100.0 * (table.cells[s, ours].mean / table.cells[s, theirs].mean - 1.0) for s in shared
    }
    low = min(per_scenario, key=per_scenario.__getitem__)
    high = max(per_scenario, key=per_scenario.__getitem__)
    measured = (
        f"{change:+.1f}% average tracking error over {len(shared)} scenarios; per scenario from "
        f"{per_scenario[low]:+.1f}% ({scenario_text(low)}) to "
        f"{per_scenario[high]:+.1f}% ({scenario_text(high)})"
    )
    if table.bounds is not None and not _ever_active(table, ours):
        reason = f"bound inactive on all {display_name(ours)} steps"
        return Claim(topic, measured, paper, change, VERDICTS[2], reason, f"{change:+.1f}%")
    limit = 0.0 if threshold is None else threshold
    holds = change < 0.0 if threshold is None else change <= threshold
    relation = (
        ("<" if threshold is None else "<=") if holds else (">=" if threshold is None else ">")
    )
    active = _active_text(table, ours)
    reason = f"{change:+.1f}% {relation} {limit:+g}%{active}"
    verdict = VERDICTS[0] if holds else VERDICTS[1]
    return Claim(topic, measured, paper, change, verdict, reason, f"{change:+.1f}%")


def _ever_active(table: ErrorTable, controller: str) -> bool:
    """Whether ``controller``'s input lay on a bound at any step of this table."""
    return any(rate > 0.0 for (_, c), rate in table.saturation.items() if c == controller)


def _active_text(table: ErrorTable, controller: str) -> str:
    """``; SOCP on the bound on 0-28% of steps`` (range over the scenarios) for a bounded table."""
    if table.bounds is None:
        return ""
    rates = [rate for (_, c), rate in table.saturation.items() if c == controller]
    low, high = 100 * min(rates), 100 * max(rates)
    return f"; {display_name(controller)} on the bound on {low:.0f}-{high:.0f}% of steps"


def _pooled(summaries: Sequence[TimeSummary], controller: str) -> float | None:
    chosen = [s for s in summaries if s.controller == controller]
    total = sum(s.runs for s in chosen)
    return sum(s.mean_s * s.runs for s in chosen) / total if total else None


def _time_claim(
    summaries: Sequence[TimeSummary],
    numerator: str,
    denominator: str,
    paper: str,
    holds: tuple[str, float] | None,
) -> Claim:
    r"""Ratio of pooled mean step times; ``holds`` = ``("within", f)`` (:math:`1/f \le r \le f`),
    ``("at least", f)`` or ``None`` (no verdict: not in the paper)."""
    topic = f"{display_name(numerator)} time / {display_name(denominator)} time"
    top, bottom = _pooled(summaries, numerator), _pooled(summaries, denominator)
    if top is None or bottom is None or bottom == 0.0:
        return _not_comparable(topic, paper, f"rows of {numerator} and {denominator}")
    ratio = top / bottom
    measured = (
        f"{ratio:.3g}x (mean step time over the timed runs: {format_seconds(top)} vs "
        f"{format_seconds(bottom)})"
    )
    if holds is None:
        return Claim(
            topic, measured, paper, ratio, VERDICTS[2], "not a claim of the paper", f"{ratio:.3g}x"
        )
    kind, factor = holds
    if kind == "within":
        ok = 1.0 / factor <= ratio <= factor
        reason = f"{ratio:.3g}x is {'within' if ok else 'outside'} a factor {factor:g}"
    else:
        ok = ratio >= factor
        reason = f"{ratio:.3g}x {'>=' if ok else '<'} {factor:.3g}x"
    verdict = VERDICTS[0] if ok else VERDICTS[1]
    return Claim(topic, measured, paper, ratio, verdict, reason, f"{ratio:.3g}x")


def claims(
    rows: Sequence[Mapping[str, object]], state_feedback: str, input_unit: str = ""
) -> list[Claim]:
    """The paper's Section V claims, measured on the rows run with ``state_feedback``; bounds are
    named in ``input_unit`` (see :func:`~flatgp_torch.report.labels.bounds_text`)."""
    clean = validated(rows)
    result = []
    for table in error_tables(clean):
        if table.state_feedback != state_feedback:
            continue
        if table.bounds is None:
            result.append(_error_claim(table, "socp", "robust_lqr", "up to -90%", None, input_unit))
        else:
            result.append(
                _error_claim(
                    table,
                    "socp",
                    "robust_lqr",
                    "nearly as good; up to -85% away from the training data",
                    NEARLY_AS_GOOD,
                    input_unit,
                )
            )
            result.append(
                _error_claim(
                    table,
                    "socp",
                    "constrained_qp",
                    "significantly better (Section VI)",
                    SIGNIFICANTLY_BETTER,
                    input_unit,
                )
            )
        result.append(
            _error_claim(
                table,
                "socp",
                "nominal_lqr",
                "lower error than the nominal model alone",
                None,
                input_unit,
            )
        )
    summaries = time_summaries(clean, state_feedback)
    socp, qp = GENERIC_SOLVER["socp"], GENERIC_SOLVER["constrained_qp"]
    result.append(_time_claim(summaries, socp, qp, "comparable", ("within", COMPARABLE_FACTOR)))
    result.append(
        _time_claim(
            summaries,
            "robust_lqr",
            socp,
            "nearly two orders of magnitude",
            ("at least", TWO_ORDERS),
        )
    )
    fast = "fast path, not in the paper"
    result.append(_time_claim(summaries, "socp", "constrained_qp", fast, None))
    result.append(_time_claim(summaries, socp, "socp", fast, None))
    timed = {socp, qp, "socp", "constrained_qp", "robust_lqr"}
    extras = dict.fromkeys(s.controller for s in summaries if s.controller not in timed)
    result.extend(_time_claim(summaries, extra, "socp", fast, None) for extra in extras)
    return result


def verdict_table(columns: Mapping[str, Sequence[Claim]]) -> list[str]:
    """Markdown: one row per claim, per column (a setting, or a plant and setting) the measured
    number with its verdict and reason. Claims are matched by topic; a missing one is ``-``."""
    topics = dict.fromkeys(c.topic for claims_ in columns.values() for c in claims_)
    paper = {c.topic: c.paper for claims_ in columns.values() for c in claims_}
    by_column = {name: {c.topic: c for c in claims_} for name, claims_ in columns.items()}

    def cell(claim: Claim | None) -> str:
        if claim is None:
            return "-"
        return f"{claim.value_text}: **{claim.verdict}** ({claim.reason})"

    body = [
        [topic, paper[topic], *(cell(by_column[name].get(topic)) for name in columns)]
        for topic in topics
    ]
    return markdown_table(["claim", "paper", *columns], body)
