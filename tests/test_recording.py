"""Record once, test many times: saved episodes, and checkpoints that refuse what does not fit."""

from __future__ import annotations

import errno
import os

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from _fakes import Shifted

import gym_litmus
from gym_litmus import LitmusWrapper, errors
from gym_litmus.data.checkpoint import Checkpoint

QUICK = dict(batch_size=2, min_batches=2, max_batches=2, n_plant_episodes=2, n_workers=1, progress=False)


def make_env(scenario: str = "velocity-noise") -> gym.Env:
    return gym.make("gym_litmus/CartPole-v0", scenario=scenario)


@pytest.fixture(scope="module")
def model():
    return make_env().unwrapped.approx_model


@pytest.fixture(scope="module")
def task(model):
    return model.task.replace(n_steps=20)


@pytest.fixture(scope="module")
def recorded(model, task):
    wrapper = LitmusWrapper(make_env(), model)
    report = gym_litmus.check(wrapper, task=task, n_trajectories=4, **QUICK)
    return wrapper, report


def test_saved_episodes_load_back_exactly_and_give_the_same_report(recorded, model, task, tmp_path):
    wrapper, report = recorded
    path = wrapper.save(tmp_path / "episodes.parquet")
    loaded = LitmusWrapper.load(path, make_env(), model)
    assert len(loaded.trajectories) == 4
    for a, b in zip(wrapper.trajectories, loaded.trajectories, strict=True):
        for name in ("observations", "states", "actions", "rewards"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert (a.terminated, a.truncated, a.info) == (b.terminated, b.truncated, b.info)
    assert loaded.collection_index == wrapper.collection_index
    assert gym_litmus.check(loaded, task=task, n_trajectories=4, **QUICK) == report


def test_a_recording_is_plain_parquet_that_pandas_reads(recorded, tmp_path):
    wrapper, _ = recorded
    frame = pd.read_parquet(wrapper.save(tmp_path / "episodes.parquet"))
    assert len(frame) == wrapper.n_transitions + len(wrapper.trajectories)  # T + 1 rows per episode
    assert {"episode", "step", "x_0", "u_0", "reward", "obs_0"} <= set(frame.columns)
    assert frame.groupby("episode")["u_0"].apply(lambda s: s.isna().sum()).eq(1).all()  # the last row has no action


def test_a_recording_from_another_model_or_env_is_refused(recorded, model, tmp_path):
    wrapper, _ = recorded
    path = wrapper.save(tmp_path / "episodes.parquet")
    with pytest.raises(errors.RecordingError, match="f or g differ"):
        LitmusWrapper.load(path, make_env(), Shifted(model))
    quad = gym.make("gym_litmus/Quadrotor2D-v0")
    with pytest.raises(errors.RecordingError, match="nx"):
        LitmusWrapper.load(path, quad, quad.unwrapped.approx_model)
    with pytest.raises(errors.RecordingError, match="kwargs"):
        LitmusWrapper.load(path, make_env("state-noise"), model)


def test_a_file_that_is_not_a_recording_is_refused(model, tmp_path):
    plain = tmp_path / "plain.parquet"
    pd.DataFrame({"a": [1.0, 2.0]}).to_parquet(plain)
    with pytest.raises(errors.RecordingError, match="not a gym_litmus recording"):
        LitmusWrapper.load(plain, make_env(), model)
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not parquet at all")
    with pytest.raises(errors.RecordingError, match="not a readable Parquet"):
        LitmusWrapper.load(junk, make_env(), model)
    with pytest.raises(errors.CheckpointError, match="no recording"):
        LitmusWrapper.load(tmp_path / "missing.parquet", make_env(), model)


def test_saving_nothing_is_a_clear_error(model, tmp_path):
    with pytest.raises(errors.RecordingError, match="no finished episode"):
        LitmusWrapper(make_env(), model).save(tmp_path / "empty.parquet")


def _unwritable(tmp_path):
    """A directory this process cannot write, also as root (chmod does not stop root)."""
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    probe = locked / "probe"
    try:
        probe.write_text("x")
    except OSError:
        return locked / "ckpt"
    probe.unlink()
    return "/sys/gym_litmus_checkpoint"  # read-only for everyone


def test_an_unwritable_checkpoint_fails_before_any_work(model, task, tmp_path):
    env = make_env()
    wrapper = LitmusWrapper(env, model)
    with pytest.raises(errors.CheckpointError, match="cannot"):
        gym_litmus.check(wrapper, task=task, n_trajectories=4, checkpoint=_unwritable(tmp_path), **QUICK)
    assert not wrapper.trajectories  # refused before collection


def test_a_full_disk_mid_run_is_a_typed_error_and_keeps_the_episodes(model, task, tmp_path, monkeypatch):
    from gym_litmus.data import recording

    real, calls, ckpt = os.replace, {"n": 0}, str(tmp_path / "ckpt")

    def replace(src, dst):
        calls["n"] += str(dst).startswith(ckpt)  # the compile cache renames files too
        # the manifest, one episode and its manifest entry fit, the second episode does not
        if calls["n"] == 4 and str(dst).startswith(ckpt):
            raise OSError(errno.ENOSPC, "No space left on device")
        real(src, dst)

    monkeypatch.setattr(recording.os, "replace", replace)
    wrapper = LitmusWrapper(make_env(), model)
    with pytest.raises(errors.CheckpointError, match="No space left"):
        gym_litmus.check(wrapper, task=task, n_trajectories=4, checkpoint=tmp_path / "ckpt", **QUICK)
    assert len(wrapper.trajectories) == 2  # in memory, both; on disk, the first
    assert not list((tmp_path / "ckpt").rglob(".*.tmp-*"))


def test_a_checkpoint_of_other_settings_is_refused(model, task, tmp_path):
    ckpt = tmp_path / "ckpt"
    gym_litmus.check(make_env(), model, task=task, n_trajectories=3, checkpoint=ckpt, realisable=False, **QUICK)
    with pytest.raises(errors.RecordingError, match="n_trajectories"):
        gym_litmus.check(make_env(), model, task=task, n_trajectories=4, checkpoint=ckpt, realisable=False, **QUICK)
    with pytest.raises(errors.RecordingError, match="env"):
        gym_litmus.check(
            make_env("state-noise"), model, task=task, n_trajectories=3, checkpoint=ckpt, realisable=False, **QUICK
        )


def test_a_finished_checkpoint_gives_the_same_report_without_collecting(model, task, tmp_path, monkeypatch):
    import importlib

    check_module = importlib.import_module("gym_litmus.pipeline.stages")  # the stage that collects

    ckpt = tmp_path / "ckpt"
    first = gym_litmus.check(make_env(), model, task=task, n_trajectories=3, checkpoint=ckpt, **QUICK)

    def no_collection(*args, **kwargs):
        raise AssertionError("collected again although the checkpoint holds every episode")

    monkeypatch.setattr(check_module, "collect_trajectories", no_collection)
    assert gym_litmus.check(make_env(), model, task=task, n_trajectories=3, checkpoint=ckpt, **QUICK) == first
    wrapper = LitmusWrapper(make_env(), model)
    with pytest.raises(errors.RecordingError, match="differs from episode 0"):
        wrapper.reset(seed=123)
        for _ in range(20):
            wrapper.step(np.zeros(1, np.float32))
        wrapper.reset()
        gym_litmus.check(wrapper, task=task, n_trajectories=3, checkpoint=ckpt, **QUICK)


def test_one_checkpoint_serves_one_check_at_a_time(model, task, tmp_path):
    fingerprint = {"a": 1}
    first = Checkpoint(tmp_path / "ckpt", fingerprint, model, make_env())
    with pytest.raises(errors.CheckpointError, match="in use"):
        Checkpoint(tmp_path / "ckpt", fingerprint, model, make_env())
    first.close()
    Checkpoint(tmp_path / "ckpt", fingerprint, model, make_env()).close()


def test_episodes_recorded_elsewhere_are_added_and_checked_like_our_own(recorded, model, task):
    """add_episode: the way in for data from Minari or a log file."""
    wrapper, report = recorded
    other = LitmusWrapper(make_env(), model)
    for t in wrapper.trajectories:
        other.add_episode(t.observations, t.actions, t.rewards, terminated=t.terminated, truncated=t.truncated)
    again = gym_litmus.check(other, task=task, n_trajectories=4, **QUICK)
    assert again.kappa == report.kappa and again.W == report.W  # the same data, the same test
    with pytest.raises(errors.DimensionMismatchError, match="T \\+ 1 observations"):
        other.add_episode(wrapper.trajectories[0].observations[:-2], wrapper.trajectories[0].actions)
    with pytest.raises(errors.DimensionMismatchError, match="model.nu"):
        other.add_episode(np.zeros((3, 4)), np.zeros((2, 2)))


def test_loading_with_another_state_fn_is_refused(recorded, model, tmp_path):
    wrapper, _ = recorded
    path = wrapper.save(tmp_path / "episodes.parquet")
    with pytest.raises(errors.RecordingError, match="state_fn"):
        LitmusWrapper.load(path, make_env(), model, state_fn=lambda obs: np.asarray(obs)[[1, 0, 3, 2]])


def test_saving_mid_episode_warns_that_the_episode_is_not_saved(recorded, model, tmp_path):
    wrapper, _ = recorded
    live = LitmusWrapper(make_env(), model)
    for t in wrapper.trajectories:
        live.add_episode(t.observations, t.actions, t.rewards, terminated=t.terminated, truncated=t.truncated)
    live.reset(seed=1)
    for _ in range(5):
        live.step(np.zeros(1, np.float32))
    with pytest.warns(gym_litmus.LitmusWarning, match=r"episode in progress \(5 steps\) is not saved"):
        path = live.save(tmp_path / "episodes.parquet")
    assert len(LitmusWrapper.load(path, make_env(), model).trajectories) == len(wrapper.trajectories)
