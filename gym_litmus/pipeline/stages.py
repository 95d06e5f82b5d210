"""The stages of :func:`gym_litmus.check`, one function each, in the order of the paper's Sec. III.

A :class:`Run` holds what every stage needs, built once: the wrapper and its model, the
traced model functions, the task, the options, the phase seeds, the checkpoint store
and whether C code runs. Each stage takes the run and the results it builds on and
returns its own frozen result; :meth:`Run.timed` records its wall time under the name
the report prints. ``check._run`` is then the sequence
record -> identify -> kappa (beside rho and the fit) -> realisable (beside the plant check) -> sanity
-> figures -> report.

The stages do not warn: they return what they found (``ModelCheck.warnings``,
``Sanity.warnings``) and the caller warns, so that a warning points at the user's call.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

import gymnasium as gym
import numpy as np

from gym_litmus.control.jit import resolve_jit
from gym_litmus.control.lost import NO_BOUND, episode_cost_bound
from gym_litmus.control.mpc import MPC
from gym_litmus.data.checkpoint import Checkpoint, call_fingerprint
from gym_litmus.data.collect import CollectionSummary, collect_trajectories, env_copies, mpc_threads
from gym_litmus.data.recording import env_identity, model_fingerprint
from gym_litmus.data.reset import observation_dtype
from gym_litmus.data.trajectory import Trajectory, Transitions, state_residuals
from gym_litmus.data.wrapper import LitmusWrapper
from gym_litmus.errors import DimensionMismatchError, InvalidArgumentError, NoDataError
from gym_litmus.fit.correction import (
    CorrectedModel,
    ResidualFit,
    fit_residual_model,
    process_share,
    residual_roundoff,
)
from gym_litmus.measure.identify import Identification, identify_disturbance_set
from gym_litmus.measure.knowledge import KnowledgeAdvantage, PendingKnowledge, start_knowledge_advantage
from gym_litmus.measure.learnability import Learnability, learnability
from gym_litmus.measure.preflight import ModelCheck, check_model
from gym_litmus.measure.realisable import (
    LearnableGain,
    PendingLearnableGain,
    PlantEpisode,
    PlantGain,
    planner_fails,
    plant_gain,
    search_spread,
    start_learnable_gain,
)
from gym_litmus.measure.sanity import Sanity, assess_sanity
from gym_litmus.model.approx import SYMBOLIC_LOCK, ApproxModel, ControlTask, ModelFunctions, validate_model
from gym_litmus.model.disturbance import DisturbanceSet
from gym_litmus.model.names import variable_names
from gym_litmus.model.params import declared_params
from gym_litmus.model.sampling import disturbance_sampler
from gym_litmus.pipeline.options import Settings
from gym_litmus.report.figure_data import FigureData, build_figure_data
from gym_litmus.report.litmus_report import LitmusReport
from gym_litmus.runtime.progress import progress_scope, stage_done, stage_started
from gym_litmus.runtime.seeding import SEED_PHASES, phase_seed
from gym_litmus.runtime.wording import counted
from gym_litmus.runtime.workers import executor_workers, own_pool

__all__ = [
    "MAX_LEARNABLE_SCENARIOS",
    "Identified",
    "Realised",
    "Recorded",
    "Fitted",
    "Run",
    "figures",
    "fit",
    "identify",
    "kappa_rho_fit",
    "start_knowledge",
    "learnability_of",
    "open_checkpoint",
    "preflight",
    "realisable",
    "record",
    "report",
    "sanity",
]

#: Cap on the stepwise closed-loop scenarios of kappa_learnable (as many as kappa ran, up to this).
MAX_LEARNABLE_SCENARIOS = 40

#: Chunks of kappa_learnable's scenarios per worker of the pool.
LEARNABLE_CHUNKS_PER_WORKER = 2

#: What the stage lines (:func:`~gym_litmus.runtime.progress.stage_done`) call each timed stage.
STAGE_WORDS = {
    "check_model": "pre-flight",
    "collect": "collecting data",
    "identify": "identifying W",
    "kappa": "kappa loops",
    "rho": "learnability",
    "fit": "residual fit",
    "realisable": "learnt correction (kappa_learnable, kappa_irreducible)",
    "plant": "plant check",
    "plant_searched": "plant check with a planner that searches",
    "figures": "figure data",
}

#: The packages whose versions a report records.
_VERSIONED = ("gym-litmus", "gymnasium", "casadi", "numpy", "scipy", "pandas")


def _versions() -> dict[str, str]:
    out = {}
    for name in _VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


@dataclass
class Run:
    """One check's context: built once by :meth:`open`, read by every stage.

    Attributes:
        env: The env as the caller passed it (its ``spec`` names the report).
        wrapper: The :class:`LitmusWrapper` that records into, and holds, the data.
        model: The approximate model (the wrapper's).
        fns: The model traced once (:class:`ModelFunctions`).
        task: The control task.
        true_model: The plant's true model, where the caller has one.
        settings: Every option, per stage, how the check runs, and its seed.
        jit: Whether compiled C code runs (``options.execution.jit`` resolved).
        seeds: The phase seeds (:data:`~gym_litmus.runtime.seeding.SEED_PHASES`).
        cleanup: Closes what the run opened (the checkpoint's lock).
        store: The checkpoint, once :func:`open_checkpoint` opened one.
        timings: Wall seconds per stage, under the names the report prints.
        cost_bound: The episode cost past which a closed loop is lost, set by
            :func:`record` from the recorded steps (:mod:`gym_litmus.control.lost`).
    """

    env: gym.Env[Any, Any]
    wrapper: LitmusWrapper
    model: ApproxModel
    fns: ModelFunctions
    task: ControlTask
    true_model: ApproxModel | None
    settings: Settings
    jit: bool
    seeds: dict[str, np.random.SeedSequence]
    cleanup: contextlib.ExitStack
    store: Checkpoint | None = None
    timings: dict[str, float] = field(default_factory=dict)
    started: float = field(default_factory=time.perf_counter)
    cost_bound: float = NO_BOUND
    _nominal_mpc: MPC | None = field(default=None, init=False, repr=False)

    def nominal_mpc(self) -> MPC:
        """The MPC that plans with the model, built on first use for every stage that calls it from Python.

        The collection, the plant check and the figures' replay each reset its warm
        starts and count its solves from a mark, so sharing it changes no result. Each
        had built its own, the same NLP and compiled step: 13-40 ms a time for the cart
        pole, a sixth of the figures' share of a 1.2 s check.
        """
        if self._nominal_mpc is None:
            with progress_scope(self.settings.execution.progress), SYMBOLIC_LOCK:  # a first compile is announced
                self._nominal_mpc = MPC(self.model, self.task, solver=self.settings.kappa.solver, jit=self.jit)
        return self._nominal_mpc

    @classmethod
    def open(
        cls,
        env: gym.Env[Any, Any],
        wrapper: LitmusWrapper,
        task: ControlTask,
        true_model: ApproxModel | None,
        settings: Settings,
        cleanup: contextlib.ExitStack,
    ) -> Run:
        """Check what can be checked before any work, then build the context.

        Raises:
            DimensionMismatchError: ``true_model`` has other dimensions than the model.
            NoDataError: The episodes asked for cannot hold enough transitions.
            InvalidArgumentError: The episodes asked for exceed what the wrapper keeps,
                or ``calibrate_params`` names a parameter the model does not declare.
        """
        model = wrapper.model
        task.check_dimensions(int(model.nx), int(model.nu))
        if true_model is not None:
            validate_model(true_model, "true_model")
            if (int(true_model.nx), int(true_model.nu)) != (int(model.nx), int(model.nu)):
                raise DimensionMismatchError(
                    f"true_model has nx={true_model.nx}, nu={true_model.nu}; the model has nx={model.nx}, nu={model.nu}"
                )
        _check_data_budget(wrapper, task, settings)
        mo = settings.model
        if mo.calibrate:  # before any work: a model without parameters cannot be calibrated
            declared = declared_params(model)
            unknown = sorted(set(mo.calibrate_params or ()) - set(declared))
            if unknown:
                raise InvalidArgumentError(
                    f"calibrate_params names {unknown}, which the model does not declare; it has {sorted(declared)}"
                )
        jit = resolve_jit(settings.execution.jit)
        seeds = {phase: phase_seed(settings.seed, phase) for phase in SEED_PHASES}
        return cls(env, wrapper, model, ModelFunctions(model), task, true_model, settings, jit, seeds, cleanup)

    @contextlib.contextmanager
    def timed(self, stage: str) -> Iterator[None]:
        """Record the wall time of the ``with`` block as ``timings[stage]``; say its start and its end."""
        stage_started(STAGE_WORDS.get(stage, stage), self.settings.execution.progress)
        t0 = time.perf_counter()
        failed = True
        try:
            yield
            failed = False
        finally:
            self.timings[stage] = time.perf_counter() - t0
            if not failed:
                stage_done(STAGE_WORDS.get(stage, stage), self.timings[stage], self.settings.execution.progress)

    def start_kappa(
        self,
        model: ApproxModel,
        W: Any,
        seed: np.random.SeedSequence,
        pool: Executor | None,
        **extra: Any,
    ) -> PendingKnowledge:
        """:func:`start_knowledge_advantage` with this run's kappa options, on ``pool``."""
        ko, eo = self.settings.kappa, self.settings.execution
        return start_knowledge_advantage(
            model,
            W,
            self.task,
            seed=seed,
            batch_size=ko.batch_size,
            tol=ko.tol,
            min_batches=ko.min_batches,
            max_batches=ko.max_batches,
            solver=ko.solver,
            loop=ko.loop,
            executor=pool,
            progress=eo.progress,
            cost_bound=self.cost_bound,
            **extra,
        )


def _check_data_budget(wrapper: LitmusWrapper, task: ControlTask, settings: Settings) -> None:
    """Refuse, before collection, a call that cannot give enough transitions or would evict its own data."""
    n_traj = settings.collection.n_trajectories
    cap = wrapper.max_episodes
    if cap is not None and n_traj > cap:
        raise InvalidArgumentError(
            f"n_trajectories={n_traj} is more than the LitmusWrapper keeps (max_episodes={cap}): collecting "
            f"them would drop the oldest episodes, including any you recorded; raise max_episodes or lower "
            "n_trajectories"
        )
    held = wrapper.trajectories[-n_traj:] if n_traj else []
    possible = sum(len(t) for t in held) + max(0, n_traj - len(held)) * task.n_steps
    need = settings.learnability.min_transitions
    if possible < need:
        raise NoDataError(
            f"n_trajectories={n_traj} and task.n_steps={task.n_steps} give at most {counted(possible, 'transition')}; "
            f"the learnability test needs at least {need} (2 (rdc_features + 1)); "
            "raise n_trajectories or the episode length"
        )


# --- the stages -----------------------------------------------------------------------


def preflight(run: Run) -> ModelCheck:
    """The model against the env, before any long work (:func:`~gym_litmus.measure.preflight.check_model`)."""
    eo = run.settings.execution
    with run.timed("check_model"):
        run.wrapper._finish_episode(terminated=False, truncated=False)  # the pre-flight steps must not join one
        return check_model(
            run.wrapper,
            run.model,
            task=run.task,
            residuals=run.settings.learnability.residuals,
            # threads share the model; processes and Dask workers need it pickled
            require_pickle=(eo.executor is not None and not isinstance(eo.executor, ThreadPoolExecutor))
            or (eo.executor is None and eo.workers > 1),
            seed=run.seeds["check_model"],
            warn=False,
        )


def open_checkpoint(run: Run) -> None:
    """Open the checkpoint directory, if any, and put the episodes it holds back into the wrapper."""
    path = run.settings.execution.checkpoint_path
    if path is None:
        return
    wrapper = run.wrapper
    fingerprint = call_fingerprint(run.settings.fingerprint(), run.model, run.task, wrapper.env, run.jit)
    store = Checkpoint(path, fingerprint, run.model, wrapper.env)
    run.cleanup.callback(store.close)
    run.store = store
    restored = store.sync_episodes(list(wrapper.trajectories))
    if len(restored) > len(wrapper.trajectories):
        for t in restored[len(wrapper.trajectories) :]:
            wrapper._keep(t)
    indices = [t.info["collection_index"] for t in restored if t.info and "collection_index" in t.info]
    wrapper.collection_index = max([wrapper.collection_index, *(i + 1 for i in indices)])


@dataclass(frozen=True)
class Recorded:
    """The measured data a check uses: its episodes, how they were collected, and their transitions."""

    trajectories: list[Trajectory]
    summary: CollectionSummary
    data: Transitions


def record(run: Run) -> Recorded:
    """Collect the episodes the wrapper lacks (:func:`~gym_litmus.data.collect.collect_trajectories`).

    Raises:
        NoDataError: The episodes hold fewer transitions than the learnability test needs.
    """
    co, eo, wrapper, store = run.settings.collection, run.settings.execution, run.wrapper, run.store
    with run.timed("collect"):
        missing = max(0, co.n_trajectories - len(wrapper.trajectories))
        if missing:
            collect_trajectories(
                wrapper,
                run.task,
                missing,
                seed=run.seeds["collect"],
                behaviour=co.behaviour,
                exploration_noise=co.exploration_noise,
                solver=run.settings.kappa.solver,
                jit=run.jit,
                progress=eo.progress,
                lockstep=eo.lockstep,
                mpc=run.nominal_mpc() if co.behaviour == "mpc" else None,
                on_episode=None
                if store is None
                else (lambda t: store.save_episode(len(wrapper.trajectories) - 1 + wrapper.n_dropped, t)),
            )
    n = co.n_trajectories
    trajectories = wrapper.trajectories[-n:] if n else []
    data = Transitions.from_trajectories(trajectories)
    need = run.settings.learnability.min_transitions
    if len(data) < need:
        raise NoDataError(
            f"{counted(len(trajectories), 'episode')} {'holds' if len(trajectories) == 1 else 'hold'} only "
            f"{counted(len(data), 'transition')} (episodes ended early); the learnability test needs at least "
            f"{need} (2 (rdc_features + 1)); raise n_trajectories"
        )
    run.cost_bound = episode_cost_bound(run.task, data.x, data.u, run.settings.kappa.lost_cost_factor)
    return Recorded(trajectories, CollectionSummary.of(trajectories), data)


@dataclass(frozen=True)
class Identified:
    """The reachset-conformant box W, and how the kappa loops draw from it."""

    identification: Identification
    draws: Any  # a DisturbanceSet or a resampler (gym_litmus.model.sampling)


def identify(run: Run, recorded: Recorded) -> Identified:
    """W from the one-step residuals (:func:`~gym_litmus.measure.identify.identify_disturbance_set`)."""
    io, ko = run.settings.identification, run.settings.kappa
    with run.timed("identify"):
        ident = identify_disturbance_set(
            run.fns,
            recorded.data,
            center=io.w_center,
            quantile=io.w_quantile,
        )
    draws = disturbance_sampler(ident.W, ident.samples, recorded.data.episode, ko.w_sampling)
    return Identified(ident, draws)


def start_knowledge(run: Run, identified: Identified, pool: Executor | None) -> PendingKnowledge:
    """Part 1, started on ``pool``: kappa, nominal against oracle MPC (:mod:`gym_litmus.measure.knowledge`)."""
    store = run.store
    return run.start_kappa(
        run.model,
        identified.draws,
        run.seeds["kappa"],
        pool,
        jit=run.jit,
        store=None if store is None else store.batches("kappa", identified.draws, run.settings.kappa.batch_size),
    )


def learnability_of(run: Run, recorded: Recorded) -> Learnability:
    """Part 2: rho, the residuals' dependence on state and input (:mod:`gym_litmus.measure.learnability`)."""
    lo = run.settings.learnability
    with run.timed("rho"):
        return learnability(
            run.fns,
            recorded.data,
            seed=run.seeds["rho"],
            rho_threshold=lo.rho_threshold,
            bias_z=lo.bias_z,
            deterministic_tol=lo.deterministic_tol,
            n_permutations=lo.n_permutations,
            k=lo.rdc_features,
            s=lo.rdc_scale,
            residuals=lo.residuals,
        )


@dataclass(frozen=True)
class Realised:
    """What learning could realise: the correction, its gain on the model and on the plant, and what it leaves."""

    correction: ResidualFit | None = None
    learnable: LearnableGain | None = None
    irreducible: KnowledgeAdvantage | None = None
    plant: PlantGain | None = None
    #: The plant check's episodes, as they ran (the figures keep the first few of each controller).
    plant_episodes: tuple[PlantEpisode, ...] = ()
    #: The plant check again with a planner that searches, where the MPC fails on the learnt model.
    plant_searched: PlantGain | None = None


@dataclass(frozen=True)
class Fitted:
    """The learnt correction and what it leaves: the start of the realisable split."""

    correction: ResidualFit
    #: What the fit leaves of the process noise, per transition (kappa_learnable resamples it).
    leftovers: np.ndarray
    #: The sampler of kappa_irreducible's ``e``.
    draws: Any


def fit(run: Run, recorded: Recorded) -> Fitted | None:
    """The residual fit, what it leaves of the process noise, and the sampler of kappa_irreducible's ``e``."""
    ro, io = run.settings.realisable, run.settings.identification
    if not ro.realisable:
        return None
    fns, data = run.fns, recorded.data
    with run.timed("fit"):
        # an exact model of a float32 env leaves round-off whose signature is measurement noise's
        roundoff = residual_roundoff(observation_dtype(run.wrapper))
        correction = fit_residual_model(fns, data, seed=run.seeds["fit"], roundoff=roundoff)
        # measurement noise is kept out of the plant: only the process part of e is drawn
        share = process_share(correction)
        leftovers = (state_residuals(fns, data) - correction.predict(data.x, data.u)) * share
        ident_e = identify_disturbance_set(
            ModelFunctions(CorrectedModel(run.model, correction, run.task)),
            data,
            center=io.w_center,
            quantile=io.w_quantile,
        )
        lower, upper = np.asarray(ident_e.W.lower) * share, np.asarray(ident_e.W.upper) * share
        box_e = DisturbanceSet(tuple(lower), tuple(upper))
        draws = disturbance_sampler(box_e, ident_e.samples * share, data.episode, ro.irreducible_sampling)
    return Fitted(correction, leftovers, draws)


def kappa_rho_fit(
    run: Run, recorded: Recorded, identified: Identified
) -> tuple[KnowledgeAdvantage, Learnability, Fitted | None]:
    """kappa, rho and the residual fit; with a process pool, kappa's first batches run while rho and the fit run here.

    Each result is a function of its own seed, so the report is the one they give run one
    after another; the kappa stage's time then includes theirs.
    """
    eo = run.settings.execution
    with own_pool(eo.executor, eo.workers) as pool, run.timed("kappa"):
        pending = start_knowledge(run, identified, pool)
        # with a pool, kappa's first batches run on it while rho and the fit run here
        with _given_up_on_failure(pending):
            beside = (learnability_of(run, recorded), fit(run, recorded)) if _in_processes(pool) else None
        kappa = pending.result()
    rho, fitted = beside if beside is not None else (learnability_of(run, recorded), fit(run, recorded))
    return kappa, rho, fitted


def _in_processes(pool: Executor | None) -> bool:
    """Whether ``pool`` runs its tasks outside this process, so that this one may work meanwhile.

    A thread pool's tasks call CasADi in this process, whose symbolic core (and the DMs a
    call makes) is not thread-safe: beside them, this thread only waits, as before.
    """
    return pool is not None and not isinstance(pool, ThreadPoolExecutor)


@contextlib.contextmanager
def _given_up_on_failure(pending: PendingKnowledge | KnowledgeAdvantage | None) -> Iterator[None]:
    """Where the work beside an estimate under way fails, the estimate stops submitting batches.

    (On a pool the caller keeps, a Dask cluster, it would otherwise go on to ``max_batches``
    for a check that has already ended.)
    """
    try:
        yield
    except BaseException:
        if isinstance(pending, PendingKnowledge):
            pending.cancel()
        raise


def realisable(run: Run, kappa: KnowledgeAdvantage, fitted: Fitted | None) -> Realised:
    """kappa_learnable, kappa_irreducible and the plant check of the learnt correction (beyond the paper).

    With a pool of worker processes, kappa_irreducible's first batches and
    kappa_learnable's chunks are submitted to it first, and the plant check steps the env
    here while they run: the three need only the fit, and each result is a function of
    its own seeds, so the report is the one they give run one after another, and the
    cores are not idle while this process steps the env. The plant check's time is then
    part of this stage's.

    Where the MPC fails on the learnt model itself (kappa_learnable's interval wholly
    below minus the threshold: :func:`~gym_litmus.measure.realisable.planner_fails`), the
    plant check runs again with both MPCs searching
    (:class:`~gym_litmus.control.search.SearchingMPC`), in the same episodes, and the
    verdict follows that gain.

    Where the plant gain reaches the threshold, or the searched plant check ran (the
    kappa_irreducible loops plan with the MPC that fails), the verdict does not depend on
    kappa_irreducible, so it runs only the batches always run and says so
    (``not_needed``); the plant gain is a function of its seed, so the same seed still
    gives the same report.
    """
    if fitted is None:
        return Realised()
    ro, eo = run.settings.realisable, run.settings.execution
    correction = fitted.correction
    kept: list[PlantEpisode] = []
    with own_pool(eo.executor, eo.workers) as pool, run.timed("realisable"):
        beside = _in_processes(pool)
        irreducible = _start_irreducible(run, fitted, kappa, pool) if beside else None
        with _given_up_on_failure(irreducible):
            learnable = _start_learnable(run, fitted, kappa, pool)
            if not beside:  # a thread pool's tasks run CasADi in this process: done before the plant check
                learnable.result()
            # our own pool's workers run on this machine's cores meanwhile: fewer MPC threads here
            beside_here = executor_workers(pool) if beside and eo.executor is None else 0
            plant = _plant(run, correction, kept, beside_here) if ro.plant_check else None
            learnable_gain = learnable.result()
            threshold = run.settings.verdict.kappa_threshold
            # the MPC fails on its learnt model: the plant check searches, and the verdict follows it alone
            search = plant is not None and planner_fails(learnable_gain, correction, threshold)
            irreducible_gain = None
            if search and isinstance(irreducible, PendingKnowledge):  # stopped first: the cores are the search's
                irreducible_gain = irreducible.result(needed=False)
            searched = _plant(run, correction, [], searching=True) if search else None
        if irreducible is None:
            irreducible = _start_irreducible(run, fitted, kappa, pool)
        if isinstance(irreducible, KnowledgeAdvantage):
            irreducible_gain = irreducible
        elif irreducible_gain is None:
            # the verdict's own comparison (Findings.uncalibrated_verdict): NaN keeps it needed
            decided = search or (plant is not None and plant.gain >= threshold)
            irreducible_gain = irreducible.result(needed=not decided)
    return Realised(correction, learnable_gain, irreducible_gain, plant, tuple(kept), searched)


def _start_irreducible(
    run: Run, fitted: Fitted, kappa: KnowledgeAdvantage, pool: Executor | None
) -> KnowledgeAdvantage | PendingKnowledge:
    """kappa_irreducible, started: the paper's kappa on what the fit leaves (kappa itself for the same problem)."""
    ro, ko = run.settings.realisable, run.settings.kappa
    correction, E = fitted.correction, run.fns.disturbance_matrix
    same = correction.null and ro.irreducible_sampling == ko.w_sampling and not any(correction.measurement_noise)
    if same and E is not None and E.shape[0] == E.shape[1] and np.array_equal(E, np.eye(len(E))):
        return kappa  # nothing learnt, w = the state residual: the same problem as kappa's
    store = run.store
    return run.start_kappa(
        CorrectedModel(run.model, correction, run.task),
        fitted.draws,
        run.seeds["irreducible"],
        pool,
        jit=run.jit,
        store=None if store is None else store.batches("irreducible", fitted.draws, ko.batch_size),
        name="kappa_irreducible",
        # only its side of the threshold enters the verdict: stop once that is decided
        threshold=run.settings.verdict.kappa_threshold,
    )


def _start_learnable(
    run: Run, fitted: Fitted, kappa: KnowledgeAdvantage, pool: Executor | None
) -> PendingLearnableGain:
    """kappa_learnable, started: the nominal MPC against the one that plans with the fit, on the corrected model."""
    return start_learnable_gain(
        run.model,
        fitted.correction,
        fitted.leftovers,
        run.task,
        n_scenarios=min(kappa.n_scenarios, MAX_LEARNABLE_SCENARIOS),
        seed=run.seeds["learnable"],
        solver=run.settings.kappa.solver,
        executor=pool,
        # more chunks than workers: episodes differ in cost, and equal halves left a worker idle
        n_chunks=LEARNABLE_CHUNKS_PER_WORKER * executor_workers(pool),
        jit=run.jit,
        cost_bound=run.cost_bound,
    )


def _plant(
    run: Run, correction: ResidualFit, kept: list[PlantEpisode], workers_beside: int = 0, searching: bool = False
) -> PlantGain:
    """The plant check: the nominal MPC against the one that plans with the fit, on the real env.

    ``searching``: both MPCs search (:class:`~gym_litmus.control.search.SearchingMPC`, with
    :func:`~gym_litmus.measure.realisable.search_spread`), in the same episodes (the same seed).

    ``workers_beside``: worker processes busy on this machine's cores meanwhile. The batched
    MPC call then runs on the cores they leave: with more threads than cores, each of its
    600 joins (one per step and controller) waits for a thread the scheduler has put aside
    (the state-noise cart pole's plant check, 2 cores: median 1.15 s on one thread, 1.57 s
    on two, five checks each, alternating). Any number of threads gives the same results.
    """
    ro = run.settings.realisable
    spread = search_spread(correction, run.fns.nx, run.fns.nu) if searching else None
    with run.timed("plant_searched" if searching else "plant"):
        envs, lockstep = None, run.settings.execution.lockstep
        # lockstep=True (or an int of 2 or more) runs the episodes together, on copies of the
        # env where the collection would (copies that step apart), else one after another
        if lockstep is True or (lockstep is not False and int(lockstep) >= 2):
            envs, _ = env_copies(run.wrapper, ro.n_plant_episodes, run.task)
        return plant_gain(
            run.wrapper.env,
            run.wrapper.initial_state_setter,
            run.model,
            correction,
            run.task,
            n_episodes=ro.n_plant_episodes,
            seed=run.seeds["plant"],
            solver=run.settings.kappa.solver,
            jit=run.jit,
            true_model=None if searching else run.true_model,  # the truth is the first run's
            envs=envs,
            threads=max(1, mpc_threads() - workers_beside),
            cost_bound=run.cost_bound,
            on_episode=kept.append,
            search=spread,
            nominal=run.nominal_mpc(),
        )


def sanity(
    run: Run, recorded: Recorded, identified: Identified, kappa: KnowledgeAdvantage, realised: Realised
) -> Sanity:
    """Whether the data, W and the kappa loops resemble the plant (:mod:`gym_litmus.measure.sanity`)."""
    trajectories, plant, correction = recorded.trajectories, realised.plant, realised.correction
    collected = [t for t in trajectories if t.info is not None and t.info.get("behaviour") == "mpc"]
    return assess_sanity(
        trajectories,
        collected,
        run.task,
        identified.identification,
        kappa.nominal_cost,
        recorded.summary,
        run.wrapper.env,
        run.settings.collection.exploration_noise,
        plant_cost_per_step=None if plant is None else plant.nominal_cost_per_step,
        n_terminated=0 if plant is None else plant.n_terminated,
        lag1=() if correction is None else correction.lag1,
        measurement_noise=() if correction is None else correction.measurement_noise,
        n_lost_nominal=kappa.n_lost_nominal,
        n_scenarios=kappa.n_scenarios,
        cost_bound=kappa.cost_bound,
        lost_cost_factor=run.settings.kappa.lost_cost_factor,
        state_names=variable_names(run.model).states,
    )


def figures(
    run: Run,
    recorded: Recorded,
    identified: Identified,
    kappa: KnowledgeAdvantage,
    rho: Learnability,
    realised: Realised,
) -> FigureData:
    """What the figures need beyond the numbers: a data sample, replayed kappa scenarios, the plant's episodes."""
    with run.timed("figures"):
        return build_figure_data(  # 0.1-0.3 s
            run.model,
            run.task,
            identified.draws,
            identified.identification,
            recorded.data,
            kappa,
            rho,
            realised.plant_episodes,
            kappa_seed=run.seeds["kappa"],
            sample_seed=run.seeds["figures"],
            solver=run.settings.kappa.solver,
            jit=run.jit,
            cost_bound=run.cost_bound,
            mpc=run.nominal_mpc(),
        )


def report(
    run: Run,
    model_check: ModelCheck,
    recorded: Recorded,
    identified: Identified,
    kappa: KnowledgeAdvantage,
    rho: Learnability,
    realised: Realised,
    sanity_found: Sanity,
    figure_data: FigureData,
) -> LitmusReport:
    """Every stage's result in one :class:`LitmusReport`, with the verdict they imply."""
    run.timings["total"] = time.perf_counter() - run.started
    o, ident, summary = run.settings, identified.identification, recorded.summary
    spec = getattr(run.env, "spec", None)
    return LitmusReport(
        knowledge=kappa,
        learnability=rho,
        W=ident.W,
        options={k: v for k, v in o.fingerprint().items() if k != "seed"},
        max_containment_violation=ident.max_violation,
        n_trajectories=len(recorded.trajectories),
        n_samples=len(recorded.data),
        initial_states_from_x0=summary.initial_states_from_x0,
        collection_solver=summary.solver,
        timings=run.timings,
        seed=int(o.seed),
        versions=_versions(),
        env_id=None if spec is None else spec.id,
        jit=run.jit,
        model_check=model_check,
        sanity=sanity_found,
        reset_method=summary.reset_method or model_check.reset_method,
        collection_mode=summary.mode,
        w_conformance=ident.conformance,
        w_concentration=ident.concentration,
        correction=realised.correction,
        learnable=realised.learnable,
        irreducible=realised.irreducible,
        plant=realised.plant,
        plant_searched=realised.plant_searched,
        figures=figure_data,
        model_fingerprint=model_fingerprint(run.model),
        env_identity=env_identity(run.wrapper.env),
    )
