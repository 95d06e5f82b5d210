"""Calibrate before you learn: fit a grey-box model's constants to data, then ask the litmus test again.

1. The cart pole with a pole mass 30 % high (0.13 kg; the plant has gymnasium's 0.1 kg).
   The litmus test records episodes and judges the mismatch, then ``gym_litmus.calibrate``
   fits the model's declared constants (``m_cart``, ``m_pole``, ``half_length``) to the
   same episodes, and the test runs again on the calibrated model.
2. gymnasium-robotics' PointMaze with the double integrator of ``examples/pointmaze.py``
   (gain 20 and damping 1.0, guessed): calibrate both and compare with the MuJoCo model.

    python examples/calibrate.py            # check() at its defaults (50 trajectories)
    python examples/calibrate.py --quick    # tiny settings, seconds

PointMaze needs ``pip install gymnasium-robotics`` and is skipped without it.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from _args import parse_args, quick_check

import gym_litmus
from gym_litmus.data.collect import collect_trajectories
from gym_litmus_envs.cartpole import NOMINAL_PARAMS, CartPoleModel


@dataclass
class Args:
    """Calibrate a wrong pole mass (cart pole) and a guessed gain and damping (PointMaze), then re-check."""

    seed: int = 0
    n_trajectories: int = 50
    m_pole: float = 0.13  # the model's pole mass; the plant's is 0.1
    scenario: str = "velocity-noise"
    pointmaze_episodes: int = 10
    quick: bool = False
    out: str = "litmus-reports/calibrate"


def summary(report: gym_litmus.LitmusReport) -> str:
    gain = "-" if report.plant_gain is None else f"{report.plant_gain:.3f}"
    learnable = "-" if report.kappa_learnable is None else f"{report.kappa_learnable:.3f}"
    return (
        f"verdict {report.verdict} (paper's: {report.paper_verdict}), kappa {report.kappa:.3f}, "
        f"kappa_learnable {learnable}, plant gain {gain}"
    )


args = parse_args(Args)
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
if args.quick:
    warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge

# --- 1. the cart pole with a wrong pole mass ------------------------------------------------
wrong = CartPoleModel(m_pole=args.m_pole)
task, execution = None, gym_litmus.ExecutionOptions()  # task None: each model's own
options = gym_litmus.CheckOptions.of(n_trajectories=args.n_trajectories)
if args.quick:
    task, options, execution = quick_check(wrong.task, options)
# The wrapper keeps the episodes check() collects, so that calibration uses the same data.
recorder = gym_litmus.LitmusWrapper(gym.make("gym_litmus/CartPole-v0", scenario=args.scenario), wrong)
t0 = time.perf_counter()
before = gym_litmus.check(recorder, task=task, seed=args.seed, options=options, execution=execution)
print(f"== cart pole ({args.scenario}), m_pole = {args.m_pole} (true {NOMINAL_PARAMS['m_pole']})\n{before}")
print(f"  before calibration: {summary(before)}  [{time.perf_counter() - t0:.1f} s]\n")

calibration = gym_litmus.calibrate(wrong, recorder, seed=args.seed)  # all declared constants
print(calibration)
print("  true: " + ", ".join(f"{k} = {v:g}" for k, v in NOMINAL_PARAMS.items()) + "\n")

# calibration.model keeps the wrong model's task (its LQR terminal cost was computed with
# m_pole = 0.13); CartPoleModel(**calibration.params) would recompute it. We use the model
# calibrate() returns, as a user would.
t0 = time.perf_counter()
after = gym_litmus.check(
    gym.make("gym_litmus/CartPole-v0", scenario=args.scenario),
    calibration.model,
    task=task,
    seed=args.seed,
    options=options,
    execution=execution,
)
print(f"== cart pole, calibrated model\n{after}")
print(f"  after calibration: {summary(after)}  [{time.perf_counter() - t0:.1f} s]")
print(f"  before -> after: {before.verdict} -> {after.verdict}\n")
(out / "cartpole_before.json").write_text(before.to_json())
(out / "cartpole_after.json").write_text(after.to_json())
results = {"cartpole": {"calibration": calibration.to_dict(), "before": before.verdict, "after": after.verdict}}

# --- 1b. the same in one call, on a grosser error: options with calibrate=True -------------
# A pole twice as heavy and 40 % too long. check() calibrates on the data it recorded and
# runs the test again on the calibrated model; the verdict follows the second test.
gross = CartPoleModel(m_pole=2 * NOMINAL_PARAMS["m_pole"], half_length=1.4 * NOMINAL_PARAMS["half_length"])
t0 = time.perf_counter()
both = gym_litmus.check(
    gym.make("gym_litmus/CartPole-v0", scenario=args.scenario),
    gross,
    task=task,
    seed=args.seed,
    options=options.replace(calibrate=True),
    execution=execution,
)
print(f"== cart pole, m_pole 0.2 and half_length 0.7, calibrate=True  [{time.perf_counter() - t0:.1f} s]")
print(f"  as given:   {summary(both)} (the verdict on the model as given: {both.uncalibrated_verdict})")
print(f"  calibrated: {summary(both.calibrated)}")
print(f"  why: {both.explanation}\n")
(out / "cartpole_calibrate_true.json").write_text(both.to_json())
results["cartpole_gross"] = {"verdict": both.verdict, "uncalibrated": both.uncalibrated_verdict}

# --- 2. PointMaze: a guessed double integrator ----------------------------------------------
try:
    import gymnasium_robotics
except ImportError:
    gymnasium_robotics = None
    print("== PointMaze skipped: pip install gymnasium-robotics")
if gymnasium_robotics is not None:
    import pointmaze

    gym.register_envs(gymnasium_robotics)
    guess = pointmaze.PointMassModel()  # gain 20, damping 1.0
    env = gym_litmus.LitmusWrapper(
        gym.make("PointMaze_UMaze-v3"), guess, state_fn=pointmaze.state_fn, reset_fn=pointmaze.reset_fn
    )
    n_episodes = 3 if args.quick else args.pointmaze_episodes
    # the guessed model's MPC plus exploration noise, as check() collects
    collect_trajectories(env, guess.task, n_episodes, seed=np.random.SeedSequence(args.seed), progress=False)
    maze = gym_litmus.calibrate(guess, env, seed=args.seed)
    print(f"== PointMaze_UMaze-v3, guessed gain 20 and damping 1.0\n{maze}")
    # The truth, from the MuJoCo model: a 0.1 m sphere of density 1000 (mass 4.19 kg), motor gear
    # 100, joint damping 1. MuJoCo's Euler integrator treats damping implicitly,
    # v+ = (m v + dt gear u) / (m + dt d), so the explicit-Euler model's exact values are
    # gear / (m + dt d) and d / (m + dt d), 0.24 % below the continuous gear / m and d / m.
    mj = env.unwrapped.point_env.model
    mass, gear, damping, dt = float(mj.body_mass[1]), float(mj.actuator_gear[0, 0]), float(mj.dof_damping[0]), guess.dt
    truth = {"gain": gear / mass, "damping": damping / mass}
    exact = {"gain": gear / (mass + dt * damping), "damping": damping / (mass + dt * damping)}
    for name in ("gain", "damping"):
        print(
            f"  {name}: calibrated {maze.params[name]:.6g} ± {maze.stderr[name]:.2g}; MuJoCo: {truth[name]:.6g} "
            f"continuous, {exact[name]:.6g} for the explicit-Euler model (off by "
            f"{maze.params[name] / exact[name] - 1:+.1e})"
        )
    results["pointmaze"] = {"calibration": maze.to_dict(), "mujoco_continuous": truth, "mujoco_discrete": exact}

(out / "calibration.json").write_text(json.dumps(results, indent=2, allow_nan=False))
print(f"\nreports saved in {out}/")
