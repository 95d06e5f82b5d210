"""Data collection: drive an env with a behaviour policy through a LitmusWrapper.

The default behaviour policy is the nominal MPC plus Gaussian exploration noise, so
the data cover the closed-loop region the test is about. Initial states are drawn
from X0 and passed as ``reset(options={"initial_state": x0})``; an env that ignores
the option is detected (its first state differs) and its own initial states are used,
which the report records.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from gym_litmus.data import Trajectory
from gym_litmus.errors import (
    DimensionMismatchError,
    EnvStepError,
    InvalidArgumentError,
    LitmusError,
    NonFiniteDataError,
)
from gym_litmus.knowledge import scenario_seed
from gym_litmus.model import ControlTask
from gym_litmus.mpc import MPC, SolverName, SolverStats
from gym_litmus.progress import progress_bar, progress_scope
from gym_litmus.type_aliases import Array
from gym_litmus.wrapper import LitmusWrapper

__all__ = ["Behaviour", "CollectionSummary", "collect_trajectories", "episode_seeds"]

#: ``"mpc"``, ``"random"``, or a callable ``policy(state, rng) -> action``.
Behaviour = Literal["mpc", "random"] | Callable[[Array, np.random.Generator], Array]


@dataclass(frozen=True)
class CollectionSummary:
    """What collection did, over the episodes it recorded.

    Attributes:
        n_collected: Episodes recorded by gym_litmus's collection.
        initial_states_from_x0: Whether every such episode started from its X0 draw.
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

    @classmethod
    def of(cls, trajectories: Sequence[Trajectory]) -> CollectionSummary:
        """The summary of the collected episodes among ``trajectories`` (their ``info``)."""
        infos = [t.info for t in trajectories if t.info is not None and "collection_index" in t.info]
        n_from_x0 = sum(bool(i["from_x0"]) for i in infos)
        return cls(
            len(infos),
            n_from_x0 == len(infos),
            SolverStats.merge([SolverStats(**i["solver"]) for i in infos]),
            reset_method=infos[-1]["reset_method"] if infos else None,
            n_from_x0=n_from_x0,
        )


def episode_seeds(seed: np.random.SeedSequence, index: int) -> tuple[int, np.random.Generator, np.random.Generator]:
    """Env reset seed, X0 generator and noise generator of collection episode ``index``.

    Each episode has its own child of the collection seed, so an episode is the same
    whether it is collected in one call, in two, or after a resume from a checkpoint.
    """
    env_seq, x0_seq, noise_seq = scenario_seed(seed, index).spawn(3)
    return int(env_seq.generate_state(1)[0]), np.random.default_rng(x0_seq), np.random.default_rng(noise_seq)


def _policy_action(behaviour: Callable[..., Any], state: Array, rng: np.random.Generator, nu: int, where: str) -> Array:
    try:
        u = np.asarray(behaviour(state, rng), dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"behaviour raised {exc!r} at {where}; it is called as policy(state, rng)") from exc
    if u.size != nu:
        raise DimensionMismatchError(f"behaviour returned shape {u.shape} at {where}, expected (model.nu,) = ({nu},)")
    if not np.isfinite(u).all():
        raise NonFiniteDataError(f"behaviour returned a non-finite action {u.ravel().tolist()} at {where}")
    return u.ravel()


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
    on_episode: Callable[[Trajectory], None] | None = None,
) -> CollectionSummary:
    """Record ``n_episodes`` more episodes in ``env``.

    Episode ``env.collection_index`` (then the next ones) draws its env reset seed, its
    X0 state and its exploration noise from that child of ``seed``
    (:func:`episode_seeds`); the index advances when an episode starts, so a second call
    or a retry after a failure never repeats an episode.

    Args:
        env: The wrapper to record into.
        task: Gives X0, the input bounds and the default episode length.
        n_episodes: Episodes to record.
        seed: The collection seed.
        behaviour: ``"mpc"`` (nominal MPC + noise), ``"random"`` (uniform inputs) or a
            callable ``policy(state, rng) -> action``.
        exploration_noise: Noise standard deviation as a fraction of the half input range
            (for ``"mpc"``).
        solver: MPC solver for the ``"mpc"`` behaviour.
        jit: Compile the MPC step to C (see :class:`~gym_litmus.mpc.MPC`).
        max_steps: Steps per episode if the env does not end it first (``task.n_steps``
            by default).
        progress: Progress bar; ``None`` shows it only on a terminal.
        on_episode: Called with each finished episode (a checkpoint writes it).

    Raises:
        EnvStepError: The env raised in ``reset`` or ``step``; the episodes finished
            before are kept, the one in progress is dropped.
    """
    if isinstance(n_episodes, bool) or not (isinstance(n_episodes, (int, np.integer)) and n_episodes >= 0):
        raise InvalidArgumentError(f"n_episodes must be an int >= 0, got {n_episodes!r}")
    if not (np.isfinite(exploration_noise) and exploration_noise >= 0):
        raise InvalidArgumentError(f"exploration_noise must be >= 0, got {exploration_noise!r}")
    if not (behaviour in ("mpc", "random") or callable(behaviour)):
        raise InvalidArgumentError(f"behaviour must be 'mpc', 'random' or a callable, got {behaviour!r}")
    max_steps = task.n_steps if max_steps is None else max_steps
    u_lb, u_ub = task.array("u_lb"), task.array("u_ub")
    half_range = (u_ub - u_lb) / 2
    nu = u_lb.shape[0]
    with progress_scope(progress):  # a one-time C compile is announced where the bar would be
        mpc = MPC(env.model, task, solver=solver, jit=jit) if behaviour == "mpc" else None
    kind = behaviour if isinstance(behaviour, str) else "policy"
    collected: list[Trajectory] = []
    bar = progress_bar(n_episodes, "collecting", progress)
    for _ in range(n_episodes):
        index = env.collection_index
        env.collection_index += 1  # before any work: a failed episode's seeds are not reused
        env_seed, x0_rng, noise_rng = episode_seeds(seed, index)
        mark = mpc.mark() if mpc is not None else None
        where = f"collection episode {index}"
        try:
            x0 = x0_rng.uniform(task.array("x0_lb"), task.array("x0_ub"))
            try:
                obs, _, ok = env.reset_to(x0, seed=env_seed)
            except LitmusError:
                raise
            except Exception as exc:
                raise EnvStepError(f"env.reset raised {exc!r} at the start of {where}") from exc
            info: dict[str, Any] = {"collection_index": index, "behaviour": kind, "from_x0": bool(ok)}
            env._episode_info = info  # the finished Trajectory keeps this dict
            state = env._to_state(obs)
            if mpc is not None:
                mpc.reset()
            for step in range(max_steps):
                if mpc is not None:
                    u = mpc.solve(state) + noise_rng.normal(0.0, 1.0, size=nu) * exploration_noise * half_range
                elif behaviour == "random":
                    u = noise_rng.uniform(u_lb, u_ub)
                else:
                    u = _policy_action(behaviour, state, noise_rng, nu, f"step {step} of {where}")  # type: ignore[arg-type]
                u = np.clip(u, u_lb, u_ub).astype(env.action_space.dtype)
                try:
                    obs, _, terminated, truncated, _ = env.step(u)
                except LitmusError:
                    raise
                except Exception as exc:
                    raise EnvStepError(
                        f"env.step raised {exc!r} at step {step} of {where}; the {len(collected)} "
                        "episodes finished before are kept, this one is dropped"
                    ) from exc
                state = env._to_state(obs)
                if terminated or truncated:
                    break
            else:
                env._finish_episode(terminated=False, truncated=True)
            info.update(
                reset_method=env.initial_state_setter.method,
                solver=asdict(mpc.stats(since=mark) if mpc is not None else SolverStats()),
            )
        except BaseException:
            env._discard_episode()  # a partial episode would break "episode k <-> seed k"
            raise
        episode = env.trajectories[-1]
        collected.append(episode)
        if on_episode is not None:
            on_episode(episode)
        bar.update(1)
    bar.close()
    return CollectionSummary.of(collected)
