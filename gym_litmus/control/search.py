"""An MPC that also starts each solve from a plan found by sampling, for models its solver cannot cross.

The MPC's SQP is a local method warm-started from its last plan. Where the model is
flat in the input around that plan (a deadzone: inside it a small input has no effect),
its linearisation sees no use in pushing, and the plan never leaves the flat region,
even where pushing through it pays: the MPC fails on the very model it plans with.

:class:`SearchingMPC` adds a second start to every solve. A cross-entropy search over
input sequences, single-shooting rollouts of the same model and cost, begins around the
shifted last plan and keeps the best sequence found; the MPC's own step is then solved
from there too, in the same batched call as the solve from the usual warm start, and the
plan whose rollout costs less on the model is applied. The search and the choice use the
model alone, never the plant, and the choice is by the MPC's own objective, so the
controller is never worse than the MPC by its own measure: it is one controller, not the
better of two chosen on the plant's outcomes.

The search's perturbations are drawn once, from the seed, and reused at every step and
in every lane, so each lane's plan depends only on its state and its last plan: the same
episodes give the same inputs whether they run in lockstep or one after another.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import casadi as ca
import numpy as np

from gym_litmus.control.jit import compile_in_background
from gym_litmus.control.mpc import MPC, BatchSolve, SolverStats
from gym_litmus.errors import InvalidArgumentError
from gym_litmus.model.fastcall import SwitchingCall
from gym_litmus.type_aliases import Array

__all__ = ["SearchingMPC", "SEARCH_SAMPLES", "SEARCH_ROUNDS", "SEARCH_ELITE"]

#: Input sequences sampled per round of the search, per lane.
SEARCH_SAMPLES = 128
#: Rounds of the cross-entropy search per solve (each refits the sampling distribution to its elite).
SEARCH_ROUNDS = 3
#: Sequences of lowest cost a round refits to.
SEARCH_ELITE = 16


class SearchingMPC:
    """``mpc`` with a second start per solve from a cross-entropy search on its own model.

    It offers :meth:`reset`, :meth:`solve_batch` and :meth:`stats` as :class:`MPC` does, so
    the plant check's episodes run it unchanged. Each step costs one of ``mpc``'s solves,
    :data:`SEARCH_ROUNDS` mapped rollouts of :data:`SEARCH_SAMPLES` sequences per lane and,
    where the search found a cheaper sequence, a second solve (counted in ``mpc``'s stats).

    Args:
        mpc: The MPC (its model, task and solver). The loops' warm starts are its slots;
            the searched starts use the slots above the highest a batch names, and are
            dropped after each step.
        spread: Standard deviation of the first round's perturbation of each input, shape
            ``(nu,)``: the inputs' scale (the recorded inputs' standard deviation, say).
        seed: Seeds the perturbations, drawn once.
    """

    def __init__(self, mpc: MPC, spread: Array, seed: np.random.SeedSequence) -> None:
        fns, task = mpc.fns, mpc.task
        nx, nu, N = fns.nx, fns.nu, mpc.horizon
        spread = np.asarray(spread, dtype=float).ravel()
        if spread.shape != (nu,) or not (np.isfinite(spread).all() and (spread > 0).all()):
            raise InvalidArgumentError(f"spread must be {nu} positive finite numbers, got {spread.tolist()}")
        self.mpc, self.nx, self.nu, self.N = mpc, nx, nu, N
        self.lb, self.ub = task.array("u_lb"), task.array("u_ub")
        self.spread = np.tile(spread, N)
        rng = np.random.default_rng(seed)
        self._noise = rng.standard_normal((SEARCH_ROUNDS, N * nu, SEARCH_SAMPLES))
        self._noise[:, :, 0] = 0.0  # the round's mean itself stays a candidate
        self._theta = np.asarray(getattr(mpc.model, "shared_values", ()), dtype=float)
        rollout = _rollout_function(mpc)
        # C once compiled (in the background; the virtual machine until then, with the same results)
        self._rollout = SwitchingCall(rollout, compile_in_background(rollout) if mpc.jit else None)
        self._plans: dict[int, Array] = {}

    def reset(self, slot: int | None = None) -> None:
        """Forget the warm starts and last plans (of one ``slot``, or of all)."""
        self.mpc.reset(slot)
        if slot is None:
            self._plans.clear()
        else:
            self._plans.pop(slot, None)

    def mark(self) -> tuple[int, ...]:
        """The MPC's :meth:`~gym_litmus.control.mpc.MPC.mark`."""
        return self.mpc.mark()

    def stats(self, since: tuple[int, ...] | None = None) -> SolverStats:
        """The MPC's counts (since a :meth:`mark`): one solve per step, two where the search won."""
        return self.mpc.stats(since)

    def _costs(self, X: Array, U: Array) -> tuple[Array, Array]:
        """Rollout cost and state-bound violation of plans ``U`` (columns) from states ``X`` (columns)."""
        n = X.shape[1]
        theta = np.repeat(self._theta[:, None], n, axis=1)
        J, v = cast(list[Array], self._rollout.mapped(n)(X.T, U.T, theta.T))
        bad = ~(np.isfinite(J) & np.isfinite(v))
        return np.where(bad, np.inf, J), np.where(bad, np.inf, v)

    def _search(self, X: Array, means: Array) -> tuple[Array, Array]:
        """The best sequence per lane and its ``(violation, cost)``, the search starting at the rows of ``means``.

        Sequences rank by their state-bound violation, then by cost. Each round's first
        sample is its mean, so the best is never worse than ``means`` itself.
        """
        B, S = len(X), SEARCH_SAMPLES
        lb, ub = np.tile(self.lb, self.N), np.tile(self.ub, self.N)
        Xc = np.repeat(X.T, S, axis=1)  # lane b's samples are columns b*S .. (b+1)*S - 1
        mean, sd = means.T.copy(), np.repeat(self.spread[:, None], B, axis=1)
        best, best_key = means.copy(), np.full((B, 2), np.inf)
        for r in range(SEARCH_ROUNDS):
            samples = mean[:, :, None] + sd[:, :, None] * self._noise[r][:, None, :]  # (N nu, B, S)
            samples = np.clip(samples, lb[:, None, None], ub[:, None, None])
            J, v = self._costs(Xc, samples.reshape(len(lb), B * S))
            J, v = J.reshape(B, S), v.reshape(B, S)
            for b in range(B):
                order = np.lexsort((J[b], v[b]))
                top = order[0]
                if (v[b, top], J[b, top]) < tuple(best_key[b]):
                    best[b], best_key[b] = samples[:, b, top], (v[b, top], J[b, top])
                elite = samples[:, b, order[:SEARCH_ELITE]]
                mean[:, b], sd[:, b] = elite.mean(axis=1), elite.std(axis=1) + 1e-3 * self.spread
        return best, best_key

    def _solved_plans(self, X: Array, solved: BatchSolve, slots: list[int]) -> tuple[Array, Array]:
        """Each lane's solved plan (rows; NaN where none: an error or a failed solve), and its ``(violation, cost)``."""
        nu, B = self.nu, len(slots)
        nexts = [self.mpc.planned_inputs(s) for s in slots]  # each plan shifted by a step
        keys = np.full((B, 2), np.inf)
        plans = np.full((B, self.N * nu), np.nan)
        ok = [j for j in range(B) if solved.errors[j] is None and not solved.n_failed[j] and nexts[j] is not None]
        for j in ok:  # the first input, then the rest of the plan
            plans[j] = np.concatenate([solved.u[j], cast(Array, nexts[j])[:-nu]])
        if ok:
            J, v = self._costs(X[ok].T, plans[ok].T)
            keys[ok, 0], keys[ok, 1] = v, J
        return plans, keys

    def solve_batch(
        self,
        states: Array,
        slots: Sequence[int] | None = None,
        w: Array | None = None,
        *,
        threads: int = 1,
        raise_errors: bool = True,
    ) -> BatchSolve:
        """As :meth:`MPC.solve_batch` (nominal plans only: ``w`` must be ``None``).

        The MPC solves from its warm starts; the search starts at each lane's solved plan
        (or, where the solve gave none, at its last plan); where it finds a sequence that
        ranks before that plan, the MPC solves again from it, and the plan that ranks
        first is applied and goes on as the lane's warm start. Where the search finds
        nothing better (a smooth model near its optimum: nearly always), the step is the
        MPC's own.
        """
        if w is not None:
            raise InvalidArgumentError("SearchingMPC plans nominally: w must be None")
        X = np.asarray(states, dtype=float)
        B, nu, N = len(X), self.nu, self.N
        lanes = list(range(B)) if slots is None else [int(s) for s in slots]
        out = self.mpc.solve_batch(X, lanes, threads=threads, raise_errors=False)
        plans, keys = self._solved_plans(X, out, lanes)
        start = np.clip(np.zeros(N * nu), np.tile(self.lb, N), np.tile(self.ub, N))
        means = np.array(
            [plans[b] if np.isfinite(keys[b, 1]) else self._plans.get(s, start) for b, s in enumerate(lanes)]
        )
        found, found_keys = self._search(X, means)
        better = [b for b in range(B) if tuple(found_keys[b]) < tuple(keys[b])]
        if better:
            spare = max(lanes) + 1  # slots no loop of this batch uses
            searched = [spare + i for i in range(len(better))]
            for s, b in zip(searched, better, strict=True):
                self.mpc.start_from(s, X[b], found[b])
            again = self.mpc.solve_batch(X[better], searched, threads=threads, raise_errors=False)
            _, again_keys = self._solved_plans(X[better], again, searched)
            for i, (s, b) in enumerate(zip(searched, better, strict=True)):
                out.n_retried[b] += again.n_retried[i]
                out.n_general_qp[b] += again.n_general_qp[i]
                out.seconds[b] += again.seconds[i]
                if tuple(again_keys[i]) < tuple(keys[b]):  # the searched start's plan ranks first: applied
                    out.u[b], out.errors[b], out.n_failed[b] = again.u[i], None, 0
                    self.mpc.copy_slot(s, lanes[b])  # and goes on as this loop's warm start
                self.mpc.reset(s)
        for s in lanes:  # where the next solve gives no plan, the search starts at this one
            nxt = self.mpc.planned_inputs(s)
            if nxt is not None:
                self._plans[s] = nxt
        if raise_errors:
            for error in out.errors:
                if error is not None:
                    raise error
        return out


def _rollout_function(mpc: MPC) -> ca.Function:
    """``(x0, U, theta) -> (J, violation)``: a plan's single-shooting cost on the MPC's model and task.

    ``J`` is the MPC's objective (stage costs and the terminal cost) for the states the
    inputs ``U`` reach from ``x0`` with ``w = 0`` (``theta``: the model's shared
    parameters); ``violation`` sums how far those states leave the task's state bounds.
    One model step is a Function called ``N`` times, so the code holds the model once.
    """
    fns, task, N = mpc.fns, mpc.task, mpc.horizon
    nx, nu = fns.nx, fns.nu
    n_theta = len(np.asarray(getattr(mpc.model, "shared_values", ())))
    x, u, theta = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("theta", n_theta)
    x_next = fns.f(x, u, ca.vertcat(ca.DM.zeros(fns.nw - n_theta), theta))
    x_lb, x_ub = task.array("x_lb"), task.array("x_ub")
    violation = ca.SX(0)
    if x_lb is not None:
        violation += ca.sum1(ca.fmax(ca.DM(x_lb) - x_next, 0))
    if x_ub is not None:
        violation += ca.sum1(ca.fmax(x_next - ca.DM(x_ub), 0))
    step = ca.Function("search_step", [x, u, theta], [x_next, task.stage_cost(x, u), violation])
    terminal = ca.Function("search_terminal", [x], [task.terminal_cost(x) if task.terminal_cost is not None else 0])
    X0, U, TH = ca.MX.sym("x0", nx), ca.MX.sym("U", nu * N), ca.MX.sym("theta", n_theta)
    xk, J, V = X0, 0, 0
    for k in range(N):
        xk, stage, v = step(xk, U[k * nu : (k + 1) * nu], TH)
        J, V = J + stage, V + v
    return ca.Function("search_rollout", [X0, U, TH], [J + terminal(xk), V])
