"""Recorded trajectories and their stacked one-step transitions."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from gym_litmus.errors import DimensionMismatchError, NoDataError, NonFiniteDataError
from gym_litmus.model.approx import ModelFunctions
from gym_litmus.type_aliases import Array

if TYPE_CHECKING:  # pandas only where a frame is made: a check needs none (0.4 s to import)
    import pandas as pd

__all__ = ["Trajectory", "Transitions", "episode_folds", "output_residuals", "state_residuals", "trajectories_to_frame"]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One recorded episode.

    Attributes:
        observations: Shape ``(T + 1, obs_dim)``: the reset observation, then one per step.
        states: Model states of the observations, shape ``(T + 1, nx)``.
        actions: Shape ``(T, nu)``: the action passed to ``env.step``.
        rewards: Shape ``(T,)``.
        terminated: Whether the episode ended with ``terminated=True``.
        truncated: Whether the episode ended with ``truncated=True``.
        info: For an episode gym_litmus collected: its ``collection_index`` (which child
            of the collection seed drove it), ``behaviour``, ``from_x0`` (whether it
            started in its X0 draw), ``reset_method`` and the behaviour MPC's ``solver``
            counts; ``None`` for an episode the caller recorded. JSON-ready.
    """

    observations: Array
    states: Array
    actions: Array
    rewards: Array
    terminated: bool
    truncated: bool
    info: dict[str, Any] | None = None

    def __len__(self) -> int:
        return int(self.actions.shape[0])


@dataclass(frozen=True, eq=False)
class Transitions:
    """All one-step transitions of some trajectories, stacked.

    Attributes:
        x: States ``x_k``, shape ``(n, nx)``.
        u: Inputs ``u_k``, shape ``(n, nu)``.
        x_next: Next states ``x_{k+1}``, shape ``(n, nx)``.
        y_next: Next observations ``y_{k+1}``, shape ``(n, obs_dim)``.
        episode: Episode index of each row.
    """

    x: Array
    u: Array
    x_next: Array
    y_next: Array
    episode: np.ndarray

    @classmethod
    def from_trajectories(cls, trajectories: Sequence[Trajectory]) -> Transitions:
        """Stack the transitions; raise :class:`NoDataError` if there are none."""
        trajs = [t for t in trajectories if len(t) > 0]
        if not trajs:
            raise NoDataError(
                f"trajectories hold no transition ({len(trajectories)} trajectories given); "
                "record episodes with LitmusWrapper or let check() collect them (n_trajectories > 0)"
            )
        out = cls(
            x=np.concatenate([t.states[:-1] for t in trajs]),
            u=np.concatenate([t.actions for t in trajs]),
            x_next=np.concatenate([t.states[1:] for t in trajs]),
            y_next=np.concatenate([t.observations[1:] for t in trajs]),
            episode=np.concatenate([np.full(len(t), i) for i, t in enumerate(trajs)]),
        )
        for name in ("x", "u", "x_next", "y_next"):
            arr = getattr(out, name)
            bad = ~np.isfinite(arr).all(axis=1)
            if bad.any():
                row = int(np.argmax(bad))
                raise NonFiniteDataError(
                    f"{name} has a non-finite value in episode {int(out.episode[row])}: {arr[row].tolist()}"
                )
        return out

    def __len__(self) -> int:
        return int(self.x.shape[0])


def trajectories_to_frame(trajectories: Sequence[Trajectory]) -> pd.DataFrame:
    """One row per transition: episode, step, ``x_i``, ``u_j``, ``x_next_i``, reward, flags."""
    import pandas as pd

    frames = []
    for i, t in enumerate(trajectories):
        T = len(t)
        cols: dict[str, object] = {"episode": np.full(T, i), "step": np.arange(T)}
        cols.update({f"x_{j}": t.states[:-1, j] for j in range(t.states.shape[1])})
        cols.update({f"u_{j}": t.actions[:, j] for j in range(t.actions.shape[1])})
        cols.update({f"x_next_{j}": t.states[1:, j] for j in range(t.states.shape[1])})
        cols["reward"] = t.rewards
        cols["terminated"] = np.arange(T) == T - 1 if t.terminated else np.zeros(T, bool)
        cols["truncated"] = np.arange(T) == T - 1 if t.truncated else np.zeros(T, bool)
        frames.append(pd.DataFrame(cols))
    if not frames:
        return pd.DataFrame(columns=["episode", "step", "reward", "terminated", "truncated"])
    return pd.concat(frames, ignore_index=True)


def episode_folds(episode: np.ndarray, n_folds: int, rng: np.random.Generator | None = None) -> list[np.ndarray]:
    """Held-out masks of a cross-validation over whole episodes.

    ``min(n_folds, n_episodes)`` folds (leave-one-episode-out when there are fewer
    episodes than folds), the episodes dealt to them in their order, or in an order drawn
    from ``rng``. With a single episode, ``n_folds`` contiguous blocks of it.
    """
    episodes = np.unique(episode)
    if len(episodes) >= 2:
        k = min(n_folds, len(episodes))
        order = episodes if rng is None else rng.permutation(episodes)
        return [np.isin(episode, order[i::k]) for i in range(k)]
    n = len(episode)
    edges = np.linspace(0, n, n_folds + 1).astype(int)
    idx = np.arange(n)
    return [(idx >= a) & (idx < b) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def state_residuals(fns: ModelFunctions, data: Transitions) -> Array:
    """One-step state residuals ``x_{k+1} - f(x_k, u_k, 0)``, shape ``(n, nx)`` (angles modulo 2 pi)."""
    return fns.difference(data.x_next, fns.f_batch(data.x, data.u, np.zeros((len(data), fns.nw))))


def output_residuals(fns: ModelFunctions, data: Transitions) -> Array:
    """One-step output residuals ``y_{k+1} - g(f(x_k, u_k, 0), u_k, 0)``, shape ``(n, ny)``.

    Raises:
        DimensionMismatchError: ``g``'s output and the recorded observations differ in size.
    """
    if data.y_next.shape[1] != fns.ny:
        raise DimensionMismatchError(
            f"residuals='output' needs model.g to reproduce the observation: g returns {fns.ny} values, the "
            f"(flattened) observation has {data.y_next.shape[1]}; write g accordingly or use residuals='state'"
        )
    zeros = np.zeros((len(data), fns.nw))
    x_pred = fns.f_batch(data.x, data.u, zeros)
    return data.y_next - fns.g_batch(x_pred, data.u, zeros)
