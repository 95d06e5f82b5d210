"""Do the verdicts hold? Each case's verdict against the ground truth measured on the real env.

For every case the expected answer was written down from the physics (``expected`` and
``why`` below); for the cases that earlier runs had already shown (the cart-pole
scenarios, the quadrotor, the gain error, the 2 N push, the MuJoCo pendulum, PointMaze)
it was not blind. The ground truth is measured on the real
env: the nominal MPC against an MPC that plans with the plant's true model, from the same
initial states and env seeds (``report.plant.true_gain``). Where a gradient-based MPC
cannot plan on the true model (a deadzone hides the effect of small forces), the truth is
the better of that MPC and a controller that compensates the known nonlinearity
(``Case.compensation``), which bounds what knowing the plant is worth from below. Training RL is worth it when
knowing the plant exactly would cut the cost by at least the threshold (0.1); a case
agrees when the verdict's decision (``report.passed``, i.e. "train RL") matches that.
The paper's verdict is printed beside ours.

    python benchmarks/validity.py            # every case, check() defaults (a few minutes)
    python benchmarks/validity.py --quick    # small settings, a smoke test, not a result
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np

import gym_litmus
from gym_litmus.measure.rollout import initial_states, paired_gain, rollouts
from gym_litmus_envs.cartpole import FORCE_MAX, TAU, CartPoleModel
from gym_litmus_envs.quadrotor2d import (
    ARM,
    C_GE,
    DT,
    GRAVITY,
    H_MIN,
    I_YY,
    MASS,
    R_PROP,
    Quadrotor2DModel,
)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


# --- plants: wrappers that change the registered cart pole ---------------------------------
class ConstantPush(gym.ActionWrapper):
    """A constant extra force (N) on the cart."""

    def __init__(self, env: gym.Env, force: float = 2.0) -> None:
        super().__init__(env)
        self.force = force

    def action(self, action):
        return np.asarray(action, np.float32) + np.float32(self.force)


class WeakActuator(gym.ActionWrapper):
    """The motor delivers 70 % of the commanded force."""

    def action(self, action):
        return 0.7 * np.asarray(action, np.float32)


class StateTransform(gym.Wrapper):
    """Changes the plant's state after each step with ``fn(state, rng) -> state``."""

    def __init__(self, env: gym.Env, fn: Callable[[np.ndarray, np.random.Generator], np.ndarray]) -> None:
        super().__init__(env)
        self.fn = fn

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        base = self.env.unwrapped
        base.state = self.fn(base.state, base.np_random)
        return base.state.copy(), reward, terminated, truncated, info


class SensorNoise(gym.ObservationWrapper):
    """Gaussian noise on every observation; the plant itself is noise-free."""

    def __init__(self, env: gym.Env, std: float = 0.002) -> None:
        super().__init__(env)
        self.std = std

    def observation(self, obs):
        return obs + self.env.unwrapped.np_random.normal(0.0, self.std, size=np.shape(obs))


class Deadzone(gym.ActionWrapper):
    """Commands below ``width`` (``DEADZONE`` newtons by default) give nothing; above, the width is subtracted."""

    def __init__(self, env: gym.Env, width: float | None = None) -> None:
        super().__init__(env)
        self.width = DEADZONE if width is None else width

    def action(self, action):
        a = np.asarray(action, np.float32)
        return (a - np.clip(a, -self.width, self.width)).astype(np.float32)


class Asymmetric(gym.ActionWrapper):
    """Negative commands give half the force; positive ones all of it."""

    def action(self, action):
        a = np.asarray(action, np.float32)
        return np.where(a < 0, ASYMMETRY * a, a).astype(np.float32)


DEADZONE, ASYMMETRY, WALL = 1.0, 0.5, 0.35  # N, share of a negative command, m (cart position)
MUJOCO_DEADZONE = 0.3  # of InvertedPendulum-v5's action range +-3, as 1 N is of the cart pole's +-10 N


def wall(x, rng):
    """An inelastic wall at ``WALL`` metres: the cart stops there and bounces back at 30 % speed."""
    x = x.copy()
    if x[0] > WALL:
        x[0], x[1] = WALL, -0.3 * x[1]
    return x


FRICTION = 0.5  # 1/s, viscous, on the cart and the pole


def friction(x, rng):
    return x * np.array([1.0, 1 - FRICTION * TAU, 1.0, 1 - FRICTION * TAU])


def gaussian_velocity_noise(x, rng):
    return x + np.array([0.0, rng.normal(0.0, 0.005), 0.0, 0.0])


# --- models ------------------------------------------------------------------------------------
class CartPoleVariant(CartPoleModel):
    """The cart pole with a force gain, a force offset, friction or a bias on omega."""

    def __init__(self, gain=1.0, offset=0.0, damping=0.0, bias=0.0):
        self.variant = (gain, offset, damping, bias)
        super().__init__()  # the task's LQR terminal cost traces f, which reads the parameters

    def f(self, x, u, w):
        gain, offset, damping, bias = self.variant
        x_next = CartPoleModel.f(self, x, gain * u + offset, ca.DM.zeros(4))
        return x_next * ca.DM([1.0, 1 - damping * TAU, 1.0, 1 - damping * TAU]) + ca.DM([0, 0, 0, bias]) + w

    def __reduce__(self):
        return (CartPoleVariant, self.variant)


class NonsmoothCartPole(CartPoleModel):
    """The cart pole with the plant's deadzone, asymmetric actuator or wall, exactly (nonsmooth)."""

    def __init__(self, kind):
        self.kind = "none"
        super().__init__()  # the terminal cost from the smooth model: a deadzone has no gradient at 0
        self.kind = kind

    def f(self, x, u, w):
        if self.kind == "deadzone":
            u = u - ca.fmin(ca.fmax(u, -DEADZONE), DEADZONE)
        elif self.kind == "asymmetric":
            u = ca.fmax(u, 0) + ASYMMETRY * ca.fmin(u, 0)
        xn = CartPoleModel.f(self, x, u, ca.DM.zeros(4))
        if self.kind == "wall":
            hit = xn[0] > WALL
            xn = ca.vertcat(ca.if_else(hit, WALL, xn[0]), ca.if_else(hit, -0.3 * xn[1], xn[1]), xn[2], xn[3])
        return xn + w

    def __reduce__(self):
        return (NonsmoothCartPole, (self.kind,))


class LinearCartPole(CartPoleModel):
    """The cart pole linearised at the upright, ``A x + B u + w``."""

    def __init__(self):
        x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
        xn = CartPoleModel.f(self, x, u, ca.DM.zeros(4))
        self.A = np.array(ca.Function("A", [x, u], [ca.jacobian(xn, x)])(np.zeros(4), 0))
        self.B = np.array(ca.Function("B", [x, u], [ca.jacobian(xn, u)])(np.zeros(4), 0))
        super().__init__()  # the task's LQR terminal cost needs f, hence A and B

    def f(self, x, u, w):
        return ca.mtimes(ca.DM(self.A), x) + ca.mtimes(ca.DM(self.B), u) + w

    def __reduce__(self):
        return (LinearCartPole, ())


class QuadrotorTrue(Quadrotor2DModel):
    """The quadrotor plant's own equations, ground effect included, in CasADi."""

    def f(self, x, u, w):
        def gain(h):
            return 1.0 + C_GE * (R_PROP / (4.0 * ca.fmax(h, H_MIN))) ** 2

        def ode(x, u):
            offset = ARM / np.sqrt(2.0) * ca.sin(x[4])
            t1, t2 = u[0] * gain(x[2] - offset), u[1] * gain(x[2] + offset)
            thrust = t1 + t2
            return ca.vertcat(
                x[1],
                ca.sin(x[4]) * thrust / MASS,
                x[3],
                ca.cos(x[4]) * thrust / MASS - GRAVITY,
                x[5],
                ARM * (t2 - t1) / (I_YY * np.sqrt(2.0)),
            )

        k1 = ode(x, u)
        k2 = ode(x + DT / 2 * k1, u)
        k3 = ode(x + DT / 2 * k2, u)
        k4 = ode(x + DT * k3, u)
        return x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4) + w

    def __reduce__(self):
        return (QuadrotorTrue, (self.scenario,))


# --- a truth for plants a gradient-based MPC cannot plan on ---------------------------------------
@dataclass(frozen=True)
class Compensation:
    """A controller that uses the plant's known nonlinearity where an MPC on the true model fails.

    An MPC that plans with a deadzone's exact model sees no effect of a small force, so it
    never pushes and loses the pole: its "gain" measures the planner, not what knowing the
    plant is worth. A controller that knows the deadzone compensates it: the nominal MPC
    plans the force ``v`` the cart should feel, within bounds that leave room for the
    compensation, and commands ``v + d sign(v)``, which the deadzone turns back into ``v``.
    What it gains over the nominal MPC is a lower bound on what knowing the plant is worth.
    """

    describe: str
    task: Callable[[gym_litmus.ControlTask], gym_litmus.ControlTask]  # the planner's task
    command: Callable[[np.ndarray], np.ndarray]  # planned input -> the command sent to the plant


class CompensatingPolicy:
    """A policy (SB3's ``predict``) that sends ``command`` of what ``policy`` plans."""

    def __init__(self, policy: gym_litmus.MPCPolicy, command: Callable[[np.ndarray], np.ndarray]) -> None:
        self.policy, self.command = policy, command

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        planned, state = self.policy.predict(observation, state, episode_start, deterministic)
        return self.command(planned), state


def plant_policies_costs(
    env: gym.Env, task: gym_litmus.ControlTask, options: dict, policies: dict[str, Any], n_episodes: int, seed: int = 0
) -> dict[str, np.ndarray]:
    """Each policy's ``J`` per episode on ``env``, from the plant check's kind of X0 draws and env seeds.

    :func:`gym_litmus.measure.rollout.rollouts`: the task's stage cost of the state and of
    the input the plant receives, a terminated episode costed whole, as in the check.
    ``options`` are the case's check options (their ``state_fn`` and ``reset_fn``).
    """
    # the check's own way into X0 (MuJoCo ignores reset options)
    setter = gym_litmus.InitialStateSetter(options.get("state_fn", lambda obs: obs), options.get("reset_fn"))
    x0s, env_seeds = initial_states(task, n_episodes, np.random.SeedSequence(seed))
    costs = {}
    for name, policy in policies.items():
        rolled = rollouts(env, policy, task, setter, x0s, env_seeds)
        if rolled.from_x0 < n_episodes:
            raise RuntimeError(f"{name}: {n_episodes - rolled.from_x0} episodes did not start in their x0")
        costs[name] = np.array(rolled.costs)
    return costs


def mpc_policy(model, task, kind: str = "nominal") -> gym_litmus.MPCPolicy:
    """An MPC as a policy, its inputs in float64 (rollouts give the env its action dtype)."""
    return gym_litmus.MPCPolicy(gym_litmus.MPC(model, task, jit=True), kind, action_dtype=np.float64)


def compensated_gain(case: Case, n_episodes: int = 20, seed: int = 0) -> tuple[float, float, float]:
    """``1 - mean J_compensated / mean J_nominal`` on the plant, and its paired 95 % interval.

    Both controllers run from the same initial states with the same env seeds
    (:func:`plant_policies_costs`); the interval is the plant check's paired bootstrap.
    """
    env, model, _, options = case.make()
    task, comp = model.task, case.compensation
    policies = {
        "nominal": mpc_policy(model, task),
        "compensating": CompensatingPolicy(mpc_policy(model, comp.task(task), "compensated"), comp.command),
    }
    J = plant_policies_costs(env, task, options, policies, n_episodes, seed)
    return paired_gain(J["nominal"], J["compensating"], np.random.SeedSequence(seed).spawn(3)[2])


def deadzone_compensation(width: float, u_max: float) -> Compensation:
    """Compensating a deadzone of ``width`` on a single input bounded by ``+-u_max``."""
    return Compensation(
        f"the nominal MPC within +-{u_max - width:g}, commanding v + {width:g} sign(v)",
        lambda task: task.replace(u_lb=(width - u_max,), u_ub=(u_max - width,)),
        lambda v: v + width * np.sign(v),
    )


# --- the cases -----------------------------------------------------------------------------------
@dataclass
class Case:
    name: str
    make: Callable[[], tuple[gym.Env, Any, Any, dict]]  # env, model, true model, check options
    expected: bool  # train RL? decided from the physics before the verdict was seen
    why: str
    blind: bool = False  # the expectation was written before any run of the case
    # The truth is the better of the true-model MPC and this controller, where given.
    compensation: Compensation | None = None


def cartpole(scenario="none", *wrappers):
    env = gym.make("gym_litmus/CartPole-v0", scenario=scenario)
    for wrap in wrappers:
        env = wrap(env)
    return env


def example(name):
    sys.path.insert(0, str(EXAMPLES))
    return __import__(name)


def inverted_pendulum():
    ipm = example("inverted_pendulum")
    env = gym.make("InvertedPendulum-v5")
    return env, ipm.user_model(env), ipm.correct_model(env), {}


class PointMazeTrue(gym_litmus.Model):
    """PointMaze's ball exactly: v+ = a v + b u, p+ = p + dt v+ (MuJoCo's semi-implicit Euler)."""

    nx, nu, nw, dt = 4, 2, 4, 0.01
    disturbance_matrix = np.eye(4)

    def __init__(self):
        self.task = example("pointmaze").PointMassModel().task

    def f(self, x, u, w):
        v = 0.99761836 * x[2:4] + 0.23816384 * u
        return ca.vertcat(x[0:2] + self.dt * v, v) + w

    def __reduce__(self):
        return (PointMazeTrue, ())


def pointmaze():
    pm = example("pointmaze")
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return (
        gym.make("PointMaze_UMaze-v3"),
        pm.PointMassModel(),
        PointMazeTrue(),
        {"state_fn": pm.state_fn, "reset_fn": pm.reset_fn},
    )


class AsymmetricInput:
    """``model`` with the plant's asymmetric actuator in front of its input (the true model)."""

    def __init__(self, model):
        self.inner = model
        for name in ("nx", "nu", "nw", "dt", "task", "disturbance_matrix", "angle_states", "state_names"):
            if hasattr(model, name):
                setattr(self, name, getattr(model, name))

    def f(self, x, u, w):
        return self.inner.f(x, ca.fmax(u, 0) + ASYMMETRY * ca.fmin(u, 0), w)

    def g(self, x, u, w):
        return self.inner.g(x, u, w) if hasattr(self.inner, "g") else x

    def __reduce__(self):
        return (AsymmetricInput, (self.inner,))


def inverted_pendulum_asymmetric():
    ipm = example("inverted_pendulum")
    env = Asymmetric(gym.make("InvertedPendulum-v5"))
    model = ipm.correct_model(env.unwrapped)
    return env, model, AsymmetricInput(model), {}


def inverted_pendulum_deadzone():
    ipm = example("inverted_pendulum")
    env = Deadzone(gym.make("InvertedPendulum-v5"), MUJOCO_DEADZONE)
    model = ipm.correct_model(env.unwrapped)
    return env, model, DeadzoneInput(model, MUJOCO_DEADZONE), {}


class DeadzoneInput(AsymmetricInput):
    """``model`` with the plant's deadzone of ``width`` in front of its input (the true model)."""

    def __init__(self, model, width):
        super().__init__(model)
        self.width = width

    def f(self, x, u, w):
        return self.inner.f(x, u - ca.fmin(ca.fmax(u, -self.width), self.width), w)

    def __reduce__(self):
        return (DeadzoneInput, (self.inner, self.width))


def linear_away():
    model = LinearCartPole()
    model.task = model.task.replace(x0_lb=(-0.5, -0.3, -0.45, -0.3), x0_ub=(0.5, 0.3, 0.45, 0.3))
    return cartpole(), model, CartPoleModel(), {}


CASES = [
    Case(
        "cart pole, velocity noise",
        lambda: (cartpole("velocity-noise"), CartPoleModel(), CartPoleModel(), {}),
        False,
        "i.i.d. noise: nothing about the future is predictable from (x, u)",
    ),
    Case(
        "cart pole, state noise",
        lambda: (cartpole("state-noise"), CartPoleModel(), CartPoleModel(), {}),
        False,
        "i.i.d. noise on every state: unpredictable",
    ),
    Case(
        "cart pole, constant bias on omega",
        lambda: (cartpole("constant-bias"), CartPoleModel(), CartPoleVariant(bias=0.005), {}),
        True,
        "a persistent push on the pole the nominal MPC fights for 200 steps; knowing it removes the offset",
    ),
    Case(
        "quadrotor, hover at 1 m",
        lambda: (gym.make("gym_litmus/Quadrotor2D-v0"), Quadrotor2DModel(), QuadrotorTrue(), {}),
        False,
        "the ground effect is 0.04 % of the thrust at 1 m",
    ),
    Case(
        "quadrotor, hover at 0.075 m",
        lambda: (
            gym.make("gym_litmus/Quadrotor2D-v0", scenario="near-ground"),
            Quadrotor2DModel("near-ground"),
            QuadrotorTrue("near-ground"),
            {},
        ),
        False,
        "a smooth, deterministic thrust gain of 4-15 %: feedback corrects it every step",
    ),
    Case(
        "deterministic parameter error (force gain 30 % high)",
        lambda: (cartpole(), CartPoleVariant(gain=1 / 0.7), CartPoleModel(), {}),
        False,
        "a wrong gain only rescales the input the MPC applies; feedback absorbs it",
    ),
    Case(
        "unmodelled viscous friction",
        lambda: (
            cartpole("none", lambda e: StateTransform(e, friction)),
            CartPoleModel(),
            CartPoleVariant(damping=FRICTION),
            {},
        ),
        False,
        "friction of 0.5 /s slows the velocities by 1 % per step, a smooth deterministic effect",
    ),
    Case(
        "i.i.d. Gaussian noise on the cart velocity",
        lambda: (
            cartpole("none", lambda e: StateTransform(e, gaussian_velocity_noise)),
            CartPoleModel(),
            CartPoleModel(),
            {},
        ),
        False,
        "unpredictable noise, Gaussian instead of uniform",
    ),
    Case(
        "constant force on the input (2 N)",
        lambda: (cartpole("none", ConstantPush), CartPoleModel(), CartPoleVariant(offset=2.0), {}),
        True,
        "20 % of the force range pushes the cart all episode; without knowing it the MPC holds an offset",
    ),
    Case(
        "sensor noise (observations only)",
        lambda: (cartpole("none", SensorNoise), CartPoleModel(), CartPoleModel(), {}),
        False,
        "the plant is exact; measurement noise is not predictable",
    ),
    Case(
        "actuator 30 % weaker than modelled",
        lambda: (cartpole("none", WeakActuator), CartPoleModel(), CartPoleVariant(gain=0.7), {}),
        False,
        "as the gain error: a rescaled input, corrected by feedback",
    ),
    Case(
        "linearised model, X0 twice as wide",
        linear_away,
        False,
        "sin(0.45) is 3 % below 0.45: a small smooth error, corrected by feedback",
    ),
    Case(
        "MuJoCo InvertedPendulum-v5, rod inertia, no damping",
        inverted_pendulum,
        False,
        "inertia 6 % low and damping forgotten: smooth and deterministic",
    ),
    Case(
        "gymnasium-robotics PointMaze, guessed gain and damping",
        pointmaze,
        False,
        "gain 16 % low, damping 4x high, at 100 Hz feedback",
    ),
    # --- nonsmooth plants (issue 22); the true models are nonsmooth too, so the truth's MPC may fail ---
    Case(
        "deadzone of 1 N on the cart's force",
        lambda: (cartpole("none", Deadzone), CartPoleModel(), NonsmoothCartPole("deadzone"), {}),
        True,
        "the small corrective forces near the upright vanish; a learnt kink in u can add the deadzone back",
        compensation=deadzone_compensation(DEADZONE, FORCE_MAX),
    ),
    Case(
        "asymmetric actuator (negative force at half strength)",
        lambda: (cartpole("none", Asymmetric), CartPoleModel(), NonsmoothCartPole("asymmetric"), {}),
        True,
        "a gain error on one side only acts like a bias whenever the MPC pushes back: feedback keeps an offset",
    ),
    Case(
        "inelastic wall at x = 0.35 m (contact)",
        lambda: (cartpole("none", lambda e: StateTransform(e, wall)), CartPoleModel(), NonsmoothCartPole("wall"), {}),
        False,
        "the wall is met only in the transient from some initial states, and it stops the cart (it helps)",
    ),
    Case(
        "MuJoCo InvertedPendulum-v5, asymmetric actuator, correct model",
        inverted_pendulum_asymmetric,
        True,
        "the same one-sided gain on a third-party plant: the model is right but for the actuator",
        blind=True,
    ),
    Case(
        "MuJoCo InvertedPendulum-v5, deadzone of 10 % of the input range, correct model",
        inverted_pendulum_deadzone,
        True,
        "near the upright the corrective commands fall inside the deadzone and vanish, so the pole and the cart "
        "drift until the error calls for more; compensating the deadzone removes that for the whole episode",
        blind=True,
        compensation=deadzone_compensation(MUJOCO_DEADZONE, 3.0),
    ),
]

#: Cases a check must refuse with a typed error that says what to do: (name, make, exception).
REFUSALS = [
    (
        "discrete actions (gymnasium CartPole-v1)",
        lambda: (gym.make("CartPole-v1"), CartPoleModel()),
        gym_litmus.UnsupportedActionSpaceError,
    ),
    (
        "an observation that lacks a state the model needs (Pendulum-v1's 3 entries, a 4-state model)",
        lambda: (gym.make("Pendulum-v1"), CartPoleModel()),
        gym_litmus.LitmusError,
    ),
]


def _stage_seconds(report: gym_litmus.LitmusReport) -> str:
    """The report's slowest stages, in seconds."""
    slow = sorted(((v, k) for k, v in report.timings.items() if k != "total"), reverse=True)[:3]
    return ", ".join(f"{k} {v:.0f} s" for v, k in slow)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small settings: a smoke test, not a result")
    parser.add_argument("--only", type=int, nargs="*", help="case numbers to run (default: all)")
    args = parser.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    rows = []
    for i, case in enumerate(CASES):
        if args.only and i not in args.only:
            continue
        env, model, true_model, options = case.make()
        if args.quick:
            options.update(n_trajectories=4, batch_size=4, min_batches=2, max_batches=2, n_plant_episodes=4)
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", gym_litmus.LitmusWarning)
            hooks = {k: options.pop(k) for k in ("state_fn", "reset_fn") if k in options}  # check()'s own
            report = gym_litmus.check(
                env,
                model,
                true_model=true_model,
                seed=0,
                options=gym_litmus.CheckOptions.of(**options),
                execution=gym_litmus.ExecutionOptions(progress=False),
                **hooks,
            )
        truth, truth_lo, truth_hi = report.plant.true_gain, report.plant.true_ci_low, report.plant.true_ci_high
        compensated = ""
        if case.compensation is not None:
            gain, lo, hi = compensated_gain(case, n_episodes=options.get("n_plant_episodes", 20))
            compensated = f"; compensating ({case.compensation.describe}) gains {gain:.3f} [{lo:.3f}, {hi:.3f}]"
            if gain > truth:
                truth, truth_lo, truth_hi = gain, lo, hi
        rows.append((i, case, report, truth, time.perf_counter() - t0, len(caught)))
        agree = report.passed == (truth >= report.kappa_threshold)
        ps = report.plant_searched
        searched = (
            "" if ps is None else f", with a planner that searches {ps.gain:.3f} [{ps.ci_low:.3f}, {ps.ci_high:.3f}]"
        )
        print(
            f"[{i:2d}] {case.name}\n"
            f"     kappa (paper) {report.kappa:.3f} -> {report.paper_verdict}; kappa_learnable "
            f"{report.kappa_learnable:.3f}, kappa_irreducible {report.kappa_irreducible:.3f}, plant gain "
            f"{report.plant_gain:.3f}{searched} -> {report.verdict}\n"
            f"     the true model's MPC gains {report.plant.true_gain:.3f} [{report.plant.true_ci_low:.3f}, "
            f"{report.plant.true_ci_high:.3f}] on the plant{compensated}; truth {truth:.3f} [{truth_lo:.3f}, "
            f"{truth_hi:.3f}]; expected {'train' if case.expected else 'do not train'}"
            f" ({case.why}; {'blind' if case.blind else 'not blind'}); {'AGREES' if agree else 'DISAGREES'}; "
            f"{len(caught)} warnings; lost loops (kappa, learnt on the model, learnt on the plant) "
            f"{report.knowledge.n_lost_nominal}, {report.learnable.n_lost_learnt}, {report.plant.n_lost_learnt}; "
            f"{time.perf_counter() - t0:.0f} s ({_stage_seconds(report)})",
            flush=True,
        )
    for name, make, expected_error in REFUSALS if not args.only else []:
        env, model = make()
        try:
            gym_litmus.check(env, model, seed=0, options=gym_litmus.CheckOptions.of(n_trajectories=4))
            outcome = "NOT REFUSED"
        except expected_error as exc:
            outcome = f"refused with {type(exc).__name__}: {str(exc)[:160]}"
        except Exception as exc:  # noqa: BLE001 - the benchmark reports an untyped failure, not raises it
            outcome = f"FAILED with an unexpected {type(exc).__name__}: {str(exc)[:160]}"
        print(f"[refusal] {name}: {outcome}", flush=True)
    n_agree = sum(r.passed == (t >= r.kappa_threshold) for _, _, r, t, _, _ in rows)
    n_paper = sum((r.paper_verdict == "rl-recommended") == (t >= r.kappa_threshold) for _, _, r, t, _, _ in rows)
    n_expected = sum(c.expected == (t >= r.kappa_threshold) for _, c, r, t, _, _ in rows)
    print(
        f"\nverdict agrees with the plant's truth in {n_agree} of {len(rows)} cases (the paper's verdict: {n_paper}); "
        f"the physics-based expectation matched the truth in {n_expected}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
