"""Data collection: drive an env with a behaviour policy through a LitmusWrapper.

The default behaviour policy is the nominal MPC plus Gaussian exploration noise, so
the data cover the closed-loop region the test is about. Initial states are drawn
from X0 and passed as ``reset(options={"initial_state": x0})``; an env that ignores
the option is detected (its first state differs) and its own initial states are used,
which the report records.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from gym_litmus.errors import InvalidArgumentError
from gym_litmus.model import ControlTask
from gym_litmus.mpc import MPC, SolverName, SolverStats
from gym_litmus.progress import progress_bar
from gym_litmus.type_aliases import Array
from gym_litmus.wrapper import LitmusWrapper

__all__ = ["Behaviour", "CollectionSummary", "collect_trajectories"]

#: ``"mpc"``, ``"random"``, or a callable ``policy(state, rng) -> action``.
Behaviour = Literal["mpc", "random"] | Callable[[Array, np.random.Generator], Array]


@dataclass(frozen=True)
class CollectionSummary:
    """What :func:`collect_trajectories` did.

    Attributes:
        n_collected: Episodes recorded by this call.
        initial_states_from_x0: Whether every episode started from its X0 draw.
        solver: MPC solver stats of the behaviour policy (zeros for other policies).
        reset_method: How the initial states were set (:data:`~gym_litmus.reset.RESET_METHODS`;
            ``None`` when nothing was collected).
        n_from_x0: Episodes that started from their X0 draw.
    """

    n_collected: int
    initial_states_from_x0: bool
    solver: SolverStats
    reset_method: str | None = None
    n_from_x0: int = 0


def collect_trajectories(
    env: LitmusWrapper,
    task: ControlTask,
    n_episodes: int,
    *,
    seed: np.random.SeedSequence,
    behaviour: Behaviour = "mpc",
    exploration_noise: float = 0.1,
    solver: SolverName = "compiled",
    jit: bool | None = None,
    max_steps: int | None = None,
    progress: bool | None = None,
) -> CollectionSummary:
    """Record ``n_episodes`` more episodes in ``env``.

    Args:
        env: The wrapper to record into.
        task: Gives X0, the input bounds and the default episode length.
        n_episodes: Episodes to record.
        seed: Seeds the env's first reset, the initial states and the exploration noise.
        behaviour: ``"mpc"`` (nominal MPC + noise), ``"random"`` (uniform inputs) or a
            callable ``policy(state, rng) -> action``.
        exploration_noise: Noise standard deviation as a fraction of the half input range
            (for ``"mpc"``).
        solver: MPC solver for the ``"mpc"`` behaviour.
        jit: Compile the MPC step to C (see :class:`~gym_litmus.mpc.MPC`).
        max_steps: Steps per episode if the env does not end it first (``task.n_steps``
            by default).
        progress: Progress bar; ``None`` shows it only on a terminal.
    """
    if not (isinstance(n_episodes, int) and n_episodes >= 0):
        raise InvalidArgumentError(f"n_episodes must be an int >= 0, got {n_episodes!r}")
    if not (np.isfinite(exploration_noise) and exploration_noise >= 0):
        raise InvalidArgumentError(f"exploration_noise must be >= 0, got {exploration_noise!r}")
    if not (behaviour in ("mpc", "random") or callable(behaviour)):
        raise InvalidArgumentError(f"behaviour must be 'mpc', 'random' or a callable, got {behaviour!r}")
    max_steps = task.n_steps if max_steps is None else max_steps
    u_lb, u_ub = task.array("u_lb"), task.array("u_ub")
    half_range = (u_ub - u_lb) / 2
    env_seed_seq, x0_seq, noise_seq = seed.spawn(3)
    env_seed = int(env_seed_seq.generate_state(1)[0])
    x0_rng, noise_rng = np.random.default_rng(x0_seq), np.random.default_rng(noise_seq)
    mpc = MPC(env.model, task, solver=solver, jit=jit) if behaviour == "mpc" else None
    n_from_x0 = 0
    bar = progress_bar(n_episodes, "collecting", progress)
    for episode in range(n_episodes):
        x0 = x0_rng.uniform(task.array("x0_lb"), task.array("x0_ub"))
        obs, _, ok = env.reset_to(x0, seed=env_seed if episode == 0 else None)
        n_from_x0 += int(ok)
        state = env._to_state(obs)
        if mpc is not None:
            mpc.reset()
        for _ in range(max_steps):
            if mpc is not None:
                u = mpc.solve(state) + noise_rng.normal(0.0, 1.0, size=u_lb.shape) * exploration_noise * half_range
            elif behaviour == "random":
                u = noise_rng.uniform(u_lb, u_ub)
            else:
                u = np.asarray(behaviour(state, noise_rng), dtype=float)  # type: ignore[operator]
            u = np.clip(u, u_lb, u_ub).astype(env.action_space.dtype)
            obs, _, terminated, truncated, _ = env.step(u)
            state = env._to_state(obs)
            if terminated or truncated:
                break
        else:
            env._finish_episode(terminated=False, truncated=True)
        bar.update(1)
    bar.close()
    return CollectionSummary(
        n_episodes,
        n_from_x0 == n_episodes,
        mpc.stats() if mpc is not None else SolverStats(),
        reset_method=env.initial_state_setter.method if n_episodes else None,
        n_from_x0=n_from_x0,
    )
