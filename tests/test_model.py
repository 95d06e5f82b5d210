import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

import gym_litmus
from gym_litmus import ControlTask, ModelFunctions, ODEModel, QuadraticCost, discretize
from gym_litmus.data.collect import collect_trajectories


def decay(x, u, w):
    return -x + u + w


@pytest.mark.parametrize(("method", "tol"), [("euler", 3e-2), ("rk4", 1e-6)])
def test_discretize_matches_the_exact_solution(method, tol):
    step = discretize(decay, 0.1, method)
    x = 1.0
    for _ in range(10):
        x = step(x, 0.0, 0.0)
    assert x == pytest.approx(np.exp(-1.0), abs=tol)


def test_ode_model_traces_with_casadi_and_evaluates_numerically():
    model = ODEModel(decay, nx=1, nu=1, nw=1, dt=0.1, method="rk4", substeps=2)
    fns = ModelFunctions(model)
    assert (fns.nx, fns.nu, fns.nw, fns.ny) == (1, 1, 1, 1)
    assert fns.step(np.ones(1), np.zeros(1), np.zeros(1))[0] == pytest.approx(np.exp(-0.1), abs=1e-8)
    X = np.ones((5, 1))
    np.testing.assert_allclose(fns.f_batch(X, X * 0, X * 0).ravel(), np.full(5, np.exp(-0.1)), atol=1e-8)


def test_a_wrong_disturbance_matrix_is_rejected():
    class Liar(gym_litmus.Model):
        nx, nu, nw, dt = 1, 1, 1, 0.1
        disturbance_matrix = np.array([[2.0]])

        def f(self, x, u, w):
            return x + u + w

    with pytest.raises(gym_litmus.InvalidModelError, match="disturbance_matrix"):
        ModelFunctions(Liar())


def test_a_model_returning_the_wrong_shape_is_rejected():
    class Short(gym_litmus.Model):
        nx, nu, nw, dt = 2, 1, 2, 0.1

        def f(self, x, u, w):
            return x[0] + u

    with pytest.raises(gym_litmus.DimensionMismatchError, match="model.f returned shape"):
        ModelFunctions(Short())


def test_control_task_validates_bounds():
    cost = QuadraticCost.from_arrays(np.eye(1), np.eye(1))
    with pytest.raises(ValueError, match="u_lb must be <= u_ub"):
        ControlTask(u_lb=(1.0,), u_ub=(0.0,), x0_lb=(0.0,), x0_ub=(1.0,), stage_cost=cost)
    with pytest.raises(ValueError, match="horizon"):
        ControlTask(u_lb=(0.0,), u_ub=(1.0,), x0_lb=(0.0,), x0_ub=(1.0,), stage_cost=cost, horizon=0)


def test_mpc_respects_state_bounds(double_integrator):
    task = double_integrator.task.replace(x_lb=(-10.0, -0.2), x_ub=(10.0, 0.2))
    mpc = gym_litmus.MPC(double_integrator, task)
    fns = ModelFunctions(double_integrator)
    x = np.array([1.0, 0.0])
    vmax = 0.0
    for _ in range(60):
        x = fns.step(x, mpc.solve(x), np.zeros(2))
        vmax = max(vmax, abs(x[1]))
    assert vmax <= 0.2 + 1e-7
    assert abs(x[0]) < 0.5  # and it still drives the position home


def test_collection_with_random_and_custom_behaviours(cartpole_model):
    task = cartpole_model.task.replace(n_steps=20)
    env = gym_litmus.LitmusWrapper(gym.make("gym_litmus/CartPole-v0"), cartpole_model)
    s = collect_trajectories(env, task, 2, seed=np.random.SeedSequence(0), behaviour="random")
    assert s.n_collected == 2 and s.initial_states_from_x0 and s.solver.n_solves == 0
    calls = []

    def policy(state, rng):
        calls.append(state)
        return np.array([20.0])  # clipped to the input bound

    collect_trajectories(env, task, 1, seed=np.random.SeedSequence(1), behaviour=policy)
    assert len(calls) == 20 and np.all(env.trajectories[-1].actions == 10.0)
    assert [len(t) for t in env.trajectories] == [20, 20, 20]


def test_an_env_that_ignores_initial_states_is_detected_and_set_by_its_state_attribute(cartpole_model):
    class IgnoresOptions(gym.Wrapper):
        def reset(self, *, seed=None, options=None):
            return self.env.reset(seed=seed)

    env = gym_litmus.LitmusWrapper(IgnoresOptions(gym.make("gym_litmus/CartPole-v0")), cartpole_model)
    s = collect_trajectories(env, cartpole_model.task.replace(n_steps=5), 2, seed=np.random.SeedSequence(0))
    assert s.reset_method == "state-attribute" and s.initial_states_from_x0 and s.n_from_x0 == 2

    class HidesItsState(IgnoresOptions):
        @property
        def unwrapped(self):
            return self  # no state attribute to set

    env = gym_litmus.LitmusWrapper(HidesItsState(gym.make("gym_litmus/CartPole-v0")), cartpole_model)
    s = collect_trajectories(env, cartpole_model.task.replace(n_steps=5), 1, seed=np.random.SeedSequence(0))
    assert s.reset_method == "none" and not s.initial_states_from_x0


def test_casadi_symbols_and_numbers_give_the_same_cost():
    cost = QuadraticCost.from_arrays(np.diag([1.0, 2.0]), [[0.5]], x_ref=[1.0, 0.0])
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("c", [x, u], [cost(x, u)])
    assert float(f([2.0, 1.0], [2.0])) == pytest.approx(1 + 2 + 2)
    assert float(cost(ca.DM([2.0, 1.0]))) == pytest.approx(3.0)


def test_evaluate_dense_matches_the_function_on_a_batch_and_refuses_wrong_arguments():
    from gym_litmus import InvalidArgumentError
    from gym_litmus.model.fastcall import evaluate_dense

    x, u = ca.SX.sym("x", 3), ca.SX.sym("u")
    f = ca.Function("f", [x, u], [ca.vertcat(ca.sin(x[0]) * u, x[1] + x[2]), ca.dot(x, x)]).map(4)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(4, 3)).astype(np.float32)  # rows as the samples, float32 as envs give them
    U = rng.normal(size=4)
    ref = [np.asarray(o).ravel(order="F") for o in f(X.T.astype(float), U[None, :])]
    for a, b in zip(evaluate_dense(f, [X, U]), ref, strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(InvalidArgumentError, match="takes 2 inputs, got 1"):
        evaluate_dense(f, [X])
    with pytest.raises(InvalidArgumentError, match="input 1 takes 4 values, got 3"):
        evaluate_dense(f, [X, U[:3]])


def test_numpy_call_matches_the_function_and_survives_pickling():
    import copy
    import pickle

    import casadi as ca
    import gymnasium as gym

    from gym_litmus import InvalidArgumentError
    from gym_litmus.model.fastcall import NumpyCall

    x, u = ca.SX.sym("x", 3), ca.SX.sym("u")
    f = ca.Function("f", [x, u], [ca.vertcat(ca.sin(x[0]) * u, x[1] + x[2]), ca.dot(x, x)])
    call = NumpyCall(f)
    xv, uv = np.array([0.3, -1.0, 2.0]), 0.7
    ref = [np.asarray(o).ravel() for o in f(xv, uv)]
    for c in (call, pickle.loads(pickle.dumps(call))):
        out = c(xv, uv)
        for a, b in zip(out, ref, strict=True):
            np.testing.assert_array_equal(a, b)
    out[0][0] = 99.0  # results are copies, not views of the buffers
    np.testing.assert_array_equal(call(xv, uv)[0], ref[0])
    with pytest.raises(InvalidArgumentError, match="dense"):
        NumpyCall(ca.Function("g", [x], [ca.SX(ca.Sparsity.diag(3), x)]))
    env = gym.make("gym_litmus/CartPole-v0")
    env.reset(seed=0)
    clone = copy.deepcopy(env.unwrapped)  # an env holding NumpyCalls still copies
    assert clone.step(np.array([1.0], dtype=np.float32))[1] == env.unwrapped.step(np.array([1.0], dtype=np.float32))[1]
