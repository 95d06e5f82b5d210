"""The exception hierarchy of gym_litmus.

Every error the package raises on bad input derives from :class:`LitmusError`, and
also from the built-in type a caller would expect (``ValueError`` or ``TypeError``),
so ``except ValueError`` keeps working.
"""

from __future__ import annotations

__all__ = [
    "LitmusError",
    "DimensionMismatchError",
    "UnsupportedActionSpaceError",
    "NonFiniteDataError",
    "NegativeCostError",
    "NoDataError",
    "ConformanceError",
    "IdentificationError",
    "CompilationError",
    "InvalidArgumentError",
    "InvalidTypeError",
    "InvalidModelError",
    "NonFiniteModelError",
    "SolverError",
    "EnvStepError",
    "RecordingError",
    "CheckpointError",
    "ReportFormatError",
    "MissingDependencyError",
    "TrainingAborted",
    "LitmusWarning",
    "Terminated",
]


class LitmusError(Exception):
    """Base class of every error raised by gym_litmus."""


class InvalidArgumentError(LitmusError, ValueError):
    """An argument has a value outside what the function accepts."""


class InvalidTypeError(LitmusError, TypeError):
    """An argument has a type the function does not accept."""


class InvalidModelError(LitmusError, TypeError):
    """An object passed as a model does not satisfy the :class:`ApproxModel` protocol."""


class DimensionMismatchError(LitmusError, ValueError):
    """Two objects disagree on a dimension (model versus env, state versus input, ...)."""


class UnsupportedActionSpaceError(DimensionMismatchError):
    """The env's action space is not a continuous ``Box`` (``Discrete``, ``MultiDiscrete``, ...).

    The MPC optimises over a continuous input ``u``, so gym_litmus drives Box actions
    only; the message says what to do instead. A :class:`DimensionMismatchError`, which
    gym_litmus raised for such a space before this type existed, so code catching that
    still catches it.
    """


class NonFiniteDataError(LitmusError, ValueError):
    """A NaN or infinity appeared in data (observations, actions, residuals)."""


class SolverError(LitmusError, RuntimeError):
    """The MPC found no plan and had none to fall back on (e.g. at the first solve of an episode)."""


class EnvStepError(LitmusError, RuntimeError):
    """The env raised inside ``reset`` or ``step`` while gym_litmus drove it; the cause is chained."""


class RecordingError(LitmusError, ValueError):
    """A saved recording or checkpoint does not fit: another model, env, format or settings."""


class CheckpointError(LitmusError, OSError):
    """A recording or checkpoint cannot be written or read (a read-only or full disk, ...)."""


class ReportFormatError(LitmusError, ValueError):
    """A serialised report is not valid: a missing field, a wrong type, a non-finite number."""


class MissingDependencyError(LitmusError, ImportError):
    """An optional package a feature needs is not installed; the message says how to install it."""


class NonFiniteModelError(NonFiniteDataError):
    """The model, its output or a cost evaluated to NaN or infinity, or so did a derivative the MPC needs."""


class NegativeCostError(LitmusError, ValueError):
    """A stage cost evaluated to a negative value; the knowledge advantage needs J >= 0."""


class NoDataError(LitmusError, ValueError):
    """There are no recorded transitions to identify a model or compute residuals from."""


class ConformanceError(LitmusError, ValueError):
    """The model cannot reproduce a measured transition with any disturbance value."""


class IdentificationError(LitmusError, RuntimeError):
    """The disturbance-set identification failed (its box does not contain every sample)."""


class CompilationError(LitmusError, RuntimeError):
    """Compiling generated C code failed (``jit=True`` without a working C compiler)."""


class LitmusWarning(UserWarning):
    """A doubt about a result that is not an error: data outside X0, an outlier-set W, ...

    Every such warning is also kept in the report (``report.warnings``), so a gate that
    runs unattended still records it.
    """


class TrainingAborted(LitmusError, RuntimeError):
    """Raised by :class:`gym_litmus.sb3.LitmusCallback` (``on_fail="raise"``) when RL is not worth it.

    Attributes:
        report: The :class:`~gym_litmus.report.litmus_report.LitmusReport` that failed.
    """

    def __init__(self, message: str, report: object) -> None:
        super().__init__(message)
        self.report = report


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived while :func:`gym_litmus.check` ran in the main thread.

    Raised like Ctrl-C's ``KeyboardInterrupt`` (and caught by the same handlers), so
    the same cleanup runs: pools stopped, checkpoint files whole. Not a
    :class:`LitmusError`: like ``KeyboardInterrupt``, it is not an ``Exception``.
    """
