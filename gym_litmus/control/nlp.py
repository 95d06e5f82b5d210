"""The MPC's nonlinear program, built once and shared by the stepwise and compiled solvers.

Multiple shooting over the horizon ``N``: decision variables are the states
``X_0..X_N`` and inputs ``U_0..U_{N-1}``, equality constraints ``X_0 = x`` and
``X_{k+1} = f(X_k, U_k, W_k)``, input bounds and optional state bounds. The parameter
is ``p = [x, vec(W)]``: zero disturbances for the nominal MPC, the true future for the
oracle. Variables are scaled, ``X = sx * Xs`` and ``U = su * Us``, by the magnitudes of
X0 and of the input bounds, so that a reactor temperature in K and a heat flow in
kJ/min are as well conditioned as a cart position in m.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from gym_litmus.model.approx import ControlTask, ModelFunctions
from gym_litmus.type_aliases import Array

__all__ = ["MPCProblem"]


def _magnitude(lb: Array, ub: Array) -> Array:
    """Per-component scale: the largest bound magnitude, 1 where both bounds are 0."""
    m = np.maximum(np.abs(lb), np.abs(ub))
    return np.where(m > 0, m, 1.0)


@dataclass(frozen=True, eq=False)
class MPCProblem:
    """The symbolic NLP and its numeric bounds (scaled variables).

    Attributes:
        z: Decision variables ``[vec(Xs), vec(Us)]`` (SX).
        p: Parameters ``[x, vec(W)]`` (SX).
        f: Objective (SX).
        g: Equality constraints, scaled by ``sx`` (SX).
        lbz: Lower bounds of ``z``.
        ubz: Upper bounds of ``z``.
        sx: State scales.
        su: Input scales.
    """

    fns: ModelFunctions
    task: ControlTask
    z: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    lbz: Array
    ubz: Array
    sx: Array
    su: Array
    n_shared: int = 0

    @classmethod
    def build(cls, fns: ModelFunctions, task: ControlTask) -> MPCProblem:
        nx, nu, nw, N = fns.nx, fns.nu, fns.nw, int(task.horizon)
        # a model's trailing ``shared_parameters`` entries of w are one value for the whole
        # horizon (a correction's fitted values), so p carries them once, not N times
        n_shared = int(getattr(fns.model, "shared_parameters", 0) or 0)
        sx_np = _magnitude(task.array("x0_lb"), task.array("x0_ub"))
        su_np = _magnitude(task.array("u_lb"), task.array("u_ub"))
        sx, su = ca.DM(sx_np), ca.DM(su_np)
        Xs = ca.SX.sym("X", nx, N + 1)
        Us = ca.SX.sym("U", nu, N)
        x0 = ca.SX.sym("x0", nx)
        W = ca.SX.sym("W", nw - n_shared, N)
        theta = ca.SX.sym("theta", n_shared)
        X = [sx * Xs[:, k] for k in range(N + 1)]
        U = [su * Us[:, k] for k in range(N)]
        cost = 0
        cons = [(X[0] - x0) / sx]
        for k in range(N):
            cost += task.stage_cost(X[k], U[k])
            cons.append((X[k + 1] - fns.f(X[k], U[k], ca.vertcat(W[:, k], theta))) / sx)
        if task.terminal_cost is not None:
            cost += task.terminal_cost(X[N])
        inf = np.inf
        x_lb, x_ub = task.array("x_lb"), task.array("x_ub")
        lbX = np.tile((x_lb if x_lb is not None else np.full(nx, -inf)) / sx_np, N + 1)
        ubX = np.tile((x_ub if x_ub is not None else np.full(nx, inf)) / sx_np, N + 1)
        # The initial state is fixed by an equality constraint, so its bounds stay free.
        lbX[:nx], ubX[:nx] = -inf, inf
        return cls(
            fns=fns,
            task=task,
            z=ca.vertcat(ca.vec(Xs), ca.vec(Us)),
            p=ca.vertcat(x0, ca.vec(W), theta),
            f=cost,
            g=ca.vertcat(*cons),
            lbz=np.concatenate([lbX, np.tile(task.array("u_lb") / su_np, N)]),
            ubz=np.concatenate([ubX, np.tile(task.array("u_ub") / su_np, N)]),
            sx=sx_np,
            su=su_np,
            n_shared=n_shared,
        )

    @property
    def horizon(self) -> int:
        return int(self.task.horizon)

    @property
    def n_window(self) -> int:
        """Entries of ``p`` after the initial state: ``vec(W)`` and the shared parameters."""
        return int(self.p.numel()) - self.fns.nx

    @property
    def nz(self) -> int:
        return int(self.z.numel())

    @property
    def ng(self) -> int:
        return int(self.g.numel())

    @property
    def u0_slice(self) -> slice:
        """Where the first (scaled) input sits in ``z``."""
        start = self.fns.nx * (self.horizon + 1)
        return slice(start, start + self.fns.nu)

    def nlp_dict(self) -> dict[str, ca.SX]:
        return {"x": self.z, "p": self.p, "f": self.f, "g": self.g}

    def initial_guess(self, x: Array) -> Array:
        """Cold start: every state at ``x``, inputs at 0 (clipped to the bounds)."""
        nu, N = self.fns.nu, self.horizon
        u0 = np.clip(np.zeros(nu * N), self.lbz[-nu * N :], self.ubz[-nu * N :])
        return np.concatenate([np.tile(x / self.sx, N + 1), u0])

    def shift(self, v: Array, with_inputs: bool = True) -> Array:
        """Shift a plan (or multipliers) by one step, repeating the last element."""
        nx, nu, N = self.fns.nx, self.fns.nu, self.horizon
        Xp = v[: nx * (N + 1)]
        Xs = np.concatenate([Xp[nx:], Xp[-nx:]])
        if not with_inputs:
            return Xs
        Up = v[nx * (N + 1) :]
        return np.concatenate([Xs, Up[nu:], Up[-nu:]])
