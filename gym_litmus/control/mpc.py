"""A generic multiple-shooting MPC over an :class:`ApproxModel`.

One NLP serves both controllers of the knowledge-advantage test: the disturbance
sequence over the horizon is a parameter, zero for the nominal MPC and the true
future for the oracle. Solvers: CasADi's ``sqpmethod`` with the ``qrqp`` QP solver on
an SX graph, our compiled SQP step (:mod:`gym_litmus.control.compiled`, called through CasADi's
buffer interface, 0.07 ms per cart-pole solve with its C code), or IPOPT. A solve that
fails falls back to IPOPT, and every event is counted. (A flagged compiled step goes to
IPOPT directly: where the globalised compiled SQP fails, sqpmethod, a plainer SQP on the
same QPs, failed too in what we measured, at 50 iterations and 1.5 s a solve on the CSTR
with a learnt correction, where IPOPT took 11 ms. IPOPT solves such a step from the warm
start and from the cold one, and the plan of lower cost is applied: a flagged step is
where the plan is hard, nonconvex or nearly nonsmooth, and from the warm start alone IPOPT
settled in whichever local optimum lay near.)
"""

from __future__ import annotations

import functools
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, NamedTuple, cast

import casadi as ca
import numpy as np

from gym_litmus.control.compiled import packed_step_key, sqp_step_function, stepped
from gym_litmus.control.jit import (
    DEFAULT_OPT_LEVEL,
    EAGER_OPT_LEVEL,
    cached_library,
    charge_vm,
    compile_in_background,
    compile_later,
    resolve_jit,
)
from gym_litmus.control.nlp import MPCProblem
from gym_litmus.errors import (
    DimensionMismatchError,
    InvalidArgumentError,
    InvalidModelError,
    InvalidTypeError,
    LitmusError,
    NonFiniteDataError,
    NonFiniteModelError,
    SolverError,
)
from gym_litmus.model.approx import SYMBOLIC_LOCK, ApproxModel, ControlTask, ModelFunctions
from gym_litmus.model.diagnose import HINT, first_nonfinite
from gym_litmus.model.fastcall import SwitchingCall, evaluate_dense
from gym_litmus.type_aliases import SOLVERS, Array, SolverName, StateFn

__all__ = ["MPC", "BatchSolve", "SolverStats"]


@dataclass(frozen=True)
class SolverStats:
    """Counts and timings of MPC solves.

    Attributes:
        n_solves: Solves attempted.
        n_retried: Solves where the first solver failed and a fallback was tried (the
            compiled step and sqpmethod fall back to IPOPT).
        n_failed: Solves where every solver failed; the shifted previous plan was applied.
        n_flagged: Compiled closed-loop episodes stopped at a step flagged as failed or
            not converged (an episode skips its remaining steps after its first flag).
        n_rerun: Scenarios re-run with the stepwise MPC because a compiled step was flagged.
        n_general_qp: QPs of the compiled SQP step that the Riccati fast path could not
            verify, solved by the general QP solver instead (slower, same result).
        median_solve_ms: Median wall time of one solve, milliseconds (a timing, so it
            is left out of equality: the same seed gives equal stats).
        n_c_episodes: Closed-loop episodes run whole as compiled C.
        n_vm_episodes: Closed-loop episodes run whole on CasADi's virtual machine (while
            their C code was being compiled, or without a compiler). Which of the two ran
            an episode changes no result, so both are left out of equality.
    """

    n_solves: int = 0
    n_retried: int = 0
    n_failed: int = 0
    n_flagged: int = 0
    n_rerun: int = 0
    n_general_qp: int = 0
    median_solve_ms: float = field(default=0.0, compare=False)
    n_c_episodes: int = field(default=0, compare=False)
    n_vm_episodes: int = field(default=0, compare=False)

    @staticmethod
    def merge(stats: list[SolverStats]) -> SolverStats:
        """Combine stats of several runs (median weighted by solve count)."""
        n = sum(s.n_solves for s in stats)
        med = float(np.median(np.repeat([s.median_solve_ms for s in stats], [s.n_solves for s in stats]))) if n else 0.0
        fields = ("n_retried", "n_failed", "n_flagged", "n_rerun", "n_general_qp", "n_c_episodes", "n_vm_episodes")
        counts = {f: sum(getattr(s, f) for s in stats) for f in fields}
        return SolverStats(n, median_solve_ms=med, **counts)


#: Packed steps (and their C compiles) kept per process, least recently used dropped first.
_PACKED: OrderedDict[int, tuple[ca.Function, ca.Function, Future[ca.Function] | None]] = OrderedDict()
_PACKED_LOCK = threading.Lock()
#: Packed steps whose C code was loaded from the cache by key, per process.
_LOADED: OrderedDict[str, Future[ca.Function]] = OrderedDict()


def _packed_step(
    prob: MPCProblem, jit: bool
) -> tuple[ca.Function | Callable[[], ca.Function], Future[ca.Function] | None]:
    """The MPC's step with one packed input and output, and (with ``jit``) its C compile, once per step and process.

    With ``jit`` the whole step is compiled to C in the background; until it is ready the
    same graph runs on CasADi's virtual machine, with the same results
    (:class:`~gym_litmus.model.fastcall.SwitchingCall`). Its C code is filed under
    :func:`~gym_litmus.control.compiled.packed_step_key`, so a cached one is loaded without
    building the step's graph (0.3-1 s); the graph is then built only if the C code fails
    a call. Every MPC of a problem in a process shares one.
    """
    key = packed_step_key(prob) if jit else None
    # a learnt correction's step at the default level (its compile is put off, below): -O2 pays little there
    level = DEFAULT_OPT_LEVEL if prob.n_shared else EAGER_OPT_LEVEL
    if key is not None:
        with _PACKED_LOCK:
            done = _LOADED.get(key)
        if done is None:
            cached = cached_library("sqp_step_packed", key, opt_level=level)
            if cached is not None:
                done = Future()
                done.set_result(cached)
                with _PACKED_LOCK:
                    _LOADED[key] = done
                    while len(_LOADED) > 8:
                        _LOADED.popitem(last=False)
        if done is not None:
            return (lambda: _packed_graph(sqp_step_function(prob))), done
        if prob.n_shared:
            # a learnt correction's step: its compile waits for the next check or the exit,
            # or until its time on the virtual machine pays for it (MPC charges it)
            compile_later("sqp_step_packed", key, lambda: _packed_graph(sqp_step_function(prob)), opt_level=level)
            return _packed_graph(sqp_step_function(prob)), None
    step = sqp_step_function(prob)
    with _PACKED_LOCK:
        hit = _PACKED.get(id(step))
        if hit is not None and hit[0] is step:  # the same object (ids of dropped ones are reused)
            _PACKED.move_to_end(id(step))
            stopped = hit[2] is not None and hit[2].cancelled()  # by stop_compiles: compile again
            if (hit[2] is not None and not stopped) or not jit:
                return hit[1], hit[2] if jit else None
    packed = _packed_graph(step)
    compiled = compile_in_background(packed, key=key, opt_level=level) if jit else None
    with _PACKED_LOCK:
        _PACKED[id(step)] = (step, packed, compiled)
        while len(_PACKED) > 8:
            _PACKED.popitem(last=False)
    return packed, compiled


def _packed_graph(step: ca.Function) -> ca.Function:
    """``step`` with its inputs packed into one vector and its outputs into another."""
    ins = [ca.MX.sym(step.name_in(i), step.size_in(i)) for i in range(step.n_in())]
    return ca.Function("sqp_step_packed", [ca.vertcat(*ins)], [ca.densify(ca.vertcat(*step(*ins)))])


class BatchSolve(NamedTuple):
    """What :meth:`MPC.solve_batch` did, per lane.

    Attributes:
        u: First input of each lane's plan, shape ``(B, nu)``; NaN where the solve raised.
        n_retried: Fallback solves each lane tried (as :attr:`SolverStats.n_retried` counts).
        n_failed: 1 where every solver failed and the shifted previous plan was applied.
        n_general_qp: QPs of each lane's compiled step that needed the general QP solver.
        seconds: Wall time per lane: its share of the batched call, plus its own fallback.
        errors: The exception each lane's solve raised, ``None`` where it did not.
    """

    u: Array
    n_retried: np.ndarray
    n_failed: np.ndarray
    n_general_qp: np.ndarray
    seconds: Array
    errors: list[Exception | None]


class _WarmRow(Mapping[str, Array]):
    """A warm start (``z``, ``lam_g``, ``lam_x``) that is row ``row`` of a batched step's outputs.

    Read as the dict :meth:`MPC.solve` keeps (views, made on access), and gathered by the
    next :meth:`MPC.solve_batch` straight from those outputs, one copy for every lane.
    """

    __slots__ = ("out", "row", "layout")

    def __init__(self, out: Array, row: int, layout: dict[str, tuple[int, int]]) -> None:
        self.out, self.row, self.layout = out, row, layout

    def __getitem__(self, key: str) -> Array:
        start, stop = self.layout[key]
        return self.out[self.row, start:stop]

    def __iter__(self) -> Iterator[str]:
        return iter(self.layout)

    def __len__(self) -> int:
        return len(self.layout)


class MPC:
    """Multiple-shooting MPC with input bounds, optional state bounds and warm start.

    Args:
        model: The approximate model the MPC plans with.
        task: Cost, bounds and horizon. Defaults to ``model.task``.
        solver: ``"sqp"`` (CasADi's sqpmethod + qrqp, IPOPT retry on failure),
            ``"compiled"`` (our SQP step as one CasADi Function, about 4x faster from
            Python; a flagged step is retried with IPOPT) or ``"ipopt"``.
        state_fn: Maps one observation (as the env returns it: a dict for a Dict
            space) to the model state in :meth:`predict`.
        observation_space: The env's observation space, which tells :meth:`predict` a
            single observation from a VecEnv batch exactly. Without it a Box
            observation with more than one dimension, or a dict whose values all have
            one more dimension than a flat observation, is taken as a batch.
        jit: For ``solver="compiled"``: compile the whole step to C (:mod:`gym_litmus.control.jit`,
            in the background: until it is ready the same graph runs on CasADi's virtual
            machine, with the same results); ``None`` (default) does so if a C compiler
            is found.

    The SB3-style :meth:`predict` makes the nominal MPC a ``PolicyPredictor``, so
    ``stable_baselines3.common.evaluation.evaluate_policy`` can score it.
    """

    def __init__(
        self,
        model: ApproxModel,
        task: ControlTask | None = None,
        *,
        solver: SolverName = "sqp",
        state_fn: StateFn | None = None,
        observation_space: Any = None,
        jit: bool | None = None,
    ) -> None:
        self.fns = ModelFunctions(model)
        self.observation_space = observation_space
        task = getattr(model, "task", None) if task is None else task
        if not isinstance(task, ControlTask):
            raise InvalidModelError(
                f"task must be a ControlTask (or model.task must be set), got {type(task).__name__}"
            )
        if solver not in SOLVERS:
            raise InvalidArgumentError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if state_fn is not None and not callable(state_fn):
            raise InvalidTypeError(f"state_fn must be callable or None, got {type(state_fn).__name__}")
        task.check_dimensions(self.fns.nx, self.fns.nu)
        self.model, self.task, self.solver_name, self.state_fn = model, task, solver, state_fn
        self.jit = resolve_jit(jit) and solver == "compiled"
        self.horizon = int(task.horizon)
        # a model's shared parameters (a correction's fitted values) follow every plan's w
        self._shared = np.asarray(getattr(model, "shared_values", ()), dtype=float)
        self._build()
        self._warm: dict[int, Mapping[str, Array]] = {}
        self._times: list[float] = []
        self._n_solves = self._n_retried = self._n_failed = self._n_general = 0

    # --- construction -------------------------------------------------------------
    def _build(self) -> None:
        self.problem = prob = MPCProblem.build(self.fns, self.task)
        # a NaN in an evaluation is a failed solve, counted and diagnosed, not a line per evaluation
        quiet = {"print_time": False, "error_on_fail": False, "show_eval_warnings": False}
        ipopt_opts = {**quiet, "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-10, "max_iter": 200}}
        sqp_opts = {
            **quiet,
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "max_iter": 50,
            "tol_pr": 1e-8,
            "tol_du": 1e-8,
        }
        # Built on first use: the compiled step needs them only as fallbacks, and building
        # both costs more than the rest of a cached MPC (35 of 60 ms for the cart pole).
        self._nlpsol_options = {"ipopt": ipopt_opts, "sqpmethod": sqp_opts}
        self._solvers: dict[str, ca.Function] = {}
        self._compiled: SwitchingCall | None = None
        self._put_off_key: str | None = None
        # traced_episodes' Function: (plant, n_steps, episodes, the step it calls, the Function)
        self._traced: tuple[ca.Function, int, int, ca.Function, ca.Function] | None = None
        if self.solver_name == "compiled":
            # One packed input and output: each numpy <-> CasADi conversion costs more than the arithmetic.
            packed, compiled = _packed_step(prob, self.jit)
            self._compiled = SwitchingCall(packed, compiled)
            if self.jit and compiled is None and prob.n_shared:  # put off: charged for its VM time
                self._put_off_key = packed_step_key(prob)
        self._lbz, self._ubz, self._sx, self._su = prob.lbz, prob.ubz, prob.sx, prob.su
        nu, nz, ng = self.fns.nu, prob.nz, prob.ng
        # where a warm start sits in a row of the compiled step's outputs (u, z, lam_g, lam_x, ok, n_qp)
        self._warm_layout = {
            "z": (nu, nu + nz),
            "lam_g": (nu + nz, nu + nz + ng),
            "lam_x": (nu + nz + ng, nu + 2 * nz + ng),
        }
        self._ng, self._nz = prob.ng, prob.nz

    def _nlpsol(self, plugin: str) -> ca.Function:
        """CasADi's ``plugin`` (``"ipopt"`` or ``"sqpmethod"``) on this MPC's NLP, built on first use."""
        if plugin not in self._solvers:
            with SYMBOLIC_LOCK:  # may run in a thread pool's MPC
                name = "mpc_ipopt" if plugin == "ipopt" else "mpc_sqp"
                nlp = self.problem.nlp_dict()
                self._solvers[plugin] = ca.nlpsol(name, plugin, nlp, self._nlpsol_options[plugin])
        return self._solvers[plugin]

    @property
    def _ipopt(self) -> ca.Function:
        return self._nlpsol("ipopt")

    @property
    def _primary(self) -> ca.Function:
        """The solver of a stepwise solve: IPOPT or sqpmethod."""
        return self._nlpsol("ipopt" if self.solver_name == "ipopt" else "sqpmethod")

    # --- solving ------------------------------------------------------------------
    def reset(self, slot: int | None = None) -> None:
        """Forget the warm start (of one ``slot``, or of all)."""
        if slot is None:
            self._warm.clear()
        else:
            self._warm.pop(slot, None)

    def start_from(self, slot: int, x: Array, inputs: Array) -> None:
        """Make the plan that applies ``inputs`` (shape ``(N * nu,)``, step by step) from ``x`` the slot's next start.

        Its states are the nominal rollout of the model (``x`` repeated where it stops
        being finite) and its multipliers 0, so the next solve counts as a cold one.
        """
        U = np.asarray(inputs, dtype=float).reshape(self.horizon, self.fns.nu)
        w = np.concatenate([np.zeros(self.fns.nw - len(self._shared)), self._shared])
        states = [np.asarray(x, dtype=float).ravel()]
        for u in U:
            nxt = np.asarray(self.fns.step(states[-1], u, w), dtype=float).ravel()
            states.append(nxt if np.isfinite(nxt).all() else states[0])
        z = np.concatenate([(np.array(states) / self._sx).ravel(), (U / self._su).ravel()])
        self._warm[slot] = {"z": z, "lam_g": np.zeros(self._ng), "lam_x": np.zeros(self._nz), "cold": np.ones(1)}

    def planned_inputs(self, slot: int) -> Array | None:
        """The inputs of the slot's next start (after a solve: its plan shifted by a step), or None."""
        warm = self._warm.get(slot)
        if warm is None:
            return None
        return np.asarray(warm["z"][self.problem.u0_slice.start :], dtype=float) * np.tile(self._su, self.horizon)

    def copy_slot(self, source: int, target: int) -> None:
        """Give slot ``target`` the next start of slot ``source`` (or none, where it has none)."""
        warm = self._warm.get(source)
        if warm is None:
            self._warm.pop(target, None)
        else:
            self._warm[target] = warm

    def solve(self, x: Array, w: Array | None = None, *, slot: int = 0) -> Array:
        """The first input of the optimal plan from state ``x``.

        Args:
            x: Current state, shape ``(nx,)``.
            w: Disturbances over the horizon, shape ``(N, nw)`` (oracle); ``None``
                plans with ``w = 0`` (nominal).
            slot: Warm-start slot, one per independent closed loop.
        """
        nx, nw, N = self.fns.nx, self.fns.nw - len(self._shared), self.horizon
        x = np.asarray(x, dtype=float).ravel()
        if x.shape != (nx,):
            raise DimensionMismatchError(f"x has shape {x.shape}, expected ({nx},)")
        if not np.isfinite(x).all():
            raise NonFiniteDataError(f"x must be finite, got {x.tolist()}")
        if w is None:
            w_flat = np.zeros(nw * N)
        else:
            w = np.asarray(w, dtype=float)
            if w.shape != (N, nw):
                raise DimensionMismatchError(f"w has shape {w.shape}, expected (horizon, nw) = ({N}, {nw})")
            w_flat = w.ravel()  # row k is w_k, matching vec(W) of the nw x N matrix
        w_flat = np.concatenate([w_flat, self._shared]) if len(self._shared) else w_flat
        warm = self._warm.get(slot)
        z0, lam_x0, lam_g0 = self._start(x, warm)
        args = self._nlp_args(x, w_flat, z0, lam_x0, lam_g0)
        t0 = time.perf_counter()
        if self._compiled is not None:
            nu, nz, ng = self.fns.nu, self._nz, self._ng
            # a first solve (or one from a start without multipliers) may take more SQP iterations
            cold = 1.0 if warm is None or "cold" in warm else 0.0
            out = cast(Array, self._compiled(np.concatenate([x, z0, lam_g0, lam_x0, w_flat, [cold]])))
            if self._put_off_key is not None:
                self._charge_vm(time.perf_counter() - t0)
            self._n_general += int(out[-1])  # QPs off the Riccati path
            if out[-2] == 1.0:  # the step's ok flag
                self._warm[slot] = {
                    "z": out[nu : nu + nz],
                    "lam_g": out[nu + nz : nu + nz + ng],
                    "lam_x": out[nu + nz + ng : nu + 2 * nz + ng],
                }
                self._times.append(time.perf_counter() - t0)
                self._n_solves += 1
                return out[:nu].copy()
            self._n_retried += 1  # flagged: solve the same NLP with IPOPT
            return self._solve_nlp(x, w_flat, warm, slot, args, t0, after_compiled=True)
        return self._solve_nlp(x, w_flat, warm, slot, args, t0)

    @property
    def compiled_ready(self) -> bool:
        """Whether the compiled step runs as C now (checked, and switched to, here)."""
        return self._compiled is not None and self._compiled.in_c

    def traced_episodes(self, plant: ca.Function, x0s: Array, windows: Array, w_now: Array) -> list[Array] | None:
        """Closed-loop episodes of this MPC's compiled step on ``plant``, every step of all in one call.

        Each episode starts cold, as :meth:`solve` does after :meth:`reset`, and each
        later step is warm-started from the one before as :meth:`solve` warm-starts it:
        the same compiled step on the same inputs, so lane for lane the same bits, with
        CasADi's virtual machine instead of Python between the steps. Nothing is counted,
        nothing retried: a flagged step (``ok`` 0), where :meth:`solve` would go on with
        IPOPT, is only reported.

        Args:
            plant: ``(x, u, w) -> x+``, dense.
            x0s: Initial states, ``(B, nx)``.
            windows: Each step's horizon disturbances as :meth:`solve` flattens them
                (zeros for the nominal plan), ``(B, n_steps, N * nw)``.
            w_now: The plant's ``w`` at each step, ``(B, n_steps, plant's nw)``.

        Returns:
            ``[X, U, ok]``: the state before each step ``(B, n_steps, nx)``, the inputs
            ``(B, n_steps, nu)`` and each step's flag ``(B, n_steps)``; ``None`` where the
            step does not run as C (yet).
        """
        if not self.compiled_ready:
            return None
        step = cast(SwitchingCall, self._compiled)
        B, T = windows.shape[:2]
        nx, nu, nz, ng = self.fns.nx, self.fns.nu, self._nz, self._ng
        kept = self._traced
        if kept is None or kept[0] is not plant or kept[1:3] != (T, B) or kept[3] is not step.function:
            with SYMBOLIC_LOCK:  # builds a graph; the MPC may run in a thread pool
                mapped = self._traced_function(step.function, plant, T).map(B)
                kept = self._traced = (plant, T, B, step.function, mapped)
        traced = kept[4]
        # column-major nonzeros: a (rows, B * T) input is a row-major (B, T, rows) array
        cold = np.zeros((B, T))
        cold[:, 0] = 1.0
        args = [
            np.asarray(x0s, dtype=float),
            np.stack([self.problem.initial_guess(x) for x in x0s]),
            np.zeros((B, ng)),
            np.zeros((B, nz)),
            np.concatenate([windows, np.broadcast_to(self._shared, (B, T, len(self._shared)))], axis=2),
            w_now,
            cold,
        ]
        X, U, ok = evaluate_dense(traced, args)
        return [X.reshape(B, T, nx), U.reshape(B, T, nu), ok.reshape(B, T)]

    def _traced_function(self, step: ca.Function, plant: ca.Function, n_steps: int) -> ca.Function:
        """``(x0, z0, lam_g0, lam_x0, windows, w_now, cold) -> (X, U, ok)`` of :meth:`traced_episodes`."""
        nx, nu, nz, ng = self.fns.nx, self.fns.nu, self._nz, self._ng
        x, z, lam_g, lam_x = ca.MX.sym("x", nx), ca.MX.sym("z", nz), ca.MX.sym("lam_g", ng), ca.MX.sym("lam_x", nz)
        window = ca.MX.sym("window", step.size1_in(0) - (nx + 2 * nz + ng + 1))
        w_now, cold = ca.MX.sym("w_now", plant.size1_in(2)), ca.MX.sym("cold")
        # as solve() starts: a warm start's first state is the state now (scaled), a cold one is the initial guess
        start = ca.if_else(cold, z, ca.vertcat(x / ca.DM(self._sx), z[nx:]))
        out = step(ca.vertcat(x, start, lam_g, lam_x, window, cold))
        u = out[:nu]
        warm = [out[nu : nu + nz], out[nu + nz : nu + nz + ng], out[nu + nz + ng : nu + 2 * nz + ng]]
        one = ca.Function(
            "traced_step",
            [x, z, lam_g, lam_x, window, w_now, cold],
            [plant(x, u, w_now), *warm, x, u, out[out.shape[0] - 2]],
        )
        episode = stepped(one, n_steps, 4)
        ins = [ca.MX.sym(one.name_in(i), one.size1_in(i), 1 if i < 4 else n_steps) for i in range(7)]
        outs = episode(*ins)
        return ca.Function("traced", ins, outs[4:])

    def _charge_vm(self, seconds: float) -> None:
        """Charge the put-off compile of the step for a call on the virtual machine (:func:`charge_vm`)."""
        step = cast(SwitchingCall, self._compiled)
        if step.in_c:
            self._put_off_key = None
            return
        future = charge_vm(cast(str, self._put_off_key), seconds)
        if future is not None:
            step.attach(future)
            self._put_off_key = None

    def _start(self, x: Array, warm: Mapping[str, Array] | None) -> tuple[Array, Array, Array]:
        """The initial plan and multipliers ``(z0, lam_x0, lam_g0)`` of a solve from ``x``."""
        if warm is None:
            return self.problem.initial_guess(x), np.zeros(self._nz), np.zeros(self._ng)
        z0 = warm["z"].copy()
        z0[: self.fns.nx] = x / self._sx  # the solver works on scaled variables
        return z0, warm["lam_x"], warm["lam_g"]

    def _nlp_args(self, x: Array, w_flat: Array, z0: Array, lam_x0: Array, lam_g0: Array) -> dict[str, Any]:
        """The arguments of a stepwise (``nlpsol``) solve."""
        return dict(
            x0=z0,
            p=np.concatenate([x, w_flat]),
            lbx=self._lbz,
            ubx=self._ubz,
            lbg=0.0,
            ubg=0.0,
            lam_x0=lam_x0,
            lam_g0=lam_g0,
        )

    def _solve_nlp(
        self,
        x: Array,
        w_flat: Array,
        warm: Mapping[str, Array] | None,
        slot: int,
        args: dict[str, Any],
        t0: float,
        *,
        after_compiled: bool = False,
    ) -> Array:
        """The stepwise solve (sqpmethod, IPOPT on failure) of one state, counted as one solve begun at ``t0``.

        ``after_compiled``: the compiled step was flagged on this state; IPOPT alone, from
        the warm start and (where there is one) from the cold start too, the plan of lower
        cost taken (see the module docstring).
        """
        sol, ok = self._call(self._ipopt if after_compiled else self._primary, args)
        if not ok and self.solver_name != "ipopt" and not after_compiled:
            self._n_retried += 1
            sol, ok = self._call(self._ipopt, args)
        if after_compiled and warm is not None:
            cold, cold_ok = self._call(self._ipopt, self._nlp_args(x, w_flat, *self._start(x, None)))
            if cold_ok and (not ok or float(cold["f"]) < float(sol["f"])):
                sol, ok = cold, cold_ok
        self._times.append(time.perf_counter() - t0)
        self._n_solves += 1
        if not ok:
            self._n_failed += 1
            if warm is None:
                raise self._first_solve_error(x, w_flat)
            # Counted and reported: apply the previous plan shifted by one step.
            # (warm already holds the previous plan shifted by one step)
            self._warm[slot] = self._shift(warm["z"], warm["lam_x"], warm["lam_g"])
            return warm["z"][self.problem.u0_slice] * self._su
        z = np.asarray(sol["x"], dtype=float).ravel()
        self._warm[slot] = self._shift(z, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
        return z[self.problem.u0_slice] * self._su

    def solve_batch(
        self,
        states: Array,
        slots: Sequence[int] | None = None,
        w: Array | None = None,
        *,
        threads: int = 1,
        raise_errors: bool = True,
    ) -> BatchSolve:
        """The first inputs of the optimal plans from ``B`` states, with one batched call.

        Lane ``j`` gives bit for bit what ``solve(states[j], w[j], slot=slots[j])`` would
        (and counts the same): with the compiled solver every lane runs the very SQP step
        of :meth:`solve`, mapped over the lanes (``Function.map``: the same arithmetic
        per lane) and called once through the buffer interface; a lane whose step is
        flagged is then solved stepwise exactly as :meth:`solve` does (with IPOPT).
        The other solvers solve the lanes one after another.

        Args:
            states: Current states, shape ``(B, nx)``.
            slots: Warm-start slot of each lane (distinct); ``range(B)`` by default.
            w: Disturbances over the horizon per lane, shape ``(B, N, nw)``; ``None``
                plans with ``w = 0`` (nominal).
            threads: Evaluate the lanes on this many threads (CasADi's thread map: the
                same arithmetic per lane, so the same results).
            raise_errors: Raise the first lane's error (after every lane is done);
                with ``False`` each lane's error is returned in :attr:`BatchSolve.errors`.

        Returns:
            The inputs and what each lane cost (:class:`BatchSolve`).
        """
        nx, nu, nw, N = self.fns.nx, self.fns.nu, self.fns.nw - len(self._shared), self.horizon
        X = np.asarray(states, dtype=float)
        if X.ndim != 2 or X.shape[1] != nx:
            raise DimensionMismatchError(f"states has shape {X.shape}, expected (B, nx) = (B, {nx})")
        B = X.shape[0]
        if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
            raise InvalidArgumentError(f"threads must be an int >= 1, got {threads!r}")
        threads = min(int(threads), max(B, 1))
        lanes = list(range(B)) if slots is None else [int(s) for s in slots]
        if len(lanes) != B or len(set(lanes)) != B:
            raise InvalidArgumentError(f"slots must be {B} distinct ints (one per state), got {slots!r}")
        bad = np.flatnonzero(~np.isfinite(X).all(axis=1))
        if len(bad):
            raise NonFiniteDataError(f"states must be finite, got {X[bad[0]].tolist()} in lane {int(bad[0])}")
        if w is None:
            W = np.zeros((B, nw * N))
        else:
            W = np.asarray(w, dtype=float)
            if W.shape != (B, N, nw):
                raise DimensionMismatchError(f"w has shape {W.shape}, expected (B, horizon, nw) = ({B}, {N}, {nw})")
            W = W.reshape(B, N * nw)  # lane j's row is w[j].ravel(), as solve() flattens it
        if len(self._shared):
            W = np.hstack([W, np.repeat(self._shared[None, :], B, axis=0)])
        result = BatchSolve(
            np.full((B, nu), np.nan), np.zeros(B, int), np.zeros(B, int), np.zeros(B, int), np.zeros(B), [None] * B
        )
        if self._compiled is None or B == 0:
            for j, slot in enumerate(lanes):
                w_j = None if w is None else W[j, : N * nw].reshape(N, nw)
                self._solve_lane(result, j, functools.partial(self.solve, X[j], w_j, slot=slot))
        else:
            self._solve_compiled_batch(X, W, lanes, threads, result)
        if raise_errors:
            for error in result.errors:
                if error is not None:
                    raise error
        return result

    def _solve_lane(self, result: BatchSolve, j: int, solve: Callable[[], Array]) -> None:
        """Run one lane's ``solve``, recording its input, counts and time (or its error) in ``result``."""
        before = (self._n_retried, self._n_failed, self._n_general, len(self._times))
        try:
            result.u[j] = solve()
        except Exception as exc:  # the caller decides what one lane's failure means for the others
            result.errors[j] = exc
        result.n_retried[j] += self._n_retried - before[0]
        result.n_failed[j] += self._n_failed - before[1]
        result.n_general_qp[j] += self._n_general - before[2]
        result.seconds[j] += sum(self._times[before[3] :])

    def _solve_compiled_batch(self, X: Array, W: Array, lanes: list[int], threads: int, result: BatchSolve) -> None:
        """:meth:`solve_batch` with the compiled step: one mapped call, then the flagged lanes one by one."""
        nx, nu, nz, ng = self.fns.nx, self.fns.nu, self._nz, self._ng
        B = len(lanes)
        # One row per lane, laid out as solve() packs its single call: x, z, lam_g, lam_x, w, cold. The
        # step's outputs (u, z, lam_g, lam_x, ok, n_qp) hold the next warm start as one block, nu : nu + 2 nz + ng.
        packed = np.zeros((B, nx + 2 * nz + ng + W.shape[1] + 1))
        packed[:, :nx] = X
        warm_in = slice(nx, nx + 2 * nz + ng)
        warms = [self._warm.get(slot) for slot in lanes]
        rows: dict[int, tuple[Array, list[int], list[int]]] = {}  # previous outputs -> (them, lanes, their rows)
        for j, warm in enumerate(warms):
            if warm is None:
                packed[j, nx : nx + nz] = self.problem.initial_guess(X[j])  # multipliers 0
                packed[j, -1] = 1.0  # cold: a first solve may take more SQP iterations
            elif type(warm) is _WarmRow:
                entry = rows.setdefault(id(warm.out), (warm.out, [], []))
                entry[1].append(j)
                entry[2].append(warm.row)
            else:  # left by solve(), a fallback or start_from()
                packed[j, -1] = 1.0 if "cold" in warm else 0.0
                packed[j, nx : nx + nz] = warm["z"]
                packed[j, nx + nz : nx + nz + ng] = warm["lam_g"]
                packed[j, nx + nz + ng : nx + 2 * nz + ng] = warm["lam_x"]
        for out, js, from_rows in rows.values():
            packed[js, warm_in] = out[from_rows, nu : nu + 2 * nz + ng]
        packed[:, nx : 2 * nx] = X / self._sx  # the solver works on scaled variables (as _start sets it)
        packed[:, nx + 2 * nz + ng : -1] = W
        call = cast(SwitchingCall, self._compiled).mapped(B, threads)  # only called where the step exists
        t0 = time.perf_counter()
        out = cast(Array, call(packed)).reshape(B, -1)  # lane j's outputs are row j
        share = (time.perf_counter() - t0) / B
        if self._put_off_key is not None:
            self._charge_vm(share * B)
        general = out[:, -1].astype(int)  # QPs off the Riccati path
        self._n_general += int(general.sum())
        result.n_general_qp[:] = general
        result.u[:] = out[:, :nu]
        result.seconds[:] = share
        ok = out[:, -2] == 1.0  # the step's ok flag
        for j in np.flatnonzero(ok):
            self._warm[lanes[j]] = _WarmRow(out, int(j), self._warm_layout)
        n_ok = int(ok.sum())
        self._times.extend([share] * n_ok)
        self._n_solves += n_ok
        for j in np.flatnonzero(~ok):  # as solve() goes on after a flag, lane by lane
            self._n_retried += 1
            result.n_retried[j] = 1
            result.seconds[j] = 0.0
            x, w_flat, slot, warm = X[j], W[j], lanes[j], warms[j]
            args = self._nlp_args(x, w_flat, *self._start(x, warm))
            t_lane = time.perf_counter() - share  # the lane's share of the batched call counts as its time
            result.u[j] = np.nan
            retry = functools.partial(self._solve_nlp, x, w_flat, warm, slot, args, t_lane, after_compiled=True)
            self._solve_lane(result, j, retry)

    def _first_solve_error(self, x: Array, w_flat: Array) -> LitmusError:
        """Why the first solve of an episode failed: a non-finite model or cost, or no plan found."""
        u_lb, u_ub = self.task.array("u_lb"), self.task.array("u_ub")
        nx, nu, N = self.fns.nx, self.fns.nu, self.horizon
        # where the cold start evaluates (x, inputs at 0 clipped), then a rollout at the bounds' midpoint
        U = [np.clip(np.zeros(nu), u_lb, u_ub), u_lb, u_ub, (u_lb + u_ub) / 2]
        X, xk = [x, x, x], x
        nw = self.fns.nw - len(self._shared)
        for k in range(N):
            xk = self.fns.step(xk, U[3], np.concatenate([w_flat[k * nw : (k + 1) * nw], self._shared]))
            if not np.isfinite(xk).all():
                break
            X.append(xk)
        UU = np.array(U[:3] + [U[3]] * (len(X) - 3))
        with SYMBOLIC_LOCK:  # builds derivative Functions; the MPC may run in a thread pool
            found = first_nonfinite(self.fns, self.task, np.array(X), UU, self._shared)
        if found is not None:
            return NonFiniteModelError(f"the MPC's first solve failed because {found}; {HINT}")
        status = self._ipopt.stats().get("return_status", "?")
        return SolverError(
            f"the MPC found no plan from x = {x.tolist()} at the first solve of an episode (every solver failed; "
            f"IPOPT: {status}), and has no earlier plan to fall back on. f, g and the costs are finite there, so "
            f"the plan itself is the problem: check that the inputs can steer the model within the bounds "
            f"{u_lb.tolist()}..{u_ub.tolist()}, try a shorter horizon (now {N}) or a smaller X0, "
            f"or rescale states of very different sizes (nx = {nx})"
        )

    @staticmethod
    def _call(solver: ca.Function, args: dict[str, Any]) -> tuple[dict[str, Any], bool]:
        sol = solver(**args)
        ok = bool(solver.stats()["success"]) and bool(np.isfinite(np.asarray(sol["x"])).all())
        return sol, ok

    def _shift(self, z: Array, lam_x: Array, lam_g: Array) -> dict[str, Array]:
        shift = self.problem.shift
        return {"z": shift(z), "lam_x": shift(lam_x), "lam_g": shift(lam_g, with_inputs=False)}

    # --- bookkeeping --------------------------------------------------------------
    def mark(self) -> tuple[int, ...]:
        """A position in the solve counts, for :meth:`stats` ``(since=...)``."""
        return (self._n_solves, self._n_retried, self._n_failed, self._n_general, len(self._times))

    def stats(self, since: tuple[int, ...] | None = None) -> SolverStats:
        """Counts and median time of the solves so far (or since a :meth:`mark`)."""
        s0, r0, f0, g0, t0 = since if since is not None else (0, 0, 0, 0, 0)
        times = self._times[t0:]
        med = float(np.median(times) * 1e3) if times else 0.0
        return SolverStats(
            self._n_solves - s0,
            self._n_retried - r0,
            self._n_failed - f0,
            n_general_qp=self._n_general - g0,
            median_solve_ms=med,
        )

    # --- SB3 PolicyPredictor ------------------------------------------------------
    def _batched(self, observation: np.ndarray | dict[str, np.ndarray]) -> bool:
        """Whether ``observation`` is a VecEnv batch (SB3's convention: a leading env axis)."""
        space = self.observation_space
        if isinstance(observation, dict):
            shapes = {k: np.shape(v) for k, v in observation.items()}
            sub = getattr(space, "spaces", None)
            if sub is not None:
                return any(len(shapes[k]) > len(sub[k].shape) for k in shapes if k in sub)
            return all(len(s) >= 2 for s in shapes.values())  # flat sub-observations plus the env axis
        shape = np.shape(observation)
        if space is not None and getattr(space, "shape", None) is not None:
            return len(shape) > len(space.shape)
        return len(shape) >= 2

    def _state_of_one(self, observation: Any) -> Array:
        if self.state_fn is None:
            if isinstance(observation, dict):
                raise InvalidArgumentError("a Dict observation needs state_fn to map it to the model state")
            return np.asarray(observation, dtype=float).ravel()
        try:
            x = self.state_fn(observation)
        except Exception as exc:
            raise InvalidArgumentError(
                f"state_fn raised on the observation {observation!r}: {exc!r}; it is called on one observation "
                "(pass observation_space to MPC when a batch is mistaken for one)"
            ) from exc
        x = np.asarray(x, dtype=float).ravel()
        if x.shape != (self.fns.nx,):
            raise DimensionMismatchError(
                f"state_fn returned {x.size} values for an observation, expected model.nx = {self.fns.nx}"
            )
        return x

    def _states_of(self, observation: np.ndarray | dict[str, np.ndarray]) -> tuple[Array, bool]:
        """Model states of one observation (``(nx,)``) or a batch (``(n, nx)``), and whether it was a batch."""
        if not self._batched(observation):
            return self._state_of_one(observation), False
        if isinstance(observation, dict):
            n = len(next(iter(observation.values())))
            return np.stack([self._state_of_one({k: v[i] for k, v in observation.items()}) for i in range(n)]), True
        return np.stack([self._state_of_one(o) for o in np.asarray(observation)]), True

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3 ``PolicyPredictor.predict``: the nominal MPC action for each observation.

        Accepts one observation or a batch ``(n_envs, obs_dim)``, and Dict observations
        (one dict, or a dict of batched arrays as SB3's VecEnvs give) when ``state_fn``
        maps them; keeps one warm start per env index and drops it where
        ``episode_start`` is True.
        """
        states, batched = self._states_of(observation)
        single = not batched
        batch = states.reshape(1, -1) if single else states
        actions = np.empty((batch.shape[0], self.fns.nu))
        for i, x in enumerate(batch):
            if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[i]):
                self.reset(i)
            actions[i] = self.solve(x, slot=i)
        return (actions[0] if single else actions).astype(np.float32), state
