"""``check(env, model)``: the whole litmus test in one call.

record -> identify W -> nominal and oracle closed loops -> kappa; residuals -> rho;
-> :class:`~gym_litmus.report.litmus_report.LitmusReport` with a verdict.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import Executor, ThreadPoolExecutor
from importlib import metadata
from typing import Any

import gymnasium as gym
import numpy as np

from gym_litmus.control.closed_loop import Loop
from gym_litmus.control.jit import resolve_jit
from gym_litmus.control.mpc import SolverName
from gym_litmus.data.checkpoint import Checkpoint, call_fingerprint
from gym_litmus.data.collect import Behaviour, CollectionSummary, collect_trajectories
from gym_litmus.data.reset import ResetFn
from gym_litmus.data.trajectory import Transitions, state_residuals
from gym_litmus.data.wrapper import LitmusWrapper
from gym_litmus.errors import (
    DimensionMismatchError,
    InvalidArgumentError,
    InvalidModelError,
    InvalidTypeError,
    LitmusWarning,
    NoDataError,
)
from gym_litmus.fit.calibration import calibrate as calibrate_model
from gym_litmus.fit.correction import CorrectedModel, fit_residual_model, process_share
from gym_litmus.fit.sysid import fit_model
from gym_litmus.measure.identify import identify_disturbance_set
from gym_litmus.measure.knowledge import KnowledgeAdvantage, knowledge_advantage
from gym_litmus.measure.learnability import Residuals, learnability
from gym_litmus.measure.preflight import check_model, env_dt, resolve_task
from gym_litmus.measure.realisable import learnable_gain, plant_gain
from gym_litmus.measure.sanity import assess_sanity
from gym_litmus.model.approx import ApproxModel, ControlTask, ModelFunctions, validate_model
from gym_litmus.model.disturbance import DisturbanceSet
from gym_litmus.model.params import declared_params
from gym_litmus.model.sampling import WSampling, disturbance_sampler
from gym_litmus.pipeline.options import CheckOptions
from gym_litmus.report.figure_data import build_figure_data
from gym_litmus.report.litmus_report import LitmusReport
from gym_litmus.runtime.seeding import SEED_PHASES, phase_seed
from gym_litmus.runtime.workers import executor_workers, own_pool, sigterm_as_interrupt
from gym_litmus.type_aliases import StateFn, WCenter

__all__ = ["check"]

#: Cap on the stepwise closed-loop scenarios of kappa_learnable (as many as kappa ran, up to this).
MAX_LEARNABLE_SCENARIOS = 40

_VERSIONED = ("gym-litmus", "gymnasium", "casadi", "numpy", "scipy", "pandas")


def _versions() -> dict[str, str]:
    out = {}
    for name in _VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _kappa(
    model: ApproxModel,
    W: DisturbanceSet,
    task: ControlTask,
    *,
    executor: Executor | None,
    n_workers: int,
    **options: Any,
) -> KnowledgeAdvantage:
    """:func:`knowledge_advantage`, in a process pool of our own when no executor is given."""
    with own_pool(executor, n_workers) as pool:
        return knowledge_advantage(model, W, task, executor=pool, **options)


def check(
    env: gym.Env[Any, Any],
    model: ApproxModel | None = None,
    *,
    task: ControlTask | None = None,
    seed: int = 0,
    n_trajectories: int = 50,
    behaviour: Behaviour = "mpc",
    exploration_noise: float = 0.1,
    state_fn: StateFn | None = None,
    reset_fn: ResetFn | None = None,
    residuals: Residuals = "state",
    w_center: WCenter = "identified",
    w_quantile: float = 0.0,
    w_sampling: WSampling = "uniform",
    irreducible_sampling: WSampling = "empirical",
    realisable: bool = True,
    plant_check: bool = True,
    n_plant_episodes: int = 20,
    true_model: ApproxModel | None = None,
    batch_size: int = 10,
    tol: float = 1e-3,
    min_batches: int = 3,
    max_batches: int = 50,
    kappa_threshold: float = 0.1,
    rho_threshold: float = 0.1,
    bias_z: float = 5.0,
    deterministic_tol: float = 1e-6,
    n_permutations: int = 20,
    rdc_features: int = 20,
    rdc_scale: float = 1 / 6,
    solver: SolverName = "compiled",
    loop: Loop = "compiled",
    jit: bool | None = None,
    executor: Executor | None = None,
    n_workers: int | None = None,
    progress: bool | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    lockstep: bool | int = True,
    calibrate: bool = False,
    calibrate_params: Sequence[str] | None = None,
    identify: str = "linear",
) -> LitmusReport:
    """Run the litmus test: should you train an RL agent for ``env``?

    Args:
        env: A gymnasium env, or a :class:`LitmusWrapper` holding recorded episodes.
        model: The approximate model; defaults to the wrapper's model.
        task: The control task; defaults to ``model.task``.
        seed: Root seed of every random draw; the same seed gives the same report.
        n_trajectories: Measured trajectories to use (paper: 50). If the wrapper holds
            fewer finished episodes, the missing ones are collected by driving the env.
        behaviour: Policy for collection: ``"mpc"`` (nominal MPC + noise), ``"random"``
            or ``policy(state, rng) -> action``.
        exploration_noise: Collection noise std, as a fraction of the half input range.
        state_fn: Observation -> model state ``x``, for a bare env whose observation is
            not the state (a wrapper has its own). Identification and learnability
            work on these states.
        reset_fn: ``reset_fn(env, x0) -> observation``, for a bare env that ignores
            ``reset(options={"initial_state": x0})`` and follows none of the known
            conventions (:mod:`gym_litmus.data.reset`); a wrapper has its own.
        residuals: What the learnability test looks at: ``"state"`` (default),
            ``x_{k+1} - f(x_k, u_k, 0)``, so that the verdict does not depend on how the
            env encodes its state; ``"output"``, the paper's ``y - g(f(x, u, 0))`` on the
            flattened observation, for which ``g`` must reproduce the observation.
        w_center: ``"identified"`` (default): W is the smallest box around the measured
            disturbances. ``"zero"``: the smallest box centred at 0. They differ for a
            constant disturbance, which the first keeps as a constant and the second
            turns into symmetric noise.
        w_quantile: 0 (default): W contains every measured disturbance (the paper).
            ``q > 0``: a robust W from the ``q`` and ``1 - q`` quantiles of each
            component, so that a few outlier transitions do not set it; the fraction of
            transitions it contains is reported (``report.w_conformance``).
        w_sampling: How the kappa loops draw w from W: ``"uniform"`` (default, the
            paper), ``"empirical"`` (i.i.d. resampling of the identified disturbances)
            or ``"block"`` (a block bootstrap of 20 steps within episodes, keeping their
            autocorrelation); :mod:`gym_litmus.model.sampling`.
        irreducible_sampling: The same for kappa_irreducible, which the verdict uses.
            Default ``"empirical"``: on the 14 cases of ``benchmarks/validity.py`` the
            paper's kappa came within 0.05 of the true-model gain on the plant in 10
            cases drawn this way (block bootstrap 9, uniform 5).
        realisable: Split what a learner could take from the data from what it could
            not (:mod:`gym_litmus.fit.correction`, :mod:`gym_litmus.measure.realisable`): fit
            ``m_hat(x, u)`` to the residuals, then ``kappa_learnable`` (the learnt
            correction's gain on the model) and ``kappa_irreducible`` (the paper's kappa
            on what the fit leaves). The verdict is based on them; ``False`` gives the
            paper's verdict.
        plant_check: With ``realisable``: run the nominal MPC and the MPC with the
            learnt correction on the real env (``n_plant_episodes`` each, same initial
            states and env seeds) and report the gain there; the verdict then uses it.
            A documented default for cheap simulators; turn it off for slow ones.
        n_plant_episodes: Episodes per controller of the plant check.
        true_model: The plant's true model, where you have one (a benchmark, a
            simulator's own equations): the plant check also runs its MPC and reports
            ``report.plant.true_gain``, the ground truth of what model knowledge is worth.
        batch_size: kappa scenarios per batch (paper: 10).
        tol: kappa convergence threshold per batch (paper: 0.001).
        min_batches: kappa batches always run.
        max_batches: Cap on kappa batches.
        kappa_threshold: kappa below this means model-based control is sufficient
            (default 0.1: less than 10 % cost to gain even with perfect knowledge).
        rho_threshold: Required excess of rho over its permutation null.
        bias_z: |t| above which a mean residual is a learnable bias.
        deterministic_tol: Relative spread below which a residual is deterministic.
        n_permutations: Permutations of the RDC null.
        rdc_features: RDC random features k (20).
        rdc_scale: RDC projection scale s (1/6).
        solver: Stepwise MPC solver for data collection and for re-running any scenario
            whose compiled loop was flagged: ``"compiled"`` (default; our SQP step, falling
            back to sqpmethod, then IPOPT), ``"sqp"`` (sqpmethod, then IPOPT) or ``"ipopt"``.
        loop: How the kappa closed loops run: ``"compiled"`` (default; converged SQP,
            one CasADi call per batch), ``"rti"`` (one SQP iteration per step: fastest,
            may bias J slightly) or ``"stepwise"`` (the MPC called from Python).
        jit: Compile the MPC's QP data to C with the system's C compiler, cached on disk
            (:mod:`gym_litmus.control.jit`): about 3x faster, same result. ``None`` (default) does
            so if a C compiler is found; the report records which ran.
        executor: Any ``concurrent.futures.Executor`` for the kappa scenarios, e.g. Dask's
            ``Client.get_executor(pure=False)``. kappa is the same whatever runs it.
        n_workers: Without ``executor``: 1 runs the scenarios in this process; more
            runs them in a process pool of that size, closed afterwards. ``None``
            (default) uses every core (``os.cpu_count()``).
        progress: Progress bars (collection, kappa batches); ``None`` (default) shows them
            only when attached to a terminal.
        checkpoint: A directory where each finished collection episode and kappa batch
            is written atomically (:mod:`gym_litmus.data.checkpoint`); after an interruption
            (even SIGKILL) the same call on the same directory resumes and returns the
            report an uninterrupted run gives (timings aside). A directory written with
            other settings is refused.
        lockstep: Collect the episodes as a batch, with one batched MPC call per step
            for all of them (:func:`~gym_litmus.data.collect.collect_trajectories`): the same
            transitions as one after another. ``True`` batches them all, an int caps the
            batch, ``False`` collects one at a time (envs whose hidden state carries
            across episodes need that; user wrappers and callable behaviours fall back
            to it by themselves).
        calibrate: Fit the model's declared parameters (``model.params``) to the
            recorded data (:func:`gym_litmus.calibrate`) and run the whole test again on
            the calibrated model, on the same data and seeds; ``report.calibration``
            and ``report.calibrated`` hold the result, and the verdict follows it
            (``"model-based-sufficient-after-calibration"`` when calibrating closes the
            gap).
        calibrate_params: The parameters to fit (default: every declared one).
        identify: For an env without a model (``model=None`` and no
            ``env.unwrapped.approx_model``): the model :func:`gym_litmus.fit_model`
            identifies from ``n_trajectories`` episodes under random inputs,
            ``"linear"`` (default) or ``"quadratic"``; ``task`` is required then.
            ``report.model_source`` says so.

    Every argument is validated before any work (:mod:`gym_litmus.pipeline.options`); an error
    names the argument as spelled here. SIGTERM ends a check as Ctrl-C does.

    Returns:
        The :class:`LitmusReport`; also stored as ``wrapper.report`` when ``env`` is a
        :class:`LitmusWrapper`.

    Raises:
        LitmusError: Each failure the package detects has its subclass
            (:mod:`gym_litmus.errors`): bad arguments, a model that does not fit the
            env, non-finite values, too little data, an env that raised, a checkpoint
            that cannot be written.
    """
    options = CheckOptions.from_keywords(
        n_trajectories=n_trajectories,
        behaviour=behaviour,
        exploration_noise=exploration_noise,
        w_center=w_center,
        w_quantile=w_quantile,
        w_sampling=w_sampling,
        batch_size=batch_size,
        tol=tol,
        min_batches=min_batches,
        max_batches=max_batches,
        solver=solver,
        loop=loop,
        residuals=residuals,
        rho_threshold=rho_threshold,
        bias_z=bias_z,
        deterministic_tol=deterministic_tol,
        n_permutations=n_permutations,
        rdc_features=rdc_features,
        rdc_scale=rdc_scale,
        realisable=realisable,
        plant_check=plant_check,
        n_plant_episodes=n_plant_episodes,
        irreducible_sampling=irreducible_sampling,
        kappa_threshold=kappa_threshold,
        seed=seed,
        jit=jit,
        executor=executor,
        n_workers=n_workers,
        progress=progress,
        checkpoint=checkpoint,
        lockstep=lockstep,
        calibrate=calibrate,
        calibrate_params=calibrate_params,
        identify=identify,
    )
    with sigterm_as_interrupt(), contextlib.ExitStack() as cleanup:
        source = "given"
        if not isinstance(env, gym.Env):
            raise InvalidTypeError(f"env must be a gymnasium.Env, got {type(env).__name__}")
        if (
            model is None
            and not isinstance(env, LitmusWrapper)
            and getattr(env.unwrapped, "approx_model", None) is None
        ):
            env, source = _identified_wrapper(env, task, state_fn, reset_fn, options)
            model = state_fn = reset_fn = None
        report, wrapper = _run(env, model, task, true_model, state_fn, reset_fn, options, cleanup)
        if source != "given":
            report = dataclasses.replace(report, model_source=source)
        if options.model.calibrate:
            report = _with_calibration(report, wrapper, task, true_model, options, cleanup)
        wrapper.report = report
        return report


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
    options: CheckOptions,
) -> tuple[LitmusWrapper, str]:
    """No model: record episodes under random inputs and identify one (:func:`gym_litmus.fit_model`)."""
    if not isinstance(task, ControlTask):
        raise InvalidModelError(
            "model is None and the env has no approx_model: pass model=..., or task=ControlTask(...) (the cost, "
            "input bounds and X0) so that check() identifies a model from data (identify='linear')"
        )
    obs = env.observation_space
    if state_fn is None and not isinstance(obs, gym.spaces.Box):
        raise InvalidArgumentError(f"env.observation_space {obs} is not a Box; pass state_fn to map it to a state")
    act = env.action_space
    if not isinstance(act, gym.spaces.Box):
        raise DimensionMismatchError(f"env.action_space must be a Box to identify a model, got {act}")
    nx, nu = len(task.x0_lb), int(np.prod(act.shape))
    dt = env_dt(env)
    recorder = LitmusWrapper(env, _Recorder(nx, nu, dt or 1.0), state_fn=state_fn, reset_fn=reset_fn)
    ss_identify = phase_seed(options.execution.seed, "identify")
    collect_trajectories(
        recorder,
        task,
        options.collection.n_trajectories,
        seed=ss_identify,
        behaviour="random",
        progress=options.execution.progress,
        lockstep=options.execution.lockstep,
    )
    identified = fit_model(recorder, options.model.identify, dt=dt or 1.0, task=task, seed=ss_identify)  # type: ignore[arg-type]
    wrapper = LitmusWrapper(env, identified, state_fn=state_fn, reset_fn=reset_fn)
    for trajectory in recorder.trajectories:
        wrapper._keep(trajectory)
    wrapper.collection_index = recorder.collection_index
    fit = identified.fit
    source = (
        f"identified: {options.model.identify} least squares on {fit.n_transitions} transitions under random "
        f"inputs (spectral radius {fit.spectral_radius:.3g}, {'stable' if fit.stable else 'NOT stable'})"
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
    options: CheckOptions,
    cleanup: contextlib.ExitStack,
) -> LitmusReport:
    """Calibrate the model's parameters on the data the test used, and run the test again on it."""
    n = options.collection.n_trajectories
    used = wrapper.trajectories[-n:]
    ss_calibrate = phase_seed(options.execution.seed, "calibrate")  # not the figures' child
    fitted = calibrate_model(wrapper.model, used, params=options.model.calibrate_params, seed=ss_calibrate)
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
    path = options.execution.checkpoint_path
    inner = dataclasses.replace(
        options,
        model=dataclasses.replace(options.model, calibrate=False, calibrate_params=None),
        execution=dataclasses.replace(options.execution, checkpoint=None if path is None else path / "calibrated"),
    )
    calibrated, _ = _run(again, None, task, true_model, None, None, inner, cleanup)
    return dataclasses.replace(report, calibration=fitted.summary, calibrated=calibrated)


def _resolve_wrapper(
    env: gym.Env[Any, Any], model: ApproxModel | None, state_fn: StateFn | None, reset_fn: ResetFn | None
) -> LitmusWrapper:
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


def _check_data_budget(wrapper: LitmusWrapper, task: ControlTask, options: CheckOptions) -> None:
    """Refuse, before collection, a call that cannot give enough transitions or would evict its own data."""
    n_traj = options.collection.n_trajectories
    cap = wrapper.max_episodes
    if cap is not None and n_traj > cap:
        raise InvalidArgumentError(
            f"n_trajectories={n_traj} is more than the LitmusWrapper keeps (max_episodes={cap}): collecting "
            f"them would drop the oldest episodes, including any you recorded; raise max_episodes or lower "
            "n_trajectories"
        )
    held = wrapper.trajectories[-n_traj:] if n_traj else []
    possible = sum(len(t) for t in held) + max(0, n_traj - len(held)) * task.n_steps
    need = options.learnability.min_transitions
    if possible < need:
        raise NoDataError(
            f"n_trajectories={n_traj} episodes of at most task.n_steps={task.n_steps} steps give at most {possible} "
            f"transitions; the learnability test needs at least {need} (2 (rdc_features + 1)); "
            "raise n_trajectories or the episode length"
        )


def _run(
    env: gym.Env[Any, Any],
    model: ApproxModel | None,
    task: ControlTask | None,
    true_model: ApproxModel | None,
    state_fn: StateFn | None,
    reset_fn: ResetFn | None,
    options: CheckOptions,
    cleanup: contextlib.ExitStack,
) -> tuple[LitmusReport, LitmusWrapper]:
    t_start = time.perf_counter()
    wrapper = _resolve_wrapper(env, model, state_fn, reset_fn)
    model = wrapper.model
    task = resolve_task(model, task)
    task.check_dimensions(int(model.nx), int(model.nu))
    if true_model is not None:
        validate_model(true_model, "true_model")
        if (int(true_model.nx), int(true_model.nu)) != (int(model.nx), int(model.nu)):
            raise DimensionMismatchError(
                f"true_model has nx={true_model.nx}, nu={true_model.nu}; the model has nx={model.nx}, nu={model.nu}"
            )
    mo, co, io, ko, lo, ro, vo, eo = (
        options.model,
        options.collection,
        options.identification,
        options.kappa,
        options.learnability,
        options.realisable,
        options.verdict,
        options.execution,
    )
    _check_data_budget(wrapper, task, options)
    if mo.calibrate:  # before any work: a model without parameters cannot be calibrated
        declared = declared_params(model)
        unknown = sorted(set(mo.calibrate_params or ()) - set(declared))
        if unknown:
            raise InvalidArgumentError(
                f"calibrate_params names {unknown}, which the model does not declare; it has {sorted(declared)}"
            )
    n_workers, executor, progress = eo.workers, eo.executor, eo.progress
    jit = resolve_jit(eo.jit)
    fns = ModelFunctions(model)
    ss_collect, ss_check, ss_kappa, ss_rho, ss_fit, ss_irreducible, ss_learnable, ss_plant = (
        phase_seed(eo.seed, phase) for phase in SEED_PHASES[:8]
    )
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    wrapper._finish_episode(terminated=False, truncated=False)  # the pre-flight steps must not join an episode
    model_check = check_model(
        wrapper,
        model,
        task=task,
        residuals=lo.residuals,
        # threads share the model; processes and Dask workers need it pickled
        require_pickle=(executor is not None and not isinstance(executor, ThreadPoolExecutor))
        or (executor is None and n_workers > 1),
        seed=ss_check,
        warn=False,
    )
    for msg in model_check.warnings:  # before the long phases, pointing at the caller
        warnings.warn(msg, LitmusWarning, stacklevel=3)
    timings["check_model"] = time.perf_counter() - t0

    store = None
    if eo.checkpoint_path is not None:
        fingerprint = call_fingerprint(options.fingerprint(), model, task, wrapper.env, jit)
        store = Checkpoint(eo.checkpoint_path, fingerprint, model, wrapper.env)
        cleanup.callback(store.close)
        restored = store.sync_episodes(list(wrapper.trajectories))
        if len(restored) > len(wrapper.trajectories):
            for t in restored[len(wrapper.trajectories) :]:
                wrapper._keep(t)
        indices = [t.info["collection_index"] for t in restored if t.info and "collection_index" in t.info]
        wrapper.collection_index = max([wrapper.collection_index, *(i + 1 for i in indices)])

    t0 = time.perf_counter()
    n_traj = co.n_trajectories
    missing = max(0, n_traj - len(wrapper.trajectories))
    if missing:
        collect_trajectories(
            wrapper,
            task,
            missing,
            seed=ss_collect,
            behaviour=co.behaviour,  # type: ignore[arg-type]
            exploration_noise=co.exploration_noise,
            solver=ko.solver,  # type: ignore[arg-type]
            jit=jit,
            progress=progress,
            lockstep=eo.lockstep,
            on_episode=None
            if store is None
            else (lambda t: store.save_episode(len(wrapper.trajectories) - 1 + wrapper.n_dropped, t)),
        )
    timings["collect"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    trajectories = wrapper.trajectories[-n_traj:] if n_traj else []
    summary = CollectionSummary.of(trajectories)
    data = Transitions.from_trajectories(trajectories)
    if len(data) < lo.min_transitions:
        raise NoDataError(
            f"the {len(trajectories)} episodes hold {len(data)} transitions (episodes ended early); the learnability "
            f"test needs at least {lo.min_transitions} (2 (rdc_features + 1)); raise n_trajectories"
        )
    ident = identify_disturbance_set(fns, data, center=io.w_center, quantile=io.w_quantile)  # type: ignore[arg-type]
    timings["identify"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    kappa_options = dict(
        batch_size=ko.batch_size,
        tol=ko.tol,
        min_batches=ko.min_batches,
        max_batches=ko.max_batches,
        solver=ko.solver,
        loop=ko.loop,
        executor=executor,
        n_workers=n_workers,
        progress=progress,
    )
    draws = disturbance_sampler(ident.W, ident.samples, data.episode, ko.w_sampling)  # type: ignore[arg-type]
    knowledge = _kappa(
        model,
        draws,
        task,
        seed=ss_kappa,
        jit=jit,
        store=None if store is None else store.batches("kappa", draws, ko.batch_size),
        **kappa_options,
    )
    timings["kappa"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    learn = learnability(
        fns,
        data,
        seed=ss_rho,
        rho_threshold=lo.rho_threshold,
        bias_z=lo.bias_z,
        deterministic_tol=lo.deterministic_tol,
        n_permutations=lo.n_permutations,
        k=lo.rdc_features,
        s=lo.rdc_scale,
        residuals=lo.residuals,  # type: ignore[arg-type]
    )
    timings["rho"] = time.perf_counter() - t0

    correction = learnable = irreducible = plant = None
    if ro.realisable:
        t0 = time.perf_counter()
        correction = fit_residual_model(fns, data, seed=ss_fit)
        # measurement noise is kept out of the plant: only the process part of e is drawn
        share = process_share(correction)
        leftovers = (state_residuals(fns, data) - correction.predict(data.x, data.u)) * share
        corrected = CorrectedModel(model, correction, task)
        ident_e = identify_disturbance_set(
            ModelFunctions(corrected),
            data,
            center=io.w_center,  # type: ignore[arg-type]
            quantile=io.w_quantile,
        )
        box_e = DisturbanceSet(tuple(np.asarray(ident_e.W.lower) * share), tuple(np.asarray(ident_e.W.upper) * share))
        W_e = disturbance_sampler(box_e, ident_e.samples * share, data.episode, ro.irreducible_sampling)  # type: ignore[arg-type]
        E = fns.disturbance_matrix
        same = correction.null and ro.irreducible_sampling == ko.w_sampling and not any(correction.measurement_noise)
        if same and E is not None and E.shape[0] == E.shape[1] and np.array_equal(E, np.eye(len(E))):
            irreducible = knowledge  # nothing learnt, w = the state residual: the same problem as kappa's
        else:
            irreducible = _kappa(
                corrected,
                W_e,
                task,
                seed=ss_irreducible,
                jit=False,
                store=None if store is None else store.batches("irreducible", W_e, ko.batch_size),
                name="kappa_irreducible",
                **kappa_options,
            )
        n_learnable = min(knowledge.n_scenarios, MAX_LEARNABLE_SCENARIOS)
        with own_pool(executor, n_workers) as pool:
            learnable = learnable_gain(
                model,
                correction,
                leftovers,
                task,
                n_scenarios=n_learnable,
                seed=ss_learnable,
                solver=ko.solver,  # type: ignore[arg-type]
                executor=pool,
                n_chunks=executor_workers(pool),
            )
        timings["realisable"] = time.perf_counter() - t0
        if ro.plant_check:
            t0 = time.perf_counter()
            plant = plant_gain(
                wrapper.env,
                wrapper.initial_state_setter,
                model,
                correction,
                task,
                n_episodes=ro.n_plant_episodes,
                seed=ss_plant,
                solver=ko.solver,  # type: ignore[arg-type]
                jit=jit,
                true_model=true_model,
            )
            timings["plant"] = time.perf_counter() - t0
    collected = [t for t in trajectories if t.info is not None and t.info.get("behaviour") == "mpc"]
    sanity = assess_sanity(
        trajectories,
        collected,
        task,
        ident,
        knowledge.nominal_cost,
        summary,
        wrapper.env,
        co.exploration_noise,
        plant_cost_per_step=None if plant is None else plant.nominal_cost_per_step,
        n_terminated=0 if plant is None else plant.n_terminated,
        lag1=() if correction is None else correction.lag1,
        measurement_noise=() if correction is None else correction.measurement_noise,
    )
    for msg in sanity.warnings:
        warnings.warn(msg, LitmusWarning, stacklevel=3)
    t0 = time.perf_counter()
    figures = build_figure_data(  # a sample of the data and 3 replayed kappa scenarios: 0.1-0.3 s
        model,
        task,
        draws,
        ident,
        data,
        knowledge,
        learn,
        correction,
        kappa_seed=ss_kappa,
        sample_seed=phase_seed(eo.seed, "figures"),
        solver=ko.solver,  # type: ignore[arg-type]
        jit=jit,
    )
    timings["figures"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start

    spec = getattr(env, "spec", None)
    report = LitmusReport(
        knowledge=knowledge,
        learnability=learn,
        W=ident.W,
        w_center=io.w_center,
        max_containment_violation=ident.max_violation,
        n_trajectories=len(trajectories),
        n_samples=len(data),
        initial_states_from_x0=summary.initial_states_from_x0,
        collection_solver=summary.solver,
        kappa_threshold=float(vo.kappa_threshold),
        timings=timings,
        seed=int(eo.seed),
        versions=_versions(),
        env_id=None if spec is None else spec.id,
        jit=jit,
        model_check=model_check,
        sanity=sanity,
        reset_method=summary.reset_method or model_check.reset_method,
        collection_mode=summary.mode,
        w_quantile=float(io.w_quantile),
        w_conformance=ident.conformance,
        w_concentration=ident.concentration,
        w_sampling=ko.w_sampling,
        irreducible_sampling=ro.irreducible_sampling,
        correction=correction,
        learnable=learnable,
        irreducible=irreducible,
        plant=plant,
        figures=figures,
    )
    wrapper.report = report
    return report, wrapper
