"""Where a model or cost stops being finite: values and the derivatives the MPC needs.

An SQP step needs ``f`` and its Jacobian, and the gradient and Hessian of the costs; a
cost written with ``sqrt(x**2)`` is finite at 0 while its gradient is not, and a
``log`` of a state that a plan drives negative is NaN only away from X0. This module
finds the first such point and says what it is, so an MPC failure can be reported as
the model's non-finite value it is instead of as a solver failure.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from gym_litmus.model.approx import ControlTask, ModelFunctions
from gym_litmus.type_aliases import Array

__all__ = ["HINT", "first_nonfinite"]

#: What to try when a model or cost is not finite.
HINT = (
    "write it with CasADi operations (casadi.sin, not math.sin), keep log and sqrt arguments in their domain "
    "(bounds or a clip with casadi.fmax), and give sqrt/abs at 0 a finite derivative (casadi.sqrt(v + 1e-12))"
)


def _derivative_functions(fns: ModelFunctions, task: ControlTask) -> list[tuple[str, ca.Function]]:
    # w stays a symbol, evaluated at 0 numerically: substituting a 0 constant would let
    # CasADi simplify a NaN * w away (math.sin of a symbol is a NaN constant)
    x, u, w = ca.SX.sym("x", fns.nx), ca.SX.sym("u", fns.nu), ca.SX.sym("w", fns.nw)
    xu = ca.vertcat(x, u)
    f = fns.f(x, u, w)
    out = [
        ("model.f", ca.Function("f", [x, u, w], [f])),
        ("the Jacobian of model.f", ca.Function("df", [x, u, w], [ca.vec(ca.jacobian(f, xu))])),
        ("model.g", ca.Function("g", [x, u, w], [fns.g(x, u, w)])),
    ]
    stage = ca.SX(task.stage_cost(x, u))
    out += [
        ("task.stage_cost", ca.Function("l", [x, u, w], [stage])),
        ("the gradient of task.stage_cost", ca.Function("dl", [x, u, w], [ca.gradient(stage, xu)])),
        ("the Hessian of task.stage_cost", ca.Function("d2l", [x, u, w], [ca.vec(ca.hessian(stage, xu)[0])])),
    ]
    if task.terminal_cost is not None:
        term = ca.SX(task.terminal_cost(x))
        out += [
            ("task.terminal_cost", ca.Function("V", [x, u, w], [term])),
            ("the gradient of task.terminal_cost", ca.Function("dV", [x, u, w], [ca.gradient(term, x)])),
            ("the Hessian of task.terminal_cost", ca.Function("d2V", [x, u, w], [ca.vec(ca.hessian(term, x)[0])])),
        ]
    return out


def first_nonfinite(
    fns: ModelFunctions, task: ControlTask, X: Array, U: Array, shared: Array | None = None
) -> str | None:
    """The first of f, g, the costs and their derivatives that is not finite at a row of (X, U).

    Args:
        fns: The model's functions.
        task: The control task (its costs).
        X: States, one per row.
        U: Inputs, one per row.
        shared: Values of the model's trailing ``shared_parameters`` entries of ``w`` (a
            learnt correction's fit), which are not a disturbance: they are evaluated at
            these values, the disturbance at 0.

    Returns:
        A sentence naming the function, the point and the value, or ``None`` when all are finite.
    """
    X, U = np.atleast_2d(X), np.atleast_2d(U)
    W = np.zeros((fns.nw, X.shape[0]))
    if shared is not None and len(shared):
        W[fns.nw - len(shared) :] = np.asarray(shared, dtype=float)[:, None]
    for name, fn in _derivative_functions(fns, task):
        values = np.asarray(fn.map(X.shape[0])(X.T, U.T, W))
        bad = ~np.isfinite(values).all(axis=0)
        if bad.any():
            i = int(np.argmax(bad))
            shown = values[:, i].tolist()
            shown = shown if len(shown) <= 8 else [*shown[:8], "..."]
            return f"{name} is not finite at x={X[i].tolist()}, u={U[i].tolist()} (w = 0): {shown}"
    return None
