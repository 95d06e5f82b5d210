"""The litmus test on a third-party MuJoCo env: gymnasium-robotics' ``PointMaze_UMaze-v3``.

The ball (state ``[x, y, vx, vy]``, two motors, dt = 0.01 s) is to be held at the centre
of a free cell of the U maze, (0, 1), starting near it. The model is what one would write
without opening the MuJoCo file: a damped double integrator per axis with a guessed gain
(20 m/s^2 per unit action) and damping (1 /s), explicit Euler. The true plant has gain
23.8 and damping 0.24 /s (MuJoCo's semi-implicit Euler, position updated with the new
velocity), so the model error is deterministic and proportional to u and v.

The env ignores ``reset(options={"initial_state": x0})`` and is not a MuJoCo env itself
(the physics live in ``env.unwrapped.point_env``), so no known convention applies:
without ``reset_fn``, ``check_model`` warns that "the env does not start in a requested
initial state", reports ``reset_method='none'`` and ``honours_initial_state=False``, and
the data would start wherever the env likes (anywhere in the maze). ``reset_fn`` below
sets the state through ``point_env.set_state``.

``check_model`` also warns that "model.f gets less than 3/4 of the change of x1 right on
20 real transitions under random inputs". That is this model's real error, not a bug: from
rest, a step's change of position is ``dt`` times the *new* velocity in MuJoCo and the old
one (about zero) in explicit Euler, so the model misses most of it; over whole episodes the
error is small, and the plant check below measures what it costs.

With seed 0 the full run says model-based-sufficient: kappa 0.038 (95 % CI 0.022-0.055),
rho 1.00 against a null of 0.11. That is plausible: on the real env an MPC with the
exact model costs only 0.3 % less per step than one with this model.

    python examples/pointmaze.py            # 30 trajectories, kappa to 0.001 (seconds)
    python examples/pointmaze.py --quick    # tiny settings, seconds

Needs ``pip install gymnasium-robotics``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import gymnasium as gym
import gymnasium_robotics
import numpy as np
from _args import parse_args, quick_check

import gym_litmus

gym.register_envs(gymnasium_robotics)

DT = 0.01  # the env's control period (MuJoCo timestep 0.01, frame_skip 1)
GAIN = 20.0  # guessed acceleration per unit action, m/s^2 (true: 23.8)
DAMPING = 1.0  # guessed viscous damping, 1/s (true: 0.24)
TARGET = (0.0, 1.0)  # centre of the top corridor's middle cell; the cell (0, 0) is a wall
X_REF = (*TARGET, 0.0, 0.0)
Q = np.diag([1.0, 1.0, 0.01, 0.01])
R = 0.01 * np.eye(2)


@dataclass
class Args:
    """PointMaze U-maze litmus test: hold the ball at (0, 1) with a guessed double-integrator model."""

    seed: int = 0
    n_trajectories: int = 30
    quick: bool = False
    out: str = "litmus-reports/pointmaze"


class PointMassModel(gym_litmus.Model):
    """Per axis ``v+ = v + dt (gain u - damping v)``, ``p+ = p + dt v``, plus ``w`` on every state.

    ``gain`` and ``damping`` are grey-box parameters (``params``, read by ``f`` at call time),
    so that ``gym_litmus.calibrate`` can fit them (``examples/calibrate.py``).
    """

    nx, nu, nw, dt = 4, 2, 4, DT
    disturbance_matrix = np.eye(4)

    def __init__(self, gain: float = GAIN, damping: float = DAMPING) -> None:
        self.params = {"gain": float(gain), "damping": float(damping)}
        self.task = gym_litmus.ControlTask(
            u_lb=(-1.0, -1.0),
            u_ub=(1.0, 1.0),
            # |dx|, |dy| <= 0.3 keeps the ball (radius 0.1) off the walls at y = 0.5 and 1.5
            x0_lb=(TARGET[0] - 0.3, TARGET[1] - 0.3, -0.2, -0.2),
            x0_ub=(TARGET[0] + 0.3, TARGET[1] + 0.3, 0.2, 0.2),
            stage_cost=gym_litmus.QuadraticCost.from_arrays(Q, R, x_ref=X_REF),
            terminal_cost=gym_litmus.lqr_terminal_cost(self, Q, R, x_eq=X_REF),
            horizon=20,
            n_steps=200,  # the env truncates at 300
        )

    def f(self, x, u, w):
        p, v = x[0:2], x[2:4]
        gain, damping = self.params["gain"], self.params["damping"]
        return ca.vertcat(p + DT * v, v + DT * (gain * u - damping * v)) + w


def state_fn(obs):
    """The model state ``[x, y, vx, vy]`` from the env's Dict observation."""
    return obs["observation"]


def reset_fn(env, x0):
    """Put the freshly reset env into ``x0`` and return its observation."""
    maze = env.unwrapped
    maze.point_env.set_state(np.asarray(x0[:2], float), np.asarray(x0[2:], float))
    return maze._get_obs(maze.point_env._get_obs()[0])


def main(args: Args) -> gym_litmus.LitmusReport:
    Path(args.out).mkdir(parents=True, exist_ok=True)
    env = gym.make("PointMaze_UMaze-v3")
    model = PointMassModel()
    print(gym_litmus.check_model(env, model, state_fn=state_fn, reset_fn=reset_fn))

    task, execution = model.task, gym_litmus.ExecutionOptions()
    options = gym_litmus.CheckOptions.of(n_trajectories=args.n_trajectories)
    if args.quick:
        task, options, execution = quick_check(task, options)
        warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
    t0 = time.perf_counter()
    report = gym_litmus.check(
        env,
        model,
        task=task,
        state_fn=state_fn,
        reset_fn=reset_fn,
        seed=args.seed,
        options=options,
        execution=execution,
    )
    print(f"{report}\n  wall time {time.perf_counter() - t0:.1f} s")
    # The error (gain 16 % low, damping 4x too high) is deterministic and proportional to u and v:
    # 100 Hz feedback corrects it every step and it vanishes at rest at the target, so a perfect
    # model can save little cost (kappa small), even though the residuals are a learnable function
    # of (x, u) (rho near 1).
    expected = "model-based-sufficient"
    print(
        f"  plausible? {'yes' if report.verdict == expected else 'NO'}: verdict {report.verdict}, kappa "
        f"{report.kappa:.3f}, rho {report.rho:.3f} (null {report.rho_null:.3f}); a 16 % gain and 4x damping "
        "error is deterministic, u- and v-proportional and corrected by feedback every step, so little to gain"
    )
    (Path(args.out) / "pointmaze.json").write_text(report.to_json())
    print(f"report saved in {args.out}/pointmaze.json")
    return report


if __name__ == "__main__":
    main(parse_args(Args))
