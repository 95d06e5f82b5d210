"""The litmus test on gymnasium's MuJoCo ``InvertedPendulum-v5`` with a model you write yourself.

The env has no model of its own, so this example writes the one a user plausibly would:
the textbook cart-pole ODE with the masses, pole length, motor gear and gravity read from
``env.unwrapped.model``, the pole taken as a uniform rod (J = m L^2 / 3 about the hinge,
centre of mass at L / 2), the joint damping forgotten, and one RK4 step per 0.04 s
action. MuJoCo's pole is a capsule (J = 0.640 against the rod's 0.602) and both joints
have damping 1.0, so the model is a few per cent off, deterministically. An additive
disturbance ``w`` on all four states stands for that error.

``InvertedPendulum-v5`` ignores ``reset(options={"initial_state": x0})``; gym_litmus
finds that out and starts each episode in X0 with MuJoCo's ``set_state(qpos, qvel)``
(``report.reset_method == "mujoco-set_state"``).

A second run with the correct model (the capsule's inertia and the damping, both from
``env.unwrapped.model``) shows the contrast.

    python examples/inverted_pendulum.py            # 30 trajectories per model, kappa to 0.001
    python examples/inverted_pendulum.py --quick    # tiny settings, seconds
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import gymnasium as gym
import mujoco
import numpy as np
from _args import parse_args, quick_check

import gym_litmus

ENV_ID = "InvertedPendulum-v5"
#: Initial states: well inside the env's termination limit |theta| <= 0.2.
X0_UB = (0.1, 0.05, 0.05, 0.05)
#: Stage-cost weights on [x, theta, xdot, thetadot] and on u (ours).
Q_WEIGHTS = (1.0, 10.0, 0.1, 0.1)
R_WEIGHT = 0.1


@dataclass(frozen=True)
class CartPoleODE:
    """Cart-pole ODE ``xdot = ode(x, u, w)`` on ``x = [x, theta, xdot, thetadot]`` (MuJoCo's qpos, qvel).

    theta > 0 leans the pole towards +x; the cart force is ``gear * u``. A dataclass so
    that the model pickles into worker processes.

        (M + m) xdd + m l cos(th) thdd - m l sin(th) thd^2 = gear u - d_x xd
        m l cos(th) xdd + J thdd - m g l sin(th)           = -d_th thd
    """

    cart_mass: float
    pole_mass: float
    com: float  # hinge to the pole's centre of mass
    inertia: float  # the pole's inertia about the hinge
    damping_cart: float
    damping_hinge: float
    gear: float
    gravity: float

    def __call__(self, x, u, w):
        th, v, om = x[1], x[2], x[3]
        sin, cos = ca.sin(th), ca.cos(th)
        ml = self.pole_mass * self.com
        a11, a12, a22 = self.cart_mass + self.pole_mass, ml * cos, self.inertia
        b1 = self.gear * u[0] - self.damping_cart * v + ml * sin * om**2
        b2 = ml * self.gravity * sin - self.damping_hinge * om
        det = a11 * a22 - a12**2
        return ca.vertcat(v, om, (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det)


class InvertedPendulumModel(gym_litmus.Model):
    """One RK4 step of a :class:`CartPoleODE` per action, plus an additive ``w`` on all four states."""

    nx, nu, nw = 4, 1, 4
    disturbance_matrix = np.eye(4)

    def __init__(self, ode: CartPoleODE, dt: float) -> None:
        self.ode, self.dt = ode, float(dt)
        self._step = gym_litmus.discretize(ode, self.dt, "rk4")
        self.task = pendulum_task(self)

    def f(self, x, u, w):
        return self._step(x, u, w) + w


def pendulum_task(model: gym_litmus.Model, horizon: int = 20, n_steps: int = 100) -> gym_litmus.ControlTask:
    """Regulate to upright at the origin from a small X0 box, |u| <= 3, 4 s episodes.

    No state bounds: from this X0 the MPC keeps |theta| far below the env's 0.2 limit
    (the example checks that no episode ended early), and hard bounds would only make
    the QPs general ones.
    """
    Q, R = np.diag(Q_WEIGHTS), np.array([[R_WEIGHT]])
    return gym_litmus.ControlTask(
        u_lb=(-3.0,),
        u_ub=(3.0,),
        x0_lb=tuple(-b for b in X0_UB),
        x0_ub=X0_UB,
        stage_cost=gym_litmus.QuadraticCost.from_arrays(Q, R),
        terminal_cost=gym_litmus.lqr_terminal_cost(model, Q, R),
        horizon=horizon,
        n_steps=n_steps,
    )


def _physics(env: gym.Env) -> dict[str, float]:
    """What a user reads off the MuJoCo model without thinking about the pole's shape."""
    mj = env.unwrapped.model
    cart, pole = mj.body("cart").id, mj.body("pole").id
    half_length = float(mj.geom("cpole").size[1])  # the capsule's half-length: L = 0.6
    return {
        "cart_mass": float(mj.body_mass[cart]),
        "pole_mass": float(mj.body_mass[pole]),
        "length": 2 * half_length,
        "gear": float(mj.actuator_gear[0, 0]),
        "gravity": float(-mj.opt.gravity[2]),
    }


def user_model(env: gym.Env) -> InvertedPendulumModel:
    """The plausible model: uniform-rod pole, no joint damping, one RK4 step per action."""
    p = _physics(env)
    ode = CartPoleODE(
        cart_mass=p["cart_mass"],
        pole_mass=p["pole_mass"],
        com=p["length"] / 2,
        inertia=p["pole_mass"] * p["length"] ** 2 / 3,
        damping_cart=0.0,
        damping_hinge=0.0,
        gear=p["gear"],
        gravity=p["gravity"],
    )
    return InvertedPendulumModel(ode, env.unwrapped.dt)


def correct_model(env: gym.Env) -> InvertedPendulumModel:
    """The capsule's inertia about the hinge and the joints' damping, from the MuJoCo model."""
    p, mj = _physics(env), env.unwrapped.model
    pole = mj.body("pole").id
    com = np.asarray(mj.body_ipos[pole], float)  # (0.0005, 0, 0.3) in the pole frame
    rmat = np.zeros(9)
    mujoco.mju_quat2Mat(rmat, mj.body_iquat[pole])  # the principal axes of the inertia
    rmat = rmat.reshape(3, 3)
    i_yy = float((rmat @ np.diag(mj.body_inertia[pole]) @ rmat.T)[1, 1])
    slider, hinge = mj.joint("slider").dofadr[0], mj.joint("hinge").dofadr[0]
    ode = CartPoleODE(
        cart_mass=p["cart_mass"],
        pole_mass=p["pole_mass"],
        com=float(com[2]),
        inertia=i_yy + p["pole_mass"] * float(com @ com),
        damping_cart=float(mj.dof_damping[slider]),
        damping_hinge=float(mj.dof_damping[hinge]),
        gear=p["gear"],
        gravity=p["gravity"],
    )
    return InvertedPendulumModel(ode, env.unwrapped.dt)


def plausibility(report: gym_litmus.LitmusReport, name: str) -> str:
    """One line: is the verdict what the physics of the model error leads one to expect?

    The user model's error is deterministic (pole inertia 6 % low, damping 1.0 left
    out): a smooth function of (x, u), so its residuals are learnable, and a corrected
    model removes it. The kappa loops instead draw ``w`` i.i.d. from the box W at every
    step, i.e. noise as large as the worst one-step error seen anywhere in the data
    (the big inputs of the first steps), which overstates an error that is small near
    the upright, where the closed loop spends its time. Measured separately on the
    plant (20 episodes from X0, no exploration noise): this model's MPC costs about 5 %
    more than an MPC with MuJoCo-exact physics, far below a kappa of 0.1.
    """
    k, lr = report.knowledge, report.learnability
    ci = f"kappa {k.kappa:.3f} (95% CI [{k.ci_low:.3f}, {k.ci_high:.3f}])"
    if name == "user":
        if report.verdict == "model-based-sufficient":
            return (
                f"plausible? yes: {ci}; a 6 % inertia error and missing joint damping cost the MPC little, and "
                f"the residual is learnable (rho {lr.rho:.3f} vs null {lr.rho_null:.3f}) but hardly worth learning"
            )
        return (
            f"plausible? no ({report.verdict}): the residual is deterministic, hence learnable (rho {lr.rho:.3f} "
            f"vs null {lr.rho_null:.3f}), but {ci} comes from drawing w i.i.d. from a W as wide as the worst "
            "one-step error; an MPC with the exact physics gains only ~5 % on the plant, and fixing J and the "
            "damping (system identification, not RL) removes the error: see the correct model below"
        )
    if report.verdict == "model-based-sufficient":
        return (
            f"plausible? yes: with the capsule's inertia and the damping the one-step error is ~1e-3 of the "
            f"step, W is tiny (what is left is the pole's 0.5 mm centre-of-mass offset) and {ci}"
        )
    return f"plausible? no ({report.verdict}): the correct model should leave little to gain, yet {ci}"


@dataclass
class Args:
    """InvertedPendulum-v5 litmus test with a hand-written cart-pole model."""

    seed: int = 0
    n_trajectories: int = 30
    quick: bool = False
    out: str = "litmus-reports/inverted_pendulum"
    contrast: bool = True  # also run the correct model


def main(args: Args) -> None:
    Path(args.out).mkdir(parents=True, exist_ok=True)
    env = gym.make(ENV_ID)
    runs = {"user": user_model(env)}
    if args.contrast:
        runs["correct"] = correct_model(env)
    for name, model in runs.items():
        print(f"== {name} model: {model.ode}")
        print(gym_litmus.check_model(env, model))
        task, execution = model.task, gym_litmus.ExecutionOptions()
        options = gym_litmus.CheckOptions.of(n_trajectories=args.n_trajectories)
        if args.quick:
            task, options, execution = quick_check(task, options)
            warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
        t0 = time.perf_counter()
        # For the correct model, the sanity check may warn that the kappa loops cost ~10x less per
        # step than the real env: the env's episodes were collected with exploration noise, which
        # then dominates their cost; with exploration_noise=0 the two agree to ~10 %.
        report = gym_litmus.check(env, model, task=task, seed=args.seed, options=options, execution=execution)
        print(report)
        n_steps = task.n_steps
        early = report.n_trajectories * n_steps - report.n_samples
        print(f"  episodes ended early (|theta| > 0.2): {'none' if early == 0 else f'{early} steps missing'}")
        print(f"  {plausibility(report, name)}")
        print(f"  wall time {time.perf_counter() - t0:.1f} s\n")
        (
            Path(args.out) / ("inverted_pendulum.json" if name == "user" else f"inverted_pendulum_{name}.json")
        ).write_text(report.to_json())
    print(f"reports saved in {args.out}/")


if __name__ == "__main__":
    main(parse_args(Args))
