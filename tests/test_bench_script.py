"""benchmarks/bench.py's per-stage profile times the check's own stage functions (a renamed stage breaks it)."""

import importlib.util
import sys
from pathlib import Path

import gymnasium as gym

from gym_litmus.control.closed_loop import ClosedLoopRunner
from gym_litmus.pipeline import stages

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _bench():
    sys.path.insert(0, str(BENCHMARKS))  # bench.py imports its sibling modules
    try:
        spec = importlib.util.spec_from_file_location("bench", BENCHMARKS / "bench.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(BENCHMARKS))


def test_the_stage_profile_times_every_stage_of_a_check_and_puts_the_stages_back():
    bench = _bench()
    originals = {name: getattr(stages, name) for name in bench.STAGE_FUNCTIONS}
    replays = (ClosedLoopRunner.trajectory, ClosedLoopRunner.traced)

    def make_env():
        return gym.make("gym_litmus/CartPole-v0", scenario="constant-bias")

    task = make_env().unwrapped.approx_model.task.replace(n_steps=60, horizon=10)
    small = dict(task=task, n_trajectories=4, batch_size=4, min_batches=2, max_batches=2, n_workers=1)
    clock, total, report = bench.profile_check(make_env, lambda env: env.unwrapped.approx_model, small)
    assert report.plant is not None  # a correction was learnt: every stage ran
    assert [s for s in bench.STAGES if clock.wall[s] <= 0] == []
    assert clock.wall["plant check"] <= clock.wall["realisable split"] <= total
    assert clock.episodes["plant check"]["stepwise"] == 2 * report.plant.n_episodes
    figures = clock.episodes["figures"]  # kappa's first three scenarios, both loops: traced in C or stepwise
    assert figures["C"] + figures["stepwise"] == 2 * min(3, report.knowledge.n_scenarios)
    assert {name: getattr(stages, name) for name in bench.STAGE_FUNCTIONS} == originals
    assert (ClosedLoopRunner.trajectory, ClosedLoopRunner.traced) == replays
