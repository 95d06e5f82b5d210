"""Compiled MPC steps and closed loops: no Python round trip per SQP iteration or control step.

:func:`sqp_step_function` is one MPC solve as a CasADi Function: up to ``iterations``
globalised SQP steps on the NLP of :class:`~gym_litmus.control.nlp.MPCProblem` (exact Hessian
of the Lagrangian, linearised constraints; an l1-merit Armijo or filter line search),
warm-started from the previous plan and multipliers shifted by one step. Each QP is
solved by the verified Riccati fast path of :mod:`gym_litmus.control.riccati`, on the warm
start's active-set guess and then up to 8 updated guesses; else by ``qrqp`` on the exact
QP where it is convex on the dynamics, or on a convexified one (an input-block shift)
where it is not, so the general solver never sees a nonconvex QP. Only the Hessian or the
way the QP is solved changes, so a converged point is a KKT point of the true NLP. A
CasADi conditional runs only the branch taken. Once converged, the remaining iterations
are skipped at run time, so a warm-started step usually costs two; a warm solve not
converged after ``iterations`` may take ``extra_iterations`` more, and a cold solve (the
first of an episode) has its own, larger budget, each in a separate branch. With
``jit=True`` the QP data and the fast path are compiled to C (:mod:`gym_litmus.control.jit`).

:class:`CompiledClosedLoop` puts that step, the stage cost and the plant (the model
with the scenario's ``w``, or another plant) into a nested ``mapaccum`` over the control
steps, and maps the episode over a batch of scenarios: a batch of closed loops costs one
call from Python. With ``jit`` the whole episode is generated as C, compiled in the
background while CasADi's virtual machine runs the same graph.

Failures are detected inside the graph: a step is *flagged* when its QP data or result
is not finite (tested by sums: CasADi's ``norm_inf`` skips NaN), when its last QP did
not satisfy its own KKT conditions, or (with more than one iteration) when the plan has
not converged within ``iterations + extra_iterations`` (scaled shooting defect above
``tol`` or last SQP step above ``step_tol``). An episode skips its steps after the first
flag; callers re-run flagged scenarios with the stepwise solver (sqpmethod with an IPOPT
retry) and count them, so flags cost time, not accuracy.

With ``iterations=1`` this is the real-time iteration (RTI): the fastest, converged
only along the trajectory, which can bias J slightly. It is flagged only for failure.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import NamedTuple

import casadi as ca
import numpy as np

from gym_litmus.control.jit import (
    DEFAULT_OPT_LEVEL,
    EAGER_OPT_LEVEL,
    cache_dir,
    cached_library,
    charge_vm,
    compile_function,
    compile_in_background,
    compile_later,
    compiler,
    source_key,
)
from gym_litmus.control.nlp import MPCProblem
from gym_litmus.control.riccati import (
    SHIFTS,
    active_set_update,
    finite,
    input_diagonal,
    multiple_shooting,
    riccati_qp,
    shift_is_enough,
)
from gym_litmus.errors import InvalidArgumentError
from gym_litmus.model.approx import ApproxModel, ControlTask, ModelFunctions
from gym_litmus.model.fastcall import evaluate_dense
from gym_litmus.type_aliases import Array

__all__ = ["CompiledClosedLoop", "oracle_windows", "packed_step_key", "sqp_step_function"]


def sqp_step_function(
    prob: MPCProblem,
    iterations: int = 4,
    tol: float = 1e-8,
    step_tol: float = 1e-4,
    *,
    cold_iterations: int = 20,
    extra_iterations: int = 16,
    fast_qp: bool = True,
    counts: bool = False,
    jit: bool = False,
) -> ca.Function:
    """One MPC solve: ``(x, z, lam_g, lam_x, w_window, cold) -> (u, z+, lam_g+, lam_x+, ok, n_qp)``.

    ``z``, ``lam_g`` and ``lam_x`` are the previous (scaled) plan and multipliers, already
    shifted; the outputs are this solve's, shifted for the next step. ``ok`` is 1 unless
    the step is flagged (see the module docstring); ``n_qp`` counts the QPs that qrqp
    solved (the fast path could not). ``cold = 1`` marks a solve without a real warm start (the first
    of an episode), which may take up to ``cold_iterations``.

    Each iteration is a globalised SQP step on the exact Hessian of the Lagrangian:

    1. The QP, solved by the verified Riccati fast path (:mod:`gym_litmus.control.riccati`) on
       the warm start's active set; where that guess fails, by the fast path again on a
       few active-set updates of it. Failing those: qrqp where the QP is convex on the
       dynamics; where it is not, qrqp on the QP convexified by the smallest sufficient
       shift of the input blocks, whose active set starts the updates once more, so that
       the fast path can certify a strict local minimiser of the exact QP, the
       convexified step being the fallback. An active-set step moves an input along
       which the QP is concave (an economic cost's bang-bang plans) straight to its
       bound, where a convexified QP creeps towards it and may settle on a KKT point that
       is no minimum. Only how the QP is solved, or its Hessian, changes, so the fixed
       points are the NLP's KKT points. The QP's data are evaluated with an input on a
       bound moved inside by round-off, so that a model that clips its input there
       (``fmin``/``fmax``) has the one-sided derivative.
    2. A line search: Armijo on the l1 merit ``f + rho |g|_1`` (``rho`` twice the largest
       multiplier of the dynamics, never lowered within a solve), or a filter's test
       against the current point (less cost with bounded defects: the full step where the
       defects grow at second order, Maratos). The full step is tried first, and its
       evaluation is the defect check that the convergence test needs anyway; only if it
       is rejected are the step lengths ``1/2 .. 1/64`` evaluated (in a branch run only
       then, one mapped model evaluation), taking the first accepted, else the one of
       lowest merit. A step below ``step_tol`` is taken in full (converged: the merit's
       change is round-off or second order). New iterates are put exactly on the bounds
       they reach. The multipliers of the dynamics move with the step; those of the
       bounds are the QP's (the next fast path's active-set guess).

    The convergence test and the flag judge the last QP (an inaccurate earlier one only
    cost an iteration).

    Args:
        prob: The NLP.
        iterations: SQP iterations of a warm-started solve, unless it has not converged
            by then (see ``extra_iterations``). 1 is the RTI: one iteration, flagged only
            for failure.
        tol: Tolerance on the scaled shooting defect and on the last QP's own KKT conditions.
        step_tol: Converged once the last QP step is below this (scaled units): with
            Newton-type convergence the remaining error is about its square.
        cold_iterations: Most SQP iterations of a cold solve (``cold = 1``); a cold start
            from a constant plan needs more than the shifted previous plan does.
        extra_iterations: Iterations a warm solve that has not converged after
            ``iterations`` may take on before it is flagged (in a branch run only then:
            a stiff model's hard steps); none for the RTI.
        fast_qp: Try the Riccati fast path before ``qrqp`` (the same result where the QP
            is convex).
        counts: Add an output ``counts``: per solve, the SQP iterations run, the QPs the
            fast path solved on an updated active set, the QPs convexified, the line
            search's halvings and the line searches that accepted no step length
            (:data:`STEP_COUNTS`, in that order).
        jit: Compile the QP data and fast path to C (:func:`gym_litmus.control.jit.compile_function`).

    The step is built once per problem and options in a process, and shared after that
    (see :func:`_step_key`).
    """
    for name, n in (("iterations", iterations), ("cold_iterations", cold_iterations)):
        if not (isinstance(n, int) and n >= 1):
            raise InvalidArgumentError(f"{name} must be an int >= 1, got {n!r}")
    if not (isinstance(extra_iterations, int) and extra_iterations >= 0):
        raise InvalidArgumentError(f"extra_iterations must be an int >= 0, got {extra_iterations!r}")
    for name, v in (("tol", tol), ("step_tol", step_tol)):
        if not (np.isfinite(v) and v > 0):
            raise InvalidArgumentError(f"{name} must be positive, got {v!r}")
    options = (iterations, tol, step_tol, cold_iterations, extra_iterations, fast_qp, counts, jit)
    key = _step_key(prob, options)
    with _STEPS_LOCK:
        if key in _STEPS:
            _STEPS.move_to_end(key)
            return _STEPS[key]
    step = _build_sqp_step(
        prob,
        iterations,
        tol,
        step_tol,
        cold_iterations=cold_iterations,
        extra_iterations=extra_iterations,
        fast_qp=fast_qp,
        counts=counts,
        jit=jit,
    )
    with _STEPS_LOCK:
        _STEPS[key] = step
        while len(_STEPS) > STEP_CACHE_SIZE:
            _STEPS.popitem(last=False)
    return step


def packed_step_key(prob: MPCProblem) -> str:
    """The key the C code of :class:`~gym_litmus.control.mpc.MPC`'s packed step is filed under.

    It is :func:`sqp_step_function`'s key of its default step (the NLP, its bounds and
    the options) with the source of the modules that build the step, so the cached C code
    is found without building the step's graph.
    """
    options = (4, 1e-8, 1e-4, 20, 16, True, False, False)  # sqp_step_function's defaults, in its order
    sources = source_key(*_GRAPH_MODULES, "gym_litmus.control.mpc")  # mpc.py packs the step
    return hashlib.sha256((sources + _step_key(prob, options)).encode()).hexdigest()


#: Built SQP steps kept per process (least recently used dropped first).
STEP_CACHE_SIZE = 8
_STEPS: OrderedDict[str, ca.Function] = OrderedDict()
_STEPS_LOCK = threading.Lock()


def _step_key(prob: MPCProblem, options: tuple[object, ...]) -> str:
    """What :func:`sqp_step_function` builds from: the NLP's graph, its bounds, the options, and where C goes.

    Building the step's graph (Hessian, Riccati sweep) takes 0.25 s for the cart pole,
    serialising the NLP a few milliseconds, so every MPC of the same problem in one
    process (collection, plant check, the report's figures) shares one step. A CasADi
    Function is immutable, and each MPC calls it through buffers of its own. With
    ``jit`` (the last option) the cache folder and the compiler are part of the key, so
    a changed ``$GYM_LITMUS_CACHE`` or ``$CC`` builds (and compiles) again.
    """
    h = hashlib.sha256(ca.Function("nlp", [prob.z, prob.p], [prob.f, prob.g]).serialize().encode())
    for bounds in (prob.lbz, prob.ubz):
        h.update(np.ascontiguousarray(bounds, dtype=float).tobytes())
    where = (str(cache_dir()), compiler()) if options[-1] else None
    h.update(repr((prob.fns.nx, prob.fns.nu, prob.fns.nw, prob.horizon, options, where)).encode())
    return h.hexdigest()


#: What the ``counts`` output of :func:`sqp_step_function` holds, per solve, in order.
STEP_COUNTS = ("sqp_iterations", "active_set_updates", "regularised_qps", "backtracks", "line_search_failures")
#: How an iteration's QP was solved: the fast path on the warm start's guess, the fast path
#: on updates of it, qrqp on a convex QP, the fast path on updates of the convexified QP's
#: active set (a nonconvex QP), qrqp on the convexified QP.
QP_FAST, QP_UPDATED, QP_CONVEX, QP_HINTED, QP_CONVEXIFIED = 0, 1, 2, 3, 4
#: Sufficient decrease of the l1 merit, as a fraction of its directional derivative.
ARMIJO = 1e-4
#: Trial step lengths after a rejected full step: 1/2, 1/4, ..., 1/2**BACKTRACKS.
BACKTRACKS = 6
#: The merit's penalty on the defects, relative to the largest QP multiplier (> 1: exact).
PENALTY_MARGIN = 2.0
#: The filter's margin: a trial point is accepted on less defect or cost by this fraction of the defect.
FILTER_MARGIN = 1e-5
#: The filter accepts defects up to this multiple of the current ones, or THETA_FLOOR per
#: constraint (scaled units), whichever is larger.
THETA_GROWTH, THETA_FLOOR = 1e2, 1e-3
#: The QP's data are evaluated this far (relative to the bounds' range) inside a bound the iterate is on.
INSIDE = 1e-12
#: A general QP's step within this of a bound (scaled units) has reached it.
BOUND_TOL = 1e-8
#: Active-set guesses the fast path tries in a row (one change each) before the next resort.
ACTIVE_SET_ROUNDS = 8


def _build_sqp_step(
    prob: MPCProblem,
    iterations: int,
    tol: float,
    step_tol: float,
    *,
    cold_iterations: int,
    extra_iterations: int,
    fast_qp: bool,
    counts: bool,
    jit: bool,
) -> ca.Function:
    """:func:`sqp_step_function` without the cache (arguments validated there)."""
    qp = _qp_data(prob, tol, fast_qp=fast_qp, jit=jit)
    iterate_syms = _Iterate.symbols(prob)
    solve_qp = _general_qp(prob, qp, iterate_syms)
    full_step, line_search = _line_search(prob, step_tol)
    iterate, maybe_iterate = _iteration(iterate_syms, qp, solve_qp, full_step, line_search)
    return _warm_or_cold_step(
        prob,
        iterate,
        maybe_iterate,
        iterations,
        tol,
        step_tol,
        cold_iterations=cold_iterations,
        extra_iterations=extra_iterations,
        counts=counts,
    )


class _Iterate(NamedTuple):
    """An SQP iterate's MX symbols: the inputs of the QP step and of the iteration.

    Both use the same symbols, so that a serialised step writes each of them once.
    """

    z: ca.MX
    p: ca.MX
    lam_g: ca.MX
    lam_x: ca.MX

    @classmethod
    def symbols(cls, prob: MPCProblem) -> _Iterate:
        """Fresh symbols shaped for ``prob``."""
        return cls(
            ca.MX.sym("z", prob.nz),
            ca.MX.sym("p", prob.p.numel()),
            ca.MX.sym("lam_g", prob.ng),
            ca.MX.sym("lam_x", prob.nz),
        )


# --- QP data at z and the Riccati fast path: one SX function (compiled with jit) ---


@dataclass(frozen=True)
class _QPData:
    """The QP-data Function of :func:`_qp_data`, and what the general QP needs to know of it.

    Attributes:
        function: ``(z, p, lam_g, lam_x) -> (f, |g|_1, *step, use_fast, pivots, H, grad, g, A)``:
            the cost and the l1 norm of the defects at ``z``; the fast path's ``step`` on the
            active-set guess ``lam_x`` (``d, lam_g, lam_x`` and their :func:`_summaries`);
            whether to take it; the sweep's pivots; and the QP's matrices.
        n_step: Entries of ``step``.
        fast: Whether there is a fast path (without one, ``step`` is a placeholder and
            ``use_fast`` is 0).
        hessian: The pattern of ``H`` and of ``H + mu I_u`` (the input diagonals included).
        jacobian: The pattern of ``A``.
        multiple_shooting: Whether the QP has the structure the Riccati sweeps need.
    """

    function: ca.Function
    n_step: int
    fast: bool
    hessian: ca.Sparsity
    jacobian: ca.Sparsity
    multiple_shooting: bool

    @property
    def n_data(self) -> int:
        """Outputs of :attr:`function` before the QP's matrices."""
        return self.function.n_out() - 4

    def matrices(self, z: ca.MX, p: ca.MX, lam_g: ca.MX) -> list[ca.MX]:
        """The QP's ``H`` (with the input diagonals in its pattern), gradient, defects and Jacobian at ``z``."""
        return self.function(z, p, lam_g, ca.MX.zeros(self.function.size1_in(3)))[self.n_data :]


def _qp_data(prob: MPCProblem, tol: float, *, fast_qp: bool, jit: bool) -> _QPData:
    """The QP's data at ``z`` and the Riccati fast path's step, as one SX Function.

    The data are the exact Hessian of the Lagrangian, the cost's gradient, the defects and
    their Jacobian, evaluated just inside the bounds (:func:`_inside_bounds`).

    Args:
        prob: The NLP.
        tol: The largest relative KKT residual at which the fast path's step is taken.
        fast_qp: Whether to build the fast path.
        jit: Compile the Function to C (:func:`gym_litmus.control.jit.compile_function`).

    Returns:
        The Function and its layout.
    """
    nx, nu, N, nz, ng = prob.fns.nx, prob.fns.nu, prob.horizon, prob.nz, prob.ng
    z_sx, p_sx = prob.z, prob.p
    lam_g_sx, lam_x_sx = ca.SX.sym("lam_g", ng), ca.SX.sym("lam_x", nz)
    hess, _ = ca.hessian(prob.f + ca.dot(lam_g_sx, prob.g), z_sx)
    grad_sx, jac_sx = ca.gradient(prob.f, z_sx), ca.jacobian(prob.g, z_sx)
    exprs = [prob.f, prob.g, hess, grad_sx, jac_sx]
    f_sx, g_sx, hess, grad_sx, jac_sx = ca.substitute(exprs, [z_sx], [_inside_bounds(prob)])
    fast = riccati_qp(prob, z_sx, lam_x_sx, hess, grad_sx, g_sx, jac_sx) if fast_qp else None
    if fast is not None:
        # relative to the terms of the inputs' stationarity: their gradient and the multipliers
        scale = ca.fmax(ca.norm_inf(grad_sx[nx * (N + 1) :]), ca.norm_inf(fast.lam_g))
        relative = fast.residual / (1 + scale)
        fast_out = [fast.d, fast.lam_g, fast.lam_x, *_summaries(fast.d, fast.lam_g, fast.lam_x, grad_sx, relative)]
        # a result that lost accuracy (a near-singular pivot) goes to the general QP instead of being flagged
        use_fast = ca.logic_and(fast.verified, relative <= tol)
        pivots = fast.pivots
    else:
        fast_out = [ca.SX.zeros(nz), ca.SX.zeros(ng), ca.SX.zeros(nz), *(ca.SX(v) for v in (np.inf, 0, 0, np.inf))]
        use_fast, pivots = ca.SX(0), ca.SX.zeros(nu * N)
    # The QP's matrices are outputs too, for the general QP's branch, which calls this
    # function again for them: the fast path leaves them unrequested (its call passes no
    # memory for them, so nothing is written), and the Hessian's code exists once.
    wide = hess.sparsity() + input_diagonal(prob)  # the pattern of H and of H + mu I_u
    matrices = [ca.project(hess, wide), grad_sx, g_sx, jac_sx]
    qp_data = ca.Function(  # cse: the Riccati sweep repeats products (13 % fewer instructions, faster compile)
        "qp_data",
        [z_sx, p_sx, lam_g_sx, lam_x_sx],
        [f_sx, ca.sum1(ca.fabs(g_sx)), *fast_out, use_fast, pivots, *matrices],
        {"cse": True},
    )
    if jit:
        qp_data = compile_function(qp_data)
    structured = multiple_shooting(prob, hess, jac_sx)
    return _QPData(qp_data, len(fast_out), fast is not None, wide, jac_sx.sparsity(), structured)


def _inside_bounds(prob: MPCProblem) -> ca.SX:
    """``prob.z`` with every variable on a bound moved inside by INSIDE (of its range).

    A model that clips its input (fmin/fmax) has a kink exactly at the bound, where
    CasADi's derivative is the two sides' average (half the input's effect), and the
    iterates sit exactly on the bounds they reach (the SQP would cycle between the two
    sides). Just inside, the derivative is the one-sided one that the feasible set sees;
    values move by round-off.
    """
    z_sx = prob.z
    z_eval = ca.SX(z_sx)
    for i in np.flatnonzero(np.isfinite(prob.lbz) | np.isfinite(prob.ubz)):
        lo, hi = float(prob.lbz[i]), float(prob.ubz[i])
        margin = INSIDE * (hi - lo if np.isfinite(lo) and np.isfinite(hi) else max(1.0, abs(lo), abs(hi)))
        if np.isfinite(hi):
            z_eval[i] = ca.if_else(z_sx[i] >= hi, hi - margin, z_eval[i])
        if np.isfinite(lo):
            z_eval[i] = ca.if_else(z_sx[i] <= lo, lo + margin, z_eval[i])
    return z_eval


def _summaries(
    d: ca.SX | ca.MX, lam_a: ca.SX | ca.MX, lam_x: ca.SX | ca.MX, grad: ca.SX | ca.MX, residual: ca.SX | ca.MX
) -> list[ca.SX | ca.MX]:
    """What the line search and the convergence test need of a QP step: residual, grad'd, |lam|, |d|."""
    ok = ca.logic_and(finite(d), ca.logic_and(finite(lam_a), finite(lam_x)))
    # norm_inf skips NaN (fmax): a non-finite step must not look small
    return [
        ca.if_else(ok, residual, np.inf),
        ca.dot(grad, d),
        ca.norm_inf(lam_a),  # the dynamics multipliers: the bounds hold at every iterate
        ca.if_else(ok, ca.norm_inf(d), np.inf),
    ]


# --- the general QP, run only where the fast path is not ---


def _general_qp(prob: MPCProblem, qp: _QPData, iterate: _Iterate) -> ca.Function:
    """The QP step, by the fast path's own result where it is taken, else by the general QP.

    The general QP: (1) the fast path on updates of its failed guess
    (riccati.active_set_update); failing that, (2) qrqp where the QP is convex on the
    dynamics (no input shift is needed); where it is not, (3) qrqp on the QP convexified
    by the smallest sufficient shift, whose active set (the bounds its step reaches)
    starts the updates again on the exact QP, for the fast path to certify a strict local
    minimiser; failing that, (4) the convexified step. qrqp is not run on a nonconvex QP:
    it may stop anywhere, and in generated C a qrqp that fails fails the whole call.

    Args:
        prob: The NLP.
        qp: The QP data and fast path (:func:`_qp_data`).
        iterate: The iterate's symbols (the first inputs).

    Returns:
        A conditional ``(use_fast, z, p, lam_g, lam_x, *step, pivots) -> (d, lam_a, lam_x,
        residual, grad'd, |lam_a|, |d|, kind)``: 1 takes the fast path's ``step`` (the
        outputs of ``qp.function``), 0 runs the general QP; ``kind`` says how it was solved
        (``QP_FAST`` .. ``QP_CONVEXIFIED``).
    """
    nu, N, nz = prob.fns.nu, prob.horizon, prob.nz
    zg, gg, dg, lg_ = (ca.SX.sym(n, nz) for n in ("z", "guess", "d", "lam_x"))
    pg = ca.SX.sym("pivots", nu * N)
    update_guess = ca.Function(
        "active_set_update", [zg, gg, dg, lg_, pg], [active_set_update(prob, zg, gg, dg, lg_, pg)]
    )
    pdas = _fast_path_rounds(prob, qp, update_guess) if qp.fast else None
    qp_at = _convex_or_convexified(prob, qp, pdas)
    zi, pi, lgi, lxi = iterate
    fast_in = [ca.MX.sym(f"fast_{i}", qp.function.size1_out(2 + i)) for i in range(qp.n_step)]  # dense
    pivots_in = ca.MX.sym("pivots", nu * N)
    qp_ins = [zi, pi, lgi, lxi, *fast_in, pivots_in]
    if pdas is not None:
        # First the fast path again, on the updates of its own failed guess (cheap, and where
        # the active set moved by a few inputs, e.g. a bang-bang plan's switch, enough).
        *step, found = pdas(zi, pi, lgi, update_guess(zi, lxi, fast_in[0], fast_in[2], pivots_in))
        values = [zi, pi, lgi, lxi, *step]
        general_out = _certified_or(
            "updated", found, values, QP_UPDATED, lambda *v: qp_at(*v[:4], *qp.matrices(*v[:3])), qp.n_step
        )
    else:
        general_out = qp_at(zi, pi, lgi, lxi, *qp.matrices(zi, pi, lgi))
    general = ca.Function("general_qp", qp_ins, general_out)
    take_fast = ca.Function("fast_qp", qp_ins, [*fast_in, QP_FAST])
    return ca.Function.conditional("solve_qp", [general], take_fast)  # 0 -> general, 1 -> fast


def _fast_path_rounds(prob: MPCProblem, qp: _QPData, update_guess: ca.Function, r: int = 0) -> ca.Function:
    """Guesses ``r..`` of the active-set updates: ``(z, p, lam_g, guess) -> (*step, certified)``.

    Each round runs the fast path on its guess; where that does not certify its step, the
    next round (a branch run only then) takes the guess's update, up to ACTIVE_SET_ROUNDS
    in all. ``step`` is the last round's.
    """
    nz, ng, n_p = prob.nz, prob.ng, prob.p.numel()
    z, p, lam_g, guess = ca.MX.sym("z", nz), ca.MX.sym("p", n_p), ca.MX.sym("lam_g", ng), ca.MX.sym("guess", nz)
    out = qp.function(z, p, lam_g, guess)
    step, verified, pivots = out[2 : 2 + qp.n_step], out[2 + qp.n_step], out[3 + qp.n_step]
    update = update_guess(z, guess, step[0], step[2], pivots)
    if r == ACTIVE_SET_ROUNDS - 1:
        return ca.Function(f"pdas_{r}", [z, p, lam_g, guess], [*step, verified])
    rest = _fast_path_rounds(prob, qp, update_guess, r + 1)
    values = [z, p, lam_g, update, *step]
    go_on = _function_of(f"pdas_go_on_{r}", values, lambda *v: rest(*v[:4]))
    stop = _function_of(f"pdas_stop_{r}", values, lambda *v: [*v[4:], 1])
    then = ca.Function.conditional(f"pdas_then_{r}", [go_on], stop)  # 0 -> go on
    return ca.Function(f"pdas_{r}", [z, p, lam_g, guess], then(verified, *values))


def _convex_or_convexified(prob: MPCProblem, qp: _QPData, pdas: ca.Function | None) -> Callable[..., list[ca.MX]]:
    """Resorts (2) to (4) of :func:`_general_qp`, for a finite QP only.

    Args:
        prob: The NLP.
        qp: The QP data (:func:`_qp_data`).
        pdas: The fast path's active-set rounds (:func:`_fast_path_rounds`), or None
            without a fast path (a nonconvex QP's step is then the convexified one).

    Returns:
        ``(z, p, lam_g, lam_x, H, grad, g, A) -> [d, lam_a, lam_x, *summaries, kind]`` on MX,
        with the QP's matrices at ``z`` (:meth:`_QPData.matrices`).
    """
    nz, ng = prob.nz, prob.ng
    lbz, ubz = ca.DM(prob.lbz), ca.DM(prob.ubz)
    Hs, As, mus = ca.SX.sym("H", qp.hessian), ca.SX.sym("A", qp.jacobian), ca.SX.sym("mu")
    # One sweep's code, mapped over the shifts (the smallest sufficient one is taken).
    # Without the multiple-shooting structure no shift is certified: qrqp gets the exact QP.
    enough = shift_is_enough(prob, Hs, As, mus) if qp.multiple_shooting else mus == 0
    shifts_ok = ca.Function("shift_is_enough", [Hs, As, mus], [enough], {"cse": True}).map(1 + len(SHIFTS))
    u_diagonal = ca.DM(input_diagonal(prob), 1.0)
    qrqp = _qrqp(prob, qp)

    def nonconvex(
        H: ca.MX, H_conv: ca.MX, grad: ca.MX, A: ca.MX, g: ca.MX, z: ca.MX, p: ca.MX, lam_g: ca.MX, lam_x: ca.MX
    ) -> list[ca.MX]:
        convexified = qrqp(H_conv, grad, A, g, z, lam_x, lam_g)
        if pdas is None:
            return [*convexified, QP_CONVEXIFIED]
        # Its active set (a bound its step reaches is active) starts the updates on the exact QP.
        z_qp = z + convexified[0]
        guess = ca.if_else(z_qp >= ubz - BOUND_TOL, 1, ca.if_else(z_qp <= lbz + BOUND_TOL, -1, convexified[2]))
        *step, found = pdas(z, p, lam_g, guess)
        n = qp.n_step
        return _certified_or("hinted", found, [*convexified, *step], QP_HINTED, lambda *v: [*v[:n], QP_CONVEXIFIED], n)

    def qp_at(
        z: ca.MX, p: ca.MX, lam_g: ca.MX, lam_x: ca.MX, H_exact: ca.MX, grad: ca.MX, g: ca.MX, A: ca.MX
    ) -> list[ca.MX]:
        """The general QP at ``z``: qrqp on a convex one, else certified active sets or the convexified QP.

        A non-finite QP (the plant diverged, or the model is NaN there) must not reach qrqp,
        which raises on NaN bounds (and in generated C fails the whole call): its step is
        NaN, and the solve is flagged.
        """
        data = [H_exact, grad, A, g, z, p, lam_g, lam_x]
        sane = ca.logic_and(ca.logic_and(finite(z), finite(H_exact)), ca.logic_and(finite(grad), finite(g)))
        nan = [np.nan * ca.DM.ones(nz), ca.DM.zeros(ng), ca.DM.zeros(nz), np.inf, 0, 0, np.inf, QP_CONVEX]
        insane = _function_of("non_finite_qp", data, lambda *_: nan)
        finite_qp = _function_of("finite_qp", data, solvable)
        return ca.Function.conditional("finite_or_not", [insane], finite_qp)(sane, *data)

    def solvable(
        H_exact: ca.MX, grad: ca.MX, A: ca.MX, g: ca.MX, z: ca.MX, p: ca.MX, lam_g: ca.MX, lam_x: ca.MX
    ) -> list[ca.MX]:
        candidates = (1 + ca.mmax(ca.fabs(H_exact))) * ca.DM([[0.0, *SHIFTS]])
        enough = shifts_ok(H_exact, A, candidates)
        mu = candidates[-1]
        for i in reversed(range(len(SHIFTS))):  # the smallest that is enough
            mu = ca.if_else(enough[i], candidates[i], mu)
        H_conv = H_exact + mu * u_diagonal
        data = [H_exact, H_conv, grad, A, g, z, p, lam_g, lam_x]
        convex = _function_of(
            "convex_qp", data, lambda H, _, gr, A, g, z, p, lg, lx: [*qrqp(H, gr, A, g, z, lx, lg), QP_CONVEX]
        )
        settle = ca.Function.conditional("convex_or_not", [convex], _function_of("nonconvex_qp", data, nonconvex))
        return settle(mu > 0, *data)

    return qp_at


def _qrqp(prob: MPCProblem, qp: _QPData) -> Callable[..., list[ca.MX]]:
    """qrqp on a QP in ``qp``'s patterns, judged by the QP's own KKT conditions.

    Returns:
        ``(H, grad, A, g, z, lam_x, lam_g) -> [d, lam_a, lam_x, *summaries]`` on MX: the
        step from ``z`` within the bounds, warm-started from the multipliers.
    """
    nz, ng = prob.nz, prob.ng
    lbz, ubz = ca.DM(prob.lbz), ca.DM(prob.ubz)
    # The QP's own KKT conditions: primal (linearised constraints) and stationarity, so
    # that a QP solver that stopped early (its iterate merely feasible) is caught too.
    # MX (sparse products in a loop, small code): only a general QP's result needs them,
    # the fast path's residual comes out of its sweep.
    Hc, Ac = ca.MX.sym("H", qp.hessian), ca.MX.sym("A", qp.jacobian)
    gs, cs, ds = ca.MX.sym("grad", nz), ca.MX.sym("g", ng), ca.MX.sym("d", nz)
    las, lxs = ca.MX.sym("lam_a", ng), ca.MX.sym("lam_x", nz)
    stationarity = ca.norm_inf(ca.mtimes(Hc, ds) + gs + ca.mtimes(Ac.T, las) + lxs)
    qp_res = ca.fmax(ca.norm_inf(cs + ca.mtimes(Ac, ds)), stationarity / (1 + ca.norm_inf(gs)))
    qp_check = ca.Function("qp_check", [Hc, gs, Ac, cs, ds, las, lxs], _summaries(ds, las, lxs, gs, qp_res))
    qp_opts = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
    solver = ca.conic("qp", "qrqp", {"h": qp.hessian, "a": qp.jacobian}, qp_opts)

    def qrqp(H: ca.MX, grad: ca.MX, A: ca.MX, g: ca.MX, z: ca.MX, lam_x: ca.MX, lam_g: ca.MX) -> list[ca.MX]:
        sol = solver(h=H, g=grad, a=A, lba=-g, uba=-g, lbx=lbz - z, ubx=ubz - z, lam_x0=lam_x, lam_a0=lam_g)
        return [sol["x"], sol["lam_a"], sol["lam_x"], *qp_check(H, grad, A, g, sol["x"], sol["lam_a"], sol["lam_x"])]

    return qrqp


def _function_of(name: str, values: list[ca.MX], body: Callable[..., list[ca.MX]]) -> ca.Function:
    """``body`` as a Function of symbols shaped like ``values`` (a conditional's branch)."""
    syms = [ca.MX.sym(f"{name}_{i}", v.sparsity()) for i, v in enumerate(values)]
    return ca.Function(name, syms, body(*syms))


def _certified_or(
    name: str, found: ca.MX, values: list[ca.MX], kind: int, otherwise: Callable[..., list[ca.MX]], n_step: int
) -> list[ca.MX]:
    """Where ``found``, the step ending ``values`` (its last ``n_step``) and ``kind``; else ``otherwise(*values)``."""
    certified = _function_of(f"{name}_certified", values, lambda *v: [*v[-n_step:], kind])
    return ca.Function.conditional(name, [_function_of(f"{name}_not", values, otherwise)], certified)(found, *values)


# --- the line search: the l1 merit f + rho |g|_1, or a filter's test (SX) ---


class _TrialSymbols(NamedTuple):
    """The SX symbols that the full step's test and the backtracking share (so a serialised step writes them once)."""

    z: ca.SX  # the current point
    d: ca.SX  # the QP's step
    alpha: ca.SX  # a step length
    f: ca.SX  # the cost at z
    theta: ca.SX  # |defects|_1 at z
    grad_d: ca.SX  # the cost's slope along d


def _line_search(prob: MPCProblem, step_tol: float) -> tuple[ca.Function, ca.Function]:
    """The full step's test, and the backtracking run only where it fails.

    A step below ``step_tol`` is taken in full (converged: the merit's change is round-off
    or second order).

    Args:
        prob: The NLP.
        step_tol: See :func:`sqp_step_function`.

    Returns:
        ``full_step``: ``(z, d, p, f, theta, grad'd, |lam_a|, |d|, rho_prev) -> (z1, defect1,
        rho, merit1, accepted)``, where ``f`` and ``theta`` are the cost and |defects|_1 at
        ``z``, ``z1`` the full step's point (on its bounds) and ``defect1`` its largest
        defect; ``rho`` is never lowered. ``line_search``: a conditional ``(accepted, z, d, p,
        lam_g, lam_a, f, theta, grad'd, rho, merit1, z1, defect1) -> (z+, lam_g+, defect+,
        halvings, failed)``: 1 takes the full step, 0 backtracks (:func:`_backtracking`).
    """
    nz, n_p = prob.nz, prob.p.numel()
    fg = ca.Function("fg", [prob.z, prob.p], [prob.f, prob.g])

    def trial(z: ca.SX, d: ca.SX, p: ca.SX, alpha: ca.SX | float) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        """The point ``z + alpha d`` (on its bounds), its cost, its |defects|_1 and largest defect."""
        point = _onto_bounds(prob, z + alpha * d)
        f, c = fg(point, p)
        ok = finite(ca.vertcat(f, c))  # a NaN fails every comparison below, so it is never accepted
        return point, ca.if_else(ok, f, np.nan), ca.sum1(ca.fabs(c)), ca.if_else(ok, ca.norm_inf(c), np.inf)

    shared = _TrialSymbols(
        *(ca.SX.sym(n, nz) for n in ("z", "d")), *(ca.SX.sym(n) for n in ("alpha", "f", "theta", "grad_d"))
    )
    zs, ds, alpha_s, f0, theta0, grad_d = shared
    ps, lam_max, d_max, rho_prev = ca.SX.sym("p", n_p), ca.SX.sym("lam_max"), ca.SX.sym("d_max"), ca.SX.sym("rho_prev")
    # One trial point's terms; the full step's evaluation is also the convergence test's defect check.
    trial_terms = ca.Function("trial_terms", [zs, ds, ps, alpha_s], list(trial(zs, ds, ps, alpha_s)), {"cse": True})
    f1, theta1 = ca.SX.sym("f1"), ca.SX.sym("theta1")
    rho = ca.fmax(rho_prev, PENALTY_MARGIN * lam_max)
    accept = ca.logic_or(_acceptable(f1, theta1, 1.0, f0, theta0, grad_d, rho, prob.ng), d_max <= step_tol)
    judge = ca.Function(
        "judge_full_step",
        [f1, theta1, f0, theta0, grad_d, lam_max, d_max, rho_prev],
        [rho, f1 + rho * theta1, accept],
    )
    full_ins = [ca.MX.sym(n, nz) for n in ("z", "d")] + [ca.MX.sym("p", n_p)]
    full_ins += [ca.MX.sym(n) for n in ("f", "theta", "grad_d", "lam_max", "d_max", "rho_prev")]
    z1_m, f1_m, theta1_m, defect1_m = trial_terms(*full_ins[:3], 1.0)
    full_step = ca.Function("full_step", full_ins, [z1_m, defect1_m, *judge(f1_m, theta1_m, *full_ins[3:])])
    return full_step, _backtracking(prob, trial_terms, shared)


def _backtracking(prob: MPCProblem, trial_terms: ca.Function, shared: _TrialSymbols) -> ca.Function:
    """The line search's conditional: the full step as it is, or a shorter one (see :func:`_line_search`).

    Backtracking, run only after a rejected full step: the longest of 1/2 .. 1/2**BACKTRACKS
    that is accepted; failing that, the one of lowest merit, the full step included (a
    comparison skips a NaN merit); failing that too, the shortest. The trial points are
    evaluated by one map of the model (one copy of its code, however many steps). The
    multipliers of the dynamics move with the step.

    Args:
        prob: The NLP.
        trial_terms: ``(z, d, p, alpha) -> (point, f, |defects|_1, largest defect)`` of one trial point.
        shared: The full step's symbols for the current point, the step and its terms.
    """
    nz, ng, n_p = prob.nz, prob.ng, prob.p.numel()
    zs, ds, alpha_s, f0, theta0, grad_d = shared
    lgs, las = ca.SX.sym("lam_g", ng), ca.SX.sym("lam_a", ng)
    rho_s, merit1 = ca.SX.sym("rho"), ca.SX.sym("merit1")
    alphas = [0.5**i for i in range(1, BACKTRACKS + 1)]
    point = _onto_bounds(prob, zs + alpha_s * ds)
    terms = trial_terms.map(BACKTRACKS)
    F_s, T_s, D_s = (ca.SX.sym(n, 1, BACKTRACKS) for n in ("f", "theta", "defect"))
    defect1_s = ca.SX.sym("defect1")
    trials = [(F_s[i], T_s[i], D_s[i]) for i in range(BACKTRACKS)]
    first, found = ca.SX(alphas[-1]), ca.SX(0)
    for (f_a, theta_a, _), a in reversed(list(zip(trials, alphas, strict=True))):
        ok = _acceptable(f_a, theta_a, a, f0, theta0, grad_d, rho_s, ng)
        first, found = ca.if_else(ok, a, first), ca.logic_or(found, ok)
    best, best_merit = ca.SX(alphas[-1]), ca.SX(np.inf)
    for merit, a in [(merit1, 1.0), *((f_a + rho_s * t_a, a) for (f_a, t_a, _), a in zip(trials, alphas, strict=True))]:
        better = merit < best_merit
        best, best_merit = ca.if_else(better, a, best), ca.if_else(better, merit, best_merit)
    alpha = ca.if_else(found, first, best)
    defect_bt = defect1_s
    for (_, _, defect_a), a in zip(trials, alphas, strict=True):
        defect_bt = ca.if_else(alpha == a, defect_a, defect_bt)
    halvings = sum((alpha < a for a in [1.0, *alphas[:-1]]), ca.SX(0))
    select = ca.Function(
        "select_step",
        [zs, ds, F_s, T_s, D_s, defect1_s, lgs, las, f0, theta0, grad_d, rho_s, merit1],
        [ca.substitute(point, alpha_s, alpha), lgs + alpha * (las - lgs), defect_bt, halvings, ca.logic_not(found)],
        {"cse": True},
    )
    ls_ins = [
        *(ca.MX.sym(n, nz) for n in ("z", "d")),
        ca.MX.sym("p", n_p),
        *(ca.MX.sym(n, ng) for n in ("lam_g", "lam_a")),
        *(ca.MX.sym(n) for n in ("f", "theta", "grad_d", "rho", "merit1")),
        ca.MX.sym("z1", nz),
        ca.MX.sym("defect1"),
    ]
    take_full = ca.Function("take_full_step", ls_ins, [ls_ins[10], ls_ins[4], ls_ins[11], 0, 0])
    _, F_trials, T_trials, D_trials = terms(ls_ins[0], ls_ins[1], ls_ins[2], ca.DM([alphas]))
    shorter = ca.Function(
        "shorter_step",
        ls_ins,
        select(ls_ins[0], ls_ins[1], F_trials, T_trials, D_trials, ls_ins[11], *ls_ins[3:10]),
    )
    return ca.Function.conditional("line_search", [shorter], take_full)  # 0 -> backtrack


def _onto_bounds(prob: MPCProblem, v: ca.SX) -> ca.SX:
    """``v`` with entries beyond a bound put on it (comparisons, not fmin/fmax: a NaN stays NaN)."""
    out = ca.SX(v)
    for i in np.flatnonzero(np.isfinite(prob.lbz) | np.isfinite(prob.ubz)):
        lo, hi = float(prob.lbz[i]), float(prob.ubz[i])
        out[i] = ca.if_else(v[i] > hi, hi, ca.if_else(v[i] < lo, lo, v[i]))
    return out


def _acceptable(
    f: ca.SX, theta: ca.SX, alpha: float, f_0: ca.SX, theta_0: ca.SX, grad_d: ca.SX, rho: ca.SX, ng: int
) -> ca.SX:
    """Whether the point at step length ``alpha`` (cost ``f``, defects ``theta``) is accepted.

    Armijo on the l1 merit (its slope along ``d`` is ``grad'd - rho theta_0``, capped at
    0: along a direction that is not one of descent, only a decrease counts), or the
    tests of Waechter and Biegler's filter against the current point, within
    ``theta_max``: along a descent direction of the cost with small defects, Armijo on
    the cost; else a fraction less defect or cost. The filter takes the full step where
    the defects grow at second order while the cost falls (Maratos: a large ``rho``
    would reject it), and the next iteration removes them. ``ng`` (the number of
    defects) scales the filter's floor.
    """
    merit_0 = f_0 + rho * theta_0
    slope = ca.fmin(grad_d - rho * theta_0, 0)
    merit_ok = f + rho * theta <= merit_0 + ARMIJO * alpha * slope + 1e-12 * (1 + ca.fabs(merit_0))
    cost_type = ca.logic_and(grad_d < 0, -grad_d > theta_0**1.1)
    cost_ok = f <= f_0 + ARMIJO * alpha * grad_d + 1e-12 * (1 + ca.fabs(f_0))
    either_ok = ca.logic_or(theta <= (1 - FILTER_MARGIN) * theta_0, f <= f_0 - FILTER_MARGIN * theta_0)
    theta_max = ca.fmax(THETA_GROWTH * theta_0, THETA_FLOOR * ng)
    filter_ok = ca.logic_and(theta <= theta_max, ca.if_else(cost_type, cost_ok, either_ok))
    return ca.logic_or(merit_ok, filter_ok)


# --- one SQP iteration, and a do-nothing twin for the iterations after convergence ---


def _iteration(
    iterate: _Iterate, qp: _QPData, solve_qp: ca.Function, full_step: ca.Function, line_search: ca.Function
) -> tuple[ca.Function, ca.Function]:
    """One SQP iteration, and the conditional that runs it or skips it.

    Args:
        iterate: The iterate's symbols (the first inputs; :func:`_general_qp`'s too).
        qp: The QP data and fast path (:func:`_qp_data`).
        solve_qp: The QP step (:func:`_general_qp`).
        full_step: The full step's test (:func:`_line_search`).
        line_search: The line search's conditional (:func:`_line_search`).

    Returns:
        ``iterate``: ``(z, p, lam_g, lam_x, rho, last_step, last_defect, last_res) -> (z+,
        lam_g+, lam_x+, rho+, step, defect, qp_res, qrqp_ran, updated, convexified,
        halvings, ls_failed)``, where the last five are this iteration's counts. And
        ``maybe_iterate``: the conditional ``(converged, *state)``, 0 runs ``iterate``, 1
        passes the state through with zero counts.
    """
    zi, pi, lgi, lxi = iterate
    rho_i, last_step, last_defect, last_res = (ca.MX.sym(n) for n in ("rho", "last_step", "last_defect", "last_res"))
    f_z, g_l1, *fast_vals, use_fast_z, pivots_z = qp.function(zi, pi, lgi, lxi)[: qp.n_data]
    d, lam_a, lam_x, res, grad_d_z, lam_max_z, d_max_z, kind = solve_qp(
        use_fast_z, zi, pi, lgi, lxi, *fast_vals, pivots_z
    )
    z_full, defect_full, rho_new, merit1_z, accept_z = full_step(
        zi, d, pi, f_z, g_l1, grad_d_z, lam_max_z, d_max_z, rho_i
    )
    z_new, lam_g_new, defect, n_back, ls_failed = line_search(
        accept_z, zi, d, pi, lgi, lam_a, f_z, g_l1, grad_d_z, rho_new, merit1_z, z_full, defect_full
    )
    state = [zi, pi, lgi, lxi, rho_i, last_step, last_defect, last_res]
    iterate = ca.Function(
        "iterate",
        state,
        [
            *(z_new, lam_g_new, lam_x, rho_new, d_max_z, defect, res),
            kind >= QP_CONVEX,  # qrqp ran
            ca.logic_or(kind == QP_UPDATED, kind == QP_HINTED),
            kind == QP_CONVEXIFIED,
            n_back,
            ls_failed,
        ],
    )
    # Skipping passes everything through, the last step's size included: after
    # convergence it is small, after an exhausted budget it is not, and the step is flagged.
    # So is the last QP's residual: the solution is judged by the QP that found it (an
    # earlier, inaccurate QP only cost an iteration; the line search guards the path).
    skip = ca.Function("skip", state, [zi, lgi, lxi, rho_i, last_step, last_defect, last_res, 0, 0, 0, 0, 0])
    return iterate, ca.Function.conditional("maybe_iterate", [iterate], skip)


def _warm_or_cold_step(
    prob: MPCProblem,
    iterate: ca.Function,
    maybe_iterate: ca.Function,
    iterations: int,
    tol: float,
    step_tol: float,
    *,
    cold_iterations: int,
    extra_iterations: int,
    counts: bool,
) -> ca.Function:
    """The MPC step of :func:`sqp_step_function`: a warm and a cold solve, the SQP iterations unrolled.

    Args:
        prob: The NLP.
        iterate: One SQP iteration (:func:`_iteration`).
        maybe_iterate: The same, or a skip once converged (:func:`_iteration`).
        iterations, tol, step_tol, cold_iterations, extra_iterations, counts: See
            :func:`sqp_step_function`.

    Returns:
        ``sqp_step``, as :func:`sqp_step_function` describes it.
    """
    nx, nu, N, nz, ng = prob.fns.nx, prob.fns.nu, prob.horizon, prob.nz, prob.ng
    x, z_prev, w_window = ca.MX.sym("x", nx), ca.MX.sym("z", nz), ca.MX.sym("w_window", prob.n_window)
    lam_g_prev, lam_x_prev, cold = ca.MX.sym("lam_g", ng), ca.MX.sym("lam_x", nz), ca.MX.sym("cold")
    ins = [x, z_prev, lam_g_prev, lam_x_prev, w_window]

    def shift(v: ca.MX, with_inputs: bool = True) -> ca.MX:
        states = ca.vertcat(v[nx : nx * (N + 1)], v[nx * N : nx * (N + 1)])
        if not with_inputs:
            return states
        return ca.vertcat(states, v[nx * (N + 1) + nu :], v[nz - nu :])

    def unrolled(state: list[ca.MX], p: ca.MX, n: int) -> list[ca.MX]:
        """``n`` more iterations (each skipped once converged) of the loop's ``state``."""
        z, lam_g, lam_x, rho, step_norm, defect, qp_res, n_iter, *tally = state
        for _ in range(n):
            converged = ca.logic_and(step_norm <= step_tol, defect <= tol)  # 1 selects skip
            z, lam_g, lam_x, rho, step_norm, defect, qp_res, *tally_i = maybe_iterate(
                converged, z, p, lam_g, lam_x, rho, step_norm, defect, qp_res
            )
            tally = [t + t_i for t, t_i in zip(tally, tally_i, strict=True)]
            n_iter = n_iter + 1 - converged
        return [z, lam_g, lam_x, rho, step_norm, defect, qp_res, n_iter, *tally]

    def solve(budget: int, extra: int, name: str) -> ca.Function:
        """The solve with at most ``budget`` SQP iterations, unrolled, and ``extra`` more where needed."""
        p = ca.vertcat(x, w_window)
        z = ca.vertcat(x / ca.DM(prob.sx), z_prev[nx:])
        z, lam_g, lam_x, rho, step_norm, defect, qp_res, *tally = iterate(
            z, p, lam_g_prev, lam_x_prev, 0, np.inf, np.inf, np.inf
        )
        state = unrolled([z, lam_g, lam_x, rho, step_norm, defect, qp_res, ca.MX(1), *tally], p, budget - 1)
        if extra:
            # A branch run only where the budget was not enough: the rare solve that needs
            # more costs more, the others pay one test.
            syms = [ca.MX.sym(f"state_{i}", v.sparsity()) for i, v in enumerate(state)]
            p_sym = ca.MX.sym("p", p.sparsity())
            more = ca.Function(f"{name}_more", [*syms, p_sym], unrolled(syms, p_sym, extra))
            done = ca.Function(f"{name}_done", [*syms, p_sym], syms)
            converged = ca.logic_and(state[4] <= step_tol, state[5] <= tol)
            state = ca.Function.conditional(f"{name}_more_or_done", [more], done)(converged, *state, p)
        z, lam_g, lam_x, rho, step_norm, defect, qp_res, n_iter, n_general, *events = state
        u = ca.DM(prob.su) * z[prob.u0_slice]
        ok = qp_res <= tol  # norm_inf skips NaN (fmax), hence the separate finiteness test below
        if iterations > 1:
            ok = ca.logic_and(ok, ca.logic_and(step_norm <= step_tol, defect <= tol))
        ok = ca.logic_and(ok, finite(z))  # NaN multipliers make the next QP non-finite: flagged there
        outs = [u, shift(z), shift(lam_g, False), shift(lam_x), ok, n_general]
        if counts:
            outs.append(ca.vertcat(n_iter, *events))
        return ca.Function(name, ins, outs)

    # Separate unrolled solves, so a warm step does not pay for the cold budget's skips.
    warm = solve(iterations, extra_iterations if iterations > 1 else 0, "warm_solve")
    either = ca.Function.conditional("warm_or_cold", [warm], solve(cold_iterations, 0, "cold_solve"))
    names = ["u", "z_next", "lam_g_next", "lam_x_next", "ok", "n_general_qp"] + (["counts"] if counts else [])
    return ca.Function(
        "sqp_step", [*ins, cold], either(cold, *ins), ["x", "z", "lam_g", "lam_x", "w_window", "cold"], names
    )


def stepped(step: ca.Function, n: int, n_accum: int, name: str = "stepped") -> ca.Function:
    """``step`` applied ``n`` times as ``step.mapaccum(n, n_accum)``: the last accumulated values, all other outputs.

    Inputs: the first ``n_accum`` of ``step``'s (the start), then the others with ``n``
    columns (one per step). Outputs: the ``n_accum`` accumulated values after the last
    step, then ``step``'s other outputs with ``n`` columns (none where ``step`` has only
    the accumulated ones: a closed loop's cost).

    Two nested ``mapaccum`` of about ``sqrt(n)`` steps each, the same evaluations in the
    same order: a flat one keeps every step's accumulated values (1 MB of work memory
    for a 200-step cart-pole episode, which two workers then fight over in the shared
    cache), and it is a graph of ``n`` calls, which CasADi takes about 0.1 ms per step to
    build (11 ms of the figures' replay of three 200-step episodes, each check anew).
    """
    inner_n = max(1, int(round(np.sqrt(n))))
    blocks, rest = divmod(n, inner_n)

    def carry_last(f: ca.Function, name: str) -> ca.Function:
        ins = [ca.MX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
        outs = f(*ins)
        return ca.Function(name, ins, [o[:, -1] for o in outs[:n_accum]] + list(outs[n_accum:]))

    inner = carry_last(step.mapaccum(f"{step.name()}_x{inner_n}", inner_n, n_accum), f"block{inner_n}")
    parts = [(carry_last(inner.mapaccum(f"block_x{blocks}", blocks, n_accum), "blocks"), blocks * inner_n)]
    if rest:
        parts.append((carry_last(step.mapaccum(f"{step.name()}_x{rest}", rest, n_accum), "rest"), rest))
    ins = [ca.MX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(n_accum)]
    per_step = [ca.MX.sym(step.name_in(i), step.size1_in(i), n) for i in range(n_accum, step.n_in())]
    acc, outs, col = list(ins), [], 0
    for f, m in parts:
        got = f(*acc, *(v[:, col : col + m] for v in per_step))
        acc, col = got[:n_accum], col + m
        outs.append(got[n_accum:])
    return ca.Function(name, ins + per_step, [*acc, *(ca.horzcat(*o) for o in zip(*outs, strict=True))])


def oracle_windows(ws: Array, horizon: int, n_steps: int, nw: int) -> Array:
    """The oracle's horizon window at each step, ``(B, n_steps, horizon * nw)``, from ``ws``.

    ``ws`` is ``(B, n_steps + horizon - 1, nw or more)``. Step ``t`` plans with
    ``w_t .. w_{t+N-1}`` (the first ``nw`` entries of each), flattened row by row as
    :meth:`~gym_litmus.control.mpc.MPC.solve` flattens its ``w``.
    """
    sliding = np.lib.stride_tricks.sliding_window_view(ws[:, :, :nw], horizon, axis=1)  # (B, ., nw, N)
    return sliding[:, :n_steps].transpose(0, 1, 3, 2).reshape(len(ws), n_steps, horizon * nw)


#: The modules whose code builds a closed loop's graph (part of the key its C code is filed under).
_GRAPH_MODULES = (
    "gym_litmus.control.compiled",
    "gym_litmus.control.riccati",
    "gym_litmus.control.nlp",
    "gym_litmus.model.approx",
)


class CompiledClosedLoop:
    """Batches of nominal or oracle closed-loop episodes in one call, as generated C where possible.

    An episode (every control step's SQP solve, the stage cost, the plant and the flag
    logic) is one CasADi Function. With ``jit`` that whole Function is generated as C
    and compiled (:func:`gym_litmus.control.jit.compile_in_background`), so a closed loop runs
    without CasADi's virtual machine between the QP-data code and the rest. Until the
    compiler has finished (a few seconds, once per problem and machine), batches run on
    the virtual machine; the generated C rounds exactly as the virtual machine does, so
    the results do not depend on which of the two ran a batch. :attr:`n_vm_episodes`
    counts the episodes the virtual machine ran.

    Args:
        model: The approximate model (plans and plant).
        task: Control task.
        iterations: Most SQP iterations per control step (1 = RTI).
        tol: See :func:`sqp_step_function`.
        step_tol: See :func:`sqp_step_function`.
        cold_iterations: Most SQP iterations of each episode's first (cold) step.
        jit: Compile the whole episode to C (in the background; see above).
        wait_for_compile: With ``jit``, wait for the compiler at the first :meth:`run`
            instead of running on the virtual machine meanwhile (for benchmarks).
        plant: The plant the loops run on, if not ``model`` (the plans are ``model``'s).
            Its ``w`` is the scenario's; only the planning model's ``w`` is what the
            oracle knows.
        compile_later: With ``jit`` and no C code in the cache, put the compile off
            (:func:`~gym_litmus.control.jit.compile_later`: it starts with the next check
            or at exit) instead of compiling now. ``None``: later where a model has shared
            parameters (a learnt correction's loops, short on their first run), else now.

    Raises:
        CompilationError: With ``jit``, there is no C compiler or the cache cannot be
            read (at once), or the compile failed (at the next :meth:`run`).
    """

    def __init__(
        self,
        model: ApproxModel,
        task: ControlTask,
        *,
        iterations: int = 4,
        tol: float = 1e-8,
        step_tol: float = 1e-4,
        cold_iterations: int = 20,
        jit: bool = False,
        wait_for_compile: bool = False,
        plant: ApproxModel | None = None,
        compile_later: bool | None = None,
    ) -> None:
        self.fns = fns = ModelFunctions(model)
        self._plant_fns = plant_fns = fns if plant is None else ModelFunctions(plant)
        self.task = task
        self.problem = MPCProblem.build(fns, task)
        self.iterations = iterations
        self._options = (iterations, tol, step_tol, cold_iterations)
        # A model's shared parameters (a correction's fitted values) are inputs of the
        # episode, filled in by run(): the graph, and its C code, do not depend on them.
        self._plan_values = np.asarray(getattr(model, "shared_values", ()), dtype=float)
        self._plant_values = np.asarray(getattr(plant if plant is not None else model, "shared_values", ()), float)
        #: Disturbance entries the plans and the plant take per step (shared parameters not counted).
        self.nw_plan, self.nw_plant = fns.nw - len(self._plan_values), plant_fns.nw - len(self._plant_values)
        xs, us = ca.SX.sym("x", fns.nx), ca.SX.sym("u", fns.nu)
        self._stage = ca.Function("l", [xs, us], [task.stage_cost(xs, us)])
        self.jit, self.wait_for_compile = jit, wait_for_compile
        shared = bool(len(self._plan_values) or len(self._plant_values))
        self._later = shared if compile_later is None else compile_later
        # a learnt correction's loops at the default level: -O2 would pay little for a longer compile
        self._opt_level = DEFAULT_OPT_LEVEL if shared else EAGER_OPT_LEVEL
        self._graph: ca.Function | None = None
        self._compiled: Future[ca.Function] | None = None
        self._compiled_pid = 0
        #: The key of a compile put off (:func:`compile_later`), charged for runs on the VM.
        self._put_off_key: str | None = None
        self._batched: dict[tuple[bool, int], ca.Function] = {}
        #: Episodes run on CasADi's virtual machine while the C code was being compiled.
        self.n_vm_episodes = 0
        #: Whether the episode's graph was built in this object (not needed when its C code was cached).
        self.graph_built = False
        #: Whether the last :meth:`run` ran as C (else on the virtual machine).
        self.last_in_c = False
        if jit:
            self._request_compile()

    def _graph_key(self) -> str:
        """What the episode's graph is built from, hashed: the C code filed under it is found without building it.

        The planning NLP and its bounds, the plant, the stage cost, the options, the episode
        length, and the source of the modules that build the graph.
        """
        prob = self.problem
        h = hashlib.sha256(source_key(*_GRAPH_MODULES).encode())
        h.update(ca.Function("nlp", [prob.z, prob.p], [prob.f, prob.g]).serialize().encode())
        for bounds in (prob.lbz, prob.ubz, prob.sx, prob.su):
            h.update(np.ascontiguousarray(bounds, dtype=float).tobytes())
        h.update(self._plant_fns.f.serialize().encode())
        h.update(self._stage.serialize().encode())
        h.update(repr((self._options, self.task.n_steps, prob.n_shared, self._plant_fns.nw)).encode())
        return h.hexdigest()

    @property
    def _episode(self) -> ca.Function:
        """The episode as a CasADi Function (on the virtual machine), built on first use."""
        if self._graph is None:
            self._graph = self._build_episode()
            self.graph_built = True
        return self._graph

    def _build_episode(self) -> ca.Function:
        fns, plant_fns, prob, task, stage = self.fns, self._plant_fns, self.problem, self.task, self._stage
        iterations, tol, step_tol, cold_iterations = self._options
        # jit=False here: the QP data stays SX inside the graph, so the whole episode is generated as C below
        sqp_step = sqp_step_function(prob, iterations, tol, step_tol, cold_iterations=cold_iterations)
        nx, N, nz, ng = fns.nx, prob.horizon, prob.nz, prob.ng

        x, z, lam_g, lam_x = ca.MX.sym("x", nx), ca.MX.sym("z", nz), ca.MX.sym("lam_g", ng), ca.MX.sym("lam_x", nz)
        cost, flags, min_stage, general = ca.MX.sym("J"), ca.MX.sym("flags"), ca.MX.sym("min_l"), ca.MX.sym("n_qp")
        w_window, w_now, cold = ca.MX.sym("w_window", prob.n_window), ca.MX.sym("w", plant_fns.nw), ca.MX.sym("cold")
        u, z_next, lam_g_next, lam_x_next, ok, n_general = sqp_step(x, z, lam_g, lam_x, w_window, cold)
        ell = stage(x, u)
        step_ins = [x, z, lam_g, lam_x, cost, flags, min_stage, general, w_window, w_now, cold]
        active = ca.Function(
            "closed_loop_step",
            step_ins,
            [
                plant_fns.f(x, u, w_now),
                z_next,
                lam_g_next,
                lam_x_next,
                cost + ell,
                flags + 1 - ok,
                ca.fmin(min_stage, ell),
                general + n_general,
            ],
        )
        # After the first flagged step the episode is re-run stepwise anyway: skip the rest.
        idle = ca.Function("flagged_step", step_ins, step_ins[:8])
        step = ca.Function.conditional("maybe_step", [active], idle)
        flagged_steps = ca.Function("closed_loop_step_or_skip", step_ins, step(ca.fmin(flags, 1), *step_ins))
        loop = stepped(flagged_steps, task.n_steps, 8, name="repeat")
        x0 = ca.MX.sym("x0", nx)
        W_window = ca.MX.sym("W_window", prob.n_window, task.n_steps)
        W_now = ca.MX.sym("W_now", plant_fns.nw, task.n_steps)
        z0 = ca.vertcat(ca.repmat(x0 / ca.DM(prob.sx), N + 1), ca.DM(prob.initial_guess(np.zeros(nx))[nx * (N + 1) :]))
        first = ca.DM(np.eye(1, task.n_steps))  # the first step starts cold
        out = loop(x0, z0, ca.DM.zeros(ng), ca.DM.zeros(nz), 0, 0, np.inf, 0, W_window, W_now, first)
        return ca.Function(
            "closed_loop_episode",
            [x0, W_window, W_now],
            [out[4], out[5], out[6], out[7]],
            ["x0", "W_window", "W_now"],
            ["J", "flags", "min_stage_cost", "n_general_qp"],
        )

    def _request_compile(self) -> Future[ca.Function] | None:
        key = self._graph_key()
        level = self._opt_level
        cached = cached_library("closed_loop_episode", key, opt_level=level)
        if cached is not None:  # no graph to build: the C code of the same graph is in the cache
            self._compiled = Future()
            self._compiled.set_result(cached)
        elif self._later:
            self._compiled = None
            self._put_off_key = key
            compile_later("closed_loop_episode", key, lambda: self._episode, opt_level=level)
        else:
            self._compiled = compile_in_background(self._episode, key=key, opt_level=level)
        self._compiled_pid = os.getpid()
        return self._compiled

    def _episode_function(self) -> tuple[bool, ca.Function]:
        """Whether the C code runs, and the episode Function to run (C once compiled, else the VM's)."""
        if not self.jit:
            return False, self._episode
        compiled = self._compiled
        if self._compiled_pid != os.getpid():
            compiled = self._request_compile()  # a forked worker: the parent's compile thread does not run here
        if compiled is not None and compiled.cancelled():  # stopped (stop_compiles): ask again
            compiled = self._request_compile()
        if compiled is None:  # put off (compile_later)
            return False, self._episode
        if self.wait_for_compile or compiled.done():
            return True, compiled.result()  # raises the compile's CompilationError
        return False, self._episode

    def _charge_vm(self, seconds: float) -> None:
        """Charge a put-off compile for a run on the virtual machine; it starts once worth it (:func:`charge_vm`)."""
        if self._compiled is None and self._put_off_key is not None:
            future = charge_vm(self._put_off_key, seconds)
            if future is not None:
                self._compiled, self._compiled_pid = future, os.getpid()

    @property
    def compiled_ready(self) -> bool:
        """Whether the next batch runs the compiled C code."""
        c = self._compiled
        return self.jit and c is not None and c.done() and not c.cancelled() and self._compiled_pid == os.getpid()

    def run(self, x0s: Array, ws: Array, oracle: bool) -> tuple[Array, Array, Array, Array]:
        """Episodes from ``x0s`` (B, nx) under ``ws`` (B, n_steps + N - 1, nw).

        ``ws`` holds the plant's disturbances; the oracle plans with them too (so an
        oracle run needs the plant's ``w`` to be the planning model's).

        Returns:
            ``J`` (B,), flagged steps (B,), the smallest stage cost of each episode (B,)
            and the QPs that needed the general solver (B,).
        """
        B = x0s.shape[0]
        if oracle and self.nw_plan != self.nw_plant:
            raise InvalidArgumentError(
                f"an oracle plans with the plant's w: the plant takes {self.nw_plant} entries, the plans {self.nw_plan}"
            )
        in_c, episode = self._episode_function()
        self.last_in_c = in_c
        if (in_c, B) not in self._batched:
            self._batched[in_c, B] = episode.map(B)
        if not in_c:
            self.n_vm_episodes += B
        args = self._arguments(x0s, ws, oracle)
        t0 = time.perf_counter()
        try:
            out = evaluate_dense(self._batched[in_c, B], args)
            if not in_c and self.jit:
                self._charge_vm(time.perf_counter() - t0)
        except RuntimeError:
            if not in_c:
                raise
            # A general QP solver that fails inside generated C fails the whole call, whatever
            # its error_on_fail; the virtual machine returns the same (flagged) results.
            self.n_vm_episodes += B
            self.last_in_c = False
            out = evaluate_dense(self._episode.map(B), args)
        J, flags, min_l, general = out
        return J, flags, min_l, general

    def _arguments(self, x0s: Array, ws: Array, oracle: bool) -> list[Array]:
        """The batched episode's inputs as CasADi stores them (column-major nonzeros), contiguous.

        Each control step's column holds the horizon window its plan sees (zeros for the
        nominal plan, the next N disturbances for the oracle) and the plant's disturbance
        now. The models' shared parameters follow: the plans' after every window, the
        plant's after its ``w``. A (rows, B * T) matrix's column-major nonzeros are a
        row-major (B, T, rows) array.
        """
        B, T, N, nw = len(x0s), self.task.n_steps, self.problem.horizon, self.nw_plan
        ws = np.asarray(ws, dtype=float)
        n_plan, n_plant = len(self._plan_values), len(self._plant_values)
        windows = np.zeros((B, T, N * nw + n_plan))
        if oracle:
            windows[:, :, : N * nw] = oracle_windows(ws, N, T, nw)
        windows[:, :, N * nw :] = self._plan_values
        now = np.empty((B, T, self.nw_plant + n_plant))
        now[:, :, : self.nw_plant] = ws[:, :T, : self.nw_plant]
        now[:, :, self.nw_plant :] = self._plant_values
        return [np.ascontiguousarray(x0s, dtype=float).ravel(), windows.ravel(), now.ravel()]
