"""Resampling the measured disturbances for the kappa loops (gym_litmus.model.sampling)."""

import numpy as np
import pytest

from gym_litmus import DisturbanceSet, InvalidArgumentError
from gym_litmus.model.sampling import ResampledDisturbances, disturbance_sampler


def test_empirical_draws_are_measured_disturbances_with_their_distribution():
    rng = np.random.default_rng(0)
    samples = rng.normal(0.0, 1.0, size=(10_000, 1))
    W = DisturbanceSet((samples.min(),), (samples.max(),))
    uniform = W.sample(np.random.default_rng(1), 20_000)
    empirical = disturbance_sampler(W, samples, np.zeros(10_000, int), "empirical").sample(
        np.random.default_rng(1), 20_000
    )
    assert np.isin(empirical, samples).all()
    # the box of 10,000 Gaussian draws spans about +-4 sigma: uniform draws on it have ~2.3x the spread
    assert 2.0 < uniform.std() / empirical.std() < 2.6 and 0.97 < empirical.std() < 1.03


def test_block_draws_keep_runs_from_within_one_episode():
    samples = np.arange(100.0)[:, None]  # each value names its position
    episode = np.repeat([0, 1, 2, 3], 25)
    W = DisturbanceSet((0.0,), (99.0,))
    sampler = disturbance_sampler(W, samples, episode, "block", block_length=10)
    assert isinstance(sampler, ResampledDisturbances) and sampler.block_length == 10
    draws = sampler.sample(np.random.default_rng(0), 1000).ravel()
    blocks = draws.reshape(100, 10)
    assert np.all(np.diff(blocks, axis=1) == 1)  # contiguous runs
    assert np.all(blocks[:, 0] // 25 == blocks[:, -1] // 25)  # never across an episode boundary


def test_uniform_is_the_box_itself_and_bad_kinds_are_named():
    W = DisturbanceSet((-1.0,), (1.0,))
    assert disturbance_sampler(W, np.zeros((3, 1)), np.zeros(3, int), "uniform") is W
    with pytest.raises(InvalidArgumentError, match="w_sampling"):
        disturbance_sampler(W, np.zeros((3, 1)), np.zeros(3, int), "bootstrap")
