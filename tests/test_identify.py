import casadi as ca
import numpy as np
import pytest
from conftest import make_transitions

from gym_litmus import (
    ConformanceError,
    DisturbanceSet,
    Model,
    ModelFunctions,
    NoDataError,
    Transitions,
    identify_disturbance_set,
)


@pytest.mark.parametrize("center", ["identified", "zero"])
def test_W_contains_every_residual_and_equals_the_closed_form(fns, center):
    rng = np.random.default_rng(0)
    w = np.column_stack([rng.uniform(-0.02, 0.05, 500), rng.uniform(0.01, 0.03, 500)])
    data = make_transitions(fns, w)
    ident = identify_disturbance_set(fns, data, center=center)
    residual = data.x_next - fns.f_batch(data.x, data.u, np.zeros_like(w))
    assert ident.W.contains(residual, margin=1e-9).all()
    if center == "identified":
        lo, hi = residual.min(axis=0), residual.max(axis=0)
    else:
        hi = np.abs(residual).max(axis=0)
        lo = -hi
    np.testing.assert_allclose(ident.W.lower, lo, atol=1e-12)
    np.testing.assert_allclose(ident.W.upper, hi, atol=1e-12)
    assert ident.max_violation <= 1e-9
    assert ident.n_transitions == 500


def test_W_centre_choice_matters_for_a_constant_disturbance(fns):
    w = np.tile([0.0, 0.005], (200, 1))
    data = make_transitions(fns, w)
    identified = identify_disturbance_set(fns, data).W
    zero = identify_disturbance_set(fns, data, center="zero").W
    np.testing.assert_allclose(identified.lower, [0.0, 0.005], atol=1e-12)
    np.testing.assert_allclose(identified.upper, [0.0, 0.005], atol=1e-12)
    np.testing.assert_allclose(zero.lower, [0.0, -0.005], atol=1e-12)


class NonlinearW(Model):
    """The disturbance enters through exp: no disturbance matrix, per-sample least squares."""

    nx, nu, nw, dt = 2, 1, 2, 0.1

    def f(self, x, u, w):
        return ca.vertcat(x[0] + 0.1 * x[1] + ca.exp(w[0]) - 1, x[1] + 0.1 * u[0] + w[1] + w[1] ** 3)


def test_nonlinear_disturbances_are_recovered_by_least_squares():
    fns = ModelFunctions(NonlinearW())
    assert fns.disturbance_matrix is None
    rng = np.random.default_rng(1)
    w = rng.uniform(-0.3, 0.2, size=(300, 2))
    data = make_transitions(fns, w)
    ident = identify_disturbance_set(fns, data)
    np.testing.assert_allclose(ident.W.lower, w.min(axis=0), atol=1e-9)
    np.testing.assert_allclose(ident.W.upper, w.max(axis=0), atol=1e-9)
    assert ident.max_reconstruction_error < 1e-10


class OnlyFirstStateDisturbed(Model):
    nx, nu, nw, dt = 2, 1, 1, 0.1
    disturbance_matrix = np.array([[1.0], [0.0]])

    def f(self, x, u, w):
        return ca.vertcat(x[0] + w[0], x[1] + u[0])


def test_a_residual_the_disturbance_cannot_reach_is_a_conformance_error():
    fns = ModelFunctions(OnlyFirstStateDisturbed())
    data = make_transitions(fns, np.zeros((50, 1)))
    bad = Transitions(data.x, data.u, data.x_next + [0.0, 0.01], data.y_next, data.episode)
    with pytest.raises(ConformanceError, match="cannot reproduce"):
        identify_disturbance_set(fns, bad)


def test_no_data_is_a_typed_error():
    with pytest.raises(NoDataError, match="no transition"):
        Transitions.from_trajectories([])


def test_disturbance_set_validates_and_samples_inside():
    with pytest.raises(ValueError, match="lower <= upper"):
        DisturbanceSet((1.0,), (0.0,))
    W = DisturbanceSet((-1.0, 2.0), (1.0, 2.0))
    samples = W.sample(np.random.default_rng(0), 1000)
    assert W.contains(samples).all()
    assert np.all(samples[:, 1] == 2.0)
