"""kappa is identical bit for bit whatever runs the scenarios: serial, a process pool, Dask."""

import os
import warnings
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

import numpy as np
import pytest

from gym_litmus import DisturbanceSet, knowledge_advantage, run_scenarios
from gym_litmus.control.jit import resolve_jit
from gym_litmus.runtime.seeding import scenario_seed
from gym_litmus.runtime.workers import executor_workers

KW = dict(seed=11, batch_size=6, min_batches=2, max_batches=2)


@pytest.fixture(scope="module")
def problem():
    from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task

    model = CartPoleModel()
    return model, cartpole_task(model, horizon=10, n_steps=40), DisturbanceSet((-0.002,) * 4, (0.002,) * 4)


@pytest.fixture(scope="module")
def serial(problem):
    model, task, W = problem
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return knowledge_advantage(model, W, task, **KW)


def run(problem, executor):
    model, task, W = problem
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return knowledge_advantage(model, W, task, executor=executor, **KW)


def test_process_pool_gives_the_same_kappa_bit_for_bit(problem, serial):
    with ProcessPoolExecutor(2) as pool:
        res = run(problem, pool)
    assert res.kappa == serial.kappa and res.history == serial.history and res == serial


def test_thread_pool_gives_the_same_kappa(problem, serial):
    with ThreadPoolExecutor(3) as pool:
        assert run(problem, pool).kappa == serial.kappa


def test_dask_local_cluster_gives_the_same_kappa_bit_for_bit(problem, serial):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            executor = client.get_executor(pure=False)
            assert executor_workers(executor) == 2
            res = run(problem, executor)
    assert res.kappa == serial.kappa and res.history == serial.history


#: The spread test: 8 batches of 50 scenarios, each split into one chunk per worker.
SPREAD = dict(batch_size=50, min_batches=8, max_batches=8)


def _chunk_tasks(stream) -> list[dict]:
    """The ``_run_chunk`` tasks of a Dask task stream (address of the worker that ran each)."""
    return [t for t in stream.data if str(t["key"]).startswith("_run_chunk")]


def test_dask_cluster_spreads_hundreds_of_scenarios_over_two_processes_bit_for_bit(problem):
    distributed = pytest.importorskip("distributed")
    model, task, W = problem
    root, jit = np.random.SeedSequence(2014), resolve_jit(None)
    n = SPREAD["batch_size"] * SPREAD["max_batches"]
    jobs = [(i, scenario_seed(root, i)) for i in range(n)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # fixed batches: "did not converge"
        serial = knowledge_advantage(model, W, task, seed=root, jit=jit, **SPREAD)
        serial_costs, _ = run_scenarios(model, task, W, jobs, jit=jit)
        with distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster:
            with distributed.Client(cluster) as client:
                executor = client.get_executor(pure=False)
                pids = client.run(os.getpid)
                with distributed.get_task_stream(client) as kappa_stream:
                    res = knowledge_advantage(model, W, task, seed=root, jit=jit, executor=executor, **SPREAD)
                with distributed.get_task_stream(client) as costs_stream:
                    costs, _ = run_scenarios(model, task, W, jobs, jit=jit, executor=executor, n_chunks=8)
    assert res.n_scenarios == n and res.kappa == serial.kappa and res.deltas == serial.deltas and res == serial
    assert costs == serial_costs  # index, nominal and oracle cost of every scenario, exactly
    # knowledge_advantage splits each batch into one chunk per worker (Dask's thread count)
    kappa_chunks, cost_chunks = _chunk_tasks(kappa_stream), _chunk_tasks(costs_stream)
    assert len(kappa_chunks) == 2 * SPREAD["max_batches"] and len(cost_chunks) == 8
    for chunks in (kappa_chunks, cost_chunks):
        used = {pids[t["worker"]] for t in chunks}
        assert len(used) == 2 and os.getpid() not in used  # two worker processes, not this one


def test_executor_worker_count():
    assert executor_workers(None) == 1
    with ThreadPoolExecutor(3) as pool:
        assert executor_workers(pool) == 3


def test_a_worker_reuses_its_runners_without_unpickling_the_problem_again(problem, monkeypatch):
    import pickle

    import gym_litmus.control.closed_loop as cl

    model, task, _ = problem
    packed = cl._pack((model, task, "compiled", False))
    assert isinstance(packed, bytes)
    cl._LAST.clear()
    first = cl._runners(packed)
    real, loads = pickle.loads, []
    monkeypatch.setattr(pickle, "loads", lambda b: loads.append(1) or real(b))
    assert cl._runners(packed) is first and loads == []  # same bytes: no model constructor runs
    other = cl._pack((model, task, "compiled", True))
    assert cl._runners(other) is not first and loads == [1]


def test_a_worker_alternating_between_two_problems_builds_each_once(problem, monkeypatch):
    import pickle

    import gym_litmus.control.closed_loop as cl

    model, task, _ = problem
    kappa, irreducible, third = (cl._pack((model, task, solver, False)) for solver in ("compiled", "sqp", "ipopt"))
    cl._LAST.clear()
    first, second = cl._runners(kappa), cl._runners(irreducible)
    real, loads = pickle.loads, []
    monkeypatch.setattr(pickle, "loads", lambda b: loads.append(1) or real(b))
    for _ in range(3):  # check after check on a cluster that stays up: kappa, then kappa_irreducible
        assert cl._runners(kappa) is first and cl._runners(irreducible) is second
    assert loads == []
    cl._runners(third)  # a third problem drops the least recently used one (kappa's)
    assert cl._runners(irreducible) is second and cl._runners(kappa) is not first and loads == [1, 1]


# --- check(): stages side by side on one pool -------------------------------------------

CHECK = dict(n_trajectories=8, batch_size=4, min_batches=2, max_batches=3, n_plant_episodes=4, seed=0, progress=False)


def _check(n_workers, **kw):
    import gymnasium as gym

    import gym_litmus

    env = gym.make("gym_litmus/CartPole-v0", scenario="constant-bias")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # three batches do not converge: the report says so
        return gym_litmus.check(env, **{**CHECK, "n_workers": n_workers, **kw})


def _untimed(report):
    import json

    from _golden import _untimed as untimed

    return untimed(json.loads(report.to_json()))


def test_a_check_on_a_pool_is_the_check_in_one_process():
    """kappa's batches beside rho and the fit, the plant check beside kappa_*'s batches: the same report."""
    one, pool = _check(1), _check(2)
    assert pool.correction is not None and not pool.correction.null and pool.plant is not None
    assert _untimed(one) == _untimed(pool)
    # the plant check ran inside the learnt correction's stage, beside its loops
    assert pool.timings["plant"] <= pool.timings["realisable"]


def test_an_error_in_the_plant_check_stops_the_loops_beside_it(monkeypatch):
    import multiprocessing

    from gym_litmus.pipeline import stages

    def broken(*args, **kwargs):
        raise RuntimeError("the env broke in the plant check")

    monkeypatch.setattr(stages, "_plant", broken)
    before = set(multiprocessing.active_children())  # an earlier test's in this process are not this check's
    with pytest.raises(RuntimeError, match="the env broke"):
        _check(2)
    assert set(multiprocessing.active_children()) - before == set()  # the pool was stopped, its workers ended


def _takes_the_symbolic_lock() -> int:
    from gym_litmus.model.approx import SYMBOLIC_LOCK

    with SYMBOLIC_LOCK:
        return os.getpid()


def test_a_pool_forked_while_another_thread_holds_the_symbolic_lock_does_not_hang():
    """A worker forked while another thread (a background compile) holds the lock would inherit it held, and hang.

    The fork waits for the lock instead (``os.register_at_fork``), so the worker's is free.
    """
    import threading

    from gym_litmus.model.approx import SYMBOLIC_LOCK
    from gym_litmus.runtime.workers import own_pool

    held = threading.Event()

    def hold():
        with SYMBOLIC_LOCK:
            held.set()
            threading.Event().wait(1.0)  # the fork below starts while the lock is held

    holder = threading.Thread(target=hold)
    holder.start()
    held.wait()
    try:
        with own_pool(None, 2) as pool:  # forks at its first task, while the lock may still be held
            assert pool.submit(_takes_the_symbolic_lock).result(timeout=60) != os.getpid()
    finally:
        holder.join()
