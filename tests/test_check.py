import dataclasses
import json
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import gym_litmus
from gym_litmus import LitmusReport, LitmusWrapper, NegativeCostError, NoDataError

SMALL = dict(n_trajectories=4, batch_size=4, min_batches=2, max_batches=2, n_workers=1)


@pytest.fixture(scope="module")
def reports():
    """One small check per scenario, shared by the tests below."""
    out = {}
    for scenario in ("velocity-noise", "state-noise", "constant-bias"):
        env = gym.make("gym_litmus/CartPole-v0", scenario=scenario)
        task = env.unwrapped.approx_model.task.replace(n_steps=100, horizon=15)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # two batches are not meant to converge
            out[scenario] = gym_litmus.check(env, env.unwrapped.approx_model, task=task, seed=0, **SMALL)
    return out


def test_constant_bias_is_recommended_for_rl_by_the_papers_test(reports):
    r = reports["constant-bias"]  # 100-step episodes: what learning realises is tested in test_realisable
    assert r.paper_verdict == "rl-recommended"
    assert r.bias_detected and r.rho == 0.0 and r.learnability.naive_rho > 0.3
    assert r.kappa > 0.1
    np.testing.assert_allclose(r.W.lower, [0, 0, 0, 0.005], atol=1e-12)


@pytest.mark.parametrize("scenario", ["velocity-noise", "state-noise"])
def test_random_noise_is_not_worth_rl(reports, scenario):
    r = reports[scenario]
    assert not r.passed
    assert not r.learnability.learnable
    assert 0.0 <= r.kappa < reports["constant-bias"].kappa
    assert r.n_trajectories == 4 and r.n_samples == 400 and r.initial_states_from_x0
    assert r.max_containment_violation <= 1e-9


def test_report_survives_a_json_round_trip(reports):
    for r in reports.values():
        again = LitmusReport.from_json(r.to_json())
        assert again == r
        assert again.verdict == r.verdict
        assert json.loads(r.to_json())["summary"]["verdict"] == r.verdict
    frame = reports["state-noise"].to_frame()
    assert frame.loc[0, "verdict"] == reports["state-noise"].verdict and len(frame) == 1
    assert "kappa" in str(reports["state-noise"]) and "rho" in str(reports["state-noise"])


def test_same_seed_gives_the_same_report():
    def run(seed):
        env = gym.make("gym_litmus/CartPole-v0", scenario="state-noise")
        task = env.unwrapped.approx_model.task.replace(n_steps=30, horizon=10)
        kw = dict(SMALL, n_trajectories=2, max_batches=2, batch_size=2, tol=1.0)
        return gym_litmus.check(env, task=task, seed=seed, **kw)

    a, b, c = run(3), run(3), run(4)
    assert a == b  # equality leaves out timings only
    assert a.to_json() != c.to_json() and a != c

    def without_times(d):
        if isinstance(d, dict):
            return {k: without_times(v) for k, v in d.items() if k not in ("timings", "median_solve_ms", "seconds")}
        return d

    assert without_times(a.to_dict()) == without_times(b.to_dict())


def test_compiled_c_and_the_casadi_vm_give_the_same_report():
    from gym_litmus.control.jit import compiler

    if compiler() is None:
        pytest.skip("no C compiler")

    def run(jit):
        env = gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise")
        task = env.unwrapped.approx_model.task.replace(n_steps=30, horizon=10)
        kw = dict(SMALL, n_trajectories=2, max_batches=2, batch_size=2, tol=1.0)
        return gym_litmus.check(env, task=task, seed=5, jit=jit, **kw)

    vm, c = run(False), run(True)
    assert (vm.jit, c.jit) == (False, True) and LitmusReport.from_json(c.to_json()).jit
    assert c.kappa == pytest.approx(vm.kappa, abs=1e-12) and c.rho == pytest.approx(vm.rho, abs=1e-12)
    assert c.W == vm.W and c.verdict == vm.verdict


def test_its_own_process_pool_leaves_no_worker_running():
    import multiprocessing

    env = gym.make("gym_litmus/CartPole-v0", scenario="state-noise")
    task = env.unwrapped.approx_model.task.replace(n_steps=200, horizon=10)
    # stepwise loops: the speculative third batch takes ~1 s, so it is still running at the end
    kw = dict(SMALL, n_trajectories=2, batch_size=8, min_batches=2, max_batches=6, tol=1.0, n_workers=2)
    report = gym_litmus.check(env, task=task, seed=1, loop="stepwise", **kw)  # converges after 2 batches
    assert report.knowledge.converged and report.n_scenarios == 16
    assert multiprocessing.active_children() == []  # ... and was stopped


def test_check_uses_the_episodes_a_wrapper_recorded(cartpole_model):
    env = LitmusWrapper(gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise"), cartpole_model)
    mpc = gym_litmus.MPC(cartpole_model)
    for ep in range(3):
        obs, _ = env.reset(seed=ep)
        mpc.reset()
        for _ in range(50):
            obs, *_ = env.step(mpc.predict(obs)[0])
        env.reset()
    task = cartpole_model.task.replace(n_steps=30, horizon=10)
    report = gym_litmus.check(env, task=task, n_trajectories=3, batch_size=2, tol=1.0, n_workers=1)
    assert env.report is report
    assert len(env.trajectories) == 3 and report.n_samples == 150  # nothing new was collected
    assert report.collection_solver.n_solves == 0


def test_no_data_is_a_typed_error(cartpole_model):
    env = gym.make("gym_litmus/CartPole-v0")
    with pytest.raises(NoDataError):
        gym_litmus.check(env, cartpole_model, n_trajectories=0, n_workers=1)


def test_negative_stage_cost_is_rejected_before_any_work(cartpole_model):
    env = gym.make("gym_litmus/CartPole-v0")
    task = cartpole_model.task.replace(stage_cost=lambda x, u: x[0] - 1.0)
    with pytest.raises(NegativeCostError, match="stage_cost"):
        gym_litmus.check(env, cartpole_model, task=task, n_workers=1)


def test_model_env_mismatch_is_a_typed_error(double_integrator):
    with pytest.raises(gym_litmus.DimensionMismatchError, match="model.nx"):
        gym_litmus.check(gym.make("gym_litmus/CartPole-v0"), double_integrator, n_workers=1)


def test_bad_options_are_typed_errors(cartpole_model):
    env = gym.make("gym_litmus/CartPole-v0")
    with pytest.raises(gym_litmus.InvalidArgumentError, match="w_center"):
        gym_litmus.check(env, cartpole_model, w_center="middle", n_trajectories=1, n_workers=1)
    with pytest.raises(gym_litmus.InvalidArgumentError, match="kappa_threshold"):
        gym_litmus.check(env, cartpole_model, kappa_threshold=2.0)
    with pytest.raises(TypeError, match="env"):
        gym_litmus.check("CartPole-v1", cartpole_model)


def test_import_does_not_pull_in_torch_or_sb3():
    code = "import sys, gym_litmus; bad = {'torch', 'stable_baselines3'} & set(sys.modules); print(sorted(bad))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_a_check_imports_no_pandas_or_plotting():
    # pandas (with pyarrow) took 0.4 s of a first check in a fresh process; only frames need it
    code = (
        "import sys, gymnasium as gym, gym_litmus\n"
        "env = gym.make('gym_litmus/CartPole-v0', scenario='constant-bias')\n"
        "r = gym_litmus.check(env, env.unwrapped.approx_model, seed=0,\n"
        "    options=gym_litmus.CheckOptions.of(n_trajectories=4, min_batches=1, max_batches=1, batch_size=4),\n"
        "    execution=gym_litmus.ExecutionOptions(jit=False, n_workers=1))\n"
        "heavy = {'pandas', 'pyarrow', 'matplotlib', 'torch', 'stable_baselines3'} & set(sys.modules)\n"
        "print(r.verdict, sorted(heavy))\n"
        "import pandas\n"
        "assert len(r.to_frame()) == 1\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300)
    verdict, heavy = out.stdout.strip().split(" ", 1)
    assert verdict in gym_litmus.VERDICTS and heavy == "[]"


def test_a_check_builds_one_nominal_mpc_for_the_collection_the_plant_check_and_the_figures(monkeypatch):
    import gymnasium as gym

    from gym_litmus.control import mpc as mpc_module

    env = gym.make("gym_litmus/CartPole-v0", scenario="constant-bias")
    model = env.unwrapped.approx_model
    built = []
    real = mpc_module.MPC.__init__

    def counting(self, planned, *args, **kwargs):
        real(self, planned, *args, **kwargs)
        if planned is model:
            built.append(self)

    monkeypatch.setattr(mpc_module.MPC, "__init__", counting)
    r = gym_litmus.check(
        env,
        model,
        seed=0,
        options=gym_litmus.CheckOptions.of(n_trajectories=4, min_batches=1, max_batches=1, batch_size=4),
        execution=gym_litmus.ExecutionOptions(jit=False, n_workers=1),
    )
    assert r.plant is not None and r.figures is not None and r.figures.traces  # every stage ran
    assert len(built) == 1
    # and it solved for each: the collection's episodes, the plant check's, the replay's (none is C without jit)
    assert r.collection_solver.n_solves > 0 and r.plant.solver.n_solves > 0
    replayed = sum(len(t.u) for t in r.figures.traces)  # stepwise: one solve per step
    # the plant check's counts are the nominal and the corrected MPC's, in episodes of the same length here
    assert built[0].stats().n_solves == r.collection_solver.n_solves + r.plant.solver.n_solves // 2 + replayed


def test_cli_quick_run_prints_a_report_for_each_scenario(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "gym_litmus.cli", "--quick", "--json", str(tmp_path)],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    ).stdout
    assert out.count("LitmusReport for gym_litmus/CartPole-v0") == 3
    assert len(list(tmp_path.glob("*.json"))) == 4


def test_the_report_says_why_loops_ran_on_the_virtual_machine_only_where_some_did():
    env = gym.make("gym_litmus/CartPole-v0", scenario="constant-bias")
    report = gym_litmus.check(
        env,
        env.unwrapped.approx_model,
        seed=0,
        options=gym_litmus.CheckOptions.of(n_trajectories=4, min_batches=1, max_batches=1, batch_size=4),
        execution=gym_litmus.ExecutionOptions(jit=False, n_workers=1),
    )

    def line(r):  # the sentence, unwrapped
        return " ".join(str(r).split()).split("Closed loops on the model: ")[1].split(" Time: ")[0]

    assert report.knowledge.solver.n_vm_episodes > 0 and "virtual machine (jit off: no C code;" in line(report)
    solver = dataclasses.replace(report.knowledge.solver, n_c_episodes=8, n_vm_episodes=0)
    in_c = dataclasses.replace(report, jit=True, knowledge=dataclasses.replace(report.knowledge, solver=solver))
    in_c = dataclasses.replace(in_c, irreducible=None, learnable=None)
    assert line(in_c) == "8 episodes ran as compiled C."

    def mpc(r):  # where the MPC line says the kappa loops' solves ran
        return " ".join(str(r).split()).split(" in the kappa loops, median ")[1].split(")")[0].split("(")[1]

    assert mpc(report) == "CasADi virtual machine" and mpc(in_c) == "compiled C"
    first_run = dataclasses.replace(solver, n_c_episodes=0, n_vm_episodes=8)  # every loop before its C was ready
    on_vm = dataclasses.replace(in_c, knowledge=dataclasses.replace(in_c.knowledge, solver=first_run))
    assert mpc(on_vm) == "CasADi virtual machine"
    both = dataclasses.replace(solver, n_c_episodes=4, n_vm_episodes=4)
    mixed = dataclasses.replace(in_c, knowledge=dataclasses.replace(in_c.knowledge, solver=both))
    assert mpc(mixed) == "compiled C, and the virtual machine while it compiled"
