import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gym_litmus
from gym_litmus_envs.cartpole import SCENARIOS


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_cartpole_passes_gymnasium_check_env(scenario):
    check_env(gym.make("gym_litmus/CartPole-v0", scenario=scenario).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_cartpole_passes_sb3_check_env(scenario):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with pytest.warns(UserWarning, match="symmetric and normalized"):  # [-10, 10] N is the paper's range
        sb3_check_env(gym.make("gym_litmus/CartPole-v0", scenario=scenario).unwrapped, warn=True)


def test_plant_matches_the_approximate_model_up_to_round_off():
    env = gym.make("gym_litmus/CartPole-v0", scenario="none")
    fns = gym_litmus.ModelFunctions(env.unwrapped.approx_model)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(100):
        u = rng.uniform(-10, 10, size=1).astype(np.float32)
        nxt, *_ = env.step(u)
        np.testing.assert_allclose(nxt, fns.step(obs, u.astype(float), np.zeros(4)), rtol=0, atol=1e-12)
        obs = nxt


@pytest.mark.parametrize(
    ("scenario", "low", "high"),
    [
        ("velocity-noise", [0, -0.01, 0, 0], [0, 0.01, 0, 0]),
        ("state-noise", [-0.002] * 4, [0.002] * 4),
        ("constant-bias", [0, 0, 0, 0.005], [0, 0, 0, 0.005]),
    ],
)
def test_scenarios_disturb_the_plant_as_the_paper_says(scenario, low, high):
    env = gym.make("gym_litmus/CartPole-v0", scenario=scenario)
    fns = gym_litmus.ModelFunctions(env.unwrapped.approx_model)
    obs, _ = env.reset(seed=1)
    w = []
    for _ in range(200):
        u = np.array([1.0], np.float32)
        nxt, *_ = env.step(u)
        w.append(nxt - fns.step(obs, u.astype(float), np.zeros(4)))
        obs = nxt
    w = np.array(w)
    assert np.all(w >= np.array(low) - 1e-12) and np.all(w <= np.array(high) + 1e-12)
    assert np.ptp(w, axis=0).max() > 0 or scenario == "constant-bias"


def test_reset_accepts_an_initial_state_and_registration_truncates_at_200():
    env = gym.make("gym_litmus/CartPole-v0")
    obs, _ = env.reset(seed=0, options={"initial_state": [0.1, 0.0, -0.1, 0.0]})
    np.testing.assert_array_equal(obs, [0.1, 0.0, -0.1, 0.0])
    steps, truncated = 0, False
    while not truncated:
        _, reward, terminated, truncated, _ = env.step(np.zeros(1, np.float32))
        steps += 1
        assert reward <= 0 and not terminated
    assert steps == 200
    with pytest.raises(ValueError, match="initial_state"):
        env.reset(options={"initial_state": [0.0, 1.0]})
    with pytest.raises(ValueError, match="scenario"):
        gym.make("gym_litmus/CartPole-v0", scenario="wind")


def test_rgb_array_render_draws_a_frame():
    env = gym.make("gym_litmus/CartPole-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (200, 400, 3) and frame.dtype == np.uint8 and (frame != 255).any()
