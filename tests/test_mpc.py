import gymnasium as gym
import numpy as np
import pytest

from gym_litmus import MPC, DimensionMismatchError, InvalidArgumentError, ModelFunctions


def test_mpc_stabilises_the_cartpole_and_respects_input_bounds(cartpole_model, short_cartpole_task):
    mpc = MPC(cartpole_model, short_cartpole_task)
    fns = ModelFunctions(cartpole_model)
    x = np.array([0.3, 0.2, 0.2, 0.2])
    for _ in range(300):
        u = mpc.solve(x)
        assert -10.0 - 1e-9 <= u[0] <= 10.0 + 1e-9
        x = fns.step(x, u, np.zeros(4))
    assert np.max(np.abs(x)) < 1e-2
    stats = mpc.stats()
    assert stats.n_solves == 300 and stats.n_failed == 0 and stats.median_solve_ms > 0


def test_sqp_and_ipopt_agree(cartpole_model, short_cartpole_task):
    x = np.array([0.2, -0.1, 0.15, 0.0])
    u_sqp = MPC(cartpole_model, short_cartpole_task).solve(x)
    u_ipopt = MPC(cartpole_model, short_cartpole_task, solver="ipopt").solve(x)
    np.testing.assert_allclose(u_sqp, u_ipopt, atol=1e-5)


def test_oracle_uses_the_disturbance_it_is_given(cartpole_model, short_cartpole_task):
    mpc = MPC(cartpole_model, short_cartpole_task)
    x = np.zeros(4)
    assert mpc.solve(x) == pytest.approx(0.0, abs=1e-9)
    w = np.tile([0.0, 0.0, 0.0, 0.005], (short_cartpole_task.horizon, 1))
    mpc.reset()
    assert abs(mpc.solve(x, w)[0]) > 1e-3  # it acts against a bias it knows about
    mpc.reset()
    np.testing.assert_array_equal(mpc.solve(x, np.zeros_like(w)), MPC(cartpole_model, short_cartpole_task).solve(x))


def test_mpc_validates_inputs(cartpole_model, short_cartpole_task):
    mpc = MPC(cartpole_model, short_cartpole_task)
    with pytest.raises(DimensionMismatchError, match="x has shape"):
        mpc.solve(np.zeros(3))
    with pytest.raises(DimensionMismatchError, match="w has shape"):
        mpc.solve(np.zeros(4), np.zeros((2, 4)))
    with pytest.raises(InvalidArgumentError, match="solver"):
        MPC(cartpole_model, short_cartpole_task, solver="acados")


def test_mpc_is_scored_by_sb3_evaluate_policy(cartpole_model, short_cartpole_task):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    def make():
        return Monitor(gym.make("gym_litmus/CartPole-v0", scenario="none", max_episode_steps=50))

    venv = DummyVecEnv([make, make])
    venv.seed(0)
    mean, std = evaluate_policy(MPC(cartpole_model, short_cartpole_task), venv, n_eval_episodes=2)
    assert -20.0 < mean <= 0.0


def test_compiled_step_matches_sqpmethod_in_closed_loop(cartpole_model, short_cartpole_task):
    fns = ModelFunctions(cartpole_model)
    rng = np.random.default_rng(0)
    w = rng.uniform(-0.002, 0.002, size=(60, 4))
    traj = {}
    for solver in ("sqp", "compiled"):
        mpc = MPC(cartpole_model, short_cartpole_task, solver=solver)
        x, xs = np.array([0.25, -0.1, 0.15, 0.1]), []
        for k in range(60):
            x = fns.step(x, mpc.solve(x), w[k])
            xs.append(x)
        traj[solver] = np.array(xs)
        assert mpc.stats().n_failed == 0
    np.testing.assert_allclose(traj["compiled"], traj["sqp"], atol=1e-7)


@pytest.mark.parametrize(
    "warm_f, cold_f, applied",
    [(2.0, 1.0, "cold"), (1.0, 2.0, "warm"), (None, 3.0, "cold"), (3.0, None, "warm")],
)
def test_a_flagged_step_applies_the_better_of_ipopts_warm_and_cold_plans(
    cartpole_model, short_cartpole_task, monkeypatch, warm_f, cold_f, applied
):
    # None: that start's IPOPT solve fails. The cold start is the MPC's initial guess at x.
    mpc = MPC(cartpole_model, short_cartpole_task, solver="compiled", jit=False)
    x = np.array([0.1, 0.0, 0.05, 0.0])
    mpc.solve(x)  # a real solve: slot 0 now holds a warm start
    step = mpc._compiled

    def flagged(packed):  # the compiled step's result with its ok flag (second to last) cleared
        out = step(packed)
        out[-2] = 0.0
        return out

    monkeypatch.setattr(mpc, "_compiled", flagged)
    marker = {"warm": 0.125, "cold": 0.25}

    def fake_ipopt(solver, args):
        start = "cold" if np.array_equal(np.asarray(args["x0"]), mpc.problem.initial_guess(x)) else "warm"
        f = warm_f if start == "warm" else cold_f
        z = np.array(args["x0"], dtype=float)
        z[mpc.problem.u0_slice] = marker[start]
        sol = {
            "x": z,
            "f": np.inf if f is None else f,
            "lam_x": np.zeros(mpc.problem.nz),
            "lam_g": np.zeros(mpc.problem.ng),
        }
        return sol, f is not None

    monkeypatch.setattr(mpc, "_call", fake_ipopt)
    before = mpc.stats()
    u = mpc.solve(x)
    assert u[0] == pytest.approx(marker[applied] * mpc.problem.su[0])
    after = mpc.stats()
    assert after.n_retried == before.n_retried + 1 and after.n_failed == before.n_failed
