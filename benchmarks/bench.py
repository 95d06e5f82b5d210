"""Speed benchmarks of gym_litmus, measured side by side in one run (the machine is shared: read ratios).

    pip install -c constraints.txt -e ".[benchmark]" && python benchmarks/bench.py

Prints every figure of the speed targets beside its target (a summary table at the end):
  1. kappa closed loops (cart pole, N = 20, 200 steps, nominal + oracle): ours (the whole
     closed loop as generated C, and the same graph on CasADi's virtual machine; RTI;
     stepwise) against a do-mpc loop on the same scenarios, as a ratio, with the kappa
     difference, and the time per control step against one SQP iteration's arithmetic;
  2. collection in lockstep: 50 x 200 cart-pole steps, sequential and lockstep;
  3. the first-run compile: how long until the first results (the compile runs in the
     background while CasADi's virtual machine runs), and until the C code is ready;
  4. the CSTR and quadrotor examples, wall seconds;
  5. the main job (``gym-litmus``, three cart-pole checks), wall seconds with a warm cache;
  6. scale-out: kappa scenarios on a Dask LocalCluster against serial (benchmarks/scale_out.py);
and, for reference, the cart-pole check() by phase, 1 versus 2 workers, and the RDC.
It reports and never fails on a time.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor

import casadi as ca
import gymnasium as gym
import numpy as np

import gym_litmus
from gym_litmus import DisturbanceSet, knowledge_advantage, rdc_permutation_null
from gym_litmus.control.closed_loop import run_scenarios, sample_scenario
from gym_litmus.control.compiled import CompiledClosedLoop, sqp_step_function
from gym_litmus.control.jit import OPT_LEVEL_VARIABLE, compiler
from gym_litmus.control.mpc import MPC
from gym_litmus.runtime.seeding import scenario_seed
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


#: (figure, measured, target, met) rows of the summary, filled by the sections.
SUMMARY: list[tuple[str, str, str, str]] = []


def target(figure: str, measured: str, goal: str, met: bool | None) -> None:
    SUMMARY.append((figure, measured, goal, "-" if met is None else ("yes" if met else "NO")))


def section(title: str) -> None:
    print(f"\n== {title}", flush=True)


def arithmetic_floor(model: CartPoleModel) -> float | None:
    """Seconds of one SQP iteration's arithmetic (QP data and Riccati sweep) as generated C, per call."""
    from gym_litmus.control.jit import EAGER_OPT_LEVEL, compile_function
    from gym_litmus.control.nlp import MPCProblem
    from gym_litmus.model.approx import ModelFunctions

    prob = MPCProblem.build(ModelFunctions(model), model.task)
    try:
        qp_data = sqp_step_function(prob).find_function("qp_data")
    except RuntimeError:
        return None
    compiled = compile_function(qp_data, opt_level=EAGER_OPT_LEVEL)  # as the closed loop's
    # CasADi's buffer interface on the nonzeros: no conversion, no densified copies of H and A
    args = [prob.initial_guess(np.zeros(model.nx))] + [np.zeros(compiled.nnz_in(i)) for i in (1, 2, 3)]
    res = [np.zeros(compiled.nnz_out(i)) for i in range(compiled.n_out())]
    buffer, evaluate = compiled.buffer()
    for i, a in enumerate(args):
        buffer.set_arg(i, memoryview(a))
    for i, r in enumerate(res):
        buffer.set_res(i, memoryview(r))
    n = 20_000
    t0 = time.perf_counter()
    for _ in range(n):
        evaluate()
    return (time.perf_counter() - t0) / n


def iterations_per_step(model: CartPoleModel, x0: np.ndarray, w: np.ndarray) -> float:
    """The SQP iterations per control step of one nominal closed-loop episode (the loop's step, counted)."""
    from gym_litmus.control.nlp import MPCProblem
    from gym_litmus.model.approx import ModelFunctions

    fns, task = ModelFunctions(model), model.task
    prob = MPCProblem.build(fns, task)
    step = sqp_step_function(prob, counts=True)
    nx, N = model.nx, task.horizon
    z = np.concatenate([np.tile(x0 / prob.sx, N + 1), prob.initial_guess(np.zeros(nx))[nx * (N + 1) :]])
    lam_g, lam_x, x, total = np.zeros(prob.ng), np.zeros(prob.nz), np.asarray(x0, dtype=float), 0.0
    for t in range(task.n_steps):
        u, z, lam_g, lam_x, _, _, counts = step(x, z, lam_g, lam_x, np.zeros(prob.n_window), float(t == 0))
        total += float(counts[0])
        x = np.asarray(fns.f(x, u, w[t])).ravel()
    return total / task.n_steps


#: The stages of the default check that bench_stages() times, in the order they run:
#: each is a function of gym_litmus.pipeline.stages (the names of STAGE_FUNCTIONS).
STAGES = (
    "pre-flight",
    "collection",
    "identification",
    "kappa (rho, fit beside)",
    "rho",
    "residual fit",
    "realisable split",
    "plant check",
    "sanity",
    "figures",
    "report",
)

#: The function of gym_litmus.pipeline.stages behind each stage. kappa_rho_fit runs rho
#: and the fit beside kappa's batches (with a process pool), realisable runs the plant
#: check beside kappa_irreducible's and kappa_learnable's: their walls hold those.
STAGE_FUNCTIONS = {
    "preflight": "pre-flight",
    "record": "collection",
    "identify": "identification",
    "kappa_rho_fit": "kappa (rho, fit beside)",
    "learnability_of": "rho",
    "fit": "residual fit",
    "realisable": "realisable split",
    "_plant": "plant check",
    "sanity": "sanity",
    "figures": "figures",
    "report": "report",
}


class _StageClock:
    """Wall and CPU seconds per stage, and closed-loop episodes run as C, on the VM and stepwise.

    The check runs some stages side by side (kappa's batches on the pool while rho and the
    fit run in this process; kappa_irreducible's and kappa_learnable's while the plant
    check runs): the walls of stages that ran side by side overlap. CPU seconds are this
    thread's (``time.thread_time``; the workers' are not counted), and each thread has its
    own current stage.
    """

    def __init__(self) -> None:
        self.wall = dict.fromkeys(STAGES, 0.0)
        self.cpu = dict.fromkeys(STAGES, 0.0)
        self.episodes = {stage: {"C": 0, "VM": 0, "stepwise": 0} for stage in STAGES}
        self._here = threading.local()

    @property
    def current(self) -> str | None:
        return getattr(self._here, "stage", None)

    @current.setter
    def current(self, stage: str | None) -> None:
        self._here.stage = stage

    def timed(self, stage_of, fn):
        def wrapper(*args, **kwargs):
            stage = stage_of(args, kwargs)
            outer, self.current = self.current, stage
            w0, c0 = time.perf_counter(), time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.wall[stage] += time.perf_counter() - w0
                self.cpu[stage] += time.thread_time() - c0
                self.current = outer

        return wrapper

    def count(self, kind: str, n: int) -> None:
        if self.current is not None:
            self.episodes[self.current][kind] += n


def profile_check(make_env, make_model, check_kwargs=None) -> tuple[_StageClock, float, object]:
    """One default check() with every stage timed (wall, CPU) and its closed-loop episodes counted."""
    import importlib

    from gym_litmus.control import closed_loop
    from gym_litmus.measure import realisable

    stages = importlib.import_module("gym_litmus.pipeline.stages")
    clock = _StageClock()
    saved = {}
    for name, stage in STAGE_FUNCTIONS.items():
        saved[name] = getattr(stages, name)  # an AttributeError here: a stage was renamed, update STAGE_FUNCTIONS
        setattr(stages, name, clock.timed(lambda a, k, stage=stage: stage, saved[name]))
    run, trajectory = CompiledClosedLoop.run, closed_loop.ClosedLoopRunner.trajectory
    traced = closed_loop.ClosedLoopRunner.traced

    def counted_run(self, x0s, ws, oracle):
        clock.count("C" if self.compiled_ready else "VM", len(x0s))
        return run(self, x0s, ws, oracle)

    def counted_trajectory(self, *a, **k):
        clock.count("stepwise", 1)
        return trajectory(self, *a, **k)

    def counted_traced(self, x0s, *a, **k):
        out = traced(self, x0s, *a, **k)
        clock.count("C", sum(e is not None for e in out))  # the compiled step, the VM between steps
        return out

    lockstep = realisable._episodes_lockstep

    def counted_lockstep(envs, *a, **k):
        clock.count("stepwise", len(envs))  # the MPC from Python, batched over the episodes
        return lockstep(envs, *a, **k)

    CompiledClosedLoop.run, closed_loop.ClosedLoopRunner.trajectory = counted_run, counted_trajectory
    closed_loop.ClosedLoopRunner.traced = counted_traced
    realisable._episodes_lockstep = counted_lockstep
    try:
        env = make_env()
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            report = gym_litmus.check(
                env,
                make_model(env),
                seed=0,
                execution=gym_litmus.ExecutionOptions(progress=False),
                **(check_kwargs or {}),
            )
        total = time.perf_counter() - t0
        # the model's closed loops run in worker processes: their counts come from the report
        split = {"C": 0, "VM": 0, "stepwise": 0}
        for stage, result in (
            ("kappa (rho, fit beside)", report.knowledge),
            ("realisable split", report.irreducible),
            ("realisable split", report.learnable),
        ):
            if result is None or (stage == "realisable split" and result is report.knowledge):
                continue
            st = result.solver
            counts = {"C": st.n_c_episodes, "VM": st.n_vm_episodes, "stepwise": 2 * st.n_rerun}
            if stage == "realisable split":
                split = {k: split[k] + v for k, v in counts.items()}
                counts = split
            clock.episodes[stage] = counts
    finally:
        for name, fn in saved.items():
            setattr(stages, name, fn)
        CompiledClosedLoop.run, closed_loop.ClosedLoopRunner.trajectory = run, trajectory
        closed_loop.ClosedLoopRunner.traced = traced
        realisable._episodes_lockstep = lockstep
    return clock, total, report


def _third_party_pendulum():
    """gymnasium's MuJoCo InvertedPendulum-v5 with the user's model of examples/inverted_pendulum.py."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, os.path.join(here, "examples"))
    import inverted_pendulum

    return (lambda: gym.make("InvertedPendulum-v5")), inverted_pendulum.user_model


def _third_party_double_pendulum():
    """gymnasium's MuJoCo InvertedDoublePendulum-v5 with the user's model of examples/inverted_double_pendulum.py."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, os.path.join(here, "examples"))
    import inverted_double_pendulum as idp

    return (lambda: gym.make(idp.ENV_ID)), idp.user_model, {"state_fn": idp.double_pendulum_state}


#: The cases bench_stages() can run (``--cases``).
STAGE_CASES = ("cartpole", "cstr", "quadrotor", "mujoco", "double-pendulum")


def bench_stages(which: Sequence[str] = STAGE_CASES) -> None:
    section("1. the default check() per stage: wall / CPU seconds, closed-loop episodes as C / VM / stepwise")
    cases = []
    if "cartpole" in which:
        cases += [
            (f"cart pole, {sc}", (lambda sc=sc: gym.make("gym_litmus/CartPole-v0", scenario=sc)), None, 3.0)
            for sc in ("velocity-noise", "state-noise", "constant-bias")
        ]
    if "cstr" in which:
        cases.append(("CSTR", lambda: gym.make("gym_litmus/CSTR-v0"), None, 60.0))
    if "quadrotor" in which:
        cases.append(("quadrotor", lambda: gym.make("gym_litmus/Quadrotor2D-v0"), None, 20.0))
    if "mujoco" in which:
        try:
            make_env, make_model = _third_party_pendulum()
            make_env().close()
            cases.append(("MuJoCo InvertedPendulum-v5 (user model)", make_env, make_model, None))
        except Exception as exc:  # noqa: BLE001  (MuJoCo is optional here)
            print(f"MuJoCo InvertedPendulum-v5 skipped: {exc!r}")
    if "double-pendulum" in which:
        try:
            make_env, make_model, kwargs = _third_party_double_pendulum()
            make_env().close()
            cases.append(("MuJoCo InvertedDoublePendulum-v5 (user model)", make_env, make_model, 120.0, kwargs))
        except Exception as exc:  # noqa: BLE001
            print(f"MuJoCo InvertedDoublePendulum-v5 skipped: {exc!r}")
    for label, make_env, make_model, goal, *extra in cases:
        kwargs = extra[0] if extra else None
        model_of = make_model or (lambda env: env.unwrapped.approx_model)
        profile_check(make_env, model_of, kwargs)  # warms the compile cache (a first run compiles in the background)
        from concurrent.futures import wait as futures_wait

        from gym_litmus.control.jit import _compiles, start_later_compiles

        start_later_compiles()  # as an exit that waits does (the CLI's), so that the timed run finds the C code
        _, pending = futures_wait(_compiles().unfinished(), timeout=600)
        if pending:  # seen once after the double pendulum: the compile thread idle, a future never done
            print(f"  {len(pending)} compiles not done after 600 s: the timed run may use the VM for them")
        clock, total, report = profile_check(make_env, model_of, kwargs)
        print(f"\n{label}: {total:.1f} s, verdict {report.verdict}")
        print(f"  {'stage':24s} {'wall s':>8s} {'CPU s':>8s} {'C':>6s} {'VM':>6s} {'stepwise':>8s}")
        for stage in STAGES:
            e = clock.episodes[stage]
            print(
                f"  {stage:24s} {clock.wall[stage]:8.2f} {clock.cpu[stage]:8.2f} {e['C']:6d} {e['VM']:6d} "
                f"{e['stepwise']:8d}"
            )
        print(
            "  (kappa's wall holds rho's and the fit's, the realisable split's (kappa_irreducible, kappa_learnable)"
            " the plant check's: they ran beside)"
        )
        share = clock.wall["figures"] / total
        target(
            f"{label}: default check, warm cache",
            f"{total:.1f} s",
            f"<= {goal:.0f} s" if goal else "-",
            None if goal is None else total <= goal,
        )
        target(f"{label}: figure data share", f"{100 * share:.1f} %", "<= 5 %", share <= 0.05)


def bench_closed_loops(model: CartPoleModel, n_dompc: int, n_ours: int) -> None:
    section(f"1. kappa closed loops, cart pole, N = 20, 200 steps, nominal + oracle (do-mpc on {n_dompc} scenarios)")
    task, root = model.task, np.random.SeedSequence(0)
    jobs = [(i, scenario_seed(root, i)) for i in range(n_ours)]
    scenarios = [sample_scenario(seed, task, W_STATE_NOISE) for _, seed in jobs]
    x0s, ws = np.stack([x for x, _ in scenarios]), np.stack([w for _, w in scenarios])
    t0 = time.perf_counter()
    ref = [(do_mpc_costs(model, x0, w, False), do_mpc_costs(model, x0, w, True)) for x0, w in scenarios[:n_dompc]]
    t_dompc = (time.perf_counter() - t0) / n_dompc
    k_dompc = float(np.mean([1 - o / n for n, o in ref]))
    rows: list[tuple[str, float, float]] = [("do-mpc loop (IPOPT)", t_dompc, k_dompc)]
    has_cc = compiler() is not None
    # The last row: the same C at -O1, the level of every compile before jit.EAGER_OPT_LEVEL.
    configurations = [("compiled", 4, True, None), ("compiled", 4, False, None), ("rti", 1, True, None)]
    configurations += [("rti", 1, False, None), ("compiled", 4, True, "1")]
    if not has_cc:
        configurations = [c for c in configurations if not c[2]]
    if os.environ.get(OPT_LEVEL_VARIABLE):  # it sets every level: nothing to compare
        configurations = [c for c in configurations if c[3] is None]
    built = []
    for name, iterations, jit, level in configurations:
        if level is not None:
            os.environ[OPT_LEVEL_VARIABLE] = level
        try:
            loop = CompiledClosedLoop(model, task, iterations=iterations, jit=jit, wait_for_compile=True)
        finally:
            if level is not None:
                del os.environ[OPT_LEVEL_VARIABLE]
        loop.run(x0s[:1], ws[:1], False)  # built and compiled outside the timing
        built.append((name, jit, level, loop, [], []))
    # Best of three calls, as the kappa stage's later batches run (the first call of a batch
    # size also touches its memory for the first time: printed beside), the C loops' calls
    # in turn so that a busy minute slows each alike; the VM's once.
    for r in range(3):
        for _, jit, _, loop, calls, kappas in built:
            if jit or r == 0:
                t0 = time.perf_counter()
                J_nom = loop.run(x0s, ws, False)[0]
                J_or = loop.run(x0s, ws, True)[0]
                calls.append((time.perf_counter() - t0) / n_ours)
                kappas.append(float(np.mean(1 - J_or[:n_dompc] / J_nom[:n_dompc])))
    for name, jit, level, _, calls, kappas in built:
        per = min(calls)
        where = ("C (whole loop)" + (f", -O{level}" if level else "")) if jit else "CasADi VM"
        if jit:
            print(f"ours, {name}, {where}: {calls[0] * 1e3:.2f} ms per scenario in the first call, ", end="")
            print(f"{per * 1e3:.2f} the best of 3")
        rows.append((f"ours, {name}, {where}", per, kappas[-1]))
    run_scenarios(model, task, W_STATE_NOISE, jobs[:1], loop="stepwise", jit=has_cc)  # built outside the timing
    if has_cc:  # and its step's C compile (shared by every MPC of the problem) finished
        MPC(model, task, solver="compiled", jit=True)._compiled._future.result()
    t0 = time.perf_counter()
    res, _ = run_scenarios(model, task, W_STATE_NOISE, jobs[:n_dompc], loop="stepwise", jit=has_cc)
    per = (time.perf_counter() - t0) / n_dompc
    rows.append(("ours, stepwise (MPC from Python)", per, float(np.mean([r.delta for r in res]))))
    head = f"{'configuration':38s} {'s/scenario':>11s} {'us/step':>8s} {'vs do-mpc':>10s}"
    print(f"{head} {'kappa (same scenarios)':>23s} {'|dk|':>9s}")
    for name, per, k in rows:
        us = per / (2 * task.n_steps) * 1e6
        print(f"{name:38s} {per:11.5f} {us:8.1f} {t_dompc / per:9.0f}x {k:23.12f} {abs(k - k_dompc):9.1e}")
    _, best, kappa = rows[1]
    target("kappa loops vs do-mpc (converged, C)", f"{t_dompc / best:.0f}x", ">= 1000x", t_dompc / best >= 1000)
    target("kappa difference to do-mpc", f"{abs(kappa - k_dompc):.1e}", "<= 1e-10", abs(kappa - k_dompc) <= 1e-10)
    if has_cc:
        floor = arithmetic_floor(model)
        if floor is not None:
            us = best / (2 * task.n_steps) * 1e6
            k = iterations_per_step(model, x0s[0], ws[0])
            print(
                f"one SQP iteration's arithmetic (QP data + Riccati sweep, generated C, timed alone through "
                f"CasADi's buffer interface): {floor * 1e6:.1f} us; a step of the first nominal episode takes "
                f"{k:.2f} iterations on average: floor ~{k * floor * 1e6:.1f} us/step against {us:.1f} measured"
            )
            target("kappa loop time per control step", f"{us:.1f} us", f"floor ~{k * floor * 1e6:.1f} us", None)


def bench_collection() -> None:
    section("2. collection: 50 x 200 cart-pole steps, sequential and lockstep (benchmarks/bench_collection.py)")
    import bench_collection

    rows = bench_collection.run()
    for label, seconds, note in rows:
        print(f"{label:40s} {seconds:8.3f} s  {note}")
    lockstep = [s for label, s, _ in rows if label == "collection, lockstep"]
    if lockstep:
        target("collection 50 x 200 steps, lockstep", f"{min(lockstep):.2f} s", "<= 0.3 s", min(lockstep) <= 0.3)


def bench_first_compile(model: CartPoleModel) -> None:
    section("3. first-run compile of the cart-pole closed loop (a fresh cache)")
    if compiler() is None:
        print("no C compiler: skipped")
        return
    os.environ["GYM_LITMUS_CACHE"] = tempfile.mkdtemp(prefix="gym_litmus_bench_first_")
    task, root = model.task, np.random.SeedSequence(1)
    sc = [sample_scenario(scenario_seed(root, i), task, W_STATE_NOISE) for i in range(4)]
    x0s, ws = np.stack([x for x, _ in sc]), np.stack([w for _, w in sc])
    t0 = time.perf_counter()
    loop = CompiledClosedLoop(model, task, jit=True, cold_iterations=21)  # not the cached step: built afresh
    loop.run(x0s, ws, False)  # on the VM while the compiler runs
    t_first = time.perf_counter() - t0
    loop.wait_for_compile = True
    loop.run(x0s[:1], ws[:1], False)
    t_compile = time.perf_counter() - t0
    print(
        f"first batch of 4 episodes done after {t_first:.2f} s (VM, while compiling); C ready after {t_compile:.1f} s"
    )
    target(
        "first-run compile hidden: first results after",
        f"{t_first:.2f} s (C after {t_compile:.1f} s)",
        "<= 1 s or hidden",
        None,
    )


def bench_examples() -> None:
    section("4. the CSTR and quadrotor examples (full settings), wall seconds")
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for script, goal in (("cstr.py", 60.0), ("quadrotor2d.py", None)):
        t0 = time.perf_counter()
        done = subprocess.run(
            [sys.executable, os.path.join(here, "examples", script)],
            capture_output=True,
            text=True,
            cwd=tempfile.mkdtemp(),
        )
        wall = time.perf_counter() - t0
        lines = [ln.strip() for ln in done.stdout.splitlines() if "ours vs paper" in ln or "needed a fallback" in ln]
        print(f"examples/{script}: {wall:.1f} s (exit {done.returncode}) {' | '.join(lines[:3])}")
        goal_text = f"<= {goal:.0f} s" if goal else "-"
        target(f"examples/{script} wall", f"{wall:.1f} s", goal_text, None if goal is None else wall <= goal)


def bench_main_job() -> None:
    section("5. the main job: gym-litmus (three cart-pole checks), wall seconds from a shell, warm cache")
    # through this interpreter, so that a venv whose bin is not on PATH is measured too
    command = [sys.executable, "-m", "gym_litmus"]
    # warms the cache: its exit waits for every compile, as a 60 s default wait may leave one for the timed run
    warm_env = dict(os.environ, GYM_LITMUS_EXIT_COMPILE_WAIT="600")
    subprocess.run(command, capture_output=True, cwd=tempfile.mkdtemp(), env=warm_env)
    t0 = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, cwd=tempfile.mkdtemp())
    wall = time.perf_counter() - t0
    print(f"gym-litmus: {wall:.1f} s (exit {done.returncode})")
    target("main job gym-litmus, warm cache", f"{wall:.1f} s", "<= 10 s", wall <= 10.0)
    for label, code, goal in (
        ("python -c 'import gym_litmus'", [sys.executable, "-c", "import gym_litmus"], 0.5),
        ("gym-litmus --help", [sys.executable, "-m", "gym_litmus", "--help"], 1.0),
    ):
        subprocess.run(code, capture_output=True)
        t0 = time.perf_counter()
        subprocess.run(code, capture_output=True)
        wall = time.perf_counter() - t0
        target(label, f"{wall:.2f} s", f"<= {goal} s", wall <= goal)


def bench_scale_out(n: int) -> None:
    section(f"6. scale-out: {n} kappa scenarios on a Dask LocalCluster, 2 worker processes (benchmarks/scale_out.py)")
    import scale_out

    rows = scale_out.run(n_scenarios=n, n_workers=2)
    for label, value, _ in rows:
        if "identical" in label.lower():
            target(f"{n} scenarios on Dask: {label}", f"{value}", "bit-identical", bool(value))


def bench_check(n_workers: int) -> None:
    section(f"2. full cart-pole check() on defaults, {n_workers} worker(s), wall seconds by phase (C code cached)")
    cols = ("collect", "identify", "kappa", "rho", "total", "scenarios", "kappa")
    print(f"{'scenario':16s} " + " ".join(f"{c:>9s}" for c in cols))
    for scenario in ("velocity-noise", "state-noise", "constant-bias"):
        env = gym.make("gym_litmus/CartPole-v0", scenario=scenario)
        r = gym_litmus.check(env, seed=0, execution=gym_litmus.ExecutionOptions(n_workers=n_workers, progress=False))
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
    p.add_argument("--scale-out-scenarios", type=int, default=10_000)
    sections = ["stages", "loops", "collection", "compile", "examples", "main", "scale-out", "check", "workers", "rdc"]
    p.add_argument("--skip", nargs="*", default=[], choices=sections)
    p.add_argument("--cases", nargs="*", default=list(STAGE_CASES), choices=STAGE_CASES, help="of the stages section")
    args = p.parse_args()
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the sibling benchmark modules
    os.environ["GYM_LITMUS_CACHE"] = tempfile.mkdtemp(prefix="gym_litmus_bench_")
    print(f"cores: {os.cpu_count()}, gym_litmus {gym_litmus.__version__}, casadi {ca.__version__}")
    model = CartPoleModel()
    runs = {
        "stages": lambda: bench_stages(args.cases),
        "loops": lambda: bench_closed_loops(model, args.do_mpc_scenarios, args.scenarios),
        "collection": bench_collection,
        "compile": lambda: bench_first_compile(model),
        "examples": bench_examples,
        "main": bench_main_job,
        "scale-out": lambda: bench_scale_out(args.scale_out_scenarios),
        "check": lambda: bench_check(n_workers=os.cpu_count() or 1),
        "workers": lambda: bench_workers(model, args.scenarios),
        "rdc": bench_rdc,
    }
    for name in sections:
        if name not in args.skip:
            runs[name]()
    section("summary: every figure beside its target")
    print(f"{'figure':52s} {'measured':>30s} {'target':>18s} {'met':>4s}")
    for figure, measured, goal, met in SUMMARY:
        print(f"{figure:52s} {measured:>30s} {goal:>18s} {met:>4s}")


if __name__ == "__main__":
    main()
