"""Continuous-force cart pole with the paper's three disturbance scenarios (Sec. IV-A).

The physics are gymnasium's ``CartPole-v1`` (Euler, tau = 0.02 s) with a continuous
force in [-10, 10] N. The plant adds a disturbance to the state after each Euler
step; the approximate model (:class:`CartPoleModel`, ``env.unwrapped.approx_model``)
is the undisturbed physics with a full additive disturbance ``x_next = f(x, u) + w``,
``w`` in R^4, whose set W the litmus test identifies from data.

The plant is written separately in numpy, as a real system would be: it agrees with
the model to floating-point round-off, not bit for bit.
"""

from __future__ import annotations

from typing import Literal

import casadi as ca
import numpy as np

from gym_litmus.model import ControlTask, Model, QuadraticCost, lqr_terminal_cost
from gym_litmus.type_aliases import Array, Symbolic
from gym_litmus_envs._base import ModelEnv

__all__ = ["CartPoleEnv", "CartPoleModel", "SCENARIOS", "cartpole_task"]

Scenario = Literal["velocity-noise", "state-noise", "constant-bias", "none"]
SCENARIOS: tuple[str, ...] = ("velocity-noise", "state-noise", "constant-bias")

GRAVITY, MASS_CART, MASS_POLE, HALF_LENGTH, TAU, FORCE_MAX = 9.8, 1.0, 0.1, 0.5, 0.02, 10.0
TOTAL_MASS = MASS_CART + MASS_POLE
POLEMASS_LENGTH = MASS_POLE * HALF_LENGTH
X0_LB = (-0.3, -0.2, -0.2, -0.2)
X0_UB = (0.3, 0.2, 0.2, 0.2)
#: Stage-cost weights (ours; the paper does not publish its tuned MPC cost).
Q_WEIGHTS = (1.0, 0.1, 1.0, 0.1)
R_WEIGHT = 0.01


class CartPoleModel(Model):
    """Nominal cart-pole physics with an additive disturbance on all four states."""

    nx, nu, nw, dt = 4, 1, 4, TAU
    disturbance_matrix = np.eye(4)

    def __init__(self) -> None:
        self.task = cartpole_task(self)

    def f(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        s, v, th, om = x[0], x[1], x[2], x[3]
        force = u[0]
        sin, cos = ca.sin(th), ca.cos(th)
        temp = (force + POLEMASS_LENGTH * om**2 * sin) / TOTAL_MASS
        th_acc = (GRAVITY * sin - cos * temp) / (HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * cos**2 / TOTAL_MASS))
        x_acc = temp - POLEMASS_LENGTH * th_acc * cos / TOTAL_MASS
        return ca.vertcat(s + TAU * v, v + TAU * x_acc, th + TAU * om, om + TAU * th_acc) + w

    def __reduce__(self) -> tuple[type, tuple[()]]:
        return (CartPoleModel, ())


def cartpole_task(model: Model | None = None, horizon: int = 20, n_steps: int = 200) -> ControlTask:
    """The cart-pole regulation task: quadratic cost, LQR terminal cost, X0 of the paper."""
    model = CartPoleModel() if model is None else model
    Q, R = np.diag(Q_WEIGHTS), np.array([[R_WEIGHT]])
    return ControlTask(
        u_lb=(-FORCE_MAX,),
        u_ub=(FORCE_MAX,),
        x0_lb=X0_LB,
        x0_ub=X0_UB,
        stage_cost=QuadraticCost.from_arrays(Q, R),
        terminal_cost=lqr_terminal_cost(model, Q, R),
        horizon=horizon,
        n_steps=n_steps,
    )


class CartPoleEnv(ModelEnv):
    """Cart pole with a continuous force and a disturbance scenario.

    Observation: the state ``[s, v, theta, omega]``. Action: force in N,
    ``Box(-10, 10, (1,))``. Reward: minus the task's stage cost. The registered env
    truncates episodes at 200 steps.

    Args:
        scenario: ``"velocity-noise"`` (uniform on v in [-0.01, 0.01]), ``"state-noise"``
            (uniform on all states in [-0.002, 0.002]^4), ``"constant-bias"``
            (+0.005 rad/s on omega every step) or ``"none"``.
        render_mode: ``None`` or ``"rgb_array"``.

    ``reset(options={"initial_state": x0})`` starts from ``x0``; otherwise the initial
    state is drawn uniformly from X0 = [-0.3, 0.3] x [-0.2, 0.2]^3.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / TAU))}

    def __init__(self, scenario: Scenario = "velocity-noise", render_mode: str | None = None) -> None:
        if scenario not in (*SCENARIOS, "none"):
            raise ValueError(f"scenario must be one of {(*SCENARIOS, 'none')}, got {scenario!r}")
        super().__init__(CartPoleModel(), render_mode)
        self.scenario = scenario

    def _disturbance(self) -> Array:
        if self.scenario == "velocity-noise":
            return np.array([0.0, self.np_random.uniform(-0.01, 0.01), 0.0, 0.0])
        if self.scenario == "state-noise":
            return self.np_random.uniform(-0.002, 0.002, size=4)
        if self.scenario == "constant-bias":
            return np.array([0.0, 0.0, 0.0, 0.005])
        return np.zeros(4)

    def plant_step(self, x: Array, u: Array) -> Array:
        s, v, th, om = x
        force = u[0]
        sin, cos = np.sin(th), np.cos(th)
        temp = (force + POLEMASS_LENGTH * om**2 * sin) / TOTAL_MASS
        th_acc = (GRAVITY * sin - cos * temp) / (HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * cos**2 / TOTAL_MASS))
        x_acc = temp - POLEMASS_LENGTH * th_acc * cos / TOTAL_MASS
        return np.array([s + TAU * v, v + TAU * x_acc, th + TAU * om, om + TAU * th_acc]) + self._disturbance()

    def render(self) -> np.ndarray | None:
        """An RGB frame (``render_mode="rgb_array"``): the track, the cart and the pole."""
        if self.render_mode != "rgb_array":
            return None
        h, w, scale = 200, 400, 400 / 4.8  # pixels per metre over a 4.8 m track
        img = np.full((h, w, 3), 255, dtype=np.uint8)
        img[150, :] = 0
        cx = int(np.clip(w / 2 + self.state[0] * scale, 0, w - 1))
        img[140:160, max(cx - 20, 0) : cx + 20] = (60, 60, 60)
        t = np.linspace(0.0, 2 * HALF_LENGTH * scale, 200)
        px = np.clip((cx + t * np.sin(self.state[2])).astype(int), 0, w - 1)
        py = np.clip((140 - t * np.cos(self.state[2])).astype(int), 0, h - 1)
        img[py, px] = (200, 80, 40)
        return img
