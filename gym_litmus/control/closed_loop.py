"""Scenario sampling and the nominal-versus-oracle closed loops on the model.

A scenario is an initial state drawn uniformly from X0 and a disturbance sequence
drawn uniformly from W, both from the scenario's own ``SeedSequence``, so a scenario's
outcome does not depend on which worker runs it or in which order.

The disturbance sequence is ``n_steps + N - 1`` long: the plant uses the first
``n_steps`` values, and the oracle, at step ``k``, sees ``w_k .. w_{k+N-1}``. Past the
end of the episode it therefore sees further draws from W, so its last plans are made
under the same information as every other plan (our padding rule).
"""

from __future__ import annotations

import math
import pickle
import threading
import time
from concurrent.futures import Executor, Future
from dataclasses import dataclass

import numpy as np

from gym_litmus.control.compiled import CompiledClosedLoop, oracle_windows
from gym_litmus.control.lost import NO_BOUND, RunningCost, cap_costs
from gym_litmus.control.mpc import MPC, SolverName, SolverStats
from gym_litmus.errors import InvalidArgumentError, NegativeCostError, NonFiniteDataError
from gym_litmus.model.approx import SYMBOLIC_LOCK, ApproxModel, ControlTask, ModelFunctions
from gym_litmus.model.disturbance import DisturbanceSet
from gym_litmus.type_aliases import LOOPS, Array, Loop

__all__ = [
    "LOOPS",
    "Loop",
    "ScenarioResult",
    "ClosedLoopRunner",
    "compile_here",
    "packed_problem",
    "sample_scenario",
    "run_scenarios",
]


@dataclass(frozen=True)
class ScenarioResult:
    """Costs of one scenario under both controllers.

    Attributes:
        index: Scenario number (its position in the seed spawn order).
        nominal_cost: ``J`` of the nominal MPC (plans with ``w = 0``).
        oracle_cost: ``J`` of the oracle MPC (knows the future ``w``).
    """

    index: int
    nominal_cost: float
    oracle_cost: float

    @property
    def delta(self) -> float:
        """Relative cost difference ``1 - c_oracle / c_nominal`` (0 when ``c_nominal = 0``)."""
        return 0.0 if self.nominal_cost == 0.0 else 1.0 - self.oracle_cost / self.nominal_cost


def sample_scenario(seed: np.random.SeedSequence, task: ControlTask, W: DisturbanceSet) -> tuple[Array, Array]:
    """Draw ``x0 ~ U(X0)`` and ``w ~ U(W)`` for ``n_steps + N - 1`` steps from ``seed``."""
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(task.array("x0_lb"), task.array("x0_ub"))
    w = W.sample(rng, task.n_steps + task.horizon - 1)
    return x0, w


class ClosedLoopRunner:
    """Runs both closed loops of scenarios with one MPC (and its warm starts).

    A model with a learnt correction (one with a ``parametric`` twin,
    :class:`~gym_litmus.fit.correction.CorrectedModel`) is planned with by its twin,
    whose C code serves every fit (compiled once per model), and is the plant as itself.
    ``mpc``, where given, is the MPC to plan with (one a check has built already; it must
    plan with ``model``, or its twin, for ``task``).
    """

    def __init__(
        self,
        model: ApproxModel,
        task: ControlTask,
        solver: SolverName = "sqp",
        jit: bool = False,
        mpc: MPC | None = None,
    ) -> None:
        self.model, self.task, self.solver = model, task, solver
        parametric = getattr(model, "parametric", None)
        if mpc is None:
            mpc = MPC(parametric() if callable(parametric) else model, task, solver=solver, jit=jit)
        elif mpc.task is not task or not (mpc.model is model or callable(parametric)):
            raise InvalidArgumentError("mpc must plan with model for task (MPC(model, task, ...))")
        self.mpc = mpc
        self.fns = ModelFunctions(model) if callable(parametric) else self.mpc.fns
        self._stage = task.stage_cost_function(self.fns.nx, self.fns.nu)
        self._cost = self._stage.map(task.n_steps)

    def episode_cost(self, x0: Array, w: Array, oracle: bool, cost_bound: float = NO_BOUND) -> float:
        """``J`` of one closed-loop episode from ``x0`` under the disturbance sequence ``w``."""
        return self.trajectory(x0, w, oracle, cost_bound=cost_bound)[2]

    def trajectory(
        self, x0: Array, w: Array, oracle: bool, mpc: MPC | None = None, cost_bound: float = NO_BOUND
    ) -> tuple[Array, Array, float]:
        """One closed-loop episode from ``x0`` under ``w``: its states, inputs and ``J``.

        Args:
            x0: The initial state.
            w: The disturbance sequence, ``(n_steps + N - 1, nw)`` (:func:`sample_scenario`).
            oracle: Plan with the true future ``w`` (else with ``w = 0``).
            mpc: The controller, if not this runner's MPC (e.g. one that plans with a
                learnt correction); the plant is always this runner's model with ``w``.
            cost_bound: Stop the episode once its cost passes this bound or its state
                stops being finite, and report the bound as its cost (a lost loop,
                :mod:`gym_litmus.control.lost`); ``inf`` (default) raises instead.

        Returns:
            ``(X, U, J)``: the state before each step ``(n_steps, nx)``, the input applied
            ``(n_steps, nu)``, and the episode's cost. A lost episode's ``X`` and ``U``
            end at the step it was lost, and ``J`` is ``cost_bound``.

        Raises:
            NonFiniteDataError: The closed loop diverged, and ``cost_bound`` is ``inf``.
            NegativeCostError: A stage cost was negative.
        """
        mpc = self.mpc if mpc is None else mpc
        n, N = self.task.n_steps, self.task.horizon
        X = np.empty((n, self.fns.nx))
        U = np.empty((n, self.fns.nu))
        x = x0
        running = RunningCost(self._stage, cost_bound, horizon=N)
        mpc.reset(0)
        for k in range(n):
            if running.state_lost(x):
                X, U = X[:k], U[:k]
                break
            failed = mpc.mark()[2]
            u = running.solve(lambda: mpc.solve(x, w[k : k + N] if oracle else None, slot=0))  # noqa: B023
            if u is None or running.solve_lost(mpc.mark()[2] > failed):  # no plan from here: lost
                X, U = X[:k], U[:k]
                break
            X[k], U[k] = x, u
            if running.add(x, u):
                X, U = X[: k + 1], U[: k + 1]
                break
            x = self.fns.step(x, u, w[k])
        if not np.isfinite(X).all():
            raise NonFiniteDataError(f"closed loop diverged to a non-finite state from x0 = {x0.tolist()}")
        if len(X) == 0:
            costs = np.zeros(0)
        else:
            costs = np.asarray((self._cost if len(X) == n else self._stage.map(len(X)))(X.T, U.T)).ravel()
        if np.any(costs < 0):
            k = int(np.argmin(costs))
            raise NegativeCostError(
                f"task.stage_cost must be >= 0, got {costs[k]!r} at x = {X[k].tolist()}, u = {U[k].tolist()}"
            )
        return X, U, running.capped(float(costs.sum()))

    def traced(
        self, x0s: Array, ws: Array, oracle: bool, cost_bound: float = NO_BOUND
    ) -> list[tuple[Array, Array, float] | None]:
        """:meth:`trajectory` of several episodes in one call, where that gives its result; ``None`` elsewhere.

        With the MPC's step running as C, the episodes run together
        (:meth:`~gym_litmus.control.mpc.MPC.traced_episodes`: the same step, warm-started
        as :meth:`trajectory`'s solves are, so the same bits, without Python between the
        steps). An episode that call cannot stand for is ``None``, for :meth:`trajectory`
        to run as before: one with a flagged step (the stepwise MPC retries it with IPOPT),
        a state, input or stage cost that is not finite or not >= 0, or a cost within a
        millionth of ``cost_bound`` (where :meth:`trajectory` may stop it).

        Args:
            x0s: Initial states, ``(B, nx)``.
            ws: Each episode's disturbances, ``(B, n_steps + N - 1, nw)`` (:func:`sample_scenario`).
            oracle: Plan with the true future ``w`` (else with ``w = 0``).
            cost_bound: As :meth:`trajectory`'s.
        """
        n, N, B = self.task.n_steps, self.task.horizon, len(x0s)
        ws = np.asarray(ws, dtype=float)
        nw_plan = self.mpc.fns.nw - self.mpc.problem.n_shared
        if B == 0 or (oracle and ws.shape[2] != nw_plan):
            return [None] * B
        windows = oracle_windows(ws, N, n, nw_plan) if oracle else np.zeros((B, n, N * nw_plan))
        try:
            got = self.mpc.traced_episodes(self.fns.step_function, x0s, windows, ws[:, :n])
        except RuntimeError:  # a general QP solver that failed inside the C code fails the call: run stepwise
            return [None] * B
        if got is None:
            return [None] * B
        X, U, ok = got
        out: list[tuple[Array, Array, float] | None] = []
        for j in range(B):
            if not (np.all(ok[j] == 1.0) and np.isfinite(X[j]).all() and np.isfinite(U[j]).all()):
                out.append(None)
                continue
            costs = np.asarray(self._cost(X[j].T, U[j].T)).ravel()
            J = float(costs.sum())
            near_bound = math.isfinite(cost_bound) and not J <= cost_bound * (1 - 1e-6)
            out.append(None if near_bound or not np.all(costs >= 0) else (X[j], U[j], J))
        return out

    def run(
        self, index: int, seed: np.random.SeedSequence, W: DisturbanceSet, cost_bound: float = NO_BOUND
    ) -> ScenarioResult:
        x0, w = sample_scenario(seed, self.task, W)
        return ScenarioResult(
            index,
            self.episode_cost(x0, w, oracle=False, cost_bound=cost_bound),
            self.episode_cost(x0, w, oracle=True, cost_bound=cost_bound),
        )


class _Runners:
    """The closed-loop machinery of one problem in this process, built on first use."""

    def __init__(self, model: ApproxModel, task: ControlTask, solver: SolverName, jit: bool) -> None:
        self.model, self.task, self.solver, self.jit = model, task, solver, jit
        self._stepwise: ClosedLoopRunner | None = None
        self._compiled: dict[int, CompiledClosedLoop] = {}

    @property
    def stepwise(self) -> ClosedLoopRunner:
        if self._stepwise is None:
            with SYMBOLIC_LOCK:  # a corrected model plans with its twin (C code compiled once per model)
                self._stepwise = ClosedLoopRunner(self.model, self.task, self.solver, self.jit)
        return self._stepwise

    def compiled(self, iterations: int) -> CompiledClosedLoop:
        if iterations not in self._compiled:
            # a corrected model runs as its parametric twin, whose C code serves every fit
            parametric = getattr(self.model, "parametric", None)
            model = parametric() if callable(parametric) else self.model
            with SYMBOLIC_LOCK:
                self._compiled[iterations] = CompiledClosedLoop(model, self.task, iterations=iterations, jit=self.jit)
        return self._compiled[iterations]


# The last problem's runners in this thread, so batches (and pool workers) build them once.
class _LastRunners(threading.local):
    """Per thread: a thread pool's workers must not share an MPC's warm starts and buffers."""

    def __init__(self) -> None:
        self.entry: list[tuple[object, _Runners]] = []

    def clear(self) -> None:
        self.entry.clear()


_LAST = _LastRunners()


#: What a chunk of scenarios runs on: (model, task, solver, jit), or that tuple pickled.
Problem = tuple[ApproxModel, ControlTask, SolverName, bool]


def _pack(problem: Problem) -> Problem | bytes:
    """The problem pickled once for the workers (a tuple if it cannot be pickled, for thread pools)."""
    try:
        with SYMBOLIC_LOCK:  # a model holding CasADi expressions serialises them
            return pickle.dumps(problem)
    except (pickle.PicklingError, AttributeError, TypeError):
        return problem


def packed_problem(model: ApproxModel, task: ControlTask, solver: SolverName, jit: bool) -> Problem | bytes:
    """What :class:`PendingScenarios` sends its workers for this problem (see ``packed`` there)."""
    return _pack((model, task, solver, jit))


def _runners(problem: Problem | bytes) -> _Runners:
    """The runners of ``problem``, reused while the problem stays the same.

    A pickled problem is compared as bytes before it is unpickled: unpickling a model
    runs its constructor (the cart pole solves a Riccati equation there), and that cost,
    paid for every chunk, was a fifth of a 2-worker run.

    A thread keeps the runners of its last two problems (most recent first, about 30 MB
    each for the cart pole): a check runs kappa and then kappa_irreducible on another
    model, so on a cluster that stays up from check to check, a worker that kept only
    the last would build kappa's NLP and closed loop again for every check (0.3-1.9 s
    per worker, measured by ``benchmarks/scale_out.py``).
    """
    keep = 2
    entries = _LAST.entry
    if isinstance(problem, bytes):
        key: object = problem
        for i, (last_key, runners) in enumerate(entries):
            if last_key == key:
                entries.insert(0, entries.pop(i))
                return runners
        with SYMBOLIC_LOCK:  # unpickling a model runs its constructor, which may build expressions
            model, task, solver, jit = pickle.loads(problem)
    else:
        model, task, solver, jit = problem
        packed = _pack(problem)
        key = packed if isinstance(packed, bytes) else None  # None: match by identity below
        for i, (last_key, runners) in enumerate(entries):
            same = last_key == key if key is not None else (runners.model is model and runners.task is task)
            if same and runners.solver == solver and runners.jit == jit:
                entries.insert(0, entries.pop(i))
                return runners
    runners = _Runners(model, task, solver, jit)
    entries[:] = [(key, runners), *entries[: keep - 1]]
    return runners


def compile_here(model: ApproxModel, task: ControlTask, solver: SolverName, loop: Loop, jit: bool) -> None:
    """Start the C compile of the closed loops in this process, for workers of a pool to find in the cache.

    A pool worker's background compile dies with the worker when a phase ends and its
    pool is stopped, so on a fresh cache the process that outlives the pools compiles.
    """
    if jit and loop != "stepwise":
        _runners((model, task, solver, jit)).compiled(1 if loop == "rti" else 4)


def _stepwise_chunk(
    runner: ClosedLoopRunner,
    W: DisturbanceSet,
    jobs: list[tuple[int, np.random.SeedSequence]],
    cost_bound: float = NO_BOUND,
):
    before = runner.mpc.stats()
    results = [runner.run(i, s, W, cost_bound) for i, s in jobs]
    after = runner.mpc.stats()
    stats = SolverStats(
        after.n_solves - before.n_solves,
        after.n_retried - before.n_retried,
        after.n_failed - before.n_failed,
        n_general_qp=after.n_general_qp - before.n_general_qp,
        median_solve_ms=after.median_solve_ms,
    )
    return results, stats


def _run_chunk(
    problem: Problem | bytes,
    loop: Loop,
    W: DisturbanceSet,
    jobs: list[tuple[int, np.random.SeedSequence]],
    cost_bound: float = NO_BOUND,
) -> tuple[list[ScenarioResult], SolverStats]:
    runners = _runners(problem)
    task = runners.task
    if loop == "stepwise":
        return _stepwise_chunk(runners.stepwise, W, jobs, cost_bound)
    compiled = runners.compiled(1 if loop == "rti" else 4)
    scenarios = [sample_scenario(seed, task, W) for _, seed in jobs]
    x0s = np.stack([x0 for x0, _ in scenarios])
    ws = np.stack([w for _, w in scenarios])
    t0 = time.perf_counter()
    J_nom, flags_nom, low_nom, general_nom = compiled.run(x0s, ws, oracle=False)
    in_c = int(compiled.last_in_c)
    J_or, flags_or, low_or, general_or = compiled.run(x0s, ws, oracle=True)
    in_c += int(compiled.last_in_c)
    per_step_ms = (time.perf_counter() - t0) * 1e3 / (2 * len(jobs) * task.n_steps)
    low = np.minimum(low_nom, low_or)
    # a flagged or non-finite episode is re-run stepwise below; a finite one past the bound is lost here
    finite = np.isfinite(J_nom) & np.isfinite(J_or)
    J_nom, J_or = cap_costs(J_nom, cost_bound)[0], cap_costs(J_or, cost_bound)[0]
    if np.any(low < 0):
        i = int(np.argmin(low))
        raise NegativeCostError(
            f"task.stage_cost must be >= 0, got {low[i]!r} in the closed loops of scenario {jobs[i][0]}"
        )
    results: list[ScenarioResult] = []
    redo: list[tuple[int, np.random.SeedSequence]] = []
    for k, (index, seed) in enumerate(jobs):
        trusted = flags_nom[k] == 0 and flags_or[k] == 0 and finite[k]
        if trusted:
            results.append(ScenarioResult(index, float(J_nom[k]), float(J_or[k])))
        else:
            redo.append((index, seed))
    stats = SolverStats(
        2 * len(jobs) * task.n_steps,
        n_flagged=int(flags_nom.sum() + flags_or.sum()),
        n_rerun=len(redo),
        n_general_qp=int(general_nom.sum() + general_or.sum()),
        median_solve_ms=per_step_ms,
        n_c_episodes=in_c * len(jobs),
        n_vm_episodes=(2 - in_c) * len(jobs),
    )
    if redo:  # counted in the report; the stepwise MPC is slower but retries with IPOPT
        again, stepwise_stats = _stepwise_chunk(runners.stepwise, W, redo, cost_bound)
        results = sorted(results + again, key=lambda r: r.index)
        stats = SolverStats.merge([stats, stepwise_stats])
    return results, stats


class PendingScenarios:
    """Scenarios submitted to an executor (or run at once without one); :meth:`result` waits.

    ``packed``: the problem as :func:`packed_problem` gives it, where the caller packed it
    once (so that a thread that only submits never pickles a model).
    """

    def __init__(
        self,
        model: ApproxModel,
        task: ControlTask,
        W: DisturbanceSet,
        jobs: list[tuple[int, np.random.SeedSequence]],
        *,
        solver: SolverName = "compiled",
        loop: Loop = "compiled",
        jit: bool = False,
        executor: Executor | None = None,
        n_chunks: int = 1,
        cost_bound: float = NO_BOUND,
        packed: Problem | bytes | None = None,
    ) -> None:
        if loop not in LOOPS:
            raise InvalidArgumentError(f"loop must be one of {LOOPS}, got {loop!r}")
        if executor is None:
            self._done: tuple[list[ScenarioResult], SolverStats] | None = _run_chunk(
                (model, task, solver, jit), loop, W, jobs, cost_bound
            )
            self._futures: list[Future] = []
            return
        size = -(-len(jobs) // max(1, n_chunks))
        chunks = [jobs[i : i + size] for i in range(0, len(jobs), size)]
        self._done = None
        problem = _pack((model, task, solver, jit)) if packed is None else packed
        self._futures = [executor.submit(_run_chunk, problem, loop, W, chunk, cost_bound) for chunk in chunks]

    def done(self) -> bool:
        """Whether every chunk has finished (or failed): :meth:`result` would not wait."""
        return self._done is not None or all(f.done() for f in self._futures)

    def result(self) -> tuple[list[ScenarioResult], SolverStats]:
        """Results in the order of the jobs, and the merged solver stats."""
        if self._done is None:
            outs = [f.result() for f in self._futures]
            self._done = ([r for res, _ in outs for r in res], SolverStats.merge([s for _, s in outs]))
        return self._done

    def cancel(self) -> None:
        """Drop work not started yet (results not needed after convergence)."""
        for f in self._futures:
            f.cancel()


def run_scenarios(
    model: ApproxModel,
    task: ControlTask,
    W: DisturbanceSet,
    jobs: list[tuple[int, np.random.SeedSequence]],
    *,
    solver: SolverName = "compiled",
    loop: Loop = "compiled",
    jit: bool = False,
    executor: Executor | None = None,
    n_chunks: int = 1,
    cost_bound: float = NO_BOUND,
) -> tuple[list[ScenarioResult], SolverStats]:
    """Run the scenarios ``jobs`` (index, seed), here or in ``n_chunks`` pieces on an executor.

    Every scenario's outcome depends only on its seed, so results are identical whatever
    the executor and chunking; they come back in the order of ``jobs``. A loop whose cost
    passes ``cost_bound`` is lost: its cost is the bound (:mod:`gym_litmus.control.lost`).
    """
    return PendingScenarios(
        model,
        task,
        W,
        jobs,
        solver=solver,
        loop=loop,
        jit=jit,
        executor=executor,
        n_chunks=n_chunks,
        cost_bound=cost_bound,
    ).result()
