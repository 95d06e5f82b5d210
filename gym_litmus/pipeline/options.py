"""The options of :func:`gym_litmus.check`, grouped per stage and validated before any work.

``check()`` takes them as flat keywords (the names a caller writes); they are gathered
here into one small frozen dataclass per stage of the data flow (collect -> identify ->
kappa -> learnability -> realisable gains -> verdict, plus how it all runs). Each
validates its fields in ``__post_init__`` and names a bad one as the caller spelled it,
so a wrong value fails in milliseconds instead of after the collection.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, get_args

from gym_litmus.control.closed_loop import LOOPS
from gym_litmus.control.mpc import SolverName
from gym_litmus.errors import InvalidArgumentError, InvalidTypeError
from gym_litmus.measure.learnability import RESIDUALS
from gym_litmus.model.sampling import W_SAMPLINGS

__all__ = [
    "ModelOptions",
    "CollectionOptions",
    "IdentificationOptions",
    "KappaOptions",
    "LearnabilityOptions",
    "RealisableOptions",
    "VerdictOptions",
    "ExecutionOptions",
    "CheckOptions",
]

SOLVERS: tuple[str, ...] = get_args(SolverName)
W_CENTERS: tuple[str, ...] = ("identified", "zero")
IDENTIFY_KINDS: tuple[str, ...] = ("linear", "quadratic")


def _int(name: str, value: object, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidTypeError(f"{name} must be an int, got {type(value).__name__} {value!r}")
    if value < low:
        raise InvalidArgumentError(f"{name} must be an int >= {low}, got {value!r}")


def _number(name: str, value: object, low: float, high: float = math.inf, *, open_low: bool = False) -> None:
    """A real number in ``[low, high]`` (``(low, high]`` with ``open_low``); bool and str are not numbers."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidTypeError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < low or v > high or (open_low and v == low):
        interval = f"{'(' if open_low else '['}{low:g}, {high:g}{']' if math.isfinite(high) else ')'}"
        raise InvalidArgumentError(f"{name} must be a finite number in {interval}, got {value!r}")


def _choice(name: str, value: object, choices: tuple[str, ...]) -> None:
    if not isinstance(value, str) or value not in choices:
        raise InvalidArgumentError(f"{name} must be one of {choices}, got {value!r}")


def _flag(name: str, value: object, optional: bool = False) -> None:
    if not (isinstance(value, bool) or (optional and value is None)):
        what = "True, False or None" if optional else "True or False"
        raise InvalidTypeError(f"{name} must be {what}, got {type(value).__name__} {value!r}")


def _describe(value: object) -> object:
    """A JSON-ready stand-in for an option value (a callable by its qualified name)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (tuple, list)):
        return [_describe(v) for v in value]
    if isinstance(value, (numbers.Integral, numbers.Real)):
        return (
            float(value) if isinstance(value, numbers.Real) and not isinstance(value, numbers.Integral) else int(value)
        )
    name = getattr(value, "__qualname__", None) or type(value).__qualname__
    return f"<{getattr(value, '__module__', '?')}.{name}>"


@dataclass(frozen=True)
class ModelOptions:
    """Where the model comes from: as given, calibrated (:func:`gym_litmus.calibrate`) or identified."""

    calibrate: bool = False
    calibrate_params: tuple[str, ...] | None = None
    identify: str = "linear"

    def __post_init__(self) -> None:
        _flag("calibrate", self.calibrate)
        if self.calibrate_params is not None:
            if isinstance(self.calibrate_params, str) or not all(isinstance(p, str) for p in self.calibrate_params):
                raise InvalidTypeError(
                    f"calibrate_params must be a sequence of parameter names or None, got {self.calibrate_params!r}"
                )
            object.__setattr__(self, "calibrate_params", tuple(self.calibrate_params))
            if not self.calibrate:
                raise InvalidArgumentError("calibrate_params is given but calibrate is False; pass calibrate=True")
        _choice("identify", self.identify, IDENTIFY_KINDS)


@dataclass(frozen=True)
class CollectionOptions:
    """How the measured trajectories are recorded (:mod:`gym_litmus.data.collect`)."""

    n_trajectories: int = 50
    behaviour: str | Callable[..., Any] = "mpc"
    exploration_noise: float = 0.1

    def __post_init__(self) -> None:
        _int("n_trajectories", self.n_trajectories, 0)
        if not (self.behaviour in ("mpc", "random") or callable(self.behaviour)):
            raise InvalidArgumentError(
                f"behaviour must be 'mpc', 'random' or a callable policy(state, rng) -> action, got {self.behaviour!r}"
            )
        _number("exploration_noise", self.exploration_noise, 0.0)


@dataclass(frozen=True)
class IdentificationOptions:
    """How W is identified (:mod:`gym_litmus.measure.identify`)."""

    w_center: str = "identified"
    w_quantile: float = 0.0

    def __post_init__(self) -> None:
        _choice("w_center", self.w_center, W_CENTERS)
        _number("w_quantile", self.w_quantile, 0.0, 0.5)
        if self.w_quantile == 0.5:
            raise InvalidArgumentError(f"w_quantile must be in [0, 0.5), got {self.w_quantile!r}")


@dataclass(frozen=True)
class KappaOptions:
    """The knowledge-advantage loops (:mod:`gym_litmus.measure.knowledge`)."""

    w_sampling: str = "uniform"
    batch_size: int = 10
    tol: float = 1e-3
    min_batches: int = 3
    max_batches: int = 50
    solver: str = "compiled"
    loop: str = "compiled"

    def __post_init__(self) -> None:
        _choice("w_sampling", self.w_sampling, W_SAMPLINGS)
        _int("batch_size", self.batch_size, 1)
        _number("tol", self.tol, 0.0, open_low=True)
        _int("min_batches", self.min_batches, 1)
        _int("max_batches", self.max_batches, 1)
        if self.max_batches < self.min_batches:
            raise InvalidArgumentError(f"max_batches ({self.max_batches}) must be >= min_batches ({self.min_batches})")
        _choice("solver", self.solver, SOLVERS)
        _choice("loop", self.loop, LOOPS)


@dataclass(frozen=True)
class LearnabilityOptions:
    """Part 2, rho and the bias test (:mod:`gym_litmus.measure.learnability`)."""

    residuals: str = "state"
    rho_threshold: float = 0.1
    bias_z: float = 5.0
    deterministic_tol: float = 1e-6
    n_permutations: int = 20
    rdc_features: int = 20
    rdc_scale: float = 1 / 6

    def __post_init__(self) -> None:
        _choice("residuals", self.residuals, RESIDUALS)
        _number("rho_threshold", self.rho_threshold, 0.0, 1.0)
        _number("bias_z", self.bias_z, 0.0, open_low=True)
        _number("deterministic_tol", self.deterministic_tol, 0.0)
        _int("n_permutations", self.n_permutations, 1)
        _int("rdc_features", self.rdc_features, 1)
        _number("rdc_scale", self.rdc_scale, 0.0, open_low=True)

    @property
    def min_transitions(self) -> int:
        """Transitions the RDC needs: more rows than its ``rdc_features + 1`` features on each side, twice."""
        return 2 * (self.rdc_features + 1)


@dataclass(frozen=True)
class RealisableOptions:
    """What learning could realise (:mod:`gym_litmus.fit.correction`, :mod:`gym_litmus.measure.realisable`)."""

    realisable: bool = True
    plant_check: bool = True
    n_plant_episodes: int = 20
    irreducible_sampling: str = "empirical"

    def __post_init__(self) -> None:
        _flag("realisable", self.realisable)
        _flag("plant_check", self.plant_check)
        _int("n_plant_episodes", self.n_plant_episodes, 1)
        _choice("irreducible_sampling", self.irreducible_sampling, W_SAMPLINGS)


@dataclass(frozen=True)
class VerdictOptions:
    """How the figures become a verdict (:class:`~gym_litmus.report.litmus_report.LitmusReport`)."""

    kappa_threshold: float = 0.1

    def __post_init__(self) -> None:
        _number("kappa_threshold", self.kappa_threshold, 0.0, 1.0)


@dataclass(frozen=True)
class ExecutionOptions:
    """How the check runs; none of these changes a result (except ``seed``)."""

    seed: int = 0
    jit: bool | None = None
    executor: Executor | None = None
    n_workers: int | None = None
    progress: bool | None = None
    checkpoint: str | os.PathLike[str] | None = None
    lockstep: bool | int = True

    def __post_init__(self) -> None:
        _int("seed", self.seed, 0)
        if not isinstance(self.lockstep, bool):
            _int("lockstep", self.lockstep, 1)
        _flag("jit", self.jit, optional=True)
        if self.executor is not None and not isinstance(self.executor, Executor):
            raise InvalidTypeError(
                f"executor must be a concurrent.futures.Executor or None, got {type(self.executor).__name__}"
            )
        if self.n_workers is not None:
            _int("n_workers", self.n_workers, 1)
        _flag("progress", self.progress, optional=True)
        if self.checkpoint is not None and not isinstance(self.checkpoint, (str, os.PathLike)):
            raise InvalidTypeError(
                f"checkpoint must be a path (str or os.PathLike) or None, got {type(self.checkpoint).__name__}"
            )
        if self.checkpoint is not None and not os.fspath(self.checkpoint).strip():
            # "" would write the checkpoint's files into the working directory
            raise InvalidArgumentError("checkpoint must name a directory, got an empty path")

    @property
    def workers(self) -> int:
        """``n_workers`` with ``None`` resolved to every core."""
        return self.n_workers if self.n_workers is not None else (os.cpu_count() or 1)

    @property
    def checkpoint_path(self) -> Path | None:
        return None if self.checkpoint is None else Path(self.checkpoint)


@dataclass(frozen=True)
class CheckOptions:
    """Every option of :func:`gym_litmus.check`, one group per stage."""

    model: ModelOptions
    collection: CollectionOptions
    identification: IdentificationOptions
    kappa: KappaOptions
    learnability: LearnabilityOptions
    realisable: RealisableOptions
    verdict: VerdictOptions
    execution: ExecutionOptions

    @classmethod
    def from_keywords(cls, **keywords: Any) -> CheckOptions:
        """Sort ``check()``'s flat keywords into their groups (each validated on construction)."""
        groups = {}
        for f in fields(cls):
            group_type = {
                "model": ModelOptions,
                "collection": CollectionOptions,
                "identification": IdentificationOptions,
                "kappa": KappaOptions,
                "learnability": LearnabilityOptions,
                "realisable": RealisableOptions,
                "verdict": VerdictOptions,
                "execution": ExecutionOptions,
            }[f.name]
            names = [g.name for g in fields(group_type)]
            groups[f.name] = group_type(**{n: keywords.pop(n) for n in names if n in keywords})
        if keywords:
            raise InvalidArgumentError(f"unknown option(s) {sorted(keywords)}")
        return cls(**groups)

    def fingerprint(self) -> dict[str, Any]:
        """The options that decide the result, JSON-ready (for checkpoints): execution details left out."""
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.name == "execution":
                out["seed"] = self.execution.seed
                continue
            group = getattr(self, f.name)
            out.update({g.name: _describe(getattr(group, g.name)) for g in fields(group)})
        return out
