"""A Riccati fast path for the SQP's QP, verified by the QP's own optimality conditions.

Each SQP iteration of :mod:`gym_litmus.compiled` solves a QP whose equality constraints
are the linearised dynamics of the multiple-shooting NLP. With the set of active input
bounds guessed from the warm-start multipliers (a bound whose multiplier was non-zero
stays active, the inputs on it are fixed), that QP is a linear-quadratic control problem,
solved exactly by one backward Riccati sweep and one forward sweep: ``O(N)`` small dense
operations, all symbolic (SX), so they compile with the rest of the QP data.

The guess is then *verified*: every Riccati pivot is positive (the reduced Hessian is
positive definite, so the QP is convex on the free inputs), the free inputs and all
states lie within their bounds, and each fixed input's bound multiplier has the sign
of an active bound. Those are the KKT conditions of the convex QP, so a verified
result is the QP's solution, not an approximation of it. An unverified guess (an
active set that changed, an indefinite Hessian) falls back to the general QP solver.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from gym_litmus.nlp import MPCProblem

__all__ = ["finite", "riccati_qp"]


def _ldl_solve(M: ca.SX, rhs: ca.SX) -> tuple[ca.SX, list[ca.SX]]:
    """Solve ``M X = rhs`` for a small dense symmetric ``M`` by LDL' (no pivoting); return X and the pivots."""
    n = M.shape[0]
    L = [[ca.SX(0.0)] * n for _ in range(n)]
    D: list[ca.SX] = []
    for j in range(n):
        dj = M[j, j] - sum((L[j][k] ** 2 * D[k] for k in range(j)), ca.SX(0.0))
        D.append(dj)
        L[j][j] = ca.SX(1.0)
        for i in range(j + 1, n):
            L[i][j] = (M[i, j] - sum((L[i][k] * L[j][k] * D[k] for k in range(j)), ca.SX(0.0))) / dj
    cols = []
    for c in range(rhs.shape[1]):
        y: list[ca.SX] = []
        for i in range(n):  # L y = b
            y.append(rhs[i, c] - sum((L[i][k] * y[k] for k in range(i)), ca.SX(0.0)))
        x: list[ca.SX] = [ca.SX(0.0)] * n
        for i in reversed(range(n)):  # D L' x = y
            x[i] = y[i] / D[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), ca.SX(0.0))
        cols.append(ca.vertcat(*x))
    return ca.horzcat(*cols), D


def finite(v: ca.SX | ca.MX) -> ca.SX | ca.MX:
    """1 if every element of ``v`` is finite (a NaN or inf makes the sum non-finite).

    Not ``norm_inf(v) < inf``: CasADi reduces with fmax, which skips NaN.
    """
    return ca.fabs(ca.sum1(ca.vec(v))) < np.inf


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


def riccati_qp(
    prob: MPCProblem, z: ca.SX, lam_x_prev: ca.SX, H: ca.SX, grad: ca.SX, g: ca.SX, J: ca.SX
) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX] | None:
    """The SQP's QP solved by Riccati on the active set guessed from ``lam_x_prev``.

    The QP is ``min 0.5 d'Hd + grad'd  s.t.  g + J d = 0,  lbz <= z + d <= ubz``
    (all SX expressions of the same symbols).

    Returns:
        ``(d, lam_g, lam_x, verified)`` as SX, in CasADi's sign convention
        (``H d + grad + J' lam_g + lam_x = 0``), or ``None`` if the NLP lacks the
        multiple-shooting structure this needs (then use the general QP solver).
    """
    if not _blocks_ok(prob, H, J):
        return None
    nx, nu, N = prob.fns.nx, prob.fns.nu, prob.horizon

    def xs(k: int) -> slice:  # state k in the stacked z = [X_0..X_N, U_0..U_{N-1}]
        return slice(k * nx, (k + 1) * nx)

    def us(k: int) -> slice:
        return slice(nx * (N + 1) + k * nu, nx * (N + 1) + (k + 1) * nu)

    def X(v: Any, k: int) -> Any:
        return v[xs(k)]

    def U(v: Any, k: int) -> Any:
        return v[us(k)]

    lbz, ubz = ca.DM(prob.lbz), ca.DM(prob.ubz)
    lb_d, ub_d = lbz - z, ubz - z  # bounds on the step

    # Active-set guess: an input bound stays active where its multiplier is non-zero.
    upper = [ca.logic_and(U(lam_x_prev, k) > 0, ca.DM(np.isfinite(U(prob.ubz, k)).astype(float))) for k in range(N)]
    lower = [ca.logic_and(U(lam_x_prev, k) < 0, ca.DM(np.isfinite(U(prob.lbz, k)).astype(float))) for k in range(N)]
    free = [1 - upper[k] - lower[k] for k in range(N)]
    fixed_value = [
        ca.if_else(upper[k], U(ub_d, k), 0) + ca.if_else(lower[k], U(lb_d, k), 0) for k in range(N)
    ]  # the step that puts a fixed input on its bound (0 for free inputs)

    A = [-J[xs(k + 1), xs(k)] for k in range(N)]  # dx_{k+1} = A dx + B du + e
    B = [-J[xs(k + 1), us(k)] for k in range(N)]
    e = [-X(g, k) for k in range(N + 1)]
    Q = [H[xs(k), xs(k)] for k in range(N + 1)]
    S = [H[xs(k), us(k)] for k in range(N)]
    R = [H[us(k), us(k)] for k in range(N)]
    q = [X(grad, k) for k in range(N + 1)]
    r = [U(grad, k) for k in range(N)]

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
    for k in reversed(range(N)):
        Pe_p = P @ et[k + 1] + p
        Hu = Rt[k] + Bt[k].T @ P @ Bt[k]
        G = St[k].T + Bt[k].T @ P @ A[k]
        gu = rt[k] + Bt[k].T @ Pe_p
        sol, piv = _ldl_solve(Hu, ca.horzcat(G, gu))
        pivots += piv
        K[k], kff[k] = -sol[:, :nx], -sol[:, nx]
        P = Q[k] + A[k].T @ P @ A[k] + G.T @ K[k]
        P = 0.5 * (P + P.T)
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
    # Free inputs carry no bound multiplier (their mu is round-off); states none by the guess.
    lam_x = ca.vertcat(ca.SX.zeros(nx * (N + 1)), *[(1 - free[k]) * mu_u[k] for k in range(N)])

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
    return d, lam_g, lam_x, verified
