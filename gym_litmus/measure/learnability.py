"""Part 2 of the litmus test: is the model's uncertainty learnable?

The one-step residuals are tested for dependence on ``z_k = [x_k, u_k]`` with the RDC
(paper Sec. III-B). They are taken in the model's state coordinates by default,
``r_k = x_{k+1} - f(x_k, u_k, 0)`` (``residuals="state"``), where ``x`` is the model
state of each observation (the wrapper's ``state_fn``): the answer must not depend on
how an env encodes its state. An angle observed as ``(cos, sin)`` turns i.i.d. torque
noise into residuals whose direction is a function of the angle, a dependence that is
an artefact of the encoding. ``residuals="output"`` uses the paper's output residuals
``y_{k+1} - g(f(x_k, u_k, 0), u_k, 0)`` against the (flattened) observation ``y``; the
model's ``g`` must then reproduce the observation. Three measured pitfalls are handled
before the RDC is trusted:

(a) Finite-sample bias: RDC of independent data is well above 0 on finite samples, so
    rho is reported next to a permutation null ``rho_null``, and dependence counts only
    when ``rho - rho_null >= rho_threshold``.
(b) Round-off: a residual column that is constant up to floating-point round-off gets
    a large spurious RDC once ranked. Columns whose spread is below ``deterministic_tol``
    times their scale are recognised as deterministic and kept out of the RDC.
(c) Constant bias: a constant non-zero residual is perfectly learnable, yet its RDC is
    0. A column whose mean is large against its standard error (or a deterministic
    column with a non-zero value) is reported as a bias and counts as learnable.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from gym_litmus.data.trajectory import Transitions, output_residuals, state_residuals
from gym_litmus.errors import InvalidArgumentError
from gym_litmus.measure.rdc import rdc, rdc_permutation_null
from gym_litmus.model.approx import ModelFunctions
from gym_litmus.type_aliases import RESIDUALS, Array, Residuals

__all__ = [
    "RESIDUALS",
    "Residuals",
    "ResidualColumn",
    "Learnability",
    "learnability",
]

ColumnKind = Literal["zero", "constant", "random"]


@dataclass(frozen=True)
class ResidualColumn:
    """How one residual component was classified.

    Attributes:
        index: Output component.
        kind: ``"zero"`` (nothing beyond round-off), ``"constant"`` (a deterministic
            offset) or ``"random"`` (varies; goes into the RDC).
        mean: Mean residual.
        std: Standard deviation of the residual.
        t_stat: ``mean / SE`` with the batch-means standard error (episode means, which
            autocorrelation along a trajectory cannot inflate); None for a
            deterministic column.
        biased: Whether the mean is a detected bias: significant (``|t| > bias_z``) and
            at least ``bias_floor`` of the component's scale.
    """

    index: int
    kind: ColumnKind
    mean: float
    std: float
    t_stat: float | None
    biased: bool


@dataclass(frozen=True)
class Learnability:
    """Result of the learnability test.

    Attributes:
        rho: RDC between the random residual columns and ``[x, u]`` (0 when no column
            is random).
        rho_null: Mean RDC under the permutation null.
        rho_null_q95: 95th percentile of the null.
        p_value: Permutation p-value of ``rho``.
        naive_rho: RDC of all residual columns, without pitfall handling (for comparison
            with the paper, which reports this quantity).
        rho_threshold: Required excess of ``rho`` over ``rho_null``.
        bias_z: t-statistic above which a mean residual counts as a bias.
        columns: Classification of each residual component.
        n_samples: Transitions used.
        residuals: ``"state"`` (``x_{k+1} - f(x_k, u_k, 0)``, the default) or
            ``"output"`` (``y_{k+1} - g(f(x_k, u_k, 0), u_k, 0)``).
    """

    rho: float
    rho_null: float
    rho_null_q95: float
    p_value: float
    naive_rho: float
    rho_threshold: float
    bias_z: float
    columns: tuple[ResidualColumn, ...]
    n_samples: int
    residuals: str = "state"

    @property
    def dependent(self) -> bool:
        """The residuals depend on ``[x, u]`` beyond the finite-sample null."""
        return self.rho - self.rho_null >= self.rho_threshold

    @property
    def bias_detected(self) -> bool:
        return any(c.biased for c in self.columns)

    @property
    def learnable(self) -> bool:
        """Learnable structure: a dependence on ``[x, u]`` or a constant bias."""
        return self.dependent or self.bias_detected


def _standard_error(r: Array, episode: np.ndarray) -> float:
    """Standard error of the mean of ``r`` that survives autocorrelation along a trajectory.

    Batch means: the means of whole episodes (at least 5), else of 10 contiguous blocks,
    are close to independent even when the samples within one are not.
    """
    ids = np.unique(episode)
    if len(ids) >= 5:
        means = np.array([r[episode == i].mean() for i in ids])
    else:
        means = np.array([b.mean() for b in np.array_split(r, min(10, len(r))) if len(b)])
    return float(means.std(ddof=1) / np.sqrt(len(means))) if len(means) > 1 else float("inf")


def _classify(
    r: Array,
    scale: Array,
    deterministic_tol: float,
    bias_z: float,
    episode: np.ndarray,
    bias_floor: float,
) -> list[ResidualColumn]:
    n = r.shape[0]
    cols = []
    for j in range(r.shape[1]):
        mean, std = float(r[:, j].mean()), float(r[:, j].std(ddof=1)) if n > 1 else 0.0
        tol = deterministic_tol * max(float(scale[j]), np.finfo(float).tiny)
        matters = abs(mean) >= bias_floor * float(scale[j])  # an effect size, not only significance
        if std <= tol:
            kind: ColumnKind = "zero" if abs(mean) <= tol else "constant"
            cols.append(ResidualColumn(j, kind, mean, std, None, kind == "constant" and matters))
        else:
            se = _standard_error(r[:, j], episode)
            t = mean / se if se > 0 else float("inf")
            cols.append(ResidualColumn(j, "random", mean, std, float(t), bool(abs(t) > bias_z and matters)))
    return cols


def learnability(
    fns: ModelFunctions,
    data: Transitions,
    *,
    seed: np.random.SeedSequence | int = 0,
    rho_threshold: float = 0.1,
    bias_z: float = 5.0,
    deterministic_tol: float = 1e-6,
    n_permutations: int = 20,
    k: int = 20,
    s: float = 1 / 6,
    residuals: Residuals = "state",
    bias_floor: float = 1e-4,
) -> Learnability:
    """Run the learnability test on measured transitions.

    Args:
        fns: Compiled model functions.
        data: Measured transitions.
        seed: Seed of the RDC features and the permutations.
        rho_threshold: Required excess ``rho - rho_null`` for a dependence to count.
        bias_z: ``|t-statistic|`` above which a mean residual is a bias. 5 keeps false
            alarms below 1e-6 per component for independent residuals; residuals that
            are autocorrelated along a trajectory make it optimistic.
        deterministic_tol: A column whose standard deviation is below this times its
            scale (``max |y|`` of that component, at least the smallest float) is treated
            as deterministic; 1e-6 covers round-off and float32 observations.
        n_permutations: Shuffles for the null.
        k: RDC random features.
        s: RDC projection scale.
        residuals: ``"state"`` (default) or ``"output"``; see the module docstring.
        bias_floor: A mean residual counts as a bias only if it is also at least this
            fraction of the component's scale (``max |x|`` on the data): with 10,000
            autocorrelated samples a mean of 3e-6, a second-order round-off of ``cos``,
            is "significant" but matters to nobody.
    """
    for name, v in (
        ("rho_threshold", rho_threshold),
        ("bias_z", bias_z),
        ("deterministic_tol", deterministic_tol),
        ("bias_floor", bias_floor),
    ):
        if not (np.isfinite(v) and v >= 0):
            raise InvalidArgumentError(f"{name} must be a finite number >= 0, got {v!r}")
    if residuals not in RESIDUALS:
        raise InvalidArgumentError(f"residuals must be one of {RESIDUALS}, got {residuals!r}")
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    if residuals == "state":
        r, measured = state_residuals(fns, data), data.x_next
    else:
        r, measured = output_residuals(fns, data), data.y_next
    z = np.hstack([data.x, data.u])
    scale = np.maximum(np.max(np.abs(measured), axis=0), np.max(np.abs(r), axis=0))
    cols = _classify(r, scale, deterministic_tol, bias_z, data.episode, bias_floor)
    naive_seed, null_seed = ss.spawn(2)
    naive = rdc(r, z, k=k, s=s, seed=naive_seed)
    random_cols = [c.index for c in cols if c.kind == "random"]
    if random_cols:
        null = rdc_permutation_null(r[:, random_cols], z, n_permutations=n_permutations, k=k, s=s, seed=null_seed)
        rho, rho_null, q95, p = null.rho, null.null_mean, null.null_q95, null.p_value
    else:
        rho, rho_null, q95, p = 0.0, 0.0, 0.0, 1.0
    return Learnability(
        rho, rho_null, q95, p, naive, float(rho_threshold), float(bias_z), tuple(cols), len(data), residuals
    )
