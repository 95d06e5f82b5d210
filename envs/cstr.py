"""Continuously stirred tank reactor with a reversible reaction A <-> B (paper Sec. IV-B).

The paper's source (Machalek et al., ACC 2020) was not available to us and the paper
gives no values, so this is a documented, physically consistent stand-in:

    V dc_A/dt = F (c_A0 - c_A) - k_A c_A V + k_B c_B V
    V dc_B/dt = -F c_B + k_A c_A V - k_B c_B V
    dT/dt     = (F/V)(T0 - T) + (-dH)(k_A c_A - k_B c_B)/(rho c_p) + Q/(rho c_p V)
    k_i       = k0_i exp(-E_i / (R T))

V = 100 L, F = 5 L/min, c_A0 = 1 mol/L, T0 = 300 K, rho c_p = 4.18 kJ/(L K),
k0_A = 2.9e6 /min, E_A = 50 kJ/mol, k0_B = 1.56e9 /min, E_B = 75 kJ/mol,
dH = -25 kJ/mol, Q in [0, 2000] kJ/min. Sampled every minute (one RK4 step: 4 substeps change J by 5e-7 relative),
600-minute episodes. The steady-state c_B = tau k_A / (1 + tau (k_A + k_B)),
tau = V/F, peaks at about 0.75 near 385 K.

The approximate model overestimates k0_A by 10 % and underestimates k0_B by 5 %,
with an additive disturbance on all three states. The task maximises c_B while
spending little heat, as the nonnegative stage cost (c_A0 - c_B) + 1e-4 Q.

The model declares its rate constants as grey-box parameters (``model.params``:
``k0_a``, ``k0_b``, the model's values :data:`MODEL_PARAMS`), read by ``f`` at call
time, so that :func:`gym_litmus.calibrate` can fit them to data; the plant's are
:data:`TRUE_PARAMS` (k0_A = 2.9e6, k0_B = 1.56e9 /min). The plant is otherwise the
model's equations (same RK4 step), without noise.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

import casadi as ca
import numpy as np

from gym_litmus.model.approx import ControlTask, Model, discretize
from gym_litmus.model.params import merge_params
from gym_litmus.type_aliases import Array, Symbolic
from gym_litmus_envs._base import ModelEnv

__all__ = ["CSTREnv", "CSTRModel", "MODEL_PARAMS", "TRUE_PARAMS", "cstr_task", "steady_state"]

V, F, C_A0, T0, RHO_CP = 100.0, 5.0, 1.0, 300.0, 4.18
K0_A, E_A, K0_B, E_B, DH, R_GAS = 2.9e6, 50.0, 1.56e9, 75.0, -25.0, 8.314e-3  # kJ/mol, kJ/(mol K)
Q_MAX, DT, SUBSTEPS = 2000.0, 1.0, 1
W_B, W_Q = 1.0, 1e-4
X0_LB, X0_UB = (0.7, 0.0, 300.0), (1.0, 0.3, 340.0)
#: The model's rate constants (mismatch of the paper: +10 % on k0_A, -5 % on k0_B).
MODEL_K0_A, MODEL_K0_B = 1.10 * K0_A, 0.95 * K0_B
#: The model's grey-box parameters (read-only): its mismatched rate constants.
MODEL_PARAMS: Mapping[str, float] = MappingProxyType({"k0_a": MODEL_K0_A, "k0_b": MODEL_K0_B})
#: The plant's values of the same parameters.
TRUE_PARAMS: Mapping[str, float] = MappingProxyType({"k0_a": K0_A, "k0_b": K0_B})


def cstr_ode(k0_a: float, k0_b: float, exp: Callable[[Any], Any], stack: Callable[..., Any]) -> Callable:
    """The reactor's right-hand side for given rate constants, with ``exp``/``stack`` of numpy or CasADi."""

    def ode(x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        c_a, c_b, temp = x[0], x[1], x[2]
        k_a = k0_a * exp(-E_A / (R_GAS * temp))
        k_b = k0_b * exp(-E_B / (R_GAS * temp))
        rate = k_a * c_a - k_b * c_b
        return stack(
            (F / V) * (C_A0 - c_a) - rate,
            -(F / V) * c_b + rate,
            (F / V) * (T0 - temp) + (-DH) * rate / RHO_CP + u[0] / (RHO_CP * V),
        )

    return ode


def steady_state(temp: float, k0_a: float = K0_A, k0_b: float = K0_B) -> tuple[float, float, float]:
    """Analytic steady state at temperature ``temp``: ``(c_A, c_B, Q)``."""
    k_a = k0_a * np.exp(-E_A / (R_GAS * temp))
    k_b = k0_b * np.exp(-E_B / (R_GAS * temp))
    tau = V / F
    c_b = tau * k_a * C_A0 / (1 + tau * (k_a + k_b))
    c_a = C_A0 - c_b
    rate = k_a * c_a - k_b * c_b
    q = RHO_CP * V * (-(F / V) * (T0 - temp) - (-DH) * rate / RHO_CP)
    return c_a, c_b, q


class CSTRModel(Model):
    """The approximate reactor model: mismatched rate constants, additive w on all states.

    Args:
        **params: Rate constants (``k0_a``, ``k0_b`` in 1/min) other than the model's
            mismatched ones, :data:`MODEL_PARAMS`; ``CSTRModel(**TRUE_PARAMS)`` is the plant.

    Raises:
        InvalidArgumentError: An unknown parameter name or a value that is not a finite number.
    """

    state_names = ("c_A", "c_B", "T")
    state_units = ("mol/L", "mol/L", "K")
    input_names = ("Q",)
    input_units = ("kJ/min",)

    nx, nu, nw, dt = 3, 1, 3, DT
    disturbance_matrix = np.eye(3)
    #: Read by ``f`` at call time; the class attribute is the default set, an instance holds its own dict.
    params: Mapping[str, float] = MODEL_PARAMS

    def __init__(self, **params: float) -> None:
        self.params = merge_params(MODEL_PARAMS, params, "CSTRModel")
        self.task = cstr_task()

    def f(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        # built at call time from the current params, so that calibrate() can trace them as symbols
        step = discretize(cstr_ode(self.params["k0_a"], self.params["k0_b"], ca.exp, ca.vertcat), DT, "rk4", SUBSTEPS)
        return step(x, u, 0) + w

    # No __reduce__: the default pickle carries params and the task (the ODE closure is
    # made in f, not kept), so a copy from gym_litmus.with_params survives a worker process.


def _economic_cost(x: Symbolic, u: Symbolic) -> Symbolic:
    return W_B * (C_A0 - x[1]) + W_Q * u[0]


def cstr_task(horizon: int = 20, n_steps: int = 600) -> ControlTask:
    """Maximise c_B with little heat: l = (c_A0 - c_B) + 1e-4 Q >= 0 for c_B <= c_A0, Q >= 0."""
    return ControlTask(
        u_lb=(0.0,),
        u_ub=(Q_MAX,),
        x0_lb=X0_LB,
        x0_ub=X0_UB,
        stage_cost=_economic_cost,
        horizon=horizon,
        n_steps=n_steps,
    )


class CSTREnv(ModelEnv):
    """The reactor with the true rate constants; the model in ``approx_model`` has them wrong.

    Observation: ``[c_A, c_B, T]`` (mol/L, mol/L, K). Action: heat input Q in kJ/min,
    ``Box(0, 2000, (1,))``. Reward: ``-((c_A0 - c_B) + 1e-4 Q)``. 600 one-minute steps.
    """

    def __init__(self, render_mode: str | None = None) -> None:
        super().__init__(CSTRModel(), render_mode)
        self._step = discretize(cstr_ode(K0_A, K0_B, np.exp, lambda *c: np.array(c)), DT, "rk4", SUBSTEPS)

    def plant_step(self, x: Array, u: Array) -> Array:
        return np.asarray(self._step(x, u, 0.0), dtype=np.float64)
