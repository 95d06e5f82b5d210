"""An episode the env ends early (terminated) is costed for the task's whole episode.

Summed over the steps it ran, the episode of a controller that drops MuJoCo's pendulum at
once would be the cheapest; so the plant check and the rollouts cost the steps it did not
run at the state the env ended it in, with the last input held.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from _fakes import EndsEarly

import gym_litmus
from gym_litmus.control.lost import rest_cost
from gym_litmus.control.mpc import BatchSolve
from gym_litmus.data.reset import InitialStateSetter
from gym_litmus.measure.realisable import _episodes_lockstep
from gym_litmus.measure.rollout import rollouts

U = 0.5  # the constant input of the stub controllers
END = 7  # the env terminates after this many steps


class Constant:
    """A controller that always commands ``U``: an MPC for the plant check, a policy for the rollouts."""

    def reset(self, slot=None):
        pass

    def solve_batch(self, states, slots, threads=1, raise_errors=True):
        B = len(states)
        zeros = np.zeros(B, int)
        return BatchSolve(np.full((B, 1), U), zeros, zeros, zeros, np.zeros(B), [None] * B)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.array([U], np.float32), None


@pytest.fixture
def setting():
    env = EndsEarly(gym.make("gym_litmus/CartPole-v0", scenario="none"), after=END)
    model = env.unwrapped.approx_model
    task = model.task.replace(horizon=5, n_steps=30)
    return env, model, task


def _by_hand(env, task, x0, seed):
    """The episode's J, stepped here: its steps, then the rest at the terminal state."""
    cost = task.stage_cost_function(4, 1)
    obs, _ = env.reset(seed=seed, options={"initial_state": x0})
    J, u = 0.0, np.array([U])
    for _ in range(task.n_steps):
        J += float(cost(obs, u))
        obs, _, terminated, _, _ = env.step(u.astype(np.float32))
        if terminated:
            return J + (task.n_steps - END) * float(cost(obs, u)), obs
    raise AssertionError("the env did not terminate")


def test_the_plant_check_and_the_rollouts_cost_the_steps_a_terminated_episode_did_not_run(setting):
    env, model, task = setting
    x0s = np.array([[0.1, 0.0, 0.1, 0.0], [-0.2, 0.1, 0.05, -0.1]])
    seeds = [3, 4]
    wrapper = gym_litmus.LitmusWrapper(env, model)
    envs = [EndsEarly(gym.make("gym_litmus/CartPole-v0", scenario="none"), after=END) for _ in x0s]  # one per lane
    cost = task.stage_cost_function(model.nx, model.nu)
    out = _episodes_lockstep(envs, wrapper.initial_state_setter, Constant(), x0s, seeds, task, cost, 1, 1e9)
    rolled = rollouts(env, Constant(), task, wrapper.initial_state_setter, x0s, seeds)
    for j, (J, steps, terminated, _, lost, X, _) in enumerate(out):
        expected, x_end = _by_hand(env, task, x0s[j], seeds[j])
        ran = float(np.sum(np.asarray(cost.map(END)(X.T, np.full((1, END), U)))))
        assert terminated and not lost and len(X) == END and steps == task.n_steps
        assert J == pytest.approx(expected, rel=1e-12) and J > ran  # the pole's state at the end costs
        assert rolled.costs[j] == pytest.approx(expected, rel=1e-12) and rolled.steps[j] == END
    assert rolled.n_terminated == 2


def test_a_terminated_episode_costs_nothing_more_at_a_cost_free_state_and_inf_at_an_overflow(setting):
    _, model, task = setting
    cost = task.stage_cost_function(model.nx, model.nu)
    assert rest_cost(cost, np.zeros(4), np.zeros(1), 10) == 0.0
    x = np.array([0.1, 0.0, 0.2, 0.0])
    assert rest_cost(cost, x, np.array([U]), 10) == pytest.approx(10 * float(cost(x, np.array([U]))), rel=1e-15)
    assert rest_cost(cost, x, np.array([U]), 0) == 0.0
    assert rest_cost(cost, np.array([np.nan, 0, 0, 0]), np.zeros(1), 3) == float("inf")


@pytest.mark.parametrize("checking", [True, False], ids=["the wrapper's state map", "a state map that lets it through"])
def test_a_plant_episode_that_terminates_in_a_non_finite_state_is_lost(setting, checking):
    _, model, task = setting

    class Overflows(gym.Wrapper):
        def reset(self, **kwargs):
            return self.env.reset(**kwargs)

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            return np.full_like(obs, np.inf), reward, True, truncated, info

    cost = task.stage_cost_function(model.nx, model.nu)
    envs = [Overflows(gym.make("gym_litmus/CartPole-v0", scenario="none"))]
    # the wrapper's state map raises NonFiniteDataError on the overflow; the plant check must not
    wrapper = gym_litmus.LitmusWrapper(envs[0], model)
    setter = wrapper.initial_state_setter if checking else InitialStateSetter(np.asarray)
    ((J, _, terminated, _, lost, X, _),) = _episodes_lockstep(
        envs, setter, Constant(), np.zeros((1, 4)), [1], task, cost, 1, 1e9
    )
    assert terminated and lost and J == 1e9 and len(X) == 1


def test_rollouts_that_end_in_a_non_finite_state_say_so_in_a_typed_error(setting):
    _, model, task = setting

    class Overflows(gym.Wrapper):
        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            return np.full_like(obs, np.nan), reward, True, truncated, info

    env = Overflows(gym.make("gym_litmus/CartPole-v0", scenario="none"))
    setter = gym_litmus.LitmusWrapper(env, model).initial_state_setter
    with pytest.raises(gym_litmus.NonFiniteDataError, match="terminated in a non-finite state after 1 steps"):
        rollouts(env, Constant(), task, setter, np.zeros((1, 4)), [1])
