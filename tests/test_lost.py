"""Lost loops: a closed loop that runs away is stopped, costed at the bound and counted; the check goes on.

Also the learnt correction's taper (bounded outside the data) and hinges (kinks), and the
verdict rules for a correction that loses the system and for kappa loops the report distrusts.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import gymnasium as gym
import numpy as np
import pytest
from _golden import SMALL

import gym_litmus
from gym_litmus import ControlTask, DisturbanceSet, Model, QuadraticCost
from gym_litmus.control.closed_loop import ClosedLoopRunner, run_scenarios
from gym_litmus.control.lost import RunningCost, cap_costs, episode_cost_bound
from gym_litmus.fit.correction import CorrectedModel, fit_residual_model, taper
from gym_litmus.report.format import pct
from gym_litmus.report.litmus_report import LitmusReport
from gym_litmus.runtime.seeding import scenario_seed


class Runaway(Model):
    """x+ = 1.5 x + 0.01 u + w: unstable, and the input is far too weak to hold it."""

    nx, nu, nw, dt = 1, 1, 1, 0.1
    disturbance_matrix = np.eye(1)

    def __init__(self) -> None:
        self.task = ControlTask(
            u_lb=(-1.0,),
            u_ub=(1.0,),
            x0_lb=(0.5,),
            x0_ub=(1.0,),
            stage_cost=QuadraticCost.from_arrays(np.eye(1), [[0.01]]),
            horizon=5,
            n_steps=2000,  # 1.5^2000 overflows to inf
        )

    def f(self, x, u, w):
        return 1.5 * x + 0.01 * u + w

    def __reduce__(self):
        return (Runaway, ())


def _jobs(n: int, seed: int = 0):
    root = np.random.SeedSequence(seed)
    return [(i, scenario_seed(root, i)) for i in range(n)]


def test_the_bound_is_a_multiple_of_the_costliest_recorded_step():
    task = Runaway().task
    X, U = np.array([[0.5], [2.0], [1.0]]), np.zeros((3, 1))
    assert episode_cost_bound(task, X, U, 100.0) == pytest.approx(100.0 * 2000 * 4.0)
    assert episode_cost_bound(task, np.zeros((3, 1)), U, 10.0) == 10.0 * 2000  # nothing recorded costs: units
    with pytest.raises(gym_litmus.InvalidArgumentError, match="factor"):
        episode_cost_bound(task, X, U, 1.0)
    capped, lost = cap_costs(np.array([1.0, np.inf, np.nan, 50.0]), 10.0)
    assert capped.tolist() == [1.0, 10.0, 10.0, 10.0] and lost.tolist() == [False, True, True, True]


@pytest.mark.parametrize("loop", ["compiled", "stepwise"])
def test_a_runaway_loop_is_lost_and_costed_at_the_bound_not_raised(loop):
    model = Runaway()
    W = DisturbanceSet((-0.01,), (0.01,))
    with pytest.raises(gym_litmus.NonFiniteDataError):  # without a bound, as before
        run_scenarios(model, model.task, W, _jobs(2), loop=loop)
    results, _ = run_scenarios(model, model.task, W, _jobs(2), loop=loop, cost_bound=1e6)
    assert [r.nominal_cost for r in results] == [1e6, 1e6] and [r.oracle_cost for r in results] == [1e6, 1e6]
    assert all(r.delta == 0.0 for r in results)  # both lost: neither knows better


def test_kappa_counts_its_lost_loops():
    model = Runaway()
    k = gym_litmus.knowledge_advantage(
        model, DisturbanceSet((-0.01,), (0.01,)), seed=0, batch_size=2, min_batches=2, max_batches=2, cost_bound=1e6
    )
    assert (k.n_lost_nominal, k.n_lost_oracle, k.cost_bound) == (4, 4, 1e6)
    assert np.isfinite(k.kappa)


def test_a_lost_trajectory_ends_where_it_was_lost():
    model = Runaway()
    runner = ClosedLoopRunner(model, model.task)
    X, U, J = runner.trajectory(np.array([1.0]), np.zeros((2004, 1)), False, cost_bound=1e3)
    assert J == 1e3 and 0 < len(X) < 2000 and len(X) == len(U) and np.isfinite(X).all()
    running = RunningCost(runner._stage, 4.5, block=1)  # a look at every step
    assert not running.add(np.array([1.0]), np.array([0.0])) and running.add(np.array([2.0]), np.array([0.0]))
    assert running.capped(123.0) == 4.5


class _FailsFrom:
    """An MPC whose solves fail from solve ``start`` on, except those listed in ``ok``:
    it applies its shifted plan (here, 0), and counts the failure as :class:`MPC` does."""

    def __init__(self, start: int, ok: tuple[int, ...] = ()) -> None:
        self.start, self.ok, self.n, self.n_failed = start, ok, 0, 0

    def reset(self, slot=None):
        self.n = 0

    def mark(self):
        return (self.n, 0, self.n_failed, 0, 0)

    def solve(self, x, w=None, *, slot=0):
        if self.n >= self.start and self.n not in self.ok:
            self.n_failed += 1
        self.n += 1
        return np.zeros(1)


def test_a_loop_whose_mpc_failed_a_horizon_of_solves_in_a_row_is_lost():
    model = Runaway()
    runner = ClosedLoopRunner(model, model.task)
    N, x0, w = model.task.horizon, np.array([0.5]), np.zeros((2004, 1))
    # solves 3 .. 3 + N - 1 fail: the shifted plan has run out, no controller steers the loop
    X, U, J = runner.trajectory(x0, w, False, mpc=_FailsFrom(3), cost_bound=1e300)
    assert J == 1e300 and len(X) == len(U) == 3 + N - 1
    # one success in between starts the count again: the loop runs until its cost is lost
    mpc = _FailsFrom(3, ok=(3 + N - 1,))
    X, _, _ = runner.trajectory(x0, w, False, mpc=mpc, cost_bound=1e300)
    assert len(X) == 3 + N + N - 1
    # without a bound a failing MPC goes on applying its plan, as before (here it overflows)
    with pytest.raises(gym_litmus.NonFiniteDataError):
        runner.trajectory(x0, w, False, mpc=_FailsFrom(3))
    running = RunningCost(runner._stage, 1.0, n_lanes=2, horizon=2)
    assert not running.solve_lost(True, 0) and not running.solve_lost(True, 1) and not running.solve_lost(False, 1)
    assert running.solve_lost(True, 0) and not running.solve_lost(True, 1) and running.lost.tolist() == [True, False]
    assert not RunningCost(runner._stage, 1.0).solve_lost(True)  # no horizon: never for this reason


def test_the_correction_is_bounded_outside_the_data_and_exact_inside(double_integrator, fns):
    rng = np.random.default_rng(0)
    x, u = rng.uniform(-1, 1, size=(400, 2)), rng.uniform(-1, 1, size=(400, 1))
    effect = np.c_[0.02 * x[:, 1] ** 2, 0.05 * x[:, 1] * u[:, 0]]  # polynomial: unbounded if extrapolated
    x_next = fns.f_batch(x, u, effect)
    data = gym_litmus.Transitions(x=x, u=u, x_next=x_next, y_next=x_next, episode=np.repeat(np.arange(8), 50))
    fit = fit_residual_model(fns, data, seed=0)
    inside = fit.predict(x[:5], u[:5])
    untapered = dataclasses.replace(fit, z_low=(), z_high=())
    np.testing.assert_array_equal(inside, untapered.predict(x[:5], u[:5]))  # the taper is 1 on the data
    far = np.array([[0.0, 1e3], [0.0, 1e6]]), np.array([[1.0], [1.0]])
    assert np.abs(untapered.predict(*far)).max() > 1e3  # what extrapolation would plan with
    bounded = fit.predict(*far)
    assert np.abs(bounded).max() < 1.0 and np.allclose(bounded[0], bounded[1])  # flat far out
    # the MPC plans with the same taper: CasADi and numpy agree, the twin too
    folded = gym_litmus.ModelFunctions(CorrectedModel(double_integrator, fit))
    np.testing.assert_allclose(folded.f_batch(*far, np.zeros((2, 2))) - fns.f_batch(*far, np.zeros((2, 2))), bounded)
    z = np.linspace(-5, 5, 101)
    t = taper(z, -1.0, 2.0)
    assert np.all(np.diff(t) > 0) and t.min() > -2.0 and t.max() < 3.0
    np.testing.assert_array_equal(t[(z >= -1) & (z <= 2)], z[(z >= -1) & (z <= 2)])


def test_hinges_are_chosen_for_a_kink_and_not_for_a_smooth_effect(double_integrator, fns):
    rng = np.random.default_rng(1)
    x, u = rng.uniform(-1, 1, size=(600, 2)), rng.uniform(-1, 1, size=(600, 1))

    def fit(effect):
        x_next = fns.f_batch(x, u, effect)
        data = gym_litmus.Transitions(x=x, u=u, x_next=x_next, y_next=x_next, episode=np.repeat(np.arange(12), 50))
        return fit_residual_model(fns, data, seed=0)

    deadzone = u[:, 0] - np.clip(u[:, 0], -0.4, 0.4)  # no force below 0.4 of the range
    kinked = fit(np.c_[np.zeros(600), -0.1 * np.clip(u[:, 0], -0.4, 0.4)])
    assert kinked.knots and kinked.cv_r2[1] > 0.99
    error = np.abs(kinked.predict(x, u)[:, 1] - 0.1 * (deadzone - u[:, 0]))
    assert error.mean() < 2e-3, error.mean()  # of a kink 0.04 high; the hinges are rounded
    linear = fit(np.c_[np.zeros(600), 0.01 * x[:, 1]])
    assert not linear.knots  # nothing a hinge adds on held-out episodes


@functools.cache
def _golden(case: str) -> LitmusReport:
    """A small default-path check of the golden case ``case`` (tests/_golden.py's settings)."""
    env = gym.make("gym_litmus/CartPole-v0", scenario=case.removeprefix("cartpole-"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # three batches do not converge
        return gym_litmus.check(
            env,
            env.unwrapped.approx_model,
            seed=0,
            options=gym_litmus.CheckOptions.of(**SMALL),
            execution=gym_litmus.ExecutionOptions(progress=False),
        )


def test_a_correction_that_loses_the_system_realises_no_gain_and_says_so():
    report = _golden("cartpole-constant-bias")
    assert report.verdict == "rl-recommended" and report.plant is not None
    bound = 1e4
    lost_plant = dataclasses.replace(
        report.plant, gain=-2.5, ci_low=-4.0, ci_high=-1.0, cost_bound=bound, n_lost_learnt=6
    )
    lost = dataclasses.replace(report, plant=lost_plant)
    assert lost.verdict != "rl-recommended" and not lost.passed
    assert "lost the system in 6 of 20 episodes on the real env" in lost.explanation
    assert "loses the system in 6 of 20 episodes" in lost.headline and "raises the cost by 250" in lost.headline
    again = LitmusReport.from_json(lost.to_json())
    assert again.plant.n_lost_learnt == 6 and again == lost


def test_distrusted_kappa_loops_leave_the_verdict_to_the_plant():
    report = _golden("cartpole-state-noise")
    assert report.sanity is not None and report.plant is not None and report.irreducible is not None
    irreducible = dataclasses.replace(report.irreducible, kappa=0.5, ci_low=0.45, ci_high=0.55)
    plant = dataclasses.replace(report.plant, gain=0.02, ci_low=-0.01, ci_high=0.05)
    trusted = dataclasses.replace(report, irreducible=irreducible, plant=plant)
    assert trusted.verdict == "rl-unlikely-to-help" and not trusted.loops_distrusted
    distrusted = dataclasses.replace(trusted, sanity=dataclasses.replace(report.sanity, loops_distrusted=True))
    assert distrusted.verdict == "model-based-sufficient"
    assert "is not meaningful here" in distrusted.headline and "not meaningful here" in distrusted.explanation
    # learning that pays on the plant still decides, distrusted loops or not
    pays = dataclasses.replace(distrusted, plant=dataclasses.replace(plant, gain=0.3, ci_low=0.2, ci_high=0.4))
    assert pays.verdict == "rl-recommended"


def test_an_mpc_that_fails_on_its_own_learnt_model_is_reported_as_a_doubt_not_a_measurement():
    report = _golden("cartpole-constant-bias")
    assert report.learnable is not None and report.correction is not None and not report.correction.null
    assert not report.planner_fails_on_correction and report.doubts == ()
    # worse than the nominal MPC on the learnt model, but within the threshold: horizon effects, noise
    noise = dataclasses.replace(report.learnable, kappa=-0.05, ci_low=-0.09, ci_high=-0.01)
    assert not dataclasses.replace(report, learnable=noise).planner_fails_on_correction
    failing = dataclasses.replace(report.learnable, kappa=-42.5, ci_low=-50.0, ci_high=-35.0)
    plant = dataclasses.replace(report.plant, gain=-0.005, ci_low=-0.02, ci_high=0.01)
    doubtful = dataclasses.replace(report, learnable=failing, plant=plant)
    assert doubtful.planner_fails_on_correction
    # the verdict errs on the side the check can afford, and says why it may be wrong
    assert doubtful.verdict != "rl-recommended" and not doubtful.passed
    assert len(doubtful.doubts) == 1 and doubtful.doubts[0] in doubtful.warnings
    assert "fails on the learnt model itself" in doubtful.headline and "believe" not in doubtful.explanation
    assert "errs on the side of not training" in doubtful.explanation
    assert "costs 43.5x what the nominal MPC costs" in doubtful.doubts[0]
    assert "compensate it in the env (an action wrapper that inverts it) and check again" in doubtful.doubts[0]
    assert "plans with it costs 4250.0 % more than the nominal MPC" in " ".join(str(doubtful).split())
    assert f"the paper's kappa is {pct(report.kappa)}" in doubtful.doubts[0]
    # learning that pays on the plant still decides, and needs no doubt on the first screen
    pays = dataclasses.replace(doubtful, plant=dataclasses.replace(plant, gain=0.3, ci_low=0.2, ci_high=0.4))
    assert pays.verdict == "rl-recommended" and "fails on the learnt model itself" not in pays.headline
    again = LitmusReport.from_json(doubtful.to_json())
    assert again.planner_fails_on_correction and again.warnings == doubtful.warnings


def test_a_rise_in_cost_is_given_with_the_interval_of_the_rise_not_of_the_gain():
    report = _golden("cartpole-constant-bias")
    plant = dataclasses.replace(report.plant, gain=-4.54, ci_low=-7.147, ci_high=-2.348)
    worse = dataclasses.replace(report, plant=plant)
    stated = "raises the cost by 454.0 % on the real env (95 % CI 234.8 % to 714.7 %)"
    assert stated in worse.headline and stated in worse.explanation
    assert "(95 % CI 234.8 % to 714.7 %; 20 episodes each" in " ".join(str(worse).split())  # the plant line
    straddles = dataclasses.replace(report, plant=dataclasses.replace(plant, gain=-0.005, ci_low=-0.16, ci_high=0.196))
    assert "raises the cost by 0.5 % on the real env (95 % CI -19.6 % to 16.0 %)" in straddles.headline
    assert "cuts the cost by 19.7 % on the real env (95 % CI" in report.headline  # a cut: the gain's own interval


def test_a_verdict_resting_on_an_unsettled_kappa_irreducible_is_provisional_and_negative_figures_read_plainly():
    report = _golden("cartpole-state-noise")
    irr = dataclasses.replace(report.irreducible, kappa=-38.1, converged=False, decided=False, not_needed=False)
    unsettled = dataclasses.replace(report, irreducible=irr)
    assert unsettled.verdict == "model-based-sufficient" and unsettled.irreducible_unsettled
    assert "kappa_irreducible's side of the threshold" in unsettled.headline and "Provisional" in unsettled.headline
    assert "would not cut the cost (kappa_irreducible -3810.0 %)" in unsettled.headline
    assert "cut the cost by only -" not in unsettled.headline
    # decided, or not needed because learning pays: the verdict does not rest on an open estimate
    decided = dataclasses.replace(report, irreducible=dataclasses.replace(irr, decided=True))
    assert not decided.irreducible_unsettled and "kappa_irreducible's side" not in decided.headline
    pays = dataclasses.replace(unsettled, plant=dataclasses.replace(report.plant, gain=0.3, ci_low=0.2, ci_high=0.4))
    assert pays.verdict == "rl-recommended" and not pays.irreducible_unsettled
