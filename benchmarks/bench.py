"""Speed benchmarks of gym_litmus, measured side by side in one run (the machine is shared: read ratios).

    pip install -c constraints.txt -e ".[benchmark]" && python benchmarks/bench.py

Prints, for the cart pole (N = 20, 200-step episodes, nominal + oracle):
  1. our kappa closed loops (compiled, RTI, stepwise) against a do-mpc MPC loop on the same
     scenarios, as a ratio, with kappa from each;
  2. the full cart-pole check() wall time per scenario, broken down by phase;
  3. the 1- versus 2-worker speedup of the kappa loops;
  4. RDC time at n = 1e4, 1e5, 1e6 (5 + 4 dims).
It reports and never fails on a time.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor

import casadi as ca
import gymnasium as gym
import numpy as np

import gym_litmus
from gym_litmus import DisturbanceSet, knowledge_advantage, rdc_permutation_null
from gym_litmus.closed_loop import run_scenarios, sample_scenario
from gym_litmus.compiled import CompiledClosedLoop
from gym_litmus.jit import compiler
from gym_litmus.knowledge import scenario_seed
from gym_litmus_envs.cartpole import CartPoleModel

W_STATE_NOISE = DisturbanceSet((-0.002,) * 4, (0.002,) * 4)


def do_mpc_costs(model: CartPoleModel, x0: np.ndarray, w: np.ndarray, oracle: bool) -> float:
    """One closed-loop episode with a do-mpc MPC (IPOPT), same NLP, same plant, same J."""
    import do_mpc

    task = model.task
    N, nw = task.horizon, model.nw
    m = do_mpc.model.Model("discrete")
    x = m.set_variable("_x", "x", (4, 1))
    u = m.set_variable("_u", "u", (1, 1))
    wv = m.set_variable("_tvp", "w", (nw, 1))
    m.set_rhs("x", model.f(x, u, wv))
    m.setup()
    mpc = do_mpc.controller.MPC(m)
    mpc.settings.n_horizon = N
    mpc.settings.t_step = model.dt
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
    mpc.set_objective(lterm=task.stage_cost(x, u), mterm=task.terminal_cost(x))
    mpc.set_rterm(u=0.0)
    mpc.bounds["lower", "_u", "u"] = task.u_lb[0]
    mpc.bounds["upper", "_u", "u"] = task.u_ub[0]
    template = mpc.get_tvp_template()
    step = {"k": 0}

    def tvp_fun(t_now: float):  # the oracle sees w_k .. w_{k+N-1}; do-mpc wants N + 1 values
        k = step["k"]
        for j in range(N + 1):
            template["_tvp", j, "w"] = w[k + j] if (oracle and k + j < len(w)) else np.zeros(nw)
        return template

    mpc.set_tvp_fun(tvp_fun)
    mpc.setup()
    xk = x0.copy()
    mpc.x0 = xk
    mpc.set_initial_guess()
    cost = ca.Function("l", [x, u], [task.stage_cost(x, u)])
    J = 0.0
    for k in range(task.n_steps):
        step["k"] = k
        uk = np.asarray(mpc.make_step(xk.reshape(-1, 1))).ravel()
        J += float(cost(xk, uk))
        xk = np.asarray(model.f(ca.DM(xk), ca.DM(uk), ca.DM(w[k]))).ravel()
    return J


def section(title: str) -> None:
    print(f"\n== {title}", flush=True)


def bench_closed_loops(model: CartPoleModel, n_dompc: int, n_ours: int) -> None:
    section(f"1. kappa closed loops, cart pole, N = 20, 200 steps, nominal + oracle (do-mpc on {n_dompc} scenarios)")
    task, root = model.task, np.random.SeedSequence(0)
    jobs = [(i, scenario_seed(root, i)) for i in range(n_ours)]
    rows = []
    t0 = time.perf_counter()
    ref = []
    for _, seed in jobs[:n_dompc]:
        x0, w = sample_scenario(seed, task, W_STATE_NOISE)
        ref.append((do_mpc_costs(model, x0, w, False), do_mpc_costs(model, x0, w, True)))
    t_dompc = (time.perf_counter() - t0) / n_dompc
    k_dompc = float(np.mean([1 - o / n for n, o in ref]))
    rows.append(("do-mpc loop (IPOPT)", t_dompc, k_dompc, None))
    compilers = (False, True) if compiler() is not None else (False,)
    t0 = time.perf_counter()
    if True in compilers:
        CompiledClosedLoop(model, task, jit=True)  # the one-time C compile (the cache is fresh)
    t_compile = time.perf_counter() - t0
    for loop, jit in [("stepwise", j) for j in compilers] + [(lp, j) for lp in ("compiled", "rti") for j in compilers]:
        run_scenarios(model, task, W_STATE_NOISE, jobs[:1], loop=loop, jit=jit)  # build outside the timing
        n = n_dompc if loop == "stepwise" else n_ours
        t0 = time.perf_counter()
        res, stats = run_scenarios(model, task, W_STATE_NOISE, jobs[:n], loop=loop, jit=jit)
        per = (time.perf_counter() - t0) / n
        k_same = float(np.mean([r.delta for r in res[:n_dompc]]))
        rows.append((f"ours, {loop}, {'C' if jit else 'CasADi VM'}", per, k_same, stats))
    print(f"{'configuration':28s} {'s/scenario':>11s} {'vs do-mpc':>10s} {'kappa (same scenarios)':>24s} {'|dk|':>9s}")
    for name, per, k, stats in rows:
        note = "" if stats is None else f"  flagged {stats.n_flagged}, rerun {stats.n_rerun}, qrqp {stats.n_general_qp}"
        print(f"{name:28s} {per:11.4f} {t_dompc / per:9.1f}x {k:24.6f} {abs(k - k_dompc):9.1e}{note}")
    if True in compilers:
        print(f"one-time C compile of the QP data (then cached on disk): {t_compile:.1f}s")
    else:
        print("no C compiler found: compiled-C rows skipped")


def bench_check(n_workers: int) -> None:
    section(f"2. full cart-pole check() on defaults, {n_workers} worker(s), wall seconds by phase (C code cached)")
    cols = ("collect", "identify", "kappa", "rho", "total", "scenarios", "kappa")
    print(f"{'scenario':16s} " + " ".join(f"{c:>9s}" for c in cols))
    for scenario in ("velocity-noise", "state-noise", "constant-bias"):
        env = gym.make("gym_litmus/CartPole-v0", scenario=scenario)
        r = gym_litmus.check(env, seed=0, n_workers=n_workers, progress=False)
        t = r.timings
        phases = " ".join(f"{t[c]:9.2f}" for c in cols[:5])
        print(f"{scenario:16s} {phases} {r.n_scenarios:9d} {r.kappa:9.4f}")


def bench_workers(model: CartPoleModel, n: int) -> None:
    section(f"3. kappa loops on {n} scenarios: 1 versus 2 worker processes")
    kw = dict(seed=1, batch_size=n // 4, min_batches=4, max_batches=4)
    times = {}
    kappas = {}
    for workers in (1, 2):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            if workers == 1:
                knowledge_advantage(model, W_STATE_NOISE, **dict(kw, batch_size=1, min_batches=1, max_batches=1))
                t0 = time.perf_counter()
                kappas[1] = knowledge_advantage(model, W_STATE_NOISE, **kw).kappa
            else:
                with ProcessPoolExecutor(2) as pool:
                    # warm both workers (they build the NLP and loops once), as the 1-worker run is warmed
                    warm = dict(kw, batch_size=2, min_batches=1, max_batches=1)
                    knowledge_advantage(model, W_STATE_NOISE, executor=pool, **warm)
                    t0 = time.perf_counter()
                    kappas[2] = knowledge_advantage(model, W_STATE_NOISE, executor=pool, **kw).kappa
        times[workers] = time.perf_counter() - t0
    print(
        f"1 worker {times[1]:.2f}s, 2 workers {times[2]:.2f}s: speedup {times[1] / times[2]:.2f}; "
        f"kappa identical: {kappas[1] == kappas[2]}"
    )


def bench_rdc() -> None:
    section("4. RDC (20 permutations for the null) on n samples x (5 + 4) dims")
    rng = np.random.default_rng(0)
    for n in (10_000, 100_000, 1_000_000):
        z, r = rng.normal(size=(n, 5)), rng.uniform(size=(n, 4))
        t0 = time.perf_counter()
        gym_litmus.rdc(r, z)
        t_rdc = time.perf_counter() - t0
        t0 = time.perf_counter()
        rdc_permutation_null(r, z)
        print(f"n = {n:>9,d}: rdc {t_rdc:6.2f}s, rdc + 20-permutation null {time.perf_counter() - t0:6.2f}s")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--do-mpc-scenarios", type=int, default=3)
    p.add_argument("--scenarios", type=int, default=40)
    p.add_argument("--skip", nargs="*", default=[], choices=["loops", "check", "workers", "rdc"])
    args = p.parse_args()
    # A fresh cache, so the one-time compile is measured; later sections reuse it.
    os.environ["GYM_LITMUS_CACHE"] = tempfile.mkdtemp(prefix="gym_litmus_bench_")
    print(f"cores: {os.cpu_count()}, gym_litmus {gym_litmus.__version__}, casadi {ca.__version__}")
    model = CartPoleModel()
    if "loops" not in args.skip:
        bench_closed_loops(model, args.do_mpc_scenarios, args.scenarios)
    if "check" not in args.skip:
        bench_check(n_workers=os.cpu_count() or 1)
    if "workers" not in args.skip:
        bench_workers(model, args.scenarios)
    if "rdc" not in args.skip:
        bench_rdc()


if __name__ == "__main__":
    main()
