"""What the report's figures need beyond its numbers, computed once at the end of a check.

:func:`build_figure_data` runs where :func:`gym_litmus.check` has everything at hand (the
model, the recorded transitions, the identified disturbances, the kappa seeds) and keeps
a small, JSON-friendly :class:`FigureData` in the report (``report.figures``), so that
:mod:`gym_litmus.report.figures` can draw a report loaded back from JSON:

- the closed loops of the first kappa scenarios (:data:`N_TRACES`), replayed by the
  stepwise MPC from the same scenario seeds: nominal and oracle, the experiment kappa
  reports (the replay's ``J`` are kappa's);
- the plant check's first episodes on the real env (:data:`N_TRACES`), as they ran,
  not replayed: the nominal MPC, the MPC with the learnt correction and, where a true
  model was given, the true-model MPC, the experiment the plant gain reports;
- a sample of the recorded transitions (at most :data:`MAX_POINTS`, drawn from an
  explicit seed, and always including the transitions that set the box W and the
  extreme residuals): ``[x_k, u_k]``, the identified ``w_k`` and the residual the
  learnability test saw;
- the names and units of the states and inputs (:mod:`gym_litmus.model.names`).

The kappa histogram and its interval after each batch come from the report's own
``knowledge.deltas`` and ``knowledge.history``.

Reports written before the plant's episodes were kept have none; their traces may hold a
``"learnt"`` controller, the MPC with the correction replayed against draws from W (an
experiment no figure of the report measured, so it is no longer drawn).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from gym_litmus.control.closed_loop import ClosedLoopRunner, sample_scenario
from gym_litmus.control.lost import NO_BOUND
from gym_litmus.control.mpc import MPC, SolverName
from gym_litmus.data.trajectory import Transitions, output_residuals, state_residuals
from gym_litmus.errors import DimensionMismatchError, LitmusError
from gym_litmus.measure.identify import TAIL_FRACTION, Identification
from gym_litmus.measure.knowledge import KnowledgeAdvantage
from gym_litmus.measure.learnability import Learnability
from gym_litmus.measure.realisable import PlantEpisode
from gym_litmus.model.approx import SYMBOLIC_LOCK, ApproxModel, ControlTask
from gym_litmus.model.disturbance import DisturbanceSet
from gym_litmus.model.names import VariableNames, variable_names
from gym_litmus.runtime.seeding import scenario_seed
from gym_litmus.type_aliases import Array

__all__ = [
    "MAX_POINTS",
    "N_TRACES",
    "ClosedLoopTrace",
    "FigureData",
    "TransitionSample",
    "build_figure_data",
]

#: Most transitions kept in :class:`TransitionSample`.
MAX_POINTS = 1000
#: kappa scenarios whose closed loops are replayed, and plant-check episodes kept.
N_TRACES = 3
#: Significant digits kept of sampled values and trajectories: 0.1 % of a value is
#: below what a figure shows, and the JSON is half as long as with full doubles.
DIGITS = 4

#: ``"learnt"`` is found only in reports written before the plant's episodes were kept.
Controller = Literal["nominal", "oracle", "corrected", "true model", "learnt"]
Rows = tuple[tuple[float, ...], ...]


def _significant(a: Array, digits: int = DIGITS) -> Array:
    """``a`` rounded to ``digits`` significant digits (the nearest doubles, so JSON writes them short)."""
    a = np.asarray(a, dtype=float)
    with np.errstate(divide="ignore"):
        exponent = np.where(a == 0, 0, np.floor(np.log10(np.abs(a))))
    k = (digits - 1 - exponent).astype(int)
    up = np.where(k >= 0, 10.0 ** np.abs(k), 1.0)  # multiply then divide by an exact power of ten
    down = np.where(k < 0, 10.0 ** np.abs(k), 1.0)
    return np.round(a * up / down) * down / up


def _rows(a: Array) -> Rows:
    """A 2-D array as a tuple of row tuples, rounded to :data:`DIGITS` significant digits."""
    return tuple(tuple(row) for row in _significant(a).tolist())


@dataclass(frozen=True)
class ClosedLoopTrace:
    """One closed-loop episode: of a kappa scenario (replayed), or of the plant check (as it ran).

    Attributes:
        scenario: The kappa scenario (its seed is kappa's scenario seed of that index),
            or the plant check's episode (the same initial state and env seed for each
            controller).
        controller: In kappa's traces ``"nominal"`` (plans with ``w = 0``) or
            ``"oracle"`` (knows the future ``w``), on the model with the scenario's
            ``w``. In the plant's, on the real env: ``"nominal"`` (plans with the
            model), ``"corrected"`` (with the learnt correction) or ``"true model"``.
        x: The state before each step, ``n_steps`` rows of ``nx`` (fewer where the loop
            was lost or the env ended the episode).
        u: The input applied at each step, a row of ``nu`` per row of ``x``.
        cost: The episode's ``J``.
    """

    scenario: int
    controller: Controller
    x: Rows
    u: Rows
    cost: float


@dataclass(frozen=True)
class TransitionSample:
    """A sample of the recorded transitions (not all of them: see ``n_total``).

    At most :data:`MAX_POINTS` transitions, drawn uniformly without replacement from a
    seed of the check, plus, always, those with the smallest and largest ``w_k`` and
    residual of each component (they set the box W and the axes' range). Rows are in
    recording order.

    Attributes:
        n_total: Transitions recorded; the sample has ``len(rows)`` of them.
        rows: Position of each sampled transition in the recording.
        episode: Its episode.
        step: Its step within the episode.
        z: ``[x_k, u_k]``.
        w: The identified disturbance ``w_k`` (``nw`` values; none for ``nw = 0``).
        r: The residual the learnability test saw (state or output, ``report.learnability.residuals``).
    """

    n_total: int
    rows: tuple[int, ...]
    episode: tuple[int, ...]
    step: tuple[int, ...]
    z: Rows
    w: Rows
    r: Rows

    def __post_init__(self) -> None:
        n = len(self.rows)
        for name in ("episode", "step", "z", "w", "r"):
            if len(getattr(self, name)) != n:
                raise DimensionMismatchError(f"TransitionSample.{name} has {len(getattr(self, name))} rows, not {n}")


@dataclass(frozen=True)
class FigureData:
    """What the figures and the readable report need beyond the report's numbers.

    Small on purpose: the transitions are a sample (:class:`TransitionSample` says of
    how many), the closed loops are :data:`N_TRACES` scenarios, and values are rounded to
    :data:`DIGITS` significant digits.

    Attributes:
        names: Names and units of the states and inputs (:mod:`gym_litmus.model.names`).
        residual_names: Name of each residual component (the states' for state
            residuals, ``y0, y1, ...`` for output residuals).
        disturbance_names: Name of each component of ``w``: the state's where ``w`` is
            additive on that state alone, else ``w0, w1, ...``.
        disturbance_units: Their units (the state's unit, or ``""``).
        dt: The model's time step, seconds.
        u_lb: The task's input lower bounds.
        u_ub: The task's input upper bounds.
        x_lb: The task's state lower bounds, if it has any (None for an infinite one).
        x_ub: The task's state upper bounds, if it has any.
        traces: kappa's replayed closed loops, per scenario nominal and oracle.
        traces_note: Why there are fewer traces than scenarios asked for (a replay that
            failed; empty if none did).
        transitions: The sample of recorded transitions.
        w_tail_low: Per component of ``w``, the 0.1 % quantile of all identified ``w_k``
            (the inner box that ``report.w_concentration.tail_widening`` compares W with).
        w_tail_high: The 99.9 % quantile.
        plant_traces: The plant check's first :data:`N_TRACES` episodes per controller on
            the real env, as they ran (none without a plant check).
    """

    names: VariableNames
    residual_names: tuple[str, ...]
    disturbance_names: tuple[str, ...]
    disturbance_units: tuple[str, ...]
    dt: float
    u_lb: tuple[float, ...]
    u_ub: tuple[float, ...]
    x_lb: tuple[float | None, ...] | None
    x_ub: tuple[float | None, ...] | None
    traces: tuple[ClosedLoopTrace, ...]
    traces_note: str
    transitions: TransitionSample
    w_tail_low: tuple[float, ...]
    w_tail_high: tuple[float, ...]
    plant_traces: tuple[ClosedLoopTrace, ...] = ()

    @property
    def scenarios(self) -> tuple[int, ...]:
        """The replayed scenarios, in order."""
        return tuple(dict.fromkeys(t.scenario for t in self.traces))

    @property
    def plant_episodes(self) -> tuple[int, ...]:
        """The plant check's episodes kept, in order."""
        return tuple(dict.fromkeys(t.scenario for t in self.plant_traces))

    def trace(self, scenario: int, controller: Controller) -> ClosedLoopTrace | None:
        """The trace of ``controller`` in ``scenario``, if it was replayed."""
        return next((t for t in self.traces if t.scenario == scenario and t.controller == controller), None)

    def plant_trace(self, episode: int, controller: Controller) -> ClosedLoopTrace | None:
        """The plant check's episode ``episode`` of ``controller``, if it was kept."""
        return next((t for t in self.plant_traces if t.scenario == episode and t.controller == controller), None)


def _disturbance_names(E: Array | None, nw: int, names: VariableNames) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Each ``w`` component named after the one state it is added to (where ``E`` says so), else ``w0, w1, ...``."""
    out, units = [f"w{j}" for j in range(nw)], [""] * nw
    if E is None or E.shape[1] != nw:
        return tuple(out), tuple(units)
    for j in range(nw):
        rows = np.flatnonzero(E[:, j])
        if len(rows) == 1 and E[rows[0], j] == 1.0 and np.count_nonzero(E[rows[0]]) == 1:
            out[j], units[j] = f"w on {names.states[rows[0]]}", names.state_units[rows[0]]
    return tuple(out), tuple(units)


def _bounds(a: Array | None) -> tuple[float | None, ...] | None:
    """Bounds for JSON: None for none at all, and for each infinite one (JSON has no infinity)."""
    return None if a is None else tuple(float(v) if np.isfinite(v) else None for v in a)


def _steps(episode: np.ndarray) -> np.ndarray:
    """Each row's step within its episode (episodes are contiguous runs of rows)."""
    n = len(episode)
    new = np.r_[True, episode[1:] != episode[:-1]] if n else np.zeros(0, bool)
    starts = np.maximum.accumulate(np.where(new, np.arange(n), 0))
    return np.arange(n) - starts


def _sample_rows(columns: list[Array], n: int, rng: np.random.Generator, max_points: int) -> np.ndarray:
    """Sorted row indices: the extremes of each column of ``columns``, then uniform draws up to ``max_points``."""
    if n <= max_points:
        return np.arange(n)
    keep: set[int] = set()
    for c in columns:
        for j in range(c.shape[1]):
            keep.update((int(np.argmin(c[:, j])), int(np.argmax(c[:, j]))))
    rest = np.setdiff1d(np.arange(n), np.fromiter(keep, int, len(keep)))
    extra = rng.choice(rest, size=max(0, max_points - len(keep)), replace=False)
    return np.sort(np.concatenate([np.fromiter(keep, int, len(keep)), extra]))


def _replay(
    task: ControlTask,
    draws: DisturbanceSet,
    knowledge: KnowledgeAdvantage,
    kappa_seed: np.random.SeedSequence,
    runner: ClosedLoopRunner,
    n_traces: int,
    cost_bound: float,
) -> tuple[list[ClosedLoopTrace], str]:
    """The closed loops of kappa's first scenarios, and why some are missing (empty if none).

    The episodes run together where the MPC's step is C (:meth:`ClosedLoopRunner.traced`,
    the same bits); the ones that call cannot stand for run one by one, in order.
    """
    traces: list[ClosedLoopTrace] = []
    n = min(n_traces, knowledge.n_scenarios)
    scenarios = [sample_scenario(scenario_seed(kappa_seed, i), task, draws) for i in range(n)]
    try:
        if scenarios:
            x0s, ws = np.stack([x0 for x0, _ in scenarios]), np.stack([w for _, w in scenarios])
            together = {oracle: runner.traced(x0s, ws, oracle, cost_bound) for oracle in (False, True)}
        for i, (x0, w) in enumerate(scenarios):
            for name, oracle in (("nominal", False), ("oracle", True)):
                X, U, J = together[oracle][i] or runner.trajectory(x0, w, oracle, None, cost_bound)
                traces.append(ClosedLoopTrace(i, name, _rows(X), _rows(U), J))
    except LitmusError as exc:  # a figure must not cost the report: say what is missing and why
        return traces, f"the replay of the closed loops stopped: {exc}"
    return traces, ""


def build_figure_data(
    model: ApproxModel,
    task: ControlTask,
    draws: DisturbanceSet,
    ident: Identification,
    data: Transitions,
    knowledge: KnowledgeAdvantage,
    learn: Learnability,
    plant_episodes: Sequence[PlantEpisode] = (),
    *,
    kappa_seed: np.random.SeedSequence,
    sample_seed: np.random.SeedSequence,
    solver: SolverName = "compiled",
    jit: bool = False,
    max_points: int = MAX_POINTS,
    n_traces: int = N_TRACES,
    cost_bound: float = NO_BOUND,
    mpc: MPC | None = None,
) -> FigureData:
    """The :class:`FigureData` of a finished check (see the module docstring).

    Args:
        model: The approximate model.
        task: The control task.
        draws: What the kappa loops drew ``w`` from (the box W, or its resampler).
        ident: The identification, with the identified ``w_k`` (``ident.samples``).
        data: The recorded transitions.
        knowledge: kappa's result (how many scenarios ran).
        learn: The learnability result (which residuals it used).
        plant_episodes: The plant check's episodes to keep as they ran (the first
            ``n_traces`` of each controller are kept).
        kappa_seed: kappa's root seed: scenario ``i`` replays from its ``i``-th child.
        sample_seed: Seeds the sample of transitions.
        solver: The stepwise MPC solver (the check's).
        jit: Whether the MPC's QP data runs as compiled C (the check's).
        max_points: Most transitions sampled.
        n_traces: kappa scenarios to replay, and plant episodes to keep.
        cost_bound: A replayed loop whose cost passes it is lost: its trace ends there
            (:mod:`gym_litmus.control.lost`).
        mpc: The nominal MPC to replay with (the check's, built already); ``None`` builds one.

    Returns:
        The figure data. A replay that fails (a solver or non-finite error) does not
        raise: the traces from there on are left out, and ``traces_note`` says why.
    """
    names = variable_names(model)
    with SYMBOLIC_LOCK:
        runner = ClosedLoopRunner(model, task, solver, jit, mpc=mpc)
    fns = runner.fns
    if learn.residuals == "output":
        r = output_residuals(fns, data)
        residual_names = tuple(f"y{i}" for i in range(r.shape[1]))
    else:
        r = state_residuals(fns, data)
        residual_names = names.states
    n = len(data)
    w = ident.samples if ident.samples is not None else np.zeros((n, 0))
    rows = _sample_rows([w, r], n, np.random.default_rng(sample_seed), max_points)
    z = np.hstack([data.x, data.u])
    if w.shape[1]:
        tail_low, tail_high = np.quantile(w, [TAIL_FRACTION, 1 - TAIL_FRACTION], axis=0)
    else:
        tail_low = tail_high = np.zeros(0)
    sample = TransitionSample(
        n_total=n,
        rows=tuple(int(i) for i in rows),
        episode=tuple(int(e) for e in data.episode[rows]),
        step=tuple(int(s) for s in _steps(data.episode)[rows]),
        z=_rows(z[rows]),
        w=_rows(w[rows]),
        r=_rows(r[rows]),
    )
    traces, note = _replay(task, draws, knowledge, kappa_seed, runner, n_traces, cost_bound)
    plant_traces = tuple(
        ClosedLoopTrace(e.episode, e.controller, _rows(e.x), _rows(e.u), float(e.cost))
        for e in plant_episodes
        if e.episode < n_traces
    )
    x_lb, x_ub = task.array("x_lb"), task.array("x_ub")
    w_names, w_units = _disturbance_names(fns.disturbance_matrix, w.shape[1], names)
    return FigureData(
        names=names,
        residual_names=residual_names,
        disturbance_names=w_names,
        disturbance_units=w_units,
        dt=float(model.dt),
        u_lb=tuple(float(v) for v in task.array("u_lb")),
        u_ub=tuple(float(v) for v in task.array("u_ub")),
        x_lb=_bounds(x_lb),
        x_ub=_bounds(x_ub),
        traces=tuple(traces),
        traces_note=note,
        transitions=sample,
        w_tail_low=tuple(float(v) for v in tail_low),
        w_tail_high=tuple(float(v) for v in tail_high),
        plant_traces=plant_traces,
    )
