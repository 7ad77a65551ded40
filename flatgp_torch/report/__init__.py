r"""The evaluation report, in one module per concept.

- :mod:`~flatgp_torch.report.results`: the results file format (row schema, results.json / .csv);
- :mod:`~flatgp_torch.report.statistics`: seed intervals, error tables, time and guarantee summaries;
- :mod:`~flatgp_torch.report.claims`: the paper's claims restated as measured statements;
- :mod:`~flatgp_torch.report.labels`, :mod:`~flatgp_torch.report.markdown`,
  :mod:`~flatgp_torch.report.context`: names, tables and the run-metadata sections;
- :mod:`~flatgp_torch.report.document`: ``report.md`` and its figures (:func:`write_report`);
- :mod:`~flatgp_torch.report.plane`: the report of several flat outputs (:class:`PlaneTrace`).

An evaluation needs only the names re-exported here.
"""

from __future__ import annotations

from flatgp_torch.report.document import Trace, format_interval, write_report
from flatgp_torch.report.plane import PlaneTrace
from flatgp_torch.report.results import ROW_KEYS, read_results, validate_rows, write_results

__all__ = [
    "ROW_KEYS",
    "PlaneTrace",
    "Trace",
    "format_interval",
    "read_results",
    "validate_rows",
    "write_report",
    "write_results",
]
