"""Planar (2D) quadrotor of safe-control-gym with a ground effect the model omits (paper Sec. IV-C).

State ``[x, xdot, z, zdot, theta, thetadot]``, input the two rotor thrusts
``T1, T2 in [0.0563, 0.2967] N``; m = 0.027 kg, I_yy = 1.4e-5 kg m^2, arm L = 0.0397 m,
g = 9.8, controlled at 50 Hz (one RK4 step per sample):

    xddot     = sin(theta) (T1 + T2) / m
    zddot     = cos(theta) (T1 + T2) / m - g
    thetaddot = L (T2 - T1) / (I_yy sqrt(2))

The plant adds the ground effect to each rotor, ``T_i (1 + C (R_p / (4 h_i))^2)`` with
C = 11.37, R_p = 0.0231 m and rotor heights ``h_{1,2} = z -/+ (L / sqrt 2) sin(theta)``
clipped at 0.0378 m. At the standard hover height z = 1 m that is below 0.1 % of the
thrust; near the ground (z = 0.05-0.1 m) it is 4-15 %. The approximate model omits it
and has an additive disturbance on all six states.

Scenarios: ``"standard"`` hovers at z = 1 m, ``"near-ground"`` at z = 0.075 m.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import casadi as ca
import numpy as np

from gym_litmus.errors import InvalidArgumentError
from gym_litmus.model.approx import ControlTask, Model, QuadraticCost, discretize, lqr_terminal_cost
from gym_litmus.type_aliases import Array, Symbolic
from gym_litmus_envs._base import ModelEnv

__all__ = ["Quadrotor2DEnv", "Quadrotor2DModel", "SCENARIOS", "HOVER_HEIGHT", "ground_effect_gain"]

MASS, I_YY, ARM, GRAVITY, DT = 0.027, 1.4e-5, 0.0397, 9.8, 0.02
T_MIN, T_MAX = 0.0563, 0.2967
C_GE, R_PROP, H_MIN = 11.37, 0.0231, 0.0378
HOVER_THRUST = MASS * GRAVITY / 2
Q_DIAG, R_DIAG = (5.0, 0.1, 5.0, 0.1, 0.1, 0.1), (0.1, 0.1)
Scenario = Literal["standard", "near-ground"]
SCENARIOS: tuple[str, ...] = ("standard", "near-ground")
HOVER_HEIGHT = {"standard": 1.0, "near-ground": 0.075}
X0_HALF_WIDTH = {"standard": 0.2, "near-ground": 0.025}


def ground_effect_gain(h: Array) -> Array:
    """Thrust multiplier ``1 + C (R_p / (4 h))^2`` at rotor height ``h`` (clipped at 0.0378 m)."""
    h = np.maximum(h, H_MIN)
    return 1.0 + C_GE * (R_PROP / (4.0 * h)) ** 2


def quadrotor_ode(ground_effect: bool, sin: Callable[[Any], Any], cos: Callable, stack: Callable) -> Callable:
    """Right-hand side, with or without the ground effect, with numpy or CasADi functions."""

    def ode(x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        z, theta = x[2], x[4]
        t1, t2 = u[0], u[1]
        if ground_effect:  # plant only; numpy
            offset = ARM / np.sqrt(2.0) * np.sin(theta)
            t1, t2 = t1 * ground_effect_gain(z - offset), t2 * ground_effect_gain(z + offset)
        thrust = t1 + t2
        return stack(
            x[1],
            sin(theta) * thrust / MASS,
            x[3],
            cos(theta) * thrust / MASS - GRAVITY,
            x[5],
            ARM * (t2 - t1) / (I_YY * np.sqrt(2.0)),
        )

    return ode


class Quadrotor2DModel(Model):
    """The approximate quadrotor: no ground effect, additive w on all six states."""

    state_names = ("x", "xdot", "z", "zdot", "theta", "thetadot")
    state_units = ("m", "m/s", "m", "m/s", "rad", "rad/s")
    input_names = ("T1", "T2")
    input_units = ("N", "N")

    nx, nu, nw, dt = 6, 2, 6, DT
    disturbance_matrix = np.eye(6)

    def __init__(self, scenario: Scenario = "standard") -> None:
        self.scenario = scenario
        self._step = discretize(quadrotor_ode(False, ca.sin, ca.cos, ca.vertcat), DT, "rk4")
        self.task = quadrotor_task(self, HOVER_HEIGHT[scenario], X0_HALF_WIDTH[scenario])

    def f(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        return self._step(x, u, 0) + w

    def __reduce__(self) -> tuple[type, tuple[str]]:
        return (Quadrotor2DModel, (self.scenario,))


def quadrotor_task(
    model: Model, height: float, half_width: float, horizon: int = 20, n_steps: int = 150
) -> ControlTask:
    """Hover at ``(0, height)``: safe-control-gym's quadratic cost around hover thrust."""
    x_ref = np.array([0.0, 0.0, height, 0.0, 0.0, 0.0])
    u_ref = np.full(2, HOVER_THRUST)
    Q, R = np.diag(Q_DIAG), np.diag(R_DIAG)
    spread = np.array([half_width, 0.1, half_width, 0.1, 0.1, 0.1])
    return ControlTask(
        u_lb=(T_MIN, T_MIN),
        u_ub=(T_MAX, T_MAX),
        x0_lb=tuple(x_ref - spread),
        x0_ub=tuple(x_ref + spread),
        stage_cost=QuadraticCost.from_arrays(Q, R, x_ref=x_ref, u_ref=u_ref),
        terminal_cost=lqr_terminal_cost(model, Q, R, x_eq=x_ref, u_eq=u_ref),
        horizon=horizon,
        n_steps=n_steps,
    )


class Quadrotor2DEnv(ModelEnv):
    """The planar quadrotor with ground effect; ``approx_model`` omits it.

    Observation: the six states. Action: the two thrusts in N. Reward: minus the quadratic
    hover cost. 150 steps (3 s) per episode.

    Args:
        scenario: ``"standard"`` (hover at z = 1 m) or ``"near-ground"`` (z = 0.075 m).
        render_mode: Unused (``None``).
    """

    def __init__(self, scenario: Scenario = "standard", render_mode: str | None = None) -> None:
        if scenario not in SCENARIOS:
            raise InvalidArgumentError(f"scenario must be one of {SCENARIOS}, got {scenario!r}")
        super().__init__(Quadrotor2DModel(scenario), render_mode)
        self.scenario = scenario
        self._step = discretize(quadrotor_ode(True, np.sin, np.cos, lambda *c: np.array(c)), DT, "rk4")

    def plant_step(self, x: Array, u: Array) -> Array:
        return np.asarray(self._step(x, u, 0.0), dtype=np.float64)
