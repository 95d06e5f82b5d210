"""Continuous-force cart pole with the paper's three disturbance scenarios (Sec. IV-A).

The physics are gymnasium's ``CartPole-v1`` (Euler, tau = 0.02 s) with a continuous
force in [-10, 10] N. The plant adds a disturbance to the state after each Euler
step; the approximate model (:class:`CartPoleModel`, ``env.unwrapped.approx_model``)
is the undisturbed physics with a full additive disturbance ``x_next = f(x, u) + w``,
``w`` in R^4, whose set W the litmus test identifies from data.

The plant is written separately in numpy, as a real system would be: it agrees with
the model to floating-point round-off, not bit for bit.

The model declares its physical constants as grey-box parameters (``model.params``:
``m_cart``, ``m_pole``, ``half_length``), read by ``f`` at call time, so that
:func:`gym_litmus.calibrate` can fit them to data. The plant always has the nominal
values (:data:`NOMINAL_PARAMS`, gymnasium's): a model built with others, e.g.
``CartPoleModel(m_pole=0.13)``, is wrong by exactly that, and every scenario's plant is
the model's equations at the nominal values plus the scenario's disturbance.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, Literal

import casadi as ca
import numpy as np

from gym_litmus.errors import InvalidArgumentError
from gym_litmus.model.approx import ControlTask, Model, QuadraticCost, lqr_terminal_cost
from gym_litmus.model.fastcall import NumpyCall
from gym_litmus.model.params import merge_params
from gym_litmus.type_aliases import Array, Symbolic
from gym_litmus_envs._base import ModelEnv

__all__ = ["CartPoleEnv", "CartPoleModel", "NOMINAL_PARAMS", "SCENARIOS", "cartpole_task"]

Scenario = Literal["velocity-noise", "state-noise", "constant-bias", "none"]
SCENARIOS: tuple[str, ...] = ("velocity-noise", "state-noise", "constant-bias")

GRAVITY, MASS_CART, MASS_POLE, HALF_LENGTH, TAU, FORCE_MAX = 9.8, 1.0, 0.1, 0.5, 0.02, 10.0
TOTAL_MASS = MASS_CART + MASS_POLE
POLEMASS_LENGTH = MASS_POLE * HALF_LENGTH
#: The model's grey-box parameters at their nominal values, which are also the plant's (read-only).
NOMINAL_PARAMS: Mapping[str, float] = MappingProxyType(
    {"m_cart": MASS_CART, "m_pole": MASS_POLE, "half_length": HALF_LENGTH}
)
X0_LB = (-0.3, -0.2, -0.2, -0.2)
X0_UB = (0.3, 0.2, 0.2, 0.2)
_V_LOW, _V_HIGH = -0.01, 0.01  # the velocity-noise scenario's disturbance on v
#: Stage-cost weights (ours; the paper does not publish its tuned MPC cost).
Q_WEIGHTS = (1.0, 0.1, 1.0, 0.1)
R_WEIGHT = 0.01


class CartPoleModel(Model):
    """Cart-pole physics with an additive disturbance on all four states.

    Args:
        **params: Values of the grey-box parameters (``m_cart``, ``m_pole`` in kg,
            ``half_length`` in m) other than the nominal ones; the task's LQR terminal
            cost is computed with them.

    Raises:
        InvalidArgumentError: An unknown parameter name or a value that is not a finite number.
    """

    state_names = ("x", "v", "theta", "omega")
    state_units = ("m", "m/s", "rad", "rad/s")
    input_names = ("force",)
    input_units = ("N",)

    nx, nu, nw, dt = 4, 1, 4, TAU
    disturbance_matrix = np.eye(4)
    #: Read by ``f`` at call time. The class attribute is the nominal set, for subclasses
    #: whose ``__init__`` does not call this one; an instance holds its own dict.
    params: Mapping[str, float] = NOMINAL_PARAMS

    def __init__(self, **params: float) -> None:
        self.params = merge_params(NOMINAL_PARAMS, params, "CartPoleModel")
        self.task = cartpole_task(self)

    def f(self, x: Symbolic, u: Symbolic, w: Symbolic) -> Symbolic:
        p = self.params
        m_pole, half_length = p["m_pole"], p["half_length"]
        # Python floats at the nominal values give the very constants (and graph) of the
        # plant's module-level ones: 0.1 * 0.5 and 1.0 + 0.1 round the same way.
        total_mass, polemass_length = p["m_cart"] + m_pole, m_pole * half_length
        s, v, th, om = x[0], x[1], x[2], x[3]
        force = u[0]
        sin, cos = ca.sin(th), ca.cos(th)
        temp = (force + polemass_length * om**2 * sin) / total_mass
        th_acc = (GRAVITY * sin - cos * temp) / (half_length * (4.0 / 3.0 - m_pole * cos**2 / total_mass))
        x_acc = temp - polemass_length * th_acc * cos / total_mass
        return ca.vertcat(s + TAU * v, v + TAU * x_acc, th + TAU * om, om + TAU * th_acc) + w

    # No __reduce__: the default pickle carries params and the task as they are, so a
    # copy from gym_litmus.with_params (which keeps the task it was given) survives a
    # trip to a worker process, and unpickling solves no Riccati equation.


def cartpole_task(model: Model | None = None, horizon: int = 20, n_steps: int = 200) -> ControlTask:
    """The cart-pole regulation task: quadratic cost, LQR terminal cost, X0 of the paper."""
    model = CartPoleModel() if model is None else model
    Q, R = np.diag(Q_WEIGHTS), np.array([[R_WEIGHT]])
    return ControlTask(
        u_lb=(-FORCE_MAX,),
        u_ub=(FORCE_MAX,),
        x0_lb=X0_LB,
        x0_ub=X0_UB,
        stage_cost=QuadraticCost.from_arrays(Q, R),
        terminal_cost=lqr_terminal_cost(model, Q, R),
        horizon=horizon,
        n_steps=n_steps,
    )


class CartPoleEnv(ModelEnv):
    """Cart pole with a continuous force and a disturbance scenario.

    Observation: the state ``[s, v, theta, omega]``. Action: force in N,
    ``Box(-10, 10, (1,))``. Reward: minus the task's stage cost. The registered env
    truncates episodes at 200 steps.

    Args:
        scenario: ``"velocity-noise"`` (uniform on v in [-0.01, 0.01]), ``"state-noise"``
            (uniform on all states in [-0.002, 0.002]^4), ``"constant-bias"``
            (+0.005 rad/s on omega every step) or ``"none"``.
        render_mode: ``None`` or ``"rgb_array"``.

    ``reset(options={"initial_state": x0})`` starts from ``x0``; otherwise the initial
    state is drawn uniformly from X0 = [-0.3, 0.3] x [-0.2, 0.2]^3.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / TAU))}

    def __init__(self, scenario: Scenario = "velocity-noise", render_mode: str | None = None) -> None:
        if scenario not in (*SCENARIOS, "none"):
            raise InvalidArgumentError(f"scenario must be one of {(*SCENARIOS, 'none')}, got {scenario!r}")
        super().__init__(CartPoleModel(), render_mode)
        self.scenario = scenario

    def _disturbance(self) -> Array:
        if self.scenario == "velocity-noise":
            return np.array([0.0, self.np_random.uniform(_V_LOW, _V_HIGH), 0.0, 0.0])
        if self.scenario == "state-noise":
            return self.np_random.uniform(-0.002, 0.002, size=4)
        if self.scenario == "constant-bias":
            return np.array([0.0, 0.0, 0.0, 0.005])
        return np.zeros(4)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """:meth:`ModelEnv.step <gym_litmus_envs._base.ModelEnv.step>`, bit for bit, on Python floats.

        The same IEEE operations in the same order: the stage cost's own SX instructions
        (:class:`_PythonCost`), ``np.sin``/``np.cos`` of the same float64, and the
        disturbance from the same draw of the generator; without numpy's per-scalar
        overhead it is about 3x faster, which a lockstep collection's step is made of.
        """
        cost = self._stage_cost
        if type(action) is np.ndarray and action.shape == (1,) and action.dtype.kind in "fiu":
            force = float(action[0])  # the value np.asarray(action, float64) holds
        else:
            a = np.asarray(action, dtype=np.float64).reshape(-1)
            if a.shape != (1,):  # fails (or not) as the base class lets it
                return super().step(action)
            force = float(a[0])
        if cost is None:
            return super().step(action)
        if force == force:  # np.clip's rule: NaN stays NaN, else max then min
            force = min(max(force, float(self.action_space.low[0])), float(self.action_space.high[0]))
        s, v, th, om = x = self.state.tolist()
        reward = -cost(x, force)
        sin, cos = float(np.sin(th)), float(np.cos(th))
        temp = (force + POLEMASS_LENGTH * om**2 * sin) / TOTAL_MASS
        th_acc = (GRAVITY * sin - cos * temp) / (HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * cos**2 / TOTAL_MASS))
        x_acc = temp - POLEMASS_LENGTH * th_acc * cos / TOTAL_MASS
        nxt = (s + TAU * v, v + TAU * x_acc, th + TAU * om, om + TAU * th_acc)
        if self.scenario == "velocity-noise":
            # uniform(-0.01, 0.01) is -0.01 + (0.01 - -0.01) * random(): the same draw, 5x cheaper
            rng = self._np_random if self._np_random is not None else self.np_random
            d = _V_LOW + (_V_HIGH - _V_LOW) * rng.random()
            self.state = np.array([nxt[0] + 0.0, nxt[1] + d, nxt[2] + 0.0, nxt[3] + 0.0])  # + [0, d, 0, 0]
        else:
            self.state = np.array(nxt) + self._disturbance()
        return self.state.copy(), reward, False, False, {}

    @property
    def _stage_cost(self) -> _PythonCost | None:
        """The env's stage cost ``l(x, u)`` on Python floats, found at the first step (``None``: it cannot be)."""
        cost = self.__dict__.get("_python_cost", False)
        if cost is False:
            cost = self.__dict__["_python_cost"] = _PythonCost.cached(self._cost.fn)
        return cost

    def plant_step(self, x: Array, u: Array) -> Array:
        s, v, th, om = x
        force = u[0]
        sin, cos = np.sin(th), np.cos(th)
        temp = (force + POLEMASS_LENGTH * om**2 * sin) / TOTAL_MASS
        th_acc = (GRAVITY * sin - cos * temp) / (HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * cos**2 / TOTAL_MASS))
        x_acc = temp - POLEMASS_LENGTH * th_acc * cos / TOTAL_MASS
        return np.array([s + TAU * v, v + TAU * x_acc, th + TAU * om, om + TAU * th_acc]) + self._disturbance()

    def render(self) -> np.ndarray | None:
        """An RGB frame (``render_mode="rgb_array"``): the track, the cart and the pole."""
        if self.render_mode != "rgb_array":
            return None
        h, w, scale = 200, 400, 400 / 4.8  # pixels per metre over a 4.8 m track
        img = np.full((h, w, 3), 255, dtype=np.uint8)
        img[150, :] = 0
        cx = int(np.clip(w / 2 + self.state[0] * scale, 0, w - 1))
        img[140:160, max(cx - 20, 0) : cx + 20] = (60, 60, 60)
        t = np.linspace(0.0, 2 * HALF_LENGTH * scale, 200)
        px = np.clip((cx + t * np.sin(self.state[2])).astype(int), 0, w - 1)
        py = np.clip((140 - t * np.cos(self.state[2])).astype(int), 0, h - 1)
        img[py, px] = (200, 80, 40)
        return img


#: CasADi SX operations :class:`_PythonCost` writes as Python, each one IEEE operation as in CasADi.
_PY_OPS = {
    ca.OP_ADD: "{0} + {1}",
    ca.OP_SUB: "{0} - {1}",
    ca.OP_MUL: "{0} * {1}",
    ca.OP_DIV: "{0} / {1}",
    ca.OP_NEG: "-{0}",
    ca.OP_SQ: "{0} * {0}",
    ca.OP_TWICE: "2.0 * {0}",
    ca.OP_ASSIGN: "{0}",
}


#: :meth:`_PythonCost.cached`'s results, by the serialized Function.
_PYTHON_COSTS: dict[str, _PythonCost | None] = {}


class _PythonCost:
    """A scalar SX Function ``l(x, u)`` as Python code that runs its instructions in order.

    Python floats are IEEE doubles and each instruction is one rounding, as in CasADi's
    virtual machine, so the result is bit for bit the Function's (:meth:`of` checks it on
    a few hundred points). Immutable: a copy is the object itself; it pickles as its code.
    """

    def __init__(self, source: str) -> None:
        namespace: dict[str, Any] = {}
        exec(compile(source, "<stage cost as Python>", "exec"), namespace)
        self.source, self._fn = source, namespace["stage_cost"]

    def __call__(self, x: list[float], u: float) -> float:
        return self._fn(x, (u,))  # type: ignore[no-any-return]

    def __reduce__(self) -> tuple[type[_PythonCost], tuple[str]]:
        return (_PythonCost, (self.source,))

    def __deepcopy__(self, memo: dict[int, Any]) -> _PythonCost:
        return self

    @classmethod
    def cached(cls, fn: ca.Function) -> _PythonCost | None:
        """:meth:`of`, once per Function's content in a process (every env of a task has its own Function)."""
        key = fn.serialize()
        if key not in _PYTHON_COSTS:
            if len(_PYTHON_COSTS) >= 64:  # a few tasks in practice; never unbounded
                _PYTHON_COSTS.pop(next(iter(_PYTHON_COSTS)))
            _PYTHON_COSTS[key] = cls.of(fn)
        return _PYTHON_COSTS[key]

    @classmethod
    def of(cls, fn: ca.Function) -> _PythonCost | None:
        """``fn`` (dense SX, inputs ``x`` and ``u``, one output) as Python; ``None`` where it cannot be."""
        try:
            if not fn.is_a("SXFunction") or fn.n_in() != 2 or fn.n_out() != 1 or fn.nnz_out(0) != 1:
                return None
            lines = ["def stage_cost(x, u):"]
            for i in range(fn.n_instructions()):
                op, args, outs = fn.instruction_id(i), fn.instruction_input(i), fn.instruction_output(i)
                if op == ca.OP_INPUT:
                    lines.append(f"    w{outs[0]} = {'x' if args[0] == 0 else 'u'}[{args[1]}]")
                elif op == ca.OP_OUTPUT:
                    lines.append(f"    return w{args[0]}")
                elif op == ca.OP_CONST:
                    lines.append(f"    w{outs[0]} = {float(fn.instruction_constant(i))!r}")
                elif op in _PY_OPS:
                    lines.append(f"    w{outs[0]} = " + _PY_OPS[op].format(*(f"w{a}" for a in args)))
                else:
                    return None
            cost = cls("\n".join(lines) + "\n")
            call = NumpyCall(fn)
            rng = np.random.default_rng(0)
            for scale in (1e-3, 1.0, 1e3):
                xs, us = rng.normal(0, scale, (100, fn.nnz_in(0))), rng.normal(0, scale, 100)
                for x, u in zip(xs, us, strict=True):
                    if cost(x.tolist(), float(u)).hex() != float(call(x, u)[0]).hex():  # type: ignore[index]
                        return None
        except Exception:  # anything unexpected: the env keeps the CasADi call
            return None
        return cost
