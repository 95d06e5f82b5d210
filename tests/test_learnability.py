import numpy as np
from conftest import make_transitions

from gym_litmus import Transitions, learnability


def with_residual(fns, r, seed=12345):
    """Transitions whose output residual is exactly ``r`` (n, 2), up to round-off."""
    base = make_transitions(fns, np.zeros_like(r), seed=seed)
    x_next = base.x_next + r
    return Transitions(base.x, base.u, x_next, x_next.copy(), base.episode)


def test_independent_noise_is_not_learnable(fns):
    rng = np.random.default_rng(0)
    data = with_residual(fns, rng.uniform(-0.002, 0.002, size=(4000, 2)))
    res = learnability(fns, data, seed=1)
    assert [c.kind for c in res.columns] == ["random", "random"]
    assert res.rho > 0.0  # (a) finite-sample bias: RDC of independent data is not 0 ...
    assert abs(res.rho - res.rho_null) < 0.05  # ... but it sits on its null
    assert not res.dependent and not res.bias_detected and not res.learnable


def test_state_dependent_residual_is_learnable(fns):
    rng = np.random.default_rng(1)
    data = with_residual(fns, np.zeros((3000, 2)))
    r = np.column_stack([np.zeros(3000), 0.01 * np.sin(3 * data.x[:, 0]) + 0.001 * rng.normal(size=3000)])
    data = with_residual(fns, r)
    res = learnability(fns, data, seed=2)
    assert res.dependent and res.learnable and res.rho - res.rho_null > 0.5
    assert res.columns[0].kind == "zero"


def test_round_off_noise_is_recognised_and_a_constant_bias_is_learnable(fns):
    n = 3000
    rng = np.random.default_rng(2)
    # a constant bias of 0.005 on the second state, plus round-off-sized jitter on both
    r = np.column_stack([1e-17 * rng.normal(size=n), 0.005 + 1e-17 * rng.normal(size=n)])
    data = with_residual(fns, r)
    res = learnability(fns, data, seed=3)
    assert [c.kind for c in res.columns] == ["zero", "constant"]
    assert res.naive_rho > 0.3  # (b) ranking round-off gives a spurious dependence ...
    assert res.rho == 0.0  # ... which is kept out of rho
    assert res.bias_detected and res.learnable  # (c) the constant bias counts as learnable
    assert res.columns[1].mean == np.float64(res.columns[1].mean) and abs(res.columns[1].mean - 0.005) < 1e-12


def test_a_significant_mean_in_noise_is_a_bias(fns):
    rng = np.random.default_rng(3)
    r = np.column_stack([rng.uniform(-0.002, 0.002, 4000), 0.001 + rng.uniform(-0.002, 0.002, 4000)])
    res = learnability(fns, with_residual(fns, r), seed=4)
    assert not res.columns[0].biased and res.columns[1].biased
    assert res.columns[1].t_stat > 5 and res.learnable
