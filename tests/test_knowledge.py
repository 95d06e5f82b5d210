import threading
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from gym_litmus import (
    DisturbanceSet,
    NegativeCostError,
    QuadraticCost,
    ScenarioResult,
    knowledge_advantage,
)
from gym_litmus.control.closed_loop import ClosedLoopRunner
from gym_litmus.measure.knowledge import start_knowledge_advantage


def test_kappa_is_zero_for_a_model_with_zero_W(cartpole_model, short_cartpole_task):
    res = knowledge_advantage(
        cartpole_model, DisturbanceSet.zero(4), short_cartpole_task, seed=0, max_batches=2, min_batches=1, batch_size=3
    )
    assert res.kappa == 0.0
    assert res.n_negative == 0
    assert res.nominal_cost == res.oracle_cost > 0


def test_oracle_equals_nominal_when_w_is_zero(cartpole_model, short_cartpole_task):
    runner = ClosedLoopRunner(cartpole_model, short_cartpole_task)
    w = np.zeros((short_cartpole_task.n_steps + short_cartpole_task.horizon - 1, 4))
    x0 = np.array([0.2, 0.1, -0.1, 0.05])
    assert runner.episode_cost(x0, w, oracle=True) == runner.episode_cost(x0, w, oracle=False)


def test_kappa_lies_in_unit_interval_and_grows_with_the_bias(cartpole_model, short_cartpole_task):
    kappas = []
    for bias in (0.001, 0.005):
        W = DisturbanceSet((0.0, 0.0, 0.0, bias), (0.0, 0.0, 0.0, bias))
        res = knowledge_advantage(
            cartpole_model, W, short_cartpole_task, seed=1, batch_size=4, max_batches=2, min_batches=2
        )
        assert 0.0 <= res.ci_low <= res.kappa <= res.ci_high
        assert 0.0 <= res.kappa <= 1.0
        assert res.oracle_cost < res.nominal_cost  # single scenarios may have delta < 0: counted, not asserted
        kappas.append(res.kappa)
    assert kappas[1] > kappas[0] + 0.05


def test_kappa_batches_stop_on_convergence_or_at_the_cap(cartpole_model, short_cartpole_task):
    W = DisturbanceSet((0.0, -0.01, 0.0, 0.0), (0.0, 0.01, 0.0, 0.0))
    with pytest.warns(RuntimeWarning, match="^kappa did not converge"):  # it named a loop variable (issue 23)
        capped = knowledge_advantage(
            cartpole_model, W, short_cartpole_task, seed=2, batch_size=2, tol=1e-12, min_batches=2, max_batches=3
        )
    assert not capped.converged and capped.n_scenarios == 6 and len(capped.history) == 3
    loose = knowledge_advantage(
        cartpole_model, W, short_cartpole_task, seed=2, batch_size=2, tol=1.0, min_batches=2, max_batches=3
    )
    assert loose.converged and loose.n_scenarios == 4
    # the first scenarios are the same ones whatever the batching
    assert loose.history[0] == capped.history[0]


def test_the_second_estimate_is_named_in_its_bar_and_its_warning(cartpole_model, short_cartpole_task, capsys):
    """check() runs kappa_irreducible through the same function: what it prints must say which estimate."""
    W = DisturbanceSet((0.0, -0.01, 0.0, 0.0), (0.0, 0.01, 0.0, 0.0))
    with pytest.warns(RuntimeWarning, match="^kappa_irreducible did not converge to tol=1e-12 within max_batches=2"):
        knowledge_advantage(
            cartpole_model,
            W,
            short_cartpole_task,
            seed=2,
            batch_size=1,
            tol=1e-12,
            min_batches=2,
            max_batches=2,
            progress=True,
            name="kappa_irreducible",
        )
    assert "kappa_irreducible" in capsys.readouterr().err  # the bar's label


def test_kappa_is_identical_serial_and_in_a_process_pool(double_integrator):
    W = DisturbanceSet((-0.02, -0.05), (0.02, 0.05))
    kw = dict(seed=7, batch_size=3, min_batches=2, max_batches=2)
    serial = knowledge_advantage(double_integrator, W, **kw)
    with ProcessPoolExecutor(2) as pool:
        parallel = knowledge_advantage(double_integrator, W, executor=pool, **kw)
    assert serial.kappa == parallel.kappa
    assert serial.history == parallel.history


class _CountingPool(ProcessPoolExecutor):
    """A process pool that says when it has been given ``target`` tasks."""

    def __init__(self, target: int) -> None:
        super().__init__(2)
        self.n_submitted, self.target, self.reached = 0, target, threading.Event()
        self._count_lock = threading.Lock()

    def submit(self, *args, **kwargs):
        with self._count_lock:
            self.n_submitted += 1
            if self.n_submitted >= self.target:
                self.reached.set()
        return super().submit(*args, **kwargs)


def test_batches_the_estimate_will_need_run_before_result_is_called(double_integrator):
    # a tol this small does not converge: every batch up to max_batches is needed. Two chunks a batch.
    W = DisturbanceSet((-0.02, -0.05), (0.02, 0.05))
    kw = dict(seed=7, batch_size=2, min_batches=2, max_batches=4, tol=1e-12)
    serial = knowledge_advantage(double_integrator, W, **kw)
    with _CountingPool(target=2 * kw["max_batches"]) as pool:
        pending = start_knowledge_advantage(double_integrator, W, executor=pool, **kw)
        assert pool.n_submitted == 4  # the first two batches, as before
        # the caller works on: batches 2 and 3 go out as 0 and 1 finish, not when it asks
        assert pool.reached.wait(timeout=120), f"only {pool.n_submitted} of 8 chunks submitted before result()"
        parallel = pending.result()
        assert pool.n_submitted == 8  # nothing past max_batches, nothing twice
    assert parallel.n_scenarios == serial.n_scenarios == 8
    assert parallel.kappa == serial.kappa
    assert parallel.history == serial.history


def test_an_estimate_given_up_submits_nothing_more(double_integrator):
    W = DisturbanceSet((-0.02, -0.05), (0.02, 0.05))
    with _CountingPool(target=10**6) as pool:
        pending = start_knowledge_advantage(
            double_integrator, W, executor=pool, seed=7, batch_size=2, min_batches=2, max_batches=40, tol=1e-12
        )
        pending.cancel()  # as a check does where the work beside the estimate failed
        given_up = pool.n_submitted
        pool.shutdown(wait=True)  # every chunk submitted has finished or was dropped
        assert pool.n_submitted == given_up < 2 * 40


def test_negative_delta_is_counted_not_clipped():
    res = [ScenarioResult(0, 1.0, 1.2), ScenarioResult(1, 2.0, 1.0), ScenarioResult(2, 0.0, 0.0)]
    assert [r.delta for r in res] == pytest.approx([-0.2, 0.5, 0.0])
    from gym_litmus import KnowledgeAdvantage, SolverStats

    k = KnowledgeAdvantage.from_results(res, [0.1], True, SolverStats())
    assert k.n_negative == 1 and k.min_delta == pytest.approx(-0.2) and k.kappa == pytest.approx(0.1)


def test_a_negative_stage_cost_is_a_typed_error(double_integrator):
    task = double_integrator.task.replace(stage_cost=lambda x, u: x[0])  # negative for x0 < 0
    with pytest.raises(NegativeCostError, match="stage_cost"):
        knowledge_advantage(
            double_integrator, DisturbanceSet.zero(2), task, seed=0, batch_size=4, max_batches=1, min_batches=1
        )


def test_quadratic_cost_rejects_an_indefinite_weight():
    with pytest.raises(ValueError, match="positive semidefinite"):
        QuadraticCost.from_arrays(np.diag([1.0, -1.0]), [[1.0]])
