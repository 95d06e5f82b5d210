"""How the kappa loops draw disturbances: uniform on the box (the paper), or from the data.

The paper draws every ``w_k`` independently and uniformly from the identified box W.
Two alternatives resample the measured disturbances themselves:

- ``"empirical"``: i.i.d. draws from the identified ``w_k`` (their empirical
  distribution: a Gaussian stays Gaussian instead of becoming uniform over its
  +-4 sigma range, and a rare outlier stays rare);
- ``"block"``: a block bootstrap, contiguous runs of ``block_length`` identified ``w_k``
  from within one episode, which keeps their autocorrelation (a slowly varying model
  error stays slowly varying).

Either keeps the box W in the report; only the draws change.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gym_litmus.errors import InvalidArgumentError
from gym_litmus.model.disturbance import DisturbanceSet
from gym_litmus.type_aliases import W_SAMPLINGS, Array, WSampling

__all__ = ["WSampling", "W_SAMPLINGS", "ResampledDisturbances", "disturbance_sampler"]


@dataclass(frozen=True, eq=False)
class ResampledDisturbances(DisturbanceSet):
    """The box W, drawn from by resampling measured disturbances.

    Attributes:
        samples: The identified ``w_k``, ``(n, nw)``, in recording order.
        episode: Episode of each sample.
        block_length: 1 for i.i.d. resampling, more for a block bootstrap.
    """

    samples: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)), repr=False)
    episode: np.ndarray = field(default_factory=lambda: np.zeros(0, int), repr=False)
    block_length: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.samples.ndim != 2 or len(self.samples) == 0 or self.samples.shape[1] != self.nw:
            raise InvalidArgumentError(f"samples must be (n >= 1, nw = {self.nw}), got shape {self.samples.shape}")
        if not (isinstance(self.block_length, (int, np.integer)) and self.block_length >= 1):
            raise InvalidArgumentError(f"block_length must be an int >= 1, got {self.block_length!r}")

    def _starts(self) -> tuple[np.ndarray, int]:
        """Indices where a block of ``block_length`` stays inside one episode, and that length."""
        _, counts = np.unique(self.episode, return_counts=True)
        L = int(min(self.block_length, counts.min()))
        idx = np.arange(len(self.samples) - L + 1)
        return idx[self.episode[idx] == self.episode[idx + L - 1]], L

    def sample(self, rng: np.random.Generator, n: int) -> Array:
        """``n`` draws, shape ``(n, nw)``, resampled from the measured disturbances."""
        if self.block_length <= 1:
            return self.samples[rng.integers(len(self.samples), size=n)]
        starts, L = self._starts()
        first = starts[rng.integers(len(starts), size=-(-n // L))]
        return self.samples[(first[:, None] + np.arange(L)[None, :]).ravel()[:n]]


def disturbance_sampler(
    W: DisturbanceSet, samples: Array, episode: np.ndarray, kind: WSampling, block_length: int = 20
) -> DisturbanceSet:
    """``W`` itself (``"uniform"``), or W drawing from ``samples`` inside it (``"empirical"``, ``"block"``)."""
    if kind not in W_SAMPLINGS:
        raise InvalidArgumentError(f"w_sampling must be one of {W_SAMPLINGS}, got {kind!r}")
    if kind == "uniform" or W.nw == 0:
        return W
    inside = W.contains(samples, margin=1e-9 * max(1.0, float(np.max(np.abs(samples), initial=0.0))))
    return ResampledDisturbances(
        W.lower,
        W.upper,
        samples=np.asarray(samples, float)[inside],
        episode=np.asarray(episode)[inside],
        block_length=1 if kind == "empirical" else int(block_length),
    )
