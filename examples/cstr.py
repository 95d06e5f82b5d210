"""The litmus test on the CSTR with mismatched rate constants (paper Sec. IV-B).

python examples/cstr.py            # 20 trajectories of 600 min, kappa to 0.001
python examples/cstr.py --quick    # tiny settings, seconds
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
from _args import parse_args, quick_check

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
# The economic cost is linear in the states and the input, so the SQP's QPs are not convex
# and the optimal plans are bang-bang: the compiled SQP certifies each QP's active set
# with its Riccati fast path (qrqp only as a fallback) and globalises with a line search,
# so the kappa loops run compiled, with the stepwise loops' kappa. The learnt-correction
# loops and the plant check would run the MPC ~100 000 more times: this example keeps
# to the paper's test (README, "Verdicts that hold").
task, execution = model.task, gym_litmus.ExecutionOptions()
options = gym_litmus.CheckOptions.of(
    n_trajectories=args.n_trajectories, loop="compiled", realisable=False, plant_check=False
)
if args.quick:
    task, options, execution = quick_check(task, options)
    warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
report = gym_litmus.check(env, model, task=task, seed=args.seed, options=options, execution=execution)
print(report)
solver = report.knowledge.solver  # the kappa loops run compiled: nothing should need re-running
print(f"  kappa loops: {solver.n_flagged} compiled steps flagged, {solver.n_rerun} scenarios re-run stepwise")
print(
    f"  ours vs paper: kappa {report.kappa:.3f} vs {PAPER['kappa']:.3f}, verdict {report.verdict} vs {PAPER['verdict']}"
)
(Path(args.out) / "cstr.json").write_text(report.to_json())
print(f"report saved in {args.out}/")
