"""The randomized dependence coefficient (Lopez-Paz, Hennig and Schoelkopf, 2013).

RDC(X, Y): map each column to its empirical copula (ranks with average ties, over n),
append a ones column, project onto ``k`` random Gaussian directions scaled by
``s / (d + 1)`` as in the authors' reference code, take sines, and return the largest
canonical correlation between the two feature sets. The canonical correlations are
the singular values of ``Ux' Uy``, where ``Ux`` and ``Uy`` are orthonormal bases of the
centred features from a rank-revealing SVD (directions with a singular value below
``rank_tol`` times the norm of the uncentred features are dropped, so collinear features cannot fake
correlation).

The estimator is biased upward on finite samples, roughly ``2 sqrt(k / n)`` under
independence; :func:`rdc_permutation_null` measures that bias on the data at hand.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from gym_litmus.errors import DimensionMismatchError, InvalidArgumentError, NonFiniteDataError
from gym_litmus.type_aliases import Array

__all__ = ["rdc", "rdc_permutation_null", "RDCNull"]


def _as_2d(name: str, a: Array) -> Array:
    a = np.asarray(a, dtype=float)
    a = a.reshape(-1, 1) if a.ndim == 1 else a
    if a.ndim != 2:
        raise DimensionMismatchError(f"{name} must be 1-D or 2-D, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise NonFiniteDataError(f"{name} contains NaN or infinity")
    return a


def _average_ranks(col: Array) -> Array:
    """Ranks 1..n of one column, ties averaged (as ``scipy.stats.rankdata(method="average")``)."""
    n = col.shape[0]
    order = np.argsort(col)  # any order: ties are averaged below
    ordered = col[order]
    starts = np.flatnonzero(np.concatenate(([True], ordered[1:] != ordered[:-1])))
    counts = np.diff(np.append(starts, n))
    ranks = np.empty(n)
    ranks[order] = np.repeat(starts + (counts + 1) / 2.0, counts)
    return ranks


def _copula(a: Array) -> Array:
    """Empirical copula (ranks / n) of each column; columns are sorted in parallel threads."""
    n, d = a.shape
    if n * d < 200_000:
        cols = [_average_ranks(a[:, j]) for j in range(d)]
    else:  # numpy's sort releases the GIL
        with ThreadPoolExecutor(min(d, os.cpu_count() or 1)) as pool:
            cols = list(pool.map(_average_ranks, (np.ascontiguousarray(a[:, j]) for j in range(d))))
    return np.column_stack(cols) / n


def _r_factor(a: Array, block: int = 32_768) -> Array:
    """R of a tall matrix's QR, block by block (TSQR): cache-friendly, same R up to signs."""
    if a.shape[0] <= block:
        return np.linalg.qr(a, mode="r")
    stacked = np.vstack([np.linalg.qr(a[i : i + block], mode="r") for i in range(0, a.shape[0], block)])
    return np.linalg.qr(stacked, mode="r")


def _basis(a: Array, rng: np.random.Generator, k: int, s: float, rank_tol: float) -> Array:
    """Orthonormal basis of the centred random sine features of the copula of ``a``."""
    n, d = a.shape
    copula = np.empty((n, d + 1))
    copula[:, :d] = _copula(a)
    copula[:, d] = 1.0
    features = np.sin(copula @ (rng.standard_normal((d + 1, k)) * (s / (d + 1))))
    # The cut-off is relative to the uncentred features, so a constant variable (whose
    # centred features are pure round-off) yields an empty basis, not noise.
    ref = float(np.sqrt(np.sum(features**2)))
    features -= features.mean(axis=0)
    if ref == 0.0:
        return np.zeros((n, 0))
    # SVD through the R factor: F = Q R, R = P S V', so the left singular vectors are F V / S.
    _, sv, vt = np.linalg.svd(_r_factor(features))
    keep = sv > rank_tol * ref
    return features @ (vt[keep].T / sv[keep])


def _check(x: Array, y: Array, k: int, s: float) -> tuple[Array, Array]:
    x, y = _as_2d("x", x), _as_2d("y", y)
    if x.shape[0] != y.shape[0]:
        raise DimensionMismatchError(f"x and y need the same number of rows, got {x.shape[0]} and {y.shape[0]}")
    if x.shape[0] < 2:
        raise InvalidArgumentError(f"RDC needs at least 2 samples, got {x.shape[0]}")
    if not (isinstance(k, (int, np.integer)) and k >= 1):
        raise InvalidArgumentError(f"k must be an int >= 1, got {k!r}")
    if not (np.isfinite(s) and s > 0):
        raise InvalidArgumentError(f"s must be positive, got {s!r}")
    return x, y


def _top_canonical_correlation(Ux: Array, Uy: Array) -> float:
    if Ux.shape[1] == 0 or Uy.shape[1] == 0:
        return 0.0  # a constant variable carries no dependence
    return float(min(1.0, np.linalg.svd(Ux.T @ Uy, compute_uv=False)[0]))


def rdc(
    x: Array,
    y: Array,
    *,
    k: int = 20,
    s: float = 1 / 6,
    seed: int | np.random.SeedSequence | None = 0,
    rank_tol: float = 1e-10,
) -> float:
    """Randomized dependence coefficient between the rows of ``x`` and ``y``, in [0, 1].

    Args:
        x: Samples, shape ``(n,)`` or ``(n, dx)``.
        y: Samples, shape ``(n,)`` or ``(n, dy)``.
        k: Random features per variable.
        s: Scale of the random projections.
        seed: Seed of the random projections.
        rank_tol: Relative singular-value cut-off of the rank-revealing SVD.
    """
    x, y = _check(x, y, k, s)
    rng = np.random.default_rng(seed)
    return _top_canonical_correlation(_basis(x, rng, k, s, rank_tol), _basis(y, rng, k, s, rank_tol))


@dataclass(frozen=True)
class RDCNull:
    """RDC of the data next to its permutation null.

    Attributes:
        rho: RDC of the data.
        null_mean: Mean RDC after shuffling the rows of ``x`` (dependence destroyed).
        null_q95: 95th percentile of the permuted RDCs.
        p_value: ``(1 + #{null >= rho}) / (1 + n_permutations)``.
        n_permutations: Shuffles used.
    """

    rho: float
    null_mean: float
    null_q95: float
    p_value: float
    n_permutations: int


def rdc_permutation_null(
    x: Array,
    y: Array,
    *,
    n_permutations: int = 20,
    k: int = 20,
    s: float = 1 / 6,
    seed: int | np.random.SeedSequence | None = 0,
    rank_tol: float = 1e-10,
) -> RDCNull:
    """RDC of ``(x, y)`` and of ``n_permutations`` row shuffles of ``x``.

    The same random features serve the data and the shuffles, so the difference is due
    to the dependence alone. Shuffling rows permutes the orthonormal basis of ``x``'s
    features, so each shuffle costs one small matrix product, not a new SVD.
    """
    x, y = _check(x, y, k, s)
    if not (isinstance(n_permutations, (int, np.integer)) and n_permutations >= 1):
        raise InvalidArgumentError(f"n_permutations must be an int >= 1, got {n_permutations!r}")
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    feature_seed, perm_seed = ss.spawn(2)
    rng = np.random.default_rng(feature_seed)
    Ux, Uy = _basis(x, rng, k, s, rank_tol), _basis(y, rng, k, s, rank_tol)
    rho = _top_canonical_correlation(Ux, Uy)
    prng = np.random.default_rng(perm_seed)
    null = np.array([_top_canonical_correlation(Ux[prng.permutation(x.shape[0])], Uy) for _ in range(n_permutations)])
    p = (1 + int(np.sum(null >= rho))) / (1 + n_permutations)
    return RDCNull(rho, float(null.mean()), float(np.quantile(null, 0.95)), p, int(n_permutations))
