"""How a check runs, whatever it computes: seeds, worker processes and signals, progress, BLAS threads.

And how it counts in words (:func:`~gym_litmus.runtime.wording.counted`).

The lowest wing: it imports nothing else of gym_litmus but :mod:`gym_litmus.errors`.
"""

from gym_litmus.runtime.blas import blas_threads
from gym_litmus.runtime.progress import announce, progress_bar, progress_scope
from gym_litmus.runtime.seeding import SEED_PHASES, phase_seed, scenario_seed
from gym_litmus.runtime.wording import counted
from gym_litmus.runtime.workers import executor_workers, own_pool, sigterm_as_interrupt

__all__ = [
    "SEED_PHASES",
    "announce",
    "blas_threads",
    "counted",
    "executor_workers",
    "own_pool",
    "phase_seed",
    "progress_bar",
    "progress_scope",
    "scenario_seed",
    "sigterm_as_interrupt",
]
