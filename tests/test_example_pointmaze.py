"""The PointMaze example: a third-party env that ignores initial states, started through reset_fn."""

import sys
import warnings
from pathlib import Path

import pytest
from test_examples import run_example

import gym_litmus

pytest.importorskip("gymnasium_robotics")

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))

import gymnasium as gym  # noqa: E402
import pointmaze  # noqa: E402  (registers the gymnasium-robotics envs)


@pytest.fixture
def env():
    env = gym.make("PointMaze_UMaze-v3")
    yield env
    env.close()


def test_check_model_without_reset_fn_warns_that_initial_states_are_ignored(env):
    with pytest.warns(gym_litmus.LitmusWarning, match="does not start in a requested initial state"):
        mc = gym_litmus.check_model(env, pointmaze.PointMassModel(), state_fn=pointmaze.state_fn)
    assert mc.honours_initial_state is False
    assert mc.reset_method == "none"
    assert any("initial state" in w for w in mc.warnings)


def test_check_model_with_reset_fn_starts_in_x0(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mc = gym_litmus.check_model(
            env, pointmaze.PointMassModel(), state_fn=pointmaze.state_fn, reset_fn=pointmaze.reset_fn
        )
    assert not any("initial state" in str(w.message) for w in caught)
    assert mc.honours_initial_state is True
    assert mc.reset_method == "reset_fn"
    assert mc.picklable is True
    assert mc.obs_dim == 8 and (mc.nx, mc.nu, mc.nw) == (4, 2, 4)
    assert not any("initial state" in w for w in mc.warnings)


@pytest.mark.filterwarnings("ignore")
def test_pointmaze_example_runs_quick_and_saves_its_report(tmp_path):
    stdout = run_example("pointmaze.py", tmp_path)
    assert "ModelCheck" in stdout
    assert "LitmusReport" in stdout
    report = gym_litmus.LitmusReport.from_json((tmp_path / "pointmaze.json").read_text())
    assert report.reset_method == "reset_fn"
    assert report.initial_states_from_x0 is True
    assert report.model_check is not None and report.model_check.honours_initial_state is True


def test_a_dict_observation_recording_loads_back_through_state_fn(tmp_path):
    """PointMaze's Dict observations are stored flattened and unflattened on load to check state_fn."""
    import numpy as np

    from gym_litmus.data.collect import collect_trajectories

    guess = pointmaze.PointMassModel()

    recorded = gym_litmus.LitmusWrapper(
        gym.make("PointMaze_UMaze-v3"), guess, state_fn=pointmaze.state_fn, reset_fn=pointmaze.reset_fn
    )
    collect_trajectories(recorded, guess.task.replace(n_steps=20), 2, seed=np.random.SeedSequence(0), progress=False)
    path = recorded.save(tmp_path / "maze.parquet")
    loaded = gym_litmus.LitmusWrapper.load(
        path, gym.make("PointMaze_UMaze-v3"), guess, state_fn=pointmaze.state_fn, reset_fn=pointmaze.reset_fn
    )
    for a, b in zip(recorded.trajectories, loaded.trajectories, strict=True):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.observations, b.observations)
