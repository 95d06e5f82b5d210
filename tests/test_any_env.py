"""Any gymnasium env: a right answer or a clear error, on envs this project did not write.

Each test names the defect it guards against (issue 9): Dict observations, residuals in
the wrong coordinates, encoding-dependent verdicts, models that do not pickle, wrappers
dropped by the gate, envs that ignore initial states, outlier-set W, no pre-flight.
"""

import json
import warnings
from concurrent.futures import ProcessPoolExecutor

import gymnasium as gym
import numpy as np
import pytest
from _third_party import (
    AngleObservation,
    DictObservation,
    Float32Observation,
    PendulumModel,
    PendulumOutputModel,
    RareKicks,
    ReorderedObservation,
    StubbornEnv,
    TorqueNoise,
    dict_to_state,
    double_integrator_ode_model,
    pendulum_angle,
    reordered_to_state,
)

import gym_litmus
from gym_litmus import (
    DimensionMismatchError,
    DisturbanceSet,
    InvalidModelError,
    LitmusWarning,
    LitmusWrapper,
    knowledge_advantage,
)
from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task

SMALL = dict(n_trajectories=6, batch_size=4, min_batches=2, max_batches=2, n_workers=1, seed=0, progress=False)


def small_check(env, model=None, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
        return gym_litmus.check(env, model, **{**SMALL, **kw})


def cartpole(scenario="constant-bias"):
    return gym.make("gym_litmus/CartPole-v0", scenario=scenario)


def short_cartpole_task():
    return cartpole_task(CartPoleModel(), horizon=15, n_steps=60)


@pytest.fixture(scope="module")
def box_report():
    """The constant-bias cart pole observed as its state: what every encoding must reproduce."""
    return small_check(cartpole(), CartPoleModel(), task=short_cartpole_task())


# --- 1. Dict observations ---------------------------------------------------------------
def test_dict_observations_are_recorded_flattened_and_give_the_box_answer(box_report):
    env = LitmusWrapper(DictObservation(cartpole()), CartPoleModel(), state_fn=dict_to_state)
    report = small_check(env, task=short_cartpole_task())
    traj = env.trajectories[0]
    assert traj.observations.shape[1] == 6  # desired_goal (2) and observation (4), flattened
    np.testing.assert_array_equal(traj.states, traj.observations[:, 2:])
    assert report.W == box_report.W and report.kappa == box_report.kappa
    assert report.verdict == box_report.verdict and report.bias_detected


def test_mpc_predict_takes_one_dict_and_a_vecenv_batch_of_dicts():
    model = CartPoleModel()
    mpc = gym_litmus.MPC(model, short_cartpole_task(), state_fn=dict_to_state, jit=False)
    x = np.array([0.1, 0.0, 0.05, 0.0])
    one, _ = mpc.predict({"observation": x, "desired_goal": np.zeros(2)})
    assert one.shape == (1,)
    batch, _ = mpc.predict({"observation": np.stack([x, -x]), "desired_goal": np.zeros((2, 2))})
    assert batch.shape == (2, 1) and batch[0, 0] == pytest.approx(one[0], abs=1e-6) and batch[1, 0] < 0 < batch[0, 0]


@pytest.mark.filterwarnings("ignore")
def test_validate_runs_on_a_dict_observation_env():
    pytest.importorskip("stable_baselines3")
    import torch

    torch.set_num_threads(1)
    spec_env = gym.make("gym_litmus/CartPole-v0", scenario="none")
    env, eval_env = DictObservation(spec_env), DictObservation(cartpole("none"))
    res = gym_litmus.validate(
        env,
        CartPoleModel(),
        task=short_cartpole_task(),
        algo="PPO",
        total_timesteps=32,
        n_eval=2,
        curve_points=1,
        state_fn=dict_to_state,
        eval_env=eval_env,
        algo_kwargs={"n_steps": 32, "batch_size": 32, "n_epochs": 1, "policy_kwargs": {"net_arch": [8]}},
    )
    assert len(res.rl_costs) == len(res.mpc_costs) == 2 and np.all(np.isfinite(res.mpc_costs))


# --- 2. residuals in the model's state coordinates -----------------------------------------
def test_a_reordered_larger_observation_gives_the_bias_on_the_right_state(box_report):
    env = ReorderedObservation(cartpole())
    report = small_check(env, CartPoleModel(), task=short_cartpole_task(), state_fn=reordered_to_state)
    biased = [c.index for c in report.learnability.columns if c.biased]
    assert biased == [3]  # omega, as on the state-observed env; not "position minus velocity"
    assert report.learnability.columns[3].mean == pytest.approx(0.005, rel=1e-6)
    assert report.kappa == box_report.kappa and report.verdict == box_report.verdict


def test_output_residuals_with_an_output_map_that_does_not_fit_fail_before_any_work():
    env = LitmusWrapper(ReorderedObservation(cartpole()), CartPoleModel(), state_fn=reordered_to_state)
    with pytest.raises(DimensionMismatchError, match="residuals='output'"):
        small_check(env, task=short_cartpole_task(), residuals="output")
    assert env.trajectories == []  # raised by the pre-flight, before collection


# --- 3. two encodings of one env give one answer -----------------------------------------
@pytest.fixture(scope="module")
def pendulum_reports():
    kw = dict(n_trajectories=20, batch_size=4, min_batches=2, max_batches=2)
    raw = TorqueNoise(gym.make("Pendulum-v1"))  # observation (cos, sin, thdot)
    angle = AngleObservation(TorqueNoise(gym.make("Pendulum-v1")))  # observation (theta, thdot)
    return {
        "cos-sin": small_check(raw, PendulumModel(), state_fn=pendulum_angle, **kw),
        "angle": small_check(angle, PendulumModel(), **kw),
        "output": small_check(
            TorqueNoise(gym.make("Pendulum-v1")),
            PendulumOutputModel(),
            state_fn=pendulum_angle,
            residuals="output",
            **kw,
        ),
    }


def test_two_encodings_of_the_same_env_give_the_same_rho_bias_and_verdict(pendulum_reports):
    a, b = pendulum_reports["cos-sin"], pendulum_reports["angle"]
    assert a.reset_method == b.reset_method == "state-attribute"  # Pendulum-v1 ignores reset options
    assert a.initial_states_from_x0 and b.initial_states_from_x0  # float32 observations, honoured
    assert a.rho == pytest.approx(b.rho, abs=1e-9) and a.rho_null == pytest.approx(b.rho_null, abs=1e-9)
    assert a.bias_detected == b.bias_detected and a.verdict == b.verdict
    assert not a.learnability.dependent  # i.i.d. torque noise is not a function of the state


def test_output_residuals_show_the_encoding_artefact_state_residuals_avoid(pendulum_reports):
    out, state = pendulum_reports["output"], pendulum_reports["cos-sin"]
    assert out.learnability.residuals == "output" and state.learnability.residuals == "state"
    # the direction of (cos, sin) residuals is a function of theta although their size is noise
    assert out.rho - out.rho_null > out.learnability.rho_threshold
    assert state.rho - state.rho_null < state.learnability.rho_threshold


# --- 4. every public model builder survives a process pool -------------------------------
def test_ode_model_pickles_and_runs_in_a_process_pool():
    import pickle

    model = double_integrator_ode_model()
    clone = pickle.loads(pickle.dumps(model))
    x, u, w = np.array([0.3, -0.2]), np.array([0.5]), np.zeros(2)
    np.testing.assert_array_equal(
        gym_litmus.ModelFunctions(clone).step(x, u, w), gym_litmus.ModelFunctions(model).step(x, u, w)
    )
    W = DisturbanceSet((-0.01, -0.01), (0.01, 0.01))
    kw = dict(seed=3, batch_size=4, min_batches=1, max_batches=1, jit=False)
    serial = knowledge_advantage(model, W, model.task, **kw)
    with ProcessPoolExecutor(2) as pool:
        pooled = knowledge_advantage(model, W, model.task, executor=pool, **kw)
    assert pooled.kappa == serial.kappa


def test_a_model_that_does_not_pickle_is_a_clear_error_before_any_work_with_a_pool():
    import casadi as ca

    base = double_integrator_ode_model()
    model = gym_litmus.ODEModel(lambda x, u, w: ca.vertcat(x[1], u[0]) + w, 2, 1, 2, 0.1, task=base.task)
    env = LitmusWrapper(StubbornEnv(), model)
    with pytest.raises(InvalidModelError, match="n_workers=1"):
        gym_litmus.check(env, n_workers=2, n_trajectories=2, progress=False)
    assert env.trajectories == []
    with pytest.warns(LitmusWarning, match="does not pickle"):
        check = gym_litmus.check_model(StubbornEnv(), model)  # without a pool it is only noted
    assert not check.picklable
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as threads:  # threads share the model: no pickling needed
        report = gym_litmus.check(
            # jit=False: two threads compiling the same C code at once is a separate, known race
            LitmusWrapper(StubbornEnv(), model),
            executor=threads,
            n_trajectories=2,
            progress=False,
            realisable=False,
            jit=False,
        )
    assert not report.model_check.picklable and report.n_trajectories == 2


# --- 6. envs that ignore reset options ------------------------------------------------------
def test_float32_observations_that_honour_x0_count_as_honoured():
    report = small_check(Float32Observation(cartpole("velocity-noise")), CartPoleModel(), task=short_cartpole_task())
    assert report.reset_method == "options" and report.initial_states_from_x0
    assert report.sanity.n_initial_outside_x0 == 0


def test_an_env_that_cannot_be_put_into_x0_is_reported_and_warned_about(double_integrator):
    with pytest.warns(LitmusWarning, match="does not start in a requested initial state"):
        report = gym_litmus.check(StubbornEnv(), double_integrator, **{**SMALL, "n_trajectories": 3})
    assert report.reset_method == "none" and not report.initial_states_from_x0
    assert report.sanity.n_initial_outside_x0 == 3
    assert any("start outside X0" in w for w in report.warnings)
    assert "WARNING" in str(report)


def test_a_reset_fn_puts_a_stubborn_env_into_x0(double_integrator):
    def reset_fn(env, x0):
        env.unwrapped._x = np.array(x0, float)
        return env.unwrapped._x.copy()

    report = small_check(StubbornEnv(), double_integrator, reset_fn=reset_fn, n_trajectories=3)
    assert report.reset_method == "reset_fn" and report.initial_states_from_x0
    assert report.sanity.n_initial_outside_x0 == 0


def test_classic_control_and_mujoco_conventions_set_the_state():
    from gym_litmus.data.reset import InitialStateSetter, make_to_state

    setter = InitialStateSetter(make_to_state(None))
    x0 = np.array([0.1, -0.2, 0.05, 0.3])
    obs, _, ok = setter.reset(gym.make("CartPole-v1"), x0, seed=0)
    assert ok and setter.method == "state-attribute" and obs.dtype == np.float32
    pytest.importorskip("mujoco")
    setter = InitialStateSetter(make_to_state(None))
    obs, _, ok = setter.reset(gym.make("InvertedPendulum-v5"), x0, seed=0)
    assert ok and setter.method == "mujoco-set_state"
    np.testing.assert_allclose(obs, x0, atol=1e-12)


# --- 7. a few outliers decide W ---------------------------------------------------------------
def test_box_concentration_flags_outliers_and_the_quantile_box_trims_them(fns):
    from conftest import make_transitions

    rng = np.random.default_rng(0)
    w = rng.uniform(-0.01, 0.01, size=(5000, 2))
    w[:5, 1] = 1.0  # 0.1 % of the transitions, e.g. a wall hit
    data = make_transitions(fns, w)
    full = gym_litmus.identify_disturbance_set(fns, data)
    assert full.concentration.tail_widening[0] < 1.1 and full.concentration.tail_widening[1] > 10
    assert full.concentration.n_at_upper[1] == 5 and full.conformance == 1.0
    robust = gym_litmus.identify_disturbance_set(fns, data, quantile=0.002)
    assert robust.W.upper[1] < 0.011 and 0.99 < robust.conformance < 1.0
    assert robust.quantile == 0.002


def test_rare_kicks_make_the_kappa_loops_unlike_the_plant_and_say_so():
    env = RareKicks(cartpole("none"))
    with pytest.warns(LitmusWarning, match="prices disturbances the plant does not have"):
        report = gym_litmus.check(env, CartPoleModel(), task=short_cartpole_task(), **{**SMALL, "n_trajectories": 10})
    assert report.sanity.cost_ratio > 10
    # one warning for the one cause, with the plant check's ratio (noise-free, the same X0)
    assert sum("nominal MPC costs" in w for w in report.warnings) == 1
    assert report.sanity.loops_distrusted and "not meaningful here" in report.headline
    assert any("set by a few transitions" in w for w in report.warnings)
    robust = small_check(
        RareKicks(cartpole("none")), CartPoleModel(), task=short_cartpole_task(), n_trajectories=10, w_quantile=0.005
    )
    assert robust.W.upper[1] < 1e-6 and 0.99 < robust.w_conformance < 1.0
    assert not any("set by a few transitions" in w for w in robust.warnings)
    # trimmed, W lacks the kicks the plant has: the plant check says the loops now cost too little
    assert robust.sanity.model_cost_per_step < robust.sanity.checked_cost_per_step / 2


# --- 8. the pre-flight -------------------------------------------------------------------------
def test_check_model_reports_a_good_model_quickly():
    check = gym_litmus.check_model(cartpole("velocity-noise"), CartPoleModel())
    assert check.honours_initial_state and check.reset_method == "options" and check.picklable
    assert check.warnings == () and check.n_transitions == 20
    assert all(e < s for e, s in zip(check.prediction_rms, check.step_rms, strict=True))
    assert "ModelCheck" in str(check)


def test_check_model_speaks_of_the_models_own_state_names_and_counts_in_words():
    import dataclasses

    check = gym_litmus.check_model(cartpole("velocity-noise"), CartPoleModel())
    assert check.state_names == ("x", "v", "theta", "omega")
    line = next(line for line in str(check).splitlines() if "one-step RMS" in line)
    assert line.split()[1:3] == ["RMS", "x"] and ", v " in line and ", omega " in line and "x0" not in line
    assert line.endswith("over 20 real transitions")
    one = str(dataclasses.replace(check, n_transitions=1))
    assert "over 1 real transition\n" in one + "\n" and "1 real transitions" not in one
    older = str(dataclasses.replace(check, state_names=()))  # a report written before the names were kept
    assert "one-step RMS    x0 " in older and ", x3 " in older


def test_a_report_without_the_model_checks_state_names_loads():
    from _golden import GOLDEN

    from gym_litmus.measure.preflight import ModelCheck
    from gym_litmus.report import findings

    written = json.loads((GOLDEN / "cartpole-velocity-noise.json").read_text())["model_check"]
    written["seconds"] = 0.0  # a timing, left out of the golden files
    written.pop("state_names", None)  # (the golden files hold it since it exists)
    loaded = findings._load(ModelCheck, written, "model_check")
    assert loaded.state_names == () and "one-step RMS    x0 " in str(loaded)


def test_check_model_finds_dimension_errors():
    model = CartPoleModel()
    with pytest.raises(DimensionMismatchError, match="state_fn"):
        gym_litmus.check_model(ReorderedObservation(cartpole()), model, state_fn=lambda o: o[:3])
    with pytest.raises(DimensionMismatchError, match="x0_lb"):
        gym_litmus.check_model(cartpole(), model, task=model.task.replace(x0_lb=(0.0,) * 3, x0_ub=(0.1,) * 3))
    with pytest.raises(DimensionMismatchError, match="action_space"):
        gym_litmus.check_model(gym.make("CartPole-v1"), model)  # a Discrete action space (see below)


@pytest.mark.parametrize(
    ("env_id", "advice"), [("CartPole-v1", "gym_litmus/CartPole-v0"), ("MountainCar-v0", "MountainCarContinuous-v0")]
)
def test_a_discrete_action_space_says_why_it_is_refused_and_what_to_do(env_id, advice):
    model = CartPoleModel()
    env = gym.make(env_id)
    for attempt in (lambda: gym_litmus.check_model(env, model), lambda: gym_litmus.LitmusWrapper(env, model)):
        with pytest.raises(gym_litmus.UnsupportedActionSpaceError) as info:
            attempt()
        text = str(info.value)
        assert text.startswith(f"env.action_space is {env.action_space}: gym_litmus supports continuous (Box) inputs")
        assert "optimises over a continuous input u" in text  # why
        assert advice in text and "gymnasium.ActionWrapper" in text  # what to do
    with pytest.raises(gym_litmus.UnsupportedActionSpaceError, match="continuous .Box. inputs only"):
        gym_litmus.check(env, task=model.task)  # no model: refused before recording under random inputs


def test_check_model_names_non_finite_model_and_cost():
    import casadi as ca

    class LogModel(CartPoleModel):
        def __init__(self):
            self.task = CartPoleModel().task  # its own LQR terminal cost would be NaN already

        def f(self, x, u, w):
            return super().f(x, u, w) + 1e-9 * ca.log(x[0])  # log of a negative position: NaN

    with pytest.raises(gym_litmus.NonFiniteDataError, match="model.f"):
        gym_litmus.check_model(cartpole(), LogModel())
    model = CartPoleModel()
    task = model.task.replace(stage_cost=lambda x, u: ca.sqrt(x[0]))
    with pytest.raises(gym_litmus.NonFiniteDataError, match="task.stage_cost"):
        gym_litmus.check_model(cartpole(), model, task=task)


def test_check_model_rejects_math_functions_that_casadi_cannot_trace():
    import math

    class MathModel(CartPoleModel):
        def __init__(self):
            self.task = CartPoleModel().task

        def f(self, x, u, w):
            return x + math.sin(x[2]) * w

    with pytest.raises(InvalidModelError, match="math.sin"):  # math.sin of a CasADi symbol is a NaN constant
        gym_litmus.check_model(cartpole(), MathModel())

    class MathModelGeneral(MathModel):
        disturbance_matrix = None

    with pytest.raises(gym_litmus.NonFiniteDataError, match="math.sin"):
        gym_litmus.check_model(cartpole(), MathModelGeneral())


def test_check_model_warns_about_a_wrong_time_step_a_bad_model_and_wide_inputs():
    class WrongDt(PendulumModel):
        dt = 0.02  # Pendulum-v1 steps 0.05 s

        def __reduce__(self):
            return (WrongDt, ())

    with pytest.warns(LitmusWarning) as record:
        check = gym_litmus.check_model(gym.make("Pendulum-v1"), WrongDt(), state_fn=pendulum_angle)
    assert any("model.dt" in str(r.message) for r in record)
    assert check.env_dt == pytest.approx(0.05)

    class SignFlipped(PendulumModel):
        def f(self, x, u, w):
            return super().f(x, -8 * u, w)

        def __reduce__(self):
            return (SignFlipped, ())

    with pytest.warns(LitmusWarning, match="less than 3/4 of the change"):
        gym_litmus.check_model(gym.make("Pendulum-v1"), SignFlipped(), state_fn=pendulum_angle)
    wide = PendulumModel()
    wide.task = wide.task.replace(u_lb=(-5.0,), u_ub=(5.0,))  # Pendulum-v1 clips at +-2
    with pytest.warns(LitmusWarning, match="exceed the env's action space"):
        gym_litmus.check_model(gym.make("Pendulum-v1"), wide, state_fn=pendulum_angle)


def test_evaluate_policy_scores_the_mpc_on_a_dict_observation_vecenv():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    task = short_cartpole_task().replace(n_steps=20)
    for n_envs in (1, 2):
        venv = make_vec_env(lambda: DictObservation(cartpole("none")), n_envs=n_envs)
        mpc = gym_litmus.MPC(CartPoleModel(), task, state_fn=dict_to_state, jit=False)
        actions, _ = mpc.predict(venv.reset())
        assert actions.shape == (n_envs, 1)  # SB3's convention: a batch in, a batch out
        mean, _ = evaluate_policy(mpc, venv, n_eval_episodes=2)
        assert np.isfinite(mean)


def test_check_model_flags_a_model_on_which_the_input_has_no_effect():
    class InputIgnored(CartPoleModel):
        def __init__(self):
            self.task = CartPoleModel().task  # its own LQR terminal cost: uncontrollable (tested below)

        def f(self, x, u, w):
            return super().f(x, 0 * u, w)

    with pytest.raises(InvalidModelError, match="uncontrollable"):
        gym_litmus.lqr_terminal_cost(InputIgnored(), np.eye(4), np.eye(1))
    with pytest.warns(LitmusWarning) as record:
        gym_litmus.check_model(cartpole("none"), InputIgnored())
    assert any("less than 3/4 of the change of v right" in str(r.message) for r in record)  # the model's name of x1


def test_a_disturbance_that_cannot_reach_every_state_fails_in_the_pre_flight():
    import casadi as ca

    class TorqueOnly(PendulumModel):
        """w as a torque: it cannot explain a change of theta that RK4-like position updates make."""

        nw, disturbance_matrix = 1, None

        def f(self, x, u, w):
            thdot = x[1] + (15.0 * ca.sin(x[0]) + 3.0 * (u[0] + w[0])) * self.dt
            return ca.vertcat(x[0] + thdot * self.dt + 1e-3 * x[1] ** 2, thdot)

    env = LitmusWrapper(gym.make("Pendulum-v1"), TorqueOnly(), state_fn=pendulum_angle)
    with pytest.raises(gym_litmus.ConformanceError, match="nw = nx"):
        small_check(env, n_trajectories=2)
    assert env.trajectories == []


def test_a_state_fn_returning_none_is_named():
    with pytest.raises(gym_litmus.InvalidArgumentError, match="state_fn returned None"):
        gym_litmus.check_model(gym.make("Pendulum-v1"), PendulumModel(), state_fn=lambda obs: None)


def test_an_exact_model_of_a_float32_env_learns_no_round_off_and_is_not_told_of_measurement_noise():
    # Pendulum-v1's observations are float32: the exact model's residuals are their round-off
    # (about 1e-9), whose lag-1 autocorrelation of -1/2 is measurement noise's signature
    env = gym.make("Pendulum-v1", max_episode_steps=60)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = gym_litmus.check(env, PendulumModel(), state_fn=pendulum_angle, **{**SMALL, "n_trajectories": 8})
    c = r.correction
    assert max(c.residual_std) < 1e-7 and min(c.lag1) < -0.3  # round-off with the noise's signature
    assert c.measurement_noise == (False, False) and c.null  # neither flagged nor learnt
    assert not any("measurement noise" in w for w in r.sanity.warnings)
    assert not any("measurement noise" in str(m.message) for m in caught)
    assert r.verdict == "model-based-sufficient"


class _ConstantPush(gym.ActionWrapper):
    """A constant extra torque, kept within Pendulum-v1's clip at 2 for the model's inputs of +-1.5."""

    def action(self, action):
        return (np.asarray(action) + 0.3).astype(np.float32)


def test_a_float32_envs_constant_bias_is_learnt_as_a_constant_on_every_state_it_moves():
    # its residual's spread is the observations' round-off about a mean that is not: a constant
    env = _ConstantPush(gym.make("Pendulum-v1", max_episode_steps=60))
    r = small_check(env, PendulumModel(), state_fn=pendulum_angle, **{**SMALL, "n_trajectories": 8})
    c = r.correction
    assert max(c.residual_std) < 1e-7 and c.learnt == (True, True) and c.cv_r2 == (1.0, 1.0)
    push = 3.0 * 0.3 * PendulumModel.dt  # thdot's bias per step; theta gets dt of it
    assert np.allclose(c.predict(np.zeros((1, 2)), np.zeros((1, 1)))[0], [push * PendulumModel.dt, push], rtol=1e-3)
    assert r.plant is not None and r.plant.gain > 0.1 and r.verdict == "rl-recommended"


def test_the_fit_refuses_a_round_off_that_is_not_a_fraction():
    from gym_litmus.fit.correction import fit_residual_model

    fns = gym_litmus.ModelFunctions(PendulumModel())
    rng = np.random.default_rng(0)
    x, u = rng.uniform(-0.2, 0.2, size=(40, 2)), rng.uniform(-1, 1, size=(40, 1))
    x_next = fns.f_batch(x, u, np.zeros((40, 2)))
    data = gym_litmus.Transitions(x=x, u=u, x_next=x_next, y_next=x_next, episode=np.repeat(np.arange(4), 10))
    for bad in (-1e-9, 1.0, float("nan"), "1e-6"):
        with pytest.raises(gym_litmus.InvalidArgumentError, match="roundoff must be a number in"):
            fit_residual_model(fns, data, roundoff=bad)
