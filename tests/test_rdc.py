import numpy as np
import pytest

from gym_litmus import DimensionMismatchError, NonFiniteDataError, rdc, rdc_permutation_null


def test_rdc_lies_in_unit_interval():
    rng = np.random.default_rng(0)
    for i in range(10):
        x = rng.normal(size=(500, 3))
        y = rng.normal(size=(500, 2)) + (i / 10) * x[:, :2]
        assert 0.0 <= rdc(x, y, seed=i) <= 1.0


def test_rdc_is_invariant_to_monotone_transforms():
    rng = np.random.default_rng(1)
    x = rng.normal(size=2000)
    y = np.sin(2 * x) + 0.3 * rng.normal(size=2000)
    base = rdc(x, y, seed=3)
    assert rdc(np.exp(x), y**3, seed=3) == pytest.approx(base, abs=1e-12)
    assert rdc(5 * x - 2, np.arctan(y), seed=3) == pytest.approx(base, abs=1e-12)


def test_rdc_is_near_one_for_a_deterministic_nonlinear_function():
    x = np.random.default_rng(2).uniform(-np.pi, np.pi, 2000)
    assert rdc(x, np.sin(x)) > 0.95
    assert rdc(x, x**2) > 0.95


def test_rdc_of_independent_data_stays_near_its_null():
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(3000, 4)), rng.uniform(size=(3000, 2))
    res = rdc_permutation_null(y, x, n_permutations=30, seed=4)
    assert abs(res.rho - res.null_mean) < 0.05
    assert res.p_value > 0.01
    # finite-sample bias: the null sits clearly above 0 and shrinks with n
    small = rdc_permutation_null(y[:500], x[:500], seed=4).null_mean
    assert small > res.null_mean > 0.0


def test_rdc_null_separates_dependent_data():
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, size=(3000, 2))
    y = np.cos(3 * x[:, 0]) + 0.1 * rng.normal(size=3000)
    res = rdc_permutation_null(y, x, seed=0)
    assert res.rho - res.null_mean > 0.5
    assert res.p_value == pytest.approx(1 / 21)


def test_rdc_of_a_constant_is_zero():
    x = np.random.default_rng(6).normal(size=100)
    assert rdc(x, np.full(100, 3.0)) == 0.0


def test_rdc_is_reproducible_from_its_seed():
    rng = np.random.default_rng(7)
    x, y = rng.normal(size=400), rng.normal(size=400)
    assert rdc(x, y, seed=11) == rdc(x, y, seed=11)


def test_rdc_rejects_bad_input():
    with pytest.raises(NonFiniteDataError, match="x"):
        rdc(np.array([1.0, np.nan, 2.0]), np.arange(3.0))
    with pytest.raises(DimensionMismatchError, match="rows"):
        rdc(np.arange(4.0), np.arange(5.0))
