"""Type aliases shared across gym_litmus."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, get_args

import numpy as np
import numpy.typing as npt

__all__ = [
    "Array",
    "Symbolic",
    "StageCost",
    "TerminalCost",
    "StateFn",
    "Verdict",
    "WCenter",
    "SolverName",
    "SOLVERS",
    "Loop",
    "LOOPS",
    "WSampling",
    "W_SAMPLINGS",
    "Residuals",
    "RESIDUALS",
    "Behaviour",
]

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

# The choices of the options (here, so that the options and the CLI's --help need no solver).

#: The MPC's solvers: the compiled SQP step, CasADi's sqpmethod, or IPOPT.
SolverName = Literal["compiled", "sqp", "ipopt"]
SOLVERS: tuple[str, ...] = ("compiled", "sqp", "ipopt")
#: How the closed loops run: ``"compiled"`` (converged SQP in one CasADi call per batch),
#: ``"rti"`` (one SQP iteration per step: fastest, may bias J slightly) or
#: ``"stepwise"`` (the MPC from Python, sqpmethod with an IPOPT retry).
Loop = Literal["compiled", "rti", "stepwise"]
#: The ways the kappa closed loops may run (:data:`Loop`).
LOOPS: tuple[str, ...] = ("compiled", "rti", "stepwise")
#: How the kappa loops draw w.
WSampling = Literal["uniform", "empirical", "block"]
#: The ways the closed loops may draw w (:data:`WSampling`).
W_SAMPLINGS: tuple[str, ...] = get_args(WSampling)
#: Which one-step residuals the learnability test looks at.
Residuals = Literal["state", "output"]
#: The residuals the learnability test may look at (:data:`Residuals`).
RESIDUALS: tuple[str, ...] = get_args(Residuals)
#: ``"mpc"``, ``"random"``, or a callable ``policy(state, rng) -> action``.
Behaviour = Literal["mpc", "random"] | Callable[[Array, np.random.Generator], Array]
