"""The compiled closed loops agree with the stepwise MPC, and flag what they cannot trust."""

import numpy as np
import pytest

from gym_litmus import DisturbanceSet, knowledge_advantage
from gym_litmus.control.closed_loop import ClosedLoopRunner, sample_scenario
from gym_litmus.control.compiled import CompiledClosedLoop
from gym_litmus.runtime.seeding import scenario_seed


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
        J, flags, low, _ = compiled.run(x0s, ws, oracle)
        ref = [stepwise.episode_cost(x0, w, oracle) for x0, w in zip(x0s, ws, strict=True)]
        np.testing.assert_allclose(J, ref, rtol=1e-7)
        assert np.all(flags == 0) and np.all(low >= 0)


def test_rti_is_close_but_not_exact(scenarios):
    model, task, _, x0s, ws = scenarios
    exact, *_ = CompiledClosedLoop(model, task).run(x0s, ws, True)
    rti, flags, *_ = CompiledClosedLoop(model, task, iterations=1).run(x0s, ws, True)
    assert np.all(flags == 0)
    np.testing.assert_allclose(rti, exact, rtol=1e-3)


def test_a_step_that_cannot_converge_is_flagged(scenarios):
    model, task, _, x0s, ws = scenarios
    # tolerances below round-off cannot be met, however many iterations: every episode is flagged
    strict = CompiledClosedLoop(model, task, iterations=2, step_tol=1e-20, tol=1e-20)
    _, flags, *_ = strict.run(x0s, ws, False)
    assert np.all(flags >= 1)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_flagged_scenarios_are_rerun_stepwise_and_counted(scenarios, monkeypatch):
    model, task, W, _, _ = scenarios
    import gym_litmus.control.closed_loop as cl

    real = cl.CompiledClosedLoop.run

    def flag_everything(self, x0s, ws, oracle):
        J, flags, low, general = real(self, x0s, ws, oracle)
        return J, flags + 1, low, general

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


def _qp_at(prob, x0, lam_x_guess):
    """The SQP's first QP from a cold start at x0, solved by qrqp and by the Riccati fast path."""
    import casadi as ca

    from gym_litmus.control.riccati import riccati_qp

    lam_g, lam_x = ca.SX.sym("lam_g", prob.ng), ca.SX.sym("lam_x", prob.nz)
    H, _ = ca.hessian(prob.f + ca.dot(lam_g, prob.g), prob.z)
    grad, J = ca.gradient(prob.f, prob.z), ca.jacobian(prob.g, prob.z)
    solution = riccati_qp(prob, prob.z, lam_x, H, grad, prob.g, J)
    fast = ca.Function("fast", [prob.z, prob.p, lam_g, lam_x], list(solution[:4]))  # d, lam_g, lam_x, verified
    data = ca.Function("data", [prob.z, prob.p, lam_g], [H, grad, prob.g, J])
    z = prob.initial_guess(x0)
    p = np.concatenate([x0, np.zeros(prob.p.numel() - x0.size)])
    Hv, gv, cv, Jv = data(z, p, 0)
    qp = ca.conic("qp", "qrqp", {"h": Hv.sparsity(), "a": Jv.sparsity()}, {"print_iter": False, "print_header": False})
    ref = qp(h=Hv, g=gv, a=Jv, lba=-cv, uba=-cv, lbx=prob.lbz - z, ubx=prob.ubz - z)
    d, lg, lx, ok = fast(z, p, 0, lam_x_guess(ref))
    return ref, (np.asarray(d).ravel(), np.asarray(lg).ravel(), np.asarray(lx).ravel(), float(ok))


@pytest.mark.parametrize("x0", [[0.05, 0.0, 0.05, 0.0], [0.0, 0.0, 0.6, 0.0]], ids=["free", "on-bounds"])
def test_riccati_fast_path_solves_the_qp_exactly_when_it_verifies_its_guess(x0):
    from gym_litmus.control.nlp import MPCProblem
    from gym_litmus.model.approx import ModelFunctions
    from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task

    model = CartPoleModel()
    prob = MPCProblem.build(ModelFunctions(model), cartpole_task(model, horizon=15))
    ref, (d, lam_g, lam_x, ok) = _qp_at(prob, np.array(x0), lambda ref: np.asarray(ref["lam_x"]).ravel())
    n_active = int(np.sum(np.asarray(ref["lam_x"]) != 0))
    assert (n_active == 0) == (x0[2] < 0.1)  # the second state saturates the force
    assert ok == 1.0
    np.testing.assert_allclose(d, np.asarray(ref["x"]).ravel(), atol=1e-9)
    np.testing.assert_allclose(lam_g, np.asarray(ref["lam_a"]).ravel(), atol=1e-8)
    np.testing.assert_allclose(lam_x, np.asarray(ref["lam_x"]).ravel(), atol=1e-8)


def test_riccati_fast_path_rejects_a_wrong_active_set():
    from gym_litmus.control.nlp import MPCProblem
    from gym_litmus.model.approx import ModelFunctions
    from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task

    model = CartPoleModel()
    prob = MPCProblem.build(ModelFunctions(model), cartpole_task(model, horizon=15))
    x0 = np.array([0.0, 0.0, 0.6, 0.0])
    # guessing "no bound active" where bounds are active: infeasible, so not verified
    _, (*_, ok) = _qp_at(prob, x0, lambda ref: np.zeros(prob.nz))
    assert ok == 0.0
    # guessing every input on its upper bound: some multiplier has the wrong sign
    guess = np.concatenate([np.zeros(prob.nz - 15), np.ones(15)])
    _, (*_, ok) = _qp_at(prob, np.array([0.05, 0.0, 0.05, 0.0]), lambda ref: guess)
    assert ok == 0.0


def test_compiled_c_gives_the_same_closed_loops_and_is_cached(scenarios, tmp_path, monkeypatch):
    from gym_litmus.control.jit import compiler

    if compiler() is None:
        pytest.skip("no C compiler")
    model, task, _, x0s, ws = scenarios
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    vm = CompiledClosedLoop(model, task, jit=False).run(x0s, ws, True)
    c = CompiledClosedLoop(model, task, jit=True, wait_for_compile=True).run(x0s, ws, True)
    np.testing.assert_allclose(c[0], vm[0], rtol=1e-12)
    assert np.array_equal(c[1], vm[1]) and np.array_equal(c[3], vm[3])
    libs = sorted(tmp_path.glob("*.so"))
    assert len(libs) == 1
    stamp = libs[0].stat().st_mtime_ns
    CompiledClosedLoop(model, task, jit=True)  # the same code again: loaded, not compiled
    assert sorted(tmp_path.glob("*.so")) == libs and libs[0].stat().st_mtime_ns == stamp


def test_jit_needs_a_compiler_and_a_clear_choice(monkeypatch):
    from gym_litmus import CompilationError, InvalidArgumentError
    from gym_litmus.control.jit import compile_function, resolve_jit

    monkeypatch.setenv("CC", "/nonexistent/cc")
    assert resolve_jit(None) is False
    assert resolve_jit(True) is True
    import casadi as ca

    x = ca.SX.sym("x")
    with pytest.raises(CompilationError, match="no C compiler"):
        compile_function(ca.Function("f", [x], [2 * x]))
    with pytest.raises(InvalidArgumentError, match="jit"):
        resolve_jit("yes")


def test_most_qps_take_the_riccati_path(scenarios):
    model, task, _, x0s, ws = scenarios
    _, _, _, general = CompiledClosedLoop(model, task).run(x0s, ws, False)
    # cold starts and steps where the saturation changes need qrqp; the rest do not
    assert np.all(general < 0.1 * 2 * task.n_steps)


def test_an_unwritable_cache_warns_and_compiles_into_a_private_one(tmp_path, monkeypatch):
    import casadi as ca

    from gym_litmus import LitmusWarning
    from gym_litmus.control.jit import compile_function, compiler

    if compiler() is None:
        pytest.skip("no C compiler")
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(blocker / "cache"))  # a folder under a file
    x = ca.SX.sym("x")
    with pytest.warns(LitmusWarning, match="(?s)cannot be created.*private cache"):
        f = compile_function(ca.Function("f", [x], [2 * x]))
    assert float(f(3.0)) == 6.0


def test_the_cold_first_step_gets_its_own_iteration_budget(scenarios):
    model, task, _, x0s, ws = scenarios
    # two iterations are enough once warm, not from the cold start of an episode
    _, flags, *_ = CompiledClosedLoop(model, task, iterations=2, cold_iterations=2).run(x0s, ws, False)
    assert np.all(flags == 1)
    J, flags, *_ = CompiledClosedLoop(model, task, iterations=2, cold_iterations=20).run(x0s, ws, False)
    assert np.all(flags == 0)
    exact, *_ = CompiledClosedLoop(model, task).run(x0s, ws, False)
    np.testing.assert_allclose(J, exact, rtol=1e-9)


def test_a_non_finite_step_is_flagged_not_raised():
    import casadi as ca

    from gym_litmus.control.compiled import sqp_step_function
    from gym_litmus.control.nlp import MPCProblem
    from gym_litmus.control.riccati import finite
    from gym_litmus.model.approx import ModelFunctions
    from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task

    v = ca.MX.sym("v", 3)
    check = ca.Function("check", [v], [finite(v), ca.norm_inf(v) < np.inf])
    assert [float(o) for o in check(ca.DM([np.nan, 0, 0]))] == [0.0, 1.0]  # norm_inf skips NaN
    assert float(check(ca.DM([np.inf, 0, 0]))[0]) == 0.0 and float(check(ca.DM([1, 2, 3]))[0]) == 1.0
    model = CartPoleModel()
    prob = MPCProblem.build(ModelFunctions(model), cartpole_task(model, horizon=10))
    step = sqp_step_function(prob)
    z0, zeros = prob.initial_guess(np.zeros(4)), (np.zeros(prob.ng), np.zeros(prob.nz), np.zeros(40))
    assert float(step(np.array([0.1, 0, 0.1, 0]), z0, *zeros, 1)[4]) == 1.0
    assert float(step(np.array([np.nan, 0, 0.1, 0]), z0, *zeros, 1)[4]) == 0.0  # qrqp would raise on it


def test_the_fast_path_does_not_change_the_step():
    from gym_litmus.control.compiled import sqp_step_function
    from gym_litmus.control.nlp import MPCProblem
    from gym_litmus.model.approx import ModelFunctions
    from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task

    model = CartPoleModel()
    prob = MPCProblem.build(ModelFunctions(model), cartpole_task(model, horizon=10))
    steps = [sqp_step_function(prob, fast_qp=fast) for fast in (True, False)]
    x, w = np.array([0.0, 0.0, 0.5, 0.0]), np.zeros(40)  # saturates the force at first
    state = [(prob.initial_guess(x), np.zeros(prob.ng), np.zeros(prob.nz))] * 2
    for k in range(30):
        outs = [step(x, *s, w, float(k == 0)) for step, s in zip(steps, state, strict=True)]
        (u_fast, *rest_fast), (u_qp, *rest_qp) = outs
        assert float(rest_fast[3]) == 1.0 and float(rest_qp[3]) == 1.0
        np.testing.assert_allclose(np.asarray(u_fast), np.asarray(u_qp), atol=1e-9)
        state = [tuple(np.asarray(v).ravel() for v in o[1:4]) for o in outs]
        x = model.f(x, np.asarray(u_fast).ravel(), np.zeros(4)).full().ravel()
    assert float(outs[1][4]) > 0  # without the fast path every QP goes to qrqp


def test_two_compiled_problems_in_one_process_keep_their_own_code(scenarios, double_integrator, tmp_path, monkeypatch):
    from gym_litmus.control.jit import compiler

    if compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    model, task, _, x0s, ws = scenarios
    di, di_task = double_integrator, double_integrator.task
    rng = np.random.default_rng(0)
    di_x0 = rng.uniform(-0.5, 0.5, size=(3, 2))
    di_w = rng.uniform(-0.01, 0.01, size=(3, di_task.n_steps + di_task.horizon - 1, 2))
    c_cart = CompiledClosedLoop(model, task, jit=True, wait_for_compile=True)
    c_di = CompiledClosedLoop(di, di_task, jit=True, wait_for_compile=True)
    c_cart.run(x0s[:1], ws[:1], True), c_di.run(di_x0[:1], di_w[:1], True)
    assert len(list(tmp_path.glob("*.so"))) == 2  # both named closed_loop_episode
    np.testing.assert_allclose(
        c_di.run(di_x0, di_w, True)[0], CompiledClosedLoop(di, di_task).run(di_x0, di_w, True)[0]
    )
    np.testing.assert_allclose(c_cart.run(x0s, ws, True)[0], CompiledClosedLoop(model, task).run(x0s, ws, True)[0])


# --- nonconvex QPs, globalisation, and users' awkward models (issue 14) ---------------

#: The CSTR's disturbance box as the litmus test identifies it from the env's data.
CSTR_W = ((0.000473, -0.00978, -0.0585), (0.00978, -0.000473, -0.00283))


@pytest.fixture(scope="module")
def cstr():
    from gym_litmus_envs.cstr import CSTRModel

    model = CSTRModel()
    task = model.task.replace(n_steps=120)
    W = DisturbanceSet(*CSTR_W)
    sc = [sample_scenario(scenario_seed(np.random.SeedSequence(5), i), task, W) for i in range(3)]
    return model, task, W, np.stack([s[0] for s in sc]), np.stack([s[1] for s in sc])


def test_cstr_compiled_loops_equal_sqpmethod_on_its_nonconvex_economic_qps(cstr):
    # a cost linear in the states and the input: no QP is convex, the plans are bang-bang
    model, task, _, x0s, ws = cstr
    compiled, stepwise = CompiledClosedLoop(model, task), ClosedLoopRunner(model, task, solver="sqp")
    for oracle in (False, True):
        J, flags, _, _ = compiled.run(x0s, ws, oracle)
        ref = [stepwise.episode_cost(x0, w, oracle) for x0, w in zip(x0s, ws, strict=True)]
        assert np.all(flags == 0)
        np.testing.assert_allclose(J, ref, rtol=1e-8)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_cstr_kappa_from_the_compiled_loops_matches_stepwise(cstr):
    model, task, W, _, _ = cstr
    kw = dict(seed=6, batch_size=3, min_batches=1, max_batches=1)
    stepwise = knowledge_advantage(model, W, task, loop="stepwise", **kw)
    fast = knowledge_advantage(model, W, task, **kw)
    assert fast.solver.n_rerun == 0 and fast.solver.n_flagged == 0
    assert abs(fast.kappa - stepwise.kappa) < 1e-9


def _step_counts(model, task, x0, n_steps):
    """The step's ``counts`` summed over a nominal closed loop of ``n_steps`` from ``x0``, and its flags."""
    from gym_litmus.control.compiled import STEP_COUNTS, sqp_step_function
    from gym_litmus.control.nlp import MPCProblem
    from gym_litmus.model.approx import ModelFunctions

    fns = ModelFunctions(model)
    prob = MPCProblem.build(fns, task)
    step = sqp_step_function(prob, counts=True)
    assert step.n_out() == 7 and step.name_out(6) == "counts"
    z, lam_g, lam_x, x = prob.initial_guess(x0), np.zeros(prob.ng), np.zeros(prob.nz), x0
    total, flags = np.zeros(len(STEP_COUNTS)), 0
    for k in range(n_steps):
        u, z, lam_g, lam_x, ok, _, counts = (
            np.asarray(v).ravel() for v in step(x, z, lam_g, lam_x, np.zeros(fns.nw * task.horizon), float(k == 0))
        )
        total, flags = total + counts, flags + int(ok[0] != 1.0)
        x = np.asarray(fns.f(x, u, np.zeros(fns.nw))).ravel()
    return dict(zip(STEP_COUNTS, total.astype(int).tolist(), strict=True)), flags


def test_the_step_counts_its_active_set_updates_regularisations_and_backtracks(cstr):
    from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task

    model = CartPoleModel()
    counts, flags = _step_counts(model, cartpole_task(model, horizon=15), np.array([0.0, 0.0, 0.5, 0.0]), 30)
    # convex QPs, a saturated start: the full steps are taken at once, nothing is regularised
    assert flags == 0 and counts["sqp_iterations"] >= 30
    assert counts["regularised_qps"] == counts["backtracks"] == counts["line_search_failures"] == 0
    cstr_model, cstr_task, _, x0s, _ = cstr
    counts, flags = _step_counts(cstr_model, cstr_task, x0s[0], 20)
    # the receding horizon moves the bang-bang switch: the fast path follows it by updates
    assert flags == 0 and counts["active_set_updates"] > 0


def test_the_general_solvers_qp_is_strictly_convex_on_the_dynamics(cstr):
    import casadi as ca
    from scipy.linalg import null_space

    from gym_litmus.control.nlp import MPCProblem
    from gym_litmus.control.riccati import SHIFTS, input_diagonal, multiple_shooting, shift_is_enough
    from gym_litmus.model.approx import ModelFunctions

    model, task, _, _, _ = cstr
    prob = MPCProblem.build(ModelFunctions(model), task)
    lam_g, mu = ca.SX.sym("lam_g", prob.ng), ca.SX.sym("mu")
    H, _ = ca.hessian(prob.f + ca.dot(lam_g, prob.g), prob.z)
    J = ca.jacobian(prob.g, prob.z)
    assert multiple_shooting(prob, H, J)
    data = ca.Function("data", [prob.z, prob.p, lam_g], [H, J])
    enough = ca.Function("enough", [prob.z, prob.p, lam_g, mu], [shift_is_enough(prob, H, J, mu)])
    # a plan with the multipliers of the economic cost's cost-to-go: an indefinite Hessian
    x0 = np.array([0.85, 0.15, 320.0])
    z = prob.initial_guess(x0)
    p = np.concatenate([x0, np.zeros(prob.p.numel() - 3)])
    lg = np.tile([-1.0, 1.0, 0.1], task.horizon + 1) * np.repeat(np.linspace(20, 1, task.horizon + 1), 3)
    Hv, Jv = (np.asarray(ca.DM(m).full()) for m in data(z, p, lg))
    Z = null_space(Jv)
    assert np.linalg.eigvalsh(Z.T @ Hv @ Z).min() < 0 and float(enough(z, p, lg, 0.0)) == 0.0
    scale = 1 + np.abs(Hv).max()
    shift = next(s * scale for s in SHIFTS if float(enough(z, p, lg, s * scale)) == 1.0)
    shifted = Hv + shift * np.asarray(ca.DM(input_diagonal(prob), 1.0).full())
    assert np.linalg.eigvalsh(Z.T @ shifted @ Z).min() > 0


def _stiff_friction_cartpole():
    """A cart pole with Coulomb friction on the cart, ``tanh(v / 0.01)``: stiff, nearly nonsmooth."""
    import casadi as ca

    from gym_litmus_envs.cartpole import GRAVITY, TAU, CartPoleModel

    class Friction(CartPoleModel):
        def f(self, x, u, w):
            v, th, om = x[1], x[2], x[3]
            total, ml, half = 1.1, 0.05, 0.5
            force = u[0] - 0.1 * total * GRAVITY * ca.tanh(v / 0.01)
            temp = (force + ml * om**2 * ca.sin(th)) / total
            th_acc = (GRAVITY * ca.sin(th) - ca.cos(th) * temp) / (half * (4 / 3 - 0.1 * ca.cos(th) ** 2 / total))
            x_acc = temp - ml * th_acc * ca.cos(th) / total
            return ca.vertcat(x[0] + TAU * v, v + TAU * x_acc, th + TAU * om, om + TAU * th_acc) + w

    return Friction()


def _clipped_cartpole():
    """The cart pole with its force clipped to the bounds by fmin/fmax in f, as a user writes it."""
    import casadi as ca

    from gym_litmus_envs.cartpole import CartPoleModel

    class Clipped(CartPoleModel):
        def f(self, x, u, w):
            return super().f(x, ca.fmin(ca.fmax(u, -10.0), 10.0), w)

    return Clipped()


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_a_stiff_friction_model_falls_back_with_counts_not_errors():
    model = _stiff_friction_cartpole()
    task = model.task.replace(n_steps=60, horizon=15)
    W = DisturbanceSet((-0.002,) * 4, (0.002,) * 4)
    kw = dict(seed=1, batch_size=4, min_batches=1, max_batches=1)
    fast = knowledge_advantage(model, W, task, **kw)
    stepwise = knowledge_advantage(model, W, task, loop="stepwise", **kw)
    # flagged episodes are re-run stepwise, and counted: the same kappa
    assert fast.solver.n_flagged >= fast.solver.n_rerun and fast.solver.n_rerun <= 4
    assert fast.solver.n_failed == 0 and abs(fast.kappa - stepwise.kappa) < 1e-9
    # the MPC's compiled step solves most of them (a flagged one goes to IPOPT, counted)
    runner = ClosedLoopRunner(model, task, solver="compiled")
    x0, w = sample_scenario(scenario_seed(np.random.SeedSequence(1), 0), task, W)
    runner.episode_cost(x0, w, False)
    stats = runner.mpc.stats()
    assert stats.n_failed == 0 and 0 < stats.n_retried < stats.n_solves / 2
    # straight to IPOPT: sqpmethod (which fails where the globalised compiled SQP does) is never built
    assert set(runner.mpc._solvers) == {"ipopt"}


def test_an_input_clip_in_the_model_runs_on_the_compiled_path():
    from gym_litmus.control.mpc import MPC
    from gym_litmus_envs.cartpole import CartPoleModel

    clipped, plain = _clipped_cartpole(), CartPoleModel()
    task = plain.task.replace(n_steps=80, horizon=15)
    # a cold start inside X0 that saturates the force: the clip's kink is where the plan sits
    x0 = np.array([-0.23077628192907323, -0.04764954663083762, -0.09865247675974427, -0.16076197311529916])
    mpc = MPC(clipped, task, solver="compiled", jit=False)
    u = mpc.solve(x0)
    assert np.isfinite(u).all() and abs(u[0]) == 10.0 and mpc.stats().n_retried == 0
    # the clip is inactive on the feasible set: the same closed loops as without it
    W = DisturbanceSet((-0.002,) * 4, (0.002,) * 4)
    sc = [sample_scenario(scenario_seed(np.random.SeedSequence(7), i), task, W) for i in range(3)]
    x0s, ws = np.stack([x0, *[s[0] for s in sc]]), np.stack([sc[0][1], *[s[1] for s in sc]])
    J, flags, *_ = CompiledClosedLoop(clipped, task).run(x0s, ws, False)
    J_plain, *_ = CompiledClosedLoop(plain, task).run(x0s, ws, False)
    assert np.all(flags == 0)
    np.testing.assert_allclose(J, J_plain, rtol=1e-8)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_where_the_loops_ran_changes_no_result_when_solves_fall_back(tmp_path, monkeypatch):
    """kappa on a model whose loops fall back: the same, bit for bit, on the VM, on a cold cache and a warm one."""
    from concurrent.futures import wait

    from gym_litmus.control.jit import _compiles, compiler, start_later_compiles

    if compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    model = _stiff_friction_cartpole()
    task = model.task.replace(n_steps=60, horizon=15)
    W = DisturbanceSet((-0.002,) * 4, (0.002,) * 4)
    kw = dict(seed=1, batch_size=4, min_batches=2, max_batches=2, loop="compiled")
    vm = knowledge_advantage(model, W, task, jit=False, **kw)
    cold = knowledge_advantage(model, W, task, jit=True, **kw)  # C where a compile finished in time
    start_later_compiles()
    wait(_compiles().unfinished(), timeout=600)
    warm = knowledge_advantage(model, W, task, jit=True, **kw)
    assert warm.solver.n_c_episodes > 0  # the warm run's loops ran as C
    # the loops fell back: flagged episodes re-run stepwise, flagged steps retried with IPOPT
    assert vm.solver.n_rerun > 0 and vm.solver.n_retried > 0
    for other in (cold, warm):
        assert other.deltas == vm.deltas and other.kappa == vm.kappa
        for count in ("n_solves", "n_retried", "n_failed", "n_flagged", "n_rerun", "n_general_qp"):
            assert getattr(other.solver, count) == getattr(vm.solver, count), count
