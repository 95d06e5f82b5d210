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


def quick_check_options(task, n_steps: int = 60) -> dict:
    """Tiny settings for a smoke test of an example (``--quick``): not a real verdict."""
    return {
        "task": task.replace(n_steps=n_steps),
        "n_trajectories": 3,
        "batch_size": 3,
        "min_batches": 2,
        "max_batches": 2,
        "n_workers": 1,
    }


def gate_check_options(seed: int, quick: bool) -> dict:
    """``check()`` options for the SB3-gate examples on the cart pole; tiny ones for ``--quick``."""
    options: dict = {"seed": seed}
    if quick:
        import warnings

        import gymnasium as gym

        task = gym.make("gym_litmus/CartPole-v0").unwrapped.approx_model.task.replace(n_steps=100, horizon=15)
        options.update(quick_check_options(task, n_steps=100), n_trajectories=4, batch_size=4)
        warnings.simplefilter("ignore", RuntimeWarning)  # two kappa batches do not converge
    return options
