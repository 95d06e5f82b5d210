"""The litmus test on the 2D quadrotor with an unmodelled ground effect (paper Sec. IV-C).

Runs the standard hover at z = 1 m (the paper's setting) and a hover near the ground
(z = 0.075 m), where the ground effect is 4-15 % of the thrust.

    python examples/quadrotor2d.py            # 30 trajectories per scenario, kappa to 0.001
    python examples/quadrotor2d.py --quick    # tiny settings, seconds
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
from _args import parse_args, quick_check

import gym_litmus

#: The paper reports the standard hover only.
PAPER = {"standard": {"kappa": 0.03, "verdict": "model-based-sufficient"}, "near-ground": None}


@dataclass
class Args:
    """2D-quadrotor litmus test, both hover heights."""

    seed: int = 0
    n_trajectories: int = 30
    quick: bool = False
    out: str = "litmus-reports/quadrotor2d"


args = parse_args(Args)
Path(args.out).mkdir(parents=True, exist_ok=True)
for scenario, paper in PAPER.items():
    env = gym.make("gym_litmus/Quadrotor2D-v0", scenario=scenario)
    model = env.unwrapped.approx_model
    task, execution = model.task, gym_litmus.ExecutionOptions()
    options = gym_litmus.CheckOptions.of(n_trajectories=args.n_trajectories)
    if args.quick:
        task, options, execution = quick_check(task, options)
        warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
    report = gym_litmus.check(env, model, task=task, seed=args.seed, options=options, execution=execution)
    print(f"== {scenario}\n{report}")
    solver = report.knowledge.solver  # the kappa loops run compiled: nothing should need re-running
    print(f"  kappa loops: {solver.n_flagged} compiled steps flagged, {solver.n_rerun} scenarios re-run stepwise")
    if paper is None:
        print(f"  ours vs paper: kappa {report.kappa:.3f}, verdict {report.verdict}; the paper has no such run\n")
    else:
        print(
            f"  ours vs paper: kappa {report.kappa:.3f} vs {paper['kappa']:.3f}, "
            f"verdict {report.verdict} vs {paper['verdict']}\n"
        )
    (Path(args.out) / f"{scenario}.json").write_text(report.to_json())
print(f"reports saved in {args.out}/")
