"""Calibrate before you learn: fit a grey-box model's named parameters to recorded data.

A model may declare named parameters as ``params``, a mapping name -> nominal value,
that its ``f`` (and ``g``) read **at call time**, e.g. ``self.params["m_pole"]``::

    class Pendulum(gym_litmus.Model):
        nx, nu, nw, dt = 2, 1, 2, 0.05

        def __init__(self):
            self.params = {"length": 1.0, "damping": 0.1}

        def f(self, x, u, w):
            length, damping = self.params["length"], self.params["damping"]
            ...

Models without ``params`` keep working unchanged: nothing here is required by the rest
of the package. :func:`with_params` re-instantiates a model with other values (a
shallow copy whose ``params`` dict is replaced), and :func:`calibrate` fits the chosen
parameters by nonlinear least squares on the one-step state prediction error
``x_{k+1} - f(x_k, u_k, 0)``.

Two rules for model authors:

- ``f`` must read ``self.params`` each time it is called. A value cached in
  ``__init__`` (``self.m = params["m"]``, or a closure built there) is invisible to
  calibration; :func:`calibrate` detects a parameter that ``f`` does not depend on and
  says so.
- Anything else derived from the parameters in ``__init__`` (an LQR terminal cost in
  ``model.task``, say) is kept as it is by :func:`with_params`: updating it is the
  model author's business (rebuild the model from the calibrated values where it
  matters, e.g. ``CartPoleModel(**calibration.params)``).
- A ``__reduce__`` that rebuilds the model from its class alone (``return (MyModel, ())``)
  would drop a copy's params in worker processes; :func:`with_params` refuses such a
  model. The default pickle (no ``__reduce__``) carries them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from gym_litmus.data.trajectory import Trajectory, Transitions, episode_folds
from gym_litmus.errors import (
    DimensionMismatchError,
    InvalidArgumentError,
    InvalidModelError,
    InvalidTypeError,
    NoDataError,
    NonFiniteDataError,
    NonFiniteModelError,
)
from gym_litmus.model.approx import SYMBOLIC_LOCK, ApproxModel, ModelFunctions, validate_model
from gym_litmus.model.names import variable_names
from gym_litmus.model.params import _replace_params, declared_params, with_params
from gym_litmus.type_aliases import Array

__all__ = [
    "Calibration",
    "CalibrationSummary",
    "calibrate",
    "as_transitions",
    "MIN_TRANSITIONS_PER_PARAM",
]

#: :func:`calibrate` needs at least this many transitions per fitted parameter.
MIN_TRANSITIONS_PER_PARAM = 10
#: Levenberg-Marquardt stops when a step changes no scaled parameter by more than this
#: (relative), when the cost drops by less than ``FTOL`` (relative), or when the gradient
#: is orthogonal to the residual to within ``GTOL`` (MINPACK's tests).
XTOL, FTOL, GTOL = 1e-12, 1e-14, 1e-10
MAX_ITERATIONS = 200

#: Bounds per parameter: ``(lower, upper)``, either ``None`` for unbounded.
ParamBounds = Mapping[str, tuple[float | None, float | None]]


# --- parameters -----------------------------------------------------------------------
def as_transitions(data: object, name: str = "data") -> Transitions:
    """Transitions from a :class:`~gym_litmus.LitmusWrapper`, a sequence of trajectories, or transitions.

    Raises:
        InvalidTypeError: ``data`` is none of these.
        NoDataError: There is no transition.
        NonFiniteDataError: A value is NaN or infinite.
    """
    from gym_litmus.data.wrapper import LitmusWrapper

    if isinstance(data, LitmusWrapper):
        if not data.trajectories:
            raise NoDataError(f"{name} (a LitmusWrapper) holds no finished episode; record some first")
        out = data.transitions()
    elif isinstance(data, Transitions):
        out = data
        for key in ("x", "u", "x_next"):
            arr = np.asarray(getattr(out, key), dtype=float)
            bad = ~np.isfinite(arr).all(axis=1)
            if bad.any():
                row = int(np.argmax(bad))
                raise NonFiniteDataError(f"{name}.{key} has a non-finite value in row {row}: {arr[row].tolist()}")
    elif isinstance(data, Sequence) and not isinstance(data, (str, bytes)):
        if not all(isinstance(t, Trajectory) for t in data):
            raise InvalidTypeError(f"{name} must be a LitmusWrapper, a sequence of Trajectory, or Transitions")
        out = Transitions.from_trajectories(data)
    else:
        raise InvalidTypeError(
            f"{name} must be a LitmusWrapper, a sequence of Trajectory, or Transitions, got {type(data).__name__}"
        )
    if len(out) == 0:
        raise NoDataError(f"{name} holds no transition")
    return out


def _seed_sequence(seed: object) -> np.random.SeedSequence:
    if isinstance(seed, np.random.SeedSequence):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InvalidArgumentError(f"seed must be an int >= 0 or a numpy SeedSequence, got {seed!r}")
    return np.random.SeedSequence(int(seed))


def state_scale(fns: ModelFunctions, data: Transitions) -> Array:
    """Per state, the standard deviation of its one-step change (1 where it never changes)."""
    std = fns.difference(data.x_next, data.x).std(axis=0)
    return np.where(std > 0, std, 1.0)


# --- the traced model ---------------------------------------------------------------------
class _Traced:
    """``f(x, u, 0)`` and its Jacobian in the chosen parameters, as CasADi Functions of ``(x, u, p)``."""

    def __init__(self, model: ApproxModel, names: Sequence[str]) -> None:
        nx, nu, nw = int(model.nx), int(model.nu), int(model.nw)
        with SYMBOLIC_LOCK:
            syms = [ca.SX.sym(n) for n in names]
            traced = _replace_params(model, dict(zip(names, syms, strict=True)))
            x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.vertcat(*syms)
            try:
                x_next = ca.vertcat(traced.f(x, u, ca.DM.zeros(nw)))
            except Exception as exc:  # a model that cannot take symbolic params is a model error
                raise InvalidModelError(
                    f"model.f must accept CasADi symbols as its params (the values in model.params); tracing with "
                    f"symbols for {list(names)} raised {exc!r}; write f with CasADi operations on self.params[...]"
                ) from exc
            if x_next.shape != (nx, 1):
                raise DimensionMismatchError(f"model.f returned shape {x_next.shape}, expected ({nx}, 1)")
            unused = [n for n, s in zip(names, syms, strict=True) if not ca.depends_on(x_next, s)]
            if unused:
                raise InvalidModelError(
                    f"model.f does not depend on params {unused}: f must read self.params[...] each time it is "
                    "called (a value cached in __init__ cannot be calibrated), and the parameter must act on the state"
                )
            jac = ca.jacobian(x_next, p)
            self.fun = ca.Function("f_params", [x, u, p], [x_next, jac])
        self.nx, self.np = nx, len(names)
        self._mapped: dict[int, ca.Function] = {}

    def __call__(self, X: Array, U: Array, p: Array) -> tuple[Array, Array]:
        """Predictions ``(n, nx)`` and their Jacobians ``(n, nx, n_params)`` at the parameter values ``p``."""
        n = X.shape[0]
        fun = self._mapped.get(n)
        if fun is None:
            fun = self._mapped[n] = self.fun.map(n)
        pred, jac = fun(X.T, U.T, ca.DM(p))  # p is broadcast over the n columns
        pred = np.asarray(pred, dtype=float).T.reshape(n, self.nx)
        jac = np.asarray(jac, dtype=float).reshape(self.nx, n, self.np).transpose(1, 0, 2)
        return pred, jac


# --- the solver ---------------------------------------------------------------------------
@dataclass(frozen=True)
class _Fit:
    theta: Array
    residual: Array  # weighted, (n, nx)
    jac: Array  # of the weighted residual in theta, (n, nx, n_params)
    converged: bool
    iterations: int


def _problem(
    traced: _Traced, fns: ModelFunctions, data: Transitions, scale: Array, p_scale: Array
) -> Callable[[Array], tuple[Array, Array]]:
    """``theta -> (weighted residuals (n, nx), their Jacobian (n, nx, n_params))``, with ``p = p_scale * theta``."""

    def fun(theta: Array) -> tuple[Array, Array]:
        pred, jac = traced(data.x, data.u, p_scale * theta)
        r = fns.difference(data.x_next, pred) / scale
        return r, -jac * (p_scale[None, None, :] / scale[None, :, None])

    return fun


def _levenberg_marquardt(fun: Callable[[Array], tuple[Array, Array]], theta0: Array, lb: Array, ub: Array) -> _Fit:
    """Minimise ``|r(theta)|^2 / 2`` within the bounds ``lb <= theta <= ub`` (projected steps).

    Marquardt's diagonal scaling of the damping and Nielsen's update of it; a step whose
    residuals are not finite (a parameter driven where f is undefined) is rejected like
    one that does not lower the cost.
    """
    theta = theta0.copy()
    R, Jr = fun(theta)
    if not np.isfinite(R).all() or not np.isfinite(Jr).all():
        raise NonFiniteModelError(
            "model.f (or its derivative in the params) is not finite on the data at the nominal params"
        )
    r, J = R.ravel(), Jr.reshape(-1, theta.size)
    cost = 0.5 * float(r @ r)
    H, g = J.T @ J, J.T @ r
    mu, nu = 1e-3 * max(float(np.max(np.diag(H))), 1e-300), 2.0
    converged, iterations = False, 0
    for iterations in range(1, MAX_ITERATIONS + 1):  # noqa: B007  (the count is reported after the loop)
        # a component at a bound whose descent direction points outwards is held there
        held = ((theta <= lb) & (g > 0)) | ((theta >= ub) & (g < 0))
        col = np.sqrt(np.diag(H))
        g_free = np.where(held, 0.0, g)
        rn = math.sqrt(2 * cost)
        if rn == 0.0 or np.all(np.abs(g_free) <= GTOL * rn * np.where(col > 0, col, 1.0)):
            converged = True
            break
        D = np.maximum(np.diag(H), 1e-12 * max(float(np.max(np.diag(H))), 1e-300))
        step = np.zeros_like(theta)
        free = ~held
        step[free] = np.linalg.solve(H[np.ix_(free, free)] + mu * np.diag(D[free]), -g_free[free])
        new = np.clip(theta + step, lb, ub)
        d = new - theta
        if np.all(np.abs(d) <= XTOL * (np.abs(theta) + XTOL)):
            converged = True
            break
        R_new, Jr_new = fun(new)
        predicted = -float(g @ d + 0.5 * d @ H @ d)
        ok = np.isfinite(R_new).all() and np.isfinite(Jr_new).all()
        cost_new = 0.5 * float(np.sum(R_new**2)) if ok else math.inf
        gain = (cost - cost_new) / predicted if ok and predicted > 0 else -1.0
        if gain > 0:
            drop = cost - cost_new
            theta, R, Jr, cost = new, R_new, Jr_new, cost_new
            r, J = R.ravel(), Jr.reshape(-1, theta.size)
            H, g = J.T @ J, J.T @ r
            mu *= max(1 / 3, 1 - (2 * gain - 1) ** 3)
            nu = 2.0
            if drop <= FTOL * cost:
                converged = True
                break
        else:
            mu *= nu
            nu *= 2.0
            if not math.isfinite(mu) or mu > 1e300:
                break
    return _Fit(theta=theta, residual=R, jac=Jr, converged=converged, iterations=iterations)


#: A direction of the (correlation-form) Gauss-Newton Hessian with an eigenvalue below this
#: fraction of the largest is not informed by the data: a singular value of the weighted
#: Jacobian 1e5 times below the best-determined one.
UNIDENTIFIED_EIGENVALUE = 1e-10


def _unidentified(fit: _Fit, names: Sequence[str]) -> tuple[str, ...]:
    """Parameters the data cannot tell apart: those that load on an uninformed Hessian direction.

    In the pendulum, f depends on g/l and 1/(m l^2) only, so m, l and g are fitted as
    two combinations; each estimate alone is then arbitrary, however small its
    Gauss-Newton standard error (zero on noise-free data).
    """
    p = fit.jac.shape[2]
    J = fit.jac.reshape(-1, p)
    col = np.sqrt((J * J).sum(axis=0))
    if not np.all(col > 0):
        return tuple(n for n, c in zip(names, col, strict=True) if c == 0)  # f ignores it here
    Jn = J / col
    values, vectors = np.linalg.eigh(Jn.T @ Jn)
    weak = values < UNIDENTIFIED_EIGENVALUE * values.max()
    if not weak.any():
        return ()
    loading = np.abs(vectors[:, weak]).max(axis=1)
    return tuple(n for n, v in zip(names, loading, strict=True) if v > 0.1)


def _covariance(fit: _Fit) -> Array:
    """Covariance of ``theta`` from the Gauss-Newton approximation, with a residual variance per state.

    ``H^-1 (sum_i s_i^2 J_i' J_i) H^-1`` with ``H = J' J``, ``J_i`` the rows of state i and
    ``s_i^2`` the mean squared weighted residual of state i (times ``N / (N - p)``). With
    one variance for all states this is the textbook ``s^2 (J' J)^-1``.
    """
    n, nx, p = fit.jac.shape
    J = fit.jac.reshape(-1, p)
    dof = max(n * nx - p, 1)
    s2 = (fit.residual**2).sum(axis=0) / n * (n * nx / dof)
    H = J.T @ J
    col = np.sqrt(np.diag(H))
    cov = np.full((p, p), np.inf)
    ok = col > 0
    if not ok.any():
        return cov
    # in correlation form, so that params of very different sensitivity invert alike
    Dinv = 1.0 / col[ok]
    Hn = H[np.ix_(ok, ok)] * Dinv[:, None] * Dinv[None, :]
    M = sum(s2[i] * fit.jac[:, i, ok].T @ fit.jac[:, i, ok] for i in range(nx))
    Mn = M * Dinv[:, None] * Dinv[None, :]
    Hinv = np.linalg.pinv(Hn, rcond=1e-12, hermitian=True)
    cov_ok = (Hinv @ Mn @ Hinv) * Dinv[:, None] * Dinv[None, :]
    cov[np.ix_(ok, ok)] = cov_ok
    return cov


# --- the result ---------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrationSummary:
    """The part of a :class:`Calibration` a :class:`~gym_litmus.LitmusReport` keeps.

    Attributes:
        names: The calibrated parameters.
        estimates: Their estimates, in the order of ``names``.
        stderrs: Their standard errors (``inf`` where the data do not inform one).
        nominals: Their values before calibration.
        cv_rms_before: Per state, held-out one-step RMS error before calibration.
        cv_rms_after: The same after.
        n_transitions: Transitions fitted.
        converged: Whether the fit converged.
        at_bound: Parameters whose estimate ended on a bound.
        unidentified: Parameters the data cannot tell apart (only a combination of them
            is fixed); their standard errors are infinite.
    """

    names: tuple[str, ...]
    estimates: tuple[float, ...]
    stderrs: tuple[float, ...]
    nominals: tuple[float, ...]
    cv_rms_before: tuple[float, ...]
    cv_rms_after: tuple[float, ...]
    n_transitions: int
    converged: bool
    at_bound: tuple[str, ...] = ()
    unidentified: tuple[str, ...] = ()

    def describe(self) -> str:
        """``m_pole = 0.13 ± 0.004 (was 0.1), ...``."""
        text = ", ".join(
            f"{n} = {_estimate(v, se)} (was {nom:.4g})"
            for n, v, se, nom in zip(self.names, self.estimates, self.stderrs, self.nominals, strict=True)
        )
        if self.unidentified:
            text += (
                f"; the data fix only a combination of {', '.join(self.unidentified)}, not each one: any values "
                "with the same combination predict the same"
            )
        return text


@dataclass(frozen=True)
class Calibration:
    """What :func:`calibrate` found.

    Attributes:
        model: The calibrated model: a :func:`with_params` copy of the input with the
            estimates (left out of equality).
        params: Name -> estimate.
        stderr: Name -> standard error of the estimate (``inf`` for a parameter the data
            do not inform). From the Gauss-Newton covariance ``H^-1 M H^-1``,
            ``H = J'J`` of the weighted residuals ``J``, ``M = sum_i s_i^2 J_i'J_i`` with
            ``s_i^2`` each state's mean squared weighted residual: the textbook
            ``s^2 (J'J)^-1`` when every state has the same residual variance, and right
            also when they differ (a noise-free state beside a noisy one). It assumes the
            residuals at the estimate are zero-mean, independent across transitions
            (process noise; noise on the measured state ``x_k`` biases the estimate, as
            in any errors-in-variables regression), of one variance per state, that the
            model's structure is right (otherwise it is the spread of the best fit, not
            the distance to a truth), and that ``f`` is close to linear in the
            parameters within a few standard errors. It ignores the bounds.
        nominal: Name -> the value before calibration.
        rms_before: Per state, RMS one-step error ``x_{k+1} - f(x_k, u_k, 0)`` at the
            nominal values, on all data.
        rms_after: The same at the estimates (in-sample).
        cv_rms_before: Per state, RMS one-step error of the nominal values on held-out
            episodes. Nothing is fitted before calibration, so this is ``rms_before``.
        cv_rms_after: Per state, RMS one-step error on each held-out fold of the
            parameters fitted to the other folds (:func:`episode_folds`).
        n_transitions: Transitions fitted.
        seconds: Wall time, cross-validation included (left out of equality).
        converged: Whether Levenberg-Marquardt met a convergence test on all data.
        n_episodes: Episodes in the data.
        n_folds: Folds of the cross-validation.
        iterations: Levenberg-Marquardt iterations on all data.
        state_scale: Per state, the weight's denominator: the standard deviation of the
            state's one-step change, so states of different units count alike.
        at_bound: Names of estimates that ended on a bound (their ``stderr`` does not
            describe them).
        unidentified: Names of parameters the data cannot tell apart (they load on a
            direction the data do not inform, :data:`UNIDENTIFIED_EIGENVALUE`): only a
            combination of them is fixed, so each estimate alone means nothing; their
            ``stderr`` is ``inf``.
    """

    model: ApproxModel = field(compare=False, repr=False)
    params: dict[str, float]
    stderr: dict[str, float]
    nominal: dict[str, float]
    rms_before: tuple[float, ...]
    rms_after: tuple[float, ...]
    cv_rms_before: tuple[float, ...]
    cv_rms_after: tuple[float, ...]
    n_transitions: int
    seconds: float = field(compare=False)
    converged: bool = True
    n_episodes: int = 1
    n_folds: int = 0
    iterations: int = 0
    state_scale: tuple[float, ...] = ()
    at_bound: tuple[str, ...] = ()
    unidentified: tuple[str, ...] = ()

    @property
    def summary(self) -> CalibrationSummary:
        """What a report keeps of the calibration (no model; tuples in the order of the names)."""
        names = tuple(self.params)
        return CalibrationSummary(
            names=names,
            estimates=tuple(float(self.params[n]) for n in names),
            stderrs=tuple(float(self.stderr[n]) for n in names),
            nominals=tuple(float(self.nominal[n]) for n in names),
            cv_rms_before=tuple(float(v) for v in self.cv_rms_before),
            cv_rms_after=tuple(float(v) for v in self.cv_rms_after),
            n_transitions=int(self.n_transitions),
            converged=bool(self.converged),
            at_bound=tuple(self.at_bound),
            unidentified=tuple(self.unidentified),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (no model; an infinite standard error as ``None``)."""
        return {
            "params": dict(self.params),
            "stderr": {k: (v if math.isfinite(v) else None) for k, v in self.stderr.items()},
            "nominal": dict(self.nominal),
            "rms_before": list(self.rms_before),
            "rms_after": list(self.rms_after),
            "cv_rms_before": list(self.cv_rms_before),
            "cv_rms_after": list(self.cv_rms_after),
            "n_transitions": self.n_transitions,
            "seconds": self.seconds,
            "converged": self.converged,
            "n_episodes": self.n_episodes,
            "n_folds": self.n_folds,
            "iterations": self.iterations,
            "state_scale": list(self.state_scale),
            "at_bound": list(self.at_bound),
            "unidentified": list(self.unidentified),
        }

    def __str__(self) -> str:
        status = f"converged in {self.iterations} iterations" if self.converged else "NOT converged"
        lines = [
            f"Calibration of {len(self.params)} parameter(s) on {self.n_transitions} transitions "
            f"({self.n_episodes} episodes), {status}, {self.seconds:.2f} s"
        ]
        width = max(len(k) for k in self.params)
        for k, v in self.params.items():
            note = "  (at a bound)" if k in self.at_bound else ""
            lines.append(f"  {k:<{width}} = {_estimate(v, self.stderr[k])} (was {self.nominal[k]:.6g}){note}")
        lines.append(f"  one-step RMS error per state, held out ({self.n_folds} folds by episode), before -> after:")
        names = variable_names(self.model)
        for j, (b, a) in enumerate(zip(self.cv_rms_before, self.cv_rms_after, strict=True)):
            lines.append(f"    {names.state(j, unit=True)}: {b:.3g} -> {a:.3g}")
        return "\n".join(lines)


def _estimate(value: float, se: float) -> str:
    """``value ± se`` with the value to the precision its standard error gives (2 digits of it)."""
    if not math.isfinite(se):
        return f"{value:.6g} ± inf"
    if se <= 0:
        return f"{value:.6g} ± 0"
    digits = int(math.floor(math.log10(abs(value)))) - int(math.floor(math.log10(se))) + 2 if value else 2
    digits = min(max(digits, 2), 12)
    return f"{value:.{digits}g} ± {se:.2g}"


# --- calibrate ----------------------------------------------------------------------------
def _chosen(declared: dict[str, float], params: str | Sequence[str] | None) -> list[str]:
    if params is None:
        return list(declared)
    names = [params] if isinstance(params, str) else list(params)
    if not names:
        raise InvalidArgumentError("params must name at least one parameter (or be None for all declared)")
    for n in names:
        if not isinstance(n, str) or n not in declared:
            raise InvalidArgumentError(f"params: unknown parameter {n!r}; the model declares {sorted(declared)}")
    if len(set(names)) != len(names):
        raise InvalidArgumentError(f"params names a parameter twice: {names}")
    return names


def _bounds(names: list[str], nominal: Array, bounds: ParamBounds | None) -> tuple[Array, Array]:
    lb, ub = np.full(len(names), -np.inf), np.full(len(names), np.inf)
    if bounds is None:
        return lb, ub
    if not isinstance(bounds, Mapping):
        raise InvalidTypeError(f"bounds must be a mapping name -> (lower, upper), got {type(bounds).__name__}")
    for key, pair in bounds.items():
        if key not in names:
            raise InvalidArgumentError(f"bounds: {key!r} is not a parameter being calibrated ({names})")
        try:
            lo, hi = pair
        except (TypeError, ValueError) as exc:
            raise InvalidArgumentError(f"bounds[{key!r}] must be a pair (lower, upper), got {pair!r}") from exc
        j = names.index(key)
        lo_v = -np.inf if lo is None else float(lo)
        hi_v = np.inf if hi is None else float(hi)
        if math.isnan(lo_v) or math.isnan(hi_v) or not lo_v < hi_v:
            raise InvalidArgumentError(f"bounds[{key!r}] must have lower < upper, got {pair!r}")
        if not lo_v <= nominal[j] <= hi_v:
            raise InvalidArgumentError(
                f"bounds[{key!r}] = {pair!r} does not contain the nominal value {float(nominal[j])!r}, where "
                "calibration starts"
            )
        lb[j], ub[j] = lo_v, hi_v
    return lb, ub


def calibrate(
    model: ApproxModel,
    data: object,
    params: str | Sequence[str] | None = None,
    bounds: ParamBounds | None = None,
    *,
    seed: int | np.random.SeedSequence = 0,
    n_folds: int = 5,
) -> Calibration:
    """Fit a model's declared parameters to measured transitions (nonlinear least squares).

    Minimises ``sum_k sum_i (r_ki / s_i)^2`` over the chosen parameters, where
    ``r_k = x_{k+1} - f(x_k, u_k, 0)`` is the one-step state prediction error (angles
    modulo 2 pi where ``model.angle_states`` says so) and ``s_i`` the standard deviation
    of state i's one-step change, so states of different units count alike. ``f`` is
    traced once with the parameters as CasADi symbols, and the problem solved by
    Levenberg-Marquardt in parameters scaled by their nominal values (so that a mass of
    0.1 and a rate constant of 1e9 are alike to the solver), starting from the nominal
    values, within ``bounds``. The fit is then repeated on ``n_folds`` folds of whole
    episodes (:func:`episode_folds`) to give the one-step error on held-out episodes
    before and after.

    Args:
        model: A model that declares ``params`` (name -> nominal value) read by ``f`` at
            call time.
        data: A :class:`~gym_litmus.LitmusWrapper` (its finished episodes), a sequence of
            :class:`~gym_litmus.Trajectory`, or :class:`~gym_litmus.Transitions`.
        params: Names to fit (one name or several); ``None``: all declared. The others
            keep their values.
        bounds: Name -> ``(lower, upper)`` (``None`` for an open side); each must contain
            the nominal value. Unbounded by default.
        seed: Deals the episodes to the cross-validation folds.
        n_folds: Cross-validation folds (fewer when there are fewer episodes:
            leave-one-episode-out).

    Returns:
        A :class:`Calibration`; ``calibration.model`` is the calibrated copy.

    Raises:
        InvalidModelError: ``model`` declares no ``params``, or ``f`` cannot take them as
            CasADi symbols, or does not depend on one of them.
        InvalidArgumentError: An unknown parameter name, bad ``bounds`` (not containing
            the nominal value, lower not below upper), or a bad ``seed``/``n_folds``.
        NoDataError: Fewer than :data:`MIN_TRANSITIONS_PER_PARAM` transitions per
            fitted parameter.
        DimensionMismatchError: The data's states or inputs do not have the model's size.
    """
    t0 = time.perf_counter()
    validate_model(model)
    declared = declared_params(model)
    names = _chosen(declared, params)
    nominal = np.array([declared[n] for n in names])
    lb_p, ub_p = _bounds(names, nominal, bounds)
    if isinstance(n_folds, bool) or not isinstance(n_folds, (int, np.integer)) or n_folds < 2:
        raise InvalidArgumentError(f"n_folds must be an int >= 2, got {n_folds!r}")
    rng = np.random.default_rng(_seed_sequence(seed))
    trans = as_transitions(data)
    fns = ModelFunctions(model)
    if trans.x.shape[1] != fns.nx or trans.x_next.shape[1] != fns.nx or trans.u.shape[1] != fns.nu:
        raise DimensionMismatchError(
            f"data has states of size {trans.x.shape[1]} and inputs of size {trans.u.shape[1]}; the model has "
            f"nx = {fns.nx}, nu = {fns.nu}"
        )
    need = MIN_TRANSITIONS_PER_PARAM * len(names)
    if len(trans) < need:
        raise NoDataError(
            f"data holds {len(trans)} transitions; calibrating {len(names)} parameter(s) needs at least {need} "
            f"({MIN_TRANSITIONS_PER_PARAM} per parameter): record more episodes"
        )
    # each parameter in units of its nominal value (1 where the nominal is 0)
    p_scale = np.where(nominal != 0, np.abs(nominal), 1.0)
    theta0, lb, ub = nominal / p_scale, lb_p / p_scale, ub_p / p_scale
    traced = _Traced(model, names)

    def fit(rows: Transitions) -> tuple[_Fit, Array]:
        scale = state_scale(fns, rows)
        return _levenberg_marquardt(_problem(traced, fns, rows, scale, p_scale), theta0, lb, ub), scale

    full, scale = fit(trans)
    estimate = full.theta * p_scale
    se = np.sqrt(np.clip(np.diag(_covariance(full)), 0.0, np.inf)) * p_scale
    unidentified = _unidentified(full, names)
    se[[names.index(n) for n in unidentified]] = np.inf  # the data fix only a combination of them

    def residuals(rows: Transitions, p: Array) -> Array:
        return fns.difference(rows.x_next, traced(rows.x, rows.u, p)[0])

    before = residuals(trans, nominal)
    after = residuals(trans, estimate)
    folds = episode_folds(trans.episode, int(n_folds), rng)
    held_out = np.empty_like(before)
    for held in folds:
        fold_fit, _ = fit(_rows(trans, ~held))
        held_out[held] = residuals(_rows(trans, held), fold_fit.theta * p_scale)
    calibrated = with_params(model, **{n: float(v) for n, v in zip(names, estimate, strict=True)})
    at_bound = tuple(n for n, v, lo, hi in zip(names, estimate, lb_p, ub_p, strict=True) if v <= lo or v >= hi)

    def rms(r: Array) -> tuple[float, ...]:
        return tuple(float(v) for v in np.sqrt(np.mean(r**2, axis=0)))

    return Calibration(
        model=calibrated,
        params={n: float(v) for n, v in zip(names, estimate, strict=True)},
        stderr={n: float(v) for n, v in zip(names, se, strict=True)},
        nominal={n: float(v) for n, v in zip(names, nominal, strict=True)},
        rms_before=rms(before),
        rms_after=rms(after),
        cv_rms_before=rms(before),
        cv_rms_after=rms(held_out),
        n_transitions=len(trans),
        seconds=time.perf_counter() - t0,
        converged=bool(full.converged),
        n_episodes=len(np.unique(trans.episode)),
        n_folds=len(folds),
        iterations=full.iterations,
        state_scale=tuple(float(v) for v in scale),
        at_bound=at_bound,
        unidentified=unidentified,
    )


def _rows(data: Transitions, mask: np.ndarray) -> Transitions:
    return Transitions(
        x=data.x[mask], u=data.u[mask], x_next=data.x_next[mask], y_next=data.y_next[mask], episode=data.episode[mask]
    )
