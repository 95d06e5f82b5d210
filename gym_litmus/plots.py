"""Old home of the report's figures, kept for one release: use :mod:`gym_litmus.report.figures`."""

from gym_litmus.report.figures import PLOT_KINDS, plot, png

__all__ = ["PLOT_KINDS", "plot", "png"]
