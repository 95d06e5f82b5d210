"""Files on disk are verified, not trusted: checkpoint files one by one, recordings on load (issue 19).

Each test damages, swaps or replaces one file of a finished checkpoint (or of a
recording) the way a user, a copy or a bad disk could, and asserts that the check or
the load refuses it with a typed error naming the file, or, where the data changed
legitimately, that the result is the one an uncheckpointed run gives.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _fakes import Shifted

import gym_litmus
from gym_litmus import LitmusWrapper, errors
from gym_litmus.data.checkpoint import Checkpoint
from gym_litmus.data.collect import collect_trajectories
from gym_litmus.data.recording import read_episodes, write_episodes
from gym_litmus.runtime.seeding import phase_seed

# Batches of 4 scenarios, 2 batches; a huge tol so that kappa "converges" at the second
# batch (no convergence warning); no realisable split: the kappa store is what is tested.
QUICK = dict(
    batch_size=4,
    min_batches=2,
    max_batches=2,
    tol=1e3,
    realisable=False,
    n_workers=1,
    progress=False,
)
N_TRAJ = 3


def make_env(scenario: str = "velocity-noise") -> gym.Env:
    return gym.make("gym_litmus/CartPole-v0", scenario=scenario)


@pytest.fixture(scope="module")
def model():
    return make_env().unwrapped.approx_model


@pytest.fixture(scope="module")
def task(model):
    return model.task.replace(n_steps=20)


@pytest.fixture(scope="module")
def finished(model, task, tmp_path_factory):
    """A finished checkpoint (3 episodes, 2 kappa batches of 4) and the report of its run."""
    ckpt = tmp_path_factory.mktemp("finished") / "ckpt"
    report = gym_litmus.check(make_env(), model, task=task, n_trajectories=N_TRAJ, checkpoint=ckpt, **QUICK)
    return ckpt, report


@pytest.fixture
def ckpt(finished, tmp_path):
    """A copy of the finished checkpoint, for one test to damage."""
    copy = tmp_path / "ckpt"
    shutil.copytree(finished[0], copy)
    return copy


def rerun(model, task, ckpt, env=None):
    return gym_litmus.check(env or make_env(), model, task=task, n_trajectories=N_TRAJ, checkpoint=ckpt, **QUICK)


def refused(error, call, path):
    """``call()`` raises ``error`` and the message names ``path``; returns the message."""
    with pytest.raises(error) as caught:
        call()
    message = str(caught.value)
    assert str(path) in message, message
    return message


def episode(ckpt, position=0):
    (trajectory,), _ = read_episodes(ckpt / "episodes" / f"{position:06d}.parquet")
    return trajectory


def plant_episode(ckpt, tmp_path, fingerprint, model, env, trajectory, position=0):
    """Save ``trajectory`` in a checkpoint of its own (``fingerprint``, ``model``, ``env``) and copy its file
    over episode ``position`` of ``ckpt``; returns the replaced path."""
    other = Checkpoint(tmp_path / "other", fingerprint, model, env)
    other.save_episode(position, trajectory)
    other.close()
    target = ckpt / "episodes" / f"{position:06d}.parquet"
    shutil.copyfile(tmp_path / "other" / "episodes" / f"{position:06d}.parquet", target)
    return target


def manifest_fingerprint(ckpt):
    return json.loads((ckpt / "manifest.json").read_text())["fingerprint"]


# --- checkpoint episode files ---------------------------------------------------------
def test_an_episode_file_of_another_model_is_refused(ckpt, model, task, tmp_path):
    target = plant_episode(ckpt, tmp_path, manifest_fingerprint(ckpt), Shifted(model), make_env(), episode(ckpt))
    message = refused(errors.RecordingError, lambda: rerun(model, task, ckpt), target)
    assert "f or g differ" in message


def test_an_episode_file_of_another_env_is_refused(ckpt, model, task, tmp_path):
    target = plant_episode(ckpt, tmp_path, manifest_fingerprint(ckpt), model, make_env("state-noise"), episode(ckpt))
    message = refused(errors.RecordingError, lambda: rerun(model, task, ckpt), target)
    assert "kwargs" in message


def test_an_episode_file_of_another_seed_is_refused(ckpt, model, task, tmp_path):
    """Episode 0 of the same check with seed=1, saved by that check's checkpoint."""
    fingerprint = {**manifest_fingerprint(ckpt), "option.seed": 1}
    wrapper = LitmusWrapper(make_env(), model)
    collect_trajectories(wrapper, task, 1, seed=phase_seed(1, "collect"), progress=False)
    target = plant_episode(ckpt, tmp_path, fingerprint, model, make_env(), wrapper.trajectories[0])
    message = refused(errors.RecordingError, lambda: rerun(model, task, ckpt), target)
    assert "seed 1" in message


def test_an_episode_file_with_two_episodes_is_a_typed_error(ckpt, model, task):
    target = ckpt / "episodes" / "000000.parquet"
    write_episodes(target, [episode(ckpt, 0), episode(ckpt, 1)], model, make_env())
    message = refused(errors.CheckpointError, lambda: rerun(model, task, ckpt), target)
    assert "2 episodes" in message


def test_a_directory_whose_manifest_was_deleted_is_refused(ckpt, model, task):
    (ckpt / "manifest.json").unlink()
    message = refused(errors.CheckpointError, lambda: rerun(model, task, ckpt), ckpt)
    assert "manifest" in message


def test_a_checkpoint_of_the_old_format_is_refused(ckpt, model, task):
    manifest = ckpt / "manifest.json"
    written = json.loads(manifest.read_text())
    written["format"] = "gym_litmus.checkpoint/1"
    manifest.write_text(json.dumps(written))
    message = refused(errors.RecordingError, lambda: rerun(model, task, ckpt), manifest)
    assert "gym_litmus.checkpoint/1" in message


# --- checkpoint kappa batches -----------------------------------------------------------
def test_a_kappa_batch_cut_to_one_of_four_results_is_refused(ckpt, model, task):
    target = ckpt / "kappa" / "kappa" / "0000.json"
    batch = json.loads(target.read_text())
    batch["results"] = batch["results"][:1]
    target.write_text(json.dumps(batch))
    message = refused(errors.CheckpointError, lambda: rerun(model, task, ckpt), target)
    assert "1 result" in message and "4" in message


def test_a_kappa_batch_swapped_for_another_batch_is_refused(ckpt, model, task):
    target = ckpt / "kappa" / "kappa" / "0000.json"
    shutil.copyfile(ckpt / "kappa" / "kappa" / "0001.json", target)
    refused(errors.CheckpointError, lambda: rerun(model, task, ckpt), target)


def test_a_kappa_batch_computed_on_another_W_is_computed_again(ckpt, finished, model, task):
    """The wrapper holds the checkpoint's 3 episodes and 2 recorded since: the check uses the last 3, so W
    changes; the saved batches were computed on the old W and must not be reused."""

    def wrapper():
        w = LitmusWrapper(make_env(), model)
        for position in range(N_TRAJ):
            w._keep(episode(finished[0], position))
        for seed in (11, 12):
            w.reset(seed=seed)
            for _ in range(15):
                w.step(np.full(1, 0.3, np.float32))
        w.reset()  # ends the second episode
        assert len(w.trajectories) == N_TRAJ + 2
        return w

    expected = gym_litmus.check(wrapper(), task=task, n_trajectories=N_TRAJ, **QUICK)
    assert expected.W != finished[1].W
    with pytest.warns(gym_litmus.LitmusWarning, match="another W"):
        got = gym_litmus.check(wrapper(), task=task, n_trajectories=N_TRAJ, checkpoint=ckpt, **QUICK)
    assert got == expected
    assert got.knowledge == expected.knowledge
    # the batches now on disk are those of the new W: a third run reuses them without that warning
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        again = gym_litmus.check(wrapper(), task=task, n_trajectories=N_TRAJ, checkpoint=ckpt, **QUICK)
    assert not [w for w in seen if "another W" in str(w.message)]
    assert again == expected


# --- recordings -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recording(model, task, tmp_path_factory):
    wrapper = LitmusWrapper(make_env(), model)
    collect_trajectories(wrapper, task, 3, seed=np.random.SeedSequence(0), progress=False)
    return wrapper.save(tmp_path_factory.mktemp("recording") / "episodes.parquet")


def tampered(src: Path, dst: Path, table=None, meta=None, raw=None) -> Path:
    """A copy of the recording ``src`` with its table, metadata dict or raw metadata bytes changed."""
    t = pq.read_table(src)
    written = json.loads(t.schema.metadata[b"gym_litmus"])
    if table is not None:
        t = table(t)
    if meta is not None:
        written = meta(written)
    t = t.replace_schema_metadata({b"gym_litmus": raw if raw is not None else json.dumps(written).encode()})
    pq.write_table(t, dst)
    return dst


def test_rows_shuffled_within_an_episode_are_refused(recording, model, tmp_path):
    def shuffle(t):
        episode = t.column("episode").to_numpy()
        rows = np.arange(t.num_rows)
        first = np.flatnonzero(episode == 1)
        rows[first] = np.random.default_rng(0).permutation(first)
        return t.take(pa.array(rows))

    path = tampered(recording, tmp_path / "shuffled.parquet", table=shuffle)
    message = refused(errors.RecordingError, lambda: LitmusWrapper.load(path, make_env(), model), path)
    assert "step" in message


def test_a_recording_without_its_episode_column_is_refused(recording, model, tmp_path):
    path = tampered(recording, tmp_path / "no_episode.parquet", table=lambda t: t.drop(["episode"]))
    message = refused(errors.RecordingError, lambda: LitmusWrapper.load(path, make_env(), model), path)
    assert "episode" in message


def test_a_recording_whose_metadata_is_not_json_is_refused(recording, model, tmp_path):
    path = tampered(recording, tmp_path / "not_json.parquet", raw=b'{"format": "gym_litmus.recording/1", ')
    message = refused(errors.RecordingError, lambda: LitmusWrapper.load(path, make_env(), model), path)
    assert "JSON" in message


@pytest.mark.parametrize("change", ["one-more", "one-less"])
def test_a_recording_whose_episode_count_differs_from_its_metadata_is_refused(recording, model, tmp_path, change):
    def edit(meta):
        if change == "one-more":
            meta["episodes"].append(meta["episodes"][-1])
        else:
            meta["episodes"].pop()
        return meta

    path = tampered(recording, tmp_path / "count.parquet", meta=edit)
    message = refused(errors.RecordingError, lambda: LitmusWrapper.load(path, make_env(), model), path)
    assert "3" in message
