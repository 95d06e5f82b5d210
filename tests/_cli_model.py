"""Model factories for ``gym-litmus --env Pendulum-v1 --model _cli_model:<factory>``, as a user writes them.

Module level, so that ``--model`` can import them by name and the model pickles.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np

from gym_litmus import ControlTask, Model, QuadraticCost

DT, G = 0.05, 10.0  # Pendulum-v1's


class Pendulum(Model):
    """Pendulum-v1's physics (theta = 0 upright, no speed clip) with additive w on both states."""

    nx, nu, nw, dt = 2, 1, 2, DT
    disturbance_matrix = np.eye(2)
    angle_states = (0,)
    state_names = ("theta", "omega")
    state_units = ("rad", "rad/s")
    input_names = ("torque",)
    input_units = ("N m",)

    def f(self, x: Any, u: Any, w: Any) -> Any:
        omega = x[1] + (3 * G / 2 * ca.sin(x[0]) + 3.0 * u[0]) * self.dt
        return ca.vertcat(x[0] + omega * self.dt, omega) + w


def pendulum_task() -> ControlTask:
    return ControlTask(
        u_lb=(-1.5,),
        u_ub=(1.5,),
        x0_lb=(-0.2, -0.2),
        x0_ub=(0.2, 0.2),
        stage_cost=QuadraticCost.from_arrays(np.diag([1.0, 0.1]), [[0.01]]),
        horizon=10,
        n_steps=60,
    )


def angle_state(obs: Any) -> np.ndarray:
    """Pendulum-v1's observation (cos, sin, omega) -> the model state (theta, omega)."""
    obs = np.asarray(obs, np.float64)
    return np.array([np.arctan2(obs[1], obs[0]), obs[2]])


def pendulum() -> dict[str, Any]:
    """The dict form: the model, its task and the observation's state."""
    return {"model": Pendulum(), "task": pendulum_task(), "state_fn": angle_state}


def pendulum_tuple() -> tuple[Any, ...]:
    """The tuple form: (model, task, state_fn)."""
    return Pendulum(), pendulum_task(), angle_state


def pendulum_for(env: gym.Env[Any, Any]) -> tuple[Any, ...]:
    """A factory that reads the env (here: only checks it is the pendulum)."""
    assert env.spec is not None and env.spec.id == "Pendulum-v1"
    return pendulum_tuple()


def model_only() -> Pendulum:
    """Only the model, which has no task: the CLI must say what is missing."""
    return Pendulum()


def not_a_model() -> int:
    return 3


def raising() -> None:
    raise RuntimeError("the factory broke")
