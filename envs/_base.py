"""Shared skeleton of the benchmark envs: a plant written in numpy next to its approximate model.

Each env's observation is the plant state (float64, so residuals keep full precision),
its action a Box matching the task's input bounds, and its reward minus the task's
stage cost, so the return of an episode is ``-J``. ``reset(options={"initial_state":
x0})`` starts from ``x0``; otherwise the initial state is drawn uniformly from the
task's X0. Episodes never terminate; the registration truncates them.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np

from gym_litmus.errors import InvalidArgumentError, InvalidModelError
from gym_litmus.model.approx import Model
from gym_litmus.model.fastcall import NumpyCall
from gym_litmus.type_aliases import Array

__all__ = ["ModelEnv"]


class ModelEnv(gym.Env[np.ndarray, np.ndarray]):
    """Base class: subclasses set ``approx_model`` and implement :meth:`plant_step`."""

    metadata: dict[str, Any] = {"render_modes": []}
    approx_model: Model

    def __init__(self, approx_model: Model, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidArgumentError(
                f"render_mode must be one of {[None, *self.metadata['render_modes']]}, got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.approx_model = approx_model
        task = approx_model.task
        if task is None:
            raise InvalidModelError(f"{type(approx_model).__name__} must carry its ControlTask as .task")
        self.task = task
        lb, ub = task.array("u_lb").astype(np.float32), task.array("u_ub").astype(np.float32)
        self.action_space = gym.spaces.Box(lb, ub, dtype=np.float32)
        big = np.finfo(np.float64).max  # finite bounds: the state is unbounded in principle
        self.observation_space = gym.spaces.Box(-big, big, shape=(approx_model.nx,), dtype=np.float64)
        x, u = ca.SX.sym("x", approx_model.nx), ca.SX.sym("u", approx_model.nu)
        self._cost = NumpyCall(ca.Function("l", [x, u], [ca.densify(task.stage_cost(x, u))]))
        self.state: Array = np.zeros(approx_model.nx)

    def plant_step(self, x: Array, u: Array) -> Array:
        """The true next state from ``x`` under the (clipped) input ``u``."""
        raise NotImplementedError

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        x0 = None if options is None else options.get("initial_state")
        if x0 is None:
            self.state = self.np_random.uniform(self.task.array("x0_lb"), self.task.array("x0_ub"))
        else:
            x0 = np.asarray(x0, dtype=np.float64)
            if x0.shape != (self.approx_model.nx,) or not np.isfinite(x0).all():
                raise InvalidArgumentError(
                    f"options['initial_state'] must be {self.approx_model.nx} finite floats, got {x0!r}"
                )
            self.state = x0.copy()
        return self.state.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), self.action_space.low, self.action_space.high)
        reward = -float(self._cost(self.state, u)[0])
        self.state = self.plant_step(self.state, u)
        return self.state.copy(), reward, False, False, {}
