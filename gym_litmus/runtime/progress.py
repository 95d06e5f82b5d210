"""Progress bars that stay silent when nobody is watching, and one-line announcements beside them.

A bar is shown when ``enabled`` is True, or when it is None and stderr is a terminal.
Where there is no terminal (a script's output sent to a file, a CI job), ``enabled=None``
writes one line per finished stage instead (:func:`stage_done`), so a log shows the check
moving; every stage is also an INFO record of the ``gym_litmus`` logger.
:func:`announce` writes a line (the one-time C compile of :mod:`gym_litmus.control.jit`) where
a bar would be shown: inside :func:`progress_scope` by that scope's setting, elsewhere
when stderr is a terminal; not where logging already shows gym_litmus's INFO messages
(the CLI). It writes through ``tqdm.write``, so a running bar is not torn.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import sys
from collections.abc import Iterator
from typing import Any

__all__ = ["announce", "progress_bar", "progress_scope", "showing", "stage_done", "stage_started"]

# What the innermost progress_scope said: None outside any scope (then: a terminal decides).
_SCOPE: contextvars.ContextVar[bool | None] = contextvars.ContextVar("gym_litmus_progress", default=None)


def showing(enabled: bool | None) -> bool:
    """Whether bars (and announcements) are shown: ``enabled``, or for None whether stderr is a terminal."""
    if enabled is None:
        stream = sys.stderr
        return bool(stream is not None and hasattr(stream, "isatty") and stream.isatty())
    return bool(enabled)


def progress_bar(total: int | None, desc: str, enabled: bool | None, **kwargs: Any) -> Any:
    """A tqdm bar. ``enabled=None`` shows it only on a terminal; False never.

    Args:
        total: The count at which the bar is full, or None for a bar that counts without a
            total (for work whose end is not known in advance, like kappa's convergence).
        desc: The bar's label.
        enabled: True, False, or None (on a terminal).
        **kwargs: Passed to ``tqdm`` (``unit=...``).
    """
    from tqdm.auto import tqdm

    return tqdm(
        total=total,
        desc=desc,
        leave=False,
        disable=True if enabled is False else (None if enabled is None else False),
        **kwargs,
    )


@contextlib.contextmanager
def progress_scope(enabled: bool | None) -> Iterator[None]:
    """Within the block, :func:`announce` follows ``enabled`` (as the bars of the block do)."""
    token = _SCOPE.set(showing(enabled))
    try:
        yield
    finally:
        _SCOPE.reset(token)


def announce(message: str) -> None:
    """Write ``message`` as a line on stderr where progress bars are shown (see the module docstring)."""
    scope = _SCOPE.get()
    if not (showing(None) if scope is None else scope):
        return
    log = logging.getLogger("gym_litmus")
    if log.isEnabledFor(logging.INFO) and log.hasHandlers():  # the log says it already (the CLI's)
        return
    from tqdm.auto import tqdm

    tqdm.write(message, file=sys.stderr)


def stage_started(stage: str, enabled: bool | None) -> None:
    """Say that ``stage`` starts, as :func:`stage_done` says its end (``gym_litmus: kappa loops ...``).

    A log that sees only the ends of stages cannot tell a slow stage from a hung one. The
    record is DEBUG (the CLI's INFO log shows the ends alone).
    """
    _stage_line(f"{stage} ...", enabled, logging.DEBUG)


def stage_done(stage: str, seconds: float, enabled: bool | None) -> None:
    """Say that ``stage`` took ``seconds``: an INFO record, and a stderr line where no bar is shown.

    The line (``gym_litmus: collecting data done in 0.5 s``) is written for ``enabled=None``
    when stderr is not a terminal, unless logging already shows gym_litmus's INFO records
    (the CLI's). ``enabled=False`` writes none.
    """
    _stage_line(f"{stage} done in {seconds:.1f} s", enabled, logging.INFO)


def _stage_line(text: str, enabled: bool | None, level: int) -> None:
    log = logging.getLogger("gym_litmus")
    log.log(level, "%s", text)
    if enabled is not None or showing(None) or sys.stderr is None:
        return
    if log.isEnabledFor(logging.INFO) and log.hasHandlers():
        return
    print(f"gym_litmus: {text}", file=sys.stderr, flush=True)
