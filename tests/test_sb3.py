"""The SB3 gate with real SB3 models (tiny networks, one torch thread)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from _sb3_logging import Collect
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import gym_litmus
from gym_litmus import TrainingAborted
from gym_litmus.sb3 import LitmusCallback

torch.set_num_threads(1)
TINY = {"net_arch": [8]}  # copied per model: SB3 adds keys to policy_kwargs in place
# small but real check settings: short episodes, few trajectories and scenarios
# realisable=False: the paper's verdict, so that these tests of the gate's mechanics stay small
CHECK = dict(n_trajectories=4, batch_size=4, min_batches=2, max_batches=2, n_workers=1, seed=0, realisable=False)


def short_task(scenario):
    return gym.make("gym_litmus/CartPole-v0", scenario=scenario).unwrapped.approx_model.task.replace(
        n_steps=100, horizon=15
    )


def small_report(scenario):
    env = gym.make("gym_litmus/CartPole-v0", scenario=scenario)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
        return gym_litmus.check(env, task=short_task(scenario), **CHECK)


@pytest.fixture(scope="module")
def failing_report():
    report = small_report("velocity-noise")
    assert not report.passed
    return report


@pytest.fixture(scope="module")
def passing_report():
    report = small_report("constant-bias")
    assert report.passed
    return report


def params(model):
    return [p.detach().clone() for p in model.policy.parameters()]


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("n_envs", [1, 3])
def test_a_failing_litmus_stops_ppo_before_any_update(n_envs):
    venv = make_vec_env("gym_litmus/CartPole-v0", n_envs=n_envs, env_kwargs={"scenario": "velocity-noise"}, seed=0)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, policy_kwargs=dict(TINY), seed=0, device="cpu")
    records = []
    model.set_logger(Logger(folder=None, output_formats=[Collect(records)]))
    before = params(model)
    gate = LitmusCallback(None, task=short_task("velocity-noise"), **CHECK)
    model.learn(10_000, callback=gate)
    assert gate.ran_check and gate.aborted and not gate.report.passed
    assert "model-based-sufficient" in gate.abort_reason
    assert model.num_timesteps <= n_envs
    assert all(torch.equal(a, b) for a, b in zip(before, params(model), strict=True))
    assert records[0]["litmus/verdict"] == "model-based-sufficient"
    assert records[0]["litmus/kappa"] == gate.report.kappa and records[0]["litmus/passed"] == 0
    venv.close()


def test_a_passing_litmus_lets_training_run(passing_report):
    venv = make_vec_env("gym_litmus/CartPole-v0", n_envs=2, env_kwargs={"scenario": "constant-bias"}, seed=0)
    model = PPO(
        "MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, policy_kwargs=dict(TINY), seed=0, device="cpu"
    )
    before = params(model)
    gate = LitmusCallback(None, report=passing_report)
    model.learn(64, callback=gate)
    assert not gate.aborted and gate.abort_reason is None
    assert model.num_timesteps >= 64
    assert not all(torch.equal(a, b) for a, b in zip(before, params(model), strict=True))


def test_a_report_passed_in_is_honoured_without_running_the_test(failing_report, monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("check() must not run when a report is given")

    monkeypatch.setattr("gym_litmus.sb3.check", boom)
    venv = make_vec_env("gym_litmus/CartPole-v0", n_envs=1, seed=0)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, policy_kwargs=dict(TINY), device="cpu")
    gate = LitmusCallback(None, report=failing_report, env_fn=boom)
    model.learn(1000, callback=gate)
    assert gate.aborted and not gate.ran_check and gate.report is failing_report
    assert model.num_timesteps == 1


@pytest.mark.parametrize("algo", [SAC, TD3])
def test_off_policy_algorithms_in_a_callback_list_stop_before_training(algo, failing_report, tmp_path):
    venv = DummyVecEnv([lambda: gym.make("gym_litmus/CartPole-v0")] * 2)
    model = algo("MlpPolicy", venv, learning_starts=0, policy_kwargs=dict(TINY), buffer_size=1000, seed=0, device="cpu")
    before = params(model)
    gate = LitmusCallback(None, report=failing_report)
    model.learn(500, callback=CallbackList([CheckpointCallback(10_000, str(tmp_path)), gate]))
    assert gate.aborted and model.num_timesteps <= 2
    assert all(torch.equal(a, b) for a, b in zip(before, params(model), strict=True))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_subproc_vec_env_is_reached_through_get_attr():
    # "module:id" makes the worker processes import gym_litmus, which registers the env there
    venv = make_vec_env(
        "gym_litmus:gym_litmus/CartPole-v0",
        n_envs=2,
        env_kwargs={"scenario": "constant-bias"},
        vec_env_cls=SubprocVecEnv,
    )
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=16, n_epochs=1, policy_kwargs=dict(TINY), seed=0, device="cpu")
    gate = LitmusCallback(None, task=short_task("constant-bias"), **CHECK)
    model.learn(16, callback=gate)
    assert gate.ran_check and gate.report.passed and not gate.aborted
    assert model.num_timesteps >= 16
    venv.close()


def test_on_fail_raise_raises_a_typed_error_from_learn(failing_report):
    model = PPO(
        "MlpPolicy", make_vec_env("gym_litmus/CartPole-v0"), n_steps=16, batch_size=16, policy_kwargs=dict(TINY)
    )
    with pytest.raises(TrainingAborted, match="rl-unlikely-to-help|model-based-sufficient") as info:
        model.learn(100, callback=LitmusCallback(None, report=failing_report, on_fail="raise"))
    assert info.value.report is failing_report
    assert model.num_timesteps == 0


def test_env_fn_and_explicit_model_are_used(failing_report):
    calls = []

    def env_fn():
        calls.append(1)
        return gym.make("gym_litmus/CartPole-v0", scenario="state-noise")

    model = PPO(
        "MlpPolicy", make_vec_env("gym_litmus/CartPole-v0"), n_steps=16, batch_size=16, policy_kwargs=dict(TINY)
    )
    cartpole = gym.make("gym_litmus/CartPole-v0").unwrapped.approx_model
    gate = LitmusCallback(cartpole, env_fn=env_fn, task=short_task("state-noise"), **dict(CHECK, tol=1.0))
    model.learn(100, callback=gate)
    assert calls == [1] and gate.report.learnability.columns[0].kind == "random"


def test_callback_validates_its_arguments():
    with pytest.raises(TypeError, match="report"):
        LitmusCallback(None, report="yes")
    with pytest.raises(ValueError, match="on_fail"):
        LitmusCallback(None, on_fail="ignore")
    with pytest.raises(ValueError, match="env"):
        LitmusCallback(None, env=gym.make("gym_litmus/CartPole-v0"))


def test_validate_compares_rl_and_mpc_on_the_same_scenarios():
    env = gym.make("gym_litmus/CartPole-v0", scenario="constant-bias", max_episode_steps=30)
    task = env.unwrapped.approx_model.task.replace(n_steps=30, horizon=10)
    kw = dict(
        task=task,
        algo="PPO",
        total_timesteps=64,
        n_eval=3,
        curve_points=2,
        algo_kwargs={"n_steps": 32, "batch_size": 32, "n_epochs": 1, "policy_kwargs": dict(TINY)},
    )
    res = gym_litmus.validate(env, **kw)
    assert len(res.rl_costs) == len(res.mpc_costs) == 3
    assert [t for t, _ in res.learning_curve] == [32, 64]
    assert all(c > 0 for c in res.rl_costs + res.mpc_costs)
    assert res.mpc_mean < res.rl_mean  # 64 steps of PPO do not beat an MPC
    assert "RL  J" in str(res) and len(res.to_frame()) == 3
    again = gym_litmus.validate(env, **dict(kw, algo_kwargs=dict(kw["algo_kwargs"], policy_kwargs=dict(TINY))))
    assert again.mpc_costs == res.mpc_costs  # same seed: same scenarios, same MPC
    assert again.rl_costs == res.rl_costs  # and the same agent


def test_cost_reward_gives_minus_the_stage_cost():
    env = gym.make("gym_litmus/CartPole-v0", scenario="none")
    task = env.unwrapped.approx_model.task
    wrapped = gym_litmus.validate.__globals__["CostReward"](env, task, 4)
    obs, _ = wrapped.reset(seed=0)
    _, r, *_ = wrapped.step(np.array([20.0], np.float32))  # clipped to 10 N for the cost
    assert r == pytest.approx(-float(task.stage_cost(obs, np.array([10.0]))))


def test_a_report_of_another_env_is_refused_before_any_step(passing_report):
    """A cart-pole report saying rl-recommended must not let training run on another env."""
    assert passing_report.passed and passing_report.env_identity["id"] == "gym_litmus/CartPole-v0"
    model = PPO("MlpPolicy", make_vec_env("Pendulum-v1"), n_steps=16, batch_size=16, policy_kwargs=dict(TINY))
    gate = LitmusCallback(None, report=passing_report)
    with pytest.raises(gym_litmus.InvalidArgumentError, match="not a report of this training.*env id"):
        model.learn(100, callback=gate)
    assert model.num_timesteps == 0


def test_a_report_of_another_model_or_scenario_is_refused(passing_report):
    from gym_litmus_envs.cartpole import CartPoleModel

    venv = make_vec_env("gym_litmus/CartPole-v0", env_kwargs={"scenario": "constant-bias"})
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, policy_kwargs=dict(TINY))
    with pytest.raises(gym_litmus.InvalidArgumentError, match="another f or g"):
        model.learn(100, callback=LitmusCallback(CartPoleModel(m_pole=0.2), report=passing_report))
    other = make_vec_env("gym_litmus/CartPole-v0", env_kwargs={"scenario": "state-noise"})
    model = PPO("MlpPolicy", other, n_steps=16, batch_size=16, policy_kwargs=dict(TINY))
    with pytest.raises(gym_litmus.InvalidArgumentError, match="env keyword scenario"):
        model.learn(100, callback=LitmusCallback(None, report=passing_report))
    assert model.num_timesteps == 0


def test_a_cartpole_report_is_refused_in_front_of_the_quadrotor(passing_report):
    """Another env of the package with a model of its own: its id and spaces differ, and so does its model."""
    venv = DummyVecEnv([lambda: gym.make("gym_litmus/Quadrotor2D-v0")])  # make_vec_env asks for rgb_array renders
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, policy_kwargs=dict(TINY))
    with pytest.raises(gym_litmus.InvalidArgumentError, match="env id.*env observation_space.*another f or g"):
        model.learn(100, callback=LitmusCallback(None, report=passing_report))
    assert model.num_timesteps == 0


def test_a_report_of_the_same_env_with_other_actions_is_refused(passing_report):
    """Same id and keywords, but a wrapper rescales the actions: the spaces tell it apart."""
    venv = make_vec_env(
        "gym_litmus/CartPole-v0",
        env_kwargs={"scenario": "constant-bias"},
        wrapper_class=lambda env: gym.wrappers.RescaleAction(env, -1.0, 1.0),
    )
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, policy_kwargs=dict(TINY))
    with pytest.raises(gym_litmus.InvalidArgumentError, match="env action_space") as info:
        model.learn(100, callback=LitmusCallback(None, report=passing_report))
    assert "env id" not in str(info.value) and "observation_space" not in str(info.value)
    assert model.num_timesteps == 0


@pytest.mark.parametrize("dropped", ["env_identity", "model_fingerprint"])
def test_a_report_without_its_env_or_model_identity_is_refused(passing_report, dropped):
    import dataclasses

    report = dataclasses.replace(passing_report, **{dropped: None})
    venv = make_vec_env("gym_litmus/CartPole-v0", env_kwargs={"scenario": "constant-bias"})
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, policy_kwargs=dict(TINY))
    what = dropped.replace("_", " ")
    with pytest.raises(gym_litmus.InvalidArgumentError, match=f"carries no {what}"):
        model.learn(100, callback=LitmusCallback(None, report=report))
    assert model.num_timesteps == 0
    trusted = LitmusCallback(None, report=report, verify_report=False)  # the caller's word
    model.learn(16, callback=trusted)
    assert not trusted.aborted and model.num_timesteps >= 16
