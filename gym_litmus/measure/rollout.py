"""Any policy on the real env from given initial states, scored by the task's J.

The plant check (:func:`~gym_litmus.measure.realisable.plant_gain`) scores the nominal
and the corrected MPC this way; these functions score any policy with SB3's
``predict`` (an RL agent, :class:`~gym_litmus.control.policy.MPCPolicy`) the same way,
so that an agent and the MPCs are compared on the same initial states and env seeds:
the SB3 gate's end-of-training comparison and ``benchmarks/rl_confirmation.py``.

An episode starts in its initial state through the
:class:`~gym_litmus.data.reset.InitialStateSetter` (the check's way), runs for
``task.n_steps`` steps or until the env ends it, and costs ``J = sum_k l(x_k, u_k)``
with ``x_k`` the model state of the observation (the check's ``state_fn``) and ``u_k``
the action clipped to the task's input bounds (what the env is given, in its action
dtype), as the plant check counts it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from gym_litmus.control.lost import rest_cost
from gym_litmus.data.reset import InitialStateSetter
from gym_litmus.errors import DimensionMismatchError, InvalidArgumentError, NonFiniteDataError
from gym_litmus.measure.realisable import N_BOOTSTRAP, _paired_gain
from gym_litmus.model.approx import ControlTask
from gym_litmus.type_aliases import Array

__all__ = ["Predictor", "Rollouts", "initial_states", "paired_gain", "rollouts"]


class Predictor(Protocol):
    """What SB3's ``evaluate_policy`` calls a model: anything with its ``predict``."""

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[Any, Any]: ...


@dataclass(frozen=True)
class Rollouts:
    """A policy's episodes from given initial states.

    Attributes:
        costs: ``J`` per episode, in the order of the initial states; an episode the env
            terminated is costed for all ``task.n_steps``, the rest at its terminal state
            (:func:`~gym_litmus.control.lost.rest_cost`), so that failing early is not cheap.
        steps: Steps per episode the env ran.
        n_terminated: Episodes the env ended early.
        from_x0: Episodes that started in their initial state.
    """

    costs: tuple[float, ...]
    steps: tuple[int, ...]
    n_terminated: int
    from_x0: int

    @property
    def mean_cost(self) -> float:
        """Mean ``J`` over the episodes."""
        return float(np.mean(self.costs))


def initial_states(task: ControlTask, n: int, seed: np.random.SeedSequence) -> tuple[Array, list[int]]:
    """``n`` initial states drawn uniformly from the task's X0, and an env seed for each.

    Drawn as the plant check draws its own (the first two children of ``seed``), so the
    same seed gives the same states and env seeds.

    Raises:
        InvalidArgumentError: ``n`` is not an int >= 1, or ``seed`` is no SeedSequence.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InvalidArgumentError(f"n must be an int >= 1, got {n!r}")
    if not isinstance(seed, np.random.SeedSequence):
        raise InvalidArgumentError(f"seed must be a numpy SeedSequence, got {type(seed).__name__}")
    ss_x0, ss_env, _ = seed.spawn(3)
    x0s = np.random.default_rng(ss_x0).uniform(task.array("x0_lb"), task.array("x0_ub"), size=(int(n), len(task.x0_lb)))
    return x0s, [int(s) for s in ss_env.generate_state(int(n))]


def rollouts(
    env: gym.Env[Any, Any],
    policy: Predictor,
    task: ControlTask,
    setter: InitialStateSetter,
    x0s: Array,
    env_seeds: list[int],
) -> Rollouts:
    """Run ``policy`` on ``env`` from each initial state, and score each episode by the task's J.

    Args:
        env: The real env (not a recording wrapper: these episodes are not data).
        policy: Anything with SB3's ``predict`` (called on one observation, deterministic).
        task: The control task: its stage cost, input bounds and episode length.
        setter: Puts the env into the initial states and maps observations to model states.
        x0s: Initial states, ``(n, nx)``.
        env_seeds: The env's reset seed per episode.

    Raises:
        InvalidArgumentError: Not one env seed per initial state.
        DimensionMismatchError: An action of the wrong size.
        NonFiniteDataError: The policy returned a non-finite action, or the env
            terminated an episode in a non-finite state.
    """
    x0s = np.atleast_2d(np.asarray(x0s, dtype=float))
    if len(env_seeds) != len(x0s):
        raise InvalidArgumentError(f"env_seeds must hold one seed per initial state ({len(x0s)}), got {len(env_seeds)}")
    lb, ub = task.array("u_lb"), task.array("u_ub")
    cost = task.stage_cost_function(len(task.x0_lb), len(lb))
    dtype = getattr(env.action_space, "dtype", None)
    dtype = np.float32 if dtype is None else dtype
    costs, steps, n_term, from_x0 = [], [], 0, 0
    for x0, s in zip(x0s, env_seeds, strict=True):
        obs, _, ok = setter.reset(env, x0, seed=int(s))
        from_x0 += int(ok)
        X, U = [], []
        for k in range(task.n_steps):
            action, _ = policy.predict(obs, episode_start=np.array([k == 0]), deterministic=True)
            u = np.asarray(action, dtype=float).reshape(-1)
            if u.shape != lb.shape:
                raise DimensionMismatchError(f"the policy returned {u.size} action values, the task has nu = {lb.size}")
            if not np.isfinite(u).all():
                raise NonFiniteDataError(f"the policy returned a non-finite action {u.tolist()} at step {k}")
            u = np.clip(u, lb, ub)
            X.append(setter.to_state(obs)), U.append(u)
            obs, _, terminated, truncated, _ = env.step(u.astype(dtype).reshape(env.action_space.shape))
            if terminated or truncated:
                break
        J = float(np.sum(np.asarray(cost.map(len(X))(np.array(X).T, np.array(U).T))))
        if terminated:
            n_term += 1
            J += rest_cost(cost, obs, U[-1], task.n_steps - len(X), setter.to_state)
            if not np.isfinite(J):
                raise NonFiniteDataError(
                    f"the env terminated in a non-finite state after {len(X)} steps of the episode from "
                    f"x0 = {x0.tolist()}: the policy drove it to overflow, so its J is unbounded"
                )
        costs.append(J)
        steps.append(len(X))
    return Rollouts(tuple(costs), tuple(steps), n_term, from_x0)


def paired_gain(j_ref: Array, j_new: Array, seed: np.random.SeedSequence) -> tuple[float, float, float]:
    """``1 - mean j_new / mean j_ref`` over paired episodes, and its 95 % paired bootstrap interval.

    The plant check's statistic (:data:`~gym_litmus.measure.realisable.N_BOOTSTRAP` resamples
    of the episodes, drawn from ``seed``).

    Raises:
        DimensionMismatchError: ``j_ref`` and ``j_new`` differ in length, or are empty.
    """
    j_ref, j_new = np.asarray(j_ref, dtype=float).ravel(), np.asarray(j_new, dtype=float).ravel()
    if len(j_ref) != len(j_new) or len(j_ref) == 0:
        raise DimensionMismatchError(f"j_ref and j_new must pair episodes, got {len(j_ref)} and {len(j_new)} costs")
    idx = np.random.default_rng(seed).integers(len(j_ref), size=(N_BOOTSTRAP, len(j_ref)))
    return _paired_gain(j_ref, j_new, idx)
