"""The litmus test on the CSTR with mismatched rate constants (paper Sec. IV-B): the default check.

python examples/cstr.py            # the default check: 50 trajectories of 600 min, the paper's
                                   # test, the learnt correction and the plant check
python examples/cstr.py --quick    # the paper's test alone at tiny settings: the plumbing, seconds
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
    quick: bool = False
    out: str = "litmus-reports/cstr"


args = parse_args(Args)
Path(args.out).mkdir(parents=True, exist_ok=True)
env = gym.make("gym_litmus/CSTR-v0")
model = env.unwrapped.approx_model
# The economic cost is linear in the states and the input, so the SQP's QPs are not convex
# and the optimal plans are bang-bang: the compiled SQP certifies each QP's active set
# with its Riccati fast path (qrqp only as a fallback) and globalises with a line search.
# The learnt correction is affine in the heat input (the control-affine family: curvature
# in u that the data do not demand made these plans cycle), so its loops run compiled too.
task, options, execution = model.task, gym_litmus.CheckOptions(), gym_litmus.ExecutionOptions()
if args.quick:
    # the learnt correction's loops run on CasADi's virtual machine until their C code is
    # compiled (once per machine), 40 s at these settings on a fresh cache: not for a smoke test
    task, options, execution = quick_check(task, options.replace(realisable=False, plant_check=False))
    warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
report = gym_litmus.check(env, model, task=task, seed=args.seed, options=options, execution=execution)
print(report)
for name, stage in (
    ("kappa", report.knowledge),
    ("kappa_irreducible", report.irreducible),
    ("kappa_learnable", report.learnable),
):
    if stage is not None:  # compiled loops; a flagged episode is re-run stepwise and counted
        st = stage.solver
        print(f"  {name} loops: {st.n_flagged} compiled episodes flagged, {st.n_rerun} scenarios re-run stepwise")
print(
    f"  ours vs paper: kappa {report.kappa:.3f} vs {PAPER['kappa']:.3f}, verdict {report.verdict} vs {PAPER['verdict']}"
)
(Path(args.out) / "cstr.json").write_text(report.to_json())
print(f"report saved in {args.out}/")
