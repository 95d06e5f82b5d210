"""Collection in lockstep against one episode after another, side by side in one run (read the ratio).

    python benchmarks/bench_collection.py

Records 50 episodes x 200 steps of the cart pole (``gym_litmus/CartPole-v0``, nominal MPC
plus exploration noise, the compiled SQP step) with ``collect_trajectories`` three times per
repeat: as before (sequential, the cart pole stepping through ``ModelEnv.step``),
``lockstep=False`` and ``lockstep=True``, and reports the best time of each: the machine is
shared, so the three are measured under the same load. The recordings of all three are
checked equal, bit for bit. A last row is the part of lockstep's time spent
inside ``MPC.solve_batch`` (the SQP step's arithmetic, the same per lane as a single
solve's): the floor that batching the Python around it cannot lower. It reports and never
fails on a time.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np

import gym_litmus  # noqa: F401  (registers the envs)
from gym_litmus import LitmusWrapper
from gym_litmus.control.mpc import MPC
from gym_litmus.data.collect import collect_trajectories
from gym_litmus.data.trajectory import Trajectory
from gym_litmus_envs._base import ModelEnv
from gym_litmus_envs.cartpole import CartPoleEnv

__all__ = ["run"]

N_EPISODES = 50
ENV_ID = "gym_litmus/CartPole-v0"


@contextlib.contextmanager
def _timed(cls: type, name: str) -> Iterator[list[float]]:
    """Within the block, the seconds spent in ``cls.name`` add up in the list yielded."""
    spent = [0.0]
    method = getattr(cls, name)

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return method(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - t0

    setattr(cls, name, timed)
    try:
        yield spent
    finally:
        setattr(cls, name, method)


@contextlib.contextmanager
def _base_class_step() -> Iterator[None]:
    """Within the block the cart pole steps as before its fast step: ModelEnv.step (the same transitions)."""
    fast = CartPoleEnv.step
    CartPoleEnv.step = ModelEnv.step  # type: ignore[method-assign]
    try:
        yield
    finally:
        CartPoleEnv.step = fast  # type: ignore[method-assign]


def _collect(lockstep: bool, n_episodes: int, seed: int) -> tuple[float, float, list[Trajectory]]:
    """Seconds to record ``n_episodes`` into a fresh wrapper (the MPC's construction included), the
    seconds of those inside the MPC's solves, and the episodes."""
    env = gym.make(ENV_ID)
    model = env.unwrapped.approx_model
    wrapper = LitmusWrapper(env, model)
    with _timed(MPC, "solve_batch" if lockstep else "solve") as in_mpc:
        t0 = time.perf_counter()
        collect_trajectories(
            wrapper, model.task, n_episodes, seed=np.random.SeedSequence(seed), progress=False, lockstep=lockstep
        )
        seconds = time.perf_counter() - t0
    return seconds, in_mpc[0], wrapper.trajectories


def _same(a: list[Trajectory], b: list[Trajectory]) -> bool:
    fields = ("observations", "states", "actions", "rewards")
    return len(a) == len(b) and all(
        all(np.array_equal(getattr(x, f), getattr(y, f)) for f in fields)
        and (x.terminated, x.truncated) == (y.terminated, y.truncated)
        for x, y in zip(a, b, strict=True)
    )


def run(n_episodes: int = N_EPISODES, repeats: int = 5, seed: int = 0) -> list[tuple[str, float, str]]:
    """Rows ``(label, seconds, note)``: the best of ``repeats`` collections each way, and lockstep's MPC part.

    Args:
        n_episodes: Episodes per collection (200 steps each).
        repeats: Rounds of the three ways in turn; the best time of each is reported.
        seed: The collection seed.
    """
    _collect(True, 2, seed)  # the step's build (and its C compile, once per machine) is not what is timed
    best: dict[str, tuple[float, float]] = {}
    same = True
    for _ in range(repeats):
        with _base_class_step():
            runs = {"before": _collect(False, n_episodes, seed)}
        runs.update(sequential=_collect(False, n_episodes, seed), lockstep=_collect(True, n_episodes, seed))
        same = same and all(_same(runs[way][2], runs["lockstep"][2]) for way in ("before", "sequential"))
        for way, (seconds, in_mpc, _) in runs.items():
            if way not in best or seconds < best[way][0]:
                best[way] = (seconds, in_mpc)
    t_before = best["before"][0]
    (t_seq, mpc_seq), (t_lock, mpc_lock) = best["sequential"], best["lockstep"]
    steps = f"{n_episodes} x 200 cart-pole steps"
    return [
        (
            "collection, before",
            t_before,
            f"{steps}, sequential with the cart pole's former step (ModelEnv.step): {t_before / t_lock:.2f}x lockstep",
        ),
        ("collection, sequential", t_seq, f"{steps}, one MPC.solve per episode and step ({mpc_seq:.2f} s in them)"),
        (
            "collection, lockstep",
            t_lock,
            f"{steps}, one MPC.solve_batch per step: {t_seq / t_lock:.2f}x faster; "
            f"recording {'bit-identical' if same else 'DIFFERENT'}",
        ),
        (
            "lockstep, in solve_batch",
            mpc_lock,
            "of the lockstep time: the SQP step's arithmetic, the same per lane as one solve's (and its packing)",
        ),
    ]


if __name__ == "__main__":
    for label, seconds, note in run():
        print(f"{label:<27} {seconds:7.3f} s   {note}")
