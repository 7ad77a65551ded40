"""Markdown building blocks of the report: pipe tables and the text of a table cell."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["cell_text", "percent_text", "table"]

_MAX_LISTED = 10


def percent_text(value: object) -> str:
    """A share as a percentage with one decimal (``0.125`` -> ``12.5%``); ``—`` for anything
    that is not a number (``None``, a missing record)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "—"
    return f"{100 * value:.1f}%"


def cell_text(value: object) -> str:
    """A value as table-cell text: ``—`` for ``None``, 4 significant digits for a float, at most
    ten items of a list, and no ``|`` or newline that would break the table."""
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        shown = ", ".join(cell_text(item) for item in value[:_MAX_LISTED])
        return shown + (f", … ({len(value)} items)" if len(value) > _MAX_LISTED else "")
    return str(value).replace("|", "\\|").replace("\n", " ")


def table(header: Sequence[str], body: Sequence[Sequence[str]]) -> list[str]:
    """The lines of a pipe table with ``header`` and the rows of ``body``, then a blank line."""
    return [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
        *("| " + " | ".join(cells) + " |" for cells in body),
        "",
    ]
