"""The litmus test on gymnasium's MuJoCo ``Reacher-v5`` with a model a newcomer wrote from the docs.

A helper session wrote this model from the documentation alone, as a new user would
(issue 23's trial): a two-link planar arm whose links are uniform rods of the capsules'
mass (density 1000, radius 0.01 m, length 0.1 m), the motors' gear 200 and the joints'
armature 1 kg m^2 from the XML's defaults, and one RK4 step per 0.02 s action. It leaves
out what a reader of the XML plausibly would: the joint damping (1 N m s/rad, the
XML's default class), the capsules' end caps, the fingertip's mass and the second
joint's limit. The armature dominates the links' inertia (about 1e-4), so the arm is two
nearly decoupled double integrators, and the forgotten damping is an error linear in
the joint velocities: learnable (rho near 1), and cheap for an MPC that replans at
50 Hz with full torque. The expected verdict, written before the first run:
``model-based-sufficient``.

The state is MuJoCo's ``qpos, qvel``: the two joint angles, the target's position, the
two joint velocities and the target's velocity (always 0), so that gym_litmus starts
each episode in X0 with MuJoCo's ``set_state``. The observation is not the state:
``[cos q, sin q, target, qvel, fingertip - target]``, so :func:`reacher_state` rebuilds
it. The target's velocity never varies in the data; the learnt correction standardised
it by a spread of 1e-12 before issue 21's fix, and the check took 44 minutes.

    python examples/reacher.py            # the default check
    python examples/reacher.py --quick    # tiny settings, seconds
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import gymnasium as gym
import numpy as np
from _args import parse_args, quick_check

import gym_litmus

ENV_ID = "Reacher-v5"
#: Each link: a capsule of radius 0.01 m and length 0.1 m at density 1000, as a rod.
LINK_MASS = 1000.0 * (np.pi * 0.01**2 * 0.1 + 4.0 / 3.0 * np.pi * 0.01**3)
LINK_LENGTH, TIP = 0.1, 0.11  # the fingertip body sits 0.11 m from the second joint
GEAR = 200.0


def arm_ode(x, u, damping: float, armature: float):
    """``xdot`` of the two-link arm on ``x = [q0, q1, target_x, target_y, v0, v1, vtx, vty]``."""
    q1, v0, v1 = x[1], x[4], x[5]
    m, lc, rod = LINK_MASS, LINK_LENGTH / 2, LINK_MASS * LINK_LENGTH**2 / 12
    c, s = ca.cos(q1), ca.sin(q1)
    m11 = 2 * rod + m * lc**2 + m * (LINK_LENGTH**2 + lc**2 + 2 * LINK_LENGTH * lc * c) + armature
    m12 = rod + m * (lc**2 + LINK_LENGTH * lc * c)
    m22 = rod + m * lc**2 + armature
    h = m * LINK_LENGTH * lc * s
    tau0 = GEAR * u[0] - damping * v0 + h * (2 * v0 * v1 + v1**2)
    tau1 = GEAR * u[1] - damping * v1 - h * v0**2
    det = m11 * m22 - m12 * m12
    return ca.vertcat(v0, v1, x[6], x[7], (m22 * tau0 - m12 * tau1) / det, (m11 * tau1 - m12 * tau0) / det, 0, 0)


def reacher_cost(x, u):
    """100 x the squared fingertip-to-target distance (m^2) plus |u|^2 (the env's reward: -|d| - |u|^2)."""
    q0, q1 = x[0], x[1]
    tip_x = LINK_LENGTH * ca.cos(q0) + TIP * ca.cos(q0 + q1)
    tip_y = LINK_LENGTH * ca.sin(q0) + TIP * ca.sin(q0 + q1)
    return 100.0 * ((tip_x - x[2]) ** 2 + (tip_y - x[3]) ** 2) + u[0] ** 2 + u[1] ** 2


TASK = gym_litmus.ControlTask(
    u_lb=(-1.0, -1.0),
    u_ub=(1.0, 1.0),
    x0_lb=(-0.1, -0.1, -0.14, -0.14, -0.005, -0.005, 0.0, 0.0),
    x0_ub=(0.1, 0.1, 0.14, 0.14, 0.005, 0.005, 0.0, 0.0),
    stage_cost=reacher_cost,
    horizon=20,
    n_steps=50,  # the env's own episode length
)


class ReacherModel(gym_litmus.Model):
    """The newcomer's model: the arm with ``damping`` (0: forgotten) and one RK4 step per action."""

    nx, nu, nw, dt = 8, 2, 8, 0.02
    disturbance_matrix = np.eye(8)  # w: additive on every state, for the model's error
    angle_states = (0, 1)
    state_names = ("q0", "q1", "target_x", "target_y", "v0", "v1", "vtx", "vty")
    state_units = ("rad", "rad", "m", "m", "rad/s", "rad/s", "m/s", "m/s")
    task = TASK

    def __init__(self, damping: float = 0.0, armature: float = 1.0) -> None:
        self.params = {"damping": damping, "armature": armature}

    def f(self, x, u, w):
        def ode(z):
            return arm_ode(z, u, self.params["damping"], self.params["armature"])

        k1 = ode(x)
        k2 = ode(x + self.dt / 2 * k1)
        k3 = ode(x + self.dt / 2 * k2)
        k4 = ode(x + self.dt * k3)
        return x + self.dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4) + w


def reacher_state(obs):
    """The model state of an observation ``[cos q, sin q, target, qvel, tip - target]`` (angles by atan2)."""
    obs = np.asarray(obs, dtype=float)
    return np.array([np.arctan2(obs[2], obs[0]), np.arctan2(obs[3], obs[1]), obs[4], obs[5], obs[6], obs[7], 0, 0])


@dataclass
class Args:
    """Reacher-v5 litmus test with a newcomer's two-link-arm model."""

    seed: int = 0
    quick: bool = False
    out: str = "litmus-reports/reacher"


def main(args: Args) -> None:
    Path(args.out).mkdir(parents=True, exist_ok=True)
    env = gym.make(ENV_ID)
    model = ReacherModel()
    print(gym_litmus.check_model(env, model, state_fn=reacher_state))
    task, options, execution = TASK, gym_litmus.CheckOptions(), gym_litmus.ExecutionOptions()
    if args.quick:
        task, options, execution = quick_check(TASK, options, n_steps=20)
        options = options.replace(n_plant_episodes=2)
        # no C compiles: a smoke test's short episodes would compile loops a real run does not use
        execution = dataclasses.replace(execution, jit=False)
    t0 = time.perf_counter()
    report = gym_litmus.check(
        env, model, task=task, state_fn=reacher_state, seed=args.seed, options=options, execution=execution
    )
    print(report)
    print(f"  check wall time {time.perf_counter() - t0:.1f} s")
    (Path(args.out) / "reacher.json").write_text(report.to_json())
    print(f"report saved in {args.out}/reacher.json")


if __name__ == "__main__":
    main(parse_args(Args))
