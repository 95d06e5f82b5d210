"""Bad input and faults, as a hostile but fair user would try them: each ends in a typed error
(a :class:`~gym_litmus.errors.LitmusError` subclass) that names the offending argument, before
any work where the fault is knowable up front, and never loses recorded data.
"""

from __future__ import annotations

import math
import re

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest
from _fakes import CountingEnv, EndsEarly

import gym_litmus
from gym_litmus import LitmusWrapper, errors
from gym_litmus.model.approx import Model

QUICK = dict(batch_size=2, min_batches=2, max_batches=2, realisable=False, n_workers=1, progress=False)


@pytest.fixture
def env():
    return CountingEnv(gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise"))


@pytest.fixture
def model(env):
    return env.unwrapped.approx_model


# (keyword arguments, error type, text the message must contain)
BAD_ARGUMENTS = [
    ({"seed": -1}, errors.InvalidArgumentError, "seed"),
    ({"seed": "0"}, errors.InvalidTypeError, "seed"),
    ({"seed": 1.5}, errors.InvalidTypeError, "seed"),
    ({"n_trajectories": -5}, errors.InvalidArgumentError, "n_trajectories"),
    ({"n_trajectories": True}, errors.InvalidTypeError, "n_trajectories"),
    ({"exploration_noise": -0.1}, errors.InvalidArgumentError, "exploration_noise"),
    ({"exploration_noise": math.nan}, errors.InvalidArgumentError, "exploration_noise"),
    ({"behaviour": "greedy"}, errors.InvalidArgumentError, "behaviour"),
    ({"w_center": "middle"}, errors.InvalidArgumentError, "w_center"),
    ({"w_quantile": 0.5}, errors.InvalidArgumentError, "w_quantile"),
    ({"w_quantile": -0.1}, errors.InvalidArgumentError, "w_quantile"),
    ({"w_sampling": "bogus"}, errors.InvalidArgumentError, "w_sampling"),
    ({"irreducible_sampling": "bogus"}, errors.InvalidArgumentError, "irreducible_sampling"),
    ({"batch_size": 0}, errors.InvalidArgumentError, "batch_size"),
    ({"tol": 0}, errors.InvalidArgumentError, "tol"),
    ({"tol": math.inf}, errors.InvalidArgumentError, "tol"),
    ({"min_batches": 0}, errors.InvalidArgumentError, "min_batches"),
    ({"min_batches": 3, "max_batches": 2}, errors.InvalidArgumentError, "max_batches"),
    ({"solver": "osqp"}, errors.InvalidArgumentError, "solver"),
    ({"loop": "fast"}, errors.InvalidArgumentError, "loop"),
    ({"residuals": "both"}, errors.InvalidArgumentError, "residuals"),
    ({"rho_threshold": 2}, errors.InvalidArgumentError, "rho_threshold"),
    ({"bias_z": 0}, errors.InvalidArgumentError, "bias_z"),
    ({"deterministic_tol": -1}, errors.InvalidArgumentError, "deterministic_tol"),
    ({"n_permutations": 0}, errors.InvalidArgumentError, "n_permutations"),
    ({"rdc_features": 0}, errors.InvalidArgumentError, "rdc_features"),
    ({"rdc_scale": 0}, errors.InvalidArgumentError, "rdc_scale"),
    ({"realisable": "yes"}, errors.InvalidTypeError, "realisable"),
    ({"plant_check": 1}, errors.InvalidTypeError, "plant_check"),
    ({"n_plant_episodes": 0}, errors.InvalidArgumentError, "n_plant_episodes"),
    ({"kappa_threshold": "0.1"}, errors.InvalidTypeError, "kappa_threshold"),
    ({"kappa_threshold": 1.5}, errors.InvalidArgumentError, "kappa_threshold"),
    ({"kappa_threshold": math.nan}, errors.InvalidArgumentError, "kappa_threshold"),
    ({"jit": "auto"}, errors.InvalidTypeError, "jit"),
    ({"executor": "pool"}, errors.InvalidTypeError, "executor"),
    ({"n_workers": 0}, errors.InvalidArgumentError, "n_workers"),
    ({"progress": "yes"}, errors.InvalidTypeError, "progress"),
    ({"checkpoint": 123}, errors.InvalidTypeError, "checkpoint"),
    ({"state_fn": "x"}, errors.InvalidTypeError, "state_fn"),
    ({"n_trajectories": 2}, errors.NoDataError, "at least 42"),
]


@pytest.mark.parametrize("kwargs, error, text", BAD_ARGUMENTS, ids=[repr(k) for k, _, _ in BAD_ARGUMENTS])
def test_a_bad_argument_is_a_typed_error_naming_it_before_any_work(env, model, kwargs, error, text):
    task = model.task.replace(n_steps=20)
    with pytest.raises(error, match=text) as caught:
        gym_litmus.check(env, model, task=task, **kwargs)
    assert isinstance(caught.value, errors.LitmusError)
    assert env.n_steps == 0  # refused before the pre-flight stepped the env


def _task_with(model, **changes):
    return lambda: model.task.replace(**changes)


BAD_TASKS = [
    ({"u_lb": (-10.0, -10.0), "u_ub": (10.0, 10.0)}, errors.DimensionMismatchError, "task.u_lb"),
    ({"x0_lb": (0.0, 0.0, 0.0), "x0_ub": (0.0, 0.0, 0.0)}, errors.DimensionMismatchError, "task.x0_lb"),
]


@pytest.mark.parametrize("changes, error, text", BAD_TASKS, ids=["u-bounds-length", "x0-length"])
def test_task_bounds_of_the_wrong_length_are_named(env, model, changes, error, text):
    with pytest.raises(error, match=text):
        gym_litmus.check(env, model, task=model.task.replace(**changes), **QUICK)
    assert env.n_steps == 0


class Additive(Model):
    """The cart pole's model with a changeable f, to break it on purpose."""

    def __init__(self, base, f=None, nw=None):
        self.base, self._f = base, f
        self.nx, self.nu, self.nw, self.dt, self.task = (
            base.nx,
            base.nu,
            base.nw if nw is None else nw,
            base.dt,
            base.task,
        )

    def f(self, x, u, w):
        if self._f is not None:
            return self._f(self.base, x, u, w)
        return self.base.f(x, u, w if self.nw else ca.DM.zeros(self.base.nw))

    def g(self, x, u, w):
        return x


BAD_MODELS = [
    ("math.sin", lambda b, x, u, w: b.f(x, u, w) + math.sin(x[0]), None, errors.NonFiniteModelError, "math.sin"),
    ("log-of-negative", lambda b, x, u, w: b.f(x, u, w) + ca.log(x[0]) * 1e-9, None, errors.NonFiniteModelError, "f"),
    ("no-disturbance", None, 0, errors.InvalidModelError, "nw is 0"),
]


@pytest.mark.parametrize("name, f, nw, error, text", BAD_MODELS, ids=[b[0] for b in BAD_MODELS])
def test_a_broken_model_is_a_typed_error_before_collection(env, model, name, f, nw, error, text):
    broken = Additive(model, f, nw)
    wrapper = LitmusWrapper(env, model)
    with pytest.raises(error, match=text):
        gym_litmus.check(env, broken, task=model.task.replace(n_steps=20), **QUICK)
    assert not wrapper.trajectories


@pytest.mark.parametrize(
    "cost, error, text",
    [
        (lambda x, u: ca.sqrt(x[0]) + u[0] ** 2, errors.NonFiniteModelError, "stage_cost"),
        (lambda x, u: -(x[0] ** 2), errors.NegativeCostError, "stage_cost"),
    ],
    ids=["sqrt-of-negative", "negative"],
)
def test_a_broken_cost_is_a_typed_error(env, model, cost, error, text):
    with pytest.raises(error, match=text):
        gym_litmus.check(env, model, task=model.task.replace(stage_cost=cost, n_steps=20), **QUICK)


def test_a_cost_whose_gradient_is_nan_where_the_mpc_starts_is_named(model):
    """Finite value, NaN gradient at the cold start: the MPC's first solve says so, typed."""
    task = model.task.replace(stage_cost=lambda x, u: ca.sqrt(x[0] ** 2 + x[1] ** 2) + u[0] ** 2)
    mpc = gym_litmus.MPC(model, task, solver="sqp", jit=False)
    with pytest.raises(errors.NonFiniteModelError, match="gradient of task.stage_cost"):
        mpc.solve(np.zeros(model.nx))


def test_a_plan_the_mpc_cannot_find_from_a_cold_start_is_a_solver_error(model):
    """State bounds the start violates: no finite model value to blame, so a SolverError with advice."""
    task = model.task.replace(x_lb=(-0.1,) * 4, x_ub=(0.1,) * 4)
    mpc = gym_litmus.MPC(model, task, solver="sqp", jit=False)
    with pytest.raises(errors.SolverError, match="found no plan"):
        mpc.solve(np.array([2.0, 0.0, 0.0, 0.0]))


def test_a_behaviour_policy_with_the_wrong_shape_is_named(env, model):
    wrapper = LitmusWrapper(env, model)
    with pytest.raises(errors.DimensionMismatchError, match="behaviour returned shape"):
        gym_litmus.check(wrapper, task=model.task.replace(n_steps=20), behaviour=lambda x, rng: np.zeros(3), **QUICK)
    assert not wrapper.trajectories and not wrapper._actions  # the broken episode is not kept


def test_a_behaviour_policy_returning_nan_is_named(env, model):
    with pytest.raises(errors.NonFiniteDataError, match="behaviour returned a non-finite"):
        gym_litmus.check(
            env, model, task=model.task.replace(n_steps=20), behaviour=lambda x, rng: np.array([np.nan]), **QUICK
        )


def test_more_trajectories_than_the_wrapper_keeps_is_refused_before_evicting(env, model):
    wrapper = LitmusWrapper(env, model, max_episodes=2)
    wrapper.reset(seed=0)
    for _ in range(2):
        for _ in range(30):
            wrapper.step(np.zeros(1, np.float32))
        wrapper.reset()
    mine = list(wrapper.trajectories)
    with pytest.raises(errors.InvalidArgumentError, match="max_episodes=2"):
        gym_litmus.check(wrapper, task=model.task.replace(n_steps=20), n_trajectories=4, **QUICK)
    assert wrapper.trajectories == mine


def test_a_second_collection_continues_the_seed_sequence(env, model):
    """3 then 6 trajectories: 6 distinct episodes, the same 6 as one call for 6."""
    task = model.task.replace(n_steps=20)
    twice = LitmusWrapper(env, model)
    gym_litmus.check(twice, task=task, n_trajectories=3, **QUICK)
    report = gym_litmus.check(twice, task=task, n_trajectories=6, **QUICK)
    starts = {tuple(t.states[0]) for t in twice.trajectories}
    assert len(twice.trajectories) == 6 and len(starts) == 6
    once = LitmusWrapper(gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise"), model)
    assert gym_litmus.check(once, task=task, n_trajectories=6, **QUICK) == report
    for a, b in zip(twice.trajectories, once.trajectories, strict=True):
        np.testing.assert_array_equal(a.states, b.states)


def test_a_retry_after_a_failure_does_not_repeat_episodes(env, model):
    task = model.task.replace(n_steps=20)
    wrapper = LitmusWrapper(env, model)
    calls = {"n": 0}

    def flaky(x, rng):
        calls["n"] += 1
        if calls["n"] == 30:
            raise ValueError("flaky policy")
        return rng.uniform(-1, 1, size=1)

    with pytest.raises(errors.InvalidArgumentError, match="flaky"):
        gym_litmus.check(wrapper, task=task, n_trajectories=3, behaviour=flaky, **QUICK)
    kept = len(wrapper.trajectories)
    gym_litmus.check(wrapper, task=task, n_trajectories=3 + kept, behaviour=flaky, **QUICK)
    starts = {tuple(t.states[0]) for t in wrapper.trajectories}
    assert len(starts) == len(wrapper.trajectories)
    assert [t.info["collection_index"] for t in wrapper.trajectories] == [
        0,
        *range(2, 2 + len(wrapper.trajectories) - 1),
    ]


class GrowingObservation(gym.ObservationWrapper):
    def __init__(self, env, at):
        super().__init__(env)
        self.at, self.k = at, 0

    def observation(self, obs):
        self.k += 1
        return obs if self.k < self.at else np.append(obs, 0.0)


def test_an_observation_that_changes_shape_is_refused_and_the_wrapper_recovers(model):
    base = gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise")
    wrapper = LitmusWrapper(GrowingObservation(base, at=5), model)
    wrapper.reset(seed=0)
    with pytest.raises(errors.DimensionMismatchError, match="not recorded"):
        for _ in range(10):
            wrapper.step(np.zeros(1, np.float32))
    wrapper.env.k = 0
    wrapper.reset()  # used to raise "all input arrays must have the same shape" forever
    assert len(wrapper.trajectories) == 1 and len(wrapper.trajectories[0]) == 3


class FailingEnv(gym.Wrapper):
    def __init__(self, env, fail_at):
        super().__init__(env)
        self.fail_at, self.n = fail_at, 0

    def step(self, action):
        self.n += 1
        if self.n == self.fail_at:
            raise RuntimeError("simulator crashed")
        return self.env.step(action)


def test_an_env_that_raises_mid_collection_keeps_the_finished_episodes(model):
    wrapper = LitmusWrapper(FailingEnv(gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise"), 50), model)
    with pytest.raises(errors.EnvStepError, match=r"step \d+ of collection episode (\d+)") as caught:
        gym_litmus.check(wrapper, task=model.task.replace(n_steps=20), n_trajectories=4, **QUICK)
    assert "simulator crashed" in str(caught.value.__cause__)
    episode = int(re.search(r"collection episode (\d+)", str(caught.value)).group(1))
    assert episode >= 1  # the pre-flight's 20 steps came first
    assert len(wrapper.trajectories) == episode and all(len(t) == 20 for t in wrapper.trajectories)
    wrapper.env.fail_at = -1
    report = gym_litmus.check(wrapper, task=model.task.replace(n_steps=20), n_trajectories=4, **QUICK)
    assert report.n_trajectories == 4


def test_every_deliberate_error_is_a_litmus_error():
    """No bare builtin raised on purpose anywhere in the package."""
    import pathlib

    root = pathlib.Path(gym_litmus.__file__).parent
    bare = re.compile(r"raise (TypeError|ValueError|RuntimeError|KeyError|IndexError|OSError|AssertionError)\(")
    found = [
        f"{p.name}:{i + 1}"
        for p in root.rglob("*.py")
        for i, line in enumerate(p.read_text().splitlines())
        if bare.search(line)
    ]
    assert not found, found


def test_episodes_that_end_early_give_a_no_data_error_with_the_minimum(model):
    env = EndsEarly(gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise"), after=5)
    wrapper = LitmusWrapper(env, model)
    with pytest.raises(errors.NoDataError, match=r"3 episodes hold only 15 transitions.*at least 42"):
        gym_litmus.check(wrapper, task=model.task.replace(n_steps=20), n_trajectories=3, **QUICK)
    assert len(wrapper.trajectories) == 3  # the recorded episodes stay for a second call with more


def test_user_hooks_that_raise_are_typed_errors_naming_the_hook(model):
    env = gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise")
    with pytest.raises(errors.InvalidArgumentError, match="state_fn raised ZeroDivisionError"):
        gym_litmus.check(env, model, task=model.task.replace(n_steps=20), state_fn=lambda o: 1 / 0, **QUICK)

    def broken_reset(env, x0):
        raise RuntimeError("cannot place the cart")

    class IgnoresOptions(gym.Wrapper):
        def reset(self, **kwargs):
            kwargs.pop("options", None)
            return self.env.reset(**kwargs)

    wrapper = LitmusWrapper(IgnoresOptions(env), model, reset_fn=broken_reset)
    wrapper.initial_state_setter.method = "reset_fn"  # as after a first success: the hook is the way
    with pytest.raises(errors.InvalidArgumentError, match="reset_fn raised RuntimeError"):
        wrapper.reset_to(np.zeros(4), seed=0)


@pytest.mark.parametrize(
    "call, error, text",
    [
        (lambda w: w.reset_to([0.1, 0.2, 0.3]), errors.DimensionMismatchError, "x0 has 3 values"),
        (
            lambda w: w.add_episode(np.zeros((3, 4)), np.zeros((2, 1)), terminated="no"),
            errors.InvalidTypeError,
            "terminated must be a bool",
        ),
    ],
    ids=["reset_to-length", "add_episode-flag"],
)
def test_wrapper_calls_refuse_bad_input(model, call, error, text):
    wrapper = LitmusWrapper(gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise"), model)
    with pytest.raises(error, match=text):
        call(wrapper)
    assert not wrapper.trajectories


@pytest.mark.parametrize("bound", ["-2", ["a"], [["1"]]], ids=["string", "list-of-string", "nested-string"])
def test_task_bounds_given_as_strings_are_refused(model, bound):
    with pytest.raises(errors.InvalidTypeError, match="u_lb must be numbers"):
        model.task.replace(u_lb=bound)


def test_an_empty_checkpoint_path_is_refused(env, model):
    with pytest.raises(errors.InvalidArgumentError, match="checkpoint must name a directory"):
        gym_litmus.check(env, model, task=model.task.replace(n_steps=20), checkpoint="", **QUICK)
    assert env.n_steps == 0


@pytest.mark.parametrize("thing", ["CartPole-v1", None, 3], ids=["a-string", "none", "a-number"])
def test_something_that_is_not_an_env_is_a_typed_error(thing, model):
    with pytest.raises(errors.InvalidTypeError, match="env must be a gymnasium.Env"):
        gym_litmus.check(thing, model, **QUICK)
