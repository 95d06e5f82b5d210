"""What a learner could realise: the learnt correction, on the model and on the real env.

The paper's kappa prices perfect knowledge of every future ``w``. A learner that sees
``(x, u)`` can at best learn ``m_hat(x, u)`` (:mod:`gym_litmus.fit.correction`); what it
leaves, ``e``, stays unknown. Two figures price what learning buys:

- :func:`learnable_gain` (on the model): closed loops on the plant
  ``f(x, u, 0) + m_hat(x, u) + e_k``, with ``e_k`` resampled from the regression's
  leftovers, of the nominal MPC (plans with ``f``) and of the MPC that plans with
  ``f + m_hat``; ``kappa_learnable`` is the mean of ``1 - J_learnt / J_nominal`` over
  scenarios, as the paper's kappa is.
- :func:`plant_gain` (on the real env): the same two MPCs from the same initial states
  and env seeds, scored by the task's J; ``gain = 1 - mean J_learnt / mean J_nominal``
  with a paired bootstrap interval over episodes. A second opinion no sampled
  disturbance can bias.

The model closed loops run as :class:`~gym_litmus.control.compiled.CompiledClosedLoop` (one
batched call per chunk; a flagged episode is re-run with the stepwise MPC, on the folded
corrected model as the plant, and counted, as kappa's are). The corrected model changes with every
data set, so the loops, their stepwise re-runs and the plant check's learnt MPC plan with its parametric twin
(:class:`~gym_litmus.fit.correction.ParametricCorrectedModel`): the fit's values are
run-time parameters, so its C code is compiled once per model and kind of fit (put off
to the next check or the exit on a fresh cache) and serves every later data set. The
plant check runs each controller's episodes in lockstep on copies of the env where the
collection could (one batched MPC call per step), with the same costs.
"""

from __future__ import annotations

import pickle
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import gymnasium as gym
import numpy as np

from gym_litmus.control.closed_loop import ClosedLoopRunner
from gym_litmus.control.compiled import CompiledClosedLoop
from gym_litmus.control.lost import NO_BOUND, RunningCost, cap_costs, rest_cost
from gym_litmus.control.mpc import MPC, SolverName, SolverStats
from gym_litmus.control.search import SearchingMPC
from gym_litmus.data.reset import InitialStateSetter
from gym_litmus.errors import InvalidArgumentError, InvalidTypeError, NegativeCostError, NonFiniteDataError
from gym_litmus.fit.correction import CorrectedModel, ResidualFit
from gym_litmus.model.approx import SYMBOLIC_LOCK, ApproxModel, ControlTask
from gym_litmus.runtime.seeding import scenario_seed
from gym_litmus.type_aliases import Array

__all__ = [
    "N_BOOTSTRAP",
    "LearnableGain",
    "PendingLearnableGain",
    "PlantEpisode",
    "PlantGain",
    "learnable_gain",
    "plant_gain",
    "planner_fails",
    "search_seed",
    "search_spread",
    "start_learnable_gain",
]

#: Resamples of the paired bootstrap.
N_BOOTSTRAP = 2000


@dataclass(frozen=True)
class LearnableGain:
    """The knowledge advantage of the learnt correction, on the model.

    Attributes:
        kappa: Mean over scenarios of ``1 - J_learnt / J_nominal``.
        ci_low: Lower end of its 95 % normal interval.
        ci_high: Upper end.
        n_scenarios: Scenarios run (0 when nothing was learnt: the two MPCs are the
            same, the gain is 0 by construction and no costs were measured).
        nominal_cost: Mean J of the nominal MPC (None when no scenario ran).
        learnt_cost: Mean J of the MPC with the learnt correction (None likewise).
        solver: Solver counts over both loops.
        cost_bound: The episode cost past which a loop was lost (stopped there, and
            costed at the bound: :mod:`gym_litmus.control.lost`); ``None`` without one.
        n_lost_nominal: Scenarios whose nominal loop was lost.
        n_lost_learnt: Scenarios whose learnt-correction loop was lost.
    """

    kappa: float
    ci_low: float
    ci_high: float
    n_scenarios: int
    nominal_cost: float | None
    learnt_cost: float | None
    solver: SolverStats
    cost_bound: float | None = None
    n_lost_nominal: int = 0
    n_lost_learnt: int = 0


@dataclass(frozen=True)
class PlantGain:
    """Nominal MPC against the MPC with the learnt correction, on the real env.

    Attributes:
        gain: ``1 - mean J_learnt / mean J_nominal``.
        ci_low: 2.5 % point of the paired bootstrap over episodes.
        ci_high: 97.5 % point.
        n_episodes: Episodes per controller.
        nominal_cost: Mean J of the nominal MPC on the env.
        learnt_cost: Mean J of the corrected MPC on the env.
        nominal_cost_per_step: Mean stage cost per step of the nominal MPC (no
            exploration noise), the plant's figure beside the kappa loops'.
        n_terminated: Episodes (of either controller) the env ended early.
        from_x0: Episodes that started in their X0 draw.
        solver: Solver counts over both controllers.
        true_gain: ``1 - mean J_true / mean J_nominal`` of an MPC with the true model,
            when one was given (the ground truth of what any model knowledge is worth).
        true_ci_low: Its bootstrap interval's 2.5 % point.
        true_ci_high: Its 97.5 % point.
        cost_bound: The episode cost past which an episode was lost (stopped there, and
            costed at the bound: :mod:`gym_litmus.control.lost`); ``None`` without one.
        n_lost_nominal: Episodes of the nominal MPC that were lost.
        n_lost_learnt: Episodes of the MPC with the learnt correction that were lost.
    """

    gain: float
    ci_low: float
    ci_high: float
    n_episodes: int
    nominal_cost: float
    learnt_cost: float
    nominal_cost_per_step: float
    n_terminated: int
    from_x0: int
    solver: SolverStats
    true_gain: float | None = None
    true_ci_low: float | None = None
    true_ci_high: float | None = None
    cost_bound: float | None = None
    n_lost_nominal: int = 0
    n_lost_learnt: int = 0


def planner_fails(learnable: LearnableGain, fit: ResidualFit, threshold: float) -> bool:
    """Whether the MPC fails on the learnt model itself: kappa_learnable's 95 % interval lies below ``-threshold``.

    In kappa_learnable's loops the plant is ``f + m_hat + e``, and the learnt MPC plans
    with ``f + m_hat``: it knows the very dynamics it runs on, up to the leftovers. An MPC
    that finds its optimum there cannot cost more than the nominal one, which plans with
    a wrong model, by more than horizon effects and noise; where it costs more by the
    threshold's share, with 95 % confidence, its solver fails on the learnt dynamics (a
    deadzone: inside it the model shows no effect of a small input, so the plans never
    push). Never for an empty fit (the two MPCs are the same).
    """
    return not fit.null and learnable.ci_high < -threshold


def search_spread(fit: ResidualFit, nx: int, nu: int) -> Array:
    """The searched plant check's first-round spread of each input: twice the recorded inputs' standard deviation.

    Wide enough that the search crosses a flat region the recorded inputs sat in, and
    clipped to the input bounds anyway; a column the data never varied has scale 1.
    """
    return 2.0 * np.asarray(fit.z_scale, dtype=float)[nx : nx + nu]


def search_seed(seed: np.random.SeedSequence) -> np.random.SeedSequence:
    """The seed of the search's perturbations in the plant check seeded ``seed`` (its child 3)."""
    return scenario_seed(seed, 3)


def _normal_ci(deltas: Array) -> tuple[float, float]:
    if len(deltas) < 2:
        return (-np.inf, np.inf)
    half = 1.96 * float(deltas.std(ddof=1)) / np.sqrt(len(deltas))
    return (float(deltas.mean()) - half, float(deltas.mean()) + half)


def _learnable_scenario(
    leftovers: Array, task: ControlTask, seed: np.random.SeedSequence, i: int
) -> tuple[Array, Array]:
    """Scenario ``i``'s initial state and leftover sequence ``e`` (its own child of ``seed``)."""
    rng = np.random.default_rng(scenario_seed(seed, i))
    x0 = rng.uniform(task.array("x0_lb"), task.array("x0_ub"))
    return x0, leftovers[rng.integers(len(leftovers), size=task.n_steps)]


class _LastLoops(threading.local):
    """Per thread: the last fit's two closed loops, so that a worker builds them once for all its chunks."""

    def __init__(self) -> None:
        self.key: bytes | None = None
        self.loops: tuple[CompiledClosedLoop, CompiledClosedLoop] | None = None


_LAST_LOOPS = _LastLoops()


def _compiled_loops(
    model: ApproxModel, corrected: CorrectedModel, task: ControlTask, jit: bool
) -> tuple[CompiledClosedLoop, CompiledClosedLoop]:
    """The nominal and learnt closed loops on the corrected plant (its parametric twin: see the module docstring).

    Reused while the fit stays the same (compared pickled): building the two cost 0.1 s,
    paid per chunk of scenarios before.
    """
    with SYMBOLIC_LOCK:  # this may run in a thread pool
        try:
            key: bytes | None = pickle.dumps((model, corrected.fit, task, jit))
        except (pickle.PicklingError, AttributeError, TypeError):
            key = None
        if key is not None and key == _LAST_LOOPS.key and _LAST_LOOPS.loops is not None:
            return _LAST_LOOPS.loops
        twin = corrected.parametric()
        loops = CompiledClosedLoop(model, task, plant=twin, jit=jit), CompiledClosedLoop(twin, task, jit=jit)
    _LAST_LOOPS.key, _LAST_LOOPS.loops = key, loops
    return loops


def _learnable_chunk(
    model: ApproxModel,
    fit: ResidualFit,
    leftovers: Array,
    task: ControlTask,
    indices: list[int],
    seed: np.random.SeedSequence,
    solver: SolverName,
    jit: bool = False,
    cost_bound: float = NO_BOUND,
) -> tuple[list[tuple[int, float, float]], SolverStats]:
    """Scenarios ``indices`` of :func:`learnable_gain`: ``(index, J_nominal, J_learnt)`` each.

    With ``solver="compiled"`` both loops run compiled, and the scenarios either loop
    flagged (or left non-finite) are re-run stepwise (counted as ``n_rerun``). A loop
    whose cost passes ``cost_bound`` is lost, costed at the bound.
    """
    if solver != "compiled":
        return _learnable_stepwise(model, fit, leftovers, task, indices, seed, solver, cost_bound, jit)
    nominal, learnt = _compiled_loops(model, CorrectedModel(model, fit, task), task, jit)
    scenarios = [_learnable_scenario(leftovers, task, seed, i) for i in indices]
    x0s, es = np.stack([x for x, _ in scenarios]), np.stack([e for _, e in scenarios])
    t0 = time.perf_counter()
    J_nom, flags_nom, low_nom, general_nom = nominal.run(x0s, es, oracle=False)
    J_learnt, flags_learnt, low_learnt, general_learnt = learnt.run(x0s, es, oracle=False)
    per_step_ms = (time.perf_counter() - t0) * 1e3 / (2 * len(indices) * task.n_steps)  # as kappa's chunks time it
    in_c = int(nominal.last_in_c) + int(learnt.last_in_c)
    trusted = (flags_nom == 0) & (flags_learnt == 0) & np.isfinite(J_nom) & np.isfinite(J_learnt)
    J_nom, J_learnt = cap_costs(J_nom, cost_bound)[0], cap_costs(J_learnt, cost_bound)[0]
    if np.any(np.minimum(low_nom, low_learnt)[trusted] < 0):
        raise NegativeCostError("task.stage_cost must be >= 0, got a negative one in the learnt-correction loops")
    rows = [(i, float(J_nom[k]), float(J_learnt[k])) for k, i in enumerate(indices) if trusted[k]]
    redo = [i for k, i in enumerate(indices) if not trusted[k]]
    stats = SolverStats(
        2 * len(indices) * task.n_steps,
        n_flagged=int(flags_nom.sum() + flags_learnt.sum()),
        n_rerun=len(redo),
        n_general_qp=int(general_nom.sum() + general_learnt.sum()),
        median_solve_ms=per_step_ms,
        n_c_episodes=in_c * len(indices),
        n_vm_episodes=(2 - in_c) * len(indices),
    )
    if redo:
        # stepwise, as kappa's flagged scenarios are: the compiled step where it converges,
        # IPOPT where not
        again, stepwise = _learnable_stepwise(model, fit, leftovers, task, redo, seed, solver, cost_bound, jit)
        rows, stats = sorted(rows + again), SolverStats.merge([stats, stepwise])
    return rows, stats


def _learnable_stepwise(
    model: ApproxModel,
    fit: ResidualFit,
    leftovers: Array,
    task: ControlTask,
    indices: list[int],
    seed: np.random.SeedSequence,
    solver: SolverName,
    cost_bound: float = NO_BOUND,
    jit: bool = False,
) -> tuple[list[tuple[int, float, float]], SolverStats]:
    """Scenarios ``indices`` of :func:`learnable_gain` with the stepwise MPC (the closed loops of kappa's runner)."""
    with SYMBOLIC_LOCK:  # this may run in a thread pool
        # the runner's plant is the corrected model, and its MPC the one that plans with it
        runner = ClosedLoopRunner(CorrectedModel(model, fit, task), task, solver, jit=jit)
        nominal = MPC(model, task, solver=solver, jit=jit)
    out = []
    for i in indices:
        x0, e = _learnable_scenario(leftovers, task, seed, i)
        costs = [runner.trajectory(x0, e, False, mpc, cost_bound)[2] for mpc in (nominal, runner.mpc)]
        out.append((i, costs[0], costs[1]))
    return out, SolverStats.merge([nominal.stats(), runner.mpc.stats()])


def learnable_gain(
    model: ApproxModel,
    fit: ResidualFit,
    leftovers: Array,
    task: ControlTask,
    *,
    n_scenarios: int,
    seed: np.random.SeedSequence,
    solver: SolverName = "compiled",
    executor: Executor | None = None,
    n_chunks: int = 1,
    jit: bool = False,
    cost_bound: float = NO_BOUND,
) -> LearnableGain:
    """``kappa_learnable``: what the learnt correction buys on the model (see the module docstring).

    Args:
        model: The approximate model.
        fit: The residual fit ``m_hat``.
        leftovers: What the fit leaves, ``(n, nx)``; resampled row-wise (i.i.d.) as ``e``.
        task: The control task.
        n_scenarios: Closed-loop scenarios.
        seed: Scenario ``i`` draws ``x0`` and its ``e`` sequence from the ``i``-th child,
            so the result does not depend on the executor.
        solver: Stepwise MPC solver.
        executor: Runs ``n_chunks`` chunks of scenarios; ``None`` runs them here.
        n_chunks: Chunks to split the scenarios into.
        jit: Run the loops as C (compiled once per model and kind of fit; on a fresh
            cache the compile is put off and this call runs the same graph on CasADi's
            virtual machine).
        cost_bound: A loop whose cost passes it is lost: stopped, costed at the bound and
            counted (:mod:`gym_litmus.control.lost`); ``inf`` (default) raises instead.
    """
    return start_learnable_gain(
        model,
        fit,
        leftovers,
        task,
        n_scenarios=n_scenarios,
        seed=seed,
        solver=solver,
        executor=executor,
        n_chunks=n_chunks,
        jit=jit,
        cost_bound=cost_bound,
    ).result()


def start_learnable_gain(
    model: ApproxModel,
    fit: ResidualFit,
    leftovers: Array,
    task: ControlTask,
    *,
    n_scenarios: int,
    seed: np.random.SeedSequence,
    solver: SolverName = "compiled",
    executor: Executor | None = None,
    n_chunks: int = 1,
    jit: bool = False,
    cost_bound: float = NO_BOUND,
) -> PendingLearnableGain:
    """:func:`learnable_gain`, started: with an executor its chunks run while the caller works on.

    The arguments are :func:`learnable_gain`'s; :meth:`PendingLearnableGain.result` waits
    for the chunks (or, without an executor, runs them) and returns the gain.
    """
    if not (isinstance(n_scenarios, (int, np.integer)) and n_scenarios >= 1):
        raise InvalidArgumentError(f"n_scenarios must be an int >= 1, got {n_scenarios!r}")
    return PendingLearnableGain(
        model, fit, leftovers, task, int(n_scenarios), seed, solver, executor, n_chunks, jit, cost_bound
    )


class PendingLearnableGain:
    """kappa_learnable under way (:func:`start_learnable_gain`); :meth:`result` finishes it."""

    def __init__(
        self,
        model: ApproxModel,
        fit: ResidualFit,
        leftovers: Array,
        task: ControlTask,
        n_scenarios: int,
        seed: np.random.SeedSequence,
        solver: SolverName,
        executor: Executor | None,
        n_chunks: int,
        jit: bool,
        cost_bound: float,
    ) -> None:
        self.n_scenarios, self.cost_bound, self.fit = n_scenarios, cost_bound, fit
        self._args = (model, fit, leftovers, task)
        self._solver, self._seed, self._jit = solver, seed, jit
        self._chunks = [c.tolist() for c in np.array_split(np.arange(n_scenarios), max(1, n_chunks)) if len(c)]
        self._futures: list[Future[tuple[list[tuple[int, float, float]], SolverStats]]] = []
        self._done: LearnableGain | None = None
        if fit.null:  # both MPCs plan with f: every scenario's gain is exactly 0
            self._done = LearnableGain(0.0, 0.0, 0.0, 0, None, None, SolverStats())
        elif executor is not None:
            extra = (seed, solver, jit, cost_bound)
            self._futures = [executor.submit(_learnable_chunk, *self._args, c, *extra) for c in self._chunks]
            if jit and solver == "compiled":
                # A worker's compile ends with its pool: this process, which outlives it, compiles
                # the two loops (at once loaded where the cache has them), for the next check.
                _compiled_loops(model, CorrectedModel(model, fit, task), task, jit)

    def result(self) -> LearnableGain:
        """The gain, once every chunk is in."""
        if self._done is None:
            if self._futures:
                parts = [f.result() for f in self._futures]
            else:
                extra = (self._seed, self._solver, self._jit, self.cost_bound)
                parts = [_learnable_chunk(*self._args, c, *extra) for c in self._chunks]
            self._done = self._gain(parts)
        return self._done

    def _gain(self, parts: list[tuple[list[tuple[int, float, float]], SolverStats]]) -> LearnableGain:
        cost_bound = self.cost_bound
        rows = sorted(r for part, _ in parts for r in part)
        j_nom, j_learnt = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
        d = np.where(j_nom == 0, 0.0, 1.0 - j_learnt / np.where(j_nom == 0, 1.0, j_nom))
        lo, hi = _normal_ci(d)
        return LearnableGain(
            float(d.mean()),
            lo,
            hi,
            self.n_scenarios,
            float(j_nom.mean()),
            float(j_learnt.mean()),
            SolverStats.merge([st for _, st in parts]),
            cost_bound=float(cost_bound) if np.isfinite(cost_bound) else None,
            n_lost_nominal=int(np.sum(j_nom >= cost_bound)),
            n_lost_learnt=int(np.sum(j_learnt >= cost_bound)),
        )


@dataclass(frozen=True)
class PlantEpisode:
    """One episode of the plant check on the real env, as it ran (the figures draw it).

    Attributes:
        controller: ``"nominal"`` (plans with the model), ``"corrected"`` (plans with
            the model plus the learnt correction) or ``"true model"`` (plans with the
            plant's true model, where one was given).
        episode: The episode's index: the same index is the same initial state and env
            seed for every controller.
        x: The model state before each step (the check's ``state_fn`` of the
            observation), one row per step.
        u: The input applied at each step (clipped to the task's bounds).
        cost: The episode's ``J`` (the bound, where it was lost).
        lost: Whether the episode was lost (:mod:`gym_litmus.control.lost`): ``x`` and
            ``u`` end where it was stopped.
    """

    controller: Literal["nominal", "corrected", "true model"]
    episode: int
    x: Array
    u: Array
    cost: float
    lost: bool


def _episodes_lockstep(
    envs: list[gym.Env[Any, Any]],
    setter: InitialStateSetter,
    mpc: MPC | SearchingMPC,
    x0s: Array,
    env_seeds: list[int],
    task: ControlTask,
    cost: ca.Function,
    threads: int,
    cost_bound: float = NO_BOUND,
) -> list[tuple[float, int, bool, bool, bool, Array, Array]]:
    """Episodes of ``mpc`` from ``x0s``, env ``j`` running episode ``j``.

    Each is ``(J, steps, terminated, from_x0, lost, X, U)``, with the states and inputs
    of its steps. An episode the env terminated is costed for all ``task.n_steps``, the
    rest at its terminal state (:func:`~gym_litmus.control.lost.rest_cost`), and
    ``steps`` counts them.

    Each step is one :meth:`~gym_litmus.control.mpc.MPC.solve_batch` call over the
    episodes still running, lane ``j`` on warm-start slot ``j``: lane for lane the
    arithmetic of a solve one at a time, so any number of envs gives the same costs (one
    env per call runs the episodes one after another). An episode whose cost passes
    ``cost_bound``, or whose state stops being finite, is lost: it stops there and costs
    the bound.
    """
    n = len(envs)
    lb, ub = task.array("u_lb"), task.array("u_ub")
    mpc.reset()
    obs, ok = [], []
    for env, x0, s in zip(envs, x0s, env_seeds, strict=True):
        o, _, from_x0 = setter.reset(env, x0, seed=s)
        obs.append(o), ok.append(from_x0)
    X: list[list[Array]] = [[] for _ in range(n)]
    U: list[list[Array]] = [[] for _ in range(n)]
    terminated = [False] * n
    rest = np.zeros(n)  # the cost of the steps a terminated episode did not run
    running_cost = RunningCost(cost, cost_bound, n_lanes=n, horizon=task.horizon)
    running = list(range(n))
    for _ in range(task.n_steps):
        states = {j: np.asarray(setter.to_state(obs[j]), dtype=float) for j in running}
        running = [j for j in running if not running_cost.state_lost(states[j], j)]
        if not running:
            break
        batch = np.array([states[j] for j in running])
        solved = mpc.solve_batch(batch, slots=running, threads=min(threads, len(running)), raise_errors=False)
        u = np.clip(solved.u, lb, ub)
        still = []
        for lane, j in enumerate(running):
            error = solved.errors[lane]
            if error is not None:  # no plan from here: lost where there is a bound, else raised
                running_cost.fail(error, j)
                continue
            if running_cost.solve_lost(bool(solved.n_failed[lane]), j):  # a horizon of failed solves: lost
                continue
            X[j].append(batch[lane]), U[j].append(u[lane])
            if running_cost.add(batch[lane], u[lane], j):
                continue
            obs[j], _, term, trunc, _ = envs[j].step(u[lane].astype(envs[j].action_space.dtype))
            if term:
                terminated[j] = True
                rest[j] = rest_cost(cost, obs[j], u[lane], task.n_steps - len(X[j]), setter.to_state)
            elif not trunc:
                still.append(j)
        running = still
    out = []
    for j in range(n):
        Xj, Uj = np.array(X[j]).reshape(-1, x0s.shape[1]), np.array(U[j]).reshape(-1, len(lb))
        J = float(np.sum(np.asarray(cost.map(len(Xj))(Xj.T, Uj.T)))) if len(Xj) else 0.0
        if terminated[j] and not running_cost.lost[j]:
            J += float(rest[j])  # inf for a non-finite terminal state: lost below, as a loop's is
            if not (np.isfinite(J) or running_cost.bounded):
                raise NonFiniteDataError(f"episode {j} terminated in a non-finite state, and there is no cost bound")
        capped = running_cost.capped(J, j)  # decides lost for the steps since its last look
        n_counted = task.n_steps if terminated[j] else len(X[j])
        out.append((capped, n_counted, terminated[j], ok[j], bool(running_cost.lost[j]), Xj, Uj))
    return out


def _paired_gain(j_ref: Array, j_new: Array, idx: np.ndarray) -> tuple[float, float, float]:
    """``1 - mean j_new / mean j_ref`` and its paired bootstrap 95 % interval (resampled rows ``idx``)."""
    gain = 0.0 if j_ref.mean() == 0 else float(1 - j_new.mean() / j_ref.mean())
    ref, new = j_ref[idx].mean(axis=1), j_new[idx].mean(axis=1)
    boot = np.where(ref > 0, 1 - new / np.where(ref > 0, ref, 1.0), 0.0)
    lo, hi = np.quantile(boot, [0.025, 0.975])
    return gain, float(lo), float(hi)


def plant_gain(
    env: gym.Env[Any, Any],
    setter: InitialStateSetter,
    model: ApproxModel,
    fit: ResidualFit,
    task: ControlTask,
    *,
    n_episodes: int,
    seed: np.random.SeedSequence,
    solver: SolverName = "compiled",
    jit: bool = False,
    true_model: ApproxModel | None = None,
    envs: list[gym.Env[Any, Any]] | None = None,
    threads: int = 1,
    cost_bound: float = NO_BOUND,
    on_episode: Callable[[PlantEpisode], None] | None = None,
    search: Array | None = None,
    nominal: MPC | None = None,
) -> PlantGain:
    """The learnt correction's gain on the real env (see the module docstring).

    Args:
        env: The env (not a recording wrapper: these episodes are not data).
        setter: Puts the env into initial states (the wrapper's, which knows the way).
        model: The approximate model.
        fit: The residual fit.
        task: The control task.
        n_episodes: Episodes per controller.
        seed: Seeds the initial states, the env seeds and the bootstrap.
        solver: Stepwise MPC solver.
        jit: Compile the MPCs (the nominal MPC's C code is the collection's; the learnt
            one's is the parametric corrected model's, compiled once per model).
        true_model: The plant's true model, where known: its MPC runs in the same
            episodes, and its gain over the nominal MPC is reported as ``true_gain``.
        envs: ``n_episodes`` independent copies of ``env``
            (:func:`~gym_litmus.data.collect.env_copies`) to run each controller's episodes
            in lockstep, one batched MPC call per step; ``None`` runs them one after
            another on ``env``. Either way gives the same costs.
        threads: Threads of the batched MPC call (the same arithmetic per lane on any number).
        cost_bound: An episode whose cost passes it (or whose state stops being finite)
            is lost: stopped, costed at the bound and counted (:mod:`gym_litmus.control.lost`).
        on_episode: Called with each finished episode (:class:`PlantEpisode`), controller
            by controller and episode by episode (the check keeps the first few for its
            figures). Where nothing was learnt the corrected MPC is the nominal one: its
            episodes are reported once, as ``"nominal"``.
        search: Where given, the nominal and the corrected MPC both search
            (:class:`~gym_litmus.control.search.SearchingMPC`, with this spread of each
            input and the same perturbations), in the same episodes as without; the true
            model's MPC does not.
        nominal: The nominal MPC (one planning with ``model`` for ``task``, which a check
            shares between its stages); ``None`` builds one with ``solver`` and ``jit``.
            Its warm starts are reset and its solves counted from where they stand.
    """
    if not (isinstance(n_episodes, (int, np.integer)) and n_episodes >= 1):
        raise InvalidArgumentError(f"n_episodes must be an int >= 1, got {n_episodes!r}")
    # seed's children 0-2, as seed.spawn(3) gives them, without spawning: a second call with the
    # same seed runs the same episodes
    ss_x0, ss_env, ss_boot = (scenario_seed(seed, i) for i in range(3))
    ss_search = search_seed(seed)
    x0s = np.random.default_rng(ss_x0).uniform(
        task.array("x0_lb"), task.array("x0_ub"), size=(int(n_episodes), len(task.x0_lb))
    )
    env_seeds = [int(s) for s in ss_env.generate_state(int(n_episodes))]
    if nominal is None:
        nominal = MPC(model, task, solver=solver, jit=jit)
    elif not isinstance(nominal, MPC):
        raise InvalidTypeError(f"nominal must be an MPC or None, got {type(nominal).__name__}")
    elif nominal.model is not model or nominal.task is not task:
        raise InvalidArgumentError("nominal must plan with model for task (MPC(model, task, ...))")
    twin = None if fit.null else CorrectedModel(model, fit, task).parametric()
    learnt = nominal if twin is None else MPC(twin, task, solver=solver, jit=jit)
    true = [] if true_model is None else [MPC(true_model, task, solver=solver, jit=jit)]
    controllers: list[MPC | SearchingMPC] = [nominal, learnt, *true]
    if search is not None:
        controllers[0] = SearchingMPC(nominal, search, ss_search)
        controllers[1] = controllers[0] if twin is None else SearchingMPC(learnt, search, ss_search)
    unique = list({id(m): m for m in controllers}.values())
    marks = [m.mark() for m in unique]  # a shared nominal MPC has solved before
    cost = task.stage_cost_function(int(model.nx), int(model.nu))
    J = np.empty((int(n_episodes), len(controllers)))
    steps, n_term, from_x0 = 0, 0, 0
    lost = np.zeros(J.shape, dtype=bool)
    if envs is not None and len(envs) != int(n_episodes):
        raise InvalidArgumentError(f"envs must hold n_episodes={n_episodes} env copies, got {len(envs)}")
    names: tuple[Literal["nominal", "corrected", "true model"], ...] = ("nominal", "corrected", "true model")
    for c, mpc in enumerate(controllers):
        if c == 1 and fit.null:  # the same controller: the same episodes
            J[:, 1], lost[:, 1] = J[:, 0], lost[:, 0]
            continue
        if envs is None:  # one after another, on the env itself
            episodes = [
                _episodes_lockstep([env], setter, mpc, x0s[i : i + 1], env_seeds[i : i + 1], task, cost, 1, cost_bound)[
                    0
                ]
                for i in range(len(x0s))
            ]
        else:
            episodes = _episodes_lockstep(envs, setter, mpc, x0s, env_seeds, task, cost, threads, cost_bound)
        for i, (J_i, n, term, ok, lost_i, X, U) in enumerate(episodes):
            J[i, c], lost[i, c] = J_i, lost_i
            if on_episode is not None:
                on_episode(PlantEpisode(names[c], i, X, U, float(J_i), bool(lost_i)))
            n_term += int(term)
            if c == 0:
                steps += n
                from_x0 += int(ok)
    idx = np.random.default_rng(ss_boot).integers(len(J), size=(N_BOOTSTRAP, len(J)))
    gain, lo, hi = _paired_gain(J[:, 0], J[:, 1], idx)
    true = None if true_model is None else _paired_gain(J[:, 0], J[:, 2], idx)
    mean = J.mean(axis=0)
    return PlantGain(
        gain=gain,
        ci_low=lo,
        ci_high=hi,
        n_episodes=int(n_episodes),
        nominal_cost=float(mean[0]),
        learnt_cost=float(mean[1]),
        nominal_cost_per_step=float(J[:, 0].sum() / max(steps, 1)),
        n_terminated=n_term,
        from_x0=from_x0,
        solver=SolverStats.merge([m.stats(since=k) for m, k in zip(unique, marks, strict=True)]),
        true_gain=None if true is None else true[0],
        true_ci_low=None if true is None else true[1],
        true_ci_high=None if true is None else true[2],
        cost_bound=float(cost_bound) if np.isfinite(cost_bound) else None,
        n_lost_nominal=int(lost[:, 0].sum()),
        n_lost_learnt=int(lost[:, 1].sum()),
    )
