"""Part 1 of the litmus test: the knowledge advantage kappa (paper Sec. III-A).

Scenarios are run in batches of ``batch_size``; after each batch kappa is the mean of
all relative cost differences so far. Sampling stops once a batch changes kappa by
less than ``tol`` (and at least ``min_batches`` batches ran), or at ``max_batches``,
in which case ``converged`` is False. Scenario ``i`` always gets the ``i``-th child
of the seed, so kappa is the same whatever the executor or worker count.
"""

from __future__ import annotations

import math
import threading
import warnings
from concurrent.futures import Executor
from dataclasses import dataclass
from statistics import NormalDist
from typing import TYPE_CHECKING

import numpy as np

from gym_litmus.control.closed_loop import Loop, PendingScenarios, ScenarioResult, compile_here, packed_problem
from gym_litmus.control.jit import resolve_jit
from gym_litmus.control.lost import NO_BOUND
from gym_litmus.control.mpc import SolverName, SolverStats
from gym_litmus.errors import InvalidArgumentError, InvalidModelError
from gym_litmus.model.approx import ApproxModel, ControlTask, ModelFunctions
from gym_litmus.model.disturbance import DisturbanceSet
from gym_litmus.runtime.progress import progress_bar, progress_scope
from gym_litmus.runtime.seeding import scenario_seed
from gym_litmus.runtime.workers import executor_workers

if TYPE_CHECKING:
    from gym_litmus.data.checkpoint import BatchStore

__all__ = ["KnowledgeAdvantage", "PendingKnowledge", "decision_z", "knowledge_advantage", "start_knowledge_advantage"]


@dataclass(frozen=True)
class KnowledgeAdvantage:
    """Result of the knowledge-advantage test.

    Attributes:
        kappa: Mean relative cost difference ``1 - c_oracle / c_nominal``.
        stderr: Standard error of kappa over scenarios.
        ci_low: Lower end of the 95 % normal confidence interval.
        ci_high: Upper end.
        n_scenarios: Scenarios run.
        converged: Whether the last batch changed kappa by less than ``tol``.
        history: kappa after each batch.
        n_negative: Scenarios where the oracle did worse than the nominal MPC (delta < 0,
            e.g. a local minimum); kept in the mean, not clipped.
        min_delta: Smallest delta seen.
        nominal_cost: Mean ``J`` of the nominal MPC.
        oracle_cost: Mean ``J`` of the oracle MPC.
        solver: MPC solver counts over all closed loops.
        deltas: Each scenario's delta, in scenario order (kappa is their mean; the
            report's figures draw their histogram and the interval after each batch).
        decided: Sampling stopped before convergence because the estimate was already
            decided: its interval at :func:`decision_z` standard errors lay wholly on
            one side of the threshold it was asked about (``converged`` is then False).
        cost_bound: The episode cost past which a loop was lost (stopped, and costed at
            the bound: :mod:`gym_litmus.control.lost`); ``None`` without one.
        n_lost_nominal: Scenarios whose nominal loop was lost.
        n_lost_oracle: Scenarios whose oracle loop was lost.
        not_needed: Sampling stopped after the batches always run (``min_batches``,
            at least 2), neither converged nor decided, because the verdict no longer
            depended on this estimate (for kappa_irreducible: the plant gain had reached
            the threshold).
    """

    kappa: float
    stderr: float
    ci_low: float
    ci_high: float
    n_scenarios: int
    converged: bool
    history: tuple[float, ...]
    n_negative: int
    min_delta: float
    nominal_cost: float
    oracle_cost: float
    solver: SolverStats
    deltas: tuple[float, ...] = ()
    decided: bool = False
    cost_bound: float | None = None
    n_lost_nominal: int = 0
    n_lost_oracle: int = 0
    not_needed: bool = False

    @classmethod
    def from_results(
        cls,
        results: list[ScenarioResult],
        history: list[float],
        converged: bool,
        solver: SolverStats,
        decided: bool = False,
        cost_bound: float = NO_BOUND,
        not_needed: bool = False,
    ) -> KnowledgeAdvantage:
        deltas = np.array([r.delta for r in results])
        bounded = math.isfinite(cost_bound)
        kappa = float(deltas.mean())
        se = float(deltas.std(ddof=1) / np.sqrt(len(deltas))) if len(deltas) > 1 else float("inf")
        return cls(
            kappa=kappa,
            stderr=se,
            ci_low=kappa - 1.96 * se,
            ci_high=kappa + 1.96 * se,
            n_scenarios=len(results),
            converged=converged,
            history=tuple(history),
            n_negative=int(np.sum(deltas < 0)),
            min_delta=float(deltas.min()),
            nominal_cost=float(np.mean([r.nominal_cost for r in results])),
            oracle_cost=float(np.mean([r.oracle_cost for r in results])),
            solver=solver,
            deltas=tuple(float(d) for d in deltas),
            decided=decided,
            cost_bound=float(cost_bound) if bounded else None,
            n_lost_nominal=sum(r.nominal_cost >= cost_bound for r in results) if bounded else 0,
            n_lost_oracle=sum(r.oracle_cost >= cost_bound for r in results) if bounded else 0,
            not_needed=not_needed,
        )


def decision_z(max_batches: int, alpha: float = 0.05) -> float:
    """Standard errors an interval spans when an estimate may stop as soon as it excludes a threshold.

    The test is repeated after every batch, so each look gets ``alpha / max_batches``
    (a union bound over the looks): the chance that sampling ever stops on the wrong side
    stays below ``alpha`` (two-sided). For 50 batches: 3.29 (a 99.9 % interval).
    """
    return NormalDist().inv_cdf(1.0 - alpha / (2.0 * max(int(max_batches), 1)))


#: Seconds between the advancer's looks at the batches under way (:meth:`PendingKnowledge._advance_loop`).
ADVANCE_POLL_S = 0.005

#: Where the test for "kappa lies below the threshold" clips each scenario's delta from
#: below (an oracle twice as costly as the nominal MPC): see :func:`_decided`.
DECISION_CLIP = -1.0


def _decided(results: list[ScenarioResult], threshold: float, z: float) -> bool:
    """Whether kappa's interval of ``z`` standard errors lies wholly on one side of ``threshold``.

    A delta is at most 1 (costs are >= 0) but unbounded below: one lost oracle loop (costed
    at the loss bound) gives a delta of -1000 and a standard error that no sample size
    of this test brings down. So the upper end, which decides "below", is that of the
    deltas clipped from below at :data:`DECISION_CLIP`: their mean is at least kappa, so
    an upper bound on it bounds kappa too (conservative for any clip; the clip sets only
    how soon it decides). The lower end, which decides "above", is the raw deltas', whose
    low outliers rightly keep it from deciding.
    """
    deltas = np.array([r.delta for r in results])
    root_n = np.sqrt(len(deltas))
    clipped = np.maximum(deltas, DECISION_CLIP)
    upper = float(clipped.mean()) + z * float(clipped.std(ddof=1)) / root_n
    lower = float(deltas.mean()) - z * float(deltas.std(ddof=1)) / root_n
    return bool(upper < threshold or lower > threshold)


def _kappa_postfix(results: list[ScenarioResult]) -> str:
    """kappa so far with its 95 % interval, for the progress bar."""
    deltas = np.array([r.delta for r in results])
    kappa = float(deltas.mean())
    if len(deltas) < 2:
        return f"kappa {kappa:.3f}"
    half = 1.96 * float(deltas.std(ddof=1)) / np.sqrt(len(deltas))
    return f"kappa {kappa:.3f} (95% CI {kappa - half:.3f} to {kappa + half:.3f})"


def knowledge_advantage(
    model: ApproxModel,
    W: DisturbanceSet,
    task: ControlTask | None = None,
    *,
    seed: np.random.SeedSequence | int = 0,
    batch_size: int = 10,
    tol: float = 1e-3,
    min_batches: int = 3,
    max_batches: int = 50,
    solver: SolverName = "compiled",
    loop: Loop = "compiled",
    jit: bool | None = None,
    executor: Executor | None = None,
    progress: bool | None = None,
    store: BatchStore | None = None,
    name: str = "kappa",
    threshold: float | None = None,
    cost_bound: float = NO_BOUND,
) -> KnowledgeAdvantage:
    """Estimate the knowledge advantage of an oracle MPC over the nominal MPC.

    Args:
        model: The approximate model; closed loops run on it with the sampled ``w``.
        W: Disturbance set to sample from.
        task: Control task (``model.task`` by default).
        seed: Root seed; scenario ``i`` uses its ``i``-th child.
        batch_size: Scenarios per batch (paper: ``n_b = 10``).
        tol: Convergence threshold on the change of kappa per batch (paper: 0.001).
        min_batches: Batches always run, so a lucky first change cannot stop sampling.
        max_batches: Cap on the number of batches.
        solver: Stepwise MPC solver (``"compiled"``, ``"sqp"`` or ``"ipopt"``) for
            ``loop="stepwise"`` and for re-running scenarios whose compiled loop was flagged.
        loop: ``"compiled"`` (default: converged SQP, one CasADi call per batch),
            ``"rti"`` (one SQP iteration per step, fastest, may bias J slightly) or
            ``"stepwise"`` (the MPC called from Python every step).
        jit: Compile the MPC's QP data to C (:mod:`gym_litmus.control.jit`): about 3x faster
            loops, same kappa; ``None`` (default) does so if a C compiler is found.
        executor: Any ``concurrent.futures.Executor`` (a process pool, Dask's
            ``Client.get_executor(pure=False)``, ...); each batch is split into one chunk
            per worker. ``None`` runs here.
        progress: Progress bar (scenarios run, kappa and its interval); ``None`` shows it
            only on a terminal.
        store: Where finished batches are kept (:class:`~gym_litmus.data.checkpoint.BatchStore`):
            a batch found there is not run again, a batch run is written there.
        name: What the progress bar and the convergence warning call this estimate
            (``check()`` runs a second one, ``"kappa_irreducible"``).
        threshold: Stop early, after at least ``min_batches`` batches, once the estimate's
            interval of :func:`decision_z` standard errors lies wholly below or above this
            value (``decided`` in the result): a caller that only needs to know which side
            of a threshold kappa is on gets the answer without converging. ``None`` (the
            paper's test) samples until convergence.
        cost_bound: A loop whose cost passes it is lost: stopped, costed at the bound and
            counted (:mod:`gym_litmus.control.lost`); ``inf`` (default) lets a diverging
            loop raise :class:`~gym_litmus.errors.NonFiniteDataError`.
    """
    return start_knowledge_advantage(
        model,
        W,
        task,
        seed=seed,
        batch_size=batch_size,
        tol=tol,
        min_batches=min_batches,
        max_batches=max_batches,
        solver=solver,
        loop=loop,
        jit=jit,
        executor=executor,
        progress=progress,
        store=store,
        name=name,
        threshold=threshold,
        cost_bound=cost_bound,
    ).result()


def start_knowledge_advantage(
    model: ApproxModel,
    W: DisturbanceSet,
    task: ControlTask | None = None,
    *,
    seed: np.random.SeedSequence | int = 0,
    batch_size: int = 10,
    tol: float = 1e-3,
    min_batches: int = 3,
    max_batches: int = 50,
    solver: SolverName = "compiled",
    loop: Loop = "compiled",
    jit: bool | None = None,
    executor: Executor | None = None,
    progress: bool | None = None,
    store: BatchStore | None = None,
    name: str = "kappa",
    threshold: float | None = None,
    cost_bound: float = NO_BOUND,
) -> PendingKnowledge:
    """:func:`knowledge_advantage`, started: with an executor its first batches run while the caller works on.

    The arguments are :func:`knowledge_advantage`'s. With an executor, the first two
    batches are submitted and this process's C compile of the closed loops started
    before this returns; :meth:`PendingKnowledge.result` runs the rest of the batches and
    returns the estimate. Without one, nothing runs until then. The estimate is the same
    either way.
    """
    task = getattr(model, "task", None) if task is None else task
    if not isinstance(task, ControlTask):
        raise InvalidModelError(f"task must be a ControlTask (or model.task must be set), got {type(task).__name__}")
    fns = ModelFunctions(model)
    if W.nw != fns.nw:
        raise InvalidArgumentError(f"W has dimension {W.nw} but model.nw is {fns.nw}")
    for argument, v, lo in (
        ("batch_size", batch_size, 1),
        ("min_batches", min_batches, 1),
        ("max_batches", max_batches, 1),
    ):
        if not (isinstance(v, (int, np.integer)) and v >= lo):
            raise InvalidArgumentError(f"{argument} must be an int >= {lo}, got {v!r}")
    if max_batches < min_batches:
        raise InvalidArgumentError(f"max_batches ({max_batches}) must be >= min_batches ({min_batches})")
    if not (np.isfinite(tol) and tol > 0):
        raise InvalidArgumentError(f"tol must be a positive number, got {tol!r}")
    root = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return PendingKnowledge(
        model,
        task,
        W,
        root,
        batch_size=int(batch_size),
        tol=float(tol),
        min_batches=int(min_batches),
        max_batches=int(max_batches),
        solver=solver,
        loop=loop,
        jit=resolve_jit(jit),
        executor=executor,
        progress=progress,
        store=store,
        name=name,
        threshold=threshold,
        cost_bound=cost_bound,
    )


class PendingKnowledge:
    """A kappa estimate under way (:func:`start_knowledge_advantage`); :meth:`result` finishes it."""

    def __init__(
        self,
        model: ApproxModel,
        task: ControlTask,
        W: DisturbanceSet,
        root: np.random.SeedSequence,
        *,
        batch_size: int,
        tol: float,
        min_batches: int,
        max_batches: int,
        solver: SolverName,
        loop: Loop,
        jit: bool,
        executor: Executor | None,
        progress: bool | None,
        store: BatchStore | None,
        name: str,
        threshold: float | None,
        cost_bound: float,
    ) -> None:
        self.model, self.task, self.W, self.root = model, task, W, root
        self.batch_size, self.tol, self.min_batches, self.max_batches = batch_size, tol, min_batches, max_batches
        self.solver, self.loop, self.jit, self.executor = solver, loop, jit, executor
        self.progress, self.store, self.name, self.threshold = progress, store, name, threshold
        self.cost_bound = cost_bound
        self.n_chunks = executor_workers(executor)
        # With an executor the next batch is already running while this one is judged, so
        # workers never wait on the convergence test; its results are used only if needed.
        self._pending: dict[int, PendingScenarios] = {}
        self._compiled = False
        self._done: KnowledgeAdvantage | None = None
        # The advancer thread submits batches until result() stops it, before it touches _pending.
        self._stop_advancing = threading.Event()
        self._advancer: threading.Thread | None = None
        if executor is not None:
            self._packed = packed_problem(model, task, solver, jit)  # pickled here, once, not in the advancer
            self._submit_ahead(0)
            with progress_scope(progress):  # a one-time C compile in this process is announced
                self._compile_here()
            if store is None:  # a resumed run judges its stored batches in result()
                self._advancer = threading.Thread(target=self._advance_loop, name=f"{name}-advance", daemon=True)
                self._advancer.start()

    def _submit(self, b: int) -> PendingScenarios:
        jobs = [(i, scenario_seed(self.root, i)) for i in range(b * self.batch_size, (b + 1) * self.batch_size)]
        return PendingScenarios(
            self.model,
            self.task,
            self.W,
            jobs,
            solver=self.solver,
            loop=self.loop,
            jit=self.jit,
            executor=self.executor,
            n_chunks=self.n_chunks,
            cost_bound=self.cost_bound,
            packed=getattr(self, "_packed", None),
        )

    def _submit_ahead(self, b: int, last: int | None = None) -> None:
        """Batches ``b`` and ``b + 1`` under way (those not stored, not submitted yet, before ``last``)."""
        last = self.max_batches if last is None else last
        for batch in (b, b + 1):
            stored = self.store is not None and self.store.has(batch)
            if batch < last and batch not in self._pending and not stored:
                self._pending[batch] = self._submit(batch)

    def _advance_loop(self) -> None:
        """Until :meth:`result` takes over: keep the batches the convergence test will ask for under way.

        The caller works on meanwhile (rho and the fit beside kappa, the plant check beside
        kappa_irreducible), and without this the workers sat idle from the end of the first
        two batches until it called :meth:`result`. Each look judges the finished batches in
        order, as :meth:`result` will with ``needed=True``, and where they do not stop the
        estimate puts the next two under way. It changes when batches run, never what they
        give (each is a function of its seeds) or which are used: :meth:`result` judges
        them again, and drops the ones it does not need as it drops a speculative batch.
        """
        looked: list[list[ScenarioResult]] = []
        history: list[float] = []
        while not self._stop_advancing.wait(ADVANCE_POLL_S):
            try:
                if not self._advance(looked, history):
                    return
            except Exception:  # a failed batch or a stopped pool: result() raises it where the caller sees it
                return

    def _advance(self, looked: list[list[ScenarioResult]], history: list[float]) -> bool:
        """One look of :meth:`_advance_loop`; ``False`` once nothing more will be asked for."""
        while len(looked) < self.max_batches:
            b = len(looked)
            pending = self._pending.get(b)
            if pending is None or not pending.done():
                self._submit_ahead(b)
                return True
            looked.append(pending.result()[0])
            results = [r for batch in looked for r in batch]
            history.append(float(np.mean([r.delta for r in results])))
            if self._stops(b, results, history) is not None:
                return False
        return False

    def _stops(self, b: int, results: list[ScenarioResult], history: list[float]) -> str | None:
        """Why the estimate stops after batch ``b`` (``"converged"`` or ``"decided"``), or ``None``."""
        if b + 1 < max(self.min_batches, 2):
            return None
        if abs(history[-1] - history[-2]) < self.tol:
            return "converged"
        if self.threshold is not None and _decided(results, self.threshold, decision_z(self.max_batches)):
            return "decided"
        return None

    def _compile_here(self) -> None:
        if not self._compiled and self.jit:
            compile_here(self.model, self.task, self.solver, self.loop, self.jit)  # while the workers run
        self._compiled = True

    def cancel(self) -> None:
        """Give the estimate up (the caller failed): stop submitting, and drop the batches not started."""
        self._stop_advancer()
        for pending in self._pending.values():
            pending.cancel()

    def _stop_advancer(self) -> None:
        if self._advancer is not None:
            self._stop_advancing.set()
            self._advancer.join()
            self._advancer = None

    def result(self, needed: bool = True) -> KnowledgeAdvantage:
        """Run the batches until kappa converges, is decided or reaches ``max_batches``; the estimate.

        Args:
            needed: ``False`` where the caller's decision no longer depends on the
                estimate: only the batches always run are run (``min_batches``, at least
                2), and the result says so (``not_needed``). The caller must decide this
                from results that do not depend on timing, so that a seed gives one report.
        """
        if self._done is None:
            self._stop_advancer()
            self._done = self._run(needed)
        return self._done

    def _run(self, needed: bool) -> KnowledgeAdvantage:
        store, executor = self.store, self.executor
        results: list[ScenarioResult] = []
        stats: list[SolverStats] = []
        history: list[float] = []
        converged = decided = False
        # No total: kappa usually converges long before max_batches, so a bar out of
        # max_batches would never fill; it counts scenarios and shows kappa with its interval.
        bar = progress_bar(None, self.name, self.progress, unit="scenario")
        with progress_scope(self.progress):  # a one-time C compile in this process is announced beside the bar
            for b in range(self.max_batches):
                saved = store.load(b) if store is not None else None
                if saved is not None:
                    batch, st = saved
                else:
                    if executor is not None:
                        self._submit_ahead(b, None if needed else max(self.min_batches, 2))
                    current = self._pending.pop(b, None) or self._submit(b)
                    if executor is not None and b == 0:
                        self._compile_here()  # while the workers run the first batch
                    batch, st = current.result()
                    if store is not None:
                        store.save(b, batch, st)
                results.extend(batch)
                stats.append(st)
                history.append(float(np.mean([r.delta for r in results])))
                bar.set_postfix_str(_kappa_postfix(results), refresh=False)  # drawn by the update
                bar.update(len(batch))
                why = self._stops(b, results, history)
                if why is not None:
                    converged, decided = why == "converged", why == "decided"
                    break
                if not needed and b + 1 >= max(self.min_batches, 2):
                    break
        for rest in self._pending.values():
            rest.cancel()
        bar.close()
        if not (converged or decided or not needed):
            warnings.warn(
                f"{self.name} did not converge to tol={self.tol} within max_batches={self.max_batches} "
                f"({len(results)} scenarios); the report says converged=False",
                RuntimeWarning,
                stacklevel=4,
            )
        stopped = not (needed or converged or decided)
        return KnowledgeAdvantage.from_results(
            results, history, converged, SolverStats.merge(stats), decided, self.cost_bound, stopped
        )
