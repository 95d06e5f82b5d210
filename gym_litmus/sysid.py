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
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from gym_litmus.calibration import _seed_sequence, as_transitions, episode_folds
from gym_litmus.correction import RIDGE_GRID
from gym_litmus.errors import InvalidArgumentError, InvalidTypeError, NoDataError
from gym_litmus.model import ControlTask
from gym_litmus.type_aliases import Array, Symbolic

__all__ = ["IdentifiedModel", "ModelFit", "fit_model", "COND_LIMIT", "MIN_TRANSITIONS_PER_FEATURE"]

Kind = Literal["linear", "quadratic"]

#: Above this condition number of the (column-standardised) features, the linear fit is
#: ridge-stabilised: a least-squares solution then amplifies round-off and noise by as much.
COND_LIMIT = 1e8
#: :func:`fit_model` needs at least this many transitions per feature (per state equation).
MIN_TRANSITIONS_PER_FEATURE = 10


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

    Raises:
        InvalidArgumentError: A bad ``kind``, ``dt``, ``angle_states``, ``seed`` or ``n_folds``.
        InvalidTypeError: ``data`` or ``task`` of the wrong type.
        NoDataError: Fewer than :data:`MIN_TRANSITIONS_PER_FEATURE` transitions per feature.
        DimensionMismatchError: ``task`` does not fit the data's dimensions (from ``task.check_dimensions``).
    """
    t0 = time.perf_counter()
    if kind not in ("linear", "quadratic"):
        raise InvalidArgumentError(f"kind must be 'linear' or 'quadratic', got {kind!r}")
    from gym_litmus.wrapper import LitmusWrapper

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
    Zraw = np.hstack([trans.x, trans.u])
    z_mean, z_std = Zraw.mean(axis=0), Zraw.std(axis=0)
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
    )
    return IdentifiedModel(fit=fit, **model_args)
