"""Compiled MPC steps and closed loops: no Python round trip per SQP iteration or control step.

:func:`sqp_step_function` is one MPC solve as a CasADi Function: up to ``iterations``
full SQP steps on the NLP of :class:`~gym_litmus.nlp.MPCProblem` (exact Hessian of
the Lagrangian, linearised constraints), warm-started from the previous plan and
multipliers shifted by one step. Each QP is solved by the verified Riccati fast path of
:mod:`gym_litmus.riccati`, or by ``qrqp`` where that path cannot verify its active set
(a CasADi conditional runs only the branch taken). Once converged, the remaining
iterations are skipped at run time, so a warm-started step usually costs two; a cold
solve (the first of an episode) has its own, larger budget in a separate branch. With
``jit=True`` the QP data and the fast path are compiled to C (:mod:`gym_litmus.jit`).

:class:`CompiledClosedLoop` puts that step, the stage cost and the plant (the model
with the scenario's ``w``) into a nested ``mapaccum`` over the control steps, and maps
the episode over a batch of scenarios: a batch of closed loops costs one call from Python.

Failures are detected inside the graph: a step is *flagged* when its QP data or result
is not finite (tested by sums: CasADi's ``norm_inf`` skips NaN), when a QP did not
satisfy its own KKT conditions (linearised constraints and stationarity, relative to
the gradient), or (with more than one iteration) when the plan has not converged
(scaled shooting defect above ``tol`` or last SQP step above ``step_tol``). An episode
skips its steps after the first flag; callers re-run flagged scenarios with the stepwise
solver (sqpmethod with an IPOPT retry) and count them, so flags cost time, not accuracy.

With ``iterations=1`` this is the real-time iteration (RTI): the fastest, converged
only along the trajectory, which can bias J slightly. It is flagged only for failure.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict

import casadi as ca
import numpy as np

from gym_litmus.errors import InvalidArgumentError
from gym_litmus.jit import cache_dir, compile_function, compiler
from gym_litmus.model import ApproxModel, ControlTask, ModelFunctions
from gym_litmus.nlp import MPCProblem
from gym_litmus.riccati import finite, riccati_qp
from gym_litmus.type_aliases import Array

__all__ = ["CompiledClosedLoop", "sqp_step_function"]


def sqp_step_function(
    prob: MPCProblem,
    iterations: int = 4,
    tol: float = 1e-8,
    step_tol: float = 1e-4,
    *,
    cold_iterations: int = 20,
    fast_qp: bool = True,
    jit: bool = False,
) -> ca.Function:
    """One MPC solve: ``(x, z, lam_g, lam_x, w_window, cold) -> (u, z+, lam_g+, lam_x+, ok, n_qp)``.

    ``z``, ``lam_g`` and ``lam_x`` are the previous (scaled) plan and multipliers, already
    shifted; the outputs are this solve's, shifted for the next step. ``ok`` is 1 unless
    the step is flagged (see the module docstring); ``n_qp`` counts the QPs that needed
    the general solver. ``cold = 1`` marks a solve without a real warm start (the first
    of an episode), which may take up to ``cold_iterations``.

    Args:
        prob: The NLP.
        iterations: Most SQP iterations of a warm-started solve (1 = RTI).
        tol: Tolerance on the scaled shooting defect and on each QP's own constraints.
        step_tol: Converged once the last SQP step is below this (scaled units): with
            Newton-type convergence the remaining error is about its square.
        cold_iterations: Most SQP iterations of a cold solve (``cold = 1``); a cold start
            from a constant plan needs more than the shifted previous plan does.
        fast_qp: Try the Riccati fast path before ``qrqp`` (no effect on the result).
        jit: Compile the QP data and fast path to C (:func:`gym_litmus.jit.compile_function`).

    The step is built once per problem and options in a process, and shared after that
    (see :func:`_step_key`).
    """
    for name, n in (("iterations", iterations), ("cold_iterations", cold_iterations)):
        if not (isinstance(n, int) and n >= 1):
            raise InvalidArgumentError(f"{name} must be an int >= 1, got {n!r}")
    for name, v in (("tol", tol), ("step_tol", step_tol)):
        if not (np.isfinite(v) and v > 0):
            raise InvalidArgumentError(f"{name} must be positive, got {v!r}")
    options = (iterations, tol, step_tol, cold_iterations, fast_qp, jit)
    key = _step_key(prob, options)
    with _STEPS_LOCK:
        if key in _STEPS:
            _STEPS.move_to_end(key)
            return _STEPS[key]
    step = _build_sqp_step(prob, iterations, tol, step_tol, cold_iterations=cold_iterations, fast_qp=fast_qp, jit=jit)
    with _STEPS_LOCK:
        _STEPS[key] = step
        while len(_STEPS) > STEP_CACHE_SIZE:
            _STEPS.popitem(last=False)
    return step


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
    ``jit`` the cache folder and the compiler are part of the key, so a changed
    ``$GYM_LITMUS_CACHE`` or ``$CC`` builds (and compiles) again.
    """
    h = hashlib.sha256(ca.Function("nlp", [prob.z, prob.p], [prob.f, prob.g]).serialize().encode())
    for bounds in (prob.lbz, prob.ubz):
        h.update(np.ascontiguousarray(bounds, dtype=float).tobytes())
    where = (str(cache_dir()), compiler()) if options[-1] else None
    h.update(repr((prob.fns.nx, prob.fns.nu, prob.fns.nw, prob.horizon, options, where)).encode())
    return h.hexdigest()


def _build_sqp_step(
    prob: MPCProblem,
    iterations: int,
    tol: float,
    step_tol: float,
    *,
    cold_iterations: int,
    fast_qp: bool,
    jit: bool,
) -> ca.Function:
    """:func:`sqp_step_function` without the cache (arguments validated there)."""
    fns = prob.fns
    nx, nu, nw, N, nz, ng = fns.nx, fns.nu, fns.nw, prob.horizon, prob.nz, prob.ng
    lam_g_sx, lam_x_sx = ca.SX.sym("lam_g", ng), ca.SX.sym("lam_x", nz)
    hess, _ = ca.hessian(prob.f + ca.dot(lam_g_sx, prob.g), prob.z)
    grad_sx, jac_sx = ca.gradient(prob.f, prob.z), ca.jacobian(prob.g, prob.z)
    fast = riccati_qp(prob, prob.z, lam_x_sx, hess, grad_sx, prob.g, jac_sx) if fast_qp else None
    fast_out = list(fast) if fast is not None else [ca.SX.zeros(nz), ca.SX.zeros(ng), ca.SX.zeros(nz), ca.SX(0)]
    # A non-finite QP (the plant diverged, or the model is NaN there) must not reach qrqp,
    # which raises on NaN bounds: it takes the fast path's (non-finite) result and is flagged.
    sane = ca.logic_and(ca.logic_and(finite(prob.z), finite(hess)), ca.logic_and(finite(grad_sx), finite(prob.g)))
    use_fast = ca.logic_or(fast_out[3], ca.logic_not(sane))
    qp_data = ca.Function(  # cse: the Riccati sweep repeats products (13 % fewer instructions, faster compile)
        "qp_data",
        [prob.z, prob.p, lam_g_sx, lam_x_sx],
        [hess, grad_sx, prob.g, jac_sx, *fast_out[:3], use_fast],
        {"cse": True},
    )
    if jit:
        qp_data = compile_function(qp_data)
    defects = ca.Function("defects", [prob.z, prob.p], [prob.g])
    qp_opts = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
    qp = ca.conic("qp", "qrqp", {"h": hess.sparsity(), "a": qp_data.sparsity_out(3)}, qp_opts)

    # The general QP solver runs only where the Riccati fast path could not verify its guess.
    Hm, gm, cm, Am = (ca.MX.sym(n, qp_data.sparsity_out(i)) for i, n in enumerate(("H", "grad", "g", "A")))
    lbd, ubd, lx0, la0 = ca.MX.sym("lbd", nz), ca.MX.sym("ubd", nz), ca.MX.sym("lam_x0", nz), ca.MX.sym("lam_a0", ng)
    df, laf, lxf = ca.MX.sym("d", nz), ca.MX.sym("lam_a", ng), ca.MX.sym("lam_x", nz)
    qp_ins = [Hm, gm, Am, cm, lbd, ubd, lx0, la0, df, laf, lxf]
    sol = qp(h=Hm, g=gm, a=Am, lba=-cm, uba=-cm, lbx=lbd, ubx=ubd, lam_x0=lx0, lam_a0=la0)
    general = ca.Function("general_qp", qp_ins, [sol["x"], sol["lam_a"], sol["lam_x"]])
    take_fast = ca.Function("fast_qp", qp_ins, [df, laf, lxf])
    solve_qp = ca.Function.conditional("solve_qp", [general], take_fast)  # 0 -> general, 1 -> fast

    # One SQP iteration, and a do-nothing twin for the iterations after convergence.
    zi, pi = ca.MX.sym("z", nz), ca.MX.sym("p", prob.p.numel())
    lgi, lxi = ca.MX.sym("lam_g", ng), ca.MX.sym("lam_x", nz)
    lbz, ubz = ca.DM(prob.lbz), ca.DM(prob.ubz)
    H, grad, g, A, d_fast, lam_a_fast, lam_x_fast, use_fast = qp_data(zi, pi, lgi, lxi)
    d, lam_a, lam_x = solve_qp(use_fast, H, grad, A, g, lbz - zi, ubz - zi, lxi, lgi, d_fast, lam_a_fast, lam_x_fast)
    z_new = zi + d
    # The QP's own KKT conditions: primal (linearised constraints) and stationarity, so
    # that a QP solver that stopped early (its iterate merely feasible) is caught too.
    stationarity = ca.norm_inf(ca.mtimes(H, d) + grad + ca.mtimes(A.T, lam_a) + lam_x)
    qp_residual = ca.fmax(ca.norm_inf(g + ca.mtimes(A, d)), stationarity / (1 + ca.norm_inf(grad)))
    last_step, last_defect = ca.MX.sym("last_step"), ca.MX.sym("last_defect")
    iterate = ca.Function(
        "iterate",
        [zi, pi, lgi, lxi, last_step, last_defect],
        [z_new, lam_a, lam_x, ca.norm_inf(d), qp_residual, ca.norm_inf(defects(z_new, pi)), 1 - use_fast],
    )
    # Skipping passes everything through, the last step's size included: after
    # convergence it is small, after an exhausted budget it is not, and the step is flagged.
    skip = ca.Function("skip", [zi, pi, lgi, lxi, last_step, last_defect], [zi, lgi, lxi, last_step, 0, last_defect, 0])
    maybe_iterate = ca.Function.conditional("maybe_iterate", [iterate], skip)

    x, z_prev, w_window = ca.MX.sym("x", nx), ca.MX.sym("z", nz), ca.MX.sym("w_window", nw * N)
    lam_g_prev, lam_x_prev, cold = ca.MX.sym("lam_g", ng), ca.MX.sym("lam_x", nz), ca.MX.sym("cold")
    ins = [x, z_prev, lam_g_prev, lam_x_prev, w_window]

    def shift(v: ca.MX, with_inputs: bool = True) -> ca.MX:
        states = ca.vertcat(v[nx : nx * (N + 1)], v[nx * N : nx * (N + 1)])
        if not with_inputs:
            return states
        return ca.vertcat(states, v[nx * (N + 1) + nu :], v[nz - nu :])

    def solve(budget: int, name: str) -> ca.Function:
        """The solve with at most ``budget`` SQP iterations, unrolled."""
        p = ca.vertcat(x, w_window)
        z = ca.vertcat(x / ca.DM(prob.sx), z_prev[nx:])
        z, lam_g, lam_x, step_norm, qp_res, defect, n_general = iterate(z, p, lam_g_prev, lam_x_prev, np.inf, np.inf)
        for _ in range(budget - 1):
            converged = ca.logic_and(step_norm <= step_tol, defect <= tol)  # 1 selects skip
            z, lam_g, lam_x, step_norm, qp_res_i, defect, general_i = maybe_iterate(
                converged, z, p, lam_g, lam_x, step_norm, defect
            )
            qp_res = ca.fmax(qp_res, qp_res_i)
            n_general = n_general + general_i
        u = ca.DM(prob.su) * z[prob.u0_slice]
        ok = qp_res <= tol  # norm_inf skips NaN (fmax), hence the separate finiteness test below
        if iterations > 1:
            ok = ca.logic_and(ok, ca.logic_and(step_norm <= step_tol, defect <= tol))
        ok = ca.logic_and(ok, finite(z))  # NaN multipliers make the next QP non-finite: flagged there
        return ca.Function(name, ins, [u, shift(z), shift(lam_g, False), shift(lam_x), ok, n_general])

    # Separate unrolled solves, so a warm step does not pay for the cold budget's skips.
    either = ca.Function.conditional(
        "warm_or_cold", [solve(iterations, "warm_solve")], solve(cold_iterations, "cold_solve")
    )
    return ca.Function(
        "sqp_step",
        [*ins, cold],
        either(cold, *ins),
        ["x", "z", "lam_g", "lam_x", "w_window", "cold"],
        ["u", "z_next", "lam_g_next", "lam_x_next", "ok", "n_general_qp"],
    )


def _repeat(step: ca.Function, n: int, n_accum: int) -> ca.Function:
    """``step`` applied ``n`` times to its first ``n_accum`` inputs; returns only the final values.

    ``mapaccum`` keeps every step's outputs (1 MB of work memory for a 200-step cart-pole
    episode, which two workers then fight over in the shared cache); nesting two of
    them, about ``sqrt(n)`` steps each, keeps about ``2 sqrt(n)`` steps' worth.
    """
    inner_n = max(1, int(round(np.sqrt(n))))
    blocks, rest = divmod(n, inner_n)

    def last_only(f: ca.Function, name: str) -> ca.Function:
        ins = [ca.MX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
        outs = f(*ins)
        return ca.Function(name, ins, [o[:, -1] for o in outs])

    inner = last_only(step.mapaccum(f"{step.name()}_x{inner_n}", inner_n, n_accum), f"block{inner_n}")
    parts = [(last_only(inner.mapaccum(f"block_x{blocks}", blocks, n_accum), "blocks"), blocks * inner_n)]
    if rest:
        parts.append((last_only(step.mapaccum(f"{step.name()}_x{rest}", rest, n_accum), "rest"), rest))
    ins = [ca.MX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(n_accum)]
    per_step = [ca.MX.sym(step.name_in(i), step.size1_in(i), n) for i in range(n_accum, step.n_in())]
    acc, col = list(ins), 0
    for f, m in parts:
        acc = f(*acc, *(v[:, col : col + m] for v in per_step))
        col += m
    return ca.Function("repeat", ins + per_step, acc)


class CompiledClosedLoop:
    """Batches of nominal or oracle closed-loop episodes in one CasADi call.

    Args:
        model: The approximate model (plans and plant).
        task: Control task.
        iterations: Most SQP iterations per control step (1 = RTI).
        tol: See :func:`sqp_step_function`.
        step_tol: See :func:`sqp_step_function`.
        cold_iterations: Most SQP iterations of each episode's first (cold) step.
        jit: See :func:`sqp_step_function`.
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
    ) -> None:
        self.fns = fns = ModelFunctions(model)
        self.task = task
        self.problem = prob = MPCProblem.build(fns, task)
        self.iterations = iterations
        sqp_step = sqp_step_function(prob, iterations, tol, step_tol, cold_iterations=cold_iterations, jit=jit)
        nx, nu, nw, N, nz, ng = fns.nx, fns.nu, fns.nw, prob.horizon, prob.nz, prob.ng
        xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        stage = ca.Function("l", [xs, us], [task.stage_cost(xs, us)])

        x, z, lam_g, lam_x = ca.MX.sym("x", nx), ca.MX.sym("z", nz), ca.MX.sym("lam_g", ng), ca.MX.sym("lam_x", nz)
        cost, flags, min_stage, general = ca.MX.sym("J"), ca.MX.sym("flags"), ca.MX.sym("min_l"), ca.MX.sym("n_qp")
        w_window, w_now, cold = ca.MX.sym("w_window", nw * N), ca.MX.sym("w", nw), ca.MX.sym("cold")
        u, z_next, lam_g_next, lam_x_next, ok, n_general = sqp_step(x, z, lam_g, lam_x, w_window, cold)
        ell = stage(x, u)
        step_ins = [x, z, lam_g, lam_x, cost, flags, min_stage, general, w_window, w_now, cold]
        active = ca.Function(
            "closed_loop_step",
            step_ins,
            [
                fns.f(x, u, w_now),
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
        loop = _repeat(flagged_steps, task.n_steps, 8)
        x0 = ca.MX.sym("x0", nx)
        W_window = ca.MX.sym("W_window", nw * N, task.n_steps)
        W_now = ca.MX.sym("W_now", nw, task.n_steps)
        z0 = ca.vertcat(ca.repmat(x0 / ca.DM(prob.sx), N + 1), ca.DM(prob.initial_guess(np.zeros(nx))[nx * (N + 1) :]))
        first = ca.DM(np.eye(1, task.n_steps))  # the first step starts cold
        out = loop(x0, z0, ca.DM.zeros(ng), ca.DM.zeros(nz), 0, 0, np.inf, 0, W_window, W_now, first)
        self._episode = ca.Function(
            "episode",
            [x0, W_window, W_now],
            [out[4], out[5], out[6], out[7]],
            ["x0", "W_window", "W_now"],
            ["J", "flags", "min_stage_cost", "n_general_qp"],
        )
        self._batched: dict[int, ca.Function] = {}

    def _windows(self, w: Array, oracle: bool) -> tuple[Array, Array]:
        """The horizon window each step plans with, and the plant's disturbance, for one episode."""
        T, N, nw = self.task.n_steps, self.problem.horizon, self.fns.nw
        now = w[:T].T
        if not oracle:
            return np.zeros((nw * N, T)), now
        idx = np.arange(T)[:, None] + np.arange(N)[None, :]
        return w[idx].reshape(T, N * nw).T, now

    def run(self, x0s: Array, ws: Array, oracle: bool) -> tuple[Array, Array, Array, Array]:
        """Episodes from ``x0s`` (B, nx) under ``ws`` (B, n_steps + N - 1, nw).

        Returns:
            ``J`` (B,), flagged steps (B,), the smallest stage cost of each episode (B,)
            and the QPs that needed the general solver (B,).
        """
        B = x0s.shape[0]
        if B not in self._batched:
            self._batched[B] = self._episode.map(B)
        windows, now = zip(*(self._windows(w, oracle) for w in ws), strict=True)
        out = self._batched[B](x0s.T, np.hstack(windows), np.hstack(now))
        J, flags, min_l, general = (np.asarray(o, dtype=float).ravel() for o in out)
        return J, flags, min_l, general
