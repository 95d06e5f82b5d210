"""Sanity checks on what a check measured: data outside X0, an outlier-set W, kappa loops off the plant.

Each finding is a warning in words (also issued as a
:class:`~gym_litmus.errors.LitmusWarning` by :func:`gym_litmus.check`), never a silent
change of the result: the user decides what to do with a doubtful verdict.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from gym_litmus.data.collect import CollectionSummary
from gym_litmus.data.reset import observation_dtype, state_tolerance
from gym_litmus.data.trajectory import Trajectory
from gym_litmus.measure.identify import Identification
from gym_litmus.model.approx import ControlTask
from gym_litmus.runtime.wording import counted

__all__ = ["Sanity", "assess_sanity", "WIDENING_LIMIT", "COST_RATIO_LIMIT", "DISTRUST_RATIO"]

#: A W component whose box the 0.1 % most extreme transitions widen by more than this
#: factor is reported as set by outliers (uniform noise: 1.0, Gaussian on 1e4 samples: 1.3).
WIDENING_LIMIT = 2.0
#: Per-step cost of the kappa loops' nominal MPC over the plant's, beyond which the kappa
#: loops are reported as not representing the plant. Below 1/limit is reported only for
#: noise-free collection: exploration noise raises the plant's cost, not the loops'.
COST_RATIO_LIMIT = 10.0
#: Against the plant check's noise-free nominal cost the loops must agree within this factor.
PLANT_RATIO_LIMIT = 2.0
#: Beyond this factor from the plant check's noise-free nominal cost (either way), or with
#: most of their nominal loops lost, the kappa loops do not represent the plant: the
#: verdict follows the gains measured on the plant alone (``Sanity.loops_distrusted``).
DISTRUST_RATIO = COST_RATIO_LIMIT


@dataclass(frozen=True)
class Sanity:
    """Sanity figures of one check.

    Attributes:
        n_initial_outside_x0: Used trajectories whose first state lies outside X0.
        max_distance_outside_x0: Largest distance (inf-norm) of such a first state from X0.
        plant_cost_per_step: Mean stage cost per step of the nominal MPC (plus
            exploration noise) on the real env, over the episodes this check collected
            with it; ``None`` when it collected none.
        model_cost_per_step: Mean stage cost per step of the kappa loops' nominal MPC
            on the model with disturbances drawn from W.
        warnings: Every doubt, in words.
        checked_cost_per_step: Mean stage cost per step of the nominal MPC on the real
            env in the plant check (no exploration noise), ``None`` without one.
        loops_distrusted: The kappa loops do not represent the plant: with the plant
            check, their nominal MPC's cost per step is more than :data:`DISTRUST_RATIO`
            times off the plant check's (either way), or more than half of their nominal
            loops were lost. The verdict then follows the gains measured on the plant
            alone, and the paper's kappa is reported as not meaningful here.
    """

    n_initial_outside_x0: int
    max_distance_outside_x0: float
    plant_cost_per_step: float | None
    model_cost_per_step: float
    warnings: tuple[str, ...]
    checked_cost_per_step: float | None = None
    loops_distrusted: bool = False

    @property
    def loops_ratio(self) -> float | None:
        """The kappa loops' nominal cost per step over the plant's: against the plant check's
        where there is one (noise-free, the same X0), else against the collection's."""
        ref = self.checked_cost_per_step if self.checked_cost_per_step is not None else self.plant_cost_per_step
        if ref is None or ref <= 0 or self.model_cost_per_step <= 0:
            return None
        return self.model_cost_per_step / ref

    @property
    def cost_ratio(self) -> float | None:
        """``model_cost_per_step / plant_cost_per_step`` (``None`` without plant data)."""
        if self.plant_cost_per_step is None or self.plant_cost_per_step <= 0:
            return None
        return self.model_cost_per_step / self.plant_cost_per_step


def _name(names: Sequence[str], j: int) -> str:
    """What to call state ``j``: its name in ``names``, else ``x<j>``."""
    return names[j] if j < len(names) else f"x{j}"


def _outside_x0(trajectories: Sequence[Trajectory], task: ControlTask, dtype: np.dtype[Any]) -> tuple[int, float]:
    lb, ub = task.array("x0_lb"), task.array("x0_ub")
    n, worst = 0, 0.0
    for t in trajectories:
        x0 = t.states[0]
        dist = float(np.max(np.maximum(lb - x0, x0 - ub).clip(min=0.0)))
        if dist > state_tolerance(x0, dtype):
            n, worst = n + 1, max(worst, dist)
    return n, worst


def _plant_cost_per_step(trajectories: Sequence[Trajectory], task: ControlTask) -> float | None:
    steps = [t for t in trajectories if len(t) > 0]
    if not steps:
        return None
    X = np.concatenate([t.states[:-1] for t in steps])
    U = np.concatenate([t.actions for t in steps])
    cost = task.stage_cost_function(X.shape[1], U.shape[1]).map(len(X))
    return float(np.mean(np.asarray(cost(X.T, U.T))))


def assess_sanity(
    used: Sequence[Trajectory],
    collected_by_mpc: Sequence[Trajectory],
    task: ControlTask,
    ident: Identification,
    nominal_cost: float,
    summary: CollectionSummary,
    env: gym.Env[Any, Any],
    exploration_noise: float = 0.0,
    *,
    plant_cost_per_step: float | None = None,
    n_terminated: int = 0,
    lag1: Sequence[float] = (),
    measurement_noise: Sequence[bool] = (),
    n_lost_nominal: int = 0,
    n_scenarios: int = 0,
    cost_bound: float | None = None,
    lost_cost_factor: float = 100.0,
    state_names: Sequence[str] = (),
) -> Sanity:
    """Compute the sanity figures and their warnings.

    Args:
        used: The trajectories the check used.
        collected_by_mpc: Those of them that this check collected with the nominal MPC.
        task: The control task (X0, the stage cost, the episode length).
        ident: The identification (its box concentration).
        nominal_cost: Mean J of the kappa loops' nominal MPC.
        summary: What collection did (how initial states were set).
        env: The env (inside the wrapper), for the precision of its observations.
        exploration_noise: The collection's noise; with noise the plant's cost is an
            upper figure, so only loops far costlier than the plant are reported.
        plant_cost_per_step: The plant check's noise-free nominal cost per step; the
            kappa loops must match it within :data:`PLANT_RATIO_LIMIT`.
        n_terminated: Plant-check episodes the env ended early.
        lag1: Per state, the lag-1 autocorrelation of what the residual fit leaves
            (:func:`gym_litmus.fit.correction.lag1_autocorrelation`).
        measurement_noise: Per state, whether the fit judged it measured with noise
            (:attr:`gym_litmus.fit.correction.ResidualFit.measurement_noise`).
        n_lost_nominal: kappa's nominal loops that were lost (:mod:`gym_litmus.control.lost`).
        n_scenarios: kappa's scenarios.
        cost_bound: The bound they passed.
        lost_cost_factor: The factor the bound was made with.
        state_names: What the warnings call each state (the model's ``state_names``);
            ``x0, x1, ...`` where empty.
    """
    doubts: list[str] = []
    n_out, dist = _outside_x0(used, task, observation_dtype(env))
    if n_out:
        how = (
            f"the env could not be started in X0 (reset method {summary.reset_method!r}); pass reset_fn(env, x0)"
            if summary.reset_method == "none"
            else "recorded episodes started there"
        )
        doubts.append(
            f"{n_out} of {counted(len(used), 'trajectory', 'trajectories')} {'starts' if n_out == 1 else 'start'} "
            f"outside X0 (up to {dist:.3g} from it), where the kappa "
            f"loops never start: {how}"
        )
    conc = ident.concentration
    if conc is not None and ident.quantile == 0:  # a quantile box has trimmed the outliers already
        for j, widening in enumerate(conc.tail_widening):
            if widening > WIDENING_LIMIT:
                doubts.append(
                    f"W on w{j} = [{ident.W.lower[j]:.4g}, {ident.W.upper[j]:.4g}] is set by a few transitions: the "
                    f"0.1 % most extreme widen it {widening:.3g}-fold ({conc.n_at_lower[j]} at the lower bound, "
                    f"{conc.n_at_upper[j]} at the upper); the kappa loops draw from all of it at every step. "
                    "Look at those transitions (contacts, saturation, resets), or try w_quantile=0.001"
                )
    plant = _plant_cost_per_step(collected_by_mpc, task)
    model = float(nominal_cost) / task.n_steps
    distrusted = False
    # One warning for one cause, with one ratio: against the plant check's noise-free cost
    # where there is one (the same MPC from the same X0; only the disturbance differs), else
    # against the collection's, which its exploration noise raises.
    if plant_cost_per_step is not None and plant_cost_per_step > 0 and model > 0:
        ratio = model / plant_cost_per_step
        distrusted = not (1 / DISTRUST_RATIO <= ratio <= DISTRUST_RATIO)
        if not (1 / PLANT_RATIO_LIMIT <= ratio <= PLANT_RATIO_LIMIT):
            culprit = ""
            if conc is not None and conc.std and ratio > 1:
                spread = [
                    (hi - lo) / s if s > 0 else 0.0
                    for lo, hi, s in zip(ident.W.lower, ident.W.upper, conc.std, strict=True)
                ]
                j = int(np.argmax(spread))
                culprit = (
                    f"; the widest part of W against the data is w{j}, a box {spread[j]:.3g} standard deviations "
                    "of its measured values wide, drawn uniformly at every step"
                )
            doubts.append(
                f"the kappa loops' nominal MPC costs {model:.4g} per step on the model, {ratio:.3g}x the "
                f"{plant_cost_per_step:.4g} it costs on the real env from the same X0 (plant check){culprit}: "
                "the paper's kappa prices disturbances the plant does not have (or lacks ones it has)"
                + ("; the verdict follows the gains measured on the real env alone" if distrusted else "")
            )
    elif plant is not None and plant > 0 and model > 0:
        ratio = model / plant
        too_low = ratio < 1 / COST_RATIO_LIMIT and exploration_noise == 0
        if ratio > COST_RATIO_LIMIT or too_low:
            doubts.append(
                f"the kappa loops' nominal MPC costs {model:.4g} per step on the model with w drawn from W, but "
                f"{plant:.4g} per step on the real env ({ratio:.3g}x): the sampled disturbances do not represent the "
                "plant, so kappa may not either (an outlier-set W, or uncertainty that is not i.i.d. noise)"
            )
    if n_lost_nominal:
        doubts.append(
            f"{counted(n_lost_nominal, 'nominal kappa loop')} of {n_scenarios} left the region the data describe "
            f"(cost past {cost_bound:.4g}, {lost_cost_factor:g}x the costliest recorded step per step, or a "
            "horizon of failed MPC solves in a row) and "
            f"{'was' if n_lost_nominal == 1 else 'were'} stopped there, costed at that bound"
        )
        if plant_cost_per_step is not None and 2 * n_lost_nominal > n_scenarios:
            distrusted = True
    noisy = [j for j, flagged in enumerate(measurement_noise) if flagged]
    if noisy:
        doubts.append(
            "the residuals of "
            + ", ".join(f"{_name(state_names, j)} (lag-1 autocorrelation {lag1[j]:.2f})" for j in noisy)
            + " have the signature of measurement noise (-0.5; process noise gives 0): their learnt correction "
            "is dropped and only their process part is drawn in the kappa_irreducible loops; the paper's kappa "
            "still treats all of it as process noise"
        )
    if n_terminated:
        doubts.append(
            f"{counted(n_terminated, 'plant-check episode')} ended early (terminated): each is costed for the "
            "task's whole episode, the steps it did not run at the state the env ended it in (the last input held), "
            "so that failing early is not cheap (an end at the task's target adds little)"
        )
    return Sanity(n_out, dist, plant, model, tuple(doubts), plant_cost_per_step, distrusted)
