"""The exception hierarchy of gym_litmus.

Every error the package raises on bad input derives from :class:`LitmusError`, and
also from the built-in type a caller would expect (``ValueError`` or ``TypeError``),
so ``except ValueError`` keeps working.
"""

from __future__ import annotations

__all__ = [
    "LitmusError",
    "DimensionMismatchError",
    "NonFiniteDataError",
    "NegativeCostError",
    "NoDataError",
    "ConformanceError",
    "IdentificationError",
    "CompilationError",
    "InvalidArgumentError",
    "InvalidModelError",
    "TrainingAborted",
    "LitmusWarning",
]


class LitmusError(Exception):
    """Base class of every error raised by gym_litmus."""


class InvalidArgumentError(LitmusError, ValueError):
    """An argument has a value outside what the function accepts."""


class InvalidModelError(LitmusError, TypeError):
    """An object passed as a model does not satisfy the :class:`ApproxModel` protocol."""


class DimensionMismatchError(LitmusError, ValueError):
    """Two objects disagree on a dimension (model versus env, state versus input, ...)."""


class NonFiniteDataError(LitmusError, ValueError):
    """A NaN or infinity appeared in data (observations, actions, residuals)."""


class NegativeCostError(LitmusError, ValueError):
    """A stage cost evaluated to a negative value; the knowledge advantage needs J >= 0."""


class NoDataError(LitmusError, ValueError):
    """There are no recorded transitions to identify a model or compute residuals from."""


class ConformanceError(LitmusError, ValueError):
    """The model cannot reproduce a measured transition with any disturbance value."""


class IdentificationError(LitmusError, RuntimeError):
    """The disturbance-set identification failed (LP failure or containment violated)."""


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
        report: The :class:`~gym_litmus.report.LitmusReport` that failed.
    """

    def __init__(self, message: str, report: object) -> None:
        super().__init__(message)
        self.report = report
