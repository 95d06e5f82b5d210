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

For speed on large samples (1e6 rows x 9 columns in under 2 s on two cores) the copula
columns are sorted in parallel threads, the features are processed in cache-sized row
blocks, the SVD goes through a blocked QR (TSQR) of ``[1, F]`` that centres exactly,
and the two halves of the rows run in two threads with single-threaded BLAS.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from gym_litmus.errors import DimensionMismatchError, InvalidArgumentError, NoDataError, NonFiniteDataError
from gym_litmus.runtime.blas import blas_threads
from gym_litmus.type_aliases import Array

__all__ = ["rdc", "rdc_permutation_null", "RDCNull", "min_samples"]

T_ = TypeVar("T_")


def _as_2d(name: str, a: Array) -> Array:
    a = np.asarray(a, dtype=float)
    a = a.reshape(-1, 1) if a.ndim == 1 else a
    if a.ndim != 2:
        raise DimensionMismatchError(f"{name} must be 1-D or 2-D, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise NonFiniteDataError(f"{name} contains NaN or infinity")
    return a


def _copula_column(col: Array, out: Array, no_ties: Array) -> None:
    """``out`` = ranks / n of one column, ties averaged (as ``scipy.stats.rankdata`` / n).

    ``no_ties`` is ``arange(1, n + 1) / n``, the answer for distinct values, shared by columns.
    """
    n = col.shape[0]
    order = np.argsort(col)  # any order: ties are averaged below
    ordered = col[order]
    starts = np.flatnonzero(np.concatenate(([True], ordered[1:] != ordered[:-1])))
    if starts.size == n:  # no ties (continuous data)
        out[order] = no_ties
        return
    counts = np.diff(np.append(starts, n))
    out[order] = np.repeat((starts + (counts + 1) / 2.0) / n, counts)


def _copulas(*arrays: Array) -> list[Array]:
    """Empirical copula (ranks / n) of each column of each array (Fortran order: columns
    contiguous); on large data the columns are sorted in parallel threads (numpy's sort
    releases the GIL)."""
    n = arrays[0].shape[0]
    outs = [np.empty(a.shape, order="F") for a in arrays]
    no_ties = np.arange(1.0, n + 1.0) / n
    work = [(a[:, j], out[:, j]) for a, out in zip(arrays, outs, strict=True) for j in range(a.shape[1])]
    if n * len(work) < 200_000:
        for col, out in work:
            _copula_column(col, out, no_ties)
    else:
        with ThreadPoolExecutor(min(len(work), os.cpu_count() or 1)) as pool:
            list(pool.map(lambda job: _copula_column(np.ascontiguousarray(job[0]), job[1], no_ties), work))
    return outs


_BLOCK = 16_384  # rows per block: a block's features stay in cache through every step


def _sines(copula_rows: Array, projection: Array) -> Array:
    """``[1, sin([copula, 1] @ projection)]`` for a block of rows (the ones column first)."""
    d = copula_rows.shape[1]
    out = np.empty((copula_rows.shape[0], projection.shape[1] + 1))
    out[:, 0] = 1.0
    np.matmul(copula_rows, projection[:d], out=out[:, 1:])
    out[:, 1:] += projection[d]
    np.sin(out[:, 1:], out=out[:, 1:])
    return out


def _in_two_threads(fn: Callable[..., T_], n: int, *args: Any) -> list[T_]:
    """``fn(*args, start, stop)`` on the first and second half of the rows, in two threads on
    large data (numpy releases the GIL; BLAS single-threaded meanwhile), results in row order."""
    half = (n // 2 // _BLOCK) * _BLOCK
    if half == 0 or (os.cpu_count() or 1) < 2:
        return [fn(*args, 0, n)]
    with blas_threads(1), ThreadPoolExecutor(2) as pool:
        parts = [pool.submit(fn, *args, 0, half), pool.submit(fn, *args, half, n)]
        return [p.result() for p in parts]


def _sine_rows(copula: Array, projection: Array, out: Array, start: int, stop: int) -> None:
    for i in range(start, stop, _BLOCK):
        j = min(i + _BLOCK, stop)
        out[i:j] = _sines(copula[i:j], projection)


def _features(copula: Array, projection: Array) -> Array:
    """``[1, F]``: the ones column and the random sine features, computed block by block."""
    out = np.empty((copula.shape[0], projection.shape[1] + 1))
    _in_two_threads(_sine_rows, copula.shape[0], copula, projection, out)
    return out


def _r_blocks(features: Array, start: int, stop: int) -> tuple[list[Array], Array]:
    """R factors of ``[1, F]`` per block of rows, and the column sums of ``F``."""
    blocks, sums = [], np.zeros(features.shape[1] - 1)
    for i in range(start, stop, _BLOCK):
        f = features[i : min(i + _BLOCK, stop)]
        blocks.append(np.linalg.qr(f, mode="r"))
        sums += f[:, 1:].sum(axis=0)
    return blocks, sums


def _transform(features: Array, rank_tol: float) -> tuple[Array, Array]:
    """``T`` and the mean ``m`` such that ``(F - m) T`` is an orthonormal basis of the centred features.

    Rank-revealing: directions with a singular value below ``rank_tol`` times the norm of
    the uncentred features are dropped (so a constant variable, whose centred features
    are pure round-off, yields an empty basis). The first Householder step of the QR of
    ``[1, F]`` projects the ones column out, so ``R[1:, 1:]`` is the R factor of the
    centred F exactly, and its column norms give the norm of F itself.
    """
    n, k = features.shape[0], features.shape[1] - 1
    parts = _in_two_threads(_r_blocks, n, features)
    blocks = [b for part, _ in parts for b in part]
    mean = sum((s for _, s in parts), np.zeros(k)) / n
    r = blocks[0] if len(blocks) == 1 else np.linalg.qr(np.vstack(blocks), mode="r")  # TSQR
    ref = float(np.linalg.norm(r[:, 1:]))
    if ref == 0.0:
        return np.zeros((k, 0)), mean
    # F_c = Q R_c and R_c = P S V', so the left singular vectors of F_c are F_c V / S.
    _, sv, vt = np.linalg.svd(r[1:, 1:])
    keep = sv > rank_tol * ref
    return vt[keep].T / sv[keep], mean


def _basis_rows(features: Array, mean: Array, T: Array, start: int, stop: int) -> Array:
    return (features[start:stop, 1:] - mean) @ T


def _basis(features: Array, mean: Array, T: Array) -> Array:
    """The orthonormal basis ``(F - m) T`` as an array (for the permutation null)."""
    n = features.shape[0]
    out = np.empty((n, T.shape[1]))
    for i in range(0, n, _BLOCK):
        out[i : i + _BLOCK] = _basis_rows(features, mean, T, i, min(i + _BLOCK, n))
    return out


def _basis_cross(fx: Array, mx: Array, Tx: Array, fy: Array, my: Array, Ty: Array, start: int, stop: int) -> Array:
    """``Ux' Uy`` over rows ``start:stop``, block by block, without storing either basis.

    The bases are formed explicitly rather than as ``Tx' (Fx_c' Fy_c) Ty``: that Gram-type
    product squares the conditioning, and the near-collinear directions the rank-revealing
    cut keeps (singular values down to ``rank_tol``) turn its round-off into nonsense.
    """
    acc = np.zeros((Tx.shape[1], Ty.shape[1]))
    for i in range(start, stop, _BLOCK):
        j = min(i + _BLOCK, stop)
        acc += _basis_rows(fx, mx, Tx, i, j).T @ _basis_rows(fy, my, Ty, i, j)
    return acc


def _projections(x: Array, y: Array, rng: np.random.Generator, k: int, s: float) -> tuple[Array, Array]:
    px = rng.standard_normal((x.shape[1] + 1, k)) * (s / (x.shape[1] + 1))
    py = rng.standard_normal((y.shape[1] + 1, k)) * (s / (y.shape[1] + 1))
    return px, py


def min_samples(k: int) -> int:
    """Fewest samples :func:`rdc` accepts with ``k`` features: twice the ``k + 1`` columns per side."""
    return 2 * (int(k) + 1)


def _check(x: Array, y: Array, k: int, s: float) -> tuple[Array, Array]:
    x, y = _as_2d("x", x), _as_2d("y", y)
    if x.shape[0] != y.shape[0]:
        raise DimensionMismatchError(f"x and y need the same number of rows, got {x.shape[0]} and {y.shape[0]}")
    if isinstance(k, bool) or not (isinstance(k, (int, np.integer)) and k >= 1):
        raise InvalidArgumentError(f"k must be an int >= 1, got {k!r}")
    if x.shape[0] < min_samples(k):
        # with fewer rows than features the canonical correlation is 1 by construction
        raise NoDataError(
            f"RDC with k = {k} random features needs at least {min_samples(k)} samples (2 (k + 1)), got {x.shape[0]}"
        )
    if not (np.isfinite(s) and s > 0):
        raise InvalidArgumentError(f"s must be positive, got {s!r}")
    return x, y


def _prepare(x: Array, y: Array, seed: int | np.random.SeedSequence | None, k: int, s: float) -> tuple[Array, Array]:
    """The features ``[1, F]`` of x and of y (projections drawn x first, then y)."""
    px, py = _projections(x, y, np.random.default_rng(seed), k, s)
    cx, cy = _copulas(x, y)
    return _features(cx, px), _features(cy, py)


def _top_singular_value(M: Array) -> float:
    if M.size == 0:
        return 0.0  # a constant variable carries no dependence
    return float(min(1.0, np.linalg.svd(M, compute_uv=False)[0]))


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
    fx, fy = _prepare(x, y, seed, k, s)
    (Tx, mx), (Ty, my) = _transform(fx, rank_tol), _transform(fy, rank_tol)
    parts = _in_two_threads(_basis_cross, fx.shape[0], fx, mx, Tx, fy, my, Ty)
    return _top_singular_value(sum(parts[1:], parts[0]))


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
    fx, fy = _prepare(x, y, feature_seed, k, s)
    (Tx, mx), (Ty, my) = _transform(fx, rank_tol), _transform(fy, rank_tol)
    Ux, Uy = _basis(fx, mx, Tx), _basis(fy, my, Ty)
    rho = _top_singular_value(Ux.T @ Uy)
    prng = np.random.default_rng(perm_seed)
    null = np.array([_top_singular_value(Ux[prng.permutation(x.shape[0])].T @ Uy) for _ in range(n_permutations)])
    p = (1 + int(np.sum(null >= rho))) / (1 + n_permutations)
    return RDCNull(rho, float(null.mean()), float(np.quantile(null, 0.95)), p, int(n_permutations))
