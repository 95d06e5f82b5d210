"""The MuJoCo example (InvertedPendulum-v5 with a hand-written model) runs end to end."""

import numpy as np
import pytest
from test_examples import import_example, run_example

import gym_litmus

pytest.importorskip("mujoco")
gym = pytest.importorskip("gymnasium")


@pytest.fixture(scope="module")
def example():
    return import_example("inverted_pendulum")


def test_example_runs_quick_and_starts_episodes_with_mujoco_set_state(tmp_path):
    stdout = run_example("inverted_pendulum.py", tmp_path)
    assert "ModelCheck" in stdout
    assert "plausible?" in stdout
    report = gym_litmus.LitmusReport.from_json((tmp_path / "inverted_pendulum.json").read_text())
    assert report.env_id == "InvertedPendulum-v5"
    assert report.reset_method == "mujoco-set_state"
    assert report.initial_states_from_x0 is True
    assert report.model_check is not None and report.model_check.honours_initial_state


def test_check_model_sees_a_decent_model_and_mujoco_set_state(example):
    env = gym.make("InvertedPendulum-v5")
    model = example.user_model(env)
    check = gym_litmus.check_model(env, model)
    assert check.reset_method == "mujoco-set_state"
    assert check.honours_initial_state
    assert check.picklable
    assert check.warnings == ()
    pred, step = np.array(check.prediction_rms), np.array(check.step_rms)
    assert np.all(pred > 0)  # rod inertia, no damping: not MuJoCo's pole
    assert np.all(pred < 0.5 * step)  # but far better than "no change"
    assert "ModelCheck" in str(check)


def test_correct_model_predicts_far_better_than_the_users(example):
    env = gym.make("InvertedPendulum-v5")
    user = gym_litmus.check_model(env, example.user_model(env))
    correct = gym_litmus.check_model(env, example.correct_model(env))
    assert np.all(np.array(correct.prediction_rms) < 0.1 * np.array(user.prediction_rms))
