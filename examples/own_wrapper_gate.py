"""Your own wrapper around a registered env, gated by ``LitmusCallback`` in front of PPO.

A user adds a wrapper that changes the dynamics (here a constant extra force on the
cart, which the approximate model does not know) and trains on the wrapped env. The gate
must test that env, not the env as registered: it rebuilds the training env from its
spec with every wrapper that records its constructor arguments
(``gymnasium.utils.RecordConstructorArgs``), leaving out SB3's ``Monitor``. A wrapper
that records nothing cannot be rebuilt, and the gate says so and asks for ``env_fn=``
rather than testing something else.

    python examples/own_wrapper_gate.py            # real check, 20k PPO steps if the gate lets it train
    python examples/own_wrapper_gate.py --quick    # tiny settings, seconds
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from _args import gate_check, parse_args
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

import gym_litmus
from gym_litmus.sb3 import LitmusCallback


class ConstantPush(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Adds a constant force (N) to every action: an unmodelled, learnable bias."""

    def __init__(self, env: gym.Env, force: float = 2.0) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, force=force)
        gym.ActionWrapper.__init__(self, env)
        self.force = force

    def action(self, action: np.ndarray) -> np.ndarray:
        return np.asarray(action, np.float32) + np.float32(self.force)


@dataclass
class Args:
    """The SB3 litmus gate on a cart pole wrapped by the user."""

    seed: int = 0
    total_timesteps: int = 20_000
    n_envs: int = 4
    force: float = 2.0
    quick: bool = False
    out: str = "litmus-reports/own_wrapper_gate.json"


if __name__ == "__main__":
    args = parse_args(Args)
    torch.set_num_threads(1)
    gate_model, options, execution = gate_check(args.quick)  # gate_model None: the env's approx_model
    if args.quick:
        args.total_timesteps = 256

    rows = []
    for label, wrapper_class in (("registered env", None), (f"with ConstantPush({args.force} N)", ConstantPush)):
        # 1. the training env, as for any SB3 run: Monitor, then the user's wrapper
        venv = make_vec_env(
            "gym_litmus/CartPole-v0",
            n_envs=args.n_envs,
            env_kwargs={"scenario": "none"},
            wrapper_class=wrapper_class,
            wrapper_kwargs={"force": args.force} if wrapper_class else None,
            seed=args.seed,
        )
        print(
            f"== {label}: the spec's wrappers",
            [w.name for w in venv.get_attr("spec", indices=[0])[0].additional_wrappers],
        )
        model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, seed=args.seed, device="cpu")
        # 2. the gate tests a rebuilt copy of this env, wrappers included
        gate = LitmusCallback(gate_model, seed=args.seed, options=options, execution=execution)
        model.learn(args.total_timesteps, callback=gate)
        r = gate.report
        status = (
            f"STOPPED after {model.num_timesteps} steps" if gate.aborted else f"trained {model.num_timesteps} steps"
        )
        bias = ", ".join(f"x{c.index} {c.mean:+.3g}" for c in r.learnability.columns if c.biased) or "none"
        print(f"  verdict={r.verdict} kappa={r.kappa:.3f} bias: {bias} -> {status}")
        rows.append({"env": label, "verdict": r.verdict, "kappa": r.kappa, "aborted": gate.aborted})
    print(
        "  plausible? The registered env matches the model exactly, so nothing is to gain; the push is a constant\n"
        "  force the model does not know, a bias on v and omega that a learner (or an offset-free MPC) can remove."
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(rows, indent=2))
    print(f"saved {args.out}; gym_litmus {gym_litmus.__version__}")
