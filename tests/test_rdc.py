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


def _reference_rdc(x, y, seed=0, k=20, s=1 / 6, rank_tol=1e-10):
    """The definition written plainly on whole arrays: scipy ranks, full features, full SVDs."""
    from scipy.stats import rankdata

    rng = np.random.default_rng(seed)
    bases = []
    projections = [rng.standard_normal((a.shape[1] + 1, k)) * (s / (a.shape[1] + 1)) for a in (x, y)]
    for a, p in zip((x, y), projections, strict=True):
        c = np.column_stack([rankdata(a, axis=0) / a.shape[0], np.ones(a.shape[0])])
        f = np.sin(c @ p)
        ref = np.linalg.norm(f)
        f = f - f.mean(axis=0)
        u, sv, _ = np.linalg.svd(f, full_matrices=False)
        bases.append(u[:, sv > rank_tol * ref])
    return np.linalg.svd(bases[0].T @ bases[1], compute_uv=False)[0]


@pytest.mark.parametrize("n", [300, 70_000])  # one block; several blocks in two threads
def test_streaming_rdc_equals_the_plain_definition(n):
    rng = np.random.default_rng(8)
    x = rng.normal(size=(n, 3))
    y = np.column_stack([np.tanh(x[:, 0]) + 0.5 * rng.normal(size=n), rng.integers(0, 5, size=n)])  # ties too
    # not to round-off: the near-collinear directions kept (down to rank_tol) amplify it to ~1e-9
    assert rdc(x, y, seed=2) == pytest.approx(_reference_rdc(x, y, seed=2), abs=1e-7)


def test_blas_threads_restores_the_count():
    from gym_litmus.runtime.blas import _FOUND, blas_threads

    with blas_threads(1) as controlled:
        pass
    if not controlled:
        pytest.skip("numpy's BLAS is not an OpenBLAS we can reach")
    get, _ = _FOUND[0]
    before = get()
    with blas_threads(1):
        assert get() == 1
    assert get() == before
