"""Put the litmus gate in front of PPO on each cart-pole scenario, and show which runs it stopped.

python examples/sb3_gate.py            # real check, 20k PPO steps where the gate lets it train
python examples/sb3_gate.py --quick    # tiny settings, seconds
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from _args import gate_check, parse_args
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

import gym_litmus  # noqa: F401  (registers the envs)
from gym_litmus.sb3 import LitmusCallback


@dataclass
class Args:
    """The SB3 litmus gate on the cart pole."""

    seed: int = 0
    total_timesteps: int = 20_000
    n_envs: int = 4
    quick: bool = False
    out: str = "litmus-reports/sb3_gate.json"


args = parse_args(Args)
torch.set_num_threads(1)
gate_model, options, execution = gate_check(args.quick)  # gate_model None: the env's approx_model
if args.quick:
    args.total_timesteps = 256

rows = []
for scenario in ("velocity-noise", "state-noise", "constant-bias"):
    # 1. the training env, as for any SB3 run
    venv = make_vec_env("gym_litmus/CartPole-v0", n_envs=args.n_envs, env_kwargs={"scenario": scenario}, seed=args.seed)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, seed=args.seed, device="cpu")
    # 2. the gate: runs the litmus test on a copy of the training env when learn() starts
    gate = LitmusCallback(gate_model, seed=args.seed, options=options, execution=execution)
    model.learn(args.total_timesteps, callback=gate)
    # 3. learn() returns normally either way; the gate says whether it stopped training
    status = f"STOPPED after {model.num_timesteps} steps" if gate.aborted else f"trained {model.num_timesteps} steps"
    print(f"{scenario:15s} verdict={gate.report.verdict:23s} kappa={gate.report.kappa:.3f} -> {status}")
    if gate.aborted:
        print(f"{'':15s} {gate.abort_reason}")
    rows.append(
        {
            "scenario": scenario,
            "verdict": gate.report.verdict,
            "kappa": gate.report.kappa,
            "rho": gate.report.rho,
            "aborted": gate.aborted,
            "timesteps": model.num_timesteps,
        }
    )
    venv.close()

Path(args.out).parent.mkdir(parents=True, exist_ok=True)
Path(args.out).write_text(json.dumps(rows, indent=2))
print(f"saved {args.out}")
