"""Verdicts that hold: what a learner could realise, per mechanism (issue 10).

The paper's kappa draws w i.i.d. from the box around every measured disturbance. That is
right for i.i.d. noise and wrong for a deterministic model error, which a correction
learnt from (x, u) removes. Each test pins one mechanism to the figure that must follow it.
"""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from _third_party import LightPendulumModel, PendulumModel, TorqueNoise, pendulum_angle

import gym_litmus
from gym_litmus import ModelFunctions, Transitions
from gym_litmus.fit.correction import CorrectedModel, fit_residual_model
from gym_litmus_envs.cartpole import CartPoleModel, cartpole_task

SMALL = dict(
    n_trajectories=10, batch_size=4, min_batches=2, max_batches=3, n_plant_episodes=6, n_workers=1, progress=False
)


def small_check(env, model, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # few kappa batches do not converge
        return gym_litmus.check(env, model, **{**SMALL, "seed": 0, **kw})


class WeakForceModel(CartPoleModel):
    """The cart pole with its force gain 30 % low: a deterministic, input-proportional error."""

    def __init__(self):
        self.task = cartpole_task(CartPoleModel(), horizon=15, n_steps=100)

    def f(self, x, u, w):
        return super().f(x, 0.7 * u, w)

    def __reduce__(self):
        return (WeakForceModel, ())


def test_a_deterministic_gain_error_is_learnt_and_gains_little():
    env = gym.make("gym_litmus/CartPole-v0", scenario="none")
    report = small_check(env, WeakForceModel(), true_model=CartPoleModel())
    assert report.kappa > 0.2 and report.paper_verdict == "rl-recommended"  # the paper's mechanism misfires
    assert min(report.correction.cv_r2) > 0.99  # the error is a function of (x, u)
    assert report.kappa_learnable < 0.08 and report.plant_gain < 0.08
    assert report.kappa_irreducible < 0.01  # the fit leaves nothing worth knowing
    assert report.verdict == "model-based-sufficient" and not report.passed
    assert "believe the measured figure" in report.explanation
    # the ground truth: the MPC with the plant's own model gains little more than the learnt correction
    assert report.plant.true_gain < 0.1 and abs(report.plant.true_gain - report.plant_gain) < 0.05


def test_a_true_model_of_the_wrong_size_is_rejected_before_any_work(double_integrator):
    with pytest.raises(gym_litmus.DimensionMismatchError, match="true_model"):
        small_check(gym.make("gym_litmus/CartPole-v0"), CartPoleModel(), true_model=double_integrator)


@pytest.mark.parametrize("encoding", ["cos-sin", "angle"])
def test_iid_noise_gives_no_learnable_gain_whatever_the_encoding(encoding):
    from _third_party import AngleObservation

    env = TorqueNoise(gym.make("Pendulum-v1"))
    kw = {"state_fn": pendulum_angle}
    if encoding == "angle":
        env, kw = AngleObservation(env), {}
    report = small_check(env, PendulumModel(), **kw)
    assert report.correction.null  # nothing in the noise is a function of (x, u)
    assert report.kappa_learnable == 0.0 and report.plant_gain == 0.0
    assert report.verdict != "rl-recommended"  # all that is left is noise no learner can predict


def test_noise_that_a_plain_held_out_comparison_would_learn_is_not_learnt(fns):
    """A state is learnt only where the fit beats no correction fold by fold beyond chance.

    The best of the ridge grid on pure noise has a held-out R^2 above 0 for some state in a
    quarter of these data sets; a correction fitted to noise only costs the MPC's graph.
    """
    plain = learnt = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        x, u = rng.uniform(-1, 1, size=(400, 2)), rng.uniform(-1, 1, size=(400, 1))
        x_next = fns.f_batch(x, u, 1e-3 * rng.normal(size=(400, 2)))
        data = Transitions(x=x, u=u, x_next=x_next, y_next=x_next, episode=np.repeat(np.arange(8), 50))
        fit = fit_residual_model(fns, data, seed=0)
        plain += any(r > 0 for r in fit.cv_r2)
        learnt += not fit.null
    assert plain >= 8  # what "R^2 > 0" alone would have learnt
    assert learnt <= 4  # a one-sided 5 % test per state: at most about 4 of 40 data sets by chance


def test_a_constant_bias_is_learnt_and_pays():
    env = gym.make("gym_litmus/CartPole-v0", scenario="constant-bias")
    report = small_check(env, CartPoleModel())  # 200 steps: a bias costs more the longer it acts
    assert report.correction.learnt[3] and report.correction.coef[0][3] == pytest.approx(0.005, rel=1e-6)
    assert report.kappa_learnable > 0.1 and report.plant_gain > 0.1
    assert report.verdict == "rl-recommended" and report.paper_verdict == "rl-recommended"


def test_a_tiny_significant_mean_is_not_a_bias_but_a_real_one_is(fns):
    rng = np.random.default_rng(0)
    n_ep, T = 50, 200
    ar = np.zeros((n_ep * T, 2))  # autocorrelated noise along each episode, as in closed loop
    for k in range(1, n_ep * T):
        ar[k] = 0.95 * ar[k - 1] * (k % T != 0) + rng.normal(0, 1e-6, 2)
    episode = np.repeat(np.arange(n_ep), T)

    def learn(mean):
        w = ar + np.array([0.0, mean])
        x = rng.uniform(-1, 1, size=(len(w), 2))
        u = rng.uniform(-1, 1, size=(len(w), 1))
        x_next = fns.f_batch(x, u, w)
        data = Transitions(x=x, u=u, x_next=x_next, y_next=x_next, episode=episode)
        return gym_litmus.learnability(fns, data, n_permutations=2).columns[1]

    tiny, real = learn(3e-6), learn(5e-3)
    assert abs(tiny.t_stat) > 5 and not tiny.biased  # significant, yet 1e-6 of the state's scale
    assert real.biased


def test_the_fit_is_a_casadi_expression_an_mpc_can_plan_with(double_integrator, fns):
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, size=(400, 2))
    u = rng.uniform(-1, 1, size=(400, 1))
    true = np.c_[0.01 * np.sin(3 * x[:, 0]), 0.02 * u[:, 0] * x[:, 1]]  # an unmodelled, smooth effect
    x_next = fns.f_batch(x, u, true)
    data = Transitions(x=x, u=u, x_next=x_next, y_next=x_next, episode=np.repeat(np.arange(8), 50))
    fit = fit_residual_model(fns, data, seed=0)
    assert min(fit.cv_r2) > 0.9 and fit.n_folds == 5
    corrected = ModelFunctions(CorrectedModel(double_integrator, fit))
    np.testing.assert_allclose(
        corrected.f_batch(x, u, np.zeros((400, 2))) - fns.f_batch(x, u, np.zeros((400, 2))),
        fit.predict(x, u),
        atol=1e-12,
    )
    mpc = gym_litmus.MPC(CorrectedModel(double_integrator, fit), jit=False)
    assert np.isfinite(mpc.solve(np.array([0.5, 0.0]))).all()


def test_the_new_figures_survive_json_and_the_paper_verdict_stays_available():
    report = small_check(gym.make("gym_litmus/CartPole-v0", scenario="none"), WeakForceModel())
    back = gym_litmus.LitmusReport.from_json(report.to_json())
    assert back == report and back.verdict == report.verdict and back.paper_verdict == report.paper_verdict
    # the fit loaded back from JSON is the same function of (x, u)
    x, u = np.array([[0.05, -0.1, 0.02, 0.1]]), np.array([[1.5]])
    np.testing.assert_array_equal(back.correction.predict(x, u), report.correction.predict(x, u))
    assert back.to_dict()["summary"]["plant_gain"] == report.plant_gain
    off = small_check(gym.make("gym_litmus/CartPole-v0", scenario="none"), WeakForceModel(), realisable=False)
    assert off.verdict == off.paper_verdict == "rl-recommended" and off.plant is None


class SensorNoise(gym.ObservationWrapper):
    """Gaussian noise on the observations; the plant itself is noise-free."""

    def observation(self, obs):
        return obs + self.env.unwrapped.np_random.normal(0.0, 0.002, size=np.shape(obs))


def test_sensor_noise_is_recognised_and_kept_out_of_the_correction_and_the_plant():
    env = SensorNoise(gym.make("gym_litmus/CartPole-v0", scenario="none"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gym_litmus.LitmusWarning)  # noisy resets: X0 not honoured
        report = small_check(env, CartPoleModel(), plant_check=False)
    assert all(report.correction.measurement_noise) and all(v < -0.4 for v in report.correction.lag1)
    assert report.correction.null and report.kappa_learnable == 0.0  # no errors-in-variables "learning"
    assert report.kappa_irreducible < 0.05 < report.kappa  # the paper's kappa injects it as process noise
    assert report.verdict == "model-based-sufficient"
    assert any("measurement noise" in w for w in report.warnings)


def test_a_parameter_error_driven_by_exploration_is_learnt_not_taken_for_sensor_noise():
    """A mass error makes the residual a function of u; the MPC's feedback on the i.i.d. exploration
    noise gives it a negative lag-1 autocorrelation like sensor noise's, but the fit predicts it
    (held-out R^2 ~ 1), which sensor noise never allows (R^2 <= 1/2): the correction stays."""
    model = LightPendulumModel()
    report = gym_litmus.check(
        gym.make("Pendulum-v1"),
        model,
        task=model.task.replace(n_steps=40),
        state_fn=pendulum_angle,
        true_model=PendulumModel(),
        n_trajectories=8,
        batch_size=4,
        min_batches=2,
        max_batches=3,
        n_plant_episodes=4,
        n_workers=1,
        progress=False,
    )
    fit = report.correction
    assert min(fit.cv_r2) > 0.99 and not any(fit.measurement_noise)
    assert report.plant.gain == pytest.approx(report.plant.true_gain, abs=0.01)  # the learnt model is the true one
    assert not any("measurement noise" in w for w in report.warnings)
