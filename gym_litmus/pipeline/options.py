"""The options of :func:`gym_litmus.check`: what the test computes, and how it runs.

Two public objects, as do-mpc's settings and SB3's ``policy_kwargs`` bundle what belongs
to a part:

- :class:`CheckOptions`: what changes the result, one frozen group per stage of the data
  flow (model, collection, identification, kappa, learnability, realisable gains,
  verdict). ``CheckOptions.of(n_trajectories=100, tol=1e-4)`` takes the flat names and
  routes each to its group; :meth:`CheckOptions.paper` is the paper's test exactly.
- :class:`ExecutionOptions`: what never changes it (compiled C, workers, progress,
  checkpoint, lockstep collection).

Each group validates its fields on construction and names a bad one as the caller
spelled it, so a wrong value fails in milliseconds instead of after the collection.
Each field is documented in its group's ``Attributes`` section; :func:`field_docs` reads
them (the CLI's help and a test that every field is documented use it).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import numbers
import os
import re
from concurrent.futures import Executor
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, get_args

from gym_litmus.errors import InvalidArgumentError, InvalidTypeError
from gym_litmus.type_aliases import (
    LOOPS,
    RESIDUALS,
    W_SAMPLINGS,
    Behaviour,
    Loop,
    Residuals,
    SolverName,
    WCenter,
    WSampling,
)

__all__ = [
    "CheckOptions",
    "CollectionOptions",
    "ExecutionOptions",
    "IdentificationOptions",
    "KappaOptions",
    "LearnabilityOptions",
    "ModelOptions",
    "RealisableOptions",
    "VerdictOptions",
    "field_docs",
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


_ATTRIBUTE = re.compile(r"^ {4}(\w+): (.*)$")


def field_docs(cls: type) -> dict[str, str]:
    """The text of each field in the ``Attributes:`` section of dataclass ``cls``'s docstring."""
    doc = inspect.getdoc(cls) or ""
    if "Attributes:" not in doc:
        return {}
    out: dict[str, str] = {}
    name = None
    for line in doc.split("Attributes:", 1)[1].splitlines():
        if line and not line.startswith(" "):
            break  # the next section
        m = _ATTRIBUTE.match(line)
        if m:
            name = m.group(1)
            out[name] = m.group(2).strip()
        elif name is not None and line.strip():
            out[name] += " " + line.strip()
    return out


@dataclass(frozen=True)
class ModelOptions:
    """Where the model comes from: as given, calibrated (:func:`gym_litmus.calibrate`) or identified.

    Attributes:
        calibrate: Fit the model's declared parameters (``model.params``) to the recorded
            data and run the whole test again on the calibrated model, on the same data
            and seeds; the verdict follows it (``"model-based-sufficient-after-calibration"``
            when calibrating closes the gap).
        calibrate_params: The parameters to fit (default: every declared one).
        identify: For an env without a model: the model :func:`gym_litmus.fit_model`
            identifies from the episodes under random inputs, ``"linear"`` or
            ``"quadratic"`` (``task`` is required then).
    """

    calibrate: bool = False
    calibrate_params: tuple[str, ...] | None = None
    identify: Literal["linear", "quadratic"] = "linear"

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
    """How the measured trajectories are recorded (:mod:`gym_litmus.data.collect`).

    Attributes:
        n_trajectories: Measured trajectories to use (the paper: 50). If the wrapper holds
            fewer finished episodes, the missing ones are collected by driving the env.
        behaviour: The policy that collects them: ``"mpc"`` (the nominal MPC plus
            noise), ``"random"`` (uniform inputs) or a callable
            ``policy(state, rng) -> action``.
        exploration_noise: The collection noise's standard deviation, as a fraction of
            the half input range (with ``"mpc"``).
    """

    n_trajectories: int = 50
    behaviour: Behaviour = "mpc"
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
    """How W is identified (:mod:`gym_litmus.measure.identify`).

    Attributes:
        w_center: ``"identified"``: W is the smallest box around the measured
            disturbances; ``"zero"``: the smallest box centred at 0. They differ for a
            constant disturbance, which the first keeps as a constant and the second
            turns into symmetric noise.
        w_quantile: 0: W contains every measured disturbance (the paper). ``q > 0``: a
            robust W from the ``q`` and ``1 - q`` quantiles of each component, so that a
            few outlier transitions do not set it; the fraction of transitions it holds
            is reported (``report.w_conformance``).
    """

    w_center: WCenter = "identified"
    w_quantile: float = 0.0

    def __post_init__(self) -> None:
        _choice("w_center", self.w_center, W_CENTERS)
        _number("w_quantile", self.w_quantile, 0.0, 0.5)
        if self.w_quantile == 0.5:
            raise InvalidArgumentError(f"w_quantile must be in [0, 0.5), got {self.w_quantile!r}")


@dataclass(frozen=True)
class KappaOptions:
    """The knowledge-advantage loops of Part 1 (:mod:`gym_litmus.measure.knowledge`).

    Attributes:
        w_sampling: How the loops draw w from W: ``"uniform"`` (the paper),
            ``"empirical"`` (i.i.d. resampling of the identified disturbances) or
            ``"block"`` (a block bootstrap of 20 steps within episodes, keeping their
            autocorrelation); :mod:`gym_litmus.model.sampling`.
        batch_size: Scenarios per batch (the paper's n_b: 10).
        tol: kappa's convergence threshold per batch (the paper's epsilon: 0.001).
        min_batches: Batches always run.
        max_batches: Cap on batches; kappa that has not converged by then is reported
            with ``converged=False``.
        solver: The stepwise MPC solver, for collection and for re-running a scenario
            whose compiled loop was flagged: ``"compiled"`` (our SQP step, falling back
            to sqpmethod, then IPOPT), ``"sqp"`` (sqpmethod, then IPOPT) or ``"ipopt"``.
        loop: How the closed loops run: ``"compiled"`` (converged SQP, one CasADi call
            per batch), ``"rti"`` (one SQP iteration per step: fastest, may bias J
            slightly) or ``"stepwise"`` (the MPC called from Python).
        lost_cost_factor: A closed loop of any stage (kappa, the learnt correction's,
            the plant check, the figures) whose cost passes this many times ``n_steps``
            times the costliest recorded step is lost: stopped, costed at that bound and
            counted in the report, so that a diverging loop cannot end the check
            (:mod:`gym_litmus.control.lost`). Loops that stay near the data never reach it.
    """

    w_sampling: WSampling = "uniform"
    batch_size: int = 10
    tol: float = 1e-3
    min_batches: int = 3
    max_batches: int = 50
    solver: SolverName = "compiled"
    loop: Loop = "compiled"
    lost_cost_factor: float = 100.0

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
        _number("lost_cost_factor", self.lost_cost_factor, 1.0, open_low=True)


@dataclass(frozen=True)
class LearnabilityOptions:
    """Part 2, rho and the bias test (:mod:`gym_litmus.measure.learnability`).

    Attributes:
        residuals: What the test looks at: ``"state"``, ``x_{k+1} - f(x_k, u_k, 0)``, so
            that the verdict does not depend on how the env encodes its state; or
            ``"output"``, the paper's ``y - g(f(x, u, 0))`` on the flattened
            observation, for which ``g`` must reproduce the observation.
        rho_threshold: Required excess of rho over its permutation null.
        bias_z: ``|t|`` above which a mean residual is a learnable bias.
        deterministic_tol: Relative spread below which a residual is deterministic.
        n_permutations: Permutations of the RDC's null.
        rdc_features: The RDC's random features k (20).
        rdc_scale: The RDC's projection scale s (1/6).
    """

    residuals: Residuals = "state"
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
    """What learning could realise (:mod:`gym_litmus.fit.correction`, :mod:`gym_litmus.measure.realisable`).

    Attributes:
        realisable: Split what a learner could take from the data from what it could
            not: fit ``m_hat(x, u)`` to the residuals, then kappa_learnable (the learnt
            correction's gain on the model) and kappa_irreducible (the paper's kappa on
            what the fit leaves). The verdict is based on them; ``False`` gives the
            paper's verdict.
        plant_check: With ``realisable``: run the nominal MPC and the MPC with the learnt
            correction on the real env (``n_plant_episodes`` each, the same initial
            states and env seeds) and report the gain there; the verdict then uses it.
            A documented default for cheap simulators; turn it off for slow ones.
        n_plant_episodes: Episodes per controller of the plant check.
        irreducible_sampling: How kappa_irreducible draws what the fit leaves (as
            ``w_sampling``). ``"empirical"``: on the 14 cases of
            ``benchmarks/validity.py`` the paper's kappa came within 0.05 of the
            true-model gain on the plant in 10 cases drawn this way (block bootstrap 9,
            uniform 5).
    """

    realisable: bool = True
    plant_check: bool = True
    n_plant_episodes: int = 20
    irreducible_sampling: WSampling = "empirical"

    def __post_init__(self) -> None:
        _flag("realisable", self.realisable)
        _flag("plant_check", self.plant_check)
        _int("n_plant_episodes", self.n_plant_episodes, 1)
        _choice("irreducible_sampling", self.irreducible_sampling, W_SAMPLINGS)


@dataclass(frozen=True)
class VerdictOptions:
    """How the figures become a verdict (:class:`~gym_litmus.report.litmus_report.LitmusReport`).

    Attributes:
        kappa_threshold: kappa below this means model-based control is sufficient (0.1:
            less than 10 % of the cost to gain even with perfect knowledge).
    """

    kappa_threshold: float = 0.1

    def __post_init__(self) -> None:
        _number("kappa_threshold", self.kappa_threshold, 0.0, 1.0)


#: The groups of :class:`CheckOptions`, by field name.
_GROUPS: dict[str, type] = {
    "model": ModelOptions,
    "collection": CollectionOptions,
    "identification": IdentificationOptions,
    "kappa": KappaOptions,
    "learnability": LearnabilityOptions,
    "realisable": RealisableOptions,
    "verdict": VerdictOptions,
}


@dataclass(frozen=True)
class CheckOptions:
    """What :func:`gym_litmus.check` computes: every option that changes the result, one group per stage.

    ``CheckOptions()`` is the default test; :meth:`of` takes the flat names
    (``CheckOptions.of(n_trajectories=100, tol=1e-4, plant_check=False)``);
    :meth:`paper` is the paper's test exactly; :meth:`replace` changes some flat names.

    Attributes:
        model: Where the model comes from (:class:`ModelOptions`).
        collection: How the measured trajectories are recorded (:class:`CollectionOptions`).
        identification: How W is identified (:class:`IdentificationOptions`).
        kappa: The kappa loops of Part 1 (:class:`KappaOptions`).
        learnability: rho and the bias test of Part 2 (:class:`LearnabilityOptions`).
        realisable: What learning could realise, and the plant check (:class:`RealisableOptions`).
        verdict: How the figures become a verdict (:class:`VerdictOptions`).
    """

    model: ModelOptions = field(default_factory=ModelOptions)
    collection: CollectionOptions = field(default_factory=CollectionOptions)
    identification: IdentificationOptions = field(default_factory=IdentificationOptions)
    kappa: KappaOptions = field(default_factory=KappaOptions)
    learnability: LearnabilityOptions = field(default_factory=LearnabilityOptions)
    realisable: RealisableOptions = field(default_factory=RealisableOptions)
    verdict: VerdictOptions = field(default_factory=VerdictOptions)

    def __post_init__(self) -> None:
        for name, group in _GROUPS.items():
            if not isinstance(getattr(self, name), group):
                value = getattr(self, name)
                raise InvalidTypeError(f"CheckOptions.{name} must be a {group.__name__}, got {type(value).__name__}")

    @staticmethod
    def flat_names() -> dict[str, str]:
        """Each flat option name, and the group it belongs to."""
        return {f.name: group for group, cls in _GROUPS.items() for f in fields(cls)}

    @classmethod
    def of(cls, **flat: Any) -> CheckOptions:
        """The default options with the flat names in ``flat`` changed (each routed to its group).

        Raises:
            InvalidArgumentError: A name that is no option (the message lists them), or a bad value.
        """
        return cls().replace(**flat)

    def replace(self, **flat: Any) -> CheckOptions:
        """A copy with the flat names in ``flat`` changed, each validated in its group.

        Raises:
            InvalidArgumentError: A name that is no option (the message lists them), or a bad value.
        """
        names = self.flat_names()
        unknown = sorted(set(flat) - set(names))
        if unknown:
            raise InvalidArgumentError(f"unknown option(s) {unknown}; the options are {sorted(names)}")
        changes: dict[str, dict[str, Any]] = {}
        for name, value in flat.items():
            changes.setdefault(names[name], {})[name] = value
        return dataclasses.replace(
            self, **{group: dataclasses.replace(getattr(self, group), **kw) for group, kw in changes.items()}
        )

    @classmethod
    def paper(cls) -> CheckOptions:
        """The test of Schulte, Eichelbeck and Althoff exactly, with its verdict (no realisable split).

        50 measured trajectories; W the smallest box holding every measured disturbance;
        disturbances drawn uniformly from W; kappa in batches of ``n_b = 10`` until a
        batch changes it by less than ``epsilon = 0.001``; rho on the output residuals
        ``y - g(f(x, u, 0))``; the verdict from kappa and rho alone.
        """
        return cls.of(
            n_trajectories=50,
            w_center="identified",
            w_quantile=0.0,
            w_sampling="uniform",
            batch_size=10,
            tol=1e-3,
            residuals="output",
            realisable=False,
        )

    def fingerprint(self, seed: int) -> dict[str, Any]:
        """The options and the seed, JSON-ready (checkpoints and reports): flat name -> value."""
        out: dict[str, Any] = {"seed": int(seed)}
        for group in _GROUPS:
            value = getattr(self, group)
            out.update({g.name: _describe(getattr(value, g.name)) for g in fields(value)})
        return out


@dataclass(frozen=True)
class ExecutionOptions:
    """How :func:`gym_litmus.check` runs; none of these changes a result.

    Attributes:
        jit: Compile the MPC's steps and closed loops to C with the system's C compiler,
            cached on disk (:mod:`gym_litmus.control.jit`): about 3x faster, the same
            result. ``None`` does so if a C compiler is found and the cache works; the
            report records which ran.
        executor: Any ``concurrent.futures.Executor`` for the kappa scenarios, e.g.
            Dask's ``Client.get_executor(pure=False)``; kappa is the same whatever runs it.
        n_workers: Without ``executor``: 1 runs the scenarios in this process; more runs
            them in a process pool of that size, closed afterwards; ``None`` uses every
            core.
        progress: Progress bars (collection, kappa batches); ``None`` shows them only on
            a terminal.
        checkpoint: A directory where each finished collection episode and kappa batch
            is written atomically (:mod:`gym_litmus.data.checkpoint`); after an
            interruption (even SIGKILL) the same call on the same directory resumes and
            returns the report an uninterrupted run gives (timings aside).
        lockstep: Collect the episodes as a batch, one batched MPC call per step for all
            (:func:`~gym_litmus.data.collect.collect_trajectories`): the same
            transitions as one after another. ``True`` batches them all, an int caps the
            batch, ``False`` collects one at a time. The plant check's episodes run
            together likewise (unless ``False`` or 1), with the same costs.
    """

    jit: bool | None = None
    executor: Executor | None = None
    n_workers: int | None = None
    progress: bool | None = None
    checkpoint: str | os.PathLike[str] | None = None
    lockstep: bool | int = True

    def __post_init__(self) -> None:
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

    @staticmethod
    def names() -> tuple[str, ...]:
        return tuple(f.name for f in fields(ExecutionOptions))

    @property
    def workers(self) -> int:
        """``n_workers`` with ``None`` resolved to every core."""
        return self.n_workers if self.n_workers is not None else (os.cpu_count() or 1)

    @property
    def checkpoint_path(self) -> Path | None:
        return None if self.checkpoint is None else Path(self.checkpoint)


@dataclass(frozen=True)
class Settings:
    """One call's options, its execution and its seed, as the stages read them (not public)."""

    options: CheckOptions
    execution: ExecutionOptions
    seed: int

    def __post_init__(self) -> None:
        _int("seed", self.seed, 0)
        if not isinstance(self.options, CheckOptions):
            raise InvalidTypeError(f"options must be a CheckOptions or None, got {type(self.options).__name__}")
        if not isinstance(self.execution, ExecutionOptions):
            raise InvalidTypeError(
                f"execution must be an ExecutionOptions or None, got {type(self.execution).__name__}"
            )

    # the stages read a group as settings.kappa, not settings.options.kappa
    @property
    def model(self) -> ModelOptions:
        return self.options.model

    @property
    def collection(self) -> CollectionOptions:
        return self.options.collection

    @property
    def identification(self) -> IdentificationOptions:
        return self.options.identification

    @property
    def kappa(self) -> KappaOptions:
        return self.options.kappa

    @property
    def learnability(self) -> LearnabilityOptions:
        return self.options.learnability

    @property
    def realisable(self) -> RealisableOptions:
        return self.options.realisable

    @property
    def verdict(self) -> VerdictOptions:
        return self.options.verdict

    def fingerprint(self) -> dict[str, Any]:
        return self.options.fingerprint(self.seed)
