"""Reachset-conformant identification of an interval disturbance set W.

Each measured transition ``(x_k, u_k, x_{k+1})`` is explained by a disturbance
``w_k`` with ``f(x_k, u_k, w_k) = x_{k+1}``: by the pseudo-inverse of ``E`` for an
additive disturbance, by a per-sample Gauss-Newton least squares otherwise. W is the
smallest box containing every ``w_k``, so every measured trajectory lies in the
model's one-step reachable set. The paper states it as a linear program; for a box
its objective and constraints separate by component, so its one optimum is the
componentwise min and max, computed as such (the tests hold it to HiGHS's solution of
the LP, bit for bit, which took 0.15 s for 10,000 transitions).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gym_litmus.data.trajectory import Transitions
from gym_litmus.errors import ConformanceError, IdentificationError, InvalidArgumentError
from gym_litmus.model.approx import ModelFunctions
from gym_litmus.model.disturbance import DisturbanceSet
from gym_litmus.type_aliases import Array, WCenter

__all__ = [
    "BoxConcentration",
    "Identification",
    "identify_disturbance_set",
    "disturbances_from_transitions",
]

#: Containment is verified with this margin, relative to max(1, max |w|).
CONTAINMENT_MARGIN = 1e-9
#: Largest acceptable reconstruction error, relative to max(1, max |x_next|).
CONFORMANCE_TOL = 1e-8


@dataclass(frozen=True)
class Identification:
    """Result of :func:`identify_disturbance_set`.

    Attributes:
        W: The identified box.
        center: ``"identified"`` or ``"zero"``.
        n_transitions: Transitions used.
        max_violation: Largest distance by which some ``w_k`` lies outside W (0 when all
            are inside); verified to be within the containment margin.
        max_reconstruction_error: ``max |f(x_k, u_k, w_k) - x_{k+1}|`` over all k.
        concentration: How few transitions decide W (:class:`BoxConcentration`).
        quantile: Fraction trimmed from each tail of every component (0: the smallest
            box containing every sample, the paper's W).
        conformance: Fraction of transitions whose ``w_k`` lies in W (1 for
            ``quantile=0``).
        samples: The identified ``w_k`` themselves, ``(n, nw)`` (for resampling them,
            :mod:`gym_litmus.model.sampling`).
    """

    W: DisturbanceSet
    center: WCenter
    n_transitions: int
    max_violation: float
    max_reconstruction_error: float
    concentration: BoxConcentration | None = None
    quantile: float = 0.0
    conformance: float = 1.0
    samples: Array | None = field(default=None, repr=False, compare=False)


#: Tail fraction of the reference box that :class:`BoxConcentration` compares W with.
TAIL_FRACTION = 0.001


@dataclass(frozen=True)
class BoxConcentration:
    """How much of the box around the identified disturbances a few transitions decide.

    Attributes:
        n_at_lower: Per component, transitions within 1 % of the box's width of the
            smallest box's lower bound.
        n_at_upper: The same at the upper bound.
        tail_widening: Per component, the smallest box's width over the width of the
            box between the 0.1 % and 99.9 % quantiles: 1 for a uniform disturbance,
            about 1.3 for a Gaussian one on 10,000 samples, large where a few outliers
            (a wall hit, a saturation) set the box.
        std: Per component, the standard deviation of the identified ``w_k``.
    """

    n_at_lower: tuple[int, ...]
    n_at_upper: tuple[int, ...]
    tail_widening: tuple[float, ...]
    std: tuple[float, ...] = ()

    @classmethod
    def of(cls, w: Array) -> BoxConcentration:
        lo, hi = w.min(axis=0), w.max(axis=0)
        band = 0.01 * (hi - lo)
        q_lo, q_hi = np.quantile(w, [TAIL_FRACTION, 1 - TAIL_FRACTION], axis=0)
        inner = q_hi - q_lo
        # a box no wider than round-off (a constant disturbance) is not "set by outliers"
        negligible = (hi - lo) <= 1e-9 * np.maximum(1.0, np.max(np.abs(w), axis=0))
        with np.errstate(divide="ignore", invalid="ignore"):
            widening = np.where(negligible, 1.0, np.where(inner > 0, (hi - lo) / inner, np.inf))
        return cls(
            tuple(int(v) for v in np.sum(w <= lo + band, axis=0)),
            tuple(int(v) for v in np.sum(w >= hi - band, axis=0)),
            tuple(float(v) for v in widening),
            tuple(float(v) for v in w.std(axis=0)),
        )


def disturbances_from_transitions(fns: ModelFunctions, data: Transitions, gn_iters: int = 20) -> tuple[Array, float]:
    """The disturbance ``w_k`` that explains each transition, and the worst reconstruction error."""
    n = len(data)
    zeros = np.zeros((n, fns.nw))
    residual = fns.difference(data.x_next, fns.f_batch(data.x, data.u, zeros))
    if fns.disturbance_matrix is not None:
        w = residual @ np.linalg.pinv(fns.disturbance_matrix).T
    else:
        # Per-sample Gauss-Newton on ||f(x, u, w) - x_next||^2, batched through CasADi maps.
        w = zeros.copy()
        jac = fns.jac_f_w.map(n)
        for _ in range(gn_iters):
            r = fns.difference(fns.f_batch(data.x, data.u, w), data.x_next)
            J = np.asarray(jac(data.x.T, data.u.T, w.T)).reshape(fns.nx, n, fns.nw).transpose(1, 0, 2)
            # a row where f or its Jacobian is not finite gets no step and stays non-finite
            # (identify_disturbance_set refuses it, naming it; lstsq would raise LinAlgError)
            ok = np.isfinite(J).all(axis=(1, 2)) & np.isfinite(r).all(axis=1) & np.isfinite(w).all(axis=1)
            step = np.full_like(w, np.nan)
            for i in np.flatnonzero(ok):
                step[i] = np.linalg.lstsq(J[i], r[i], rcond=None)[0]
            w = w - step
            if not ok.any() or np.max(np.abs(step[ok])) <= 1e-14 * max(1.0, float(np.max(np.abs(w[ok])))):
                break
    err = np.abs(fns.difference(fns.f_batch(data.x, data.u, w), data.x_next))
    return w, float(err.max())


def _violation(W: DisturbanceSet, w: Array) -> float:
    """Largest distance by which a row of ``w`` lies outside ``W`` (0 when all are inside)."""
    return float(np.max(np.maximum(np.asarray(W.lower) - w, w - np.asarray(W.upper)).clip(min=0.0)))


def _smallest_box(w: Array, center: WCenter) -> tuple[Array, Array]:
    """Smallest box containing every row of ``w`` (centred at 0 for ``center="zero"``).

    The LP ``min sum(hi - lo) s.t. lo_j <= w_kj <= hi_j`` (or ``min sum(a)`` s.t.
    ``|w_kj| <= a_j``) separates by component, and each component's optimum is the
    extreme sample: the componentwise min and max.
    """
    if center == "identified":
        return w.min(axis=0), w.max(axis=0)
    a = np.abs(w).max(axis=0)
    return -a, a.copy()


def identify_disturbance_set(
    fns: ModelFunctions,
    data: Transitions,
    *,
    center: WCenter = "identified",
    conformance_tol: float = CONFORMANCE_TOL,
    quantile: float = 0.0,
) -> Identification:
    """Identify the smallest interval W that makes the model reachset-conformant.

    Args:
        fns: Compiled model functions.
        data: Measured transitions.
        center: ``"identified"`` (default): the smallest box, wherever its centre lies.
            ``"zero"``: the smallest box centred at 0, i.e. ``[-max|w|, max|w|]``; it
            always contains the nominal MPC's assumption ``w = 0``.
        conformance_tol: Largest acceptable reconstruction error, relative to
            ``max(1, max |x_next|)``; above it the model cannot reproduce the data with
            any disturbance, and :class:`ConformanceError` is raised.
        quantile: The robust option. 0 (default, the paper's W): the smallest box that
            contains every ``w_k``. ``q > 0``: each component's box runs from its
            ``q`` to its ``1 - q`` quantile (``"identified"``), or to the ``1 - 2q``
            quantile of ``|w|`` either side of 0 (``"zero"``), so that a few outlier
            transitions do not set W; the fraction of transitions inside is reported as
            ``conformance``.

    Raises:
        ConformanceError: Some transition cannot be explained by any ``w`` (or no finite one was found).
        IdentificationError: The box misses a sample by more than the margin.
    """
    if center not in ("identified", "zero"):
        raise InvalidArgumentError(f"center must be 'identified' or 'zero', got {center!r}")
    w, rec_err = disturbances_from_transitions(fns, data)
    scale = max(1.0, float(np.max(np.abs(data.x_next))))
    if rec_err > conformance_tol * scale:
        raise ConformanceError(
            f"the model cannot reproduce the data: max |f(x, u, w) - x_next| = {rec_err:.3g} with the best w "
            f"(tolerance {conformance_tol * scale:.3g}); the disturbance does not reach every state it needs to: "
            "give w a component on every state (nw = nx, disturbance_matrix = numpy.eye(nx))"
        )
    bad = ~np.all(np.isfinite(w), axis=1)
    if np.any(bad):  # a NaN would otherwise become W's bound
        raise ConformanceError(
            f"no finite disturbance was found that explains {int(bad.sum())} of {len(w)} transitions (the first is "
            f"transition {int(np.argmax(bad))}): model.f or its Jacobian in w stopped being finite on the way "
            "(Gauss-Newton from w = 0)"
        )
    if not (isinstance(quantile, (int, float)) and 0 <= quantile < 0.5):
        raise InvalidArgumentError(f"quantile must be a number in [0, 0.5), got {quantile!r}")
    if fns.nw == 0:
        return Identification(DisturbanceSet((), ()), center, len(data), 0.0, rec_err)
    concentration = BoxConcentration.of(w)
    if quantile > 0:
        if center == "identified":
            lo, hi = np.quantile(w, [quantile, 1 - quantile], axis=0)
        else:
            hi = np.quantile(np.abs(w), 1 - 2 * quantile, axis=0)
            lo = -hi
        W = DisturbanceSet(tuple(lo), tuple(np.maximum(hi, lo)))
        inside = float(np.mean(W.contains(w)))
        viol = _violation(W, w)
        return Identification(W, center, len(data), viol, rec_err, concentration, float(quantile), inside, w)
    lo, hi = _smallest_box(w, center)
    hi = np.maximum(hi, lo)
    W = DisturbanceSet(tuple(lo), tuple(hi))
    viol = _violation(W, w)
    margin = CONTAINMENT_MARGIN * max(1.0, float(np.max(np.abs(w))))
    if viol > margin:
        raise IdentificationError(f"identified W misses a disturbance sample by {viol:.3g} > margin {margin:.3g}")
    return Identification(W, center, len(data), viol, rec_err, concentration, samples=w)
