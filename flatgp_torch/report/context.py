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

from flatgp_torch.report.markdown import cell_text, table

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


def training_section(training: Mapping[str, object]) -> list[str]:
    """Bound coverage of the first training seed (every float item whose dotted key ends in
    ``coverage``) and the calibrated value for the item ending in ``beta_half``; the
    hyperparameters and calibration of every seed have sections of their own
    (:mod:`flatgp_torch.report.evidence`)."""
    items = _flatten(training)
    lines = [
        "## Bound coverage away from the training data",
        "",
        "How to read this: the share of points where the SOCP's bound holds for the first "
        "training seed's posterior; every seed's coverage at k = 1, 2, 3 is in the calibration "
        "section.",
        "",
    ]
    beta_half = next((v for k, v in items if k.endswith("beta_half")), None)
    for key, value in items:
        if key.endswith("coverage") and isinstance(value, float):
            checked = key.rpartition(".")[0] or "held-out"
            lines.append(
                f"- `{key}`: {100 * value:.1f}% of the `{checked}` points satisfy "
                "|mu - psi| <= beta^(1/2) sigma"
            )
    if isinstance(beta_half, (int, float)):
        expected = calibrated_coverage(beta_half)
        lines.append(
            f"- a calibrated Gaussian posterior would give {100 * expected:.1f}% for beta^(1/2) = {beta_half:g}"
        )
    return [*lines, ""]
