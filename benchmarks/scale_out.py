"""Scale-out of the kappa closed loops: in-process, a Dask LocalCluster and a process pool, side by side.

    python benchmarks/scale_out.py                    # 10,000 scenarios on 2 workers: minutes on 2 cores
    python benchmarks/scale_out.py --scenarios 400    # a quick look

On the cart pole (N = 20, 200-step episodes, nominal + oracle, W = U(-0.002, 0.002)^4) the
same scenarios run in this process, on a Dask ``LocalCluster`` (worker processes, one
thread each) and on a ``ProcessPoolExecutor``, in batches as :func:`knowledge_advantage`
runs them (one chunk per worker, the next batch submitted before the current one is
awaited). The three paths take turns in rounds, so that their ratios see the same load.
kappa and both costs of every scenario must be bit-identical (exit status 1 if not).

Measured besides: the executor path's overhead per scenario, split into what happens
inside the tasks and outside them (Dask's task stream); its overhead per chunk (chunks
of 1 scenario against chunks of many, empty tasks, a 400 kB argument); each worker's
warm-up (imports, building the NLP and closed loop, loading the compiled C); and from
these a model of a 64-worker cluster. It reports and never fails on a time.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import subprocess
import sys
import time
import warnings
from concurrent.futures import Executor, ProcessPoolExecutor
from typing import Any

import casadi as ca
import numpy as np
from distributed import Client, LocalCluster, get_task_stream

import gym_litmus
from gym_litmus import DisturbanceSet, knowledge_advantage
from gym_litmus.control.closed_loop import PendingScenarios, ScenarioResult, _pack, _run_chunk, _runners, run_scenarios
from gym_litmus.control.jit import resolve_jit
from gym_litmus.control.mpc import SolverStats
from gym_litmus.measure.knowledge import KnowledgeAdvantage
from gym_litmus.runtime.seeding import scenario_seed
from gym_litmus.runtime.workers import executor_workers
from gym_litmus_envs.cartpole import CartPoleModel

#: The cart pole's state-noise set (as in ``bench.py``).
W = DisturbanceSet((-0.002,) * 4, (0.002,) * 4)
#: Root seed of the scenarios.
SEED = 14
#: Workers of the cluster the model extrapolates to.
BIG_CLUSTER = 64
#: Size of the resampled disturbances of the realisable split on the cart pole, pickled
#: (``ResampledDisturbances`` of a default check): the argument every chunk of
#: kappa_irreducible carries.
RESAMPLED_W_BYTES = 400_000

Row = tuple[str, float, str]
Jobs = list[tuple[int, np.random.SeedSequence]]


def _jobs(n: int, root: np.random.SeedSequence) -> Jobs:
    return [(i, scenario_seed(root, i)) for i in range(n)]


def _pipelined(
    model: CartPoleModel, jobs: Jobs, batch: int, jit: bool, executor: Executor | None
) -> list[ScenarioResult]:
    """The scenarios ``jobs`` in batches of ``batch``, the way :func:`knowledge_advantage` runs them.

    Each batch is one :class:`PendingScenarios` split into one chunk per worker; with an
    executor the next batch is submitted before the current one is awaited.
    """
    n_chunks = executor_workers(executor)

    def submit(start: int) -> PendingScenarios:
        return PendingScenarios(
            model, model.task, W, jobs[start : start + batch], jit=jit, executor=executor, n_chunks=n_chunks
        )

    results: list[ScenarioResult] = []
    ahead: PendingScenarios | None = None
    for start in range(0, len(jobs), batch):
        current = ahead if ahead is not None else submit(start)
        following = start + batch
        ahead = submit(following) if executor is not None and following < len(jobs) else None
        results.extend(current.result()[0])
    return results


def _chunk_computes(data: list[dict[str, Any]]) -> list[tuple[str, float]]:
    """(worker, seconds computing) of each ``_run_chunk`` task in a Dask task stream."""
    out = []
    for task in data:
        if str(task.get("key", "")).startswith("_run_chunk"):
            secs = sum(s["stop"] - s["start"] for s in task["startstops"] if s["action"] == "compute")
            out.append((str(task["worker"]), secs))
    return out


def _kappa(results: list[ScenarioResult]) -> float:
    return KnowledgeAdvantage.from_results(results, [], True, SolverStats()).kappa


def _import_time(model: CartPoleModel) -> float:
    """Seconds a fresh interpreter takes to import gym_litmus and the model's module (best of 3)."""
    code = (
        "import time; t = time.perf_counter(); import gym_litmus.control.closed_loop, "
        f"{type(model).__module__}; print(time.perf_counter() - t)"
    )
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True) for _ in range(3)]
    return min(float(r.stdout.split()[-1]) for r in runs)


def _warm_up(client: Client, model: CartPoleModel, jobs: Jobs, jit: bool) -> list[Row]:
    """Each fresh worker's one-time costs: imports, then building the problem's closed loop.

    Dask's workers are spawned, and a spawned process imports the parent's main module:
    run as a script, this one, so the imports are done by the time the cluster is up.
    They are timed in a fresh interpreter instead; a worker building alone (a large
    cluster) is nearer the in-process build than two workers building on two cores.
    """
    client.run(importlib.import_module, "gym_litmus.control.closed_loop")
    client.run(importlib.import_module, type(model).__module__)
    t_import = _import_time(model)
    packed = _pack((model, model.task, "compiled", jit))
    workers = sorted(client.scheduler_info()["workers"])
    per_try: list[dict[str, float]] = []
    for attempt in range(2):  # the first chunk on each worker builds, the second reuses
        with get_task_stream(client) as stream:
            futures = [
                client.submit(
                    _run_chunk,
                    packed,
                    "compiled",
                    W,
                    jobs[attempt * len(workers) + k : attempt * len(workers) + k + 1],
                    workers=[address],
                    allow_other_workers=False,
                    pure=False,
                )
                for k, address in enumerate(workers)
            ]
            client.gather(futures)
        per_try.append(dict(_chunk_computes(stream.data)))
    build = [per_try[0][w] - per_try[1][w] for w in workers]
    return [
        ("worker warm-up: imports (gym_litmus, the model's module)", t_import, "s, a fresh interpreter"),
        ("worker warm-up: build NLP + closed loop, load C (mean)", float(np.mean(build)), "s per worker, once"),
        ("worker warm-up: build NLP + closed loop, load C (max)", max(build), "s, workers building at once"),
    ]


def _cpu(client: Client) -> tuple[float, float]:
    """CPU seconds so far of this process (the client and the LocalCluster's scheduler) and of the workers."""
    return time.process_time(), sum(client.run(time.process_time).values())


def _per_task(client: Client, executor: Executor, n_tasks: int) -> tuple[list[Row], float]:
    """Dask's own cost of a task: empty tasks in flight, one at a time, and with a 400 kB argument.

    Returns:
        The rows, and the client + scheduler CPU of an empty task.
    """
    here, workers = _cpu(client)
    time.sleep(2.0)
    idle_here, idle_workers = (b - a for a, b in zip((here, workers), _cpu(client), strict=True))
    rows: list[Row] = [
        ("client + scheduler CPU, idle", idle_here / 2.0 * 1e3, "ms per second"),
        ("worker processes' CPU, idle", idle_workers / 2.0 * 1e3, "ms per second, all workers"),
    ]
    (here, workers), t0 = _cpu(client), time.perf_counter()
    for f in [executor.submit(abs, -i) for i in range(n_tasks)]:
        f.result()
    wall = time.perf_counter() - t0
    coord, worker_cpu = (b - a for a, b in zip((here, workers), _cpu(client), strict=True))
    rows += [
        ("empty task, many in flight: wall per task", wall / n_tasks * 1e3, "ms (throughput on these cores)"),
        ("empty task: client + scheduler CPU per task", coord / n_tasks * 1e3, "ms (this process)"),
        ("empty task: worker CPU per task", worker_cpu / n_tasks * 1e3, "ms (receive, run, report)"),
    ]
    t0 = time.perf_counter()
    for i in range(50):
        executor.submit(abs, -i).result()
    rows.append(("empty task, one at a time: round trip", (time.perf_counter() - t0) / 50 * 1e3, "ms (latency)"))
    payload = os.urandom(RESAMPLED_W_BYTES)
    (here, workers), t0 = _cpu(client), time.perf_counter()
    for f in [executor.submit(len, payload) for _ in range(n_tasks)]:
        f.result()
    wall = time.perf_counter() - t0
    big_coord, big_workers = (b - a for a, b in zip((here, workers), _cpu(client), strict=True))
    rows += [
        ("task with a 400 kB argument: wall per task", wall / n_tasks * 1e3, "ms (kappa_irreducible's W is this size)"),
        ("task with a 400 kB argument: client + scheduler CPU", big_coord / n_tasks * 1e3, "ms per task"),
        ("task with a 400 kB argument: worker CPU", big_workers / n_tasks * 1e3, "ms per task"),
    ]
    return rows, coord / n_tasks


def _per_chunk_in_process(model: CartPoleModel, jobs: Jobs, jit: bool) -> float:
    """Our code's own cost of a chunk (sampling, the runners' lookup, stacking): CPU, no executor."""
    packed = _pack((model, model.task, "compiled", jit))
    _run_chunk(packed, "compiled", W, jobs[:1])
    _run_chunk(packed, "compiled", W, jobs)
    costs = []
    for _ in range(3):
        t0 = time.thread_time()
        for job in jobs:
            _run_chunk(packed, "compiled", W, [job])
        ones = time.thread_time() - t0
        t0 = time.thread_time()
        _run_chunk(packed, "compiled", W, jobs)
        costs.append((ones - (time.thread_time() - t0)) / (len(jobs) - 1))
    return float(np.median(costs))


def _per_chunk_dask(
    client: Client, executor: Executor, model: CartPoleModel, jobs: Jobs, jit: bool
) -> tuple[list[Row], float, float]:
    """Chunks of 1 scenario against one chunk per worker, on the same scenarios (3 times each).

    The wall times are the best of 3, the CPU times their medians: CPU time hardly
    depends on what else runs on the machine, so the per-chunk CPU is the steadier figure.

    Returns:
        The rows, and the per-chunk worker CPU and client + scheduler CPU.
    """
    n, workers = len(jobs), executor_workers(executor)
    walls: dict[int, list[float]] = {n: [], workers: []}
    inside: dict[int, list[float]] = {n: [], workers: []}
    cpu: dict[int, list[tuple[float, float]]] = {n: [], workers: []}
    for _ in range(3):
        for n_chunks in (n, workers):
            before = _cpu(client)
            with get_task_stream(client) as stream:
                t0 = time.perf_counter()
                run_scenarios(model, model.task, W, jobs, jit=jit, executor=executor, n_chunks=n_chunks)
                walls[n_chunks].append(time.perf_counter() - t0)
            after = _cpu(client)
            inside[n_chunks].append(sum(s for _, s in _chunk_computes(stream.data)))
            cpu[n_chunks].append((after[0] - before[0], after[1] - before[1]))
    extra = n - workers
    wall = (min(walls[n]) - min(walls[workers])) * workers / extra
    in_task = (float(np.median(inside[n])) - float(np.median(inside[workers]))) / extra
    ones, few = np.median(cpu[n], axis=0), np.median(cpu[workers], axis=0)  # (this process, the workers)
    coord, worker_cpu = (float(x) for x in (ones - few) / extra)
    rows: list[Row] = [
        (f"chunks of 1 ({n} tasks): wall per scenario", min(walls[n]) / n * 1e3, "ms, best of 3"),
        (f"chunks of {n // workers} ({workers} tasks): wall per scenario", min(walls[workers]) / n * 1e3, "ms"),
        ("per chunk: worker wall", wall * 1e3, "ms, (difference of the walls) x workers / extra chunks"),
        ("per chunk: inside the task (wall)", in_task * 1e3, "ms, Dask task stream"),
        ("per chunk: worker CPU", worker_cpu * 1e3, "ms (Dask's and ours, on the worker)"),
        ("per chunk: client + scheduler CPU", coord * 1e3, "ms (this process)"),
    ]
    return rows, worker_cpu, coord


def _big_cluster(t: float, o_chunk: float, o_coord: float, warm_up: float, n: int, p: int = BIG_CLUSTER) -> list[Row]:
    """What ``p`` workers should see, from the per-scenario, per-chunk and per-worker costs measured here.

    Assumes: a scenario takes ``t`` on every core; a chunk costs its worker ``o_chunk``
    besides; one scheduler process serves every task at ``o_coord`` CPU each and is kept
    at most half busy; each worker pays ``warm_up`` once per problem; at the end a worker
    waits half a chunk on average for the others (the batches before are covered by the
    batch that is always submitted ahead, while the slowest chunk takes less than twice
    the mean).
    """
    c90 = math.ceil(9 * o_chunk / t)  # c t / (c t + o_chunk) >= 0.9
    c_sched = math.ceil(2 * p * o_coord / t)  # the scheduler gets p tasks per c t, at most half busy
    chunk = max(c90, c_sched, 1)
    work = n * t / p
    overhead = math.ceil(n / (p * chunk)) * o_chunk + chunk * t / 2
    cold = work / (work + warm_up + overhead)
    warm = work / (work + overhead)
    default_busy = min(p, 2 * 10)  # batch_size 10: chunks of 1, this batch and the next in flight
    return [
        (f"model, {p} workers: chunk for >= 90 % (per-chunk cost)", c90, "scenarios"),
        (f"model, {p} workers: chunk so the scheduler is <= 50 % busy", c_sched, "scenarios"),
        (f"model, {p} workers: batch_size = workers x chunk", p * chunk, "scenarios per batch"),
        (f"model, {p} workers: warm-up per worker in scenarios", warm_up / t, "scenarios of compute"),
        (f"model, {p} workers: {n} scenarios, fresh workers", cold * 100, "% efficiency"),
        (f"model, {p} workers: {n} scenarios, warm workers", warm * 100, "% efficiency"),
        (f"model, {p} workers: scenarios for >= 90 % with warm-up", 9 * p * warm_up / t, "scenarios"),
        (f"model, {p} workers: busy at the default batch_size 10", 100 * default_busy / p, "% of the workers at most"),
    ]


def _table(rows: list[Row]) -> None:
    width = max(len(label) for label, _, _ in rows)
    for label, value, note in rows:
        print(f"{label:{width}s}  {value:>12.4g}  {note}")


def run(
    n_scenarios: int = 10_000, n_workers: int = 2, *, chunk: int = 50, rounds: int = 5
) -> list[tuple[str, float, str]]:
    """Run ``n_scenarios`` kappa scenarios in-process, on a Dask LocalCluster and on a process pool.

    Args:
        n_scenarios: Scenarios of each path (the same ones).
        n_workers: Worker processes of the cluster and of the pool.
        chunk: Scenarios per chunk: batches are ``chunk * n_workers`` scenarios.
        rounds: The paths take turns this many times (each runs ``n_scenarios / rounds``).

    Returns:
        Rows ``(label, value, unit or note)``; the rows named ``identical`` hold 1.0 where
        the results were bit-identical to the in-process ones, else 0.0.
    """
    jit = resolve_jit(None)
    model = CartPoleModel()
    root = np.random.SeedSequence(SEED)
    batch = chunk * n_workers
    jobs = _jobs(n_scenarios, root)
    n_batches = math.ceil(n_scenarios / batch)
    rounds = max(1, min(rounds, n_batches))
    cuts = [r * n_batches // rounds * batch for r in range(rounds)] + [n_scenarios]
    rows: list[Row] = [
        ("cores", float(os.cpu_count() or 1), f"load average {os.getloadavg()[0]:.2f} at the start"),
        (
            "scenarios per path",
            float(n_scenarios),
            f"cart pole N = {model.task.horizon}, {model.task.n_steps} steps, jit = {jit}, chunks of {chunk}",
        ),
    ]

    t0 = time.perf_counter()
    _pipelined(model, jobs[:1], 1, jit, None)
    compiling = getattr(_runners((model, model.task, "compiled", jit)).compiled(4), "_compiled", None)
    if compiling is not None:  # a C compile still running in the background (fresh cache): let it finish
        compiling.result()
    rows.append(("in-process warm-up: build NLP + closed loop, load (or compile) C", time.perf_counter() - t0, "s"))
    rows.append(
        ("in-process cost of a chunk (our code, no executor)", _per_chunk_in_process(model, jobs[:40], jit) * 1e3, "ms")
    )

    walls = {"serial": 0.0, "pool": 0.0, "dask": 0.0}
    results: dict[str, list[ScenarioResult]] = {name: [] for name in walls}
    speedups: dict[str, list[float]] = {"dask": [], "pool": []}
    serial_cpu = dask_coord = dask_worker_cpu = 0.0
    computes: list[tuple[str, float]] = []
    # The pool forks its workers (at its first task) before Dask starts any thread here.
    with ProcessPoolExecutor(n_workers) as pool:
        _pipelined(model, jobs[:n_workers], n_workers, jit, pool)
        t0 = time.perf_counter()
        with (
            LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster,
            Client(cluster) as client,
        ):
            rows.append(("Dask LocalCluster start", time.perf_counter() - t0, f"s, {n_workers} worker processes"))
            pids = client.run(os.getpid)
            executor = client.get_executor(pure=False)
            rows += _warm_up(client, model, jobs, jit)
            task_rows, empty_coord = _per_task(client, executor, 100 * n_workers)
            rows += task_rows
            chunk_jobs = jobs[: min(n_scenarios, 100 * n_workers)]
            chunk_rows, o_chunk, chunk_coord = _per_chunk_dask(client, executor, model, chunk_jobs, jit)
            rows += chunk_rows

            for r in range(rounds):
                part = jobs[cuts[r] : cuts[r + 1]]
                order = ("serial", "pool", "dask") if r % 2 == 0 else ("dask", "pool", "serial")
                this: dict[str, float] = {}
                for name in order:
                    cpu0, worker_cpu0 = time.process_time(), client.run(time.process_time)
                    thread0, t0 = time.thread_time(), time.perf_counter()
                    if name == "dask":
                        with get_task_stream(client) as stream:
                            out = _pipelined(model, part, batch, jit, executor)
                    else:
                        out = _pipelined(model, part, batch, jit, pool if name == "pool" else None)
                    this[name] = time.perf_counter() - t0
                    if name == "serial":
                        serial_cpu += time.thread_time() - thread0
                    if name == "dask":
                        dask_coord += time.process_time() - cpu0
                        worker_cpu = client.run(time.process_time)
                        dask_worker_cpu += sum(worker_cpu[w] - worker_cpu0[w] for w in worker_cpu)
                        computes += _chunk_computes(stream.data)
                    walls[name] += this[name]
                    results[name] += out
                for name in speedups:
                    speedups[name].append(this["serial"] / this[name])
                print(
                    f"round {r + 1}/{rounds}: {len(part)} scenarios, serial {this['serial']:.1f}s, "
                    f"pool {this['pool']:.1f}s, dask {this['dask']:.1f}s",
                    flush=True,
                )

            n_ka = (min(n_scenarios, 10 * batch) // batch) * batch
            if n_ka:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)  # fixed batches: "did not converge"
                    ka = knowledge_advantage(
                        model,
                        W,
                        seed=root,
                        batch_size=batch,
                        min_batches=n_ka // batch,
                        max_batches=n_ka // batch,
                        jit=jit,
                        executor=executor,
                        progress=False,
                    )
    serial = results["serial"]
    kappa = _kappa(serial)
    n = n_scenarios
    dask_inside = sum(s for _, s in computes)
    used = sorted({pids[w] for w, _ in computes})
    durations = np.array([s for _, s in computes])
    t_serial = walls["serial"] / n
    rows += [
        ("serial: wall per scenario", t_serial * 1e3, "ms"),
        ("serial: CPU per scenario", serial_cpu / n * 1e3, "ms (wall above CPU: other load)"),
    ]
    for name, label in (("dask", "Dask LocalCluster"), ("pool", "ProcessPoolExecutor")):
        speedup = walls["serial"] / walls[name]
        rows += [
            (f"{label}: wall per scenario", walls[name] / n * 1e3, "ms"),
            (f"{label}: speedup", speedup, f"over in-process, {n_workers} workers"),
            (f"{label}: speedup per round, min", min(speedups[name]), f"max {max(speedups[name]):.3f} ({rounds})"),
            (f"{label}: efficiency", speedup / n_workers * 100, "%"),
            (
                f"{label}: executor overhead per scenario",
                (walls[name] * n_workers - walls["serial"]) / n * 1e3,
                "ms, (wall x workers - serial wall) / scenarios",
            ),
        ]
    rows += [
        ("Dask: inside tasks per scenario", dask_inside / n * 1e3, "ms, vs serial wall (contention)"),
        (
            "Dask: outside tasks per scenario",
            (walls["dask"] * n_workers - dask_inside) / n * 1e3,
            "ms, (wall x workers - inside) / scenarios",
        ),
        ("Dask: worker processes' CPU per scenario", dask_worker_cpu / n * 1e3, "ms, vs serial CPU"),
        ("Dask: client + scheduler CPU per chunk", dask_coord / len(computes) * 1e3, "ms (this process)"),
        ("Dask: chunk compute time, coefficient of variation", float(durations.std() / durations.mean()), ""),
        ("Dask: slowest chunk / mean chunk", float(durations.max() / durations.mean()), ""),
        ("Dask: worker processes used", float(len(used)), f"pids {used}, this process {os.getpid()}"),
    ]
    warm_up = next(v for label, v, _ in rows if label.startswith("worker warm-up: build")) + next(
        v for label, v, _ in rows if label.startswith("worker warm-up: imports")
    )
    # CPU figures: what a dedicated core would take (this machine's wall times include other users' load)
    rows += _big_cluster(serial_cpu / n, max(o_chunk, 0.0), max(empty_coord, chunk_coord), warm_up, n)
    same = {name: results[name] == serial for name in ("dask", "pool")}
    rows += [
        ("identical: kappa, Dask vs in-process", float(_kappa(results["dask"]) == kappa), f"kappa = {kappa:.9f}"),
        ("identical: both costs of every scenario, Dask", float(same["dask"]), f"{2 * n} costs"),
        ("identical: both costs of every scenario, pool", float(same["pool"]), f"{2 * n} costs"),
    ]
    if n_ka:
        ok = ka.kappa == _kappa(serial[:n_ka]) and ka.deltas == tuple(r.delta for r in serial[:n_ka])
        rows.append(("identical: knowledge_advantage on Dask, kappa and deltas", float(ok), f"first {n_ka} scenarios"))
    rows.append(("load average (1 min) at the end", os.getloadavg()[0], "other users' jobs included"))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", type=int, default=10_000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--chunk", type=int, default=50, help="scenarios per chunk (batches: chunk x workers)")
    p.add_argument("--rounds", type=int, default=5, help="turns the three paths take")
    args = p.parse_args()
    print(f"gym_litmus {gym_litmus.__version__}, casadi {ca.__version__}, python {sys.version.split()[0]}", flush=True)
    rows = run(args.scenarios, args.workers, chunk=args.chunk, rounds=args.rounds)
    _table(rows)
    if any(label.startswith("identical") and value != 1.0 for label, value, _ in rows):
        sys.exit(1)


if __name__ == "__main__":
    main()
