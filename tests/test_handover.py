"""Handing over the fix (issue 24): the corrected model and the MPC policies a report stands for."""

import copy
import dataclasses
import hashlib
import json
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from _sb3_logging import Collect
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import gym_litmus
from gym_litmus.data.reset import InitialStateSetter, make_to_state
from gym_litmus.measure.rollout import initial_states, rollouts
from gym_litmus.report.handover import FORMAT, load_corrected
from gym_litmus.report.html import report_fragment
from gym_litmus.report.words import HANDOVER_HEADING, fmt, pct, sections
from gym_litmus.runtime.seeding import phase_seed
from gym_litmus.sb3 import LitmusCallback
from gym_litmus_envs.cartpole import CartPoleModel

torch.set_num_threads(1)
# test_realisable's small settings: the constant bias pays on 200-step episodes
SMALL = dict(
    n_trajectories=10, batch_size=4, min_batches=2, max_batches=3, n_plant_episodes=6, n_workers=1, progress=False
)


def bias_env():
    return gym.make("gym_litmus/CartPole-v0", scenario="constant-bias")


def small_check(env, model, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # few kappa batches do not converge
        return gym_litmus.check(env, model, **{**SMALL, "seed": 0, **kw})


@pytest.fixture(scope="module")
def report():
    report = small_check(bias_env(), CartPoleModel())
    assert report.verdict == "rl-recommended" and report.plant.gain > report.kappa_threshold
    return report


def test_the_corrected_policy_scored_by_evaluate_policy_gains_what_the_plant_check_said(report):
    returns = {}
    for kind in ("nominal", "corrected"):
        venv = DummyVecEnv([lambda: Monitor(bias_env()) for _ in range(2)])  # batched observations
        venv.seed(7)  # the same initial states for both policies (the plant itself is deterministic)
        rewards, lengths = evaluate_policy(report.policy(kind), venv, n_eval_episodes=12, return_episode_rewards=True)
        assert lengths == [200] * 12
        returns[kind] = -np.mean(rewards)  # the env's reward is minus the task's stage cost: the return is -J
    gain = 1 - returns["corrected"] / returns["nominal"]
    p = report.plant
    assert returns["corrected"] < returns["nominal"]
    assert p.ci_low <= gain <= p.ci_high, (gain, p)


def test_the_policies_on_the_plant_checks_initial_states_give_its_costs(report):
    """The plant check's episodes again, through the policies: observations mapped to states as the check did."""
    p, task = report.plant, report.handover.task
    x0s, env_seeds = initial_states(task, p.n_episodes, phase_seed(report.seed, "plant"))  # the plant check's draws
    setter = InitialStateSetter(make_to_state(None))
    env = bias_env()
    nominal = rollouts(env, report.policy("nominal"), task, setter, x0s, env_seeds)
    corrected = rollouts(env, report.policy("corrected"), task, setter, x0s, env_seeds)
    assert nominal.from_x0 == corrected.from_x0 == p.n_episodes
    # the same episodes; the cost of the float32 action the env got, not the float64 the MPC computed: round-off apart
    assert nominal.mean_cost == pytest.approx(p.nominal_cost, rel=1e-6)
    assert corrected.mean_cost == pytest.approx(p.learnt_cost, rel=1e-6)


def test_the_policy_takes_one_observation_or_a_batch_and_checks_episode_start(report):
    policy = report.policy("corrected")
    x = np.array([[0.1, 0.0, -0.05, 0.1], [-0.2, 0.1, 0.05, 0.0]])
    one = [policy.predict(o, episode_start=np.array([True]))[0] for o in x]
    policy.reset()
    batch, state = policy.predict(x, episode_start=np.array([True, True]))
    assert state is None and batch.shape == (2, 1) and batch.dtype == np.float32
    np.testing.assert_array_equal(batch, np.stack(one))
    assert np.all(np.abs(batch) <= 10.0)  # the task's force bounds
    with pytest.raises(gym_litmus.InvalidArgumentError, match="episode_start"):
        policy.predict(x, episode_start=np.array([True]))
    with pytest.raises(gym_litmus.InvalidArgumentError, match="kind"):
        report.policy("oracle")


def test_the_corrected_model_round_trips_through_json_and_another_model_is_refused(report, tmp_path):
    path = report.save_corrected(tmp_path / "corrected.json")
    back = load_corrected(path, CartPoleModel())
    assert back.fit == report.correction and isinstance(back, gym_litmus.CorrectedApproxModel)
    x, u = np.array([[0.05, -0.1, 0.02, 0.1]]), np.array([[1.5]])
    np.testing.assert_array_equal(back.fit.predict(x, u), report.corrected_model().fit.predict(x, u))
    fns, mine = gym_litmus.ModelFunctions(back), gym_litmus.ModelFunctions(report.corrected_model())
    np.testing.assert_array_equal(fns.f_batch(x, u, np.zeros((1, 4))), mine.f_batch(x, u, np.zeros((1, 4))))
    heavier = CartPoleModel(m_pole=0.13)
    with pytest.raises(gym_litmus.RecordingError, match="another model"):
        load_corrected(path, heavier)
    with pytest.raises(gym_litmus.RecordingError, match="not the model this report was made on"):
        report.corrected_model(heavier)
    loaded = gym_litmus.LitmusReport.from_json(report.to_json())  # a loaded report holds no model
    assert loaded == report and loaded.handover is None
    with pytest.raises(gym_litmus.InvalidArgumentError, match="pass model="):
        loaded.corrected_model()
    assert loaded.corrected_model(CartPoleModel()).fit == report.correction


def _rewrite(path, edit):
    """The file with ``edit`` applied to its members, and its sha256 made to fit again (a forged file)."""
    d = json.loads(path.read_text())
    edit(d)
    body = {k: d[k] for k in ("format", "model_fingerprint", "correction")}
    d["sha256"] = hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    path.write_text(json.dumps(d))


def _set(key, value):
    def edit(d):
        d["correction"][key] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (_set("coef", [[0.0] * 4] * 3), "correction.coef: expected"),  # lengths that do not fit the fit
        (_set("width", "wide"), "correction.width: expected a finite number"),
        (_set("width", "Infinity"), "correction.width: expected a finite number"),
        (_set("nx", 4.5), "correction.nx: expected an integer"),
        (_set("not_a_field", []), "correction.not_a_field: unknown field"),
        (lambda d: d["correction"].pop("ridge"), "correction.ridge: missing field"),
        (lambda d: d.update(format="gym_litmus.corrected_model/0"), "format must be"),
    ],
)
def test_a_damaged_or_forged_file_is_refused(report, tmp_path, edit, match):
    path = report.save_corrected(tmp_path / "corrected.json")
    _rewrite(path, edit)
    with pytest.raises(gym_litmus.ReportFormatError, match=match):
        load_corrected(path, CartPoleModel())


def test_an_edited_or_broken_file_is_refused(report, tmp_path):
    path = report.save_corrected(tmp_path / "corrected.json")
    text = path.read_text()
    d = json.loads(text)
    assert d["format"] == FORMAT and set(d) == {"format", "model_fingerprint", "correction", "sha256"}
    d["correction"]["coef"][0][3] *= 1.01  # a plausible edit: only the digest tells
    path.write_text(json.dumps(d))
    with pytest.raises(gym_litmus.ReportFormatError, match="sha256 does not match"):
        load_corrected(path, CartPoleModel())
    path.write_text(text[: len(text) // 2])  # cut short
    with pytest.raises(gym_litmus.ReportFormatError, match="not JSON"):
        load_corrected(path, CartPoleModel())
    path.write_text(text.replace('"ridge": ', '"ridge": NaN, "x": ', 1))
    with pytest.raises(gym_litmus.ReportFormatError, match="NaN is not JSON"):
        load_corrected(path, CartPoleModel())
    with pytest.raises(gym_litmus.CheckpointError, match="cannot read"):
        load_corrected(tmp_path / "missing.json", CartPoleModel())


def test_the_corrected_model_is_a_model_check_and_mpc_take(report):
    corrected = report.corrected_model()
    assert corrected.state_names == CartPoleModel.state_names and corrected.task is report.handover.task
    again = small_check(bias_env(), corrected)
    # planning with f + m_hat on the same initial states: the nominal MPC now is the corrected one
    assert again.plant.nominal_cost == pytest.approx(report.plant.learnt_cost, rel=1e-9)
    assert again.verdict == "model-based-sufficient" and abs(again.kappa) < 1e-6
    assert np.isfinite(gym_litmus.MPC(corrected, jit=False).solve(np.array([0.1, 0.0, 0.05, 0.0]))).all()


def test_the_report_says_what_an_rl_agent_has_to_beat(report):
    assert HANDOVER_HEADING in str(report)
    said = " ".join(dict(sections(report))[HANDOVER_HEADING])
    p = report.plant
    assert f"cost J {fmt(p.learnt_cost)} on the real env against {fmt(p.nominal_cost)} for the nominal MPC" in said
    assert f"{pct(p.gain)} less (95 % CI {pct(p.ci_low)} to {pct(p.ci_high)}" in said
    assert "An RL agent is worth its training only if it beats that MPC" in said
    page = report_fragment(report, figures=False)
    assert HANDOVER_HEADING in page and "the bar for an RL agent" in page
    small = dataclasses.replace(report, plant=dataclasses.replace(report.plant, gain=0.02, ci_low=0.0, ci_high=0.04))
    assert small.verdict != "rl-recommended"
    assert HANDOVER_HEADING not in str(small) and "the bar for an RL agent" not in report_fragment(small, figures=False)


def test_the_handover_is_not_data(report):
    assert report.handover is not None and report.handover.model.__class__ is CartPoleModel
    for other in (pickle.loads(pickle.dumps(report)), copy.deepcopy(report)):
        assert other == report and other.handover is None
    assert "handover" not in report.to_json()


def test_the_gate_compares_the_trained_agent_with_the_corrected_mpc_when_training_ends(report):
    venv = make_vec_env("gym_litmus/CartPole-v0", n_envs=2, env_kwargs={"scenario": "constant-bias"}, seed=0)
    agent = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, policy_kwargs={"net_arch": [8]}, seed=0)
    records = []
    agent.set_logger(Logger(folder=None, output_formats=[Collect(records)]))
    gate = LitmusCallback(None, report=report, compare_episodes=2)
    agent.learn(64, callback=gate)
    c = gate.comparison
    assert len(c.agent_costs) == len(c.corrected_costs) == 2
    assert c.corrected_cost < c.agent_cost and c.gain < 0  # 64 steps of PPO do not beat the corrected MPC
    logged = [r for r in records if "litmus/agent_cost" in r]
    assert len(logged) == 1 and logged[0]["litmus/agent_cost"] == c.agent_cost
    assert logged[0]["litmus/corrected_mpc_cost"] == c.corrected_cost and logged[0]["litmus/agent_gain"] == c.gain
    # a loaded report holds no model: the gate's (the env's approx_model) gives the same MPC on the same states
    loaded = gym_litmus.LitmusReport.from_json(report.to_json())
    again = LitmusCallback(None, report=loaded, compare_episodes=2)
    agent.learn(32, callback=again, reset_num_timesteps=False)
    assert again.comparison.corrected_costs == c.corrected_costs
    off = LitmusCallback(None, report=loaded)
    agent.learn(32, callback=off, reset_num_timesteps=False)
    assert off.comparison is None
    with pytest.raises(gym_litmus.InvalidArgumentError, match="compare_episodes"):
        LitmusCallback(None, compare_episodes=-1)
