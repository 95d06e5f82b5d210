"""Model-predictive control and its closed loops, in CasADi, compiled to C where a compiler is.

:mod:`~gym_litmus.control.nlp` writes the MPC's NLP, :mod:`~gym_litmus.control.riccati`
its structured QP step, :mod:`~gym_litmus.control.compiled` the SQP as one CasADi
Function (and whole closed-loop episodes), :mod:`~gym_litmus.control.jit` the C
compile cache, :mod:`~gym_litmus.control.mpc` the :class:`MPC` a user calls, and
:mod:`~gym_litmus.control.closed_loop` the scenarios the kappa loops run. This wing
knows models, not envs.
"""

from gym_litmus.control.closed_loop import LOOPS, Loop, ScenarioResult, run_scenarios, sample_scenario
from gym_litmus.control.compiled import CompiledClosedLoop
from gym_litmus.control.mpc import MPC, BatchSolve, SolverStats

__all__ = [
    "LOOPS",
    "MPC",
    "BatchSolve",
    "CompiledClosedLoop",
    "Loop",
    "ScenarioResult",
    "SolverStats",
    "run_scenarios",
    "sample_scenario",
]
