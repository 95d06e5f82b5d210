"""Check the litmus verdicts by experiment: train SAC on a bounded budget and compare it with the MPC.

Runs the cart-pole scenarios ``constant-bias`` (the test says RL should help) and
``velocity-noise`` (it says the MPC suffices), scoring agent and MPC by the same cost J
on the same initial states and disturbance seeds.

    python examples/validate_cartpole.py                 # 30k SAC steps per scenario
    python examples/validate_cartpole.py --quick         # tiny budget, seconds
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import torch
from _args import parse_args

import gym_litmus

PAPER = {"constant-bias": "SAC 99.4 vs MPC 108.1 (RL better)", "velocity-noise": "PPO 104.0 vs MPC 102.2 (MPC better)"}


@dataclass
class Args:
    """RL versus MPC on the cart pole, by the same J."""

    algo: str = "SAC"
    total_timesteps: int = 30_000
    n_eval: int = 20
    curve_points: int = 6
    seed: int = 0
    quick: bool = False
    out: str = "litmus-reports/validate_cartpole.json"


args = parse_args(Args)
torch.set_num_threads(1)
algo_kwargs: dict = {}
if args.quick:
    args.total_timesteps, args.n_eval, args.curve_points = 200, 2, 2
    algo_kwargs = {"learning_starts": 50, "policy_kwargs": {"net_arch": [16]}}

results = {}
for scenario in ("constant-bias", "velocity-noise"):
    env = gym.make("gym_litmus/CartPole-v0", scenario=scenario)
    res = gym_litmus.validate(
        env,
        algo=args.algo,
        total_timesteps=args.total_timesteps,
        n_eval=args.n_eval,
        seed=args.seed,
        curve_points=args.curve_points,
        algo_kwargs=algo_kwargs,
    )
    print(f"== {scenario}\n{res}")
    print(f"  ours vs paper: RL {res.rl_mean:.3g} vs MPC {res.mpc_mean:.3g}; paper: {PAPER[scenario]}\n")
    results[scenario] = res.to_dict()

Path(args.out).parent.mkdir(parents=True, exist_ok=True)
Path(args.out).write_text(json.dumps(results, indent=2))
print(f"saved {args.out}")
