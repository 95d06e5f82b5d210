"""``LitmusReport``: the report a check returns, its findings with their views.

The data and the verdict live in :class:`~gym_litmus.report.findings.Findings`, which
imports no view; this subclass adds the ways to read it (do-mpc keeps ``Graphics(data)``
apart from its data for the same reason). A ``LitmusReport`` is a ``Findings``, so
everything that takes findings takes a report.
"""

from __future__ import annotations

import os
from typing import Any

from gym_litmus.report.figures import plot
from gym_litmus.report.findings import Findings
from gym_litmus.report.html import report_fragment, write_html
from gym_litmus.report.words import opening, text

__all__ = ["LitmusReport"]


class LitmusReport(Findings):
    """Everything the litmus test measured, the verdict it implies, and its views.

    The fields, the verdict and the JSON round trip are :class:`Findings`'s; this adds
    :meth:`__str__` (the report in words), :attr:`headline`, :meth:`plot`,
    :meth:`to_html` and :meth:`_repr_html_` (Jupyter).
    """

    @property
    def headline(self) -> str:
        """Two or three plain sentences: the verdict, what it means, and the number behind it."""
        return opening(self)

    def plot(self, kind: str, ax: Any = None) -> Any:
        """One figure of the report, a matplotlib ``Figure`` (:func:`gym_litmus.report.figures.plot`).

        Args:
            kind: ``"closed_loops"``, ``"kappa"``, ``"disturbances"`` or ``"residuals"``
                (:data:`gym_litmus.report.figures.PLOT_KINDS`).
            ax: A matplotlib Axes whose place the figure's panels take; ``None`` for a
                new figure.

        Raises:
            InvalidArgumentError: An unknown ``kind``, or a report without figure data.
            MissingDependencyError: matplotlib is missing (``pip install gym-litmus[plot]``).
        """
        return plot(self, kind, ax)

    def to_html(self, path: str | os.PathLike[str] | None = None) -> str:
        """A self-contained HTML page of the report: words, figures (embedded PNG), settings, versions.

        Args:
            path: Where to write it (UTF-8); ``None`` only returns it.

        Returns:
            The HTML text.

        Raises:
            MissingDependencyError: matplotlib is missing (``pip install gym-litmus[plot]``).
        """
        return write_html([self], path)

    def _repr_html_(self) -> str:
        """What a Jupyter notebook shows: the HTML report (without figures where matplotlib is missing)."""
        return report_fragment(self, figures="if-available")

    def __str__(self) -> str:
        return text(self)
