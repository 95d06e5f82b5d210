"""The learnt correction's feature family: affine in u unless the held-out folds demand curvature in u.

Curvature in ``u`` that the data do not demand makes the MPC that plans with ``f + m_hat``
nonconvex in ``u``: on the CSTR (a cost linear in its heat input) the full family's
bumps made the SQP cycle between bang-bang plans, and its MPC fell back to IPOPT at most
steps. The control-affine family is the default; the full one is taken only where it
cuts the held-out error fold by fold beyond chance.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import gym_litmus
from gym_litmus import MPC, ModelFunctions, Transitions
from gym_litmus.data.collect import collect_trajectories
from gym_litmus.data.wrapper import LitmusWrapper
from gym_litmus.fit.correction import FAMILIES, CorrectedModel, ResidualFit, _features, fit_residual_model


def _data(fns: ModelFunctions, effect, seed: int = 1, n: int = 400) -> Transitions:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, size=(n, 2))
    u = rng.uniform(-1, 1, size=(n, 1))
    x_next = fns.f_batch(x, u, effect(x, u) + 1e-4 * rng.normal(size=(n, 2)))
    return Transitions(x=x, u=u, x_next=x_next, y_next=x_next, episode=np.repeat(np.arange(8), n // 8))


def _affine(x, u):  # a state-dependent gain on u: a(x) + B(x) u
    return np.c_[0.01 * np.sin(3 * x[:, 0]), 0.02 * u[:, 0] * x[:, 1]]


def _curved(x, u):  # an actuator whose effect grows with |u|^2
    return np.c_[np.zeros(len(x)), 0.03 * u[:, 0] ** 2]


def test_a_residual_affine_in_u_gets_the_control_affine_family(fns):
    fit = fit_residual_model(fns, _data(fns, _affine), seed=0)
    assert fit.family == "control-affine" and fit.bump_dims == fns.nx
    assert all(len(c) == fns.nx for c in fit.centres)  # the bumps act on the states only
    # m_hat is affine in u: its second difference along u is zero wherever it is taken
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, size=(200, 2))
    U = rng.uniform(-0.8, 0.8, size=(200, 1))
    h = 0.1
    second = fit.predict(X, U + h) - 2 * fit.predict(X, U) + fit.predict(X, U - h)
    if not fit.knots:  # hinges, where kept, may bend in u
        np.testing.assert_allclose(second, 0.0, atol=1e-12)
    assert min(fit.cv_r2) > 0.9


def test_curvature_in_u_the_data_demand_takes_the_full_family(fns):
    data = _data(fns, _curved)
    fit = fit_residual_model(fns, data, seed=0)
    assert fit.family == "full" and all(len(c) == fns.nx + fns.nu for c in fit.centres)
    assert fit.cv_r2[1] > 0.9
    # and the full family is what predicts the curvature (the affine one cannot)
    U = np.linspace(-0.9, 0.9, 7)[:, None]
    X = np.zeros((7, 2))
    np.testing.assert_allclose(fit.predict(X, U)[:, 1], 0.03 * U[:, 0] ** 2, atol=3e-3)


@pytest.mark.parametrize("effect", [_affine, _curved], ids=["control-affine", "full"])
def test_the_parametric_twin_is_the_corrected_model_in_both_families(double_integrator, fns, effect):
    fit = fit_residual_model(fns, _data(fns, effect), seed=0)
    corrected = CorrectedModel(double_integrator, fit)
    twin = corrected.parametric()
    folded, param = ModelFunctions(corrected), ModelFunctions(twin)
    rng = np.random.default_rng(2)
    x, u, w = rng.normal(size=(50, 2)), rng.normal(size=(50, 1)), rng.normal(size=(50, 2)) * 1e-3
    theta = np.repeat(twin.shared_values[None, :], 50, axis=0)
    np.testing.assert_allclose(param.f_batch(x, u, np.hstack([w, theta])), folded.f_batch(x, u, w), rtol=0, atol=1e-14)
    np.testing.assert_allclose(folded.f_batch(x, u, w) - fns.f_batch(x, u, w), fit.predict(x, u), atol=1e-14)


def test_a_fit_made_before_the_choice_is_the_full_family(fns):
    fit = fit_residual_model(fns, _data(fns, _curved), seed=0)
    assert fit.family == "full"
    older = dataclasses.replace(fit)  # a fit read from an older report has no family field: the default
    assert ResidualFit.__dataclass_fields__["family"].default == "full" == older.family
    Z = (np.hstack([np.zeros((3, 2)), np.ones((3, 1))]) - np.asarray(fit.z_mean)) / np.asarray(fit.z_scale)
    assert _features(Z, np.asarray(fit.centres), fit.width).shape[1] == len(fit.coef)
    with pytest.raises(ValueError, match="family must be one of"):
        dataclasses.replace(fit, family="quadratic")
    assert FAMILIES == ("control-affine", "full")


def test_the_cstr_mpc_that_plans_with_its_correction_converges_at_every_step():
    # The mechanism of the CSTR's slow check: with bumps over [x, u] the corrected model's
    # economic plans cycled between bang-bang active sets (the SQP's filter accepted each
    # of two plans from the other), and 9 of 10 steps fell back to IPOPT.
    env = gym.make("gym_litmus/CSTR-v0")
    model = env.unwrapped.approx_model
    wrapper = LitmusWrapper(env, model)
    collect_trajectories(wrapper, model.task, 8, seed=np.random.SeedSequence(0), lockstep=True)
    data = Transitions.from_trajectories(wrapper.trajectories)
    fns = ModelFunctions(model)
    fit = fit_residual_model(fns, data, seed=np.random.SeedSequence(1))
    assert fit.family == "control-affine" and min(fit.cv_r2) > 0.9
    corrected = CorrectedModel(model, fit, model.task)
    mpc = MPC(corrected.parametric(), model.task, solver="compiled", jit=False)
    plant = ModelFunctions(corrected)
    x = data.x[len(data) // 2]  # a state the reactor dwells at
    for _ in range(60):
        u = mpc.solve(x)
        x = plant.step(x, u, np.zeros(3))
    stats = mpc.stats()
    assert stats.n_solves == 60 and stats.n_retried == 0 and stats.n_failed == 0


class _Reach(gym_litmus.Model):
    """A double integrator that reaches for a target carried in the state (constant in every episode)."""

    nx, nu, nw, dt = 3, 1, 3, 0.1
    disturbance_matrix = np.eye(3)

    def f(self, x, u, w):
        import casadi as ca

        return ca.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * u[0], x[2]) + w


def _reach_cost(x, u):
    return (x[0] - x[2]) ** 2 + 0.1 * x[1] ** 2 + 0.01 * u[0] ** 2


def test_a_state_the_data_never_varied_does_not_make_the_correction_ill_posed():
    # gymnasium's Reacher carries its target's velocity (always 0) in the state: standardised
    # by a spread of nothing, the features' derivatives along it were 1e12 and the corrected
    # MPC fell back to IPOPT at every step
    import casadi as ca

    model = _Reach()
    fns = ModelFunctions(model)
    rng = np.random.default_rng(0)
    n = 400
    x = np.c_[rng.uniform(-1, 1, size=(n, 2)), np.zeros(n)]
    u = rng.uniform(-1, 1, size=(n, 1))
    damping = np.c_[np.zeros(n), -0.05 * x[:, 1], np.zeros(n)]  # a forgotten damping on the velocity
    x_next = fns.f_batch(x, u, damping)
    data = Transitions(x=x, u=u, x_next=x_next, y_next=x_next, episode=np.repeat(np.arange(8), n // 8))
    fit = fit_residual_model(fns, data, seed=0)
    assert fit.z_scale[2] == 1.0 and fit.cv_r2[1] > 0.99
    # m_hat's derivative along the constant state is that of an ordinary input, not 1e12
    xs, us = ca.SX.sym("x", 3), ca.SX.sym("u", 1)
    jac = ca.Function("J", [xs, us], [ca.jacobian(fit.casadi(xs, us), xs)])
    J = np.asarray(jac([0.2, -0.3, 1e-13], [0.1]))
    assert np.abs(J).max() < 10.0
    task = gym_litmus.ControlTask(
        u_lb=(-1.0,), u_ub=(1.0,), x0_lb=(-0.5, -0.1, 0.0), x0_ub=(0.5, 0.1, 0.0),
        stage_cost=_reach_cost, horizon=15, n_steps=30,
    )  # fmt: skip
    corrected = CorrectedModel(model, fit, task)
    mpc = MPC(corrected.parametric(), task, solver="compiled", jit=False)
    plant = ModelFunctions(corrected)
    state = np.array([0.4, 0.0, 0.0])
    for _ in range(30):
        state = plant.step(state, mpc.solve(state), np.zeros(plant.nw))
    assert mpc.stats().n_retried == 0 and abs(state[0]) < 0.05  # every compiled step converged, and it reached
