"""The disturbance set W: the box the test identifies, and what the closed loops draw from."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gym_litmus.errors import InvalidArgumentError
from gym_litmus.type_aliases import Array

__all__ = ["DisturbanceSet"]


@dataclass(frozen=True)
class DisturbanceSet:
    """An interval (box) disturbance set ``W = [lower, upper]``."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != hi.shape or lo.ndim != 1:
            raise InvalidArgumentError(f"lower and upper must be 1-D of equal length, got {lo.shape} and {hi.shape}")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or np.any(lo > hi):
            raise InvalidArgumentError(f"need finite lower <= upper, got lower={lo.tolist()}, upper={hi.tolist()}")
        object.__setattr__(self, "lower", tuple(lo.tolist()))
        object.__setattr__(self, "upper", tuple(hi.tolist()))

    @classmethod
    def zero(cls, nw: int) -> DisturbanceSet:
        """The set {0}: a perfect model."""
        return cls((0.0,) * nw, (0.0,) * nw)

    @property
    def nw(self) -> int:
        return len(self.lower)

    @property
    def center(self) -> Array:
        return (np.asarray(self.lower) + np.asarray(self.upper)) / 2

    @property
    def width(self) -> Array:
        return np.asarray(self.upper) - np.asarray(self.lower)

    def sample(self, rng: np.random.Generator, n: int) -> Array:
        """``n`` draws, uniform on the box, shape ``(n, nw)``."""
        return rng.uniform(self.lower, self.upper, size=(n, self.nw))

    def contains(self, w: Array, margin: float = 0.0) -> np.ndarray:
        """Row-wise membership of ``w`` (shape ``(n, nw)``) with an absolute ``margin``."""
        w = np.atleast_2d(w)
        return np.all((w >= np.asarray(self.lower) - margin) & (w <= np.asarray(self.upper) + margin), axis=1)
