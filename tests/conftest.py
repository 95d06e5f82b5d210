"""Shared fixtures: small models and tasks that keep the suite fast."""

from __future__ import annotations

import os
import tempfile

import casadi as ca
import numpy as np
import pytest
from _fakes import calls  # noqa: F401  (a fixture the CLI tests share)

import gym_litmus
from gym_litmus import ControlTask, Model, QuadraticCost
from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task


def pytest_configure(config: pytest.Config) -> None:
    # Compiled MPC code goes to a cache of this session, not the user's (workers and
    # example subprocesses inherit the variable).
    # pytest-xdist's workers inherit the controller's: one cache, each compile done once.
    if "PYTEST_XDIST_WORKER" not in os.environ:
        os.environ["GYM_LITMUS_CACHE"] = tempfile.mkdtemp(prefix="gym_litmus_jit_")
    # -O0: compiles about 6x faster than the default -O1, with the same results bit for
    # bit (tests/test_c_loop.py); compiling was 420 s of the suite's 700 s at -O1.
    os.environ.setdefault("GYM_LITMUS_OPT_LEVEL", "0")
    # nor does any exit wait to finish compiles for a next run (that cache is gone by then)
    os.environ.setdefault("GYM_LITMUS_EXIT_COMPILE_WAIT", "0")
    try:  # two torch threads on two busy cores are up to 10x slower
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


@pytest.fixture(autouse=True)
def _no_compiles_left_running():
    """A test's queued compiles end with it: the next test does not wait behind them (one may still be running)."""
    yield
    from gym_litmus.control.jit import cancel_queued_compiles

    cancel_queued_compiles()


class DoubleIntegrator(Model):
    """x = [p, v], u = force, additive w on both states."""

    nx, nu, nw, dt = 2, 1, 2, 0.1
    disturbance_matrix = np.eye(2)

    def __init__(self) -> None:
        self.task = ControlTask(
            u_lb=(-1.0,),
            u_ub=(1.0,),
            x0_lb=(-1.0, -0.5),
            x0_ub=(1.0, 0.5),
            stage_cost=QuadraticCost.from_arrays(np.diag([1.0, 0.1]), [[0.01]]),
            horizon=10,
            n_steps=40,
        )

    def f(self, x, u, w):
        return ca.vertcat(x[0] + self.dt * x[1], x[1] + self.dt * u[0]) + w

    def __reduce__(self):
        return (DoubleIntegrator, ())


@pytest.fixture
def double_integrator() -> DoubleIntegrator:
    return DoubleIntegrator()


@pytest.fixture
def cartpole_model() -> CartPoleModel:
    return CartPoleModel()


@pytest.fixture
def short_cartpole_task(cartpole_model: CartPoleModel) -> ControlTask:
    return cartpole_task(cartpole_model, horizon=15, n_steps=60)


@pytest.fixture
def fns(double_integrator: DoubleIntegrator) -> gym_litmus.ModelFunctions:
    return gym_litmus.ModelFunctions(double_integrator)


def make_transitions(fns: gym_litmus.ModelFunctions, w: np.ndarray, seed: int = 0) -> gym_litmus.Transitions:
    """Transitions of ``fns``'s model at random (x, u) with the disturbances ``w`` (n, nw)."""
    rng = np.random.default_rng(seed)
    n = w.shape[0]
    x = rng.uniform(-1, 1, size=(n, fns.nx))
    u = rng.uniform(-1, 1, size=(n, fns.nu))
    x_next = fns.f_batch(x, u, w)
    return gym_litmus.Transitions(x=x, u=u, x_next=x_next, y_next=x_next.copy(), episode=np.zeros(n, int))
