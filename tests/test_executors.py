"""kappa is identical bit for bit whatever runs the scenarios: serial, a process pool, Dask."""

import warnings
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

import pytest

from gym_litmus import DisturbanceSet, knowledge_advantage
from gym_litmus.knowledge import executor_workers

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


def test_executor_worker_count():
    assert executor_workers(None) == 1
    with ThreadPoolExecutor(3) as pool:
        assert executor_workers(pool) == 3


def test_a_worker_reuses_its_runners_without_unpickling_the_problem_again(problem, monkeypatch):
    import pickle

    import gym_litmus.closed_loop as cl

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
