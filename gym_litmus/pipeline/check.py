"""``check(env, model)``: the whole litmus test in one call.

record -> identify W -> kappa (Part 1) -> rho (Part 2) -> what learning realises -> the
report and its verdict (:class:`~gym_litmus.report.litmus_report.LitmusReport`). Each
stage is a function of :mod:`gym_litmus.pipeline.stages`; this module says where the
model comes from (as given, identified from data, or calibrated) and runs them in order.
"""

from __future__ import annotations

import contextlib
import dataclasses
import warnings
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from gym_litmus.errors import (
    InvalidArgumentError,
    InvalidModelError,
    InvalidTypeError,
    LitmusWarning,
)
from gym_litmus.pipeline.options import CheckOptions, ExecutionOptions, Settings
from gym_litmus.runtime.blas import blas_threads
from gym_litmus.runtime.seeding import phase_seed
from gym_litmus.runtime.wording import counted
from gym_litmus.runtime.workers import sigterm_as_interrupt
from gym_litmus.type_aliases import StateFn

if TYPE_CHECKING:  # imported where used: the options and the CLI's --help need no solver
    from gym_litmus.data.reset import ResetFn
    from gym_litmus.data.wrapper import LitmusWrapper
    from gym_litmus.model.approx import ApproxModel, ControlTask
    from gym_litmus.report.litmus_report import LitmusReport

__all__ = ["check"]


def check(
    env: gym.Env[Any, Any],
    model: ApproxModel | None = None,
    *,
    task: ControlTask | None = None,
    true_model: ApproxModel | None = None,
    state_fn: StateFn | None = None,
    reset_fn: ResetFn | None = None,
    seed: int = 0,
    options: CheckOptions | None = None,
    execution: ExecutionOptions | None = None,
    **keywords: Any,
) -> LitmusReport:
    """Run the litmus test: should you train an RL agent for ``env``?

    Args:
        env: A gymnasium env, or a :class:`~gym_litmus.data.wrapper.LitmusWrapper`
            holding recorded episodes (they are used first).
        model: The approximate model; default: the wrapper's, else the env's
            ``approx_model``; with neither and a ``task``, a model identified from data
            (``options.model.identify``; ``report.model_source`` says so).
        task: The control task; default ``model.task``.
        true_model: The plant's true model, where you have one (a benchmark, a
            simulator's own equations): the plant check also runs its MPC and reports
            ``report.plant.true_gain``, the ground truth of what model knowledge is worth.
        state_fn: Observation -> model state ``x``, for an env whose observation is not
            the state (a wrapper has its own).
        reset_fn: ``reset_fn(env, x0) -> observation``, for an env that ignores
            ``reset(options={"initial_state": x0})`` and follows none of the known
            conventions (:mod:`gym_litmus.data.reset`).
        seed: Root seed of every random draw; the same seed gives the same report.
        options: What the test computes (:class:`~gym_litmus.pipeline.options.CheckOptions`;
            default ``CheckOptions()``; ``CheckOptions.paper()`` is the paper's test).
        execution: How it runs (:class:`~gym_litmus.pipeline.options.ExecutionOptions`):
            compiled C, workers, progress, checkpoint, lockstep collection. No field of it
            changes the result.
        **keywords: The flat option names of earlier versions (``n_trajectories=``,
            ``jit=``, ...), deprecated: each goes to ``options`` or ``execution``, with a
            ``DeprecationWarning`` that names the new spelling.

    Every option is validated before any work; an error names it. SIGTERM ends a check
    as Ctrl-C does.

    Returns:
        The :class:`~gym_litmus.report.litmus_report.LitmusReport`; also stored as
        ``wrapper.report`` when ``env`` is a ``LitmusWrapper``.

    Raises:
        LitmusError: Each failure the package detects has its subclass
            (:mod:`gym_litmus.errors`): bad arguments, a model that does not fit the
            env, non-finite values, too little data, an env that raised, a checkpoint
            that cannot be written.
    """
    settings = _settings(seed, options, execution, keywords)
    # One BLAS thread: on a busy 2-core machine OpenBLAS's threads made a 6000 x 61 Gram
    # matrix of the residual fit take 187 ms instead of 2 ms (the check's own matrices are
    # small; its parallelism is its worker processes).
    from gym_litmus.control.jit import start_later_compiles
    from gym_litmus.data.wrapper import LitmusWrapper
    from gym_litmus.report.handover import attach as attach_handover

    start_later_compiles()  # those an earlier check in this process put off (a notebook's)
    with sigterm_as_interrupt(), blas_threads(1), contextlib.ExitStack() as cleanup:
        source = "given"
        if not isinstance(env, gym.Env):
            raise InvalidTypeError(f"env must be a gymnasium.Env, got {type(env).__name__}")
        if (
            model is None
            and not isinstance(env, LitmusWrapper)
            and getattr(env.unwrapped, "approx_model", None) is None
        ):
            env, source = _identified_wrapper(env, task, state_fn, reset_fn, settings)
            model = state_fn = reset_fn = None
        report, wrapper = _run(env, model, task, true_model, state_fn, reset_fn, settings, cleanup)
        held = report.handover  # a replaced report is a new object: it gets the same handover
        if source != "given":
            report = dataclasses.replace(report, model_source=source)
        if settings.model.calibrate:
            report = _with_calibration(report, wrapper, task, true_model, settings, cleanup)
        attach_handover(report, held)
        wrapper.report = report
        return report


def _settings(
    seed: int, options: CheckOptions | None, execution: ExecutionOptions | None, keywords: dict[str, Any]
) -> Settings:
    """The call's options, execution and seed, with the deprecated flat keywords sorted into them.

    Raises:
        InvalidArgumentError: A keyword that is no option, or a bad value.
        InvalidTypeError: ``options`` or ``execution`` of the wrong type.
    """
    options = CheckOptions() if options is None else options
    execution = ExecutionOptions() if execution is None else execution
    if not isinstance(options, CheckOptions):
        raise InvalidTypeError(f"options must be a CheckOptions or None, got {type(options).__name__}")
    if not isinstance(execution, ExecutionOptions):
        raise InvalidTypeError(f"execution must be an ExecutionOptions or None, got {type(execution).__name__}")
    if keywords:
        flat, runs = CheckOptions.flat_names(), ExecutionOptions.names()
        unknown = sorted(k for k in keywords if k not in flat and k not in runs)
        if unknown:
            raise InvalidArgumentError(
                f"check() got unknown keyword(s) {unknown}; it takes task, true_model, state_fn, reset_fn, seed, "
                f"options=CheckOptions(...) and execution=ExecutionOptions(...); the options are {sorted(flat)} and "
                f"the execution's {list(runs)}"
            )
        result = {k: v for k, v in keywords.items() if k in flat}
        how = {k: v for k, v in keywords.items() if k in runs}
        options = options.replace(**result)
        execution = dataclasses.replace(execution, **how)
        spelled = ", ".join(
            part
            for part in (
                f"options=CheckOptions.of({_call(result)})" if result else "",
                f"execution=ExecutionOptions({_call(how)})" if how else "",
            )
            if part
        )
        warnings.warn(
            f"check()'s flat option keywords are deprecated ({', '.join(keywords)}); write check(env, model, "
            f"{spelled}) instead",
            DeprecationWarning,
            stacklevel=3,
        )
    return Settings(options, execution, seed)


def _call(values: dict[str, Any]) -> str:
    """``values`` as keyword arguments in source form (long values shortened)."""

    def shown(v: Any) -> str:
        text = repr(v)
        return text if len(text) <= 40 else "..."

    return ", ".join(f"{k}={shown(v)}" for k, v in values.items())


class _Recorder:
    """A stand-in model while the data a model will be identified from are recorded (never used to plan)."""

    def __init__(self, nx: int, nu: int, dt: float) -> None:
        self.nx, self.nu, self.nw, self.dt = nx, nu, nx, dt

    def f(self, x: Any, u: Any, w: Any) -> Any:
        return x + w

    def g(self, x: Any, u: Any, w: Any) -> Any:
        return x


def _identified_wrapper(
    env: gym.Env[Any, Any],
    task: ControlTask | None,
    state_fn: StateFn | None,
    reset_fn: ResetFn | None,
    settings: Settings,
) -> tuple[LitmusWrapper, str]:
    """No model: record episodes under random inputs and identify one (:func:`gym_litmus.fit_model`)."""
    from gym_litmus.data.collect import collect_trajectories
    from gym_litmus.data.spaces import require_box_actions
    from gym_litmus.data.wrapper import LitmusWrapper
    from gym_litmus.fit.sysid import fit_model
    from gym_litmus.measure.preflight import env_dt
    from gym_litmus.model.approx import ControlTask

    if not isinstance(task, ControlTask):
        raise InvalidModelError(
            "model is None and the env has no approx_model: pass model=..., or task=ControlTask(...) (the cost, "
            "input bounds and X0) so that check() identifies a model from data (identify='linear')"
        )
    obs = env.observation_space
    if state_fn is None and not isinstance(obs, gym.spaces.Box):
        raise InvalidArgumentError(f"env.observation_space {obs} is not a Box; pass state_fn to map it to a state")
    require_box_actions(env)
    act = env.action_space
    nx, nu = len(task.x0_lb), int(np.prod(act.shape))
    dt = env_dt(env)
    recorder = LitmusWrapper(env, _Recorder(nx, nu, dt or 1.0), state_fn=state_fn, reset_fn=reset_fn)
    ss_identify = phase_seed(settings.seed, "identify")
    collect_trajectories(
        recorder,
        task,
        settings.collection.n_trajectories,
        seed=ss_identify,
        behaviour="random",
        progress=settings.execution.progress,
        lockstep=settings.execution.lockstep,
    )
    identified = fit_model(recorder, settings.model.identify, dt=dt or 1.0, task=task, seed=ss_identify)
    wrapper = LitmusWrapper(env, identified, state_fn=state_fn, reset_fn=reset_fn)
    for trajectory in recorder.trajectories:
        wrapper._keep(trajectory)
    wrapper.collection_index = recorder.collection_index
    fit = identified.fit
    source = (
        f"identified: {settings.model.identify} least squares on {counted(fit.n_transitions, 'transition')} under "
        f"random inputs (spectral radius {fit.spectral_radius:.3g}, {'stable' if fit.stable else 'NOT stable'})"
    )
    warnings.warn(
        f"no model was given: the test runs on a model {source}; its verdict is about that model",
        LitmusWarning,
        stacklevel=3,
    )
    return wrapper, source


def _with_calibration(
    report: LitmusReport,
    wrapper: LitmusWrapper,
    task: ControlTask | None,
    true_model: ApproxModel | None,
    settings: Settings,
    cleanup: contextlib.ExitStack,
) -> LitmusReport:
    """Calibrate the model's parameters on the data the test used, and run the test again on it."""
    from gym_litmus.data.wrapper import LitmusWrapper
    from gym_litmus.fit.calibration import calibrate as calibrate_model

    n = settings.collection.n_trajectories
    used = wrapper.trajectories[-n:]
    ss_calibrate = phase_seed(settings.seed, "calibrate")  # not the figures' child
    fitted = calibrate_model(wrapper.model, used, params=settings.model.calibrate_params, seed=ss_calibrate)
    if fitted.unidentified:
        warnings.warn(
            f"calibration: the recorded data cannot tell {', '.join(fitted.unidentified)} apart (only a combination "
            "of them is fixed); the calibrated model predicts as well, but do not read each value as the plant's; "
            "pass calibrate_params= a subset the data can separate",
            LitmusWarning,
            stacklevel=3,
        )
    again = LitmusWrapper(wrapper.env, fitted.model, state_fn=wrapper.state_fn, reset_fn=wrapper.reset_fn)
    for trajectory in used:
        again._keep(trajectory)  # the state does not depend on the model: the same data
    path = settings.execution.checkpoint_path
    inner = Settings(
        settings.options.replace(calibrate=False, calibrate_params=None),
        dataclasses.replace(settings.execution, checkpoint=None if path is None else path / "calibrated"),
        settings.seed,
    )
    calibrated, _ = _run(again, None, task, true_model, None, None, inner, cleanup)
    return dataclasses.replace(report, calibration=fitted.summary, calibrated=calibrated)


def _resolve_wrapper(
    env: gym.Env[Any, Any], model: ApproxModel | None, state_fn: StateFn | None, reset_fn: ResetFn | None
) -> LitmusWrapper:
    from gym_litmus.data.wrapper import LitmusWrapper

    for name, value in (("state_fn", state_fn), ("reset_fn", reset_fn)):
        if value is not None and not callable(value):
            raise InvalidTypeError(f"{name} must be callable or None, got {type(value).__name__}")
    if isinstance(env, LitmusWrapper):
        if model is not None and model is not env.model:
            raise InvalidArgumentError("model differs from the LitmusWrapper's model; pass one or the other")
        for name, value in (("state_fn", state_fn), ("reset_fn", reset_fn)):
            if value is not None:
                raise InvalidArgumentError(f"{name} is set on the LitmusWrapper; do not pass it to check() as well")
        return env
    if model is None:
        model = getattr(env.unwrapped, "approx_model", None)
        if model is None:
            raise InvalidModelError("model is required for an env without an approx_model attribute")
    return LitmusWrapper(env, model, state_fn=state_fn, reset_fn=reset_fn)


def _run(
    env: gym.Env[Any, Any],
    model: ApproxModel | None,
    task: ControlTask | None,
    true_model: ApproxModel | None,
    state_fn: StateFn | None,
    reset_fn: ResetFn | None,
    settings: Settings,
    cleanup: contextlib.ExitStack,
) -> tuple[LitmusReport, LitmusWrapper]:
    """The test's stages in order (:mod:`gym_litmus.pipeline.stages`), on one model."""
    from gym_litmus.measure.preflight import resolve_task
    from gym_litmus.pipeline import stages
    from gym_litmus.report.handover import Handover, attach

    wrapper = _resolve_wrapper(env, model, state_fn, reset_fn)
    run = stages.Run.open(env, wrapper, resolve_task(wrapper.model, task), true_model, settings, cleanup)
    model_check = stages.preflight(run)
    for msg in model_check.warnings:  # before the long stages, pointing at the caller
        warnings.warn(msg, LitmusWarning, stacklevel=3)
    stages.open_checkpoint(run)
    recorded = stages.record(run)
    identified = stages.identify(run, recorded)
    kappa, rho, fitted = stages.kappa_rho_fit(run, recorded, identified)
    realised = stages.realisable(run, kappa, fitted)
    sanity = stages.sanity(run, recorded, identified, kappa, realised)
    for msg in sanity.warnings:
        warnings.warn(msg, LitmusWarning, stacklevel=3)
    figure_data = stages.figures(run, recorded, identified, kappa, rho, realised)
    report = stages.report(run, model_check, recorded, identified, kappa, rho, realised, sanity, figure_data)
    for msg in report.doubts:
        warnings.warn(msg, LitmusWarning, stacklevel=3)
    # what the report does not store, for handing over its fix (report.policy, report.corrected_model)
    base = wrapper.env
    attach(
        report,
        Handover(run.model, run.task, wrapper.state_fn, wrapper.reset_fn, base.observation_space, base.action_space),
    )
    wrapper.report = report
    return report, wrapper
