"""``check_model(env, model)``: find a model/env mismatch in well under a second.

:func:`gym_litmus.check` runs it first, so that a wrong dimension, a model that does
not pickle or a cost that is NaN is an error before collection and the kappa loops
run, not after. It is also what a user runs first when writing a model. Failures are
typed :class:`~gym_litmus.errors.LitmusError`\\ s naming the argument; doubts are
warnings (:class:`~gym_litmus.errors.LitmusWarning`), kept in :attr:`ModelCheck.warnings`
and in the report.
"""

from __future__ import annotations

import pickle
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np

from gym_litmus.data.reset import InitialStateSetter, ResetFn, make_to_state
from gym_litmus.data.spaces import require_box_actions
from gym_litmus.errors import (
    ConformanceError,
    DimensionMismatchError,
    InvalidArgumentError,
    InvalidModelError,
    LitmusWarning,
    NegativeCostError,
    NonFiniteDataError,
    NonFiniteModelError,
)
from gym_litmus.model.approx import ApproxModel, ControlTask, ModelFunctions, validate_model
from gym_litmus.model.diagnose import HINT, first_nonfinite
from gym_litmus.model.names import variable_names
from gym_litmus.runtime.wording import counted
from gym_litmus.type_aliases import Array, StateFn

__all__ = ["ModelCheck", "check_model", "resolve_task"]

#: Random samples of X0 x U on which f, g and the costs must be finite.
N_SAMPLES = 64
#: A model whose one-step RMS error on a state exceeds this fraction of that state's RMS
#: change per step gets less than 3/4 of the change right: a doubt worth a warning.
PREDICTION_LIMIT = 0.5


@dataclass(frozen=True)
class ModelCheck:
    """What :func:`check_model` found.

    Attributes:
        nx: Model state dimension.
        nu: Input dimension.
        nw: Disturbance dimension.
        ny: Output dimension of ``g``.
        obs_dim: Size of the env's (flattened) observation.
        reset_method: How the env was put into an X0 state (:data:`~gym_litmus.data.reset.RESET_METHODS`).
        honours_initial_state: Whether it started in the requested state.
        picklable: Whether the model and task survive ``pickle`` (needed by process
            pools and Dask).
        n_transitions: Real env transitions the prediction check used (``n_steps``,
            across as many episodes as the env's terminations make).
        prediction_rms: Per state component, RMS of ``x_{k+1} - f(x_k, u_k, 0)`` on them.
        step_rms: Per state component, RMS of ``x_{k+1} - x_k`` (what predicting "no
            change" would miss): a model worse than that is suspect.
        env_dt: The env's control period where it states one (``unwrapped.dt`` or
            ``tau``), else None.
        warnings: Every doubt, in words.
        seconds: Wall time of the check (left out of equality).
        state_names: The model's names of its states (``model.state_names``, else ``x0,
            x1, ...``), which :meth:`__str__` prints; empty in a report written before it.
    """

    nx: int
    nu: int
    nw: int
    ny: int
    obs_dim: int
    reset_method: str
    honours_initial_state: bool
    picklable: bool
    n_transitions: int
    prediction_rms: tuple[float, ...]
    step_rms: tuple[float, ...]
    env_dt: float | None
    warnings: tuple[str, ...]
    seconds: float = field(compare=False)
    state_names: tuple[str, ...] = ()

    def __str__(self) -> str:
        names = self.state_names or tuple(f"x{j}" for j in range(len(self.prediction_rms)))
        pred = ", ".join(
            f"{name} {e:.3g} (step {s:.3g})"
            for name, e, s in zip(names, self.prediction_rms, self.step_rms, strict=True)
        )
        lines = [
            f"ModelCheck: nx={self.nx}, nu={self.nu}, nw={self.nw}, ny={self.ny}, observation size {self.obs_dim}",
            f"  initial states  {self.reset_method} ({'honoured' if self.honours_initial_state else 'NOT honoured'})",
            f"  picklable       {self.picklable}",
            f"  one-step RMS    {pred}  over {counted(self.n_transitions, 'real transition')}",
        ]
        lines += [f"  WARNING         {w}" for w in self.warnings]
        return "\n".join(lines)


def resolve_task(model: ApproxModel, task: ControlTask | None) -> ControlTask:
    """``task``, or ``model.task``; a clear error when neither is a :class:`ControlTask`."""
    task = getattr(model, "task", None) if task is None else task
    if not isinstance(task, ControlTask):
        raise InvalidModelError(f"task must be a ControlTask (or model.task must be set), got {type(task).__name__}")
    return task


def _function(name: str, fn: Any, args: list[ca.SX]) -> ca.Function:
    try:
        out = ca.Function(name.replace(".", "_"), args, [fn(*args)])
    except Exception as exc:
        raise InvalidModelError(f"{name} must accept CasADi symbols and use CasADi operations: {exc!r}") from exc
    if out.size_out(0) != (1, 1):
        raise DimensionMismatchError(f"{name} must return a scalar, got shape {out.size_out(0)}")
    return out


def _check_functions(fns: ModelFunctions, task: ControlTask, rng: np.random.Generator) -> None:
    """f, g, the stage and terminal cost trace, are finite with the derivatives an SQP step needs, and costs >= 0.

    Checked on samples of X0 x U (w = 0).
    """
    X = rng.uniform(task.array("x0_lb"), task.array("x0_ub"), size=(N_SAMPLES, fns.nx))
    U = rng.uniform(task.array("u_lb"), task.array("u_ub"), size=(N_SAMPLES, fns.nu))
    x, u = ca.SX.sym("x", fns.nx), ca.SX.sym("u", fns.nu)
    stage = _function("task.stage_cost", task.stage_cost, [x, u])  # a cost CasADi cannot trace is named here
    if task.terminal_cost is not None:
        _function("task.terminal_cost", task.terminal_cost, [x])
    found = first_nonfinite(fns, task, X, U)  # values first, then the derivatives
    if found is not None:
        raise NonFiniteModelError(f"{found}; the MPC cannot plan through it: {HINT}")
    cost = np.asarray(stage.map(N_SAMPLES)(X.T, U.T)).ravel()
    if np.any(cost < 0):
        i = int(np.argmin(cost))
        raise NegativeCostError(
            f"task.stage_cost must be >= 0, got {cost[i]!r} at x={X[i].tolist()}, u={U[i].tolist()}"
        )


def _picklable(model: ApproxModel, task: ControlTask) -> tuple[bool, str]:
    try:
        pickle.loads(pickle.dumps((model, task)))
    except Exception as exc:  # PicklingError, AttributeError (local object), TypeError
        return False, repr(exc)
    return True, ""


def env_dt(env: gym.Env[Any, Any]) -> float | None:
    base = env.unwrapped
    for attr in ("dt", "tau"):
        try:
            v = getattr(base, attr, None)
        except Exception:  # a property that needs a model not built yet
            v = None
        if isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v > 0:
            return float(v)
    return None


def _check_conformance(fns: ModelFunctions, X: Array, U: Array, X_next: Array) -> None:
    """Raise now, not after collection, if no ``w`` can explain a real transition."""
    from gym_litmus.data.trajectory import Transitions
    from gym_litmus.measure.identify import CONFORMANCE_TOL, disturbances_from_transitions

    data = Transitions(x=X, u=U, x_next=X_next, y_next=X_next, episode=np.zeros(len(X), int))
    _, err = disturbances_from_transitions(fns, data)
    tol = CONFORMANCE_TOL * max(1.0, float(np.max(np.abs(X_next))))
    if err > tol:
        raise ConformanceError(
            f"no disturbance w explains the env's transitions: max |f(x, u, w) - x_next| = {err:.3g} with the best w "
            f"(tolerance {tol:.3g}) on {counted(len(X), 'real transition')}; w must be able to reach every state, "
            "for instance an additive w on all of them (nw = nx, disturbance_matrix = numpy.eye(nx))"
        )


def check_model(
    env: gym.Env[Any, Any],
    model: ApproxModel,
    *,
    task: ControlTask | None = None,
    state_fn: StateFn | None = None,
    reset_fn: ResetFn | None = None,
    residuals: str = "state",
    require_pickle: bool = False,
    n_steps: int = 20,
    seed: np.random.SeedSequence | int = 0,
    warn: bool = True,
) -> ModelCheck:
    """Check a model against an env before the litmus test spends time on it.

    Checks the dimensions (``state_fn``'s output, the action space against ``nu``, the
    task's bounds), that ``f``, ``g`` and the costs trace with CasADi and are finite on
    samples of X0 x U, that the model pickles, whether ``reset`` can start the env in
    X0, the env's action bounds and control period against the task's and the model's,
    and the one-step prediction error on ``n_steps`` real transitions under random
    inputs against the state's own change per step. The env is reset and stepped.

    Args:
        env: The env (a :class:`~gym_litmus.LitmusWrapper` is checked through its inner
            env with its ``state_fn`` and ``reset_fn``, and records nothing).
        model: The approximate model.
        task: The control task; ``model.task`` by default.
        state_fn: Observation -> model state (identity by default).
        reset_fn: Hook that puts the env into a state, see :mod:`gym_litmus.data.reset`.
        residuals: ``"state"`` or ``"output"``; ``"output"`` requires ``g`` to return
            as many values as the flattened observation has.
        require_pickle: Raise if the model or task does not pickle (a process pool or
            Dask will run the kappa loops).
        n_steps: Real transitions for the prediction check.
        seed: Seeds the samples, the env reset, the initial state and the inputs.
        warn: Issue each doubt as a :class:`LitmusWarning` (``check()`` issues them itself).

    Returns:
        A :class:`ModelCheck`; every doubt is also issued as a :class:`LitmusWarning`.

    Raises:
        InvalidModelError: The model breaks the protocol or (``require_pickle``) does
            not pickle.
        DimensionMismatchError: Model, task, env and ``state_fn`` disagree on a size.
        NonFiniteDataError: f, g, a cost or an observed state is not finite.
        NegativeCostError: The stage cost is negative somewhere on X0 x U.
    """
    from gym_litmus.data.wrapper import LitmusWrapper

    t0 = time.perf_counter()
    if not isinstance(env, gym.Env):
        raise InvalidArgumentError(f"env must be a gymnasium.Env, got {type(env).__name__}")
    if isinstance(env, LitmusWrapper):
        state_fn = env.state_fn if state_fn is None else state_fn
        reset_fn = env.reset_fn if reset_fn is None else reset_fn
        env = env.env
    if state_fn is not None and not callable(state_fn):
        raise InvalidArgumentError(f"state_fn must be callable or None, got {type(state_fn).__name__}")
    if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 1):
        raise InvalidArgumentError(f"n_steps must be an int >= 1, got {n_steps!r}")
    validate_model(model)
    if int(model.nw) == 0:
        raise InvalidModelError(
            "model.nw is 0: the litmus test prices knowing the model's disturbance input w and identifies its box W "
            "from the data, so the model needs one. For a model you believe exact, pass "
            "gym_litmus.ProcessNoiseModel(model) (f(x, u, 0) + w, w on every state): if the plant matches it, W is "
            "{0}, kappa is 0 and the verdict is model-based-sufficient"
        )
    task = resolve_task(model, task)
    fns = ModelFunctions(model)
    task.check_dimensions(fns.nx, fns.nu)
    names = variable_names(model)  # state_names, input_names and units: one per component, before any work
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    ss_fns, ss_env = ss.spawn(2)
    _check_functions(fns, task, np.random.default_rng(ss_fns))
    doubts: list[str] = []

    picklable, why = _picklable(model, task)
    advice = (
        "define f (and any ODE, cost or output function) at module level instead of as a lambda or local "
        "function, or pass execution=ExecutionOptions(n_workers=1) to run in this process"
    )
    if not picklable and require_pickle:
        raise InvalidModelError(
            f"the model or its task does not pickle ({why}), so the kappa loops cannot run in worker processes; "
            + advice
        )
    if not picklable:
        doubts.append(
            f"the model or its task does not pickle ({why}): check() with worker processes will fail; {advice}"
        )

    require_box_actions(env)
    act = env.action_space
    if not isinstance(act, gym.spaces.Box) or act.shape != (fns.nu,):
        raise DimensionMismatchError(f"env.action_space must be a Box of shape (model.nu,) = ({fns.nu},), got {act}")
    u_lb, u_ub = task.array("u_lb"), task.array("u_ub")
    env_lb, env_ub = np.asarray(act.low, float), np.asarray(act.high, float)
    outside = (u_lb < env_lb - 1e-6 * np.abs(env_lb)) | (u_ub > env_ub + 1e-6 * np.abs(env_ub))
    if outside.any():
        doubts.append(
            f"task input bounds [{u_lb.tolist()}, {u_ub.tolist()}] exceed the env's action space "
            f"[{env_lb.tolist()}, {env_ub.tolist()}]: the env will clip what the MPC plans"
        )
    step_dt = env_dt(env)
    if step_dt is not None and abs(step_dt - float(model.dt)) > 0.01 * step_dt:
        doubts.append(f"model.dt = {model.dt} but the env steps {step_dt} s per action")

    obs_space = env.observation_space
    if not isinstance(obs_space, gym.spaces.Box) and state_fn is None:
        raise DimensionMismatchError(f"env.observation_space {obs_space} is not a Box; pass state_fn to map it")
    to_state = make_to_state(state_fn)
    setter = InitialStateSetter(to_state, reset_fn)
    rng = np.random.default_rng(ss_env)
    x0 = rng.uniform(task.array("x0_lb"), task.array("x0_ub"))
    obs, _, honoured = setter.reset(env, x0, seed=int(rng.integers(2**31)))
    obs_dim = (
        int(np.size(gym.spaces.flatten(obs_space, obs)))
        if not isinstance(obs_space, gym.spaces.Box)
        else int(np.size(obs))
    )
    if state_fn is not None and state_fn(obs) is None:
        raise InvalidArgumentError("state_fn returned None; it must return the model state (nx numbers)")
    try:
        state = to_state(obs)
    except Exception as exc:
        raise InvalidArgumentError(f"state_fn raised on the env's observation {obs!r}: {exc!r}") from exc
    if state.shape != (fns.nx,):
        raise DimensionMismatchError(
            f"the model state of an observation has {counted(state.size, 'entry', 'entries')}, expected model.nx = "
            f"{fns.nx}"
            + ("; pass state_fn to map the observation to the state" if state_fn is None else "; check state_fn")
        )
    if residuals == "output" and obs_dim != fns.ny:
        raise DimensionMismatchError(
            f"residuals='output' needs model.g to reproduce the observation: g returns {counted(fns.ny, 'value')}, the "
            f"(flattened) observation has {obs_dim}; write g accordingly or use residuals='state'"
        )
    if not honoured:
        doubts.append(
            "the env does not start in a requested initial state: it ignores reset(options={'initial_state': x0}) "
            "and no known convention (env.unwrapped.state, MuJoCo set_state) reproduced it, so data will start "
            "wherever the env likes, possibly far outside X0; pass reset_fn(env, x0) -> observation (or, if the env "
            "did start there, state_fn does not return the model state in the model's order and units)"
        )

    X, U, X_next = [], [], []
    for _ in range(4 * int(n_steps)):  # an env that terminates fast is reset into X0 again
        if len(X) >= n_steps:
            break
        if not np.isfinite(state).all():
            raise NonFiniteDataError(f"the env's observation gives a non-finite state: {state.tolist()}")
        u = np.clip(rng.uniform(u_lb, u_ub), env_lb, env_ub)
        obs, _, terminated, truncated, _ = env.step(u.astype(act.dtype))
        nxt = to_state(obs)
        X.append(state), U.append(u.astype(act.dtype).astype(float)), X_next.append(nxt)
        state = nxt
        if terminated or truncated:
            obs, _, _ = setter.reset(env, rng.uniform(task.array("x0_lb"), task.array("x0_ub")))
            state = to_state(obs)
    Xa, Ua, Xn = np.array(X), np.array(U), np.array(X_next)
    if not np.isfinite(Xn).all():
        raise NonFiniteDataError("the env's observations give non-finite states within the first steps")
    pred = fns.difference(Xn, fns.f_batch(Xa, Ua, np.zeros((len(Xa), fns.nw))))
    pred_rms = np.sqrt(np.mean(pred**2, axis=0))
    step_rms = np.sqrt(np.mean(fns.difference(Xn, Xa) ** 2, axis=0))
    scale = np.maximum(np.max(np.abs(Xn), axis=0), 1e-12)
    for j in np.flatnonzero((pred_rms > PREDICTION_LIMIT * step_rms) & (step_rms > 1e-6 * scale)):
        doubts.append(
            f"model.f gets less than 3/4 of the change of {names.states[j]} right on "
            f"{counted(len(Xa), 'real transition')} under random "
            f"inputs (RMS error {pred_rms[j]:.3g} against an RMS change of {step_rms[j]:.3g} per step): check dt, "
            "units, the sign and effect of u, and the order of state_fn's output (or the env is that noisy)"
        )
    _check_conformance(fns, Xa, Ua, Xn)
    limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    if isinstance(limit, int) and limit < task.n_steps:
        doubts.append(
            f"the env truncates episodes at {counted(limit, 'step')}, fewer than task.n_steps = {task.n_steps}: "
            "recorded episodes will be shorter than the kappa loops' episodes"
        )
    if warn:
        for msg in doubts:
            warnings.warn(msg, LitmusWarning, stacklevel=2)
    return ModelCheck(
        nx=fns.nx,
        nu=fns.nu,
        nw=fns.nw,
        ny=fns.ny,
        obs_dim=obs_dim,
        reset_method=str(setter.method),
        honours_initial_state=bool(honoured),
        picklable=picklable,
        n_transitions=len(Xa),
        prediction_rms=tuple(float(v) for v in pred_rms),
        step_rms=tuple(float(v) for v in step_rms),
        env_dt=step_dt,
        warnings=tuple(doubts),
        seconds=time.perf_counter() - t0,
        state_names=names.states,
    )
