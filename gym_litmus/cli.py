"""``gym-litmus``: run the litmus test from the command line.

With no arguments it runs the main job: the cart-pole benchmark, all three disturbance
scenarios of the paper, on the defaults of :func:`gym_litmus.check`.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import gymnasium as gym
import pandas as pd

import gym_litmus

__all__ = ["main"]

DEFAULT_ENV = "gym_litmus/CartPole-v0"
DEFAULT_SCENARIOS = {
    DEFAULT_ENV: ("velocity-noise", "state-noise", "constant-bias"),
    "gym_litmus/Quadrotor2D-v0": ("standard", "near-ground"),
}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gym-litmus", description=__doc__.splitlines()[0])
    p.add_argument("--env", default=DEFAULT_ENV, help=f"registered env id (default {DEFAULT_ENV})")
    p.add_argument("--scenario", action="append", help="env 'scenario' keyword; repeat for several (default: all)")
    p.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    p.add_argument("--n-trajectories", type=int, default=50, help="measured trajectories (default 50)")
    p.add_argument("--w-center", choices=("identified", "zero"), default="identified", help="centre of W")
    p.add_argument(
        "--w-quantile", type=float, default=0.0, help="robust W: trim this fraction from each tail (default 0)"
    )
    p.add_argument("--workers", type=int, default=None, help="processes for the kappa loops (default: all cores)")
    p.add_argument("--loop", choices=("compiled", "rti", "stepwise"), default="compiled", help="kappa closed loops")
    p.add_argument("--no-jit", action="store_true", help="do not compile the MPC to C (slower, same result)")
    p.add_argument("--quick", action="store_true", help="tiny settings for a smoke test (not a real verdict)")
    p.add_argument("--json", type=Path, default=None, help="directory to write one JSON report per run")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(format="  %(message)s")  # say so when the one-time C compile runs
    logging.getLogger("gym_litmus").setLevel(logging.INFO)
    scenarios = args.scenario or DEFAULT_SCENARIOS.get(args.env, (None,))
    options: dict[str, object] = {
        "seed": args.seed,
        "n_trajectories": args.n_trajectories,
        "w_center": args.w_center,
        "w_quantile": args.w_quantile,
        "n_workers": args.workers,
        "loop": args.loop,
        "jit": False if args.no_jit else None,
        "progress": False if args.no_progress else None,
    }
    if args.quick:
        options.update(n_trajectories=3, batch_size=4, min_batches=2, max_batches=2, n_workers=1)
    rows = []
    for scenario in scenarios:
        env = gym.make(args.env) if scenario is None else gym.make(args.env, scenario=scenario)
        model = getattr(env.unwrapped, "approx_model", None)
        if model is None:
            print(f"error: {args.env} has no approx_model attribute; use gym_litmus.check(env, model)", file=sys.stderr)
            return 2
        if args.quick:
            options["task"] = model.task.replace(n_steps=40)
        label = args.env if scenario is None else f"{args.env} [{scenario}]"
        print(f"== {label}", flush=True)
        t0 = time.perf_counter()
        report = gym_litmus.check(env, model, **options)  # type: ignore[arg-type]
        print(report)
        print(f"  wall            {time.perf_counter() - t0:.1f}s\n", flush=True)
        frame = report.to_frame()
        frame.insert(1, "scenario", scenario)
        rows.append(frame)
        if args.json is not None:
            args.json.mkdir(parents=True, exist_ok=True)
            name = (args.env.replace("/", "_") + (f"_{scenario}" if scenario else "")) + ".json"
            (args.json / name).write_text(report.to_json())
        env.close()
    table = pd.concat(rows, ignore_index=True)
    cols = [
        "scenario",
        "verdict",
        "paper_verdict",
        "plant_gain",
        "kappa",
        "kappa_ci_low",
        "kappa_ci_high",
        "rho",
        "rho_null",
        "bias_detected",
        "n_scenarios",
        "seconds",
    ]
    with pd.option_context("display.width", 160, "display.max_columns", 20, "display.precision", 4):
        print(table[cols].to_string(index=False))
    if args.json is not None:
        (args.json / "summary.json").write_text(json.dumps(table.to_dict(orient="records"), indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
