"""Putting an env into a given initial state: ``reset`` options, known conventions, or a hook.

The litmus test draws its initial states from X0. gym_litmus's own envs accept them as
``reset(options={"initial_state": x0})``; most other envs ignore that option and start
wherever they like. After each reset the model state of the observation is compared
with ``x0`` at the env's own precision, and where the option was ignored these ways to
set the state are tried, in order:

- ``reset_fn(env, x0) -> observation``, a hook the user passes; the only one tried
  when given;
- ``"state-attribute"``: ``env.unwrapped.state = x0``, gymnasium's classic-control
  convention (CartPole, Pendulum, MountainCar, Acrobot), where the model state has
  the size of that attribute;
- ``"mujoco-set_state"``: ``env.unwrapped.set_state(qpos, qvel)`` with
  ``x0 = [qpos, qvel]``, gymnasium's MuJoCo convention, where ``nx = nq + nv``.

The observation after a convention is set is the env's own (``_get_obs``/``_get_ob``,
or the state itself where the env's observation is its state), passed through every
:class:`gymnasium.ObservationWrapper` around the env. A way counts only if the state
of the observation it gives equals ``x0``; otherwise the env is reset again and starts
where it likes, which the report records.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from gym_litmus.errors import InvalidArgumentError, InvalidTypeError
from gym_litmus.type_aliases import Array, StateFn

__all__ = ["ResetFn", "RESET_METHODS", "InitialStateSetter", "state_tolerance"]

#: ``reset_fn(env, x0) -> observation``: put the (already reset) env into state ``x0``.
ResetFn = Callable[[gym.Env[Any, Any], Array], Any]

#: How an episode's initial state was set, as the report names it.
RESET_METHODS = ("options", "reset_fn", "state-attribute", "mujoco-set_state", "none")


def _space_dtype(space: gym.Space[Any]) -> np.dtype[Any]:
    try:
        dtype = gym.spaces.flatten_space(space).dtype
    except (NotImplementedError, TypeError, ValueError):
        return np.dtype(np.float64)
    return np.dtype(dtype) if dtype is not None and np.issubdtype(dtype, np.floating) else np.dtype(np.float64)


def observation_dtype(env_or_space: gym.Env[Any, Any] | gym.Space[Any]) -> np.dtype[Any]:
    """The least precise floating dtype of an env's observations, down its wrapper chain.

    A wrapper that presents float64 observations computed from a float32 env carries
    the float32 env's round-off, so the innermost precision counts.
    """
    if isinstance(env_or_space, gym.Space):
        return _space_dtype(env_or_space)
    dtypes = [_space_dtype(env_or_space.observation_space)]
    env = env_or_space
    while isinstance(env, gym.Wrapper):
        env = env.env
        dtypes.append(_space_dtype(env.observation_space))
    return max(dtypes, key=lambda d: float(np.finfo(d).eps))


def state_tolerance(x0: Array, dtype: np.dtype[Any]) -> float:
    """How far an observed state may differ from ``x0`` and still count as ``x0``.

    64 units of round-off of the observation's dtype, relative to ``max(1, |x0|)``:
    a float32 env that honoured ``x0`` is off by ~1e-7, not 1e-12.
    """
    return 64.0 * float(np.finfo(dtype).eps) * max(1.0, float(np.max(np.abs(x0), initial=0.0)))


def _observation_wrappers(env: gym.Env[Any, Any]) -> list[gym.ObservationWrapper[Any, Any, Any]]:
    """The observation wrappers around ``env.unwrapped``, innermost first."""
    chain = []
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.ObservationWrapper):
            chain.append(env)
        env = env.env
    return chain[::-1]


def _own_observation(env: gym.Env[Any, Any], previous_obs: Any, previous_state: Any) -> Any:
    """The observation the unwrapped env would return now, through the observation wrappers."""
    base = env.unwrapped
    for getter in ("_get_obs", "_get_ob"):
        fn = getattr(base, getter, None)
        if callable(fn):
            try:
                obs = fn()
                break
            except TypeError:  # a getter that needs arguments is not the convention
                continue
    else:
        # CartPole, MountainCar: the observation is the state itself, in the space's dtype.
        prev = np.asarray(previous_obs, dtype=np.float64).ravel()
        if previous_state is None or prev.shape != np.shape(np.ravel(previous_state)):
            return None
        if not np.allclose(prev, np.ravel(previous_state), rtol=1e-6, atol=1e-6):
            return None
        obs = np.asarray(base.state, dtype=base.observation_space.dtype).reshape(base.observation_space.shape)
    for wrapper in _observation_wrappers(env):
        obs = wrapper.observation(obs)
    return obs


def _set_state_attribute(env: gym.Env[Any, Any], x0: Array, obs: Any) -> Any:
    base = env.unwrapped
    old = getattr(base, "state", None)
    if old is None or np.size(old) != x0.size or isinstance(old, dict):
        return None
    try:
        base.state = np.array(x0, dtype=np.float64).reshape(np.shape(old))
    except (AttributeError, TypeError, ValueError):
        return None
    return _own_observation(env, obs, old)


def _mujoco_set_state(env: gym.Env[Any, Any], x0: Array, obs: Any) -> Any:
    base = env.unwrapped
    mj = getattr(base, "model", None)
    nq, nv = getattr(mj, "nq", None), getattr(mj, "nv", None)
    if not callable(getattr(base, "set_state", None)) or nq is None or nq + nv != x0.size:
        return None
    base.set_state(np.asarray(x0[:nq], float), np.asarray(x0[nq:], float))
    return _own_observation(env, obs, None)


_CONVENTIONS: dict[str, Callable[[gym.Env[Any, Any], Array, Any], Any]] = {
    "state-attribute": _set_state_attribute,
    "mujoco-set_state": _mujoco_set_state,
}


class InitialStateSetter:
    """Resets an env into given initial states, learning once which way works.

    Args:
        to_state: Observation -> model state (the wrapper's ``state_fn`` or identity).
        reset_fn: Optional hook ``reset_fn(env, x0) -> observation``; when given it is
            the only way tried after the ``reset`` option.

    Attributes:
        method: The way found by the first reset (one of :data:`RESET_METHODS`), or
            ``None`` before it.
        n_from_x0: Resets that started from the requested state.
        n_resets: Resets done.
    """

    def __init__(self, to_state: Callable[[Any], Array], reset_fn: ResetFn | None = None) -> None:
        if reset_fn is not None and not callable(reset_fn):
            raise InvalidTypeError(f"reset_fn must be callable or None, got {type(reset_fn).__name__}")
        self.to_state = to_state
        self.reset_fn = reset_fn
        self.method: str | None = None
        self.n_from_x0 = 0
        self.n_resets = 0

    def _matches(self, obs: Any, x0: Array, dtype: np.dtype[Any]) -> bool:
        try:
            state = np.asarray(self.to_state(obs), dtype=np.float64).ravel()
        except Exception:  # a hook's odd observation is "not x0", not a crash here
            return False
        return state.shape == x0.shape and bool(np.all(np.abs(state - x0) <= state_tolerance(x0, dtype)))

    def _candidates(self) -> list[str]:
        if self.method is not None:
            return [self.method]
        return ["options", "reset_fn"] if self.reset_fn is not None else ["options", *_CONVENTIONS]

    def reset(self, env: gym.Env[Any, Any], x0: Array, seed: int | None = None) -> tuple[Any, dict[str, Any], bool]:
        """Reset ``env`` and try to start it in ``x0``.

        Returns:
            ``(observation, info, started_from_x0)``.
        """
        x0 = np.asarray(x0, dtype=np.float64).ravel()
        dtype = observation_dtype(env)
        obs, info = env.reset(seed=seed, options={"initial_state": x0.copy()})
        self.n_resets += 1
        for method in self._candidates():
            if method == "none":
                break
            if method == "options":
                new_obs = obs
            elif method == "reset_fn":
                try:
                    new_obs = self.reset_fn(env, x0.copy())  # type: ignore[misc]
                except Exception as exc:  # the user's hook: say whose it is
                    raise InvalidArgumentError(f"reset_fn raised {exc!r} for x0 = {x0.tolist()}") from exc
            else:
                new_obs = _CONVENTIONS[method](env, x0, obs)
            if new_obs is not None and self._matches(new_obs, x0, dtype):
                self.method = method
                self.n_from_x0 += 1
                return new_obs, info, True
            if method != "options":  # a half-applied way leaves the env in an unknown state
                obs, info = env.reset()
        if self.method is None:
            self.method = "none"
        return obs, info, False


def make_to_state(state_fn: StateFn | None) -> Callable[[Any], Array]:
    """Observation -> float64 model state, through ``state_fn`` or as the observation itself."""

    def to_state(obs: Any) -> Array:
        return np.asarray(state_fn(obs) if state_fn is not None else obs, dtype=np.float64).ravel()

    return to_state
