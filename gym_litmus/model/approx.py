"""The approximate model protocol, the control task, and helpers to build both.

A model follows python-control's ``nlsys(updfcn, outfcn)``: a discrete-time update
``f(x, u, w) -> x_next`` and an output map ``g(x, u, w) -> y``. Both must be written
with operations CasADi can trace (``casadi.sin``, ``casadi.vertcat``, arithmetic), so
one definition serves the MPC (symbolic) and the simulations (numeric, through a
compiled :class:`ModelFunctions`).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol, cast, runtime_checkable

import casadi as ca
import numpy as np
import scipy.linalg

from gym_litmus.errors import DimensionMismatchError, InvalidArgumentError, InvalidModelError, InvalidTypeError
from gym_litmus.model.fastcall import NumpyCall, evaluate_dense
from gym_litmus.type_aliases import Array, StageCost, Symbolic, TerminalCost

__all__ = [
    "ApproxModel",
    "Model",
    "ODEModel",
    "ProcessNoiseModel",
    "ControlTask",
    "ModelFunctions",
    "QuadraticCost",
    "discretize",
    "DiscreteUpdate",
    "lqr_terminal_cost",
    "validate_model",
]

#: Held while CasADi expressions are built in a thread that may run beside others (a
#: thread pool running kappa chunks): CasADi's symbolic core is not thread-safe, and two
#: threads tracing models at once crashed the interpreter (SIGSEGV in ``jacobian``).
#: Evaluating finished Functions needs no lock.
SYMBOLIC_LOCK = threading.RLock()

if hasattr(os, "register_at_fork"):
    # A process forked while another thread holds the lock (a background compile generating
    # its C code) would inherit it held, and hang at its first expression: a fork waits for it.
    os.register_at_fork(
        before=SYMBOLIC_LOCK.acquire, after_in_parent=SYMBOLIC_LOCK.release, after_in_child=SYMBOLIC_LOCK.release
    )


@runtime_checkable
class ApproxModel(Protocol):
    """What gym_litmus needs of an approximate model.

    Attributes:
        nx: State dimension.
        nu: Input dimension.
        nw: Disturbance dimension.
        dt: Sample time in seconds.
    """

    nx: int
    nu: int
    nw: int
    dt: float

    def f(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        """Discrete-time update ``x_next = f(x, u, w)``."""
        ...

    def g(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        """Output map ``y = g(x, u, w)``."""
        ...


class Model:
    """Convenience base class for :class:`ApproxModel` implementations.

    Subclasses set ``nx``, ``nu``, ``nw``, ``dt`` and implement :meth:`f`. The output
    map defaults to the identity (the state is measured). A model whose disturbance
    enters additively, ``f(x, u, w) = f(x, u, 0) + E w``, should set
    ``disturbance_matrix = E``; identification then maps residuals onto ``w`` with the
    pseudo-inverse of ``E`` instead of a per-sample least-squares fit.

    ``angle_states`` lists the state components that are angles: measured and predicted
    values of those are compared modulo 2 pi, so that an angle the env reports wrapped
    (through ``atan2``, say) while the model lets it run on past pi is not a 2 pi
    "disturbance".

    Optional, for reports a person reads (:mod:`gym_litmus.model.names`): ``state_names`` and
    ``input_names`` (one string per component) and ``state_units`` and ``input_units``
    (``""`` for none); without them states are ``x0, x1, ...`` and inputs ``u0, ...``.
    """

    nx: int
    nu: int
    nw: int
    dt: float
    disturbance_matrix: Array | None = None
    angle_states: tuple[int, ...] = ()
    #: Optional control task, used by :func:`gym_litmus.check` when none is passed.
    task: ControlTask | None = None

    def f(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        raise NotImplementedError

    def g(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        return x


def discretize(
    ode: Callable[[Symbolic, Symbolic, Symbolic], Symbolic],
    dt: float,
    method: Literal["rk4", "euler"] = "rk4",
    substeps: int = 1,
) -> Callable[[Symbolic, Symbolic, Symbolic], Symbolic]:
    """Turn a continuous-time ODE ``xdot = ode(x, u, w)`` into a discrete update.

    ``u`` and ``w`` are held constant over the sample (zero-order hold).

    Args:
        ode: Right-hand side, written with CasADi-compatible operations.
        dt: Sample time in seconds, > 0.
        method: ``"rk4"`` (classic Runge-Kutta) or ``"euler"`` (explicit Euler).
        substeps: Integration steps per sample, >= 1.

    Returns:
        ``f(x, u, w) -> x_next``.
    """
    if not callable(ode):
        raise InvalidTypeError(f"ode must be callable, got {type(ode).__name__}")
    if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
        raise InvalidArgumentError(f"dt must be a positive finite number, got {dt!r}")
    if method not in ("rk4", "euler"):
        raise InvalidArgumentError(f"method must be 'rk4' or 'euler', got {method!r}")
    if not (isinstance(substeps, int) and substeps >= 1):
        raise InvalidArgumentError(f"substeps must be an int >= 1, got {substeps!r}")
    return DiscreteUpdate(ode, float(dt), method, substeps)


@dataclass(frozen=True)
class DiscreteUpdate:
    """``f(x, u, w)``: one sample of an ODE, integrated with zero-order hold.

    A dataclass rather than a closure so that a model built from it pickles into
    process-pool and Dask workers (as long as ``ode`` itself pickles: a module-level
    function or a picklable callable object, not a lambda).
    """

    ode: Callable[[Symbolic, Symbolic, Symbolic], Symbolic]
    dt: float
    method: Literal["rk4", "euler"] = "rk4"
    substeps: int = 1

    def __call__(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        h, ode = self.dt / self.substeps, self.ode
        for _ in range(self.substeps):
            if self.method == "euler":
                x = x + h * ode(x, u, w)
            else:
                k1 = ode(x, u, w)
                k2 = ode(x + h / 2 * k1, u, w)
                k3 = ode(x + h / 2 * k2, u, w)
                k4 = ode(x + h * k3, u, w)
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x


class ODEModel(Model):
    """A :class:`Model` built from a continuous-time ODE.

    Args:
        ode: ``xdot = ode(x, u, w)`` with CasADi-compatible operations.
        nx: State dimension.
        nu: Input dimension.
        nw: Disturbance dimension.
        dt: Sample time in seconds.
        method: ``"rk4"`` or ``"euler"``.
        substeps: Integration steps per sample.
        output: Optional output map ``g(x, u, w)``; identity when omitted.
        disturbance_matrix: ``E`` when the *discrete* update is ``f(x,u,0) + E w``.
        task: Optional :class:`ControlTask`.
        angle_states: State components that are angles (compared modulo 2 pi).
    """

    def __init__(
        self,
        ode: Callable[[Symbolic, Symbolic, Symbolic], Symbolic],
        nx: int,
        nu: int,
        nw: int,
        dt: float,
        *,
        method: Literal["rk4", "euler"] = "rk4",
        substeps: int = 1,
        output: Callable[[Symbolic, Symbolic, Symbolic], Symbolic] | None = None,
        disturbance_matrix: Array | None = None,
        task: ControlTask | None = None,
        angle_states: tuple[int, ...] = (),
    ) -> None:
        self.nx, self.nu, self.nw, self.dt = nx, nu, nw, float(dt)
        self.angle_states = tuple(angle_states)
        self._step = discretize(ode, dt, method, substeps)
        self._output = output
        self.disturbance_matrix = None if disturbance_matrix is None else np.asarray(disturbance_matrix, float)
        self.task = task

    def f(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        return self._step(x, u, w)

    def g(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        return x if self._output is None else self._output(x, u, w)


@dataclass(frozen=True)
class QuadraticCost:
    """``l(x, u) = (x - x_ref)' Q (x - x_ref) + (u - u_ref)' R (u - u_ref)``, >= 0 for PSD Q, R.

    A dataclass rather than a closure so that tasks pickle into worker processes.
    """

    Q: tuple[tuple[float, ...], ...]
    R: tuple[tuple[float, ...], ...]
    x_ref: tuple[float, ...] | None = None
    u_ref: tuple[float, ...] | None = None

    @classmethod
    def from_arrays(cls, Q: Array, R: Array, x_ref: Array | None = None, u_ref: Array | None = None) -> QuadraticCost:
        Q, R = np.atleast_2d(np.asarray(Q, float)), np.atleast_2d(np.asarray(R, float))
        for name, M in (("Q", Q), ("R", R)):
            if M.shape[0] != M.shape[1]:
                raise DimensionMismatchError(f"{name} must be square, got shape {M.shape}")
            if np.min(np.linalg.eigvalsh((M + M.T) / 2)) < -1e-12:
                raise InvalidArgumentError(f"{name} must be positive semidefinite, got {M.tolist()}")

        def tup(v: Array | None) -> tuple[float, ...] | None:
            return None if v is None else tuple(float(e) for e in np.ravel(v))

        return cls(tuple(map(tuple, Q.tolist())), tuple(map(tuple, R.tolist())), tup(x_ref), tup(u_ref))

    def __post_init__(self) -> None:
        # A reference of the wrong length would be broadcast by CasADi: a cost about another target.
        for ref, matrix, what in (("x_ref", "Q", "states"), ("u_ref", "R", "inputs")):
            value, size = getattr(self, ref), len(getattr(self, matrix))
            if value is not None and len(value) != size:
                raise DimensionMismatchError(
                    f"QuadraticCost.{ref} has {len(value)} entries but {matrix} is {size}x{size}: one per {what[:-1]}"
                )

    def check_dimensions(self, nx: int, nu: int, name: str = "task.stage_cost", *, inputs: bool = True) -> None:
        """Raise :class:`DimensionMismatchError` unless ``Q`` is ``nx x nx`` and (``inputs``) ``R`` ``nu x nu``."""
        for matrix, size, what in (("Q", nx, "nx"), ("R", nu, "nu"))[: 2 if inputs else 1]:
            rows = getattr(self, matrix)
            if len(rows) != size or any(len(r) != size for r in rows):
                raise DimensionMismatchError(
                    f"{name}.{matrix} is {len(rows)}x{len(rows[0]) if rows else 0}, expected model.{what} = "
                    f"{size} square"
                )

    def __call__(self, x: Symbolic, u: Symbolic | None = None) -> Symbolic:
        """Evaluate; with ``u`` omitted only the state term (a terminal cost)."""
        dx = x if self.x_ref is None else x - ca.DM(self.x_ref)
        cost = ca.bilin(ca.DM(self.Q), dx, dx)
        if u is None:
            return cost
        du = u if self.u_ref is None else u - ca.DM(self.u_ref)
        return cost + ca.bilin(ca.DM(self.R), du, du)


@dataclass(frozen=True)
class ControlTask:
    """The control problem both MPCs solve and the cost ``J`` that scores them.

    Attributes:
        u_lb: Input lower bounds, shape ``(nu,)``.
        u_ub: Input upper bounds, shape ``(nu,)``.
        x0_lb: Lower corner of the initial-state box X0, shape ``(nx,)``.
        x0_ub: Upper corner of X0.
        stage_cost: ``l(x, u) >= 0``, CasADi-compatible. ``J`` is the sum of stage costs
            over an episode.
        horizon: MPC prediction horizon ``N``.
        n_steps: Closed-loop episode length for the knowledge-advantage test.
        terminal_cost: Optional ``V(x)`` added at the end of each MPC horizon (not to J).
        x_lb: Optional state lower bounds (hard constraints in the MPC).
        x_ub: Optional state upper bounds.
    """

    u_lb: tuple[float, ...]
    u_ub: tuple[float, ...]
    x0_lb: tuple[float, ...]
    x0_ub: tuple[float, ...]
    stage_cost: StageCost
    horizon: int = 20
    n_steps: int = 200
    terminal_cost: TerminalCost | None = None
    x_lb: tuple[float, ...] | None = None
    x_ub: tuple[float, ...] | None = None
    # Derived arrays, kept out of equality and repr.
    _arrays: dict[str, Array] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("u_lb", "u_ub", "x0_lb", "x0_ub", "x_lb", "x_ub"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, (str, bytes)) or any(isinstance(e, (str, bytes)) for e in np.ravel(np.asarray(v, object))):
                raise InvalidTypeError(f"{name} must be numbers, got {v!r}")
            try:
                arr = np.atleast_1d(np.asarray(v, dtype=float))
            except (TypeError, ValueError) as exc:
                raise InvalidTypeError(f"{name} must be numbers, got {v!r}") from exc
            if arr.ndim != 1 or np.isnan(arr).any():
                raise InvalidArgumentError(f"{name} must be a 1-D array without NaN, got {v!r}")
            object.__setattr__(self, name, tuple(arr.tolist()))
            self._arrays[name] = arr
        for lo, hi in (("u_lb", "u_ub"), ("x0_lb", "x0_ub"), ("x_lb", "x_ub")):
            a, b = self._arrays.get(lo), self._arrays.get(hi)
            if a is None and b is None:
                continue
            if a is None or b is None:
                raise InvalidArgumentError(f"{lo} and {hi} must be given together")
            if a.shape != b.shape:
                raise DimensionMismatchError(f"{lo} has shape {a.shape} but {hi} has shape {b.shape}")
            if np.any(a > b):
                raise InvalidArgumentError(f"{lo} must be <= {hi} elementwise, got {a.tolist()} > {b.tolist()}")
        for name in ("u_lb", "x0_lb"):
            if (
                not np.isfinite(self._arrays[name]).all()
                or not np.isfinite(self._arrays[name.replace("lb", "ub")]).all()
            ):
                raise InvalidArgumentError(f"{name}/{name.replace('lb', 'ub')} must be finite")
        if not callable(self.stage_cost):
            raise InvalidTypeError(f"stage_cost must be callable, got {type(self.stage_cost).__name__}")
        if self.terminal_cost is not None and not callable(self.terminal_cost):
            raise InvalidTypeError(f"terminal_cost must be callable or None, got {type(self.terminal_cost).__name__}")
        for name in ("horizon", "n_steps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 1):
                raise InvalidArgumentError(f"{name} must be an int >= 1, got {v!r}")

    def array(self, name: str) -> Array | None:
        """The named bound as a numpy array (``None`` when unset)."""
        return self._arrays.get(name)

    def check_dimensions(self, nx: int, nu: int) -> None:
        """Raise :class:`DimensionMismatchError` if a bound's length is not the model's ``nx``/``nu``."""
        for name, size, what in (
            ("u_lb", nu, "nu"),
            ("u_ub", nu, "nu"),
            ("x0_lb", nx, "nx"),
            ("x0_ub", nx, "nx"),
            ("x_lb", nx, "nx"),
            ("x_ub", nx, "nx"),
        ):
            arr = self.array(name)
            if arr is not None and arr.shape != (size,):
                raise DimensionMismatchError(f"task.{name} has {arr.size} entries, expected model.{what} = {size}")
        for name in ("stage_cost", "terminal_cost"):
            cost = getattr(self, name, None)
            if isinstance(cost, QuadraticCost):  # a terminal cost uses only its state term
                cost.check_dimensions(nx, nu, f"task.{name}", inputs=name == "stage_cost")

    def stage_cost_function(self, nx: int, nu: int) -> ca.Function:
        """The stage cost as a CasADi Function ``l(x, u)`` (map it for batches)."""
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        return ca.Function("l", [x, u], [self.stage_cost(x, u)])

    def replace(self, **changes: object) -> ControlTask:
        """A copy with some fields changed (like :func:`dataclasses.replace`)."""
        import dataclasses

        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


class ProcessNoiseModel(Model):
    """``model`` with additive process noise on every state: ``f(x, u, w) = model.f(x, u, []) + w``.

    The litmus test prices knowledge of the disturbance ``w`` and identifies its box W from
    the data, so it needs a model with a disturbance input. A model written without one
    (``nw = 0``: "the plant is exactly f") gets it here. On a plant that the model predicts
    exactly, the identified W is ``{0}``, kappa is 0 and the verdict is that model-based
    control is sufficient; on any other plant, ``w`` is the one-step model error, as the
    README's models have it. Names, units, angle states and the task are the model's.

    Args:
        model: An :class:`ApproxModel` with ``nw = 0``.

    Raises:
        InvalidModelError: ``model`` is not a model or already has a disturbance input.
    """

    def __init__(self, model: ApproxModel) -> None:
        validate_model(model)
        if int(model.nw) != 0:
            raise InvalidModelError(f"model already has a disturbance input (nw = {model.nw}); use it as it is")
        self.model = model
        self.nx, self.nu, self.nw, self.dt = int(model.nx), int(model.nu), int(model.nx), float(model.dt)
        self.disturbance_matrix = np.eye(self.nx)
        self.angle_states = tuple(getattr(model, "angle_states", ()))
        self.task = getattr(model, "task", None)
        for name in ("state_names", "input_names", "state_units", "input_units"):
            if hasattr(model, name):
                setattr(self, name, getattr(model, name))

    def f(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        return self.model.f(x, u, _no_disturbance(x)) + w

    def g(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        return self.model.g(x, u, _no_disturbance(x))


def _no_disturbance(x: Symbolic) -> Symbolic:
    """The empty ``w`` of a model with ``nw = 0``, of ``x``'s symbolic kind."""
    return ca.SX(0, 1) if isinstance(x, ca.SX) else ca.MX(0, 1)


def validate_model(model: object, name: str = "model") -> ApproxModel:
    """Check that ``model`` satisfies :class:`ApproxModel`; raise a clear error if not."""
    for attr in ("nx", "nu", "nw"):
        v = getattr(model, attr, None)
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < (1 if attr != "nw" else 0):
            raise InvalidModelError(f"{name}.{attr} must be a positive int, got {v!r}")
    dt = getattr(model, "dt", None)
    if not isinstance(dt, (int, float)) or not np.isfinite(dt) or dt <= 0:
        raise InvalidModelError(f"{name}.dt must be a positive finite float, got {dt!r}")
    for meth in ("f", "g"):
        if not callable(getattr(model, meth, None)):
            raise InvalidModelError(f"{name}.{meth} must be a method f(x, u, w), got {getattr(model, meth, None)!r}")
    return model  # type: ignore[return-value]


class ModelFunctions:
    """Compiled CasADi functions of a model: f, g and their batched (mapped) forms.

    Tracing the model once with SX symbols checks its dimensions and gives numeric
    evaluation through CasADi, so user code is written once.
    """

    def __init__(self, model: ApproxModel) -> None:
        validate_model(model)
        self.model = model
        nx, nu, nw = int(model.nx), int(model.nu), int(model.nw)
        x, u, w = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("w", nw)
        try:
            x_next = ca.vertcat(model.f(x, u, w))
            y = ca.vertcat(model.g(x, u, w))
        except Exception as exc:  # a model that CasADi cannot trace is a model error
            raise InvalidModelError(
                f"model.f/model.g must accept CasADi SX symbols (x: {nx}, u: {nu}, w: {nw}); tracing raised {exc!r}"
            ) from exc
        if x_next.shape != (nx, 1):
            raise DimensionMismatchError(f"model.f returned shape {x_next.shape}, expected ({nx}, 1) for nx={nx}")
        if y.shape[1] != 1:
            raise DimensionMismatchError(f"model.g must return a vector, got shape {y.shape}")
        self.nx, self.nu, self.nw, self.ny = nx, nu, nw, int(y.shape[0])
        self.f = ca.Function("f", [x, u, w], [x_next], ["x", "u", "w"], ["x_next"])
        self.g = ca.Function("g", [x, u, w], [y], ["x", "u", "w"], ["y"])
        self.jac_f_w = ca.Function("jac_f_w", [x, u, w], [ca.jacobian(x_next, w)])
        self._step = NumpyCall(ca.Function("f_dense", [x, u, w], [ca.densify(x_next)]))
        self._g_dense = ca.Function("g_dense", [x, u, w], [ca.densify(y)])
        self.disturbance_matrix = self._additive_matrix(model, x_next, x, u, w)
        angles = getattr(model, "angle_states", ()) or ()
        try:
            self.angle_states = tuple(int(i) for i in angles)
        except (TypeError, ValueError) as exc:
            raise InvalidModelError(f"model.angle_states must be a tuple of state indices, got {angles!r}") from exc
        if any(not 0 <= i < nx for i in self.angle_states):
            raise InvalidModelError(f"model.angle_states must index states 0..{nx - 1}, got {angles!r}")

    def difference(self, a: Array, b: Array) -> Array:
        """``a - b`` for rows of states, angle components wrapped into ``[-pi, pi)``."""
        d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
        if self.angle_states:
            idx = list(self.angle_states)
            d[..., idx] = (d[..., idx] + np.pi) % (2 * np.pi) - np.pi
        return d

    def _additive_matrix(self, model: ApproxModel, x_next: ca.SX, x: ca.SX, u: ca.SX, w: ca.SX) -> Array | None:
        E = getattr(model, "disturbance_matrix", None)
        if E is None:
            return None
        E = np.atleast_2d(np.asarray(E, dtype=float))
        if E.shape != (self.nx, self.nw):
            raise DimensionMismatchError(
                f"model.disturbance_matrix has shape {E.shape}, expected (nx, nw) = ({self.nx}, {self.nw})"
            )
        # The claim f = f(x,u,0) + E w must hold: the Jacobian in w must be E and constant.
        J = ca.jacobian(x_next, w)
        if ca.depends_on(J, ca.vertcat(x, u, w)):
            raise InvalidModelError("model.disturbance_matrix is set but f depends on w nonlinearly")
        J_num = np.array(ca.Function("J", [], [J])()["o0"]) if J.is_constant() else None
        if J_num is not None and not np.isfinite(J_num).all():
            raise InvalidModelError(
                f"model.f's derivative in w is not finite ({J_num.tolist()}): a math or numpy function applied to "
                "a CasADi symbol gives NaN; write f with CasADi operations (casadi.sin, not math.sin)"
            )
        if J_num is not None and not np.allclose(J_num, E, atol=1e-12):
            raise InvalidModelError(f"model.disturbance_matrix {E.tolist()} differs from df/dw = {J_num.tolist()}")
        return E

    def step(self, x: Array, u: Array, w: Array) -> Array:
        """Numeric ``f`` for one sample, as a flat float64 array."""
        return cast(Array, self._step(x, u, w))

    @property
    def step_function(self) -> ca.Function:
        """The Function :meth:`step` evaluates, ``(x, u, w) -> x+`` dense (to call it inside another graph)."""
        return self._step.fn

    def f_batch(self, X: Array, U: Array, W: Array) -> Array:
        """Numeric ``f`` for rows of ``X``, ``U``, ``W``; returns shape ``(n, nx)``."""
        return self._batch(self._step.fn, X, U, W)

    def g_batch(self, X: Array, U: Array, W: Array) -> Array:
        """Numeric ``g`` for rows; returns shape ``(n, ny)``."""
        return self._batch(self._g_dense, X, U, W)

    @staticmethod
    def _batch(fn: ca.Function, X: Array, U: Array, W: Array) -> Array:
        """``fn`` (dense output) mapped over the rows of ``X``, ``U``, ``W``, without converting them to ``DM``."""
        n = X.shape[0]
        # the rows of (n, k) arrays are the columns of the mapped inputs: their column-major nonzeros
        return evaluate_dense(fn.map(n), [X, U, W])[0].reshape(n, fn.size1_out(0))


def lqr_terminal_cost(
    model: ApproxModel, Q: Array, R: Array, x_eq: Array | None = None, u_eq: Array | None = None
) -> QuadraticCost:
    """Infinite-horizon LQR cost-to-go ``x' P x`` of the linearisation at an equilibrium.

    A standard MPC terminal cost: with it, a short horizon approximates the infinite one.

    Args:
        model: The model, linearised at ``(x_eq, u_eq, w = 0)``.
        Q: State weight of the stage cost.
        R: Input weight of the stage cost.
        x_eq: Equilibrium state (zeros by default).
        u_eq: Equilibrium input (zeros by default).
    """
    fns = ModelFunctions(model)
    x = ca.SX.sym("x", fns.nx)
    u = ca.SX.sym("u", fns.nu)
    w = ca.DM.zeros(fns.nw)
    xe = np.zeros(fns.nx) if x_eq is None else np.asarray(x_eq, float)
    ue = np.zeros(fns.nu) if u_eq is None else np.asarray(u_eq, float)
    xn = fns.f(x, u, w)
    A = np.array(ca.Function("A", [x, u], [ca.jacobian(xn, x)])(xe, ue))
    B = np.array(ca.Function("B", [x, u], [ca.jacobian(xn, u)])(xe, ue))
    if not (np.isfinite(A).all() and np.isfinite(B).all()):
        raise InvalidModelError(
            f"the linearisation of model.f at x_eq={xe.tolist()}, u_eq={ue.tolist()} is not finite; write f with "
            "CasADi operations and pick an equilibrium inside its domain"
        )
    try:
        P = scipy.linalg.solve_discrete_are(A, B, np.atleast_2d(Q), np.atleast_2d(R))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise InvalidModelError(
            f"lqr_terminal_cost: no stabilising LQR solution for the linearisation at x_eq={xe.tolist()}, "
            f"u_eq={ue.tolist()} ({exc}); the model may be uncontrollable there (u has no effect?), or Q/R are "
            "degenerate; pass another terminal cost"
        ) from exc
    P = (P + P.T) / 2
    return QuadraticCost.from_arrays(P, np.zeros((fns.nu, fns.nu)), x_ref=xe)
