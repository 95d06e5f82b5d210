"""Type aliases shared across gym_litmus."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

__all__ = ["Array", "Symbolic", "StageCost", "TerminalCost", "StateFn", "Verdict", "WCenter"]

#: A float64 numpy array.
Array = npt.NDArray[np.float64]
#: Anything CasADi or numpy can compute with: ``np.ndarray``, ``casadi.SX``/``MX``/``DM``.
Symbolic = Any
#: Stage cost ``l(x, u) -> scalar``, written with CasADi operations.
StageCost = Callable[[Symbolic, Symbolic], Symbolic]
#: Terminal cost ``V(x) -> scalar``.
TerminalCost = Callable[[Symbolic], Symbolic]
#: Map from an env observation to the model state.
StateFn = Callable[[np.ndarray], np.ndarray]
#: The verdicts of the litmus test; the fourth only with ``check(..., calibrate=True)``.
Verdict = Literal[
    "model-based-sufficient", "rl-unlikely-to-help", "rl-recommended", "model-based-sufficient-after-calibration"
]
#: How the centre of the identified disturbance box is chosen.
WCenter = Literal["identified", "zero"]
