"""Collection in lockstep (issue 14): batched episodes record exactly what the sequential loop records.

Every comparison is bit for bit (``np.array_equal``) against ``lockstep=False`` on the
same seed: the cart pole, gymnasium's Pendulum-v1 (an env this project did not write,
which ignores ``reset(options=...)``), episodes that end at different steps, envs that
raise, and envs that cannot be batched and fall back to the sequential loop.
"""

from __future__ import annotations

import threading
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest
from _fakes import CountingEnv
from _third_party import PendulumModel, pendulum_angle
from conftest import DoubleIntegrator

import gym_litmus.data.collect as collect_module
from gym_litmus import LitmusWrapper, errors
from gym_litmus.control.mpc import MPC
from gym_litmus.data.collect import collect_trajectories
from gym_litmus.data.trajectory import Trajectory
from gym_litmus.model.fastcall import SwitchingCall
from gym_litmus_envs._base import ModelEnv
from gym_litmus_envs.cartpole import SCENARIOS, CartPoleEnv


# --- envs ------------------------------------------------------------------------------
class DriftingCart(gym.Env):
    """DoubleIntegrator's physics with seeded noise; an episode terminates at a seeded step, from 5 to 40.

    ``p_fault``: the probability, drawn at each (seeded) reset, that the episode's step 3 raises.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, p_fault: float = 0.0) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.p_fault = p_fault
        self.x = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        x0 = None if options is None else options.get("initial_state")
        self.x = self.np_random.uniform(-1, 1, 2) if x0 is None else np.array(x0, dtype=np.float64)
        self.end_at, self.k = int(self.np_random.integers(5, 40)), 0
        self.faulty = bool(self.np_random.random() < self.p_fault)
        return self.x.copy(), {}

    def step(self, action):
        self.k += 1
        if self.faulty and self.k == 3:
            raise RuntimeError("sensor fault")
        u = float(np.clip(action[0], -1.0, 1.0))
        self.x = np.array([self.x[0] + 0.1 * self.x[1], self.x[1] + 0.1 * u]) + self.np_random.uniform(-0.01, 0.01, 2)
        return self.x.copy(), -float(self.x @ self.x), self.k >= self.end_at, False, {}


class LockedCart(DriftingCart):
    """Holds a lock, as an env with a simulator handle would: ``copy.deepcopy`` cannot copy it."""

    def __init__(self) -> None:
        super().__init__()
        self.lock = threading.Lock()


#: The simulator every SharedSimCart steps: a module's object, which ``copy.deepcopy`` does not copy.
_SHARED_SIMULATOR: dict[str, Any] = {}


class SharedSimCart(DriftingCart):
    """DriftingCart whose state lives in one simulator shared by every instance and copy."""

    @property
    def x(self):
        return _SHARED_SIMULATOR["x"]

    @x.setter
    def x(self, value):
        _SHARED_SIMULATOR["x"] = value


def cartpole() -> gym.Env:
    return gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise")


# --- helpers ---------------------------------------------------------------------------
def deterministic(info: dict[str, Any] | None) -> dict[str, Any] | None:
    """An episode's info without the solve timing (the only field that is not a function of the seed)."""
    if info is None:
        return None
    solver = {k: v for k, v in info["solver"].items() if k != "median_solve_ms"}
    return {k: v for k, v in {**info, "solver": solver}.items() if k != "sequential_because"}  # how, not what


def assert_same_recording(a: LitmusWrapper, b: LitmusWrapper) -> None:
    assert len(a.trajectories) == len(b.trajectories)
    for x, y in zip(a.trajectories, b.trajectories, strict=True):
        for name in ("observations", "states", "actions", "rewards"):
            u, v = getattr(x, name), getattr(y, name)
            assert u.dtype == v.dtype and np.array_equal(u, v), name
        assert (x.terminated, x.truncated) == (y.terminated, y.truncated)
        assert deterministic(x.info) == deterministic(y.info)
    assert a.collection_index == b.collection_index
    assert a.initial_state_setter.method == b.initial_state_setter.method


def collect_both(make_env, model, task, n, **kwargs):
    """The same collection twice, sequential then lockstep: the two wrappers and summaries."""
    out = []
    for lockstep in (False, kwargs.pop("lockstep", True)):
        wrapper = LitmusWrapper(make_env(), model, state_fn=kwargs.get("state_fn"))
        summary = collect_trajectories(
            wrapper,
            task,
            n,
            seed=np.random.SeedSequence(7),
            progress=False,
            lockstep=lockstep,
            **{k: v for k, v in kwargs.items() if k != "state_fn"},
        )
        out.append((wrapper, summary))
    return out


@pytest.fixture
def no_lockstep(monkeypatch):
    """Fails the test if a batch runs in lockstep."""

    def refuse(self, envs):
        raise AssertionError("ran in lockstep")

    monkeypatch.setattr(collect_module._Batch, "drive", refuse)


# --- the cart pole ---------------------------------------------------------------------
@pytest.mark.parametrize("lockstep", [True, 3])
def test_the_cartpole_in_lockstep_records_what_the_sequential_loop_records(lockstep):
    model = cartpole().unwrapped.approx_model
    (seq, s_seq), (lock, s_lock) = collect_both(
        cartpole, model, model.task.replace(n_steps=40), 7, lockstep=lockstep, jit=False
    )
    assert_same_recording(seq, lock)
    assert s_seq == s_lock and s_lock.n_collected == 7 and s_lock.reset_method == "options"
    assert s_lock.solver.n_solves == 7 * 40
    # the env itself ran the last episode: it is left as the sequential loop leaves it
    np.testing.assert_array_equal(seq.unwrapped.state, lock.unwrapped.state)
    assert seq.unwrapped.np_random.bit_generator.state == lock.unwrapped.np_random.bit_generator.state


def test_a_second_lockstep_collection_continues_the_seed_sequence():
    model = cartpole().unwrapped.approx_model
    task = model.task.replace(n_steps=20)
    once, twice = LitmusWrapper(cartpole(), model), LitmusWrapper(cartpole(), model)
    collect_trajectories(once, task, 6, seed=np.random.SeedSequence(1), jit=False, progress=False, lockstep=False)
    for n in (2, 4):
        collect_trajectories(twice, task, n, seed=np.random.SeedSequence(1), jit=False, progress=False)
    assert_same_recording(once, twice)


def test_the_cartpole_step_is_the_base_class_step_bit_for_bit():
    """The cart pole's fast step against ModelEnv.step on the same env state, every scenario."""
    rng = np.random.default_rng(3)
    for scenario in (*SCENARIOS, "none"):
        fast, base = CartPoleEnv(scenario), CartPoleEnv(scenario)
        for episode in range(5):
            x0 = rng.uniform(-1.0, 1.0, 4) * [0.01, 1.0, 10.0][episode % 3]
            for env in (fast, base):
                env.reset(seed=episode, options={"initial_state": x0})
            for t in range(60):
                u = rng.normal(0.0, 12.0, 1).astype(np.float32 if t % 2 else np.float64)
                if t == 7:
                    u = np.array([np.nan], np.float32)
                action = [float(u[0])] if t == 11 else u  # a list is an action too
                a, b = fast.step(action), ModelEnv.step(base, action)
                assert np.array_equal(a[0], b[0], equal_nan=True) and np.array_equal(np.signbit(a[0]), np.signbit(b[0]))
                assert np.array_equal(a[1], b[1], equal_nan=True) and a[2:] == b[2:]
                if not np.isfinite(a[0]).all():
                    break


# --- envs this project did not write -----------------------------------------------------
@pytest.mark.parametrize("behaviour", ["mpc", "random"])
def test_pendulum_v1_in_lockstep_records_what_the_sequential_loop_records(behaviour):
    """Pendulum-v1 ignores reset options (its state is set as an attribute) and is observed as (cos, sin, thdot)."""
    model = PendulumModel()
    (seq, s_seq), (lock, s_lock) = collect_both(
        lambda: gym.make("Pendulum-v1"), model, model.task, 5, behaviour=behaviour, state_fn=pendulum_angle, jit=False
    )
    assert_same_recording(seq, lock)
    assert s_seq == s_lock and s_lock.reset_method == "state-attribute" and s_lock.initial_states_from_x0


@pytest.mark.parametrize("behaviour", ["mpc", "random"])
def test_a_mujoco_env_in_lockstep_records_what_the_sequential_loop_records(behaviour):
    """InvertedPendulum-v5 (states set by MuJoCo's set_state); under random inputs the pole falls at different steps."""
    pytest.importorskip("mujoco")
    from test_examples import import_example

    inverted_pendulum = import_example("inverted_pendulum")
    model = inverted_pendulum.user_model(gym.make(inverted_pendulum.ENV_ID))
    task = inverted_pendulum.pendulum_task(model, n_steps=50)
    (seq, s_seq), (lock, s_lock) = collect_both(
        lambda: gym.make(inverted_pendulum.ENV_ID), model, task, 6, behaviour=behaviour, jit=False
    )
    assert_same_recording(seq, lock)
    assert s_seq == s_lock and s_lock.reset_method == "mujoco-set_state"
    if behaviour == "random":
        assert len({len(t) for t in lock.trajectories}) > 1 and any(t.terminated for t in lock.trajectories)


def test_episodes_that_end_at_different_steps_are_kept_in_index_order():
    """Lanes terminate (or are truncated by TimeLimit) at different steps; on_episode still sees index order."""
    model = DoubleIntegrator()
    wrappers, seen = [], []
    for lockstep in (False, True):
        wrapper = LitmusWrapper(gym.wrappers.TimeLimit(DriftingCart(), 25), model)
        calls: list[tuple[int, int]] = []

        def on_episode(t: Trajectory, wrapper: LitmusWrapper = wrapper, calls: list = calls) -> None:
            assert wrapper.trajectories[-1] is t  # already in the wrapper, as a checkpoint expects
            calls.append((t.info["collection_index"], len(t)))

        collect_trajectories(
            wrapper,
            model.task,
            9,
            seed=np.random.SeedSequence(2),
            jit=False,
            progress=False,
            lockstep=lockstep,
            on_episode=on_episode,
        )
        wrappers.append(wrapper)
        seen.append(calls)
    assert_same_recording(*wrappers)
    assert seen[0] == seen[1] and [i for i, _ in seen[1]] == list(range(9))
    assert len({n for _, n in seen[1]}) > 3  # the lanes really ended at different steps
    ends = [(t.terminated, t.truncated) for t in wrappers[1].trajectories]
    assert (True, False) in ends and (False, True) in ends


def test_an_env_raising_in_lockstep_fails_as_in_the_sequential_loop():
    """The same episode fails, the same episodes before it are kept, and a retry goes on from the same index."""
    model = DoubleIntegrator()
    outcomes = []
    for lockstep in (False, True):
        wrapper = LitmusWrapper(DriftingCart(p_fault=0.25), model)
        calls: list[int] = []
        with pytest.raises(errors.EnvStepError, match=r"step 2 of collection episode \d+") as caught:
            collect_trajectories(
                wrapper,
                model.task,
                10,
                seed=np.random.SeedSequence(7),
                jit=False,
                progress=False,
                lockstep=lockstep,
                on_episode=lambda t, calls=calls: calls.append(t.info["collection_index"]),
            )
        assert "sensor fault" in str(caught.value.__cause__)
        outcomes.append((wrapper, str(caught.value), calls))
    (seq, msg_seq, calls_seq), (lock, msg_lock, calls_lock) = outcomes
    assert msg_seq == msg_lock and calls_seq == calls_lock and len(calls_seq) >= 1  # episodes before it are kept
    assert_same_recording(seq, lock)
    assert calls_seq == [0, 1] and seq.collection_index == 3  # seed 7: episodes 2, 4, 6 and 7 are faulty
    for wrapper in (seq, lock):  # a retry skips the failed episode and fails at the next faulty one
        with pytest.raises(errors.EnvStepError, match="collection episode 4"):
            collect_trajectories(wrapper, model.task, 4, seed=np.random.SeedSequence(7), jit=False, progress=False)
    assert_same_recording(seq, lock)
    for wrapper in (seq, lock):
        wrapper.env.p_fault = 0.0
        collect_trajectories(wrapper, model.task, 3, seed=np.random.SeedSequence(7), jit=False, progress=False)
    assert_same_recording(seq, lock)
    assert [t.info["collection_index"] for t in lock.trajectories] == [0, 1, 3, 5, 6, 7]


# --- envs that are not batched -------------------------------------------------------------
def test_an_env_that_cannot_be_copied_runs_sequentially_with_the_same_result(no_lockstep):
    model = DoubleIntegrator()
    wrappers = []
    for lockstep in (False, True):
        wrapper = LitmusWrapper(gym.wrappers.TimeLimit(LockedCart(), 25), model)
        collect_trajectories(
            wrapper, model.task, 4, seed=np.random.SeedSequence(5), jit=False, progress=False, lockstep=lockstep
        )
        wrappers.append(wrapper)
    assert_same_recording(*wrappers)


def test_an_env_whose_copies_share_a_simulator_runs_sequentially(no_lockstep):
    model = DoubleIntegrator()
    (seq, seq_summary), (lock, lock_summary) = collect_both(
        lambda: gym.wrappers.TimeLimit(SharedSimCart(), 25), model, model.task, 4, jit=False
    )
    assert_same_recording(seq, lock)
    assert lock_summary.n_lockstep == 0 and "share a simulator" in lock_summary.mode
    assert seq_summary.mode == "sequential: lockstep is off"


def test_a_batched_collection_says_it_ran_in_lockstep():
    model = DoubleIntegrator()
    (_, seq), (_, lock) = collect_both(
        lambda: gym.wrappers.TimeLimit(DriftingCart(), 25), model, model.task, 4, jit=False
    )
    assert (lock.n_lockstep, lock.mode) == (4, "lockstep") and seq.n_lockstep == 0


def test_a_users_wrapper_or_policy_runs_sequentially(no_lockstep):
    """A wrapper may count across episodes, a callable may keep state: both see the sequential order."""
    model = DoubleIntegrator()
    counted = CountingEnv(DriftingCart())
    wrapper = LitmusWrapper(counted, model)
    collect_trajectories(wrapper, model.task, 4, seed=np.random.SeedSequence(6), jit=False, progress=False)
    assert counted.n_steps == wrapper.n_transitions
    calls = []

    def policy(x, rng):
        calls.append(len(calls))
        return rng.uniform(-1.0, 1.0, 1)

    plain = LitmusWrapper(DriftingCart(), model)
    collect_trajectories(plain, model.task, 3, seed=np.random.SeedSequence(6), behaviour=policy, progress=False)
    assert len(calls) == plain.n_transitions


@pytest.mark.parametrize(
    "lockstep, error",
    [
        (0, errors.InvalidArgumentError),
        (-3, errors.InvalidArgumentError),
        (2.5, errors.InvalidTypeError),
        ("yes", errors.InvalidTypeError),
        (None, errors.InvalidTypeError),
    ],
)
def test_a_bad_lockstep_is_a_typed_error_naming_it(lockstep, error):
    model = DoubleIntegrator()
    wrapper = LitmusWrapper(DriftingCart(), model)
    with pytest.raises(error, match="lockstep"):
        collect_trajectories(wrapper, model.task, 2, seed=np.random.SeedSequence(0), lockstep=lockstep)
    assert wrapper.trajectories == [] and wrapper.collection_index == 0


# --- the batched MPC call ----------------------------------------------------------------
def flag_right_of(mpc: MPC, cart_position: float) -> MPC:
    """``mpc`` with its compiled step flagged (ok = 0) wherever the cart is right of ``cart_position``.

    Both :meth:`MPC.solve` and :meth:`MPC.solve_batch` run the step this makes, so the
    stepwise fallback of flagged lanes is exercised however robust the step itself is.
    """
    step = mpc._compiled.fn
    packed = ca.MX.sym("packed", step.size1_in(0))
    out = step(packed)
    ok = out[-2] * ca.if_else(packed[0] > cart_position, 0, 1)
    mpc._compiled = SwitchingCall(ca.Function("flagged_step", [packed], [ca.vertcat(out[:-2], ok, out[-1])]), None)
    return mpc


@pytest.mark.parametrize("threads", [1, 2])
def test_solve_batch_is_solve_per_lane_bit_for_bit(threads):
    """Flagged lanes are solved again stepwise, as solve() does: inputs, warm starts and counts all match."""
    model = cartpole().unwrapped.approx_model
    task = model.task

    def mpc() -> MPC:
        return flag_right_of(MPC(model, task, solver="compiled", jit=False), 0.6)

    batched, single = mpc(), mpc()
    rng = np.random.default_rng(3)
    X = rng.uniform(task.array("x0_lb") * 4, task.array("x0_ub") * 4, size=(9, 4))
    slots = [5, 0, 7, 1, 2, 3, 4, 6, 8]
    batched.solve(X[1], slot=0)  # a warm start left by solve() in one slot
    single.solve(X[1], slot=0)
    for _ in range(6):
        out = batched.solve_batch(X, slots, threads=threads)
        expected = np.array([single.solve(x, slot=s) for x, s in zip(X, slots, strict=True)])
        assert np.array_equal(out.u, expected)
        X = X + rng.normal(0.0, 0.05, X.shape)
    assert batched.stats() == single.stats() and batched.stats().n_retried > 0


def test_solve_batch_refuses_bad_lanes():
    model = DoubleIntegrator()
    mpc = MPC(model, solver="compiled", jit=False)
    with pytest.raises(errors.DimensionMismatchError, match="states"):
        mpc.solve_batch(np.zeros((3, 5)))
    with pytest.raises(errors.InvalidArgumentError, match="slots"):
        mpc.solve_batch(np.zeros((2, 2)), [1, 1])
    with pytest.raises(errors.NonFiniteDataError, match="lane 1"):
        mpc.solve_batch(np.array([[0.0, 0.0], [np.nan, 0.0]]))
    with pytest.raises(errors.InvalidArgumentError, match="threads"):
        mpc.solve_batch(np.zeros((2, 2)), threads=0)


class CliffIntegrator(DoubleIntegrator):
    """DoubleIntegrator whose model is NaN left of p = -5 (w * sqrt(p + 5), with w = 0 when planning)."""

    disturbance_matrix = None  # w enters nonlinearly

    def f(self, x, u, w):
        return super().f(x, u, w) + w * ca.sqrt(x[0] + 5.0)

    def __reduce__(self):
        return (CliffIntegrator, ())


def test_a_lane_whose_solve_raises_fails_alone():
    model = CliffIntegrator()
    batched, single = MPC(model, solver="compiled", jit=False), MPC(model, solver="compiled", jit=False)
    X = np.array([[0.5, 0.0], [-6.0, 0.0], [-0.5, 0.2]])
    out = batched.solve_batch(X, raise_errors=False)
    assert out.errors[0] is None and out.errors[2] is None
    with pytest.raises(type(out.errors[1])) as caught:
        single.solve(X[1], slot=1)
    assert isinstance(out.errors[1], errors.LitmusError) and str(out.errors[1]) == str(caught.value)
    for j in (0, 2):
        assert np.array_equal(out.u[j], single.solve(X[j], slot=j))
    with pytest.raises(type(out.errors[1])):
        MPC(model, solver="compiled", jit=False).solve_batch(X)
