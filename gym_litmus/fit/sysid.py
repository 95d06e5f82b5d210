"""No model at all: identify one from recorded data, ``x+ = A x + B u + c`` (or with quadratic terms).

:func:`fit_model` fits the one-step change ``x_{k+1} - x_k`` (angles modulo 2 pi) by
least squares on features of the standardised ``z = [x, u]``:

- ``kind="linear"``: ``[1, z]``, i.e. ``x+ = A x + B u + c``. Plain least squares;
  ridge-stabilised only if the standardised feature matrix is ill-conditioned
  (condition number above :data:`COND_LIMIT`), with the ridge weight chosen by
  cross-validation over episodes.
- ``kind="quadratic"``: ``[1, z, x_i x_j (i <= j), x_i u_j]``, always with a ridge weight
  chosen by cross-validation over episodes (0 included).

Fitting the change rather than ``x+`` makes a ridge shrink towards "the state stays
where it is" rather than towards 0. The result, :class:`IdentifiedModel`, is itself an
:class:`~gym_litmus.ApproxModel` (additive ``w`` on every state, ``disturbance_matrix =
I``, identity output), so the litmus test runs on it; its :attr:`IdentifiedModel.fit`
says how good it is: the spectral radius of ``A`` (stability; for the quadratic kind,
of the Jacobian at the data mean), per-state R^2 of the one-step change, and the RMS
one-step error on held-out episodes.

Two kinds of data a least-squares fit cannot be trusted on are warned about
(:class:`~gym_litmus.LitmusWarning`) and recorded in the fit report:

- gross outliers (:data:`OUTLIER_LIMIT`): a glitched measurement far from the rest sets
  the fit (one state of ``1e12`` gives a spectral radius of order ``1e9``);
- inputs that never vary: nothing in the data tells what they do, so their column of
  ``B`` is not identified (:attr:`ModelFit.unidentified_inputs`).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from gym_litmus.errors import InvalidArgumentError, InvalidTypeError, LitmusWarning, NoDataError
from gym_litmus.fit.calibration import _seed_sequence, as_transitions, episode_folds
from gym_litmus.fit.correction import RIDGE_GRID
from gym_litmus.model.approx import ControlTask
from gym_litmus.type_aliases import Array, Symbolic

__all__ = ["IdentifiedModel", "ModelFit", "fit_model", "COND_LIMIT", "MIN_TRANSITIONS_PER_FEATURE", "OUTLIER_LIMIT"]

Kind = Literal["linear", "quadratic"]

#: Above this condition number of the (column-standardised) features, the linear fit is
#: ridge-stabilised: a least-squares solution then amplifies round-off and noise by as much.
COND_LIMIT = 1e8
#: :func:`fit_model` needs at least this many transitions per feature (per state equation).
MIN_TRANSITIONS_PER_FEATURE = 10
#: A transition is an outlier when one of its values (a state, an input, or the change of a
#: state) lies more than this many robust standard deviations from the median of its
#: column. The robust standard deviation is 1.4826 x the median absolute deviation (MAD),
#: the standard deviation for normal data, and, unlike it, not inflated by the outliers
#: themselves. Normal data never come near 50 of them (beyond 6 has a chance of 2e-9), nor
#: do bounded ones; random-input recordings of the benchmark and classic-control envs,
#: skewed as some are, stay below 20. What goes beyond is a glitch (a sensor fault, a unit
#: slip, a missed reset) or data spanning orders of magnitude (a diverging episode), both
#: of which set a least-squares fit.
OUTLIER_LIMIT = 50.0
#: An input whose standard deviation is at most this fraction of its largest magnitude
#: (or that is 0 throughout) never varies.
_STILL = 1e-12


def _pairs(nx: int, nu: int) -> list[tuple[int, int]]:
    """Products of standardised ``z = [x, u]``: ``x_i x_j`` (i <= j), then ``x_i u_j``."""
    xx = [(i, j) for i in range(nx) for j in range(i, nx)]
    xu = [(i, nx + j) for i in range(nx) for j in range(nu)]
    return xx + xu


def _features(Z: Array, kind: str, nx: int, nu: int) -> Array:
    cols = [np.ones((Z.shape[0], 1)), Z]
    if kind == "quadratic":
        cols += [(Z[:, i] * Z[:, j])[:, None] for i, j in _pairs(nx, nu)]
    return np.hstack(cols)


def _features_casadi(z: Symbolic, kind: str, nx: int, nu: int) -> Symbolic:
    parts = [ca.DM.ones(1), z]
    if kind == "quadratic":
        parts += [z[i] * z[j] for i, j in _pairs(nx, nu)]
    return ca.vertcat(*parts)


@dataclass(frozen=True)
class ModelFit:
    """How well :func:`fit_model` did.

    Attributes:
        spectral_radius: Largest ``|eigenvalue|`` of ``A`` (for ``"quadratic"``, of the
            Jacobian ``df/dx`` at the data mean): below 1 the identified system is stable.
        r2: Per state, in-sample R^2 of the one-step change ``x_{k+1} - x_k`` (of the
            change, not of ``x_{k+1}``, whose R^2 is near 1 for any model that keeps the
            state; 1 for a change the fit reproduces exactly, including a constant one).
        cv_r2: The same on held-out episodes.
        rms: Per state, in-sample RMS one-step error.
        cv_rms: Per state, RMS one-step error on held-out episodes (each fold fitted on
            the others).
        n_transitions: Transitions fitted.
        n_episodes: Episodes in the data.
        n_folds: Folds of the cross-validation.
        n_features: Features per state equation (constant included; features that are
            constant on the data are left out).
        ridge: The ridge weight used, relative to the number of transitions (0: plain
            least squares).
        condition_number: Of the column-standardised feature matrix.
        seconds: Wall time (left out of equality).
        unidentified_inputs: Inputs that never vary in the data: their effect is not
            identified (their column of ``B`` is 0 for want of evidence, not because the
            input does nothing).
        n_outliers: Transitions with a value beyond :data:`OUTLIER_LIMIT` robust standard
            deviations of its column's median (warned about; still fitted).
    """

    spectral_radius: float
    r2: tuple[float, ...]
    cv_r2: tuple[float, ...]
    rms: tuple[float, ...]
    cv_rms: tuple[float, ...]
    n_transitions: int
    n_episodes: int
    n_folds: int
    n_features: int
    ridge: float
    condition_number: float
    seconds: float = field(compare=False)
    unidentified_inputs: tuple[int, ...] = ()
    n_outliers: int = 0

    @property
    def stable(self) -> bool:
        """Whether the spectral radius is below 1."""
        return self.spectral_radius < 1.0


@dataclass(frozen=True, eq=False)
class IdentifiedModel:
    """A model identified from data by :func:`fit_model`: ``x+ = x + m(x, u) + w``.

    For ``kind="linear"`` this is ``x+ = A x + B u + c + w``. An
    :class:`~gym_litmus.ApproxModel`: ``nw = nx`` with ``w`` additive on every state
    (``disturbance_matrix = I``), identity output ``g``, and ``task`` if one was given.

    Attributes:
        kind: ``"linear"`` or ``"quadratic"``.
        nx: State dimension.
        nu: Input dimension.
        dt: Sample time in seconds (as given to :func:`fit_model`).
        z_mean: Mean of ``[x, u]`` on the data (standardisation).
        z_scale: Standard deviation of ``[x, u]`` (1 where constant).
        coef: Coefficients of the one-step change on the features, ``(n_features, nx)``.
        fit: The fit report.
        task: Optional :class:`~gym_litmus.ControlTask`, used by the litmus test.
        angle_states: State components that are angles (changes taken modulo 2 pi).
        source: ``"identified from data"``.
    """

    kind: str
    nx: int
    nu: int
    dt: float
    z_mean: tuple[float, ...]
    z_scale: tuple[float, ...]
    coef: tuple[tuple[float, ...], ...]
    fit: ModelFit
    task: ControlTask | None = None
    angle_states: tuple[int, ...] = ()
    source: str = "identified from data"

    @property
    def nw(self) -> int:
        return self.nx

    @property
    def disturbance_matrix(self) -> Array:
        return np.eye(self.nx)

    def _linear_part(self) -> tuple[Array, Array, Array]:
        return _linearisation(np.asarray(self.coef), np.asarray(self.z_mean), np.asarray(self.z_scale), self.nx)

    @property
    def A(self) -> Array:
        """``df/dx`` (for ``"quadratic"``: at the data mean)."""
        return self._linear_part()[0]

    @property
    def B(self) -> Array:
        """``df/du`` (for ``"quadratic"``: at the data mean)."""
        return self._linear_part()[1]

    @property
    def c(self) -> Array:
        """``f(0, 0, 0)`` of the linear model (for ``"quadratic"``: of its tangent at the data mean)."""
        return self._linear_part()[2]

    def f(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        if self.kind == "linear":
            A, B, c = self._linear_part()
            return ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u) + ca.DM(c) + w
        z = (ca.vertcat(x, u) - ca.DM(self.z_mean)) / ca.DM(self.z_scale)
        phi = _features_casadi(z, self.kind, self.nx, self.nu)
        return x + ca.mtimes(ca.DM(np.asarray(self.coef)).T, phi) + w

    def g(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        return x

    def predict(self, X: Array, U: Array) -> Array:
        """Numeric ``f(x, u, 0)`` for rows of ``X``, ``U``; shape ``(n, nx)``."""
        Z = (np.hstack([X, U]) - np.asarray(self.z_mean)) / np.asarray(self.z_scale)
        return X + _features(Z, self.kind, self.nx, self.nu) @ np.asarray(self.coef)

    def __str__(self) -> str:
        fit = self.fit
        ridge = "plain least squares" if fit.ridge == 0 else f"ridge {fit.ridge:.1e}"
        what = "A" if self.kind == "linear" else "df/dx at the data mean"
        lines = [
            f"IdentifiedModel ({self.kind}, {self.source}): nx={self.nx}, nu={self.nu}, dt={self.dt:g}; "
            f"{fit.n_transitions} transitions in {fit.n_episodes} episodes, {fit.n_features} features, {ridge}",
            f"  spectral radius of {what}: {fit.spectral_radius:.4g} ({'stable' if fit.stable else 'NOT stable'})",
            f"  per state, R^2 of the one-step change (in-sample / held out, {fit.n_folds} folds by episode) and "
            "held-out RMS error:",
        ]
        for j in range(self.nx):
            lines.append(f"    x{j}: R^2 {fit.r2[j]:.4f} / {fit.cv_r2[j]:.4f}, RMS {fit.cv_rms[j]:.3g}")
        for j in fit.unidentified_inputs:
            lines.append(
                f"  u{j}: NOT identified (it never varied in the data; its column of B is 0 for want of evidence)"
            )
        if fit.n_outliers:
            lines.append(
                f"  {fit.n_outliers} outlier transitions (beyond {OUTLIER_LIMIT:g} robust standard deviations) "
                "were fitted: they may set the model"
            )
        return "\n".join(lines)


def _linearisation(coef: Array, mean: Array, scale: Array, nx: int) -> tuple[Array, Array, Array]:
    """``(A, B, c)``: the tangent of ``x + coef' phi(z)`` at the data mean (``z = 0``, where products vanish)."""
    lin = coef[1 : 1 + len(mean)] / scale[:, None]  # d(change)/d[x, u]
    A = np.eye(nx) + lin[:nx].T
    B = lin[nx:].T
    c = mean[:nx] + coef[0] - A @ mean[:nx] - B @ mean[nx:]
    return A, B, c


def _ridge(Phi: Array, Y: Array, lam: float) -> Array:
    """Least squares with a ridge ``lam * n`` on every column but the constant (column 0)."""
    if lam == 0:
        return np.linalg.lstsq(Phi, Y, rcond=None)[0]
    penalty = np.full(Phi.shape[1], lam * Phi.shape[0])
    penalty[0] = 0.0
    return np.linalg.solve(Phi.T @ Phi + np.diag(penalty), Phi.T @ Y)


def _r2(target: Array, pred: Array) -> Array:
    sse = ((target - pred) ** 2).sum(axis=0)
    sst = ((target - target.mean(axis=0)) ** 2).sum(axis=0)
    tiny = 1e-24 * np.maximum((target**2).sum(axis=0), 1e-300)
    # a constant change (sst = 0) reproduced exactly counts as explained
    return np.where(sst > tiny, 1 - sse / np.where(sst > tiny, sst, 1.0), np.where(sse <= tiny, 1.0, 0.0))


def _robust_z(V: Array) -> Array:
    """Per column, how many robust standard deviations each value lies from the column's median.

    The robust standard deviation is 1.4826 x the median absolute deviation (MAD). Where
    more than half of a column is one value (an input at its bound, a state at rest), the
    MAD is 0 and the MAD of the other values stands in; a column with no spread at all,
    or one odd value only, has no outliers (0).
    """
    dev = np.abs(V - np.median(V, axis=0))
    z = np.zeros_like(dev)
    for j in range(V.shape[1]):
        mad = float(np.median(dev[:, j]))
        if mad == 0:
            others = dev[:, j][dev[:, j] > 0]
            mad = float(np.median(others)) if len(others) > 1 else 0.0
        if mad > 0:
            z[:, j] = dev[:, j] / (1.4826 * mad)
    return z


def _warn_outliers(X: Array, U: Array, change: Array, episode: Array) -> int:
    """Warn about the transitions with a value beyond :data:`OUTLIER_LIMIT`; their number."""
    nx, nu = X.shape[1], U.shape[1]
    names = [f"x{i}" for i in range(nx)] + [f"u{j}" for j in range(nu)] + [f"the change of x{i}" for i in range(nx)]
    z = _robust_z(np.hstack([X, U, change]))
    rows = np.flatnonzero((z > OUTLIER_LIMIT).any(axis=1))
    if len(rows) == 0:
        return 0
    columns = [names[c] for c in np.flatnonzero((z[rows] > OUTLIER_LIMIT).any(axis=0))]
    row, col = np.unravel_index(int(np.argmax(z)), z.shape)
    value = np.hstack([X, U, change])[row, col]
    shown = ("row " if len(rows) == 1 else "rows ") + ", ".join(str(int(r)) for r in rows[:5])
    shown += ", ..." if len(rows) > 5 else ""
    warnings.warn(
        f"fit_model: {len(rows)} of {len(X)} transitions are outliers, with a value more than {OUTLIER_LIMIT:g} "
        f"robust standard deviations (1.4826 x the median absolute deviation) from its median, in "
        f"{', '.join(columns)} ({shown}; the farthest: {names[col]} = {value:.6g} in row {row}, episode "
        f"{int(episode[row])}, {z[row, col]:.3g} robust standard deviations out). A least-squares fit follows "
        "such points, so they may set the model (its spectral radius, B): check them (a sensor glitch, a unit slip, "
        "a missed reset) and drop them, or, where the plant does go there, record more data there",
        LitmusWarning,
        stacklevel=3,
    )
    return len(rows)


def _still_inputs(U: Array, task: ControlTask | None) -> tuple[int, ...]:
    """The inputs that never vary in ``U``; warn about those a controller could move."""
    if U.shape[1] == 0 or len(U) == 0:
        return ()
    still = tuple(int(j) for j in np.flatnonzero(U.std(axis=0) <= _STILL * np.abs(U).max(axis=0)))
    for j in still:
        held = float(U[0, j])
        if task is not None and task.u_lb[j] == task.u_ub[j] and math.isclose(task.u_lb[j], held, abs_tol=1e-12):
            continue  # the task pins it where the data held it: its effect is in c, and nothing moves it
        warnings.warn(
            f"fit_model: input u{j} never varies in the data (it is {held:.6g} in all {len(U)} transitions): its "
            f"effect on the state cannot be identified. The model's B[:, {j}] is 0 for want of evidence, not because "
            f"the input does nothing (fit.unidentified_inputs), so a controller planning with the model will not use "
            f"u{j}. Record data that varies it (e.g. random inputs), or pin it in the task (u_lb[{j}] = u_ub[{j}] = "
            f"{held:.6g})",
            LitmusWarning,
            stacklevel=3,
        )
    return still


def fit_model(
    data: object,
    kind: Kind = "linear",
    *,
    dt: float | None = None,
    task: ControlTask | None = None,
    angle_states: Sequence[int] = (),
    seed: int | np.random.SeedSequence = 0,
    n_folds: int = 5,
) -> IdentifiedModel:
    """Identify ``x+ = A x + B u + c`` (or a quadratic model) from recorded transitions.

    Args:
        data: A :class:`~gym_litmus.LitmusWrapper` (its finished episodes), a sequence of
            :class:`~gym_litmus.Trajectory`, or :class:`~gym_litmus.Transitions`.
        kind: ``"linear"`` or ``"quadratic"`` (features ``[x, u, x x, x u]``, ridge).
        dt: The data's sample time in seconds; by default the wrapper's model's.
        task: Control task carried by the model (``model.task``), for the litmus test.
        angle_states: State components that are angles: their change is taken modulo
            2 pi, and so is their comparison in the litmus test.
        seed: Deals the episodes to the cross-validation folds.
        n_folds: Cross-validation folds (fewer when there are fewer episodes).

    Returns:
        The :class:`IdentifiedModel`, with its fit report in ``.fit``.

    Warns:
        LitmusWarning: The data hold gross outliers (:data:`OUTLIER_LIMIT`; counted in
            ``fit.n_outliers``). They are still fitted: whether a point far from the rest
            is a glitch or the plant is for the user to say, and the warning names them.
        LitmusWarning: An input never varies in the data (unless ``task`` pins it at the
            value it held, ``u_lb = u_ub``, where its effect does not matter). What it
            does cannot be identified: it is listed in ``fit.unidentified_inputs`` and
            its column of ``B`` (and its products, for ``"quadratic"``) is left at 0, the
            effect being unknown rather than known to be nothing. This is a warning, not
            an error, as a system-identification tool warns of an input that is not
            persistently exciting: the rest of the model is identified all the same, and
            data where one actuator was held are common; but a controller planning with
            the model will not use that input.

    Raises:
        InvalidArgumentError: A bad ``kind``, ``dt``, ``angle_states``, ``seed`` or ``n_folds``.
        InvalidTypeError: ``data`` or ``task`` of the wrong type.
        NoDataError: Fewer than :data:`MIN_TRANSITIONS_PER_FEATURE` transitions per feature.
        DimensionMismatchError: ``task`` does not fit the data's dimensions (from ``task.check_dimensions``).
    """
    t0 = time.perf_counter()
    if kind not in ("linear", "quadratic"):
        raise InvalidArgumentError(f"kind must be 'linear' or 'quadratic', got {kind!r}")
    from gym_litmus.data.wrapper import LitmusWrapper

    if dt is None and isinstance(data, LitmusWrapper):
        dt = float(data.model.dt)
    if dt is None or isinstance(dt, bool) or not isinstance(dt, (int, float)) or not (math.isfinite(dt) and dt > 0):
        raise InvalidArgumentError(f"dt must be a positive finite number (the data's sample time), got {dt!r}")
    if task is not None and not isinstance(task, ControlTask):
        raise InvalidTypeError(f"task must be a ControlTask or None, got {type(task).__name__}")
    if isinstance(n_folds, bool) or not isinstance(n_folds, (int, np.integer)) or n_folds < 2:
        raise InvalidArgumentError(f"n_folds must be an int >= 2, got {n_folds!r}")
    rng = np.random.default_rng(_seed_sequence(seed))
    trans = as_transitions(data)
    n, nx, nu = len(trans), trans.x.shape[1], trans.u.shape[1]
    try:
        angles = tuple(int(i) for i in angle_states)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"angle_states must be state indices, got {angle_states!r}") from exc
    if any(not 0 <= i < nx for i in angles):
        raise InvalidArgumentError(f"angle_states must index states 0..{nx - 1}, got {angle_states!r}")
    if task is not None:
        task.check_dimensions(nx, nu)

    change = trans.x_next - trans.x
    if angles:
        idx = list(angles)
        change[:, idx] = (change[:, idx] + np.pi) % (2 * np.pi) - np.pi
    n_outliers = _warn_outliers(trans.x, trans.u, change, trans.episode)
    still = _still_inputs(trans.u, task)
    Zraw = np.hstack([trans.x, trans.u])
    z_mean, z_std = Zraw.mean(axis=0), Zraw.std(axis=0)
    z_std[[nx + j for j in still]] = 0.0  # round-off is no variation: left out below, not standardised into one
    z_scale = np.where(z_std > 0, z_std, 1.0)
    Phi = _features((Zraw - z_mean) / z_scale, kind, nx, nu)
    col_std = Phi.std(axis=0)
    col_std[0] = 1.0
    # a feature constant on the data (an input never varied) is left out: nothing identifies it
    active = np.flatnonzero(col_std > 1e-12 * np.maximum(np.abs(Phi).max(axis=0), 1.0))
    active = np.union1d([0], active)
    need = MIN_TRANSITIONS_PER_FEATURE * len(active)
    if n < need:
        raise NoDataError(
            f"data holds {n} transitions; a {kind} model of nx={nx}, nu={nu} has {len(active)} features per state "
            f"and needs at least {need} ({MIN_TRANSITIONS_PER_FEATURE} per feature): record more episodes"
        )
    Phin = Phi[:, active] / col_std[active]
    cond = float(np.linalg.cond(Phin))
    folds = episode_folds(trans.episode, int(n_folds), rng)
    c_std = change.std(axis=0)
    c_norm = np.where(c_std > 0, c_std, 1.0)  # each state weighs the same in the choice of ridge

    def held_out(lam: float) -> Array:
        pred = np.empty_like(change)
        for held in folds:
            pred[held] = Phin[held] @ _ridge(Phin[~held], change[~held], lam)
        return pred

    if kind == "linear" and cond <= COND_LIMIT:
        lam = 0.0
    else:
        grid = ((0.0,) if kind == "quadratic" else ()) + RIDGE_GRID
        scores = [float((((change - held_out(v)) / c_norm) ** 2).sum()) for v in grid]
        lam = grid[int(np.argmin(scores))]
    coef_n = _ridge(Phin, change, lam)
    coef = np.zeros((Phi.shape[1], nx))
    coef[active] = coef_n / col_std[active][:, None]
    pred_in = Phin @ coef_n
    pred_cv = held_out(lam)

    def rms(e: Array) -> tuple[float, ...]:
        return tuple(float(v) for v in np.sqrt(np.mean(e**2, axis=0)))

    model_args: dict[str, Any] = {
        "kind": kind,
        "nx": nx,
        "nu": nu,
        "dt": float(dt),
        "z_mean": tuple(float(v) for v in z_mean),
        "z_scale": tuple(float(v) for v in z_scale),
        "coef": tuple(tuple(float(v) for v in row) for row in coef),
        "task": task,
        "angle_states": angles,
    }
    A = _linearisation(coef, z_mean, z_scale, nx)[0]
    fit = ModelFit(
        spectral_radius=float(np.max(np.abs(np.linalg.eigvals(A)))),
        r2=tuple(float(v) for v in _r2(change, pred_in)),
        cv_r2=tuple(float(v) for v in _r2(change, pred_cv)),
        rms=rms(change - pred_in),
        cv_rms=rms(change - pred_cv),
        n_transitions=n,
        n_episodes=len(np.unique(trans.episode)),
        n_folds=len(folds),
        n_features=len(active),
        ridge=float(lam),
        condition_number=cond,
        seconds=time.perf_counter() - t0,
        unidentified_inputs=still,
        n_outliers=n_outliers,
    )
    return IdentifiedModel(fit=fit, **model_args)
