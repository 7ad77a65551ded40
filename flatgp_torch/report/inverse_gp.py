r"""The report's section on the inverse GP of the robust LQR of [5], against the plant's truth.

[5]'s controller learns the inverse correction :math:`g(z, v)` from pairs :math:`(z_i, v_i)` and
divides by the learned :math:`1 + \partial\mu/\partial v`, whose true value is
:math:`\hat\beta(z) / \beta(z)` (:mod:`~flatgp_torch.pipelines.inverse_check`, which measures it
at training time on the held-out block and on the first evaluation reference). With EKF
targets the inputs :math:`\hat v_i` carry the estimation noise (errors in variables), which
pulls the learned slope towards :math:`-1`: the denominator then sits near or below 0 and the
ratio bound at its cap :math:`c_0`. The section shows every posterior's check and one line per
kind of training targets, pooled over its posteriors, computed from the same numbers.
"""

from __future__ import annotations

from collections.abc import Mapping
from statistics import median

from flatgp_torch.report.labels import CHECK_TITLES
from flatgp_torch.report.markdown import cell_text, percent_text, table

__all__ = ["inverse_gp_section"]

_CHECK = "evaluation_reference"  # the samples the per-targets summary lines read


def _checks(summaries: Mapping[str, Mapping[str, object]]) -> dict[str, Mapping[str, object]]:
    """Each posterior's ``inverse_gp`` block (posteriors without one are left out)."""
    return {
        key: summary["inverse_gp"]
        for key, summary in summaries.items()
        if isinstance(summary.get("inverse_gp"), Mapping)
    }


def _targets_line(targets: str, checks: list[Mapping[str, object]]) -> str:
    """One sentence on the posteriors trained on ``targets``, pooled over them."""
    learned = median(float(c["denominator_median"]) for c in checks)
    due = median(float(c["denominator_true_median"]) for c in checks)
    nonpositive = sum(float(c["denominator_nonpositive"]) for c in checks) / len(checks)
    at_cap = sum(float(c["bound_at_cap"]) for c in checks) / len(checks)
    return (
        f"- {targets} targets ({len(checks)} posterior{'s' * (len(checks) != 1)}, "
        f"{CHECK_TITLES[_CHECK]}): learned 1 + dmu/dv {learned:.3g} where {due:.3g} is due "
        f"(medians), <= 0 at {percent_text(nonpositive)} of the points, the bound at its cap "
        f"at {percent_text(at_cap)}."
    )


def inverse_gp_section(summaries: Mapping[str, Mapping[str, object]]) -> list[str]:
    """``## The inverse GP of robust LQR [5]`` (module docstring); nothing when no posterior of
    the run has an inverse GP."""
    found = _checks(summaries)
    if not found:
        return []
    body = []
    by_targets: dict[str, list[Mapping[str, object]]] = {}
    for key, checks in found.items():
        for name, check in checks.items():
            if not isinstance(check, Mapping):
                continue
            body.append([
                key, CHECK_TITLES.get(name, name), cell_text(check.get("num_points")),
                cell_text(check.get("rmse")), cell_text(check.get("denominator_median")),
                cell_text(check.get("denominator_true_median")),
                percent_text(check.get("denominator_nonpositive")), cell_text(check.get("bound_median")),
                percent_text(check.get("bound_at_cap")),
            ])  # fmt: skip
            if name == _CHECK:
                by_targets.setdefault(key.partition("/")[2] or key, []).append(check)
    return [
        "## The inverse GP of robust LQR [5]",
        "",
        "How to read this: the robust LQR of [5] divides by the learned 1 + dmu/dv of its "
        "inverse GP, whose true value is beta_hat(z) / beta(z); each posterior's inverse GP "
        "(training seed/targets) at true flat states and flat inputs: the RMSE of mu against "
        "the true correction g, the medians of the learned and the true 1 + dmu/dv, the share "
        "of points where the learned one is <= 0, and the median bound c (delta and c0 of the "
        "first robust_lqr entry) with the share at its cap. EKF targets put the estimation "
        "noise into the GP's input v (errors in variables), which pulls dmu/dv towards -1.",
        "",
        *(_targets_line(targets, checks) for targets, checks in by_targets.items()),
        "",
        *table(
            [
                "posterior",
                "checked on",
                "points",
                "RMSE(mu - g)",
                "1 + dmu/dv",
                "true beta_hat/beta",
                "share <= 0",
                "median c",
                "c at the cap",
            ],
            body,
        ),
    ]
