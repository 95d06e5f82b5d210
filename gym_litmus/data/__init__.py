"""What was measured on the env: the wrapper that records it, collection, resets, recordings, checkpoints.

:mod:`~gym_litmus.data.wrapper` is the :class:`LitmusWrapper`; :mod:`~gym_litmus.data.collect`
drives the env with a behaviour policy; :mod:`~gym_litmus.data.reset` puts an env into
a requested initial state; :mod:`~gym_litmus.data.trajectory` holds the recorded
episodes and their one-step residuals; :mod:`~gym_litmus.data.recording` and
:mod:`~gym_litmus.data.checkpoint` keep them on disk, verified before use. This wing
knows no statistics and no report.
"""

from gym_litmus.data.checkpoint import Checkpoint
from gym_litmus.data.collect import CollectionSummary, collect_trajectories
from gym_litmus.data.reset import RESET_METHODS, InitialStateSetter, ResetFn
from gym_litmus.data.trajectory import Trajectory, Transitions, output_residuals, state_residuals
from gym_litmus.data.wrapper import LitmusWrapper

__all__ = [
    "RESET_METHODS",
    "Checkpoint",
    "CollectionSummary",
    "InitialStateSetter",
    "LitmusWrapper",
    "ResetFn",
    "Trajectory",
    "Transitions",
    "collect_trajectories",
    "output_residuals",
    "state_residuals",
]
