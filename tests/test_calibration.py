"""Calibrate before you learn: grey-box parameters (calibrate, with_params) and black-box models (fit_model)."""

import json
import pickle
import sys
import warnings
from pathlib import Path

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest
from _third_party import PENDULUM_DT, pendulum_angle

import gym_litmus
from gym_litmus import ControlTask, Model, QuadraticCost, calibrate, fit_model, with_params
from gym_litmus.data.collect import collect_trajectories
from gym_litmus.data.recording import model_fingerprint
from gym_litmus.errors import InvalidArgumentError, InvalidModelError, NoDataError
from gym_litmus_envs.cartpole import NOMINAL_PARAMS, CartPoleModel
from gym_litmus_envs.cstr import MODEL_PARAMS, TRUE_PARAMS, CSTRModel


def record(env, model, n_episodes, n_steps, seed=0, **kw):
    """Random inputs from X0 through a LitmusWrapper; returns the wrapper."""
    wrapper = env if isinstance(env, gym_litmus.LitmusWrapper) else gym_litmus.LitmusWrapper(env, model, **kw)
    task = model.task.replace(n_steps=n_steps)
    collect_trajectories(
        wrapper, task, n_episodes, seed=np.random.SeedSequence(seed), behaviour="random", progress=False
    )
    return wrapper


class ProcessNoise(gym.Wrapper):
    """Gaussian noise added to the plant's state after each step (process noise, seeded)."""

    def __init__(self, env, std, seed=0):
        super().__init__(env)
        self.std = np.asarray(std, float)
        self.rng = np.random.default_rng(np.random.SeedSequence(seed))

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.env.unwrapped.state = obs + self.rng.normal(0.0, self.std)
        return self.env.unwrapped.state.copy(), reward, terminated, truncated, info


@pytest.fixture(scope="module")
def cartpole_data():
    """The cart pole with its pole mass 30 % high; the plant (velocity-noise) is the nominal physics + noise on v."""
    wrong = CartPoleModel(m_pole=0.13)
    env = gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise")
    return wrong, record(env, wrong, n_episodes=10, n_steps=100)


# --- declared parameters ------------------------------------------------------------------
def test_benchmark_models_declare_their_constants_and_trace_as_before():
    assert CartPoleModel().params == dict(NOMINAL_PARAMS) == {"m_cart": 1.0, "m_pole": 0.1, "half_length": 0.5}
    assert CSTRModel().params == dict(MODEL_PARAMS)
    # the nominal values give the very graph (and fingerprint) the constants gave
    assert model_fingerprint(CartPoleModel(**NOMINAL_PARAMS)) == model_fingerprint(CartPoleModel())
    assert model_fingerprint(with_params(CSTRModel(), k0_a=MODEL_PARAMS["k0_a"])) == model_fingerprint(CSTRModel())
    assert model_fingerprint(CartPoleModel(m_pole=0.13)) != model_fingerprint(CartPoleModel())
    with pytest.raises(InvalidArgumentError, match="unknown parameter 'mass'"):
        CartPoleModel(mass=1.0)


def test_the_cstr_plant_is_the_model_at_the_true_rate_constants():
    env = gym.make("gym_litmus/CSTR-v0").unwrapped
    fns = gym_litmus.ModelFunctions(with_params(CSTRModel(), **TRUE_PARAMS))
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, u = rng.uniform([0.2, 0.0, 300.0], [1.0, 0.8, 400.0]), rng.uniform([0.0], [2000.0])
        np.testing.assert_allclose(fns.step(x, u, np.zeros(3)), env.plant_step(x, u), rtol=1e-13, atol=1e-13)


def test_with_params_copies_the_model_and_changes_only_its_params():
    model = CartPoleModel()
    heavy = with_params(model, m_pole=0.2)
    assert heavy.params["m_pole"] == 0.2 and model.params["m_pole"] == 0.1  # the original is untouched
    assert heavy.task is model.task  # derived in __init__: kept, the model author's business
    x, u, w = np.array([0.0, 0.0, 0.1, 0.0]), np.array([1.0]), np.zeros(4)
    assert not np.allclose(
        gym_litmus.ModelFunctions(heavy).step(x, u, w), gym_litmus.ModelFunctions(model).step(x, u, w)
    )
    again = pickle.loads(pickle.dumps(heavy))  # a worker process sees the same model
    assert again.params == heavy.params and model_fingerprint(again) == model_fingerprint(heavy)
    with pytest.raises(InvalidArgumentError, match="unknown parameter 'g'"):
        with_params(model, g=9.81)
    with pytest.raises(InvalidArgumentError, match="m_pole must be a finite number"):
        with_params(model, m_pole=float("nan"))
    with pytest.raises(InvalidModelError, match="model has no params"):
        with_params(gym_litmus.ODEModel(_decay, 1, 1, 1, 0.1), a=1.0)


def _decay(x, u, w):
    return -x + u + w


class RebuiltFromItsClass(CartPoleModel):
    """A ``__reduce__`` as the benchmark models had before params: a worker would get the nominal ones."""

    def __reduce__(self):
        return (RebuiltFromItsClass, ())


def test_with_params_refuses_a_model_whose_pickle_drops_them():
    with pytest.raises(InvalidModelError, match="loses its params when pickled"):
        with_params(RebuiltFromItsClass(), m_pole=0.2)


# --- calibrate -----------------------------------------------------------------------------
def test_calibrate_recovers_the_cart_pole_pole_mass(cartpole_data):
    wrong, data = cartpole_data
    cal = calibrate(wrong, data, ["m_pole"])
    assert cal.converged and cal.nominal == {"m_pole": 0.13}
    assert abs(cal.params["m_pole"] - NOMINAL_PARAMS["m_pole"]) < 3 * cal.stderr["m_pole"]
    assert cal.stderr["m_pole"] < 0.005  # an informative estimate, not a wide one
    # held out: the mass acts on v and omega, which the calibrated model now predicts better
    for j in (1, 3):
        assert cal.cv_rms_after[j] < 0.8 * cal.cv_rms_before[j]
    assert cal.model.params["m_pole"] == cal.params["m_pole"] and wrong.params["m_pole"] == 0.13
    assert cal.n_transitions == 1000 and cal.n_episodes == 10 and cal.n_folds == 5


def test_calibrate_recovers_all_cart_pole_constants_at_once(cartpole_data):
    wrong, data = cartpole_data
    cal = calibrate(wrong, data)  # all declared: m_cart, m_pole, half_length
    assert set(cal.params) == set(NOMINAL_PARAMS)
    assert not cal.unidentified  # the cart pole's constants enter f separately: each is fixed by the data
    for name, true in NOMINAL_PARAMS.items():
        assert abs(cal.params[name] - true) < 3 * cal.stderr[name], (name, cal.params[name], cal.stderr[name])
    text = str(cal)
    assert "m_pole" in text and "± " in text and "(was 0.13)" in text
    assert "    theta [rad]: " in text and "    x0: " not in text  # the model's declared state names
    json.dumps(cal.to_dict(), allow_nan=False)


def test_calibrate_takes_a_wrapper_trajectories_or_transitions_alike(cartpole_data):
    wrong, data = cartpole_data
    a = calibrate(wrong, data, "m_pole")
    b = calibrate(wrong, list(data.trajectories), "m_pole")
    c = calibrate(wrong, data.transitions(), "m_pole")
    assert a == b == c  # timings and the model object aside


def test_calibrate_stays_within_bounds(cartpole_data):
    wrong, data = cartpole_data
    cal = calibrate(wrong, data, ["m_pole"], bounds={"m_pole": (0.11, 0.2)})
    assert cal.params["m_pole"] == pytest.approx(0.11) and cal.at_bound == ("m_pole",)
    assert "at a bound" in str(cal)


def test_calibrate_recovers_the_cstr_rate_constants():
    model = CSTRModel()  # k0_a 10 % high, k0_b 5 % low
    noisy = ProcessNoise(gym.make("gym_litmus/CSTR-v0"), std=[1e-3, 1e-3, 0.05])
    cal = calibrate(model, record(noisy, model, n_episodes=10, n_steps=100))
    assert cal.converged
    for name, true in TRUE_PARAMS.items():
        assert abs(cal.params[name] - true) < 3 * cal.stderr[name], (name, cal.params[name], cal.stderr[name])
        assert cal.stderr[name] < 0.02 * true
    assert all(a < b for a, b in zip(cal.cv_rms_after, cal.cv_rms_before, strict=True))
    # without noise the plant is the model's equations at the true values: recovered to round-off
    exact = calibrate(model, record(gym.make("gym_litmus/CSTR-v0"), model, n_episodes=5, n_steps=50))
    for name, true in TRUE_PARAMS.items():
        assert exact.params[name] == pytest.approx(true, rel=1e-8)


class GuessedPendulum(Model):
    """Pendulum-v1's physics (theta = 0 upright) with gravity as a parameter; theta is an angle."""

    nx, nu, nw, dt = 2, 1, 2, PENDULUM_DT
    disturbance_matrix = np.eye(2)
    angle_states = (0,)

    def __init__(self, g=8.0):
        self.params = {"g": g}
        self.task = ControlTask(
            u_lb=(-1.0,),
            u_ub=(1.0,),
            x0_lb=(-0.2, -0.2),
            x0_ub=(0.2, 0.2),
            stage_cost=QuadraticCost.from_arrays(np.eye(2), [[0.01]]),
            n_steps=60,
        )

    def f(self, x, u, w):
        thdot = x[1] + (3 * self.params["g"] / 2 * ca.sin(x[0]) + 3.0 * u[0]) * self.dt
        return ca.vertcat(x[0] + thdot * self.dt, thdot) + w


def test_calibrate_compares_angles_modulo_two_pi():
    model = GuessedPendulum()
    data = record(gym.make("Pendulum-v1"), model, n_episodes=6, n_steps=60, state_fn=pendulum_angle)
    wraps = np.abs(np.diff(np.concatenate([t.states[:, 0] for t in data.trajectories]))) > np.pi
    assert wraps.any()  # the data do cross +-pi, where the env wraps theta and the model does not
    cal = calibrate(model, data)
    assert cal.params["g"] == pytest.approx(10.0, rel=1e-4)  # Pendulum-v1's g (float32 observations)


def test_calibrate_errors_are_typed_and_name_the_argument(cartpole_data):
    wrong, data = cartpole_data
    with pytest.raises(InvalidArgumentError, match="params: unknown parameter 'length'"):
        calibrate(wrong, data, ["length"])
    with pytest.raises(InvalidArgumentError, match=r"bounds\['m_pole'\].*does not contain the nominal value 0.13"):
        calibrate(wrong, data, bounds={"m_pole": (0.0, 0.12)})
    with pytest.raises(InvalidArgumentError, match=r"bounds\['m_pole'\] must have lower < upper"):
        calibrate(wrong, data, bounds={"m_pole": (0.2, 0.1)})
    with pytest.raises(InvalidArgumentError, match="bounds: 'm_cart' is not a parameter being calibrated"):
        calibrate(wrong, data, ["m_pole"], bounds={"m_cart": (0.5, 2.0)})
    with pytest.raises(InvalidModelError, match="model has no params"):
        calibrate(StandStill(), data)
    with pytest.raises(NoDataError, match=r"data holds 20 transitions; calibrating 3 parameter\(s\) needs at least 30"):
        calibrate(wrong, [_first_steps(data.trajectories[0], 20)])
    with pytest.raises(InvalidModelError, match=r"does not depend on params \['k'\]"):
        calibrate(CachedParam(), data)


def _first_steps(traj, n):
    return gym_litmus.Trajectory(
        observations=traj.observations[: n + 1],
        states=traj.states[: n + 1],
        actions=traj.actions[:n],
        rewards=traj.rewards[:n],
        terminated=False,
        truncated=True,
    )


class CachedParam(CartPoleModel):
    """Reads a parameter once in __init__: nothing calibration can see."""

    def __init__(self):
        self._k = 1.0
        super().__init__()
        self.params = {**self.params, "k": self._k}

    def f(self, x, u, w):
        return super().f(x, self._k * u, w)


# --- fit_model -----------------------------------------------------------------------------
A_TRUE = np.array([[1.0, 0.1], [-0.2, 0.95]])  # a damped oscillator, |eigenvalues| = 0.985
B_TRUE = np.array([[0.0], [0.1]])


class LinearEnv(gym.Env):
    """``x+ = A x + B u + noise``, starting from ``options["initial_state"]`` when given."""

    dt = 0.1

    def __init__(self, A=A_TRUE, B=B_TRUE, noise=1e-3):
        self.A, self.B, self.noise = np.asarray(A), np.asarray(B), noise
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        x0 = None if options is None else options.get("initial_state")
        self.state = self.np_random.uniform(-1, 1, 2) if x0 is None else np.asarray(x0, float).copy()
        return self.state.copy(), {}

    def step(self, action):
        u = np.clip(np.asarray(action, float), -1.0, 1.0)
        self.state = self.A @ self.state + self.B @ u + self.np_random.normal(0.0, self.noise, 2)
        return self.state.copy(), 0.0, False, False, {}


class StandStill(Model):
    """A placeholder model for recording: nothing is known."""

    nx, nu, nw, dt = 2, 1, 2, 0.1
    disturbance_matrix = np.eye(2)
    task = ControlTask(
        u_lb=(-1.0,),
        u_ub=(1.0,),
        x0_lb=(-1.0, -1.0),
        x0_ub=(1.0, 1.0),
        stage_cost=QuadraticCost.from_arrays(np.eye(2), [[0.1]]),
        horizon=10,
        n_steps=50,
    )

    def f(self, x, u, w):
        return x + w


def test_fit_model_recovers_a_stable_linear_system_that_passes_the_pre_flight():
    data = record(LinearEnv(), StandStill(), n_episodes=10, n_steps=50)
    model = fit_model(data, task=StandStill.task)  # dt from the wrapper's model
    np.testing.assert_allclose(model.A, A_TRUE, atol=2e-3)
    np.testing.assert_allclose(model.B, B_TRUE, atol=2e-3)
    np.testing.assert_allclose(model.c, 0.0, atol=1e-3)
    assert model.fit.spectral_radius == pytest.approx(np.max(np.abs(np.linalg.eigvals(A_TRUE))), abs=2e-3)
    assert model.fit.stable and model.fit.ridge == 0.0 and model.kind == "linear"
    assert model.source == "identified from data" and (model.nx, model.nu, model.nw, model.dt) == (2, 1, 2, 0.1)
    assert min(model.fit.cv_r2) > 0.99 and max(model.fit.cv_rms) < 2e-3  # the noise is 1e-3
    assert isinstance(model, gym_litmus.ApproxModel)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mc = gym_litmus.check_model(LinearEnv(), model)
    assert not caught and not mc.warnings  # no doubt at all, the one-step error included
    assert max(e / s for e, s in zip(mc.prediction_rms, mc.step_rms, strict=True)) < 0.1
    assert "spectral radius of A: 0.98" in str(model)
    assert model_fingerprint(pickle.loads(pickle.dumps(model))) == model_fingerprint(model)


def test_fit_model_reports_an_unstable_system():
    A = np.array([[1.05, 0.1], [0.0, 1.0]])
    data = record(LinearEnv(A=A), StandStill(), n_episodes=5, n_steps=20)
    model = fit_model(data, dt=0.1)
    assert model.fit.spectral_radius > 1.0 and not model.fit.stable
    assert "NOT stable" in str(model)


def test_fit_model_quadratic_learns_a_product_term_the_linear_one_cannot():
    data = record(QuadraticEnv(), StandStill(), n_episodes=10, n_steps=50)
    linear, quadratic = fit_model(data), fit_model(data, "quadratic")
    assert quadratic.fit.cv_rms[1] < 0.2 * linear.fit.cv_rms[1]
    assert quadratic.fit.cv_rms[1] < 2e-3
    x, u = np.array([[0.5, -0.3]]), np.array([[0.2]])
    assert quadratic.predict(x, u) == pytest.approx(QuadraticEnv.mean_step(x[0], u[0])[None], abs=3e-3)


class QuadraticEnv(LinearEnv):
    """The linear system plus 0.1 x0 u on the velocity."""

    @staticmethod
    def mean_step(x, u):
        return A_TRUE @ x + B_TRUE @ u + np.array([0.0, 0.1 * x[0] * u[0]])

    def step(self, action):
        u = np.clip(np.asarray(action, float), -1.0, 1.0)
        self.state = self.mean_step(self.state, u) + self.np_random.normal(0.0, self.noise, 2)
        return self.state.copy(), 0.0, False, False, {}


def test_fit_model_errors_are_typed_and_name_the_argument():
    data = record(LinearEnv(), StandStill(), n_episodes=1, n_steps=30)
    with pytest.raises(NoDataError, match="data holds 30 transitions; a linear model .* needs at least 40"):
        fit_model(data)
    with pytest.raises(InvalidArgumentError, match="kind must be 'linear' or 'quadratic'"):
        fit_model(data, "cubic")
    with pytest.raises(InvalidArgumentError, match="dt must be a positive finite number"):
        fit_model(data.transitions())  # no wrapper to take dt from


# --- PointMaze (gymnasium-robotics) ---------------------------------------------------------
def test_pointmaze_double_integrator_calibrates_to_the_mujoco_constants():
    pytest.importorskip("gymnasium_robotics")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    import pointmaze

    model = pointmaze.PointMassModel()  # guessed: gain 20, damping 1.0
    env = gym_litmus.LitmusWrapper(
        gym.make("PointMaze_UMaze-v3"), model, state_fn=pointmaze.state_fn, reset_fn=pointmaze.reset_fn
    )
    collect_trajectories(env, model.task, 5, seed=np.random.SeedSequence(0), jit=False, progress=False)
    cal = calibrate(model, env)
    mj = env.unwrapped.point_env.model
    mass, gear, damping, dt = float(mj.body_mass[1]), float(mj.actuator_gear[0, 0]), float(mj.dof_damping[0]), 0.01
    assert gear / mass == pytest.approx(23.87, abs=0.01) and damping / mass == pytest.approx(0.2387, abs=1e-4)
    # MuJoCo's Euler integrates damping implicitly: v+ = (m v + dt gear u) / (m + dt d), so the explicit-Euler
    # model's exact values are gear / (m + dt d) and d / (m + dt d), 0.24 % below gear / m and d / m
    assert cal.params["gain"] == pytest.approx(gear / (mass + dt * damping), rel=1e-7)
    assert cal.params["damping"] == pytest.approx(damping / (mass + dt * damping), rel=1e-6)
    assert cal.params["gain"] == pytest.approx(23.9, rel=0.01) and cal.params["damping"] == pytest.approx(
        0.24, rel=0.01
    )


# --- in check() -----------------------------------------------------------------------------
QUICK_CHECK = dict(batch_size=4, min_batches=2, max_batches=3, n_workers=1, progress=False)


def test_check_without_a_model_identifies_one_and_says_so():
    with pytest.warns(gym_litmus.LitmusWarning, match="no model was given"):
        report = gym_litmus.check(
            LinearEnv(), task=StandStill.task.replace(n_steps=30), n_trajectories=4, **QUICK_CHECK
        )
    assert report.model_source.startswith("identified: linear least squares on 120 transitions")
    assert "stable" in report.model_source
    # the identified model is the plant up to its i.i.d. noise: nothing to learn, nothing to gain
    assert report.verdict == "model-based-sufficient" and report.plant_gain < 0.05
    assert gym_litmus.LitmusReport.from_json(report.to_json()) == report
    with pytest.raises(gym_litmus.InvalidModelError, match="task=ControlTask"):
        gym_litmus.check(LinearEnv(), n_trajectories=4, **QUICK_CHECK)


def test_check_with_calibrate_runs_the_test_again_and_the_verdict_follows_it():
    """A pole mass twice too high and a pole 40 % too long: the paper's test says rl-recommended; calibrated, not."""
    env = gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise")
    wrong = CartPoleModel(m_pole=0.2, half_length=0.7)
    task = wrong.task.replace(n_steps=60)
    report = gym_litmus.check(env, wrong, task=task, n_trajectories=10, realisable=False, calibrate=True, **QUICK_CHECK)
    assert report.uncalibrated_verdict == "rl-recommended" and report.kappa > 0.2
    assert report.calibrated is not None and report.calibrated.kappa < 0.05
    assert report.verdict == "model-based-sufficient-after-calibration" and not report.passed
    estimates = dict(zip(report.calibration.names, report.calibration.estimates, strict=True))
    assert estimates["half_length"] == pytest.approx(0.5, abs=0.02)
    assert "after calibration: fit" in report.explanation and "half_length" in report.explanation
    assert gym_litmus.LitmusReport.from_json(report.to_json()) == report
    with pytest.raises(gym_litmus.InvalidModelError, match="params"):
        gym_litmus.check(env, NoParams(wrong), task=task, calibrate=True, **QUICK_CHECK)
    with pytest.raises(InvalidArgumentError, match="calibrate_params"):
        gym_litmus.check(env, wrong, task=task, calibrate=True, calibrate_params=("mass",), **QUICK_CHECK)


class NoParams(Model):
    """The cart pole's equations without declared parameters."""

    def __init__(self, base):
        self.base = base
        self.nx, self.nu, self.nw, self.dt, self.task = base.nx, base.nu, base.nw, base.dt, base.task

    def f(self, x, u, w):
        return self.base.f(x, u, w)


def test_parameters_the_data_cannot_tell_apart_are_flagged_not_given_tiny_errors():
    """In the pendulum only g/l and 1/(m l^2) enter f: m, l and g together are not identifiable."""
    from _third_party import PENDULUM_G

    class Pendulum3(Model):
        nx, nu, nw, dt = 2, 1, 2, PENDULUM_DT
        disturbance_matrix = np.eye(2)
        params = {"m": 1.6, "l": 1.0, "g": PENDULUM_G}

        def f(self, x, u, w):
            p = self.params
            thdot = x[1] + (3 * p["g"] / (2 * p["l"]) * ca.sin(x[0]) + 3.0 / (p["m"] * p["l"] ** 2) * u[0]) * self.dt
            return ca.vertcat(x[0] + thdot * self.dt, thdot) + w

    rng = np.random.default_rng(0)
    X = rng.uniform(-0.5, 0.5, (400, 2))
    U = rng.uniform(-1.5, 1.5, (400, 1))
    truth = with_params(Pendulum3(), m=1.0)
    fns = gym_litmus.ModelFunctions(truth)
    X_next = fns.f_batch(X, U, np.zeros((400, 2)))
    data = gym_litmus.Transitions(x=X, u=U, x_next=X_next, y_next=X_next, episode=np.repeat(np.arange(8), 50))
    all_three = calibrate(Pendulum3(), data)
    assert set(all_three.unidentified) == {"m", "l", "g"}
    assert all(np.isinf(v) for v in all_three.stderr.values())
    assert max(all_three.cv_rms_after) < 1e-8  # the combination is fixed: the fit predicts exactly
    assert "only a combination of m, l, g" in all_three.summary.describe()
    mass_only = calibrate(Pendulum3(), data, params=["m"])
    assert not mass_only.unidentified and mass_only.params["m"] == pytest.approx(1.0, rel=1e-6)
