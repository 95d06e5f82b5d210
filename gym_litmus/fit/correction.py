"""What a learner could take from the data: a regression of the one-step residual on (x, u).

The residual ``r(x, u) = x_{k+1} - f(x_k, u_k, 0)`` (state coordinates, angles modulo
2 pi) is fitted by ridge regression on a documented feature set of ``z = [x, u]``,
standardised by the data, in one of two families (:data:`FAMILIES`):

- ``"control-affine"``: a constant, the linear terms, every pairwise product ``z_i z_j``
  (i <= j) with at most one input in it, and Gaussian bumps ``exp(-|x - c|^2 / (2 h^2))``
  over the states at ``n_bumps`` centres drawn from the data (seeded), ``h`` the median
  distance between the centres in ``[x, u]``: ``m_hat = a(x) + B(x) u``, with no
  curvature in ``u``;
- ``"full"``: the same with the products of inputs too and the bumps over ``[x, u]``.

Most plants are affine in their inputs (a force, a torque, a heat flow), and so are
most models' errors; curvature in ``u`` that the data do not demand makes the MPC that
plans with ``f + m_hat`` nonconvex in ``u``. On the CSTR, whose cost is linear in its
heat input, the full family's bumps gave the plans small, rugged input curvature: the
SQP's active-set steps jumped between bang-bang plans (its filter accepted each of two
from the other), and its MPC fell back to IPOPT at 9 of 10 steps (0.2-1 s each), where
the control-affine fit held out better (R^2 0.9984 against 0.9961) and every step
converged. So the full family is taken only where it cuts the held-out error fold by
fold beyond chance (the same paired one-sided t-test at 5 % as the hinges below).

Either family takes, where they help, hinges ``max(0, z_j - q)`` at the quartiles ``q``
of each ``z_j``, rounded over :data:`HINGE_WIDTH` standard deviations (a softplus, so
that the MPC's Newton steps see a smooth model): kinks in ``x`` and ``u`` (a deadzone,
an actuator stronger one way than the other, a contact) that smooth features fit poorly.

The ridge weight is chosen by cross-validation over episodes (whole episodes are held
out, so that the autocorrelation of a trajectory cannot leak into the score), and the
cross-validated R^2 of every state is reported. The hinges are kept only where they cut
the held-out error fold by fold beyond chance (a paired one-sided t-test at 5 %).

The correction stays where the data are: each ``z_j`` is tapered to the range the data
cover before the features are taken (:func:`taper`: itself inside the range, then bending
smoothly to a constant at most :data:`TAPER_MARGIN` standard deviations beyond it), so
``m_hat`` is bounded by construction and, far outside the data's box, constant.
Polynomials and hinges grow without bound; untapered, an MPC that plans with them is drawn
to where they promise most, which is where nothing was measured, and a closed loop on
``f + m_hat`` can run away there. The taper is once differentiable: a hard clip (a kink
in the model's Jacobian at the box's face) made the MPC's solvers fail outright on a
cart pole whose plans leave the box. A state whose R^2 is not positive gets
no correction: nothing about it was learnt. The fit is written with CasADi, so an MPC
can plan with ``f + m_hat`` (:class:`CorrectedModel`).

What the regression leaves, ``e_k = r_k - m_hat(x_k, u_k)``, is the irreducible part:
no causal learner that sees (x, u) can predict it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from gym_litmus.data.trajectory import Transitions, episode_folds, state_residuals
from gym_litmus.errors import InvalidArgumentError
from gym_litmus.model.approx import ApproxModel, ControlTask, ModelFunctions
from gym_litmus.type_aliases import Array, Symbolic

__all__ = [
    "ResidualFit",
    "fit_residual_model",
    "residual_roundoff",
    "FLOAT64_ROUNDOFF",
    "CorrectedModel",
    "ParametricCorrectedModel",
    "RIDGE_GRID",
    "MEASUREMENT_NOISE_LAG1",
    "MEASUREMENT_NOISE_MAX_R2",
    "lag1_autocorrelation",
    "process_share",
    "taper",
    "TAPER_MARGIN",
    "HINGE_QUANTILES",
    "HINGE_WIDTH",
    "FAMILIES",
]

#: Lag-1 autocorrelation of the leftovers at or below which a state counts as measured with
#: noise (pure measurement noise: -1/2; process noise: 0; equal parts of both: -1/3).
MEASUREMENT_NOISE_LAG1 = -0.3
#: Held-out R^2 above which a residual is not measurement noise, whatever its lag-1 value.
#: White noise n on the measured state gives the residual n_{k+1} - A n_k; a regression on
#: the measured x_k = x + n_k can at best predict the -A n_k half of it (A = I: R^2 = 1/2),
#: never n_{k+1}. A fit that predicts more is learning a real effect (a parameter error
#: driven by an exploration input can also have a negative lag-1 autocorrelation).
MEASUREMENT_NOISE_MAX_R2 = 0.5
#: The feature families: affine in ``u`` (the default), or with curvature in ``u`` too.
FAMILIES = ("control-affine", "full")
#: The feature groups after the constant, in the order of the features.
FEATURE_GROUPS = ("linear", "pairs", "bumps", "hinges")
#: Where the hinge features bend, as quantiles of each standardised input.
HINGE_QUANTILES = (0.25, 0.5, 0.75)
#: Over how many standard deviations of its input a hinge is rounded (a softplus).
HINGE_WIDTH = 0.1
#: How far beyond the data's range (in standard deviations of each input) the taper
#: flattens out (:func:`taper`).
TAPER_MARGIN = 1.0


def taper(z, low, high, margin: float = TAPER_MARGIN):  # noqa: ANN001, ANN201 - numpy or CasADi alike
    """``z`` inside ``[low, high]``; beyond, a smooth bend to a constant ``margin`` past the bound.

    ``low + margin (exp((z - low) / margin) - 1)`` below ``low`` and its mirror image above
    ``high``: continuous with a continuous first derivative (1 at the bounds), and bounded
    by ``[low - margin, high + margin]``. Works on numpy arrays and CasADi expressions.
    """
    lib = ca if isinstance(z, (ca.SX, ca.MX, ca.DM)) else np  # both have fmin, fmax and exp
    below, above = lib.fmin(z - low, 0), lib.fmax(z - high, 0)
    return z - below - above + margin * (lib.exp(below / margin) - 1) - margin * (lib.exp(-above / margin) - 1)


#: Ridge weights tried, relative to the number of samples.
RIDGE_GRID = tuple(float(v) for v in np.logspace(-8, 2, 11))


@dataclass(frozen=True)
class ResidualFit:
    """A fitted residual model ``m_hat(x, u)``, in plain tuples so that it pickles.

    Attributes:
        nx: State dimension.
        nu: Input dimension.
        z_mean: Mean of ``[x, u]`` on the data (standardisation).
        z_scale: Standard deviation of ``[x, u]``; for a column the data never varied
            its magnitude, or 1 (fits made before that hold 1e-12 there).
        centres: Bump centres in standardised coordinates, ``(n_bumps, nx + nu)``.
        width: Bump width ``h``.
        coef: Coefficients, ``(n_features, nx)``; zero columns for states not learnt.
        ridge: The chosen ridge weight (relative to the number of samples).
        cv_r2: Cross-validated R^2 per state (over held-out episodes).
        n_folds: Folds of the cross-validation.
        residual_std: Standard deviation of the residual per state.
        leftover_std: Standard deviation of what the fit leaves, per state.
        lag1: Lag-1 autocorrelation of what the fit leaves, per state (within episodes):
            about -1/2 for measurement noise, 0 for process noise.
        measured: Per state, whether it was judged measured with noise.
        z_low: Lower end of the data's range of standardised ``[x, u]``: the features
            are taken at ``z`` tapered to ``[z_low, z_high]`` (:func:`taper`; ``()``: not
            tapered, as fits made before the taper were).
        z_high: Upper end of that range.
        knots: Per input ``z_j``, where its hinges bend (standardised), ``(nx + nu,
            len(HINGE_QUANTILES))``; ``()`` when the cross-validation chose no hinges.
        family: The smooth features' family (:data:`FAMILIES`): ``"control-affine"``
            (no product of two inputs; the bumps over the states, whose centres then
            have ``nx`` entries) or ``"full"`` (fits made before the choice were full).
            The hinges, where kept, may still bend in ``u`` (a deadzone).
    """

    nx: int
    nu: int
    z_mean: tuple[float, ...]
    z_scale: tuple[float, ...]
    centres: tuple[tuple[float, ...], ...]
    width: float
    coef: tuple[tuple[float, ...], ...]
    ridge: float
    cv_r2: tuple[float, ...]
    n_folds: int
    residual_std: tuple[float, ...]
    leftover_std: tuple[float, ...]
    lag1: tuple[float, ...] = ()
    measured: tuple[bool, ...] = ()
    z_low: tuple[float, ...] = ()
    z_high: tuple[float, ...] = ()
    knots: tuple[tuple[float, ...], ...] = ()
    family: str = "full"

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise InvalidArgumentError(f"family must be one of {FAMILIES}, got {self.family!r}")

    @property
    def bump_dims(self) -> int:
        """How many leading entries of ``z`` the bumps act on: ``nx`` (control-affine) or ``nx + nu``."""
        return self.nx if self.family == "control-affine" else self.nx + self.nu

    @property
    def n_pairs(self) -> int:
        """Pairwise products among the features."""
        return len(_pairs(self.nx + self.nu, self.bump_dims))

    @property
    def measurement_noise(self) -> tuple[bool, ...]:
        """Per state: whether its residual has the signature of measurement noise.

        The lag-1 autocorrelation of what the fit leaves is at or below
        :data:`MEASUREMENT_NOISE_LAG1`, the fit predicts at most
        :data:`MEASUREMENT_NOISE_MAX_R2` of the residual on held-out episodes, and the
        residual is more than round-off.
        """
        return self.measured or tuple(v <= MEASUREMENT_NOISE_LAG1 for v in self.lag1)

    @property
    def null(self) -> bool:
        """Nothing was learnt: ``m_hat`` is identically zero."""
        return not any(self.learnt)

    @property
    def learnt(self) -> tuple[bool, ...]:
        """Per state: whether a correction was kept (it beat no correction on held-out folds beyond chance)."""
        return tuple(bool(np.any(np.asarray(self.coef)[:, j] != 0)) for j in range(self.nx))

    @property
    def knot_array(self) -> Array:
        """:attr:`knots` as an array ``(nx + nu, n_knots)`` (no columns without hinges)."""
        return np.asarray(self.knots, dtype=float).reshape(self.nx + self.nu, -1)

    def casadi(self, x: Symbolic, u: Symbolic) -> Symbolic:
        """``m_hat(x, u)`` as a CasADi expression (column of length ``nx``), without unused features."""
        z = (ca.vertcat(x, u) - ca.DM(self.z_mean)) / ca.DM(self.z_scale)
        if self.z_low:
            z = taper(z, ca.DM(self.z_low), ca.DM(self.z_high))
        coef = np.asarray(self.coef)
        used = np.flatnonzero(np.any(coef != 0, axis=1))
        if len(used) == 0:
            return ca.DM.zeros(self.nx)
        groups = FEATURE_GROUPS if self.knots else FEATURE_GROUPS[:-1]
        phi = _features_casadi(
            z, [ca.DM(c) for c in self.centres], 2 * self.width**2, groups, ca.DM(self.knot_array), self.bump_dims
        )
        return ca.mtimes(ca.DM(coef[used]).T, ca.vertcat(*[phi[int(i)] for i in used]))

    def predict(self, X: Array, U: Array) -> Array:
        """Numeric ``m_hat`` for rows of ``X``, ``U``; shape ``(n, nx)``."""
        Z = (np.hstack([X, U]) - np.asarray(self.z_mean)) / np.asarray(self.z_scale)
        if self.z_low:
            Z = taper(Z, np.asarray(self.z_low), np.asarray(self.z_high))
        centres = np.asarray(self.centres, dtype=float).reshape(len(self.centres), self.bump_dims)
        return _features(Z, centres, self.width, self.knot_array, self.bump_dims) @ np.asarray(self.coef)


def _pairs(nz: int, nx: int | None = None) -> list[tuple[int, int]]:
    """The products ``z_i z_j`` (i <= j); with ``nx < nz``, those with at most one input (``i < nx``)."""
    first = nz if nx is None else nx
    return [(i, j) for i in range(min(first, nz)) for j in range(i, nz)]


def _hinge(a, width: float = HINGE_WIDTH):  # noqa: ANN001, ANN202 - numpy or CasADi alike
    """``max(0, a)`` rounded over ``width``: ``width log(1 + exp(a / width))``, without overflow."""
    if isinstance(a, (ca.SX, ca.MX, ca.DM)):
        return ca.fmax(a, 0) + width * ca.log1p(ca.exp(-ca.fabs(a) / width))
    return width * np.logaddexp(0.0, a / width)


def _hinges(Z: Array, knots: Array) -> Array:
    """The hinge at each knot ``q`` of each input ``j``, ``max(0, z_j - q)`` rounded, input by input."""
    return _hinge(Z[:, :, None] - knots[None, :, :]).reshape(len(Z), -1)


def _features(
    Z: Array, centres: Array, width: float, knots: Array | None = None, bump_dims: int | None = None
) -> Array:
    """The features of ``Z``; ``bump_dims < nz``: the control-affine family (bumps over ``Z[:, :bump_dims]``)."""
    n, nz = Z.shape
    dims = nz if bump_dims is None else bump_dims
    cols = [np.ones((n, 1)), Z] + [(Z[:, i] * Z[:, j])[:, None] for i, j in _pairs(nz, dims)]
    if len(centres):
        d2 = ((Z[:, None, :dims] - centres[None, :, :dims]) ** 2).sum(axis=2)
        cols.append(np.exp(-d2 / (2 * width**2)))
    if knots is not None and knots.size:
        cols.append(_hinges(Z, knots))
    return np.hstack(cols)


def _features_casadi(
    z: Symbolic,
    centres: list[Symbolic],
    two_h2: Symbolic,
    groups: tuple[str, ...] = FEATURE_GROUPS,
    knots: Symbolic | None = None,
    bump_dims: int | None = None,
) -> Symbolic:
    """The features of :func:`_features` as a CasADi column: the constant, then ``groups`` in order.

    ``centres`` (each of ``bump_dims`` entries, ``nz`` by default), ``two_h2`` (``2 h^2``)
    and ``knots`` (``(nz, n_knots)``) may be numbers or symbols (the parametric twin's).
    """
    nz = z.shape[0]
    dims = nz if bump_dims is None else bump_dims
    parts = [ca.DM.ones(1)]
    if "linear" in groups:
        parts.append(z)
    if "pairs" in groups:
        parts += [z[i] * z[j] for i, j in _pairs(nz, dims)]
    if "bumps" in groups:
        for c in centres:
            d = z[:dims] - c
            parts.append(ca.exp(-ca.dot(d, d) / two_h2))
    if "hinges" in groups and knots is not None:
        parts += [_hinge(z[j] - knots[j, q]) for j in range(nz) for q in range(knots.shape[1])]
    return ca.vertcat(*parts)


def _ridge(Phi: Array, R: Array, lam: float) -> Array:
    """Ridge coefficients with an unpenalised constant (column 0)."""
    return _ridge_solve(*_gram(Phi, R), lam)


def _gram(Phi: Array, R: Array) -> tuple[Array, Array, int]:
    """``(Phi^T Phi, Phi^T R, rows)``; one array times its own transpose (numpy then takes
    the symmetric product, whose rounding a product of two copies does not share)."""
    return Phi.T @ Phi, Phi.T @ R, Phi.shape[0]


def _ridge_solve(gram: Array, rhs: Array, lam: float, n: int) -> Array:
    """:func:`_ridge` from ``Phi^T Phi`` and ``Phi^T R`` of ``n`` rows."""
    penalty = np.full(gram.shape[0], lam * n)
    penalty[0] = 0.0
    return np.linalg.lstsq(gram + np.diag(penalty), rhs, rcond=None)[0]


#: The spread of a one-step residual, against its state's largest magnitude, that a float64
#: model's own arithmetic stays below: round-off, not noise.
FLOAT64_ROUNDOFF = 1e-9


def residual_roundoff(dtype: np.dtype[Any]) -> float:
    """The relative spread of one-step residuals that is round-off of observations of ``dtype``.

    64 units of the dtype's round-off (a residual holds the rounding of two observations,
    and a state computed from several entries, an angle from a cosine and a sine, more),
    and at least :data:`FLOAT64_ROUNDOFF`: 7.6e-6 for float32, 1e-9 for float64. An exact
    model of a float32 env leaves residuals of about 1e-9 to 1e-8, whose lag-1
    autocorrelation of -1/2 is that of measurement noise: they are round-off.
    """
    return max(FLOAT64_ROUNDOFF, 64.0 * float(np.finfo(dtype).eps))


def fit_residual_model(
    fns: ModelFunctions,
    data: Transitions,
    *,
    seed: np.random.SeedSequence | int = 0,
    n_bumps: int = 16,
    n_folds: int = 5,
    roundoff: float = FLOAT64_ROUNDOFF,
) -> ResidualFit:
    """Fit ``m_hat(x, u)`` to the one-step state residuals by cross-validated ridge regression.

    Args:
        fns: Compiled model functions.
        data: Measured transitions.
        seed: Seeds the choice of bump centres.
        n_bumps: Gaussian bumps (0: polynomial features only).
        n_folds: Cross-validation folds (over episodes where there are at least two).
        roundoff: A residual spread of at most this much of the state's largest
            magnitude (or of 1) is round-off: never measurement noise, about a mean
            of round-off too nothing to learn, about a larger mean a constant. The
            default is a float64 model's own; a check passes its observations'
            (:func:`residual_roundoff`: 7.6e-6 for float32).
    """
    if not (isinstance(n_bumps, int) and n_bumps >= 0):
        raise InvalidArgumentError(f"n_bumps must be an int >= 0, got {n_bumps!r}")
    if not (isinstance(n_folds, int) and n_folds >= 2):
        raise InvalidArgumentError(f"n_folds must be an int >= 2, got {n_folds!r}")
    if isinstance(roundoff, bool) or not (isinstance(roundoff, (int, float)) and 0 <= roundoff < 1):
        raise InvalidArgumentError(f"roundoff must be a number in [0, 1), got {roundoff!r}")
    rng = np.random.default_rng(seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed))
    R = state_residuals(fns, data)
    Zraw = np.hstack([data.x, data.u])
    mean, scale = Zraw.mean(axis=0), _standard_scale(Zraw)
    Z = (Zraw - mean) / scale
    n = len(Z)
    drawn = Z[rng.choice(n, size=min(n_bumps, n), replace=False)] if n_bumps else np.zeros((0, Z.shape[1]))
    r_std = R.std(axis=0)
    Rs = R / np.where(r_std > 0, r_std, 1.0)  # each state weighs the same in the choice of ridge
    folds = episode_folds(data.episode, n_folds)
    # the control-affine family first; curvature in u only where the held-out folds demand it
    if len(drawn) >= 2:
        dist = np.sqrt(((drawn[:, None] - drawn[None]) ** 2).sum(axis=2))
        width = float(np.median(dist[np.triu_indices(len(drawn), 1)])) or 1.0
    else:
        width = 1.0
    candidates = [_family_fit(Z, Rs, folds, drawn, width, dims) for dims in (fns.nx, Z.shape[1])]
    (family, dims, centres, Phi, lam, r2, losses), full = candidates
    if _richer_helps(losses, full[-1]):
        family, dims, centres, Phi, lam, r2, losses = full
    knots = np.quantile(Z, HINGE_QUANTILES, axis=0).T
    with_hinges = np.hstack([Phi, _hinges(Z, knots)])
    _, lam_h, r2_h, losses_h = _cross_validate(with_hinges, Rs, folds)
    if _richer_helps(losses, losses_h):  # kinks that the smooth features miss, on held-out episodes
        Phi, lam, r2 = with_hinges, lam_h, r2_h
    else:
        knots = np.zeros((Z.shape[1], 0))
    coef = _ridge(Phi, R, lam)
    # A constant residual (sst = 0) is learnt exactly by the intercept alone. Any other
    # state is learnt only where the fit beats no correction on the held-out folds beyond
    # chance, as richer features must beat simpler ones: the best of
    # the ridge grid on noise has a positive held-out R^2 often enough (1e-4 on a cart
    # pole's white state noise), and a correction of noise only costs the MPC's graph.
    magnitude = np.maximum(np.abs(data.x_next).max(axis=0), 1.0)
    tiny = r_std <= roundoff * magnitude  # a spread of round-off is neither an effect nor noise
    # nor is a residual whose mean is round-off too (an exact model of a float32 env)
    idle = tiny & (np.abs(R.mean(axis=0)) <= roundoff * magnitude)
    # a spread of round-off about a mean that is not: a constant (a float32 env's bias)
    constant = (r_std <= 1e-12 * np.maximum(np.abs(R).max(axis=0), 1e-300)) | (tiny & ~idle)
    fit_losses, null_losses = _state_fold_losses(Phi, Rs, folds, lam)
    beats_null = np.array([_richer_helps(null_losses[:, j], fit_losses[:, j]) for j in range(R.shape[1])])
    coef[:, constant] = 0.0
    coef[0, constant] = R.mean(axis=0)[constant]
    # a "constant" that is round-off of the state's own size is nothing to learn
    constant_roundoff = constant & (np.abs(R.mean(axis=0)) <= 1e-12 * magnitude)
    keep = (((r2 > 0) & beats_null) | constant) & ~constant_roundoff & ~idle
    coef[:, ~keep] = 0.0
    # Features that change no prediction by more than 1e-6 of its spread are dropped, so
    # that the MPC's graph carries only what matters (a bias leaves the intercept alone).
    effect = np.abs(coef) * Phi.std(axis=0)[:, None]
    negligible = np.all(effect <= 1e-6 * np.maximum(r_std, 1e-300), axis=1)
    negligible[0] = False
    coef[negligible] = 0.0
    # Measurement noise n on the observed state makes the residual n_{k+1} - A n_k: its
    # lag-1 autocorrelation is about -1/2, where process noise gives 0 and an unlearnt
    # smooth error a positive value. A fit to it learns the noise of x_k (errors in
    # variables), which would make control worse: such a state gets no correction.
    lag1 = lag1_autocorrelation(R - Phi @ coef, data.episode)
    measured = (lag1 <= MEASUREMENT_NOISE_LAG1) & (r2 <= MEASUREMENT_NOISE_MAX_R2) & ~constant & ~tiny
    coef[:, measured] = 0.0
    leftover = R - Phi @ coef
    return ResidualFit(
        nx=fns.nx,
        nu=fns.nu,
        z_mean=tuple(float(v) for v in mean),
        z_scale=tuple(float(v) for v in scale),
        centres=tuple(tuple(float(v) for v in c) for c in centres),
        width=width,
        coef=tuple(tuple(float(v) for v in row) for row in coef),
        ridge=float(lam),
        cv_r2=tuple(float(v) if not c else 1.0 for v, c in zip(r2, constant, strict=True)),
        n_folds=len(folds),
        residual_std=tuple(float(v) for v in r_std),
        leftover_std=tuple(float(v) for v in leftover.std(axis=0)),
        lag1=tuple(float(v) for v in lag1),
        measured=tuple(bool(v) for v in measured),
        z_low=tuple(float(v) for v in Z.min(axis=0)),
        z_high=tuple(float(v) for v in Z.max(axis=0)),
        knots=tuple(tuple(float(v) for v in row) for row in knots) if knots.size else (),
        family=family,
    )


def _family_fit(
    Z: Array, Rs: Array, folds: list[np.ndarray], drawn: Array, width: float, dims: int
) -> tuple[str, int, Array, Array, float, Array, Array]:
    """The smooth features of one family, cross-validated.

    Both families take the same centres and width (the median distance between the
    centres in ``[x, u]``), so that they differ only in whether the bumps and products see
    the inputs' curvature. (The distance over the states alone is no width: where the
    data dwell at a steady state and vary mainly in ``u``, it is a few hundredths of a
    standard deviation, and bumps that narrow make ``f + m_hat`` rugged for the MPC.)

    Args:
        Z: Standardised ``[x, u]``.
        Rs: The residuals, each state divided by its standard deviation.
        folds: Held-out rows per fold.
        drawn: The bump centres drawn from ``Z`` (the same rows for both families).
        width: The bumps' width ``h``.
        dims: ``nx`` for the control-affine family, ``nx + nu`` for the full one.

    Returns:
        ``(family, dims, centres, features, ridge weight, R^2 per state, loss per fold)``.
    """
    centres = drawn[:, :dims]
    Phi = _features(Z, centres, width, bump_dims=dims)
    _, lam, r2, losses = _cross_validate(Phi, Rs, folds)
    family = FAMILIES[0] if dims < Z.shape[1] else FAMILIES[1]
    return family, dims, centres, Phi, lam, r2, losses


def _cross_validate(Phi: Array, Rs: Array, folds: list[np.ndarray]) -> tuple[float, float, Array, Array]:
    """The best ridge weight of :data:`RIDGE_GRID` over ``folds``.

    Each fold's training Gram matrix is formed once and reused for every weight (the
    products are the same as :func:`_ridge` forms, so are the coefficients).

    Returns:
        ``(sum of R^2, weight, R^2 per state, loss per fold)``: each fold's held-out squared
        error summed over states, each state's divided by its total sum of squares (so the
        losses of the folds add up to ``n_states - sum of R^2``).
    """
    best: tuple[float, float, Array, Array] = (-np.inf, RIDGE_GRID[0], np.zeros(Rs.shape[1]), np.zeros(len(folds)))
    sst = ((Rs - Rs.mean(axis=0)) ** 2).sum(axis=0)
    weight = np.where(sst > 0, 1 / np.where(sst > 0, sst, 1.0), 0.0)
    train = [_gram(Phi[~held], Rs[~held]) for held in folds]
    for lam in RIDGE_GRID:
        pred = np.empty_like(Rs)
        for held, (gram, rhs, n_train) in zip(folds, train, strict=True):
            pred[held] = Phi[held] @ _ridge_solve(gram, rhs, lam, n_train)
        sse = ((Rs - pred) ** 2).sum(axis=0)
        r2 = np.where(sst > 0, 1 - sse / np.where(sst > 0, sst, 1.0), 0.0)
        if float(r2.sum()) > best[0]:
            losses = np.array([float((((Rs[held] - pred[held]) ** 2).sum(axis=0) * weight).sum()) for held in folds])
            best = (float(r2.sum()), lam, r2, losses)
    return best


def _state_fold_losses(Phi: Array, Rs: Array, folds: list[np.ndarray], lam: float) -> tuple[Array, Array]:
    """Held-out squared errors ``(n_folds, n_states)`` of the ridge fit at ``lam``, and of the null model.

    The null model is no correction (it predicts 0): a bias, which the intercept learns,
    is something to learn (a constant push on the input was lost when the null model was
    the training folds' mean).
    """
    fit, null = np.empty((len(folds), Rs.shape[1])), np.empty((len(folds), Rs.shape[1]))
    for f, held in enumerate(folds):
        gram, rhs, n_train = _gram(Phi[~held], Rs[~held])
        fit[f] = ((Rs[held] - Phi[held] @ _ridge_solve(gram, rhs, lam, n_train)) ** 2).sum(axis=0)
        null[f] = (Rs[held] ** 2).sum(axis=0)
    return fit, null


def _standard_scale(Zraw: Array) -> Array:
    """Per column of ``[x, u]``, what standardises it: its standard deviation on the data.

    A column the data never varied (a target's velocity that is always 0, a parameter
    carried in the state: spread below 1e-9 of its magnitude) takes its magnitude, or 1,
    instead. Divided by a spread of nothing, a deviation of 1e-13 in a plan would be a
    standardised 0.1, and the features' derivatives along it 1e12: the MPC's QPs would be
    ill-posed at every step (they were, on gymnasium's Reacher). The data are all at the
    column's mean either way, so the fit on them does not change.
    """
    std = Zraw.std(axis=0)
    magnitude = np.abs(Zraw).max(axis=0) if len(Zraw) else np.zeros(Zraw.shape[1])
    return np.where(std <= 1e-9 * magnitude, np.maximum(magnitude, 1.0), std)  # a spread of 0 included


def _richer_helps(loss_simpler: Array, loss_richer: Array) -> bool:
    """Whether richer features cut the held-out loss fold by fold beyond chance (paired one-sided t-test, 5 %).

    Fifteen more features win a plain comparison on noise about half the time, and each
    one that enters costs the MPC's graph (curvature in ``u`` makes its plans nonconvex
    too); so the richer family must beat the simpler one consistently across the
    held-out folds. The same test decides whether a state is learnt at all (the fit
    against no correction).
    """
    from scipy.special import stdtrit  # the t quantile (scipy.stats takes 1.5 s to import)

    gain = np.asarray(loss_simpler) - np.asarray(loss_richer)
    if len(gain) < 2 or gain.mean() <= 0:
        return False
    se = float(gain.std(ddof=1)) / np.sqrt(len(gain))
    return se == 0 or float(gain.mean()) / se > float(stdtrit(len(gain) - 1, 0.95))


def lag1_autocorrelation(e: Array, episode: np.ndarray) -> Array:
    """Per column, the correlation of ``e_k`` with ``e_{k+1}`` within episodes (0 for a constant column)."""
    same = episode[1:] == episode[:-1]
    a, b = e[:-1][same], e[1:][same]
    a, b = a - a.mean(axis=0), b - b.mean(axis=0)
    den = np.sqrt((a * a).sum(axis=0) * (b * b).sum(axis=0))
    return np.where(den > 0, (a * b).sum(axis=0) / np.where(den > 0, den, 1.0), 0.0)


def process_share(fit: ResidualFit) -> Array:
    """Per state, the factor that leaves the process-noise part of what the fit leaves.

    For ``e = w + n_{k+1} - n_k`` the lag-1 covariance is ``-var(n)``, so the process part
    has variance ``var(e) + 2 cov``; states without the measurement-noise signature keep 1.
    """
    rho = np.asarray(fit.lag1)
    share = np.sqrt(np.clip(1.0 + 2.0 * np.minimum(rho, 0.0), 0.0, 1.0))
    return np.where(np.asarray(fit.measurement_noise, dtype=bool), share, 1.0)


class CorrectedModel:
    """``f(x, u, 0) + m_hat(x, u) + w``: the model with its learnt correction, ``w`` additive on the state.

    Args:
        model: The approximate model.
        fit: The residual fit.
        task: The control task (``model.task`` by default).
    """

    def __init__(self, model: ApproxModel, fit: ResidualFit, task: ControlTask | None = None) -> None:
        self.model, self.fit = model, fit
        self.nx, self.nu, self.nw, self.dt = int(model.nx), int(model.nu), int(model.nx), float(model.dt)
        self.disturbance_matrix = np.eye(self.nx)
        self.angle_states = tuple(getattr(model, "angle_states", ()) or ())
        self.task = getattr(model, "task", None) if task is None else task

    def f(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        return ca.vertcat(self.model.f(x, u, ca.DM.zeros(int(self.model.nw)))) + self.fit.casadi(x, u) + w

    def g(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        return x

    def __reduce__(self) -> tuple[type, tuple[ApproxModel, ResidualFit, ControlTask | None]]:
        return (CorrectedModel, (self.model, self.fit, self.task))

    def parametric(self) -> ParametricCorrectedModel:
        """The same model with the fit's values as run-time parameters (compiled once per model)."""
        return ParametricCorrectedModel(self.model, self.fit, self.task)


class ParametricCorrectedModel:
    """:class:`CorrectedModel` with the fit's values as run-time parameters, for compiled closed loops.

    The corrected model changes with every data set; compiled with its values folded in,
    its closed loops would need a C compile (seconds) per data set. Here ``w`` is
    ``[w_state, theta]``: the first ``nx`` entries are the additive disturbance, the
    last :attr:`shared_parameters` the fit's standardisation and range, bump centres and
    width, hinge knots and the coefficients of the states it corrects (:attr:`shared_values`), one value for
    the whole horizon (:class:`~gym_litmus.control.nlp.MPCProblem` carries them once).
    The graph depends only on the model, which states are corrected and which feature
    groups (linear, pairwise products, bumps, hinges) have a nonzero coefficient, so its C code is
    compiled once per model and kind of fit, and reused for every data set. It computes
    ``m_hat`` with every feature of those groups (unused ones times a zero coefficient),
    so it agrees with :class:`CorrectedModel` to round-off, not always bit for bit.

    Args:
        model: The approximate model.
        fit: The residual fit (its values fill :attr:`shared_values`).
        task: The control task (``model.task`` by default).
    """

    def __init__(self, model: ApproxModel, fit: ResidualFit, task: ControlTask | None = None) -> None:
        self.model, self.fit = model, fit
        self.nx, self.nu, self.dt = int(model.nx), int(model.nu), float(model.dt)
        self.nz = nz = self.nx + self.nu
        n_pairs, n_bumps = fit.n_pairs, len(fit.centres)
        self.bump_dims = dims = fit.bump_dims
        knots = fit.knot_array
        n_hinges = knots.size
        self.corrected = [j for j, learnt in enumerate(fit.learnt) if learnt]
        n_rows = 1 + nz + n_pairs + n_bumps + n_hinges
        coef = np.asarray(fit.coef, dtype=float).reshape(n_rows, self.nx)[:, self.corrected]
        # Feature groups (constant; linear; pairwise products; bumps; hinges) without a
        # nonzero coefficient are left out of the graph: a bias is planned with as cheaply as f.
        at = np.cumsum([1, nz, n_pairs, n_bumps, n_hinges])
        groups = {g: slice(int(at[i]), int(at[i + 1])) for i, g in enumerate(FEATURE_GROUPS)}
        #: The feature groups in the graph besides the constant.
        self.groups = tuple(g for g, rows in groups.items() if np.any(coef[rows] != 0))
        rows = [0, *(i for g in self.groups for i in range(groups[g].start, groups[g].stop))]
        self.n_bumps = n_bumps if "bumps" in self.groups else 0
        #: Knots per input of the hinges in the graph (0 without them).
        self.n_knots = knots.shape[1] if "hinges" in self.groups else 0
        #: Whether ``z`` is tapered to the data's range (fits made before the taper are not).
        self.clipped = bool(fit.z_low)
        self.n_features = len(rows)
        centres = np.asarray(fit.centres, dtype=float).reshape(n_bumps, dims)[: self.n_bumps]
        box = [fit.z_low, fit.z_high] if self.clipped else []
        #: The fit's values, in the order :meth:`f` reads them.
        self.shared_values = np.concatenate(
            [
                fit.z_mean,
                fit.z_scale,
                *box,
                centres.ravel(),
                [2 * fit.width**2],
                knots[:, : self.n_knots].ravel(),
                coef[rows].ravel(order="F"),
            ]
        )
        #: Trailing entries of ``w`` that are the fit's values, not a disturbance.
        self.shared_parameters = len(self.shared_values)
        self.nw = self.nx + self.shared_parameters
        self.angle_states = tuple(getattr(model, "angle_states", ()) or ())
        self.task = getattr(model, "task", None) if task is None else task

    def f(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        nx, nz, nb, nk, dims = self.nx, self.nz, self.n_bumps, self.n_knots, self.bump_dims
        theta = w[nx:]
        mean, scale = theta[:nz], theta[nz : 2 * nz]
        at = 2 * nz
        z = (ca.vertcat(x, u) - mean) / scale
        if self.clipped:
            z = taper(z, theta[at : at + nz], theta[at + nz : at + 2 * nz])
            at += 2 * nz
        centres, two_h2 = theta[at : at + nb * dims], theta[at + nb * dims]
        at += nb * dims + 1
        knots = ca.reshape(theta[at : at + nz * nk], nk, nz).T if nk else None
        at += nz * nk
        coef = ca.reshape(theta[at:], self.n_features, len(self.corrected))
        bumps = [centres[k * dims : (k + 1) * dims] for k in range(nb)]
        phi = _features_casadi(z, bumps, two_h2, self.groups, knots, dims)
        m_hat = ca.mtimes(coef.T, phi)
        rows = [m_hat[self.corrected.index(j)] if j in self.corrected else 0 for j in range(nx)]
        return ca.vertcat(self.model.f(x, u, ca.DM.zeros(int(self.model.nw)))) + ca.vertcat(*rows) + w[:nx]

    def g(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        return x

    def __reduce__(self) -> tuple[type, tuple[ApproxModel, ResidualFit, ControlTask | None]]:
        return (ParametricCorrectedModel, (self.model, self.fit, self.task))
