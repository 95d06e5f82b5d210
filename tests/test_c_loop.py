"""The whole closed loop as generated C: the virtual machine's results, compiled in the background."""

from __future__ import annotations

import os
import platform
import stat
from concurrent.futures import Future

import casadi as ca
import numpy as np
import pytest

from gym_litmus import CompilationError, DisturbanceSet, InvalidArgumentError, knowledge_advantage
from gym_litmus.control import jit
from gym_litmus.control.closed_loop import sample_scenario
from gym_litmus.control.compiled import CompiledClosedLoop
from gym_litmus.control.jit import compile_flags, compile_in_background, compiler
from gym_litmus.runtime.seeding import scenario_seed

pytestmark = pytest.mark.skipif(compiler() is None, reason="no C compiler")


@pytest.fixture(scope="module")
def scenarios():
    from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task

    model = CartPoleModel()
    task = cartpole_task(model, horizon=12, n_steps=60)
    W = DisturbanceSet((-0.002,) * 4, (0.002,) * 4)
    root = np.random.SeedSequence(11)
    sc = [sample_scenario(scenario_seed(root, i), task, W) for i in range(6)]
    return model, task, W, np.stack([s[0] for s in sc]), np.stack([s[1] for s in sc])


def test_the_c_closed_loop_gives_the_virtual_machines_results(scenarios, tmp_path, monkeypatch):
    model, task, _, x0s, ws = scenarios
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    vm = CompiledClosedLoop(model, task, jit=False)
    c = CompiledClosedLoop(model, task, jit=True, wait_for_compile=True)
    for oracle in (False, True):
        J_vm, flags_vm, low_vm, gen_vm = vm.run(x0s, ws, oracle)
        J_c, flags_c, low_c, gen_c = c.run(x0s, ws, oracle)
        assert np.max(np.abs(J_c - J_vm)) <= 1e-10 * np.max(np.abs(J_vm))
        assert np.array_equal(flags_c, flags_vm) and np.array_equal(gen_c, gen_vm)
        np.testing.assert_allclose(low_c, low_vm, rtol=1e-12)
    assert c.n_vm_episodes == 0 and c.compiled_ready
    kappa_vm = np.mean(1 - vm.run(x0s, ws, True)[0] / vm.run(x0s, ws, False)[0])
    kappa_c = np.mean(1 - c.run(x0s, ws, True)[0] / c.run(x0s, ws, False)[0])
    assert abs(kappa_c - kappa_vm) <= 1e-10


def test_every_optimisation_level_gives_the_same_closed_loops_bit_for_bit(scenarios, tmp_path, monkeypatch):
    # The suite compiles at -O0 (conftest: 6x faster to compile); users run a plain model's
    # loops at jit.EAGER_OPT_LEVEL (-O2), the variable unset, and a learnt correction's at -O1.
    model, task, _, x0s, ws = scenarios
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    results, libraries = {}, set()
    for level in ("0", None):
        if level is None:
            monkeypatch.delenv("GYM_LITMUS_OPT_LEVEL")
        else:
            monkeypatch.setenv("GYM_LITMUS_OPT_LEVEL", level)
        loop = CompiledClosedLoop(model, task, jit=True, wait_for_compile=True)
        results[level] = [loop.run(x0s, ws, oracle) for oracle in (False, True)]
        assert loop.n_vm_episodes == 0 and loop.compiled_ready
        libraries |= {p.name for p in tmp_path.glob("closed_loop_episode_*.so")}
    assert len(libraries) == 2  # each level has its own library in the cache
    eager = f"closed_loop_episode_{jit._keyed(loop._graph_key(), compiler(), jit.EAGER_OPT_LEVEL)}.so"
    assert eager in libraries  # unset, the plain model's loop was compiled at the eager level
    for at_o0, at_o2 in zip(results["0"], results[None], strict=True):
        for a, b in zip(at_o0, at_o2, strict=True):
            assert np.array_equal(a, b)


def test_an_opt_level_argument_other_than_0_to_3_is_refused(monkeypatch):
    monkeypatch.delenv("GYM_LITMUS_OPT_LEVEL", raising=False)
    assert compile_flags(2)[0] == "-O2" and compile_flags()[0] == f"-O{jit.DEFAULT_OPT_LEVEL}"
    with pytest.raises(InvalidArgumentError, match=r"opt_level must be 0, 1, 2 or 3.*got 4"):
        compile_flags(4)


def test_an_optimisation_level_other_than_0_to_3_is_refused_by_name(monkeypatch):
    monkeypatch.setenv("GYM_LITMUS_OPT_LEVEL", "fast")
    with pytest.raises(InvalidArgumentError, match=r"GYM_LITMUS_OPT_LEVEL must be 0, 1, 2 or 3.*'fast'"):
        compile_flags()


def test_a_check_with_a_bad_optimisation_level_stops_naming_the_variable(tmp_path, monkeypatch):
    import gymnasium as gym

    import gym_litmus

    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    monkeypatch.setenv("GYM_LITMUS_OPT_LEVEL", "-O3")
    env = gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise")
    with pytest.raises(InvalidArgumentError, match=r"GYM_LITMUS_OPT_LEVEL .*got '-O3'"):
        gym_litmus.check(
            env,
            env.unwrapped.approx_model,
            seed=0,
            options=gym_litmus.CheckOptions.of(n_trajectories=3),
            execution=gym_litmus.ExecutionOptions(jit=True, n_workers=1),
        )
    assert not list(tmp_path.glob("*.so"))  # nothing was compiled at a level no one asked for


def test_batches_run_on_the_virtual_machine_until_the_c_code_is_ready(scenarios, tmp_path, monkeypatch):
    model, task, _, x0s, ws = scenarios
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    # a compiler that waits for a file before compiling: the compile is still running while we look
    gate = tmp_path / "go"
    slow_cc = tmp_path / "slow-cc"
    slow_cc.write_text(f'#!/bin/sh\nwhile [ ! -e "{gate}" ]; do sleep 0.05; done\nexec cc "$@"\n')
    slow_cc.chmod(slow_cc.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("CC", str(slow_cc))
    loop = CompiledClosedLoop(model, task, jit=True)
    early = loop.run(x0s[:2], ws[:2], True)
    assert not loop.compiled_ready and loop.n_vm_episodes == 2
    gate.write_text("")
    loop._compiled.result(timeout=120)
    late = loop.run(x0s[:2], ws[:2], True)
    assert loop.compiled_ready and loop.n_vm_episodes == 2  # the second batch ran in C
    assert np.array_equal(early[0], late[0])  # bit for bit: switching changes no result
    assert len(list(tmp_path.glob("closed_loop_episode_*.so"))) == 1


def test_a_failed_background_compile_is_a_typed_error_at_the_next_run(scenarios, tmp_path, monkeypatch):
    model, task, _, x0s, ws = scenarios
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    broken = tmp_path / "broken-cc"
    broken.write_text("#!/bin/sh\necho 'no space left' >&2\nexit 1\n")
    broken.chmod(broken.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("CC", str(broken))
    loop = CompiledClosedLoop(model, task, jit=True, wait_for_compile=True)
    with pytest.raises(CompilationError, match="no space left"):
        loop.run(x0s[:1], ws[:1], False)


def test_a_cached_library_is_ready_at_once(tmp_path, monkeypatch):
    import casadi as ca

    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    x = ca.SX.sym("x")
    f = ca.Function("triple", [x], [3 * x])
    assert float(compile_in_background(f).result(timeout=120)(2.0)) == 6.0
    again = compile_in_background(f)
    assert again.done() and float(again.result()(1.0)) == 3.0


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_kappa_is_the_same_whether_the_loops_ran_in_c_or_on_the_virtual_machine(scenarios, tmp_path, monkeypatch):
    model, task, W, _, _ = scenarios
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    options = dict(task=task, seed=5, batch_size=4, min_batches=2, max_batches=2)
    vm = knowledge_advantage(model, W, jit=False, **options)
    c = knowledge_advantage(model, W, jit=True, **options)  # a fresh cache: starts on the VM, ends in C
    assert c.kappa == vm.kappa and c.deltas == vm.deltas
    assert os.listdir(tmp_path)


class _Failing(ca.Callback):
    """Stands in for generated C whose general QP solver failed: every evaluation raises."""

    def __init__(self) -> None:
        super().__init__()
        self.construct("failing_c", {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def eval(self, arg):
        raise RuntimeError("qrqp failed")


def test_a_call_the_c_code_cannot_finish_runs_on_the_virtual_machine_and_is_counted():
    from gym_litmus.model.fastcall import SwitchingCall

    x = ca.MX.sym("x")
    failing = _Failing()
    done: Future = Future()
    done.set_result(ca.Function("c_code", [x], [failing(x)]))
    call = SwitchingCall(ca.Function("vm", [x], [3 * x]), done)
    assert call(2.0)[0] == 6.0 and call.in_c and call.n_vm_fallbacks == 1
    lanes = call.mapped(3)
    np.testing.assert_array_equal(lanes(np.arange(3.0)), [0.0, 3.0, 6.0])
    assert call.n_vm_fallbacks == 2  # a mapped call's fallback is counted on its owner
    assert call.mapped(3) is lanes


def _bits(values: list[ca.DM]) -> list[np.ndarray]:
    """Each value's bits, NaN as one pattern (its payload is the compiler's business)."""
    out = []
    for v in values:
        a = np.asarray(v, dtype=float).ravel()
        out.append(np.where(np.isnan(a), np.nan, a).view(np.int64))
    return out


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64", "i686"), reason="fmax, fmin inlined on x86 only")
def test_the_rewritten_helpers_apply_to_casadis_code_and_give_the_virtual_machines_bits(tmp_path, monkeypatch):
    from gym_litmus.control.jit import HELPER_REWRITES, compile_function

    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    x, y, v = ca.MX.sym("x"), ca.MX.sym("y"), ca.MX.sym("v", 5)
    inner = ca.Function("inner", [v], [2 * v, v])  # a nested call: its outputs are copied up
    doubled, same = inner(v)
    fn = ca.Function("helpers", [x, y, v], [ca.fmax(x, y), ca.fmin(x, y), doubled, same, ca.norm_inf(v * x)])
    gen = ca.CodeGenerator("helpers.c", {"with_header": False})
    gen.add(fn)
    code = gen.dump()
    # CasADi still generates the text the rewrites replace (else they silently stop applying)
    assert [code.count(old) for old, _ in HELPER_REWRITES] == [1] * len(HELPER_REWRITES)
    compiled = compile_function(fn)
    special = [0.0, -0.0, 1.0, -2.5, np.inf, -np.inf, np.nan]
    vec = np.array([1.0, -0.0, np.nan, -3.0, np.inf])
    for a in special:
        for b in special:
            assert [(r == s).all() for r, s in zip(_bits(compiled(a, b, vec)), _bits(fn(a, b, vec)), strict=True)] == [
                True
            ] * 5, (a, b)


def test_the_batched_inputs_are_each_steps_window_and_disturbance(scenarios):
    # What each step of an episode sees, built entry by entry: the plan's window (zeros for the
    # nominal plan, w_t .. w_{t+N-1} for the oracle), then the models' shared values.
    model, task, _, x0s, ws = scenarios
    loop = CompiledClosedLoop(model, task, jit=False)
    loop._plan_values, loop._plant_values = np.array([1.5, -2.0]), np.array([7.0])
    B, T, N, nw = len(x0s), task.n_steps, task.horizon, loop.nw_plan
    for oracle in (False, True):
        x0_arg, window_arg, now_arg = loop._arguments(x0s, ws, oracle)
        windows = window_arg.reshape(B * T, -1)  # column-major: one column per (episode, step)
        now = now_arg.reshape(B * T, -1)
        np.testing.assert_array_equal(x0_arg.reshape(B, -1), x0s)
        for b in range(B):
            for t in range(T):
                plan = ws[b, t : t + N, :nw].ravel() if oracle else np.zeros(N * nw)
                np.testing.assert_array_equal(windows[b * T + t], np.concatenate([plan, [1.5, -2.0]]))
                np.testing.assert_array_equal(now[b * T + t], np.concatenate([ws[b, t, : loop.nw_plant], [7.0]]))


def test_closed_loops_traced_in_one_call_are_the_stepwise_replay_bit_for_bit(scenarios, tmp_path, monkeypatch):
    import time

    from gym_litmus.control.closed_loop import ClosedLoopRunner

    model, task, _, x0s, ws = scenarios
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    assert ClosedLoopRunner(model, task, "compiled", jit=False).traced(x0s, ws, False) == [None] * len(x0s)  # no C
    runner = ClosedLoopRunner(model, task, "compiled", jit=True)
    deadline = time.monotonic() + 600
    while not runner.mpc.compiled_ready and time.monotonic() < deadline:
        time.sleep(0.1)
    assert runner.mpc.compiled_ready
    for oracle in (False, True):
        traced = runner.traced(x0s, ws, oracle)
        for j, got in enumerate(traced):
            X, U, J = runner.trajectory(x0s[j], ws[j], oracle)
            assert got is not None
            assert np.array_equal(got[0], X) and np.array_equal(got[1], U) and got[2] == J
    # where the stepwise replay could end otherwise, the episode is left to it
    J0 = runner.trajectory(x0s[0], ws[0], True)[2]
    assert runner.traced(x0s[:1], ws[:1], True, cost_bound=J0 * (1 + 1e-9)) == [None]  # it may stop at the bound
    assert runner.traced(x0s[:1], ws[:1], True, cost_bound=J0 * 0.5) == [None]  # lost there
    assert runner.traced(x0s[:1], ws[:1], True, cost_bound=J0 * 2)[0][2] == J0
    real = runner.mpc.traced_episodes

    def one_flagged(*args):
        X, U, ok = real(*args)
        ok[1, 7] = 0.0  # the stepwise MPC would retry this step with IPOPT
        return [X, U, ok]

    monkeypatch.setattr(runner.mpc, "traced_episodes", one_flagged)
    flagged = runner.traced(x0s[:3], ws[:3], False)
    assert flagged[1] is None and flagged[0] is not None and flagged[2] is not None
