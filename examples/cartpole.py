"""The litmus test on the cart pole, for the paper's three disturbance scenarios (Sec. IV-A).

python examples/cartpole.py            # paper settings: 50 trajectories, kappa to 0.001
python examples/cartpole.py --quick    # tiny settings, seconds
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
from _args import parse_args, quick_check

import gym_litmus

#: The paper's figures (Schulte, Eichelbeck and Althoff, Sec. IV-A).
PAPER = {
    "velocity-noise": {"kappa": 0.043, "rho": None, "verdict": "model-based-sufficient"},
    "state-noise": {"kappa": 0.863, "rho": 0.097, "verdict": "rl-unlikely-to-help"},
    "constant-bias": {"kappa": 0.841, "rho": 0.866, "verdict": "rl-recommended"},
}


@dataclass
class Args:
    """Cart-pole litmus test, all scenarios."""

    seed: int = 0
    n_trajectories: int = 50
    w_center: str = "identified"
    quick: bool = False
    out: str = "litmus-reports/cartpole"


args = parse_args(Args)
Path(args.out).mkdir(parents=True, exist_ok=True)
for scenario, paper in PAPER.items():
    env = gym.make("gym_litmus/CartPole-v0", scenario=scenario)
    model = env.unwrapped.approx_model
    task, execution = model.task, gym_litmus.ExecutionOptions()
    options = gym_litmus.CheckOptions.of(n_trajectories=args.n_trajectories, w_center=args.w_center)
    if args.quick:
        task, options, execution = quick_check(task, options)
        warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
    report = gym_litmus.check(env, model, task=task, seed=args.seed, options=options, execution=execution)
    print(f"== {scenario}\n{report}")
    paper_rho = "-" if paper["rho"] is None else f"{paper['rho']:.3f}"
    print(
        f"  ours vs paper: kappa {report.kappa:.3f} vs {paper['kappa']:.3f}, rho {report.rho:.3f} vs {paper_rho}, "
        f"verdict {report.verdict} vs {paper['verdict']}\n"
    )
    (Path(args.out) / f"{scenario}.json").write_text(report.to_json())
print(f"reports saved in {args.out}/")
