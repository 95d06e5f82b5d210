"""The C compiler's flags, side by side: closed loops compiled with and without the inlining flags, or at -O1 and -O2.

``gym_litmus.control.jit.FLAGS`` adds ``-fno-semantic-interposition -finline-small-functions``
to ``-O1``: CasADi's generated code calls small global helpers (``casadi_sq``,
``casadi_fmax``) thousands of times per evaluation, and GCC does not inline them in a
shared library without both. This script fits a benchmark's correction once (a default
check), then times its two closed loops (the MPC that plans with the correction, and the
nominal MPC on the corrected plant) compiled with the flags and without, in alternating
child processes (the machine is shared: read the ratios), and checks that both give the
same costs bit for bit. With ``--compare opt-level`` the two builds are ``-O1`` and ``-O2``
(both with the flags), and the plain model's closed loop (the kappa loops') is timed too.

Usage::

    python benchmarks/bench_inlining.py                       # the state-noise cart pole
    python benchmarks/bench_inlining.py --env gym_litmus/Quadrotor2D-v0 --scenario ''
    python benchmarks/bench_inlining.py --compare opt-level   # -O1 against -O2
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tempfile
import time

import numpy as np

#: The flags that ask for inlining; the comparison drops them from ``jit.FLAGS``.
INLINING = ("-fno-semantic-interposition", "-finline-small-functions")


def _child(flags: str, compare: str, fit_path: str, env_id: str, scenario: str, episodes: int) -> None:
    """Build (compiling where the cache lacks them) and time the loops; print one JSON line."""
    import gym_litmus.control.jit as jit

    if compare == "inlining" and flags == "without":
        jit.FLAGS = tuple(f for f in jit.FLAGS if f not in INLINING)
    if compare == "opt-level":
        os.environ[jit.OPT_LEVEL_VARIABLE] = "2" if flags == "with" else "1"
    import gymnasium as gym

    import gym_litmus  # noqa: F401  (registers the benchmark envs)
    from gym_litmus.control.compiled import CompiledClosedLoop
    from gym_litmus.fit.correction import CorrectedModel

    env = gym.make(env_id, **({"scenario": scenario} if scenario else {}))
    model = env.unwrapped.approx_model
    task = model.task
    with open(fit_path, "rb") as f:
        fit = pickle.load(f)  # noqa: S301  (written by this script's parent a moment ago)
    twin = CorrectedModel(model, fit, task).parametric()
    opts = dict(jit=True, wait_for_compile=True, compile_later=False)
    loops = {
        "corrected": CompiledClosedLoop(twin, task, **opts),
        "nominal": CompiledClosedLoop(model, task, plant=twin, **opts),
    }
    if compare == "opt-level":
        loops["plain"] = CompiledClosedLoop(model, task, **opts)
    rng = np.random.default_rng(np.random.SeedSequence(0))
    x0 = rng.uniform(task.array("x0_lb"), task.array("x0_ub"), size=(episodes, model.nx))
    ws = rng.normal(size=(episodes, task.n_steps + task.horizon, model.nx)) * np.asarray(fit.leftover_std)
    out = {}
    for name, loop in loops.items():
        t0 = time.perf_counter()
        J = loop.run(x0, ws, oracle=False)[0]  # the first call may wait for the compile
        first = time.perf_counter() - t0
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            again = loop.run(x0, ws, oracle=False)[0]
            times.append(time.perf_counter() - t0)
        out[name] = {
            "ms_per_episode": 1e3 * min(times) / episodes,
            "first_s": first,
            "J": again.tolist(),
            "in_c": loop.last_in_c,
        }
        if not np.array_equal(J, again):
            raise SystemExit(f"{name}: two runs of the same loop differ")
    print(json.dumps(out))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="gym_litmus/CartPole-v0")
    p.add_argument("--scenario", default="state-noise")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument(
        "--compare",
        choices=("inlining", "opt-level"),
        default="inlining",
        help="the inlining flags (with, without), or -O2 (with) against -O1 (without)",
    )
    p.add_argument("--child", choices=("with", "without"), help=argparse.SUPPRESS)
    p.add_argument("--fit", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        _child(args.child, args.compare, args.fit, args.env, args.scenario, args.episodes)
        return
    import gymnasium as gym

    import gym_litmus

    env = gym.make(args.env, **({"scenario": args.scenario} if args.scenario else {}))
    report = gym_litmus.check(
        env, env.unwrapped.approx_model, seed=0, execution=gym_litmus.ExecutionOptions(n_workers=1)
    )
    if report.correction is None or report.correction.null:
        raise SystemExit(f"{args.env} {args.scenario!r}: nothing was learnt, so there is no corrected loop to time")
    fit_path = os.path.join(tempfile.mkdtemp(), "fit.pkl")
    with open(fit_path, "wb") as f:
        pickle.dump(report.correction, f)
    label = f"{args.env} {args.scenario}".strip()
    print(f"{label}: {args.episodes} episodes of {env.unwrapped.approx_model.task.n_steps} steps, min of 3 calls")
    results: dict[str, list[dict]] = {"with": [], "without": []}
    for r in range(args.rounds):
        for flags in ("without", "with"):  # alternate: a busy neighbour slows both alike
            cmd = [sys.executable, __file__, "--child", flags, "--compare", args.compare, "--fit", fit_path]
            cmd += ["--env", args.env]
            cmd += ["--scenario", args.scenario, "--episodes", str(args.episodes)]
            run = subprocess.run(cmd, capture_output=True, text=True, check=True)
            row = json.loads(run.stdout.strip().splitlines()[-1])
            results[flags].append(row)
            what = {"inlining": f"{flags} inlining", "opt-level": "-O2" if flags == "with" else "-O1"}[args.compare]
            print(
                f"  round {r + 1}, {what:16s}: "
                + ", ".join(f"{loop} {row[loop]['ms_per_episode']:7.2f} ms" for loop in row)
                + " per episode"
                + (
                    f" (first call {row['corrected']['first_s']:.1f} s: compiled)"
                    if row["corrected"]["first_s"] > 10
                    else ""
                )
            )
    names = {"inlining": ("without", "with inlining"), "opt-level": ("at -O1", "at -O2")}[args.compare]
    for loop in results["with"][0]:
        w = min(row[loop]["ms_per_episode"] for row in results["with"])
        wo = min(row[loop]["ms_per_episode"] for row in results["without"])
        same = all(a[loop]["J"] == b[loop]["J"] for a in results["with"] for b in results["without"])
        print(
            f"{loop:9s} loop: {wo:.2f} ms {names[0]}, {w:.2f} ms {names[1]}: {wo / w:.2f}x; "
            f"costs bit for bit equal: {same}"
        )


if __name__ == "__main__":
    main()
