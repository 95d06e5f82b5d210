"""The gate and validate() test the env that is trained, wrappers included."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from _third_party import ConstantPush, UnrecordedPush

import gym_litmus
from gym_litmus import InvalidArgumentError
from gym_litmus.data.envspec import remake_env
from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task

CHECK = dict(n_trajectories=4, batch_size=4, min_batches=2, max_batches=2, n_workers=1, seed=0, progress=False)


def task():
    return cartpole_task(CartPoleModel(), horizon=15, n_steps=60)


def rollout(env, seed=0, n=30):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for k in range(n):
        obs, *_ = env.step(np.array([np.sin(k)], np.float32))
        out.append(obs)
    return np.array(out)


def test_a_rebuilt_env_keeps_the_users_wrappers_and_drops_monitor():
    from stable_baselines3.common.monitor import Monitor

    env = ConstantPush(Monitor(gym.make("gym_litmus/CartPole-v0", scenario="none")), force=3.0)
    copy = remake_env(env.spec, instead="env_fn=")
    assert [w.name for w in copy.spec.additional_wrappers] == ["ConstantPush"]
    np.testing.assert_array_equal(rollout(copy), rollout(env))
    plain = gym.make("gym_litmus/CartPole-v0", scenario="none")
    assert not np.allclose(rollout(plain), rollout(env))  # the wrapper matters


def test_a_wrapper_that_records_no_arguments_is_a_clear_error_not_a_silent_strip():
    env = UnrecordedPush(gym.make("gym_litmus/CartPole-v0", scenario="none"))
    with pytest.raises(InvalidArgumentError, match="env_fn=.*RecordConstructorArgs"):
        remake_env(env.spec, instead="env_fn=")
    with pytest.raises(InvalidArgumentError, match="eval_env="):
        gym_litmus.validate(env, total_timesteps=8, n_eval=1)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_the_gate_tests_the_wrapped_training_env():
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from gym_litmus.sb3 import LitmusCallback

    torch.set_num_threads(1)
    venv = make_vec_env(
        "gym_litmus/CartPole-v0", n_envs=2, env_kwargs={"scenario": "none"}, wrapper_class=ConstantPush, seed=0
    )
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, policy_kwargs={"net_arch": [8]}, device="cpu", seed=0)
    gate = LitmusCallback(None, task=task(), **CHECK)
    model.learn(32, callback=gate)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        direct = gym_litmus.check(
            ConstantPush(gym.make("gym_litmus/CartPole-v0", scenario="none")), task=task(), **CHECK
        )
    assert gate.report.bias_detected and direct.bias_detected
    assert gate.report.kappa == direct.kappa and gate.report.W == direct.W
    assert gate.report.verdict == direct.verdict


def test_the_gate_asks_for_env_fn_when_the_training_env_cannot_be_rebuilt():
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from gym_litmus.sb3 import LitmusCallback

    torch.set_num_threads(1)
    venv = make_vec_env(
        "gym_litmus/CartPole-v0", n_envs=1, env_kwargs={"scenario": "none"}, wrapper_class=UnrecordedPush
    )
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, policy_kwargs={"net_arch": [8]}, device="cpu")
    with pytest.raises(InvalidArgumentError, match="env_fn= to LitmusCallback"):
        model.learn(16, callback=LitmusCallback(None, task=task(), **CHECK))
