"""The SQP's QP: a verified Riccati fast path, active-set updates for it, and a convexification.

Each SQP iteration of :mod:`gym_litmus.control.compiled` solves a QP whose equality constraints
are the linearised dynamics of the multiple-shooting NLP. With the set of active input
bounds guessed from the warm-start multipliers (a bound whose multiplier was non-zero
stays active, the inputs on it are fixed), that QP is a linear-quadratic control problem,
solved exactly by one backward Riccati sweep and one forward sweep: ``O(N)`` small dense
operations, all symbolic (SX), so they compile with the rest of the QP data.

The guess is then *verified*: every Riccati pivot is positive (the reduced Hessian is
positive definite on the free inputs), the free inputs and all states lie within their
bounds, each fixed input's bound multiplier has the sign of an active bound, and the
free inputs' stationarity holds to round-off. Those are the KKT conditions of the QP
with a positive definite reduced Hessian on its face: a verified result is the QP's
solution where the QP is convex, and a strict local minimiser of it where it is not,
not an approximation of either.

The exact Hessian of the Lagrangian need not be convex on the dynamics: an economic cost
linear in the states and inputs has no curvature of its own (its plans are bang-bang),
and a stiff or clipped model adds curvature of either sign. Two tools serve the general
QP of :mod:`gym_litmus.control.compiled` then:

* :func:`active_set_update` turns a guess that failed into the next one, one change at a
  time, and knows that the QP may be concave along an input (then its minimum over the
  box is at a bound): the fast path certifies the result of a few such updates.
* :func:`shift_is_enough` finds the smallest of a few shifts ``mu I`` of the input blocks
  (Levenberg-Marquardt, as IPOPT corrects its inertia) for which every pivot of the
  Riccati sweep with all inputs free is at least ``mu / 2``. The reduced Hessian is then
  positive definite, and so is each of its principal submatrices: the QP is strictly
  convex on every face that an active-set solver (qrqp) visits, and the cost-to-go stays
  bounded (a pivot just above zero would let it, and the regularisation after it, grow
  without bound). Where the Hessian is convex already, the shift is zero.

Both change only how the QP is solved, or its Hessian, never its gradient or constraints,
so a step of zero is still exactly a KKT point of the NLP: they change the path, not the
converged point.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from gym_litmus.control.nlp import MPCProblem

__all__ = [
    "SHIFTS",
    "RiccatiStep",
    "active_set_update",
    "finite",
    "input_diagonal",
    "multiple_shooting",
    "riccati_qp",
    "shift_is_enough",
]

#: A Riccati pivot must be above this, relative to its diagonal entry (one more than it), to count as positive.
PIVOT_MIN = 1e-12
#: The shifts of the input blocks tried after none (:func:`shift_is_enough`), relative to
#: the Hessian's largest entry (one more than it): from a nudge to domination.
SHIFTS = (1e-6, 1e-4, 1e-2, 1.0, 1e2, 1e4)


class RiccatiStep(NamedTuple):
    """The fast path's QP step (SX), in CasADi's sign convention ``H d + grad + J' lam_g + lam_x = 0``.

    Attributes:
        d: The step.
        lam_g: Multipliers of the linearised dynamics.
        lam_x: Multipliers of the bounds (non-zero only on the guessed active set).
        verified: 1 if the guess satisfied the KKT conditions (see the module docstring).
        residual: The largest stationarity error of a free input, unscaled: round-off,
            unless a pivot near zero lost the sweep's accuracy. (The states' stationarity
            and the dynamics hold by construction, so this is the whole KKT residual.)
        pivots: The pivots, one per input in ``z``'s order of the inputs (a fixed input's
            is 1; one not above ``PIVOT_MIN`` reads as 0), for :func:`active_set_update`.
    """

    d: ca.SX
    lam_g: ca.SX
    lam_x: ca.SX
    verified: ca.SX
    residual: ca.SX
    pivots: ca.SX


def _ldl_solve(M: ca.SX, rhs: ca.SX) -> tuple[ca.SX, list[ca.SX]]:
    """Solve ``M X = rhs`` for a small dense symmetric ``M`` by LDL' (no pivoting); return X and the pivots.

    A pivot not above ``PIVOT_MIN (1 + |M_jj|)`` (zero, negative, NaN) is divided by as 1:
    ``X`` is then garbage, but finite wherever ``M`` and ``rhs`` are (a caller that tests
    the pivots rejects it), so that a non-finite result means non-finite data.
    """
    n = M.shape[0]
    L = [[ca.SX(0.0)] * n for _ in range(n)]
    D: list[ca.SX] = []
    safe: list[ca.SX] = []
    for j in range(n):
        dj = M[j, j] - sum((L[j][k] ** 2 * safe[k] for k in range(j)), ca.SX(0.0))
        positive = dj > PIVOT_MIN * (1 + ca.fabs(M[j, j]))
        D.append(ca.if_else(positive, dj, 0.0))
        safe.append(ca.if_else(positive, dj, 1.0))
        L[j][j] = ca.SX(1.0)
        for i in range(j + 1, n):
            L[i][j] = (M[i, j] - sum((L[i][k] * L[j][k] * safe[k] for k in range(j)), ca.SX(0.0))) / safe[j]
    cols = []
    for c in range(rhs.shape[1]):
        y: list[ca.SX] = []
        for i in range(n):  # L y = b
            y.append(rhs[i, c] - sum((L[i][k] * y[k] for k in range(i)), ca.SX(0.0)))
        x: list[ca.SX] = [ca.SX(0.0)] * n
        for i in reversed(range(n)):  # D L' x = y
            x[i] = y[i] / safe[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), ca.SX(0.0))
        cols.append(ca.vertcat(*x))
    return ca.horzcat(*cols), D  # a pivot not above the threshold (or NaN) reads as 0


def finite(v: ca.SX | ca.MX) -> ca.SX | ca.MX:
    """1 if every element of ``v`` is finite (a NaN or inf makes the sum non-finite).

    Not ``norm_inf(v) < inf``: CasADi reduces with fmax, which skips NaN.
    """
    return ca.fabs(ca.sum1(ca.vec(v))) < np.inf


def multiple_shooting(prob: MPCProblem, H: ca.SX, J: ca.SX) -> bool:
    """Whether the QP has the structure the Riccati sweeps need (see :func:`_blocks_ok`)."""
    return _blocks_ok(prob, H, J)


def _blocks_ok(prob: MPCProblem, H: ca.SX, J: ca.SX) -> bool:
    """Whether H is block diagonal by stage and J has the multiple-shooting pattern with identity blocks."""
    nx, nu, N = prob.fns.nx, prob.fns.nu, prob.horizon
    xi = [list(range(k * nx, (k + 1) * nx)) for k in range(N + 1)]
    ui = [list(range(nx * (N + 1) + k * nu, nx * (N + 1) + (k + 1) * nu)) for k in range(N)]
    allowed_h = np.zeros((prob.nz, prob.nz), dtype=bool)
    for k in range(N + 1):
        idx = xi[k] + (ui[k] if k < N else [])
        allowed_h[np.ix_(idx, idx)] = True
    allowed_j = np.zeros((prob.ng, prob.nz), dtype=bool)
    allowed_j[np.ix_(xi[0], xi[0])] = True
    for k in range(N):
        allowed_j[np.ix_(xi[k + 1], xi[k] + ui[k] + xi[k + 1])] = True
    for M, allowed in ((H, allowed_h), (J, allowed_j)):
        rows, cols = M.sparsity().get_triplet()
        if not allowed[np.asarray(rows, dtype=int), np.asarray(cols, dtype=int)].all():
            return False
    for k in range(N + 1):  # the new state enters its own constraint as +I (scaled), a constant
        block = J[xi[k], xi[k]]
        if not block.is_constant() or not np.array_equal(np.asarray(ca.DM(ca.evalf(block))), np.eye(nx)):
            return False
    return True


class _Stages(NamedTuple):
    """The QP's blocks by stage: ``dx_{k+1} = A dx + B du + e``, cost ``Q, S, R, q, r``."""

    A: list[ca.SX]
    B: list[ca.SX]
    e: list[ca.SX]
    Q: list[ca.SX]
    S: list[ca.SX]
    R: list[ca.SX]
    q: list[ca.SX]
    r: list[ca.SX]


def _xs(prob: MPCProblem, k: int) -> slice:
    """State ``k`` in the stacked ``z = [X_0..X_N, U_0..U_{N-1}]``."""
    nx = prob.fns.nx
    return slice(k * nx, (k + 1) * nx)


def _us(prob: MPCProblem, k: int) -> slice:
    """Input ``k`` in the stacked ``z``."""
    nx, nu, N = prob.fns.nx, prob.fns.nu, prob.horizon
    return slice(nx * (N + 1) + k * nu, nx * (N + 1) + (k + 1) * nu)


def _stages(prob: MPCProblem, H: ca.SX, grad: ca.SX, g: ca.SX, J: ca.SX) -> _Stages:
    """The stage blocks of the QP ``min 0.5 d'Hd + grad'd  s.t.  g + J d = 0``."""
    N = prob.horizon
    xs, us = (lambda k: _xs(prob, k)), (lambda k: _us(prob, k))
    return _Stages(
        A=[-J[xs(k + 1), xs(k)] for k in range(N)],
        B=[-J[xs(k + 1), us(k)] for k in range(N)],
        e=[-g[xs(k)] for k in range(N + 1)],
        Q=[H[xs(k), xs(k)] for k in range(N + 1)],
        S=[H[xs(k), us(k)] for k in range(N)],
        R=[H[us(k), us(k)] for k in range(N)],
        q=[grad[xs(k)] for k in range(N + 1)],
        r=[grad[us(k)] for k in range(N)],
    )


def input_diagonal(prob: MPCProblem) -> ca.Sparsity:
    """The pattern of the inputs' diagonal in the Hessian, where :func:`shift_is_enough`'s shift goes."""
    idx = list(range(prob.fns.nx * (prob.horizon + 1), prob.nz))
    return ca.Sparsity.triplet(prob.nz, prob.nz, idx, idx)


def _cost_to_go(Q: ca.SX, A: ca.SX, P: ca.SX, G: ca.SX, sol: ca.SX) -> ca.SX:
    """``Q + A'PA - G'sol`` (``sol = Hu^-1 G``) for symmetric ``Q`` and ``P``: the upper triangle, mirrored.

    Symmetric by construction, so it needs no symmetrising, and computing half of the
    entries saves a tenth of the cart pole's fast-path arithmetic.
    """
    PA = P @ A
    n = Q.shape[0]
    out = ca.SX(n, n)
    for i in range(n):
        for j in range(i, n):
            v = Q[i, j] + ca.dot(A[:, i], PA[:, j]) - ca.dot(G[:, i], sol[:, j])
            out[i, j] = v
            if j != i:
                out[j, i] = v
    return out


def shift_is_enough(prob: MPCProblem, H: ca.SX, J: ca.SX, mu: ca.SX) -> ca.SX:
    """1 if ``H`` with every input block shifted by ``mu I`` is strictly convex on the linearised dynamics.

    The backward Riccati sweep with every input free: each pivot must be positive and at
    least ``mu / 2`` (see the module docstring). A caller tries the shifts ``0`` and
    ``SHIFTS * (1 + max |H_ij|)`` and takes the smallest that is enough; ``0`` is enough
    exactly where the QP is convex on the dynamics already. ``H`` and ``J`` may be symbols
    with the patterns of the NLP's Hessian and Jacobian, which must have the multiple-shooting
    structure (:func:`multiple_shooting`): the identity blocks of ``J`` are then not read.
    """
    N = prob.horizon
    st = _stages(prob, H, ca.SX.zeros(prob.nz), ca.SX.zeros(prob.ng), J)
    eye = ca.SX.eye(prob.fns.nu)
    P = st.Q[N]
    ok = ca.SX(1.0)
    for k in reversed(range(N)):
        Hu = st.R[k] + mu * eye + st.B[k].T @ P @ st.B[k]
        G = st.S[k].T + st.B[k].T @ P @ st.A[k]
        sol, pivots = _ldl_solve(Hu, G)
        for piv in pivots:
            ok = ca.logic_and(ok, ca.logic_and(piv > 0, piv >= 0.5 * mu))
        P = _cost_to_go(st.Q[k], st.A[k], P, G, sol)
    return ok


def riccati_qp(
    prob: MPCProblem, z: ca.SX, lam_x_prev: ca.SX, H: ca.SX, grad: ca.SX, g: ca.SX, J: ca.SX
) -> RiccatiStep | None:
    """The SQP's QP solved by Riccati on the active set guessed from ``lam_x_prev``.

    The QP is ``min 0.5 d'Hd + grad'd  s.t.  g + J d = 0,  lbz <= z + d <= ubz``
    (all SX expressions of the same symbols).

    Returns:
        The step, or ``None`` if the NLP lacks the multiple-shooting structure this needs
        (then use the general QP solver).
    """
    if not _blocks_ok(prob, H, J):
        return None
    nx, nu, N = prob.fns.nx, prob.fns.nu, prob.horizon

    def X(v: Any, k: int) -> Any:
        return v[_xs(prob, k)]

    def U(v: Any, k: int) -> Any:
        return v[_us(prob, k)]

    lbz, ubz = ca.DM(prob.lbz), ca.DM(prob.ubz)
    lb_d, ub_d = lbz - z, ubz - z  # bounds on the step

    # Active-set guess: an input bound stays active where its multiplier is non-zero.
    upper = [ca.logic_and(U(lam_x_prev, k) > 0, ca.DM(np.isfinite(U(prob.ubz, k)).astype(float))) for k in range(N)]
    lower = [ca.logic_and(U(lam_x_prev, k) < 0, ca.DM(np.isfinite(U(prob.lbz, k)).astype(float))) for k in range(N)]
    free = [1 - upper[k] - lower[k] for k in range(N)]
    fixed_value = [
        ca.if_else(upper[k], U(ub_d, k), 0) + ca.if_else(lower[k], U(lb_d, k), 0) for k in range(N)
    ]  # the step that puts a fixed input on its bound (0 for free inputs)

    st = _stages(prob, H, grad, g, J)
    A, B, e, Q, S, R, q, r = st

    # The fixed inputs become constants: mask them out of the free variables v.
    Fm = [ca.diag(free[k]) for k in range(N)]
    eye = ca.SX.eye(nu)
    Rt = [Fm[k] @ R[k] @ Fm[k] + (eye - Fm[k]) for k in range(N)]
    St = [S[k] @ Fm[k] for k in range(N)]
    Bt = [B[k] @ Fm[k] for k in range(N)]
    qt = [q[k] + S[k] @ fixed_value[k] for k in range(N)] + [q[N]]
    rt = [Fm[k] @ (r[k] + R[k] @ fixed_value[k]) for k in range(N)]
    et = [e[0]] + [e[k + 1] + B[k] @ fixed_value[k] for k in range(N)]

    # Backward sweep.
    P, p = Q[N], q[N]
    K: list[ca.SX] = [ca.SX()] * N
    kff: list[ca.SX] = [ca.SX()] * N
    pivots: list[ca.SX] = []
    stage_pivots: list[list[ca.SX]] = [[]] * N
    for k in reversed(range(N)):
        Pe_p = P @ et[k + 1] + p
        Hu = Rt[k] + Bt[k].T @ P @ Bt[k]
        G = St[k].T + Bt[k].T @ P @ A[k]
        gu = rt[k] + Bt[k].T @ Pe_p
        sol, piv = _ldl_solve(Hu, ca.horzcat(G, gu))
        pivots += piv
        stage_pivots[k] = piv
        K[k], kff[k] = -sol[:, :nx], -sol[:, nx]
        P = _cost_to_go(Q[k], A[k], P, G, sol[:, :nx])
        p = qt[k] + A[k].T @ Pe_p + G.T @ kff[k]

    # Forward sweep: the step d.
    dx = [et[0]]
    du = []
    for k in range(N):
        du.append(Fm[k] @ (K[k] @ dx[k] + kff[k]) + fixed_value[k])
        dx.append(A[k] @ dx[k] + B[k] @ du[k] + e[k + 1])
    d = ca.vertcat(*dx, *du)

    # Multipliers from stationarity, with the true (unmasked) blocks.
    lam = [ca.SX()] * (N + 1)
    lam[N] = -(Q[N] @ dx[N] + q[N])
    mu_u = [ca.SX()] * N
    for k in reversed(range(N)):
        lam[k] = A[k].T @ lam[k + 1] - (Q[k] @ dx[k] + S[k] @ du[k] + q[k])
        mu_u[k] = B[k].T @ lam[k + 1] - (S[k].T @ dx[k] + R[k] @ du[k] + r[k])
    lam_g = ca.vertcat(*lam)
    # Free inputs carry no bound multiplier: their mu is the sweep's stationarity error.
    lam_x = ca.vertcat(ca.SX.zeros(nx * (N + 1)), *[(1 - free[k]) * mu_u[k] for k in range(N)])
    # The states' stationarity and the dynamics hold by construction (the recursions
    # above), so the free inputs' mu is the whole KKT residual.
    residual = ca.mmax(ca.fabs(ca.vertcat(*[free[k] * mu_u[k] for k in range(N)])))

    # Verification: convexity, primal feasibility, dual signs, and nothing NaN or inf
    # (each check is a comparison, false for NaN, and-chained below: no fmin/fmax).
    checks = [piv > 0 for piv in pivots] + [finite(d), finite(lam_g), finite(lam_x)]
    slack = 1e-12
    for k in range(N):
        checks.append(ca.logic_and(du[k] >= U(lb_d, k) - slack, du[k] <= U(ub_d, k) + slack))
        checks.append(ca.logic_or(1 - upper[k], mu_u[k] >= 0))
        checks.append(ca.logic_or(1 - lower[k], mu_u[k] <= 0))
    if np.isfinite(prob.lbz[: nx * (N + 1)]).any() or np.isfinite(prob.ubz[: nx * (N + 1)]).any():
        dX = d[: nx * (N + 1)]
        checks.append(ca.logic_and(dX >= lb_d[: nx * (N + 1)] - slack, dX <= ub_d[: nx * (N + 1)] + slack))
    verified = ca.SX(1.0)
    for c in checks:
        for i in range(c.numel()):
            verified = ca.logic_and(verified, c[i])

    return RiccatiStep(
        d, lam_g, lam_x, verified, residual, ca.vertcat(*[ca.vertcat(*stage_pivots[k]) for k in range(N)])
    )


def active_set_update(prob: MPCProblem, z: ca.SX, guess: ca.SX, d: ca.SX, lam_x: ca.SX, pivots: ca.SX) -> ca.SX:
    """The next active-set guess after :func:`riccati_qp` failed to verify ``guess`` (signs, as ``lam_x``).

    One change at a time, the most urgent first (changing every wrong input at once
    makes faces on which two neighbouring inputs are free along a concave direction,
    and the guesses jump about): a free input on which the QP is concave on this face
    (its pivot is not positive, so its minimum over the box is at a bound) goes to the
    bound farther from its stationary value; else the free input farthest beyond a
    bound goes onto it; else the fixed input whose multiplier has the wrong sign by the
    most is freed. Each is a step of a primal-dual active-set method that knows the QP
    need not be convex.

    Returns:
        The guess for the next try: ``+1`` upper, ``-1`` lower, ``0`` free, on the inputs.
    """
    nx, nu, N = prob.fns.nx, prob.fns.nu, prob.horizon
    start = nx * (N + 1)
    big = 1e12  # priority classes, far apart: a score within a class stays below it
    scores, values, signs = [], [], []
    for i in range(nu * N):
        iz = start + i
        lo, hi = float(prob.lbz[iz]), float(prob.ubz[iz])
        upper = guess[iz] > 0 if np.isfinite(hi) else ca.SX(0)
        lower = guess[iz] < 0 if np.isfinite(lo) else ca.SX(0)
        free = ca.logic_not(ca.logic_or(upper, lower))
        stationary = z[iz] + d[iz]  # where the step puts the input
        score, value = ca.SX(0), ca.SX(0)
        wrong = ca.logic_or(ca.logic_and(upper, lam_x[iz] < 0), ca.logic_and(lower, lam_x[iz] > 0))
        score = ca.if_else(wrong, big + ca.fmin(ca.fabs(lam_x[iz]), 0.5 * big), score)
        for bound, side, beyond in ((hi, 1, stationary - hi), (lo, -1, lo - stationary)):
            if np.isfinite(bound):
                out = ca.logic_and(free, beyond > 0)
                score = ca.if_else(out, 2 * big + ca.fmin(beyond, 0.5 * big), score)
                value = ca.if_else(out, side, value)
        if np.isfinite(lo) and np.isfinite(hi):
            concave = ca.logic_and(free, ca.logic_not(pivots[i] > 0))
            score = ca.if_else(concave, 3 * big, score)
            value = ca.if_else(concave, ca.if_else(stationary > 0.5 * (lo + hi), -1, 1), value)
        scores.append(score)
        values.append(value)
        signs.append(ca.if_else(upper, 1, ca.if_else(lower, -1, 0)))
    top = ca.mmax(ca.vertcat(*scores))
    taken = ca.SX(0)
    out = []
    for score, value, sign in zip(scores, values, signs, strict=True):
        pick = ca.logic_and(ca.logic_and(score >= top, score > 0), ca.logic_not(taken))  # the first of a tie
        taken = ca.logic_or(taken, pick)
        out.append(ca.if_else(pick, value, sign))
    return ca.vertcat(ca.SX.zeros(start), *out)
