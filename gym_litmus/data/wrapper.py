"""``LitmusWrapper``: records measured trajectories without changing the env."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, SupportsFloat

import gymnasium as gym
import numpy as np

from gym_litmus.data.recording import check_identity, read_episodes, write_episodes
from gym_litmus.data.reset import InitialStateSetter, ResetFn
from gym_litmus.data.spaces import require_box_actions
from gym_litmus.data.trajectory import Trajectory, Transitions, trajectories_to_frame
from gym_litmus.errors import (
    CheckpointError,
    DimensionMismatchError,
    InvalidArgumentError,
    InvalidTypeError,
    LitmusWarning,
    NonFiniteDataError,
    RecordingError,
)
from gym_litmus.model.approx import ApproxModel, validate_model
from gym_litmus.type_aliases import Array, StateFn

if TYPE_CHECKING:  # pandas only where a frame is made: a check needs none (0.4 s to import)
    import pandas as pd

__all__ = ["LitmusWrapper"]


def check_same_shape(name: str, new: Array, first: Array, where: str) -> None:
    """Refuse a transition whose ``name`` (observation, state, action) changed shape within an episode.

    Raises:
        DimensionMismatchError: Naming the step (``where``) and both sizes.
    """
    if new.shape != first.shape:
        raise DimensionMismatchError(
            f"the {name} at {where} has {new.size} values, the episode started with {first.size}; "
            "the transition is not recorded"
        )


class LitmusWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Record every transition of an env for the litmus test, changing nothing the agent sees.

    Each episode (from ``reset`` to ``terminated``/``truncated``, or to the next
    ``reset``) is kept as a :class:`~gym_litmus.data.trajectory.Trajectory` of observations,
    model states, actions and rewards. Observations, rewards and infos pass through
    untouched. Observations are stored flattened (``gymnasium.spaces.flatten``, so a
    Dict observation is one float64 vector); model states come from the raw
    observation through ``state_fn``.

    Example:
        >>> env = LitmusWrapper(gym.make("gym_litmus/CartPole-v0"), model)
        >>> ... drive env with any policy ...
        >>> report = gym_litmus.check(env)   # uses the recorded episodes
        >>> env.report is report
        True

    Args:
        env: The env to record.
        model: The approximate model of the env (its dimensions are checked against the
            spaces).
        state_fn: Maps an observation (as the env returns it, a dict for a Dict
            space) to the model state ``x``, for envs whose observation is not the
            state. Identity by default. Learnability is judged on these states.
        max_episodes: Keep at most this many finished episodes (oldest dropped);
            ``None`` keeps all.
        reset_fn: ``reset_fn(env, x0) -> observation`` puts the freshly reset env into
            the model state ``x0``, for envs that ignore
            ``reset(options={"initial_state": x0})``; used by :meth:`reset_to`. Without
            it gymnasium's classic-control and MuJoCo conventions are tried
            (:mod:`gym_litmus.data.reset`).
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        model: ApproxModel,
        state_fn: StateFn | None = None,
        max_episodes: int | None = None,
        reset_fn: ResetFn | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, model=model, state_fn=state_fn, max_episodes=max_episodes, reset_fn=reset_fn
        )
        gym.Wrapper.__init__(self, env)
        if not isinstance(env, gym.Env):
            raise InvalidTypeError(f"env must be a gymnasium.Env, got {type(env).__name__}")
        validate_model(model)
        if state_fn is not None and not callable(state_fn):
            raise InvalidTypeError(f"state_fn must be callable or None, got {type(state_fn).__name__}")
        if max_episodes is not None and (
            isinstance(max_episodes, bool) or not isinstance(max_episodes, int) or max_episodes < 1
        ):
            raise InvalidArgumentError(f"max_episodes must be a positive int or None, got {max_episodes!r}")
        self.model = model
        self.state_fn = state_fn
        self.max_episodes = max_episodes
        self.reset_fn = reset_fn
        self.initial_state_setter = InitialStateSetter(self._to_state, reset_fn)
        self._check_spaces()
        self.trajectories: list[Trajectory] = []
        #: The last report ``check()`` gave on this wrapper (a LitmusReport; data does not name the report).
        self.report: object | None = None
        #: Episodes dropped because of ``max_episodes`` (oldest first).
        self.n_dropped = 0
        #: Collection episodes started in this wrapper: the next one collected by
        #: gym_litmus draws child ``collection_index`` of the collection seed, so a
        #: second collection (or a retry) continues the sequence instead of repeating it.
        self.collection_index = 0
        self._episode_info: dict[str, Any] | None = None
        self._obs: list[np.ndarray] = []
        self._states: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self._rewards: list[float] = []

    def _check_spaces(self) -> None:
        require_box_actions(self.env)
        act = self.env.action_space
        if not isinstance(act, gym.spaces.Box) or act.shape != (self.model.nu,):
            raise DimensionMismatchError(
                f"env.action_space must be a Box of shape (model.nu,) = ({self.model.nu},), got {act}"
            )
        obs = self.env.observation_space
        if not isinstance(obs, gym.spaces.Box):
            if self.state_fn is None:
                raise DimensionMismatchError(f"env.observation_space {obs} is not a Box; pass state_fn to map it")
            return
        state = self._to_state(np.zeros(obs.shape, dtype=obs.dtype), check_finite=False)
        if state.shape != (self.model.nx,):
            raise DimensionMismatchError(
                f"the model state of an observation has shape {state.shape}, expected (model.nx,) = "
                f"({self.model.nx},); observation_space is {obs}" + ("" if self.state_fn else "; pass state_fn")
            )

    def _flat_obs(self, obs: Any) -> Array:
        if isinstance(self.env.observation_space, gym.spaces.Box):
            return np.array(obs, dtype=np.float64, copy=True).ravel()
        return np.asarray(gym.spaces.flatten(self.env.observation_space, obs), dtype=np.float64).ravel()

    def _to_state(self, obs: Any, check_finite: bool = True) -> np.ndarray:
        try:
            raw = self.state_fn(obs) if self.state_fn is not None else obs
            state = np.asarray(raw, dtype=np.float64).ravel()
        except (TypeError, ValueError, IndexError, KeyError, ArithmeticError, AttributeError) as exc:
            what = "state_fn raised" if self.state_fn is not None else "the observation is not numeric:"
            raise InvalidArgumentError(f"{what} {exc!r} on the observation {obs!r}") from exc
        if check_finite and not np.isfinite(state).all():
            raise NonFiniteDataError(
                f"observation has a non-finite value at step {len(self._actions)} of episode "
                f"{len(self.trajectories)}: {obs!r}"
            )
        return state

    # --- gymnasium API ------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._start_episode(obs)
        return obs, info

    def reset_to(self, x0: Array, *, seed: int | None = None) -> tuple[Any, dict[str, Any], bool]:
        """Reset and start the episode in model state ``x0``, where the env allows it.

        Tries ``reset(options={"initial_state": x0})``, then ``reset_fn`` or the known
        conventions (:class:`~gym_litmus.data.reset.InitialStateSetter`); the first way that
        works is kept for later calls. The episode is recorded from the observation the
        env is really in.

        Returns:
            ``(observation, info, started_from_x0)``.
        """
        x0 = np.asarray(x0, dtype=np.float64).ravel()
        if x0.shape != (int(self.model.nx),):
            raise DimensionMismatchError(f"x0 has {x0.size} values, expected model.nx = {self.model.nx}")
        self._finish_episode(terminated=False, truncated=False)
        obs, info, ok = self.initial_state_setter.reset(self.env, x0, seed=seed)
        self._start_episode(obs)
        return obs, info, ok

    def _start_episode(self, obs: Any, info: dict[str, Any] | None = None) -> None:
        self._finish_episode(terminated=False, truncated=False)
        flat, state = self._flat_obs(obs), self._to_state(obs)
        self._obs, self._states, self._episode_info = [flat], [state], info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self._states:  # stepping before reset is the env's business, not ours
            # Everything is checked before anything is appended, so a bad step leaves the
            # episode as it was (it still ends normally at the next reset).
            a = np.asarray(action, dtype=np.float64).ravel()
            if not np.isfinite(a).all():
                raise NonFiniteDataError(f"action has a non-finite value: {a.tolist()}")
            flat, state = self._flat_obs(obs), self._to_state(obs)
            where = f"step {len(self._actions)} of episode {len(self.trajectories)}"
            for name, new, first in (
                ("observation", flat, self._obs[0]),
                ("state", state, self._states[0]),
                ("action", a, self._actions[0] if self._actions else a),
            ):
                check_same_shape(name, new, first, where)
            self._actions.append(a)
            self._rewards.append(float(reward))
            self._obs.append(flat)
            self._states.append(state)
            if terminated or truncated:
                self._finish_episode(bool(terminated), bool(truncated))
        return obs, reward, terminated, truncated, info

    def _finish_episode(self, terminated: bool, truncated: bool) -> None:
        if self._actions:
            self._keep(
                Trajectory(
                    observations=np.stack(self._obs),
                    states=np.stack(self._states),
                    actions=np.stack(self._actions),
                    rewards=np.asarray(self._rewards, dtype=np.float64),
                    terminated=terminated,
                    truncated=truncated,
                    info=self._episode_info,
                )
            )
        self._discard_episode()

    def _discard_episode(self) -> None:
        """Forget the episode in progress (kept episodes are untouched)."""
        self._obs, self._states, self._actions, self._rewards = [], [], [], []
        self._episode_info = None

    def _keep(self, trajectory: Trajectory) -> None:
        self.trajectories.append(trajectory)
        if self.max_episodes is not None and len(self.trajectories) > self.max_episodes:
            del self.trajectories[0]
            self.n_dropped += 1

    # --- data access --------------------------------------------------------------
    @property
    def n_transitions(self) -> int:
        return sum(len(t) for t in self.trajectories)

    def transitions(self) -> Transitions:
        """All recorded transitions of finished episodes, stacked."""
        return Transitions.from_trajectories(self.trajectories)

    def to_frame(self) -> pd.DataFrame:
        """Recorded trajectories as a pandas DataFrame, one row per transition."""
        return trajectories_to_frame(self.trajectories)

    def clear(self) -> None:
        """Drop every recorded episode (the collection seed sequence goes on: no episode repeats)."""
        self.trajectories.clear()
        self._discard_episode()

    def add_episode(
        self,
        observations: Any,
        actions: Any,
        rewards: Any = None,
        *,
        terminated: bool = False,
        truncated: bool = False,
    ) -> Trajectory:
        """Add an episode recorded elsewhere (a Minari dataset's episode, a log file, ...).

        Example (a Minari dataset of the same env)::

            for ep in dataset.iterate_episodes():
                wrapper.add_episode(ep.observations, ep.actions, ep.rewards,
                                    terminated=bool(ep.terminations[-1]), truncated=bool(ep.truncations[-1]))

        Args:
            observations: ``T + 1`` observations as the env returns them, stacked: an
                array with a leading time axis, or for a Dict space a dict of such arrays.
            actions: ``T`` actions, shape ``(T, nu)``.
            rewards: ``T`` rewards (zeros if ``None``).
            terminated: Whether the episode ended with ``terminated=True``.
            truncated: Whether it ended with ``truncated=True``.

        Returns:
            The :class:`~gym_litmus.data.trajectory.Trajectory` added (its states come from ``state_fn``).

        Raises:
            DimensionMismatchError: The lengths or widths do not fit the model and the spaces.
            NonFiniteDataError: A value is NaN or infinite.
        """
        if isinstance(observations, dict):
            lengths = {len(v) for v in observations.values()}
            if len(lengths) != 1:
                raise DimensionMismatchError(f"the observation arrays have different lengths {sorted(lengths)}")
            rows = [{k: np.asarray(v[i]) for k, v in observations.items()} for i in range(lengths.pop())]
        else:
            rows = list(np.asarray(observations))
        a = np.asarray(actions, dtype=np.float64).reshape(len(actions), -1) if len(actions) else np.zeros((0, 1))
        if len(rows) != len(a) + 1 or len(a) == 0:
            raise DimensionMismatchError(
                f"an episode needs T >= 1 actions and T + 1 observations, got {len(a)} and {len(rows)}"
            )
        if a.shape[1] != int(self.model.nu):
            raise DimensionMismatchError(f"actions have width {a.shape[1]}, expected model.nu = {self.model.nu}")
        for name, flag in (("terminated", terminated), ("truncated", truncated)):
            if not isinstance(flag, (bool, np.bool_)):
                raise InvalidTypeError(f"{name} must be a bool, got {type(flag).__name__} {flag!r}")
        r = np.zeros(len(a)) if rewards is None else np.asarray(rewards, dtype=np.float64).ravel()
        if r.shape != (len(a),):
            raise DimensionMismatchError(f"rewards have shape {r.shape}, expected ({len(a)},)")
        if not (np.isfinite(a).all() and np.isfinite(r).all()):
            raise NonFiniteDataError("the episode's actions or rewards have a non-finite value")
        states = np.stack([self._to_state(o) for o in rows])
        if states.shape[1] != int(self.model.nx):
            raise DimensionMismatchError(f"states have width {states.shape[1]}, expected model.nx = {self.model.nx}")
        trajectory = Trajectory(
            observations=np.stack([self._flat_obs(o) for o in rows]),
            states=states,
            actions=a,
            rewards=r,
            terminated=bool(terminated),
            truncated=bool(truncated),
        )
        self._keep(trajectory)
        return trajectory

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the finished episodes to ``path`` (a Parquet file, :mod:`gym_litmus.data.recording`).

        An episode still in progress is not written (it ends at the next ``reset``, or when
        ``check()`` starts): a warning says so, since ``check()`` on this wrapper would use it.
        """
        if self._actions:
            warnings.warn(
                f"the episode in progress ({len(self._actions)} steps) is not saved: only finished episodes are; "
                "reset the env first to end it (check() ends it and uses it)",
                LitmusWarning,
                stacklevel=2,
            )
        target = Path(path)
        write_episodes(target, self.trajectories, self.model, self.env, collection_index=self.collection_index)
        return target

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        env: gym.Env[Any, Any],
        model: ApproxModel,
        *,
        state_fn: StateFn | None = None,
        max_episodes: int | None = None,
        reset_fn: ResetFn | None = None,
    ) -> LitmusWrapper:
        """A wrapper of ``env`` holding the episodes saved at ``path`` by :meth:`save`.

        Raises:
            RecordingError: The file was recorded with another model or env (dimensions,
                spaces, model fingerprint), or is not a gym_litmus recording.
            CheckpointError: The file cannot be read.
        """
        wrapper = cls(env, model, state_fn=state_fn, max_episodes=max_episodes, reset_fn=reset_fn)
        source = Path(path)
        if not source.is_file():
            raise CheckpointError(f"no recording at {str(source)!r}")
        trajectories, meta = read_episodes(source)
        check_identity(meta, wrapper.model, wrapper.env, f"the recording {str(source)!r}")
        for t in trajectories:
            if t.states.shape[1] != int(wrapper.model.nx) or t.actions.shape[1] != int(wrapper.model.nu):
                raise RecordingError(f"an episode of {str(source)!r} has states or actions of the wrong width")
            _check_recorded_states(wrapper, t, source)
        for t in trajectories:
            wrapper._keep(t)
        wrapper.collection_index = max(wrapper.collection_index, int(meta.get("collection_index", 0)))
        return wrapper


def _check_recorded_states(wrapper: LitmusWrapper, trajectory: Trajectory, source: Path) -> None:
    """Refuse a ``state_fn`` that maps the stored observations to other states than those stored.

    New episodes would get their states from this ``state_fn`` and the stored ones keep
    theirs: mixed, they would describe two different state vectors. A few rows per
    episode suffice to tell.
    """
    space = wrapper.env.observation_space
    rows = sorted({0, len(trajectory.observations) // 2, len(trajectory.observations) - 1})
    for i in rows:
        flat = trajectory.observations[i]
        if isinstance(space, gym.spaces.Box):  # as the env gave it: its shape and dtype
            obs = flat.reshape(space.shape).astype(space.dtype)
        else:
            obs = gym.spaces.unflatten(space, flat)
        state = wrapper._to_state(obs, check_finite=False)
        if state.shape != trajectory.states[i].shape or not np.allclose(
            state, trajectory.states[i], rtol=1e-6, atol=1e-9
        ):
            raise RecordingError(
                f"the state_fn of this wrapper maps the observations of {str(source)!r} to other states than the "
                f"recorded ones (e.g. {state.tolist()} for {trajectory.states[i].tolist()}); load it with the "
                "state_fn it was recorded with"
            )
