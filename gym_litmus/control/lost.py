"""When a closed loop counts as lost, and what it then costs.

A closed loop can leave the region its controller's model describes: a learnt
correction extrapolated outside the data, an oracle that plans with a disturbance the
model cannot absorb, a plant that diverges. Left alone it ends in an overflow, and a
check that has worked for minutes ends in a traceback. Every stage therefore runs its
loops under one bound on the episode cost:

- a loop is **lost** when its running cost passes the bound, its state stops being
  finite (an overflow: a cost that is not a number passes every bound), or its MPC finds
  no plan at all from where the loop has gone: a first solve that every solver failed,
  with no earlier plan to fall back on (:class:`~gym_litmus.errors.SolverError`), or
  as many failed solves in a row as the horizon has steps. A failed solve applies the
  previous plan shifted by one step; after a horizon of them that plan has run out (it
  repeats its last input), and the loop runs open: no controller is steering it;
- a lost loop is stopped there, and its cost is the bound. Stage costs are ``>= 0``, so
  a loop whose whole cost passes the bound passes it at some step, whichever way it ran
  (compiled C, CasADi's virtual machine or stepwise): the cost is the same;
- every stage counts its lost loops, per controller, and the report says how many.

The bound is :func:`episode_cost_bound`: ``factor`` times ``n_steps`` times the highest
stage cost of any recorded step. A controller that costs on average ``factor`` times
the worst step the data hold, at every step, is somewhere the data never went; the
default factor (100, ``KappaOptions.lost_cost_factor``) leaves every closed loop that
stays near the data untouched.

An episode on a real env can also end early: the env **terminates** it (MuJoCo's
InvertedPendulum when the pole falls). Summed over the steps it ran, its ``J`` would be
small because the controller failed early, and a controller that drops the pole at once
would look the best. So the episode is costed for all ``n_steps``: the rest of it at its
terminal state, with the last input held (:func:`rest_cost`), as if the plant stayed
where the env left it. A termination at the target costs nearly nothing more; one at a
failure costs what staying there would.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from gym_litmus.errors import InvalidArgumentError, NonFiniteDataError, SolverError
from gym_litmus.model.approx import ControlTask
from gym_litmus.type_aliases import Array

__all__ = ["BLOCK", "NO_BOUND", "episode_cost_bound", "cap_costs", "rest_cost", "RunningCost"]

#: No bound: a non-finite loop raises as before (for direct calls of the loops).
NO_BOUND = math.inf


def episode_cost_bound(task: ControlTask, X: Array, U: Array, factor: float) -> float:
    """``factor * n_steps * max_k l(x_k, u_k)`` over the recorded steps ``X``, ``U``.

    Args:
        task: The control task (its stage cost and episode length).
        X: Recorded states, ``(n, nx)``.
        U: The inputs applied at them, ``(n, nu)``.
        factor: The multiple of the worst recorded step a loop may cost per step.

    Returns:
        The bound; where every recorded step costs 0 (or none was recorded), ``factor *
        n_steps`` in the cost's own units, so that a loop is still bounded.

    Raises:
        InvalidArgumentError: ``factor`` is not a finite number > 1.
    """
    if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 1):
        raise InvalidArgumentError(f"factor must be a finite number > 1, got {factor!r}")
    X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
    worst = 0.0
    if len(X):
        costs = np.asarray(task.stage_cost_function(X.shape[1], U.shape[1]).map(len(X))(X.T, U.T)).ravel()
        finite = costs[np.isfinite(costs)]
        worst = float(finite.max()) if len(finite) else 0.0
    return float(factor) * task.n_steps * (worst if worst > 0 else 1.0)


def rest_cost(
    stage_cost: Callable[[Array, Array], object],
    obs: object,
    u: Array,
    n_rest: int,
    to_state: Callable[[object], Array] = np.asarray,
) -> float:
    """What an episode the env terminated costs for its ``n_rest`` steps left: ``n_rest * l(x, u)``.

    Args:
        stage_cost: ``l(x, u)``, a CasADi function of one state and input.
        obs: What the env returned with the termination (after the last step).
        u: The last input applied.
        n_rest: Steps of the task's episode left (``n_steps`` minus the steps run).
        to_state: Maps ``obs`` to the model state ``x`` (the state is the observation by
            default); one that refuses a non-finite state (:class:`NonFiniteDataError`,
            as a :class:`~gym_litmus.data.wrapper.LitmusWrapper`'s does) counts as one.

    Returns:
        The cost; ``inf`` where the terminal state or its stage cost is not finite (the
        episode is then lost, as a loop whose state overflows is). MuJoCo's
        InvertedPendulum terminates where its state stops being finite.
    """
    if n_rest <= 0:
        return 0.0
    try:
        x = np.asarray(to_state(obs), dtype=float).ravel()
    except NonFiniteDataError:
        return math.inf
    if not np.isfinite(x).all():
        return math.inf
    step = float(np.asarray(stage_cost(x, np.asarray(u, dtype=float).ravel())).ravel()[0])
    return n_rest * step if math.isfinite(step) else math.inf


def cap_costs(J: Array, bound: float) -> tuple[Array, Array]:
    """Episode costs ``J`` with the lost ones set to ``bound``, and which were lost.

    A cost that is not finite, or passes ``bound``, is lost; with ``bound = inf`` only
    non-finite ones are, and they stay non-finite (the caller raises).
    """
    J = np.asarray(J, dtype=float)
    lost = ~np.isfinite(J) | (J > bound)
    return np.where(lost & math.isfinite(bound), bound, J), lost


#: Steps a loop runs between two looks at its cost: the looks are one mapped call over
#: every lane's buffered steps (a call per step and lane cost the plant check a quarter
#: of a second on the cart pole).
BLOCK = 16


class RunningCost:
    """The costs of stepwise closed loops (lanes) so far, and which of them are lost.

    The cost is added up a block of steps at a time, so a loop is found lost up to
    ``block - 1`` steps after its cost passed the bound; its cost is the bound either way.

    Args:
        stage_cost: ``l(x, u)`` as a CasADi function of one state and input.
        bound: The episode's bound (:func:`episode_cost_bound`); ``inf`` for none.
        n_lanes: Loops run side by side (the plant check's episodes in lockstep).
        block: Steps per look at the cost.
        horizon: Failed solves in a row after which a lane is lost (:meth:`solve_lost`);
            ``None``: never for that reason.

    Attributes:
        lost: Per lane, whether its loop is lost.
    """

    def __init__(  # noqa: ANN001
        self, stage_cost, bound: float, n_lanes: int = 1, block: int = BLOCK, horizon: int | None = None
    ) -> None:
        self._l, self.bound = stage_cost, float(bound)
        self._horizon = horizon
        self._failed_in_a_row = np.zeros(n_lanes, dtype=int)
        self._rows = int(block) * int(n_lanes)  # buffered steps of all lanes per look
        self._x: list[Array] = []
        self._u: list[Array] = []
        self._lane: list[int] = []
        self.total = np.zeros(n_lanes)
        self.lost = np.zeros(n_lanes, dtype=bool)

    @property
    def bounded(self) -> bool:
        """Whether there is a bound (without one, a diverging loop raises)."""
        return math.isfinite(self.bound)

    def solve(self, solve: Callable[[], Array], lane: int = 0) -> Array | None:
        """``solve()``, or None, marking the lane lost, where the MPC found no plan (:class:`SolverError`).

        Without a bound the error propagates.
        """
        try:
            return solve()
        except SolverError as exc:
            self.fail(exc, lane)
            return None

    def fail(self, error: BaseException, lane: int = 0) -> None:
        """The MPC raised ``error``: the lane is lost if it found no plan and there is a bound, else it raises."""
        if not (isinstance(error, SolverError) and self.bounded):
            raise error
        self.lost[lane] = True

    def solve_lost(self, failed: bool, lane: int = 0) -> bool:
        """Record whether the lane's last solve failed; True once it has failed a horizon of them in a row (lost).

        Only with a bound and a horizon: without them a failing MPC goes on applying its
        shifted plan, as before.
        """
        self._failed_in_a_row[lane] = self._failed_in_a_row[lane] + 1 if failed else 0
        if self.bounded and self._horizon is not None and self._failed_in_a_row[lane] >= self._horizon:
            self.lost[lane] = True
        return bool(self.lost[lane])

    def state_lost(self, x: Array, lane: int = 0) -> bool:
        """Whether the lane's state ``x`` has stopped being finite (an overflow); marks the lane lost."""
        if self.bounded and not np.isfinite(x).all():
            self.lost[lane] = True
        return bool(self.lost[lane])

    def add(self, x: Array, u: Array, lane: int = 0) -> bool:
        """Add the lane's step ``(x, u)``; True once its running cost is seen past the bound (it is lost)."""
        if self.bounded:
            self._x.append(x)
            self._u.append(u)
            self._lane.append(lane)
            if len(self._x) >= self._rows:
                self._look()
        return bool(self.lost[lane])

    def _look(self) -> None:
        costs = np.asarray(self._l.map(len(self._x))(np.array(self._x).T, np.array(self._u).T)).ravel()
        np.add.at(self.total, self._lane, np.where(np.isfinite(costs), costs, np.inf))
        self.lost |= ~(self.total <= self.bound)
        self._x, self._u, self._lane = [], [], []

    def capped(self, J: float, lane: int = 0) -> float:
        """The lane's episode cost from its whole cost ``J``: ``bound`` (and lost) once past it, else ``J``."""
        if self.bounded and not J <= self.bound:
            self.lost[lane] = True
        return self.bound if self.lost[lane] else J
