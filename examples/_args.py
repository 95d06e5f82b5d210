"""Command-line arguments from a dataclass, CleanRL style (``--field value``, ``--flag``)."""

from __future__ import annotations

import argparse
import dataclasses
from typing import TypeVar

T = TypeVar("T")


def parse_args(cls: type[T]) -> T:
    """Build an ``argparse`` parser from the fields of the dataclass ``cls`` and parse ``sys.argv``."""
    parser = argparse.ArgumentParser(description=cls.__doc__)
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        name = "--" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            parser.add_argument(name, action=argparse.BooleanOptionalAction, default=f.default)
        else:
            kind = {"int": int, "float": float, "str": str}.get(str(f.type), str)
            parser.add_argument(name, type=kind, default=f.default)
    return cls(**vars(parser.parse_args()))


#: Tiny settings for a smoke test of an example (``--quick``): not a real verdict.
QUICK = {"n_trajectories": 3, "batch_size": 3, "min_batches": 2, "max_batches": 2, "n_plant_episodes": 5}


def quick_check(task, options, n_steps: int = 60):
    """``(task, options, execution)`` for a smoke test (``--quick``): short episodes, tiny settings, one worker.

    Nothing is compiled to C (``jit=False``): the short episodes' C code would serve no
    real run, and a script's exit does not wait for it, so its compiles only took the
    other core and were thrown away (the quadrotor's smoke test: 6 compiles dropped).
    """
    from gym_litmus import ExecutionOptions

    return task.replace(n_steps=n_steps), options.replace(**QUICK), ExecutionOptions(n_workers=1, jit=False)


def gate_check(quick: bool):
    """``(approx_model, options, execution)`` of ``LitmusCallback`` for the SB3-gate examples on the cart pole.

    ``approx_model`` is ``None`` (the training env's own model) at full settings; with
    ``--quick`` it is a copy of the cart pole's model with a shorter task, beside tiny options.
    """
    from gym_litmus import CheckOptions, ExecutionOptions

    if not quick:
        return None, CheckOptions(), ExecutionOptions()
    import copy
    import warnings

    import gymnasium as gym

    model = copy.copy(gym.make("gym_litmus/CartPole-v0").unwrapped.approx_model)
    model.task, options, execution = quick_check(model.task.replace(horizon=15), CheckOptions(), n_steps=100)
    warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
    return model, options.replace(n_trajectories=4, batch_size=4), execution
