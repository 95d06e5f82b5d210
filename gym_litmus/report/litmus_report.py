"""``LitmusReport``: the report a check returns, its findings with their views.

The data and the verdict live in :class:`~gym_litmus.report.findings.Findings`, which
imports no view; this subclass adds the ways to read it (do-mpc keeps ``Graphics(data)``
apart from its data for the same reason). A ``LitmusReport`` is a ``Findings``, so
everything that takes findings takes a report.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gym_litmus.report import handover as _handover
from gym_litmus.report.figures import plot
from gym_litmus.report.findings import Findings
from gym_litmus.report.html import report_fragment, write_html
from gym_litmus.report.words import opening, text

if TYPE_CHECKING:
    from gym_litmus.control.policy import MPCPolicy, PolicyKind
    from gym_litmus.model.approx import ApproxModel, ControlTask
    from gym_litmus.report.handover import CorrectedApproxModel, Handover

__all__ = ["LitmusReport"]


class LitmusReport(Findings):
    """Everything the litmus test measured, the verdict it implies, and its views.

    The fields, the verdict and the JSON round trip are :class:`Findings`'s; this adds
    :meth:`__str__` (the report in words), :attr:`headline`, :meth:`plot`,
    :meth:`to_html` and :meth:`_repr_html_` (Jupyter), and the fix it hands over
    (:mod:`gym_litmus.report.handover`): :meth:`corrected_model`, :meth:`save_corrected`
    and :meth:`policy`. ``check()`` attaches the model, task and ``state_fn`` it ran with
    (:attr:`handover`); a report loaded from JSON, a copy or an unpickled one has none, so
    those methods need ``model=`` there.
    """

    def __getstate__(self) -> dict[str, Any]:
        # the attached model is the user's code, not the report's data: a pickle or copy leaves it out
        return {k: v for k, v in self.__dict__.items() if k != "_handover"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    @property
    def handover(self) -> Handover | None:
        """The model, task, ``state_fn`` and spaces ``check()`` ran with; ``None`` for a loaded report."""
        return _handover.handover_of(self)

    def corrected_model(
        self, model: ApproxModel | None = None, *, task: ControlTask | None = None
    ) -> CorrectedApproxModel:
        """The model plus the learnt correction, ``f + m_hat``: an ``ApproxModel`` for ``check()``, ``MPC`` or CasADi.

        Args:
            model: The model the check ran on; ``None``: the one ``check()`` attached.
            task: The task it carries; ``None``: the check's, else ``model.task``.

        Raises:
            InvalidArgumentError: No correction (``realisable=False``), or no model to correct.
            RecordingError: ``model`` is not the report's model (their fingerprints differ).
        """
        return _handover.corrected_model(self, model, task)

    def save_corrected(self, path: str | os.PathLike[str], model: ApproxModel | None = None) -> Path:
        """Save the learnt correction as JSON with the model's fingerprint (:func:`gym_litmus.load_corrected` reads it).

        Raises:
            InvalidArgumentError: No correction, or no model.
            RecordingError: ``model`` is not the report's model.
            CheckpointError: ``path`` cannot be written.
        """
        return _handover.save_corrected(self, path, model)

    def policy(self, kind: PolicyKind = "corrected", model: ApproxModel | None = None, **options: Any) -> MPCPolicy:
        """The corrected (or nominal) MPC as a policy with SB3's ``predict``, as the plant check ran it.

        For ``stable_baselines3.common.evaluation.evaluate_policy`` (one observation or a
        VecEnv's batch) and for deployment; it maps observations to model states with the
        check's ``state_fn``. One MPC solve per env and step (cart pole: 0.07 ms as
        compiled C, 0.23 ms on CasADi's virtual machine; :mod:`gym_litmus.control.policy`).

        Args:
            kind: ``"corrected"`` (plans with the model plus the learnt correction) or ``"nominal"``.
            model: The model the check ran on; ``None``: the one ``check()`` attached.
            **options: :func:`gym_litmus.report.handover.policy`'s keywords: ``task``,
                ``state_fn``, ``observation_space`` (each ``None``: the check's), ``solver``
                and ``jit`` (``None``: as the check ran).

        Raises:
            InvalidArgumentError: An unknown ``kind``, no model, or ``"corrected"`` without a correction.
            RecordingError: ``model`` is not the report's model.
        """
        return _handover.policy(self, kind, model, **options)

    @property
    def headline(self) -> str:
        """Two or three plain sentences: the verdict, what it means, and the number behind it."""
        return opening(self)

    def plot(self, kind: str, ax: Any = None) -> Any:
        """One figure of the report, a matplotlib ``Figure`` (:func:`gym_litmus.report.figures.plot`).

        Args:
            kind: ``"closed_loops"``, ``"plant_loops"``, ``"kappa"``, ``"disturbances"`` or ``"residuals"``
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
