"""The litmus test on gymnasium's MuJoCo ``InvertedDoublePendulum-v5`` with a model you write yourself.

The env has no model of its own, so this example writes the one a user plausibly would
from ``env.unwrapped.model``: the Lagrangian dynamics of a cart with two hinged poles on
the state ``x = [cart x, hinge q1, hinge2 q2, xdot, q1dot, q2dot]`` (MuJoCo's qpos, qvel;
q2 is the second pole's angle relative to the first, as MuJoCo's hinge2 measures it),
a cart force ``gear * u`` with ``u`` in the actuator's ctrlrange, and one RK4 step per
0.05 s action (``env.unwrapped.dt`` = timestep 0.01 * frame_skip 5). Masses
(``body_mass``), centres of mass (``body_ipos``: 0.3 m from each hinge) and the first
pole's length (the ``cpole`` capsule's half-length 0.3, so 0.6 m to the second hinge)
come from the MuJoCo model. What the model leaves out, as a user reading the XML for
lengths and masses plausibly would:

- the poles' inertias are taken as uniform rods of their 0.6 m length
  (``m L^2 / 12 = 0.126`` about the centre of mass) where MuJoCo's capsules, caps and
  radius included, have ``body_inertia`` 0.155: each pole's inertia about its own hinge
  is 5.4 % low (0.504 against 0.533 kg m^2);
- the joint damping (0.05 on all three joints, the XML's default class) is forgotten;
- the slider's joint limit (|x| <= 1 m, a constraint force in MuJoCo) and gravity's
  1e-5 m/s^2 x-component are not modelled;
- MuJoCo integrates five RK4 steps of 0.01 s per action, the model one of 0.05 s.

So the model is a few per cent off, deterministically: ``check_model``'s one-step RMS
error on the pole velocities is 5 % (q1dot) and 11 % (q2dot) of their change per step,
0.3-3 % on the other states. The ODE itself is exact: with ``body_inertia`` and the
damping it gives MuJoCo's accelerations to 1e-5 (gravity's x-part), and five RK4 steps
predict MuJoCo's step to 1e-6 (``correct_model``). An additive disturbance ``w`` on all
six states stands for the user model's error.

The env's observation is not the state: it is ``[x, sin q1, sin q2, cos q1, cos q2,
clip(qvel, -10, 10), clip(qfrc_constraint[0], -10, 10)]`` (9 numbers), so
:func:`double_pendulum_state` recovers the state from it (the angles by ``atan2``; the
velocities stay far inside the clip near the upright). The env ignores
``reset(options={"initial_state": x0})``; gym_litmus starts each episode in X0 with
MuJoCo's ``set_state(qpos, qvel)`` (``report.reset_method == "mujoco-set_state"``).

``--contrast`` also runs the correct model (``body_inertia``, the damping, five RK4 steps).

    python examples/inverted_double_pendulum.py            # the default check
    python examples/inverted_double_pendulum.py --quick    # tiny settings, seconds
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import gymnasium as gym
import numpy as np
from _args import parse_args, quick_check

import gym_litmus

ENV_ID = "InvertedDoublePendulum-v5"
#: Initial states: the env ends an episode when the tip's height drops to 1 m (1.2 m
#: upright), e.g. at |q1| ~ 0.59 with q2 = 0; this box keeps the tip above 1.19 m.
X0_UB = (0.1, 0.05, 0.05, 0.05, 0.05, 0.05)
#: Stage-cost weights on [x, q1, q2, xdot, q1dot, q2dot] and on u (ours).
Q_WEIGHTS = (1.0, 10.0, 10.0, 0.1, 0.1, 0.1)
R_WEIGHT = 0.1


@dataclass(frozen=True)
class DoublePendulumODE:
    """``xdot = ode(x, u, w)`` of a cart with two hinged poles, ``x = [x, q1, q2, xd, q1d, q2d]``.

    Absolute pole angles ``t1 = q1``, ``t2 = q1 + q2`` from the upright, > 0 leaning
    towards +x. With ``a = m1 c1 + m2 L1``, ``b = m2 c2``, ``h = m2 L1 c2``,
    ``J1 = I1 + m1 c1^2 + m2 L1^2``, ``J2 = I2 + m2 c2^2`` (``I`` about each pole's centre of
    mass), the Lagrangian gives ``M(t) tdd = r`` in the absolute coordinates:

        M = [[M0 + m1 + m2, a cos t1,        b cos t2       ],
             [a cos t1,     J1,              h cos(t1 - t2) ],
             [b cos t2,     h cos(t1 - t2),  J2             ]]
        r = [a sin t1 t1d^2 + b sin t2 t2d^2,
             a g sin t1 - h sin(t1 - t2) t2d^2,
             b g sin t2 + h sin(t1 - t2) t1d^2]

    and with ``t = T q`` (``T`` maps the relative hinge angles to absolute ones), the
    joints' equations ``T' M T qdd = T' r + [gear u, 0, 0] - damping * qd``. A dataclass
    so that the model pickles into worker processes.
    """

    cart_mass: float
    masses: tuple[float, float]
    length: float  # hinge to hinge, L1
    coms: tuple[float, float]  # hinge to each pole's centre of mass
    inertias: tuple[float, float]  # about each pole's centre of mass, the hinge axis
    damping: tuple[float, float, float]  # slider, hinge, hinge2
    gear: float
    gravity: float

    def __call__(self, x, u, w):
        (m1, m2), (c1, c2), (i1, i2), L1, g = self.masses, self.coms, self.inertias, self.length, self.gravity
        t1, t2 = x[1], x[1] + x[2]
        v, w1 = x[3], x[4]
        w2 = x[4] + x[5]
        a, b, h = m1 * c1 + m2 * L1, m2 * c2, m2 * L1 * c2
        j1, j2 = i1 + m1 * c1**2 + m2 * L1**2, i2 + m2 * c2**2
        c1t, c2t, s1, s2 = ca.cos(t1), ca.cos(t2), ca.sin(t1), ca.sin(t2)
        c12, s12 = ca.cos(t1 - t2), ca.sin(t1 - t2)
        m00 = self.cart_mass + m1 + m2
        # T' M T in the joints' coordinates (x, q1, q2), T = [[1,0,0],[0,1,0],[0,1,1]]
        mq = ca.vertcat(
            ca.horzcat(m00, a * c1t + b * c2t, b * c2t),
            ca.horzcat(a * c1t + b * c2t, j1 + 2 * h * c12 + j2, h * c12 + j2),
            ca.horzcat(b * c2t, h * c12 + j2, j2),
        )
        r0 = a * s1 * w1**2 + b * s2 * w2**2
        r1 = a * g * s1 - h * s12 * w2**2
        r2 = b * g * s2 + h * s12 * w1**2
        d0, d1, d2 = self.damping
        rhs = ca.vertcat(
            r0 + self.gear * u[0] - d0 * v,
            r1 + r2 - d1 * x[4],
            r2 - d2 * x[5],
        )
        return ca.vertcat(x[3], x[4], x[5], ca.solve(mq, rhs))


class DoublePendulumModel(gym_litmus.Model):
    """RK4 of a :class:`DoublePendulumODE` per action, plus an additive ``w`` on all six states."""

    nx, nu, nw = 6, 1, 6
    disturbance_matrix = np.eye(6)
    angle_states = (1, 2)
    state_names = ("x", "q1", "q2", "xdot", "q1dot", "q2dot")
    state_units = ("m", "rad", "rad", "m/s", "rad/s", "rad/s")
    input_names, input_units = ("u",), ("",)  # the force is gear * u, in N

    def __init__(self, ode: DoublePendulumODE, dt: float, u_bounds: tuple[float, float], substeps: int = 1) -> None:
        self.ode, self.dt, self.substeps = ode, float(dt), substeps
        self._step = gym_litmus.discretize(ode, self.dt, "rk4", substeps)
        self.task = double_pendulum_task(self, u_bounds)

    def f(self, x, u, w):
        return self._step(x, u, w) + w


def double_pendulum_task(
    model: gym_litmus.Model, u_bounds: tuple[float, float], horizon: int = 20, n_steps: int = 200
) -> gym_litmus.ControlTask:
    """Regulate both poles upright with the cart at 0 from a small X0 box, u in the ctrlrange, 10 s episodes.

    No state bounds: from this X0 the MPC keeps the tip far above the env's 1 m limit
    (the example prints whether any collected episode ended early), and hard bounds
    would only make the QPs general ones. The angles are not wrapped: a kappa loop on the
    model that a wide W topples is charged for every turn (the env would have ended it).
    """
    Q, R = np.diag(Q_WEIGHTS), np.array([[R_WEIGHT]])
    return gym_litmus.ControlTask(
        u_lb=(u_bounds[0],),
        u_ub=(u_bounds[1],),
        x0_lb=tuple(-b for b in X0_UB),
        x0_ub=X0_UB,
        stage_cost=gym_litmus.QuadraticCost.from_arrays(Q, R),
        terminal_cost=gym_litmus.lqr_terminal_cost(model, Q, R),
        horizon=horizon,
        n_steps=n_steps,
    )


def double_pendulum_state(obs):
    """The env's observation [x, sin q1, sin q2, cos q1, cos q2, qvel (3), qfrc] -> [qpos, qvel]."""
    obs = np.asarray(obs, dtype=np.float64)
    return np.array([obs[0], np.arctan2(obs[1], obs[3]), np.arctan2(obs[2], obs[4]), obs[5], obs[6], obs[7]])


def _physics(env: gym.Env) -> dict:
    """What a user reads off the MuJoCo model: masses, centres of mass, lengths, gear, ctrlrange."""
    mj = env.unwrapped.model
    cart, pole, pole2 = (mj.body(n).id for n in ("cart", "pole", "pole2"))
    return {
        "cart_mass": float(mj.body_mass[cart]),
        "masses": (float(mj.body_mass[pole]), float(mj.body_mass[pole2])),
        "length": 2 * float(mj.geom("cpole").size[1]),  # the capsule's half-length 0.3: L1 = 0.6
        "coms": (float(mj.body_ipos[pole][2]), float(mj.body_ipos[pole2][2])),  # 0.3 along each pole
        "gear": float(mj.actuator_gear[0, 0]),
        "gravity": float(-mj.opt.gravity[2]),
        "u_bounds": (float(mj.actuator_ctrlrange[0, 0]), float(mj.actuator_ctrlrange[0, 1])),
    }


def user_model(env: gym.Env) -> DoublePendulumModel:
    """The plausible model: uniform-rod poles, no joint damping, one RK4 step per action."""
    p = _physics(env)
    lengths = (2 * float(env.unwrapped.model.geom(g).size[1]) for g in ("cpole", "cpole2"))
    rod = tuple(m * L**2 / 12 for m, L in zip(p["masses"], lengths, strict=True))  # about the centre of mass
    ode = DoublePendulumODE(
        cart_mass=p["cart_mass"],
        masses=p["masses"],
        length=p["length"],
        coms=p["coms"],
        inertias=rod,
        damping=(0.0, 0.0, 0.0),
        gear=p["gear"],
        gravity=p["gravity"],
    )
    return DoublePendulumModel(ode, env.unwrapped.dt, p["u_bounds"])


def correct_model(env: gym.Env) -> DoublePendulumModel:
    """The capsules' inertias (``body_inertia``: the poles' principal axes are the body's), the damping, 5 RK4 steps."""
    p, mj = _physics(env), env.unwrapped.model
    pole, pole2 = mj.body("pole").id, mj.body("pole2").id
    ode = DoublePendulumODE(
        cart_mass=p["cart_mass"],
        masses=p["masses"],
        length=p["length"],
        coms=p["coms"],
        inertias=(float(mj.body_inertia[pole][1]), float(mj.body_inertia[pole2][1])),
        damping=tuple(float(d) for d in mj.dof_damping),
        gear=p["gear"],
        gravity=p["gravity"],
    )
    return DoublePendulumModel(ode, env.unwrapped.dt, p["u_bounds"], substeps=env.unwrapped.frame_skip)


def solver_stats(report: gym_litmus.LitmusReport) -> dict:
    """Each closed-loop stage's solver counts (``None`` where the stage did not run)."""
    keys = ("n_solves", "n_retried", "n_failed", "n_flagged", "n_rerun", "n_general_qp", "median_solve_ms")
    out = {}
    for stage in ("knowledge", "irreducible", "learnable", "plant"):
        part = getattr(report, stage, None)
        solver = getattr(part, "solver", None) if part is not None else None
        out[stage] = None if solver is None else {k: getattr(solver, k, None) for k in keys}
    return out


@dataclass
class Args:
    """InvertedDoublePendulum-v5 litmus test with a hand-written double-pendulum model."""

    seed: int = 0
    quick: bool = False
    out: str = "litmus-reports/inverted_double_pendulum"
    contrast: bool = False  # also run the correct model


def main(args: Args) -> None:
    Path(args.out).mkdir(parents=True, exist_ok=True)
    env = gym.make(ENV_ID)
    runs = {"user": user_model(env)}
    if args.contrast:
        runs["correct"] = correct_model(env)
    for name, model in runs.items():
        print(f"== {name} model: {model.ode}")
        print(gym_litmus.check_model(env, model, state_fn=double_pendulum_state))
        task, options, execution = model.task, gym_litmus.CheckOptions(), gym_litmus.ExecutionOptions()
        if args.quick:
            task, options, execution = quick_check(task, options, n_steps=40)
            options = options.replace(n_plant_episodes=4)
            # no C compiles: a smoke test's short episodes would compile loops a real run does not use,
            # and on a fresh cache they would not be ready before the test ends (same results on the VM)
            execution = dataclasses.replace(execution, jit=False)
            warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
        t0 = time.perf_counter()
        report = gym_litmus.check(
            env, model, task=task, state_fn=double_pendulum_state, seed=args.seed, options=options, execution=execution
        )
        wall = time.perf_counter() - t0
        print(report)
        early = report.n_trajectories * task.n_steps - report.n_samples
        print(f"  episodes ended early (tip below 1 m): {'none' if early == 0 else f'{early} steps missing'}")
        for stage, stats in solver_stats(report).items():
            print(f"  solver {stage}: {stats}")
        print(f"  check wall time {wall:.1f} s\n")
        suffix = "" if name == "user" else f"_{name}"
        (Path(args.out) / f"inverted_double_pendulum{suffix}.json").write_text(report.to_json())
    print(f"reports saved in {args.out}/")


if __name__ == "__main__":
    main(parse_args(Args))
