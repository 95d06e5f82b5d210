"""The searching MPC: where the MPC's solver cannot cross a flat region of the model, a search does.

A deadzone makes the model flat in the input around zero: an SQP warm-started at zero
input sees no use in pushing and never does. :class:`SearchingMPC` adds a start found by
a cross-entropy search over input sequences; the check runs the plant check with it
where the MPC fails on its own learnt model, and the verdict follows that figure.
"""

from __future__ import annotations

import dataclasses
import warnings

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

import gym_litmus
from gym_litmus import ControlTask, Model, QuadraticCost
from gym_litmus.control.mpc import MPC
from gym_litmus.control.search import SearchingMPC
from gym_litmus.data.reset import InitialStateSetter, make_to_state
from gym_litmus.measure.rollout import initial_states, rollouts
from gym_litmus.pipeline import stages
from gym_litmus.report.litmus_report import LitmusReport
from gym_litmus.runtime.seeding import phase_seed

WIDTH = 0.5  # of the deadzone, on inputs in [-1, 1]


def deadzone(u):
    """No force below WIDTH, the rest passed on (CasADi or numpy)."""
    if isinstance(u, (ca.SX, ca.MX, ca.DM)):
        return ca.fmax(u - WIDTH, 0) + ca.fmin(u + WIDTH, 0)
    return np.maximum(u - WIDTH, 0) + np.minimum(u + WIDTH, 0)


def task(n_steps: int = 60) -> ControlTask:
    return ControlTask(
        u_lb=(-1.0,),
        u_ub=(1.0,),
        x0_lb=(-0.3, -0.2),
        x0_ub=(0.3, 0.2),
        stage_cost=QuadraticCost.from_arrays(np.diag([1.0, 0.1]), [[0.01]]),
        horizon=10,
        n_steps=n_steps,
    )


def pole_step(x, u, force):
    """An inverted pendulum (angle, rate), ``dt`` 0.1, linearised: it falls unless the input holds it."""
    return x[0] + 0.1 * x[1], x[1] + 0.1 * (x[0] + 2.0 * force)


class Pole(Model):
    """The nominal model, without the deadzone."""

    nx, nu, nw, dt = 2, 1, 2, 0.1
    disturbance_matrix = np.eye(2)
    dead = False

    def __init__(self) -> None:
        self.task = task()

    def f(self, x, u, w):
        return ca.vertcat(*pole_step(x, u, deadzone(u[0]) if self.dead else u[0])) + w


class DeadPole(Pole):
    """The pole as it is: its actuator has a deadzone."""

    dead = True


class DeadPoleEnv(gym.Env):
    """The deadzone pole with a little process noise; starts from ``options["initial_state"]`` when given."""

    def __init__(self) -> None:
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        x0 = None if options is None else options.get("initial_state")
        self.state = self.np_random.uniform((-0.3, -0.2), (0.3, 0.2)) if x0 is None else np.asarray(x0, float).copy()
        return self.state.copy(), {}

    def step(self, action):
        u = float(np.clip(np.asarray(action, float), -1.0, 1.0)[0])
        self.state = np.array(pole_step(self.state, u, deadzone(u))) + self.np_random.normal(0.0, 1e-3, 2)
        return self.state.copy(), 0.0, False, False, {}


def _rollout_cost(model, x0, inputs):
    """The MPC's objective of applying ``inputs`` from ``x0`` on ``model`` (no terminal cost here)."""
    cost, x = 0.0, np.asarray(x0, float)
    for u in inputs:
        cost += x @ np.diag([1.0, 0.1]) @ x + 0.01 * u**2
        x = np.asarray(ca.DM(model.f(ca.DM(x), ca.DM([u]), ca.DM.zeros(2)))).ravel()
    return cost


def step_all(model, X, U):
    """Each row of ``X`` one nominal model step on, under its row of ``U``."""
    return np.array(
        [np.asarray(ca.DM(model.f(ca.DM(x), ca.DM(u), ca.DM.zeros(2)))).ravel() for x, u in zip(X, U, strict=True)]
    )


def test_on_a_deadzone_the_mpc_never_pushes_and_the_search_does():
    model, x0 = DeadPole(), np.array([0.3, 0.0])
    mpc = MPC(model, model.task, solver="compiled", jit=False)
    plain = mpc.solve_batch(x0[None], [0]).u[0, 0]
    plan_plain = np.concatenate([[plain], mpc.planned_inputs(0)[:-1]])
    assert abs(plain) < WIDTH  # inside the deadzone: the model shows it no effect
    searching = SearchingMPC(MPC(model, model.task, solver="compiled", jit=False), [0.5], np.random.SeedSequence(0))
    pushed = searching.solve_batch(x0[None], [0]).u[0, 0]
    plan_pushed = np.concatenate([[pushed], searching.mpc.planned_inputs(0)[:-1]])
    assert pushed < -WIDTH  # through the deadzone, towards the origin
    assert _rollout_cost(model, x0, plan_pushed) < _rollout_cost(model, x0, plan_plain)  # by its own measure


def test_on_a_smooth_model_the_search_never_wins_and_the_inputs_are_the_mpcs():
    model = Pole()
    X = np.array([[0.3, 0.0], [-0.2, 0.1], [0.1, -0.2]])
    mpc = MPC(model, model.task, solver="compiled", jit=False)
    searching = SearchingMPC(MPC(model, model.task, solver="compiled", jit=False), [0.5], np.random.SeedSequence(1))
    for _ in range(5):  # a few closed-loop steps, each lane on its own warm start
        u, v = mpc.solve_batch(X, [0, 1, 2]).u, searching.solve_batch(X, [0, 1, 2]).u
        np.testing.assert_array_equal(u, v)
        X = step_all(model, X, u)


def test_lanes_together_give_what_each_gives_alone():
    model, seed = DeadPole(), np.random.SeedSequence(2)
    X = np.array([[0.3, 0.0], [-0.2, 0.1], [0.1, -0.2]])

    def searching():
        return SearchingMPC(MPC(model, model.task, solver="compiled", jit=False), [0.5], seed)

    together = searching()
    alone = [searching() for _ in X]
    for _ in range(4):
        u = together.solve_batch(X, [0, 1, 2]).u
        each = np.array([s.solve_batch(x[None], [0]).u[0] for s, x in zip(alone, X, strict=True)])
        np.testing.assert_array_equal(u, each)
        X = step_all(model, X, u)


def test_bad_spread_and_an_oracle_window_are_refused():
    mpc = MPC(Pole(), solver="compiled", jit=False)
    with pytest.raises(gym_litmus.InvalidArgumentError, match="spread"):
        SearchingMPC(mpc, [0.0], np.random.SeedSequence(0))
    with pytest.raises(gym_litmus.InvalidArgumentError, match="spread"):
        SearchingMPC(mpc, [0.5, 0.5], np.random.SeedSequence(0))
    with pytest.raises(gym_litmus.InvalidArgumentError, match="w must be None"):
        SearchingMPC(mpc, [0.5], np.random.SeedSequence(0)).solve_batch(np.zeros((1, 2)), w=np.zeros((1, 10, 2)))


@pytest.fixture(scope="module")
def searched_report() -> LitmusReport:
    """A check whose MPC is taken to fail on its learnt model, so that its plant check searches.

    A toy deadzone's fit is smooth enough at its knots for the MPC to cross it (the
    cart-pole's and MuJoCo's deadzones, in the validity benchmark, are not), so the doubt
    is forced here: what is tested is what the check does with it.
    """
    with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the doubt and unconverged batches: asserted below
        mp.setattr(stages, "planner_fails", lambda learnable, fit, threshold: not fit.null)
        return gym_litmus.check(
            DeadPoleEnv(),
            Pole(),
            seed=0,
            options=gym_litmus.CheckOptions.of(n_trajectories=8, max_batches=3, n_plant_episodes=6),
            execution=gym_litmus.ExecutionOptions(progress=False),
        )


def test_where_the_mpc_fails_on_its_learnt_model_the_plant_check_searches_and_the_verdict_follows(searched_report):
    r = searched_report
    s, p = r.plant_searched, r.plant
    assert s is not None and p is not None and s.n_episodes == p.n_episodes == 6
    # the same episodes (initial states and env seeds): the smooth nominal model's MPC is the same controller
    assert s.nominal_cost == p.nominal_cost
    assert r.realisable_gain == s.gain and r.realisable_plant is s
    assert r.verdict == ("rl-recommended" if s.gain >= r.kappa_threshold else "model-based-sufficient")
    assert r.irreducible.not_needed  # its loops plan with the failing MPC: not what the verdict rests on
    assert "with a planner that searches" in r.explanation and "plant_searched" in r.timings
    assert "On the real env, with a planner that searches" in " ".join(str(r).split())
    again = LitmusReport.from_json(r.to_json())
    assert again == r and again.plant_searched == s and again.verdict == r.verdict
    assert r.to_dict()["summary"]["plant_gain_searched"] == s.gain


def test_the_verdict_follows_the_searched_gain_not_the_check_mpcs(searched_report):
    r = searched_report
    low = dataclasses.replace(r.plant_searched, gain=0.05)
    high = dataclasses.replace(r.plant_searched, gain=0.3, ci_low=0.2, ci_high=0.4)
    failing = dataclasses.replace(r.plant, gain=-4.0)
    assert dataclasses.replace(r, plant=failing, plant_searched=high).verdict == "rl-recommended"
    # below the threshold: kappa_irreducible (from the failing MPC's loops) cannot make rl-unlikely-to-help
    irr = dataclasses.replace(r.irreducible, kappa=0.9)
    assert dataclasses.replace(r, plant_searched=low, irreducible=irr).verdict == "model-based-sufficient"
    assert dataclasses.replace(r, plant_searched=None, plant=low, irreducible=irr).verdict == "rl-unlikely-to-help"


def test_the_handed_over_policy_searches_as_the_verdicts_plant_check_did(searched_report):
    """The searched plant check's episodes again, through the policies: the same costs."""
    r = searched_report
    s, task = r.plant_searched, r.handover.task
    corrected = r.policy("corrected")
    assert corrected.search is not None and "searching" in repr(corrected)
    x0s, env_seeds = initial_states(task, s.n_episodes, phase_seed(r.seed, "plant"))  # the plant check's draws
    setter = InitialStateSetter(make_to_state(None))
    got = {
        kind: rollouts(DeadPoleEnv(), r.policy(kind), task, setter, x0s, env_seeds) for kind in ("nominal", "corrected")
    }
    assert got["nominal"].mean_cost == pytest.approx(s.nominal_cost, rel=1e-9)
    assert got["corrected"].mean_cost == pytest.approx(s.learnt_cost, rel=1e-9)


def test_a_report_written_before_the_searched_plant_check_loads_without_one(searched_report):
    d = searched_report.to_dict()
    del d["plant_searched"]
    old = LitmusReport.from_dict(d)
    assert old.plant_searched is None and old.realisable_plant is old.plant
