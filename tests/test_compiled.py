"""The compiled closed loops agree with the stepwise MPC, and flag what they cannot trust."""

import numpy as np
import pytest

from gym_litmus import DisturbanceSet, knowledge_advantage
from gym_litmus.closed_loop import ClosedLoopRunner, sample_scenario
from gym_litmus.compiled import CompiledClosedLoop
from gym_litmus.knowledge import scenario_seed


@pytest.fixture(scope="module")
def scenarios(request):
    from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task

    model = CartPoleModel()
    task = cartpole_task(model, horizon=15, n_steps=80)
    W = DisturbanceSet((-0.002,) * 4, (0.002,) * 4)
    root = np.random.SeedSequence(3)
    sc = [sample_scenario(scenario_seed(root, i), task, W) for i in range(4)]
    return model, task, W, np.stack([s[0] for s in sc]), np.stack([s[1] for s in sc])


def test_converged_compiled_loop_equals_the_stepwise_mpc(scenarios):
    model, task, _, x0s, ws = scenarios
    stepwise = ClosedLoopRunner(model, task)
    compiled = CompiledClosedLoop(model, task)
    for oracle in (False, True):
        J, flags, low = compiled.run(x0s, ws, oracle)
        ref = [stepwise.episode_cost(x0, w, oracle) for x0, w in zip(x0s, ws, strict=True)]
        np.testing.assert_allclose(J, ref, rtol=1e-7)
        assert np.all(flags == 0) and np.all(low >= 0)


def test_rti_is_close_but_not_exact(scenarios):
    model, task, _, x0s, ws = scenarios
    exact, _, _ = CompiledClosedLoop(model, task).run(x0s, ws, True)
    rti, flags, _ = CompiledClosedLoop(model, task, iterations=1).run(x0s, ws, True)
    assert np.all(flags == 0)
    np.testing.assert_allclose(rti, exact, rtol=1e-3)


def test_a_step_that_cannot_converge_is_flagged(scenarios):
    model, task, _, x0s, ws = scenarios
    # one iteration cannot reach a 1e-12 step from a cold start: every first step is flagged
    strict = CompiledClosedLoop(model, task, iterations=2, step_tol=1e-14, tol=1e-14)
    _, flags, _ = strict.run(x0s, ws, False)
    assert np.all(flags >= 1)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_flagged_scenarios_are_rerun_stepwise_and_counted(scenarios, monkeypatch):
    model, task, W, _, _ = scenarios
    import gym_litmus.closed_loop as cl

    real = cl.CompiledClosedLoop.run

    def flag_everything(self, x0s, ws, oracle):
        J, flags, low = real(self, x0s, ws, oracle)
        return J, flags + 1, low

    kw = dict(seed=2, batch_size=3, min_batches=1, max_batches=1)
    reference = knowledge_advantage(model, W, task, loop="stepwise", **kw)
    monkeypatch.setattr(cl.CompiledClosedLoop, "run", flag_everything)
    cl._LAST.clear()
    rerun = knowledge_advantage(model, W, task, **kw)
    assert rerun.solver.n_rerun == 3 and rerun.solver.n_flagged == 6
    assert rerun.kappa == reference.kappa


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("loop", ["compiled", "rti"])
def test_kappa_from_compiled_loops_matches_stepwise(scenarios, loop):
    model, task, W, _, _ = scenarios
    kw = dict(seed=4, batch_size=4, min_batches=2, max_batches=2)
    stepwise = knowledge_advantage(model, W, task, loop="stepwise", **kw)
    fast = knowledge_advantage(model, W, task, loop=loop, **kw)
    assert abs(fast.kappa - stepwise.kappa) < (1e-9 if loop == "compiled" else 1e-4)
    assert fast.solver.n_rerun == 0
