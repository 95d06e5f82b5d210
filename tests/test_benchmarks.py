"""The CSTR and 2D-quadrotor benchmarks: env checks, physics, and the oracle's advantage."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gym_litmus
from gym_litmus_envs.cstr import C_A0, steady_state
from gym_litmus_envs.quadrotor2d import HOVER_THRUST, ground_effect_gain

ENVS = [
    ("gym_litmus/CSTR-v0", {}),
    ("gym_litmus/Quadrotor2D-v0", {"scenario": "standard"}),
    ("gym_litmus/Quadrotor2D-v0", {"scenario": "near-ground"}),
]


@pytest.mark.parametrize(("env_id", "kwargs"), ENVS)
def test_benchmarks_pass_gymnasium_and_sb3_check_env(env_id, kwargs):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    check_env(gym.make(env_id, **kwargs).unwrapped, skip_render_check=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the physical input ranges are not [-1, 1]
        sb3_check_env(gym.make(env_id, **kwargs).unwrapped, warn=True)


def test_cstr_steady_state_matches_the_analytic_one():
    env = gym.make("gym_litmus/CSTR-v0").unwrapped
    c_a, c_b, q = steady_state(385.0)
    assert 0.74 < c_b < 0.77 and 0 < q < 2000  # the documented stand-in: c_B peaks near 385 K
    temps = np.linspace(340, 430, 91)
    assert 375 <= temps[np.argmax([steady_state(t)[1] for t in temps])] <= 395
    env.reset(seed=0, options={"initial_state": [0.9, 0.1, 330.0]})
    for _ in range(1500):  # 25 h at constant heat: the plant settles on the analytic steady state
        x, *_ = env.step(np.array([q], dtype=np.float32))
    np.testing.assert_allclose(x, [c_a, c_b, 385.0], rtol=0, atol=2e-4)
    assert x[0] + x[1] == pytest.approx(C_A0, abs=1e-9)  # moles are conserved at steady state


def test_cstr_model_has_the_papers_mismatch():
    env = gym.make("gym_litmus/CSTR-v0").unwrapped
    fns = gym_litmus.ModelFunctions(env.approx_model)
    x, u = np.array([0.5, 0.4, 380.0]), np.array([1500.0])
    env.reset(seed=0, options={"initial_state": x})
    plant, *_ = env.step(u.astype(np.float32))
    model = fns.step(x, u, np.zeros(3))
    assert model[1] > plant[1]  # k0_A +10 %, k0_B -5 %: the model makes B faster than the plant


def test_quadrotor_holds_hover_at_hover_thrust_without_ground_effect():
    env = gym.make("gym_litmus/Quadrotor2D-v0").unwrapped
    fns = gym_litmus.ModelFunctions(env.approx_model)
    hover = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    u = np.full(2, HOVER_THRUST)
    x = hover
    for _ in range(100):
        x = fns.step(x, u, np.zeros(6))
    np.testing.assert_allclose(x, hover, atol=1e-12)


def test_quadrotor_ground_effect_is_tiny_at_one_metre_and_large_near_the_ground():
    assert ground_effect_gain(1.0) - 1 < 1e-3
    assert 0.03 < ground_effect_gain(0.1) - 1 < 0.05 and 0.14 < ground_effect_gain(0.05) - 1 < 0.16
    env = gym.make("gym_litmus/Quadrotor2D-v0", scenario="near-ground").unwrapped
    env.reset(seed=0, options={"initial_state": [0.0, 0.0, 0.075, 0.0, 0.0, 0.0]})
    x, *_ = env.step(np.full(2, HOVER_THRUST, np.float32))
    assert x[3] > 0.01  # the extra thrust lifts the drone


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize(
    ("env_id", "kwargs", "disturbed"), [(*e, d) for e, d in zip(ENVS, [True, False, True], strict=True)]
)
def test_oracle_does_no_worse_than_nominal_on_each_benchmark(env_id, kwargs, disturbed):
    env = gym.make(env_id, **kwargs)
    model = env.unwrapped.approx_model
    task = model.task.replace(n_steps=60, horizon=10)
    report = gym_litmus.check(
        env, model, task=task, n_trajectories=3, batch_size=3, min_batches=2, max_batches=2, n_workers=1, seed=1
    )
    k = report.knowledge
    if disturbed and "CSTR" in env_id:
        # The economic optimum of this short task sits on the input bounds whatever w is, so
        # the two plans coincide to the bit (kappa = 0; with an inexact QP solver it was 4e-12).
        assert k.oracle_cost <= k.nominal_cost and k.kappa >= 0.0
    elif disturbed:
        assert k.oracle_cost < k.nominal_cost and k.kappa > 0.0
    else:  # at 1 m the ground effect is ~1e-5 of the state: kappa is zero within its error
        assert abs(k.kappa) <= 3 * k.stderr + 1e-9
    assert report.knowledge.solver.n_failed == 0
