"""Confirm the verdicts with real RL training: a trained agent beside the nominal, corrected and true-model MPCs.

For each benchmark case the litmus test runs first (``gym_litmus.check``, with the plant's
true model, so the plant check also measures what exact model knowledge is worth). Then,
on the same initial states and env seeds (drawn from the task's X0), four controllers
are scored by the task's J (:mod:`gym_litmus.measure.rollout`):

- the nominal MPC (``report.policy("nominal")``, plans with the model);
- the corrected MPC (``report.policy("corrected")``, plans with the model plus the
  learnt correction: what the report hands over without training);
- the true-model MPC (plans with the plant's own equations: the ground truth);
- an SB3 agent (SAC by default; PPO where a case says so) trained for a stated budget
  of env steps, one agent per seed, on the env's own reward (minus the stage cost),
  with observations normalised (``VecNormalize``, frozen when scored).

Each figure comes with a 95 % bootstrap interval: over episodes for the MPCs, over seeds
and episodes for the agent (both resampled), and the gains are paired on the episodes.
How to read them: training was worth it where the agent beats the corrected MPC (the
handed-over fix costs no training); the true-model MPC shows what any model knowledge
could still add. The script prints numbers, not a yes or no: an agent that loses at a
small budget says little about a larger one.

Each case's results are written to ``<out>/<case>.json`` (atomically) as it finishes,
with its settings and a SHA-256 of its content; a rerun with the same settings loads and
verifies them instead of training again (resumable). A file written with other settings,
edited or damaged is refused, naming the file (``--redo CASE`` recomputes it).

    python benchmarks/rl_confirmation.py                      # every case, the stated budget (hours)
    python benchmarks/rl_confirmation.py --only cartpole-constant-bias --budget 20000 --seeds 2
    python benchmarks/rl_confirmation.py --quick              # a few hundred steps: the plumbing, not a result

Torch runs on one thread (small networks on busy cores run slower with more).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import gym_litmus
from gym_litmus.control.mpc import MPC
from gym_litmus.control.policy import MPCPolicy
from gym_litmus.data.recording import atomic_write
from gym_litmus.data.reset import InitialStateSetter, make_to_state
from gym_litmus.measure.realisable import N_BOOTSTRAP
from gym_litmus.measure.rollout import initial_states, paired_gain, rollouts

sys.path.insert(0, str(Path(__file__).resolve().parent))  # validity.py's true models, beside this file

#: Format tag of a case's result file.
FORMAT = "gym_litmus.rl_confirmation/1"
DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "rl_confirmation"
#: The stated budget: env steps of training per seed, seeds, evaluation episodes.
BUDGET, SEEDS, N_EVAL = 100_000, 3, 20
#: ``--quick``: enough to run every line, far too little to learn anything.
QUICK = {"budget": 300, "seeds": 1, "n_eval": 2}
QUICK_CHECK = {"n_trajectories": 4, "batch_size": 4, "min_batches": 2, "max_batches": 2, "n_plant_episodes": 2}


@dataclass(frozen=True)
class Case:
    """A benchmark: how to make its env, its model and the plant's true model, and which agent to train."""

    name: str
    make: Callable[[], tuple[gym.Env, Any, Any]]
    algo: str = "SAC"
    algo_kwargs: dict[str, Any] = field(default_factory=dict)


def _cartpole(scenario: str, true_model: Callable[[], Any]) -> Callable[[], tuple[gym.Env, Any, Any]]:
    def make() -> tuple[gym.Env, Any, Any]:
        from gym_litmus_envs.cartpole import CartPoleModel

        return gym.make("gym_litmus/CartPole-v0", scenario=scenario), CartPoleModel(), true_model()

    return make


def _cstr() -> tuple[gym.Env, Any, Any]:
    from gym_litmus_envs.cstr import TRUE_PARAMS, CSTRModel

    env = gym.make("gym_litmus/CSTR-v0")
    return env, env.unwrapped.approx_model, CSTRModel(**TRUE_PARAMS)


def _quadrotor(scenario: str) -> Callable[[], tuple[gym.Env, Any, Any]]:
    def make() -> tuple[gym.Env, Any, Any]:
        from validity import QuadrotorTrue

        from gym_litmus_envs.quadrotor2d import Quadrotor2DModel

        return (
            gym.make("gym_litmus/Quadrotor2D-v0", scenario=scenario),
            Quadrotor2DModel(scenario),
            QuadrotorTrue(scenario),
        )

    return make


def _cartpole_model() -> Any:
    from gym_litmus_envs.cartpole import CartPoleModel

    return CartPoleModel()


def _biased_cartpole() -> Any:
    from validity import CartPoleVariant

    return CartPoleVariant(bias=0.005)


def _validity_cartpole(wrapper: str, true_model: Callable[[], Any]) -> Callable[[], tuple[gym.Env, Any, Any]]:
    """A case of ``benchmarks/validity.py``: the exact cart pole's env in one of its plant wrappers."""

    def make() -> tuple[gym.Env, Any, Any]:
        import validity

        from gym_litmus_envs.cartpole import CartPoleModel

        return validity.cartpole("none", getattr(validity, wrapper)), CartPoleModel(), true_model()

    return make


def _pushed_cartpole() -> Any:
    from validity import CartPoleVariant

    return CartPoleVariant(offset=2.0)


def _asymmetric_cartpole() -> Any:
    from validity import NonsmoothCartPole

    return NonsmoothCartPole("asymmetric")


CASES = [
    Case("cartpole-velocity-noise", _cartpole("velocity-noise", _cartpole_model)),
    Case("cartpole-state-noise", _cartpole("state-noise", _cartpole_model)),
    Case("cartpole-constant-bias", _cartpole("constant-bias", _biased_cartpole)),
    Case("cstr", _cstr),
    Case("quadrotor", _quadrotor("standard")),
    Case("quadrotor-near-ground", _quadrotor("near-ground")),
    # the validity benchmark's cases whose verdict is rl-recommended (a plant wrapper on the exact cart pole)
    Case("cartpole-push-2N", _validity_cartpole("ConstantPush", _pushed_cartpole)),
    Case("cartpole-asymmetric-actuator", _validity_cartpole("Asymmetric", _asymmetric_cartpole)),
]


# --- one case -----------------------------------------------------------------------------------
def _interval(samples: np.ndarray) -> list[float]:
    lo, hi = np.quantile(samples, [0.025, 0.975])
    return [float(lo), float(hi)]


def _mean_ci(j: np.ndarray, idx: np.ndarray) -> dict[str, Any]:
    """Mean J of one controller over episodes, with its bootstrap interval (resampled episodes ``idx``)."""
    return {"mean": float(j.mean()), "ci": _interval(j[idx].mean(axis=1)), "costs": [float(v) for v in j]}


def _train(case: Case, env_fn: Callable[[], gym.Env], budget: int, seed: int, quick: bool) -> tuple[Any, Any, float]:
    """An SB3 agent trained for ``budget`` env steps on ``env_fn()``'s reward, and its VecNormalize."""
    import stable_baselines3
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: Monitor(env_fn())]), norm_obs=True, norm_reward=False)
    venv.seed(seed)
    kwargs: dict[str, Any] = {"verbose": 0, "device": "cpu", "seed": seed, **case.algo_kwargs}
    if quick:
        kwargs["policy_kwargs"] = {"net_arch": [16]}
        if case.algo == "SAC":
            kwargs.update(learning_starts=100, batch_size=32)
        elif case.algo == "PPO":
            kwargs.update(n_steps=64, batch_size=32, n_epochs=1)
    agent = getattr(stable_baselines3, case.algo)("MlpPolicy", venv, **kwargs)
    t0 = time.perf_counter()
    agent.learn(budget)
    venv.training = False  # frozen statistics from here on
    return agent, venv, time.perf_counter() - t0


def run_case(case: Case, settings: dict[str, Any]) -> dict[str, Any]:
    """The check, the four controllers on the same initial states, and their intervals."""
    from gym_litmus.sb3 import RawObservationAgent

    quick = settings["quick"]
    env, model, true_model = case.make()
    options = gym_litmus.CheckOptions.of(**(QUICK_CHECK if quick else {}))
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # few kappa batches (quick) do not converge
        report = gym_litmus.check(
            env,
            model,
            true_model=true_model,
            seed=settings["seed"],
            options=options,
            execution=gym_litmus.ExecutionOptions(progress=False),
        )
    check_seconds = time.perf_counter() - t0
    task = report.handover.task
    ss_eval, ss_agents, ss_boot = np.random.SeedSequence(settings["seed"]).spawn(3)
    x0s, env_seeds = initial_states(task, settings["n_eval"], ss_eval)
    setter = InitialStateSetter(make_to_state(None))

    def fresh_env() -> gym.Env:  # the case's own env, wrappers included (gym.make(env.spec) drops them)
        return case.make()[0]

    eval_env = fresh_env()  # a fresh copy: these episodes are not the check's data
    controllers: dict[str, Any] = {
        "nominal MPC": report.policy("nominal"),
        "corrected MPC": report.policy("corrected") if report.correction is not None else report.policy("nominal"),
        "true-model MPC": MPCPolicy(MPC(true_model, task, solver="compiled", jit=report.jit), "true model"),
    }
    J = {name: np.array(rollouts(eval_env, p, task, setter, x0s, env_seeds).costs) for name, p in controllers.items()}
    agent_costs, train_seconds = [], []
    for seed in (int(s) for s in ss_agents.generate_state(settings["seeds"])):
        agent, venv, seconds = _train(case, fresh_env, settings["budget"], seed, quick)
        scored = rollouts(eval_env, RawObservationAgent(agent, venv), task, setter, x0s, env_seeds)
        agent_costs.append(scored.costs)
        train_seconds.append(seconds)
    agent_J = np.array(agent_costs)  # (seeds, episodes)
    rng = np.random.default_rng(ss_boot)
    n_seeds, n_ep = agent_J.shape
    idx_ep = rng.integers(n_ep, size=(N_BOOTSTRAP, n_ep))
    idx_seed = rng.integers(n_seeds, size=(N_BOOTSTRAP, n_seeds))
    # the agent's mean over resampled seeds and episodes; the MPCs' over the same episodes (paired)
    agent_boot = agent_J[idx_seed[:, :, None], idx_ep[:, None, :]].mean(axis=(1, 2))
    out: dict[str, Any] = {name: _mean_ci(j, idx_ep) for name, j in J.items()}
    out["agent"] = {
        "mean": float(agent_J.mean()),
        "ci": _interval(agent_boot),
        "costs": [[float(v) for v in row] for row in agent_J],
        "seed_means": [float(v) for v in agent_J.mean(axis=1)],
        "train_seconds": train_seconds,
    }
    ref = {name: J[name][idx_ep].mean(axis=1) for name in J}
    gains: dict[str, Any] = {}
    for name in ("corrected MPC", "true-model MPC"):
        g, lo, hi = paired_gain(J["nominal MPC"], J[name], ss_boot.spawn(1)[0])
        gains[f"{name} over nominal MPC"] = {"gain": g, "ci": [lo, hi]}
    for name in ("nominal MPC", "corrected MPC", "true-model MPC"):
        boot = 1 - agent_boot / np.where(ref[name] > 0, ref[name], np.inf)
        gains[f"agent over {name}"] = {"gain": float(1 - agent_J.mean() / J[name].mean()), "ci": _interval(boot)}
    p = report.plant
    return {
        "verdict": report.verdict,
        "plant_gain": None if p is None else [p.gain, p.ci_low, p.ci_high],
        "true_gain": None if p is None or p.true_gain is None else [p.true_gain, p.true_ci_low, p.true_ci_high],
        "algo": case.algo,
        "controllers": out,
        "gains": gains,
        "check_seconds": check_seconds,
    }


# --- the files ---------------------------------------------------------------------------------
class ResultError(Exception):
    """A result file that cannot be trusted: another format or settings, edited, damaged."""


def _digest(body: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()).hexdigest()


def save(path: Path, case: str, settings: dict[str, Any], results: dict[str, Any]) -> None:
    body = {"format": FORMAT, "case": case, "settings": settings, "results": results}
    text = json.dumps({**body, "sha256": _digest(body)}, indent=1, allow_nan=False) + "\n"
    atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def _finite_numbers(value: Any, where: str) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _finite_numbers(v, f"{where}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _finite_numbers(v, f"{where}[{i}]")
    elif isinstance(value, float) and not math.isfinite(value):
        raise ResultError(f"{where} is {value}, not a finite number")


def load(path: Path, case: str, settings: dict[str, Any]) -> dict[str, Any]:
    """A case's saved results, verified: format, case, settings, digest, finite numbers, one cost per episode."""

    def refuse(why: str) -> ResultError:
        return ResultError(f"{path}: {why}; rerun with --redo {case} to recompute it")

    def no_constant(literal: str) -> None:
        raise refuse(f"{literal} is not JSON")

    try:
        d = json.loads(path.read_text(encoding="utf-8"), parse_constant=no_constant)
    except (OSError, ValueError) as exc:
        raise refuse(f"cannot be read as JSON ({exc})") from exc
    if not isinstance(d, dict) or set(d) != {"format", "case", "settings", "results", "sha256"}:
        raise refuse("not a result file of this script")
    body = {k: d[k] for k in ("format", "case", "settings", "results")}
    if d["format"] != FORMAT or d["case"] != case:
        raise refuse(f"format {d['format']!r} of case {d['case']!r}, expected {FORMAT!r} of {case!r}")
    if d["sha256"] != _digest(body):
        raise refuse("its sha256 does not match its content (edited or damaged)")
    if d["settings"] != settings:
        raise refuse(f"written with the settings {d['settings']}, this run has {settings}")
    results = d["results"]
    _finite_numbers(results, "results")
    controllers = results.get("controllers", {})
    for name in ("nominal MPC", "corrected MPC", "true-model MPC"):
        if len(controllers.get(name, {}).get("costs", ())) != settings["n_eval"]:
            raise refuse(f"{name} lacks one cost per evaluation episode")
    agent = controllers.get("agent", {}).get("costs", [])
    if len(agent) != settings["seeds"] or any(len(row) != settings["n_eval"] for row in agent):
        raise refuse("the agent lacks one cost per seed and evaluation episode")
    return results


# --- the run -----------------------------------------------------------------------------------
def _row(name: str, c: dict[str, Any]) -> str:
    return f"{name:>16}: J {c['mean']:10.4g}  [{c['ci'][0]:.4g}, {c['ci'][1]:.4g}]"


def report_case(case: str, r: dict[str, Any], settings: dict[str, Any]) -> str:
    c, g = r["controllers"], r["gains"]
    lines = [f"{case}: verdict {r['verdict']}; {r['algo']}, {settings['budget']} env steps x {settings['seeds']} seeds"]
    lines += [_row(name, c[name]) for name in ("nominal MPC", "corrected MPC", "true-model MPC", "agent")]
    lines.append(f"{'':>16}  agent per seed: {', '.join(f'{v:.4g}' for v in c['agent']['seed_means'])}")
    for name, v in g.items():
        lines.append(f"{'':>16}  {name}: {v['gain']:+.1%} [{v['ci'][0]:+.1%}, {v['ci'][1]:+.1%}]")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", choices=[c.name for c in CASES], help="cases to run (default: all)")
    parser.add_argument("--budget", type=int, help=f"env steps of training per seed (default {BUDGET})")
    parser.add_argument("--seeds", type=int, help=f"agents trained per case, one per seed (default {SEEDS})")
    parser.add_argument("--n-eval", type=int, help=f"evaluation episodes, the same for all (default {N_EVAL})")
    parser.add_argument("--seed", type=int, default=0, help="root seed of the check, the episodes and the agents")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="directory of the per-case JSON results")
    parser.add_argument("--redo", nargs="*", default=[], help="cases to recompute even where a result file exists")
    parser.add_argument("--quick", action="store_true", help="a few hundred training steps: the plumbing, not a result")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    defaults = QUICK if args.quick else {"budget": BUDGET, "seeds": SEEDS, "n_eval": N_EVAL}
    settings = {
        "budget": args.budget or defaults["budget"],
        "seeds": args.seeds or defaults["seeds"],
        "n_eval": args.n_eval or defaults["n_eval"],
        "seed": args.seed,
        "quick": bool(args.quick),
    }
    for name in ("budget", "seeds", "n_eval"):
        if settings[name] < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {settings[name]}")
    status = 0
    for case in CASES:
        if args.only and case.name not in args.only:
            continue
        path = args.out / f"{case.name}.json"
        if path.exists() and case.name not in args.redo:
            try:
                results = load(path, case.name, settings)
            except ResultError as exc:
                print(f"REFUSED {exc}", file=sys.stderr, flush=True)
                status = 1
                continue
            print(f"(resumed from {path})")
        else:
            t0 = time.perf_counter()
            results = run_case(case, settings)
            save(path, case.name, settings, results)
            print(f"({time.perf_counter() - t0:.0f} s; written to {path})")
        print(report_case(case.name, results, settings), flush=True)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
