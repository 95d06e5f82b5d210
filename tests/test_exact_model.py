"""A model with no disturbance input (nw = 0) on a plant it predicts exactly (issue 19, cause 10)."""

from __future__ import annotations

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest
from conftest import DoubleIntegrator

import gym_litmus
from gym_litmus import ProcessNoiseModel, errors


class ExactDoubleIntegrator(DoubleIntegrator):
    """DoubleIntegrator written as the plant is: no w."""

    nw = 0
    disturbance_matrix = None
    state_names = ("position", "velocity")

    def f(self, x, u, w):
        return ca.vertcat(x[0] + self.dt * x[1], x[1] + self.dt * u[0])

    def __reduce__(self):
        return (ExactDoubleIntegrator, ())


class NoiseFreeCart(gym.Env):
    """The double integrator itself, float32 observations as many envs have them."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        x0 = None if options is None else options.get("initial_state")
        self.x = self.np_random.uniform(-1, 1, 2) if x0 is None else np.array(x0, float)
        return self.x.copy(), {}

    def step(self, action):
        u = float(np.clip(action[0], -1, 1))
        self.x = np.array([self.x[0] + 0.1 * self.x[1], self.x[1] + 0.1 * u])
        return self.x.copy(), -float(self.x @ self.x), False, False, {}


def test_a_model_without_a_disturbance_input_is_refused_with_the_way_out():
    env = gym.wrappers.TimeLimit(NoiseFreeCart(), 40)
    with pytest.raises(errors.InvalidModelError, match="ProcessNoiseModel"):
        gym_litmus.check(env, ExactDoubleIntegrator(), seed=0, n_trajectories=6, progress=False)


def test_an_exact_model_with_process_noise_gives_w_zero_and_kappa_zero():
    env = gym.wrappers.TimeLimit(NoiseFreeCart(), 40)
    model = ProcessNoiseModel(ExactDoubleIntegrator())
    assert (model.nw, model.state_names) == (2, ("position", "velocity"))
    report = gym_litmus.check(env, model, seed=0, n_trajectories=6, progress=False, jit=False)
    np.testing.assert_allclose(report.W.lower, 0.0, atol=1e-12)
    np.testing.assert_allclose(report.W.upper, 0.0, atol=1e-12)
    assert report.kappa == 0.0
    assert report.verdict == "model-based-sufficient"


def test_process_noise_refuses_a_model_that_has_a_disturbance_input():
    with pytest.raises(errors.InvalidModelError, match="nw = 2"):
        ProcessNoiseModel(DoubleIntegrator())


def test_a_cost_reference_or_matrix_of_the_wrong_size_is_refused():
    """CasADi broadcasts a 1-entry x_ref over every state: a cost about another target, silently."""
    with pytest.raises(errors.DimensionMismatchError, match="x_ref has 1 entries but Q is 2x2"):
        gym_litmus.QuadraticCost.from_arrays(np.diag([1.0, 100.0]), [[0.01]], x_ref=[-0.52])
    task = DoubleIntegrator().task.replace(stage_cost=gym_litmus.QuadraticCost.from_arrays(np.eye(3), [[0.01]]))
    with pytest.raises(errors.DimensionMismatchError, match=r"task\.stage_cost\.Q is 3x3, expected model\.nx = 2"):
        task.check_dimensions(2, 1)
