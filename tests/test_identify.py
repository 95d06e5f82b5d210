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


def _highs_box(w: np.ndarray, center: str) -> tuple[np.ndarray, np.ndarray]:
    """The smallest box as the paper states it, a linear program, solved by HiGHS."""
    import scipy.optimize
    import scipy.sparse as sp

    n, nw = w.shape
    rows, cols, ones = np.arange(n * nw), np.tile(np.arange(nw), n), np.ones(n * nw)
    if center == "identified":  # variables [lo, hi]: min sum(hi - lo) s.t. lo_j <= w_kj <= hi_j
        A = sp.vstack(
            [
                sp.csr_matrix((ones, (rows, cols)), shape=(n * nw, 2 * nw)),
                sp.csr_matrix((-ones, (rows, cols + nw)), shape=(n * nw, 2 * nw)),
            ]
        )
        b, c, bounds = (
            np.concatenate([w.ravel(), -w.ravel()]),
            np.r_[-np.ones(nw), np.ones(nw)],
            [(None, None)] * 2 * nw,
        )
    else:  # variables a >= 0: min sum(a) s.t. -a_j <= w_kj <= a_j
        A = sp.vstack([sp.csr_matrix((-ones, (rows, cols)), shape=(n * nw, nw))] * 2)
        b, c, bounds = np.concatenate([-w.ravel(), w.ravel()]), np.ones(nw), [(0, None)] * nw
    tol = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}
    res = scipy.optimize.linprog(c, A_ub=A, b_ub=b, bounds=bounds, method="highs", options=tol)
    assert res.status == 0
    return (res.x[:nw], res.x[nw:]) if center == "identified" else (-res.x, res.x)


@pytest.mark.parametrize("center", ["identified", "zero"])
def test_W_is_the_solution_of_the_papers_linear_program_bit_for_bit(fns, center):
    rng = np.random.default_rng(5)
    for _ in range(10):
        n = int(rng.integers(20, 3000))
        scale, offset = 10.0 ** rng.uniform(-8, 1, size=2), rng.normal(size=2) * 10.0 ** rng.uniform(-6, 0, size=2)
        w = rng.normal(size=(n, 2)) * scale + offset
        data = make_transitions(fns, w)
        ident = identify_disturbance_set(fns, data, center=center)
        residual = data.x_next - fns.f_batch(data.x, data.u, np.zeros_like(w))
        lo, hi = _highs_box(residual, center)
        assert np.array_equal(ident.W.lower, lo) and np.array_equal(ident.W.upper, hi)


class LogW(Model):
    """``w`` enters through a logarithm: a step below ``x - 1`` has no real ``w``."""

    nx, nu, nw, dt = 1, 1, 1, 0.1

    def f(self, x, u, w):
        return x + ca.log(1 + w) + 0.1 * u


def test_a_transition_no_finite_disturbance_explains_is_a_conformance_error():
    fns = ModelFunctions(LogW())
    assert fns.disturbance_matrix is None  # the per-sample least squares
    x = np.linspace(0.0, 1.0, 50)[:, None]
    u = np.zeros((50, 1))
    x_next = x + 0.01
    x_next[7] = x[7] - 2.0  # log(1 + w) = -2 has a solution, but Gauss-Newton's first step lands at log(-1)
    data = Transitions(x=x, u=u, x_next=x_next, y_next=x_next.copy(), episode=np.zeros(50, int))
    with pytest.raises(ConformanceError, match="explains 1 of 50 transitions .* transition 7"):
        identify_disturbance_set(fns, data)
