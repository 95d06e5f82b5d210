"""The fast paths of the default check give the slow paths' results.

- The learnt correction's closed loops run as C code compiled once per model: the fit's
  values are run-time parameters of a twin of the corrected model
  (:class:`~gym_litmus.fit.correction.ParametricCorrectedModel`).
- C code filed under a key of its graph is found without building the graph, and only
  code that passes the cache's trust rules is loaded.
- kappa_irreducible stops once its side of the threshold is decided, and says so.
- ``import gym_litmus`` loads no solver; a normal exit stops unfinished compiles (it
  finishes them for a later run only when ``GYM_LITMUS_EXIT_COMPILE_WAIT`` asks).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import casadi as ca
import numpy as np
import pytest

import gym_litmus
from gym_litmus import DisturbanceSet, ModelFunctions, Transitions
from gym_litmus.control import jit
from gym_litmus.control.compiled import CompiledClosedLoop, stepped
from gym_litmus.control.mpc import MPC
from gym_litmus.errors import InvalidArgumentError, InvalidTypeError
from gym_litmus.fit.correction import CorrectedModel, fit_residual_model
from gym_litmus.measure.knowledge import decision_z, knowledge_advantage
from gym_litmus_envs.cartpole import CartPoleModel


def _fit(fns: ModelFunctions, effect, seed: int = 1):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, size=(400, 2))
    u = rng.uniform(-1, 1, size=(400, 1))
    x_next = fns.f_batch(x, u, effect(x, u))
    data = Transitions(x=x, u=u, x_next=x_next, y_next=x_next, episode=np.repeat(np.arange(8), 50))
    return fit_residual_model(fns, data, seed=0)


def _smooth(x, u):
    return np.c_[0.01 * np.sin(3 * x[:, 0]), 0.02 * u[:, 0] * x[:, 1]]


def _bias(x, u):
    return np.c_[np.zeros(len(x)), np.full(len(x), 0.01)]


def _scenarios(task, nx, n=4, seed=0):
    rng = np.random.default_rng(seed)
    x0s = rng.uniform(task.array("x0_lb"), task.array("x0_ub"), size=(n, nx))
    ws = rng.uniform(-2e-3, 2e-3, size=(n, task.n_steps + task.horizon - 1, nx))
    return x0s, ws


@pytest.mark.parametrize("effect", [_smooth, _bias], ids=["smooth", "bias"])
def test_the_parametric_twin_is_the_corrected_model(double_integrator, fns, effect):
    fit = _fit(fns, effect)
    corrected = CorrectedModel(double_integrator, fit)
    twin = corrected.parametric()
    # the smooth effect may also take hinges, where they help on held-out episodes
    assert twin.groups == () if effect is _bias else {"linear", "pairs", "bumps"} <= set(twin.groups)
    folded, param = ModelFunctions(corrected), ModelFunctions(twin)
    rng = np.random.default_rng(2)
    x, u, w = rng.normal(size=(50, 2)), rng.normal(size=(50, 1)), rng.normal(size=(50, 2)) * 1e-3
    theta = np.repeat(twin.shared_values[None, :], 50, axis=0)
    np.testing.assert_allclose(param.f_batch(x, u, np.hstack([w, theta])), folded.f_batch(x, u, w), rtol=0, atol=1e-14)
    # the same closed loops, nominal and oracle, as the folded model's on the virtual machine
    task = double_integrator.task
    x0s, ws = _scenarios(task, 2)
    slow = CompiledClosedLoop(corrected, task, plant=corrected)
    fast = CompiledClosedLoop(twin, task, plant=twin)
    for oracle in (False, True):
        J_slow, flags_slow, *_ = slow.run(x0s, ws, oracle=oracle)
        J_fast, flags_fast, *_ = fast.run(x0s, ws, oracle=oracle)
        np.testing.assert_array_equal(flags_fast, flags_slow)  # flagged at the same steps (re-run stepwise then)
        np.testing.assert_allclose(J_fast, J_slow, rtol=1e-10)
    # and a stepwise MPC that plans with the twin gives the folded model's inputs
    a, b = gym_litmus.MPC(corrected, solver="compiled", jit=False), gym_litmus.MPC(twin, solver="compiled", jit=False)
    np.testing.assert_allclose(b.solve(x0s[0]), a.solve(x0s[0]), rtol=1e-9, atol=1e-12)


def test_another_data_set_reuses_the_c_code_without_building_its_graph(double_integrator, fns):
    task = double_integrator.task
    first = CorrectedModel(double_integrator, _fit(fns, _smooth, seed=1)).parametric()
    second = CorrectedModel(double_integrator, _fit(fns, _smooth, seed=2)).parametric()
    assert first.groups == second.groups and not np.array_equal(first.shared_values, second.shared_values)
    one = CompiledClosedLoop(first, task, plant=first, jit=True, wait_for_compile=True, compile_later=False)
    x0s, ws = _scenarios(task, 2)
    J_one = one.run(x0s, ws, oracle=True)[0]
    assert one.compiled_ready and one.graph_built  # compiled here
    other = CompiledClosedLoop(second, task, plant=second, jit=True)
    assert other.compiled_ready and not other.graph_built  # found by its key, no graph built
    J_other = other.run(x0s, ws, oracle=True)[0]
    vm = CompiledClosedLoop(second, task, plant=second).run(x0s, ws, oracle=True)[0]
    np.testing.assert_array_equal(J_other, vm)  # the C code of the other fit, with this fit's values
    assert not np.allclose(J_one, J_other)


def test_a_library_planted_under_a_key_is_not_loaded(tmp_path, monkeypatch):
    import shutil

    cache = tmp_path / "cache"
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(cache))
    x = ca.SX.sym("x")
    fn = ca.Function("keyed_probe", [x], [2 * x])
    future = jit.compile_in_background(fn, key="a key of my own")
    assert float(future.result()(3.0)) == 6.0
    assert jit.cached_library("keyed_probe", "a key of my own") is not None
    assert jit.cached_library("keyed_probe", "another key") is None

    def plant(key: str):
        # a copy filed under another key, never loaded here (changing a loaded library would crash the process)
        source = cache / f"keyed_probe_{jit._keyed('a key of my own', jit.compiler(), jit.DEFAULT_OPT_LEVEL)}"
        target = cache / f"keyed_probe_{jit._keyed(key, jit.compiler(), jit.DEFAULT_OPT_LEVEL)}"
        for suffix in (".so", ".json"):
            shutil.copy2(source.with_suffix(suffix), target.with_suffix(suffix))
        return target.with_suffix(".so")

    writable = plant("writable by anyone")
    writable.chmod(0o777)  # someone could have replaced it
    assert jit.cached_library("keyed_probe", "writable by anyone") is None
    changed = plant("changed after its record")
    changed.write_bytes(changed.read_bytes() + b"\0")
    assert jit.cached_library("keyed_probe", "changed after its record") is None
    plant("an intact copy")
    assert jit.cached_library("keyed_probe", "an intact copy") is not None  # the rules, not the name, refuse


def test_kappa_stops_once_its_side_of_a_threshold_is_decided(double_integrator):
    W = DisturbanceSet((-0.05, -0.05), (0.05, 0.05))
    kw = dict(seed=3, batch_size=4, min_batches=2, max_batches=12, tol=1e-12, jit=False, progress=False)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        full = knowledge_advantage(double_integrator, W, **kw)
    assert not full.decided and full.n_scenarios == 48
    threshold = full.kappa + 12 * full.stderr  # far above: decided after the minimum
    early = knowledge_advantage(double_integrator, W, threshold=threshold, **kw)
    assert early.decided and not early.converged and early.n_scenarios < full.n_scenarios
    assert early.deltas == full.deltas[: early.n_scenarios]  # the same scenarios, fewer of them
    half = decision_z(12) * np.std(early.deltas, ddof=1) / np.sqrt(early.n_scenarios)
    assert early.kappa + half < threshold
    with pytest.warns(RuntimeWarning, match="did not converge"):  # a threshold inside the interval decides nothing
        undecided = knowledge_advantage(double_integrator, W, threshold=full.kappa, **kw)
    assert not undecided.decided and undecided.deltas == full.deltas
    assert decision_z(50) == pytest.approx(3.29, abs=0.01)


def test_one_lost_oracle_loop_does_not_keep_kappa_from_being_decided_below_the_threshold():
    """Deltas are at most 1 but not bounded below: the test for "below" clips them, which only raises the mean."""
    from gym_litmus.control.closed_loop import ScenarioResult
    from gym_litmus.measure.knowledge import DECISION_CLIP, _decided

    rng = np.random.default_rng(0)
    typical = 0.02 + 0.05 * rng.standard_normal(39)
    lost = 1.0 - 1001.0  # an oracle loop lost at the bound: delta -1000

    def results(deltas):
        return [ScenarioResult(i, 1.0, 1.0 - d) for i, d in enumerate(deltas)]

    z = decision_z(50)
    with_lost = np.append(typical, lost)
    raw_upper = with_lost.mean() + z * with_lost.std(ddof=1) / np.sqrt(len(with_lost))
    assert raw_upper > 0.1  # the raw interval reaches far above the threshold: undecidable at any n here
    assert _decided(results(with_lost), 0.1, z)  # clipped, it lies below
    assert not _decided(results(typical), 0.0, z)  # a threshold inside the interval decides nothing
    # clipping raises the mean, so it never decides "below" where the deltas sit above the threshold
    above = np.append(0.5 + 0.01 * rng.standard_normal(39), lost)
    assert not _decided(results(above), 0.3, z) and np.maximum(above, DECISION_CLIP).mean() > 0.3
    # "above" is judged on the raw deltas, whose lost loop rightly keeps it undecided
    assert not _decided(results(above), 0.1, z) and _decided(results(above[:-1]), 0.1, z)


def test_an_estimate_the_verdict_no_longer_needs_runs_only_its_batches_always_run(double_integrator):
    from gym_litmus.measure.knowledge import start_knowledge_advantage

    W = DisturbanceSet((-0.05, -0.05), (0.05, 0.05))
    kw = dict(seed=3, batch_size=4, min_batches=3, max_batches=12, tol=1e-12, jit=False, progress=False)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        full = knowledge_advantage(double_integrator, W, **kw)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # stopping on purpose is no convergence failure
        short = start_knowledge_advantage(double_integrator, W, **kw).result(needed=False)
    assert short.not_needed and not short.converged and not short.decided and not full.not_needed
    assert short.n_scenarios == 12 and short.deltas == full.deltas[:12]


def test_a_report_written_before_decided_existed_loads():
    from _golden import GOLDEN

    from gym_litmus.measure.knowledge import KnowledgeAdvantage
    from gym_litmus.report import findings

    written = json.loads((GOLDEN / "cartpole-velocity-noise.json").read_text())["irreducible"]
    written["solver"]["median_solve_ms"] = 0.0  # a timing, left out of the golden files
    written.pop("decided", None)
    loaded = findings._load(KnowledgeAdvantage, written, "irreducible")
    assert loaded.decided is False and loaded.kappa == written["kappa"]
    del written["kappa"]  # a field without a default is still required
    with pytest.raises(gym_litmus.ReportFormatError, match="missing field"):
        findings._load(KnowledgeAdvantage, written, "irreducible")


def _run(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env={**os.environ, **env},
        timeout=300,
    )


def test_importing_the_package_loads_no_solver_and_every_name_is_there():
    done = _run(
        """
        import sys, gym_litmus
        names = ("casadi", "scipy", "pandas", "torch", "stable_baselines3", "matplotlib")
        heavy = [m for m in names if m in sys.modules]
        assert not heavy, heavy
        import gymnasium as gym
        gym.make("gym_litmus/CartPole-v0")  # the envs are registered
        missing = [n for n in gym_litmus.__all__ if not hasattr(gym_litmus, n)]
        assert not missing, missing
        from gym_litmus import check, CheckOptions, plots  # from-imports resolve too
        print("ok")
        """
    )
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


@pytest.mark.parametrize("wait", ["60", "0", None], ids=["wait 60", "wait 0", "default"])
def test_a_normal_exit_waits_for_unfinished_compiles_only_when_asked(tmp_path, wait):
    cache = tmp_path / "cache"
    code = """
        import casadi as ca
        from gym_litmus.control.jit import compile_in_background
        x = ca.SX.sym("x", 40)
        y = x
        for _ in range(60):  # big enough that the compile outlives this script
            y = ca.sin(y) * ca.cos(y) + ca.sqrt(ca.fabs(y) + 1)
        compile_in_background(ca.Function("exit_probe", [x], [y]))
        """
    env = {k: v for k, v in os.environ.items() if k != jit.EXIT_WAIT_VARIABLE}
    if wait is not None:
        env[jit.EXIT_WAIT_VARIABLE] = wait
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env={**env, "GYM_LITMUS_CACHE": str(cache)},
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    libraries = list(cache.glob("exit_probe_*.so"))
    if wait == "60":  # the opt-in: the next run finds the C code
        assert len(libraries) == 1 and "finishing 1 C compile for the next run" in done.stderr
    else:  # stopped at exit, and said so with the opt-in
        assert libraries == [] and "finishing" not in done.stderr
        assert "exited without waiting for 1 unfinished C compile" in done.stderr
        assert f"{jit.EXIT_WAIT_VARIABLE}=60" in done.stderr


def test_wait_at_exit_takes_seconds_only(monkeypatch):
    monkeypatch.setattr(jit, "_EXIT_DEFAULT", [jit.DEFAULT_EXIT_WAIT])
    for bad in (-1.0, float("nan"), float("inf"), True, "60"):
        with pytest.raises(gym_litmus.InvalidArgumentError, match="seconds must be a finite number >= 0"):
            jit.wait_at_exit(bad)
    assert jit._EXIT_DEFAULT == [0.0]
    jit.wait_at_exit(5)
    monkeypatch.setenv(jit.EXIT_WAIT_VARIABLE, "soon")
    assert jit._exit_wait() == 5.0  # a bad variable: said on stderr, and the default waited


@pytest.mark.parametrize("cost_bound", [float("inf"), 5.0], ids=["unbounded", "some episodes lost"])
def test_the_plant_check_in_lockstep_gives_the_sequential_costs(cost_bound):
    import gymnasium as gym

    from gym_litmus.data.collect import env_copies
    from gym_litmus.measure.realisable import plant_gain

    env = gym.make("gym_litmus/CartPole-v0", scenario="constant-bias")
    model = env.unwrapped.approx_model
    wrapper = gym_litmus.LitmusWrapper(env, model)
    fns = ModelFunctions(model)
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.2, 0.2, size=(400, 4))
    u = rng.uniform(-5, 5, size=(400, 1))
    x_next = fns.f_batch(x, u, np.zeros((400, fns.nw))) + np.array([0.0, 0.0, 0.0, 0.005])
    data = Transitions(x=x, u=u, x_next=x_next, y_next=x_next, episode=np.repeat(np.arange(8), 50))
    fit = fit_residual_model(fns, data, seed=0)
    assert not fit.null
    kw = dict(n_episodes=4, jit=False, cost_bound=cost_bound)
    seq = wrapper.env, wrapper.initial_state_setter, model, fit, model.task
    sequential = plant_gain(*seq, seed=np.random.SeedSequence(5), **kw)
    copies, why = env_copies(wrapper, 4, model.task)
    assert copies is not None, why
    lockstep = plant_gain(*seq, seed=np.random.SeedSequence(5), envs=copies, threads=2, **kw)
    assert lockstep == sequential  # every cost and count (timings aside), to the bit
    # a check's nominal MPC has collected before: the same episodes, its solves counted from there
    shared = MPC(model, model.task, solver="compiled", jit=False)
    shared.solve(np.full(4, 0.1))
    shared.solve(np.full(4, 0.05))
    reused = plant_gain(*seq, seed=np.random.SeedSequence(5), envs=copies, threads=2, nominal=shared, **kw)
    assert reused == sequential and shared.stats().n_solves > 2  # its two earlier solves are not the check's
    other = MPC(CartPoleModel(), model.task, solver="compiled", jit=False)
    with pytest.raises(InvalidArgumentError, match="nominal must plan with model"):
        plant_gain(*seq, seed=np.random.SeedSequence(5), nominal=other, **kw)
    with pytest.raises(InvalidTypeError, match="nominal must be an MPC"):
        plant_gain(*seq, seed=np.random.SeedSequence(5), nominal="mpc", **kw)
    if cost_bound == float("inf"):
        assert sequential.gain > 0.05  # the correction of the bias pays, so the loops did differ
    else:  # lanes stopped at the bound, each at its own step, alike in lockstep and one by one
        assert 0 < sequential.n_lost_nominal < 4 and sequential.cost_bound == cost_bound
        assert sequential.nominal_cost <= cost_bound


def test_a_plant_episode_whose_mpc_failed_a_horizon_of_solves_in_a_row_is_lost():
    import gymnasium as gym

    from gym_litmus.control.mpc import BatchSolve
    from gym_litmus.data.collect import env_copies
    from gym_litmus.measure.realisable import _episodes_lockstep

    env = gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise")
    model = env.unwrapped.approx_model
    task = model.task.replace(horizon=5, n_steps=30)
    wrapper = gym_litmus.LitmusWrapper(env, model)
    envs, why = env_copies(wrapper, 2, task)
    assert envs is not None, why

    class FailingLane0:
        """Lane 0's solves fail from its 4th on (the shifted plan, here 0, applied); lane 1's never."""

        def __init__(self):
            self.calls = 0

        def reset(self, slot=None):
            self.calls = 0

        def solve_batch(self, states, slots, threads=1, raise_errors=True):
            B = len(states)
            failed = np.array([int(self.calls >= 3 and s == 0) for s in slots])
            self.calls += 1
            return BatchSolve(np.zeros((B, 1)), np.zeros(B, int), failed, np.zeros(B, int), np.zeros(B), [None] * B)

    cost = task.stage_cost_function(model.nx, model.nu)
    x0s = np.zeros((2, model.nx))  # upright: the env runs the whole episode with u = 0
    out = _episodes_lockstep(envs, wrapper.initial_state_setter, FailingLane0(), x0s, [1, 2], task, cost, 1, 1e9)
    (J0, steps0, _, _, lost0, X0, _), (J1, steps1, _, _, lost1, _, _) = out
    assert lost0 and J0 == 1e9 and steps0 == len(X0) == 3 + task.horizon - 1  # lost at its 5th failure in a row
    assert not lost1 and steps1 == task.n_steps and J1 < 1e9


def test_a_learnt_correction_compiles_after_its_first_check(double_integrator, fns, tmp_path, monkeypatch):
    from concurrent.futures import wait

    cache = tmp_path / "cache"
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(cache))
    for name in ("_LATER", "_VM_SPENT", "_STARTED"):  # only this test's put-off compiles (earlier checks leave theirs)
        monkeypatch.setattr(jit, name, {})
    task = double_integrator.task
    twin = CorrectedModel(double_integrator, _fit(fns, _smooth, seed=3)).parametric()
    first = CompiledClosedLoop(twin, task, plant=twin, jit=True)
    x0s, ws = _scenarios(task, 2)
    J_vm = first.run(x0s, ws, oracle=False)[0]
    assert not first.last_in_c and not list(cache.glob("closed_loop_episode_*.so"))  # nothing compiled meanwhile
    assert jit.start_later_compiles() == 1  # what the next check, or an exit that waits, starts
    wait(jit._compiles().unfinished())
    later = CompiledClosedLoop(twin, task, plant=twin, jit=True)
    assert later.compiled_ready and not later.graph_built
    np.testing.assert_array_equal(later.run(x0s, ws, oracle=False)[0], J_vm)


def test_a_put_off_compile_starts_once_the_virtual_machine_has_cost_as_much(
    double_integrator, fns, tmp_path, monkeypatch
):
    """Rent or buy: a learnt correction's loops and MPC step compile in the same run once their VM time pays for it."""
    from concurrent.futures import wait

    from gym_litmus.control.mpc import MPC

    cache = tmp_path / "cache"
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(cache))
    for name in ("_LATER", "_VM_SPENT", "_STARTED"):  # only this test's put-off compiles
        monkeypatch.setattr(jit, name, {})
    task = double_integrator.task
    twin = CorrectedModel(double_integrator, _fit(fns, _smooth, seed=4)).parametric()
    loop = CompiledClosedLoop(twin, task, plant=twin, jit=True)
    x0s, ws = _scenarios(task, 2)
    monkeypatch.setattr(jit, "PUT_OFF_VM_SECONDS", 1e9)  # a short use: put off, as before
    J_vm = loop.run(x0s, ws, oracle=False)[0]
    J_again = loop.run(x0s, ws, oracle=False)[0]
    assert not loop.last_in_c and not jit._STARTED and len(jit._LATER) == 1
    monkeypatch.setattr(jit, "PUT_OFF_VM_SECONDS", 0.0)  # any VM time now pays for the compile
    loop.run(x0s, ws, oracle=False)
    assert len(jit._STARTED) == 1 and not jit._LATER  # started in this run, no longer put off
    wait(list(jit._STARTED.values()), timeout=600)
    J_c = loop.run(x0s, ws, oracle=False)[0]
    assert loop.last_in_c  # the same object switched to the C code
    np.testing.assert_array_equal(J_c, J_vm)
    np.testing.assert_array_equal(J_again, J_vm)

    mpc = MPC(twin, task, solver="compiled", jit=True)
    x = np.asarray(x0s[0], dtype=float)
    u_vm = mpc.solve(x)  # charged (the threshold is 0): its compile starts
    assert not mpc._compiled.in_c
    wait(list(jit._STARTED.values()), timeout=600)
    mpc.reset()
    assert mpc._compiled.in_c
    np.testing.assert_array_equal(mpc.solve(x), u_vm)


@pytest.mark.parametrize("n", [1, 3, 16, 17, 200])
def test_nested_steps_give_every_step_of_a_flat_mapaccum_to_the_bit(n):
    # the figures' replay runs 200 steps as two nested mapaccums (about 2 sqrt(n) calls to build, not n)
    x, a, p = ca.MX.sym("x", 2), ca.MX.sym("a"), ca.MX.sym("p", 3)
    f = ca.Function(
        "f", [x, a, p], [ca.vertcat(ca.sin(x[0]) * p[0] + x[1], 0.9 * x[0] + p[1]), a + p[2], x * p[2], ca.cos(x[1])]
    )
    rng = np.random.default_rng(n)
    x0, a0, P = rng.normal(size=2), rng.normal(), 0.5 * rng.normal(size=(3, n))
    flat = [np.asarray(v) for v in f.mapaccum("flat", n, 2)(x0, a0, P)]
    nested = [np.asarray(v) for v in stepped(f, n, 2)(x0, a0, P)]
    assert nested[2].shape == (2, n) and nested[3].shape == (1, n)
    assert np.array_equal(nested[0].ravel(), flat[0][:, -1]) and np.array_equal(nested[1].ravel(), flat[1][:, -1])
    assert np.array_equal(nested[2], flat[2]) and np.array_equal(nested[3], flat[3])
