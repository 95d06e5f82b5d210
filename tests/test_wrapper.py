import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_match import check_environments_match

import gym_litmus
from gym_litmus import DimensionMismatchError, LitmusWrapper, NonFiniteDataError
from gym_litmus_envs.cartpole import CartPoleModel


@pytest.mark.parametrize("scenario", ["velocity-noise", "state-noise", "constant-bias"])
def test_wrapper_is_transparent(scenario):
    plain = gym.make("gym_litmus/CartPole-v0", scenario=scenario)
    wrapped = LitmusWrapper(gym.make("gym_litmus/CartPole-v0", scenario=scenario), CartPoleModel())
    check_environments_match(plain, wrapped, num_steps=300, seed=3, skip_render=True)
    assert len(wrapped.trajectories) >= 1  # it did record while staying invisible


def test_wrapper_records_every_transition():
    env = LitmusWrapper(gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise"), CartPoleModel())
    obs, _ = env.reset(seed=0)
    first = obs.copy()
    for _ in range(200):
        obs, *_ = env.step(np.array([0.5], dtype=np.float32))
    env.reset()
    for _ in range(7):
        env.step(np.array([-0.5], dtype=np.float32))
    env.reset()  # a reset mid-episode keeps the partial episode
    assert [len(t) for t in env.trajectories] == [200, 7]
    t = env.trajectories[0]
    assert t.truncated and not t.terminated
    np.testing.assert_array_equal(t.states[0], first)
    np.testing.assert_array_equal(t.states[-1], obs)
    assert t.actions.shape == (200, 1) and np.all(t.actions == 0.5)
    frame = env.to_frame()
    assert len(frame) == 207
    assert {"episode", "step", "x_0", "u_0", "x_next_3", "reward", "terminated", "truncated"} <= set(frame.columns)
    assert frame["truncated"].sum() == 1
    assert len(env.transitions()) == 207


def test_state_fn_maps_observations_to_states():
    class Scaled(gym.ObservationWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)

        def observation(self, obs):
            return 2.0 * obs

    env = LitmusWrapper(Scaled(gym.make("gym_litmus/CartPole-v0")), CartPoleModel(), state_fn=lambda o: o / 2.0)
    obs, _ = env.reset(seed=1)
    env.step(np.zeros(1, np.float32))
    np.testing.assert_allclose(env.trajectories[0].states[0] if env.trajectories else env._states[0], obs / 2)


def test_model_env_dimension_mismatch_is_a_typed_error():
    class ThreeStates(gym_litmus.Model):
        nx, nu, nw, dt = 3, 1, 3, 0.02

        def f(self, x, u, w):
            return x + w

    with pytest.raises(DimensionMismatchError, match=r"model.nx"):
        LitmusWrapper(gym.make("gym_litmus/CartPole-v0"), ThreeStates())

    class TwoInputs(gym_litmus.Model):
        nx, nu, nw, dt = 4, 2, 4, 0.02

        def f(self, x, u, w):
            return x + w

    with pytest.raises(DimensionMismatchError, match=r"action_space.*model.nu"):
        LitmusWrapper(gym.make("gym_litmus/CartPole-v0"), TwoInputs())


class NaNEnv(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(4), {}

    def step(self, action):
        return np.array([0.0, np.nan, 0.0, 0.0]), 0.0, False, False, {}


def test_nan_in_observations_is_a_typed_error_naming_the_observation():
    env = LitmusWrapper(NaNEnv(), CartPoleModel())
    env.reset(seed=0)
    with pytest.raises(NonFiniteDataError, match="observation"):
        env.step(np.zeros(1, np.float32))


def test_wrapper_validates_its_arguments():
    with pytest.raises(TypeError, match="state_fn"):
        LitmusWrapper(gym.make("gym_litmus/CartPole-v0"), CartPoleModel(), state_fn=3)
    with pytest.raises(gym_litmus.InvalidModelError, match="model.nx"):
        LitmusWrapper(gym.make("gym_litmus/CartPole-v0"), object())
    with pytest.raises(ValueError, match="max_episodes"):
        LitmusWrapper(gym.make("gym_litmus/CartPole-v0"), CartPoleModel(), max_episodes=0)
