"""The result: :class:`LitmusReport`, its findings as data, and their views (words, figures, HTML).

:mod:`~gym_litmus.report.findings` holds the data, the verdict and the JSON round trip
and imports no view; :mod:`~gym_litmus.report.litmus_report` adds the views
(:mod:`~gym_litmus.report.words`, :mod:`~gym_litmus.report.figures`,
:mod:`~gym_litmus.report.html`); :mod:`~gym_litmus.report.figure_data` computes what the
figures show beyond the numbers.
"""

from gym_litmus.report.findings import MAX_JSON_DEPTH, NON_FINITE_FIELDS, SCHEMA_VERSION, VERDICTS, Findings
from gym_litmus.report.litmus_report import LitmusReport

__all__ = ["MAX_JSON_DEPTH", "NON_FINITE_FIELDS", "SCHEMA_VERSION", "VERDICTS", "Findings", "LitmusReport"]
