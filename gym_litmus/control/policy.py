"""``MPCPolicy``: an MPC as a policy with SB3's ``predict``, for evaluation and deployment.

:meth:`gym_litmus.report.litmus_report.LitmusReport.policy` builds one from a report: the
nominal MPC (plans with the model) or the corrected one (plans with the model plus the
learnt correction, as the plant check did). It acts as
``stable_baselines3.common.evaluation.evaluate_policy`` expects of a model: ``predict(
observation, state=None, episode_start=None, deterministic=True) -> (action, state)``,
for one observation or a ``VecEnv``'s batch, one warm start per env index.

Each step maps every observation to its model state with the ``state_fn`` the check
used (the MPC's own :meth:`~gym_litmus.control.mpc.MPC.predict` rule tells a batch from
one observation), solves every env's MPC in one batched call
(:meth:`~gym_litmus.control.mpc.MPC.solve_batch`: lane for lane the arithmetic of a
solve one at a time) and applies the plant check's last step: the input clipped to the
task's bounds, in the action space's dtype. So the corrected policy on the plant check's
initial states gives the plant check's episodes.

Cost: one MPC solve per env and step (``policy.stats().median_solve_ms`` is its median).
Measured on the constant-bias cart pole (horizon 20, a 2-core machine shared with other
work), the median ``predict`` of one observation took 0.07 ms as compiled C and 0.23 ms
on CasADi's virtual machine, the nominal and the corrected MPC alike; a batch of 8 envs
0.037 ms per env as C, 0.21 ms on the VM. The corrected MPC's C code is compiled once
per model and kind of fit, after the first check (until then it runs on the VM).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from gym_litmus.control.mpc import MPC, SolverStats
from gym_litmus.control.search import SearchingMPC
from gym_litmus.errors import InvalidArgumentError, InvalidTypeError

__all__ = ["MPCPolicy", "PolicyKind"]

#: Which MPC a report's policy is: planning with the model, or with the model plus the learnt correction.
PolicyKind = Literal["corrected", "nominal"]


class MPCPolicy:
    """An MPC with SB3's ``predict`` interface (a ``PolicyPredictor``).

    Args:
        mpc: The MPC; its ``state_fn`` and ``observation_space`` map observations to
            model states (:class:`~gym_litmus.control.mpc.MPC`).
        kind: What it plans with, a label for the reader (a report's are ``"corrected"``
            and ``"nominal"``; e.g. ``"true model"`` for an MPC with the plant's own model).
        action_dtype: The dtype of the actions it returns (the env's action space's;
            SB3's float32 by default).
        search: Where given, a :class:`~gym_litmus.control.search.SearchingMPC` around
            ``mpc`` that every solve goes through (a report's policy where its plant check
            had to search: ``report.plant_searched``).

    Attributes:
        mpc: The MPC.
        kind: The label.
    """

    def __init__(self, mpc: MPC, kind: str, action_dtype: Any = np.float32, search: SearchingMPC | None = None) -> None:
        if not isinstance(mpc, MPC):
            raise InvalidTypeError(f"mpc must be an MPC, got {type(mpc).__name__}")
        if search is not None and (not isinstance(search, SearchingMPC) or search.mpc is not mpc):
            raise InvalidArgumentError("search must be a SearchingMPC around this policy's mpc")
        self.search = search
        if not isinstance(kind, str) or not kind:
            raise InvalidArgumentError(f"kind must be a non-empty str, got {kind!r}")
        self.mpc, self.kind = mpc, kind
        self.action_dtype = np.dtype(action_dtype)
        self._lb, self._ub = mpc.task.array("u_lb"), mpc.task.array("u_ub")

    def __repr__(self) -> str:
        searching = ", searching" if self.search is not None else ""
        return f"MPCPolicy(kind={self.kind!r}, horizon={self.mpc.horizon}, solver={self.mpc.solver_name!r}{searching})"

    def reset(self) -> None:
        """Forget every env's warm start (the next step of each is a cold start)."""
        (self.mpc if self.search is None else self.search).reset()

    def stats(self) -> SolverStats:
        """The MPC's solve counts and median solve time so far."""
        return self.mpc.stats()

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``PolicyPredictor.predict``: the MPC's action for one observation or a batch.

        Args:
            observation: One observation, or a batch with a leading env axis (a Dict
                observation as a dict of batched arrays, as SB3's VecEnvs give).
            state: Passed through (an MPC keeps its warm starts itself, one per env index).
            episode_start: Per env, whether its episode just started: its warm start is
                dropped. ``None`` keeps every warm start.
            deterministic: Ignored: the MPC is deterministic.

        Returns:
            ``(actions, state)``: the actions ``(nu,)`` for one observation or
            ``(n_envs, nu)`` for a batch, clipped to the task's input bounds.

        Raises:
            InvalidArgumentError: ``state_fn`` raised on an observation, or ``episode_start``
                does not have one entry per env.
            DimensionMismatchError: An observation's model state has the wrong size.
        """
        states, batched = self.mpc._states_of(observation)
        batch = states.reshape(1, -1) if not batched else states
        n = batch.shape[0]
        if episode_start is not None:
            starts = np.asarray(episode_start).reshape(-1)
            if starts.shape != (n,):
                raise InvalidArgumentError(
                    f"episode_start must have one entry per env ({n}), got shape {np.shape(episode_start)}"
                )
            for i in np.flatnonzero(starts):
                (self.mpc if self.search is None else self.search).reset(int(i))
        if self.search is not None:  # the plant check's call: every env in one batch
            u = self.search.solve_batch(batch, slots=list(range(n))).u
        elif n == 1:  # one env: a plain solve (solve_batch's lane 0 is the same arithmetic)
            u = self.mpc.solve(batch[0], slot=0)[None, :]
        else:
            u = self.mpc.solve_batch(batch, slots=list(range(n))).u
        actions = np.clip(u, self._lb, self._ub).astype(self.action_dtype)
        return (actions if batched else actions[0]), state
