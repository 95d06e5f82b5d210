"""The MuJoCo example (InvertedDoublePendulum-v5 with a hand-written model) runs end to end."""

import casadi as ca
import numpy as np
import pytest
from test_examples import import_example, run_example

import gym_litmus

mujoco = pytest.importorskip("mujoco")
gym = pytest.importorskip("gymnasium")


@pytest.fixture(scope="module")
def example():
    return import_example("inverted_double_pendulum")


@pytest.mark.filterwarnings("ignore")
def test_example_runs_quick_and_reports_a_verdict(tmp_path):
    stdout = run_example("inverted_double_pendulum.py", tmp_path)
    assert "ModelCheck" in stdout and "LitmusReport" in stdout
    report = gym_litmus.LitmusReport.from_json((tmp_path / "inverted_double_pendulum.json").read_text())
    assert report.env_id == "InvertedDoublePendulum-v5"
    assert report.verdict in ("model-based-sufficient", "rl-unlikely-to-help", "rl-recommended")
    assert report.reset_method == "mujoco-set_state"
    assert report.initial_states_from_x0 is True
    check = report.model_check
    assert check is not None and check.honours_initial_state and check.picklable
    assert report.knowledge.solver.n_solves > 0
    assert report.knowledge.solver.n_failed == 0
    assert "episodes ended early (tip below 1 m): none" in stdout


def test_state_fn_inverts_the_observation(example):
    env = gym.make("InvertedDoublePendulum-v5")
    env.reset(seed=1)
    qpos, qvel = np.array([0.2, -0.4, 0.3]), np.array([0.5, -1.0, 2.0])
    env.unwrapped.set_state(qpos, qvel)
    x = example.double_pendulum_state(env.unwrapped._get_obs())
    np.testing.assert_allclose(x, np.r_[qpos, qvel], atol=1e-12)


def test_correct_ode_is_mujocos_acceleration(example):
    """With body_inertia and the damping the ODE is MuJoCo's forward dynamics (but for gravity's 1e-5 x-part)."""
    env = gym.make("InvertedDoublePendulum-v5")
    env.reset(seed=0)
    mj, data = env.unwrapped.model, env.unwrapped.data
    ode = example.correct_model(env).ode
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, v, u = rng.uniform(-0.5, 0.5, 3), rng.normal(size=3), rng.uniform(-1, 1)
        data.qpos[:], data.qvel[:], data.ctrl[:] = q, v, u
        mujoco.mj_forward(mj, data)
        xdot = np.array(ca.DM(ode(ca.DM(np.r_[q, v]), ca.DM([u]), ca.DM.zeros(6)))).ravel()
        np.testing.assert_allclose(xdot[3:], data.qacc, atol=1e-4)


def test_check_model_sees_a_decent_model_and_mujoco_set_state(example):
    env = gym.make("InvertedDoublePendulum-v5")
    model = example.user_model(env)
    check = gym_litmus.check_model(env, model, state_fn=example.double_pendulum_state)
    assert check.reset_method == "mujoco-set_state"
    assert check.honours_initial_state and check.picklable
    assert check.warnings == ()
    pred, step = np.array(check.prediction_rms), np.array(check.step_rms)
    assert np.all(pred > 0)  # rod inertias, no damping: not MuJoCo's poles
    assert np.all(pred < 0.5 * step)  # but far better than "no change"
    correct = gym_litmus.check_model(env, example.correct_model(env), state_fn=example.double_pendulum_state)
    assert np.all(np.array(correct.prediction_rms) < 0.01 * pred)
