r"""The report's opening sections: warnings, the run's metadata and the model's bound coverage.

The coverage section compares the measured fraction of held-out points with
:math:`|\mu(x) - \psi(x)| \le \beta^{1/2}\sigma(x)` to the fraction a calibrated Gaussian
posterior would give,

.. math::

    P\left(|\mu - \psi| \le \beta^{1/2}\sigma\right) = \operatorname{erf}\!\left(\beta^{1/2}/\sqrt 2\right).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from flatgp_torch.report.labels import CHECK_TITLES
from flatgp_torch.report.markdown import cell_text, percent_text, table

__all__ = ["calibrated_coverage", "context_section", "training_section", "warnings_section"]

#: Context keys with a section of their own.
_OWN_SECTIONS = ("training", "warnings", "posterior_summaries", "calibration", "bound_coverage")


def calibrated_coverage(beta_half: float) -> float:
    r"""The fraction :math:`\operatorname{erf}(\beta^{1/2}/\sqrt 2)` a calibrated posterior gives."""
    return math.erf(beta_half / math.sqrt(2.0))


def warnings_section(warnings: Sequence[str]) -> list[str]:
    """``## Warnings``: one bullet per warning (nothing when there are none)."""
    if not warnings:
        return []
    return ["## Warnings", "", *(f"- {warning}" for warning in warnings), ""]


def _flatten(mapping: Mapping[str, object], prefix: str = "") -> list[tuple[str, object]]:
    items: list[tuple[str, object]] = []
    for key, value in mapping.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping):
            items.extend(_flatten(value, dotted + "."))
        else:
            items.append((dotted, value))
    return items


def _is_record_list(value: object) -> bool:
    return (
        isinstance(value, (list, tuple))
        and bool(value)
        and all(isinstance(v, Mapping) for v in value)
    )


def _records_table(records: Sequence[Mapping[str, object]]) -> list[str]:
    header = list(dict.fromkeys(key for record in records for key in record))
    return table(header, [[cell_text(r.get(key)) for key in header] for r in records])


def context_section(context: Mapping[str, object]) -> list[str]:
    """``## Run``: scalar items in one table, then one table per mapping or list of records.

    ``context["training"]`` is left to :func:`training_section`, ``context["warnings"]`` to
    :func:`warnings_section`.
    """
    lines = ["## Run", ""]
    scalars = [
        (key, value)
        for key, value in context.items()
        if key not in _OWN_SECTIONS
        and not isinstance(value, Mapping)
        and not _is_record_list(value)
    ]
    if scalars:
        lines += table(["item", "value"], [[str(k), cell_text(v)] for k, v in scalars])
    for key, value in context.items():
        if key in _OWN_SECTIONS:
            continue
        if isinstance(value, Mapping) and value:
            lines += [
                f"### {key}",
                "",
                *table(["item", "value"], [[k, cell_text(v)] for k, v in _flatten(value)]),
            ]
        elif _is_record_list(value):
            lines += [f"### {key}", "", *_records_table(value)]
    return lines


def _checked_posteriors(
    summary: Mapping[str, object],
) -> list[tuple[str, object, dict[str, float]]]:
    """(targets, beta^(1/2), {check: coverage}) of the summary's main posterior and of each
    posterior under ``by_targets``; a check is an item with a float ``coverage``."""

    def coverages(part: Mapping[str, object]) -> dict[str, float]:
        found: dict[str, float] = {}
        for key, value in part.items():
            if not (isinstance(value, Mapping) and isinstance(value.get("coverage"), float)):
                continue
            found[key] = value["coverage"]
            outputs = value.get("outputs")  # a plant of several flat outputs: each one's too
            for name, output in (outputs if isinstance(outputs, Mapping) else {}).items():
                if isinstance(output, Mapping) and isinstance(output.get("coverage"), float):
                    found[f"{key}.outputs.{name}"] = output["coverage"]
        return found

    found = [(str(summary.get("targets", "main")), summary.get("beta_half"), coverages(summary))]
    by_targets = summary.get("by_targets")
    if isinstance(by_targets, Mapping):
        found += [
            (str(name), part.get("beta_half"), coverages(part))
            for name, part in by_targets.items()
            if isinstance(part, Mapping)
        ]
    return [entry for entry in found if entry[2]]


def _check_title(key: str) -> str:
    """``held-out block``, or ``held-out block, output x`` for ``held_out.outputs.x``."""
    check, _, output = key.partition(".outputs.")
    title = CHECK_TITLES.get(check, check)
    return f"{title}, output {output}" if output else title


def training_section(training: Mapping[str, object]) -> list[str]:
    r"""The share of checked points with :math:`|\mu - \psi| \le \beta^{1/2}\sigma`, per
    posterior of the first training seed (one per ``training.targets`` entry) and per check
    (pooled, and per flat output of a plant with several), next to the share a calibrated
    posterior gives; the calibration of every seed at k = 1, 2, 3 has a section of its own
    (:mod:`flatgp_torch.report.evidence`)."""
    posteriors = _checked_posteriors(training)
    if not posteriors:
        return []
    checks = list(dict.fromkeys(key for _, _, found in posteriors for key in found))
    body = []
    for targets, beta_half, found in posteriors:
        calibrated = percent_text(
            calibrated_coverage(beta_half) if isinstance(beta_half, (int, float)) else None
        )
        shares = [percent_text(found.get(key)) for key in checks]
        body.append([targets, cell_text(beta_half), *shares, calibrated])
    return [
        "## Bound coverage away from the training data",
        "",
        "How to read this: the share of points where the SOCP's bound |mu - psi| <= "
        "beta^(1/2) sigma holds (psi the plant's true flat input), for each posterior of the "
        "first training seed (named by its training targets), against the share a calibrated "
        "Gaussian posterior gives; every seed's coverage at k = 1, 2, 3 is in the calibration "
        "section.",
        "",
        *table(
            [
                "posterior (targets)",
                "beta^(1/2)",
                *map(_check_title, checks),
                "calibrated",
            ],
            body,
        ),
    ]
