"""The litmus test on the CSTR with mismatched rate constants (paper Sec. IV-B).

python examples/cstr.py            # 20 trajectories of 600 min, kappa to 0.001
python examples/cstr.py --quick    # tiny settings, seconds
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
from _args import parse_args, quick_check_options

import gym_litmus

PAPER = {"kappa": 0.011, "verdict": "model-based-sufficient"}


@dataclass
class Args:
    """CSTR litmus test."""

    seed: int = 0
    n_trajectories: int = 20
    quick: bool = False
    out: str = "litmus-reports/cstr"


args = parse_args(Args)
Path(args.out).mkdir(parents=True, exist_ok=True)
env = gym.make("gym_litmus/CSTR-v0")
model = env.unwrapped.approx_model
# Our compiled SQP takes full steps (no line search) and some of its QPs fail on this
# economic cost; a flagged episode stops early and is re-run stepwise, so going stepwise
# at once is about 20 % faster here (and gives the same kappa).
# The MPC on the CSTR's economic cost is slow (nonconvex QPs fall back to IPOPT), and the
# learnt-correction loops and the plant check would run it ~100 000 more times: this
# example keeps to the paper's test (README, "Verdicts that hold").
options = {
    "seed": args.seed,
    "n_trajectories": args.n_trajectories,
    "loop": "stepwise",
    "realisable": False,
    "plant_check": False,
}
if args.quick:
    options.update(quick_check_options(model.task))
    warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
report = gym_litmus.check(env, model, **options)
print(report)
print(
    f"  ours vs paper: kappa {report.kappa:.3f} vs {PAPER['kappa']:.3f}, verdict {report.verdict} vs {PAPER['verdict']}"
)
(Path(args.out) / "cstr.json").write_text(report.to_json())
print(f"report saved in {args.out}/")
