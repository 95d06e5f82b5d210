"""Handing over the fix: the corrected model and the MPC policies a report stands for.

A check that says learning pays has already learnt something: the correction
``m_hat(x, u)`` (:class:`~gym_litmus.fit.correction.ResidualFit`), and the plant check
measured what an MPC that plans with ``f + m_hat`` gains on the real env. This module
hands both over:

- :func:`corrected_model`: the model plus the correction, an ``ApproxModel``
  (:class:`CorrectedApproxModel`) usable wherever a model is: ``check()``, ``MPC``,
  your own CasADi code (``model.f(x, u, w)`` takes SX or MX symbols);
- :func:`save_corrected` / :func:`load_corrected`: the correction as a JSON file that
  carries the fingerprint of the model it corrects;
- :func:`policy`: the nominal or the corrected MPC with SB3's ``predict``
  (:class:`~gym_litmus.control.policy.MPCPolicy`), mapping observations to model states
  as the check did.

A report does not store the user's model, task or ``state_fn`` (they are code, not
data). ``check()`` attaches them to the report it returns (:class:`Handover`,
``report.handover``), left out of equality, JSON and pickles; a report loaded from JSON
has none, so its accessors need ``model=`` (and ``task=``, ``state_fn=`` where the
check had others than the model's and the identity).

File format (:data:`FORMAT` ``"gym_litmus.corrected_model/1"``)
    Strict JSON (as reports are, :func:`~gym_litmus.report.findings.parse_strict_json`):
    an object with ``"format"``; ``"model_fingerprint"``, the
    :func:`~gym_litmus.data.recording.model_fingerprint` of the model the correction was
    learnt on; ``"correction"``, every field of the ``ResidualFit`` (written from its
    dataclass fields, so fields added later carry over); and ``"sha256"``, the SHA-256
    of the canonical JSON of the other three members. Loading checks, in order: the
    JSON, the format, the digest (a file edited or damaged since it was written), each
    field of the fit against its type hint (finite floats, ints, lengths that fit the
    fit's dimensions), and that the fingerprint is the given model's. Nothing in it is
    evaluated or unpickled.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gym_litmus.control.mpc import MPC
from gym_litmus.control.policy import MPCPolicy, PolicyKind
from gym_litmus.control.search import SearchingMPC
from gym_litmus.data.recording import atomic_write, model_fingerprint
from gym_litmus.data.reset import ResetFn
from gym_litmus.errors import (
    CheckpointError,
    InvalidArgumentError,
    InvalidTypeError,
    RecordingError,
    ReportFormatError,
)
from gym_litmus.fit.correction import CorrectedModel, ResidualFit
from gym_litmus.measure.realisable import search_seed, search_spread
from gym_litmus.model.approx import ApproxModel, ControlTask, validate_model
from gym_litmus.report.findings import _load_dataclass, _to_json_value, check_correction, parse_strict_json
from gym_litmus.runtime.seeding import phase_seed
from gym_litmus.type_aliases import SOLVERS, SolverName, StateFn

if TYPE_CHECKING:
    from gym_litmus.report.findings import Findings

__all__ = [
    "FORMAT",
    "CorrectedApproxModel",
    "Handover",
    "attach",
    "corrected_model",
    "handover_of",
    "load_corrected",
    "policy",
    "read_corrected",
    "resolve_model",
    "save_corrected",
]

#: Format tag of a corrected-model file; a file with another tag is refused.
FORMAT = "gym_litmus.corrected_model/1"
#: The names a corrected model takes over from the model it corrects (for reports a person reads).
_NAMES = ("state_names", "state_units", "input_names", "input_units")
#: Where :func:`attach` keeps the handover on a report (an attribute outside the dataclass's fields).
_ATTRIBUTE = "_handover"


@dataclass(frozen=True)
class Handover:
    """What a check used that its report does not store, for handing over its fix.

    Attributes:
        model: The model the check ran on (the user's, or the identified or calibrated one).
        task: The control task the check ran (``task=``, else ``model.task``).
        state_fn: Observation -> model state, as the check's wrapper mapped them (``None``:
            the observation is the state).
        reset_fn: The check's hook to put the env into an initial state, if any.
        observation_space: The env's observation space (tells a batch from one observation).
        action_space: The env's action space (the policy's actions take its dtype).
    """

    model: ApproxModel
    task: ControlTask
    state_fn: StateFn | None = None
    reset_fn: ResetFn | None = None
    observation_space: Any = None
    action_space: Any = None


def attach(report: Findings, handover: Handover | None) -> None:
    """Keep ``handover`` on ``report`` (outside its fields: not compared, serialised or pickled)."""
    if handover is not None and not isinstance(handover, Handover):
        raise InvalidTypeError(f"handover must be a Handover or None, got {type(handover).__name__}")
    object.__setattr__(report, _ATTRIBUTE, handover)


def handover_of(report: Findings) -> Handover | None:
    """The :class:`Handover` ``check()`` attached to ``report``; ``None`` for a loaded or copied report."""
    found = report.__dict__.get(_ATTRIBUTE)
    return found if isinstance(found, Handover) else None


class CorrectedApproxModel(CorrectedModel):
    """The model plus its learnt correction, ``f(x, u, 0) + m_hat(x, u) + w``: an ``ApproxModel``.

    A :class:`~gym_litmus.fit.correction.CorrectedModel` that also takes over the
    model's state and input names and units, so that a report on it reads as one on the
    model. ``w`` is additive on every state (``nw = nx``), ``g`` is the state, and
    ``task`` is the check's task. Pickles as its model, fit and task.
    """

    def __init__(self, model: ApproxModel, fit: ResidualFit, task: ControlTask | None = None) -> None:
        super().__init__(model, fit, task)
        for name in _NAMES:
            value = getattr(model, name, None)
            if value is not None:
                setattr(self, name, value)

    def __reduce__(self) -> tuple[type, tuple[ApproxModel, ResidualFit, ControlTask | None]]:
        return (CorrectedApproxModel, (self.model, self.fit, self.task))


def resolve_model(report: Findings, model: ApproxModel | None) -> ApproxModel:
    """The model a report's fix is for: ``model``, else the one ``check()`` attached; checked against its fingerprint.

    Raises:
        InvalidArgumentError: ``model`` is None and the report holds none (a loaded report).
        InvalidModelError: ``model`` is no model.
        RecordingError: ``model`` is not the model the report was made on (their
            fingerprints differ). A report written before reports carried fingerprints
            (schema /1) cannot tell, and takes ``model`` as given.
    """
    if model is None:
        held = handover_of(report)
        if held is None:
            raise InvalidArgumentError(
                "model is None and this report holds no model (a report loaded from JSON, or a copy): pass model=, "
                "the model the check ran on"
            )
        return held.model
    validate_model(model)
    if report.model_fingerprint is not None:
        mine = model_fingerprint(model)
        if mine != report.model_fingerprint:
            raise RecordingError(
                f"model is not the model this report was made on: its fingerprint {mine} differs from the report's "
                f"{report.model_fingerprint}; pass the model the check ran on"
            )
    return model


def _fit_of(report: Findings) -> ResidualFit:
    if report.correction is None:
        raise InvalidArgumentError(
            "this report has no learnt correction (check() ran with realisable=False): there is no corrected model; "
            "run the check with CheckOptions.of(realisable=True)"
        )
    return report.correction


def _task_of(report: Findings, model: ApproxModel, task: ControlTask | None) -> ControlTask:
    held = handover_of(report)
    if task is None:
        task = held.task if held is not None else getattr(model, "task", None)
    if not isinstance(task, ControlTask):
        raise InvalidArgumentError(
            f"task must be a ControlTask (or model.task must be set), got {type(task).__name__}; pass task=, the "
            "check's task"
        )
    return task


def corrected_model(
    report: Findings, model: ApproxModel | None = None, task: ControlTask | None = None
) -> CorrectedApproxModel:
    """The report's model plus its learnt correction (see :func:`resolve_model` for ``model``).

    Args:
        report: A report with a learnt correction.
        model: The model the check ran on; ``None``: the one ``check()`` attached.
        task: The task the corrected model carries; ``None``: the check's, else ``model.task``.

    Raises:
        InvalidArgumentError: The report has no correction, or no model to correct.
        RecordingError: ``model`` is another model than the report's.
    """
    fit = _fit_of(report)
    base = resolve_model(report, model)
    return CorrectedApproxModel(base, fit, _task_of(report, base, task))


def policy(
    report: Findings,
    kind: PolicyKind = "corrected",
    model: ApproxModel | None = None,
    *,
    task: ControlTask | None = None,
    state_fn: StateFn | None = None,
    observation_space: Any = None,
    solver: SolverName | None = None,
    jit: bool | None = None,
) -> MPCPolicy:
    """The nominal or the corrected MPC of the report, as a policy with SB3's ``predict``.

    The corrected MPC is the plant check's: it plans with the parametric twin of the
    corrected model (:meth:`~gym_litmus.fit.correction.CorrectedModel.parametric`); where
    nothing was learnt it is the nominal MPC, as in the plant check.

    Args:
        report: The report.
        kind: ``"corrected"`` (plans with the model plus the learnt correction) or
            ``"nominal"`` (plans with the model).
        model: The model the check ran on; ``None``: the one ``check()`` attached.
        task: The control task; ``None``: the check's, else ``model.task``.
        state_fn: Observation -> model state; ``None``: the check's (the identity for a
            loaded report).
        observation_space: The env's observation space; ``None``: the check's env's.
        solver: The MPC's solver; ``None``: the check's (``report.options["solver"]``;
            ``"compiled"``, the check's default, for a report that does not record one).
        jit: Compile the MPC to C; ``None``: as the check ran (``report.jit``: C where it
            did and a C compiler is found here, else CasADi's virtual machine).

    Raises:
        InvalidArgumentError: An unknown ``kind`` or ``solver``, no model, or ``"corrected"``
            for a report without a correction.
        RecordingError: ``model`` is another model than the report's.
    """
    if kind not in ("corrected", "nominal"):
        raise InvalidArgumentError(f"kind must be 'corrected' or 'nominal', got {kind!r}")
    solver = report.options.get("solver", "compiled") if solver is None else solver
    if solver not in SOLVERS:
        raise InvalidArgumentError(f"solver must be one of {SOLVERS}, got {solver!r}")
    base = resolve_model(report, model)
    task = _task_of(report, base, task)
    held = handover_of(report)
    dtype = None
    if held is not None:  # the check's way from observations to states, and its env's spaces
        state_fn = held.state_fn if state_fn is None else state_fn
        observation_space = held.observation_space if observation_space is None else observation_space
        dtype = getattr(held.action_space, "dtype", None)
    planner: Any = base
    if kind == "corrected" and not _fit_of(report).null:
        planner = CorrectedApproxModel(base, _fit_of(report), task).parametric()
    if jit is None:  # as the check ran: C where it did (and a compiler is found here), else the VM
        jit = None if report.jit else False
    mpc = MPC(planner, task, solver=solver, state_fn=state_fn, observation_space=observation_space, jit=jit)
    search = None
    if report.plant_searched is not None:  # the verdict's plant check searched: so does its policy
        spread = search_spread(_fit_of(report), int(base.nx), int(base.nu))  # the plant check's, and its draws
        search = SearchingMPC(mpc, spread, search_seed(phase_seed(report.seed, "plant")))
    return MPCPolicy(mpc, kind, np.float32 if dtype is None else dtype, search)


# --- the file --------------------------------------------------------------------------


def _digest(body: dict[str, Any]) -> str:
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(canonical.encode()).hexdigest()


def _body(fingerprint: dict[str, Any], fit: ResidualFit) -> dict[str, Any]:
    correction = {f.name: _to_json_value(getattr(fit, f.name)) for f in dataclasses.fields(fit) if f.init}
    return {"format": FORMAT, "model_fingerprint": _to_json_value(fingerprint), "correction": correction}


def save_corrected(report: Findings, path: str | os.PathLike[str], model: ApproxModel | None = None) -> Path:
    """Write the report's learnt correction to ``path`` as JSON, with its model's fingerprint.

    Args:
        report: A report with a learnt correction.
        path: The file (written atomically: a kill leaves the old file or the new one).
        model: The model the check ran on; ``None``: the one ``check()`` attached.

    Returns:
        The path written.

    Raises:
        InvalidArgumentError: The report has no correction, or no model.
        RecordingError: ``model`` is another model than the report's.
        CheckpointError: ``path`` cannot be written.
    """
    fit = _fit_of(report)
    base = resolve_model(report, model)
    body = _body(model_fingerprint(base), fit)
    text = json.dumps({**body, "sha256": _digest(body)}, indent=1, allow_nan=False) + "\n"
    target = Path(path)
    atomic_write(target, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return target


def read_corrected(text: str | bytes, model: ApproxModel, where: str = "the corrected model") -> ResidualFit:
    """The learnt correction in corrected-model JSON ``text``, checked (see the module docstring).

    Args:
        text: The file's text.
        model: The model it must correct (its fingerprint must be the file's).
        where: What to call the text in messages (the file's name).

    Raises:
        ReportFormatError: Not such a file: not strict JSON, another format, a digest
            that does not match (edited or damaged), a field of the wrong type, a
            non-finite number, or lengths that do not fit; the message names the field.
        RecordingError: The file corrects another model (its fingerprint differs).
    """
    validate_model(model)
    try:
        parsed = parse_strict_json(text, what="corrected model")
    except ReportFormatError as exc:
        raise ReportFormatError(f"{where}: {exc}") from exc
    if not isinstance(parsed, dict):
        raise ReportFormatError(f"{where}: expected a JSON object, got {type(parsed).__name__}")
    expected = {"format", "model_fingerprint", "correction", "sha256"}
    if set(parsed) != expected:
        extra, missing = sorted(set(parsed) - expected), sorted(expected - set(parsed))
        raise ReportFormatError(f"{where}: expected the members {sorted(expected)}; unknown {extra}, missing {missing}")
    if parsed["format"] != FORMAT:
        raise ReportFormatError(f"{where}: format must be {FORMAT!r}, got {parsed['format']!r}")
    body = {k: parsed[k] for k in ("format", "model_fingerprint", "correction")}
    if not isinstance(parsed["sha256"], str) or parsed["sha256"] != _digest(body):
        raise ReportFormatError(
            f"{where}: its sha256 does not match its content: the file was edited or damaged after it was written"
        )
    try:
        fit = _load_dataclass(ResidualFit, parsed["correction"], "correction")
        check_correction(fit, "correction")
    except ReportFormatError as exc:
        raise ReportFormatError(f"{where}: {exc}") from exc
    mine = model_fingerprint(model)
    if parsed["model_fingerprint"] != mine:
        raise RecordingError(
            f"{where} corrects another model: its fingerprint {parsed['model_fingerprint']} differs from model's "
            f"{mine}; load it with the model it was learnt on"
        )
    if (fit.nx, fit.nu) != (mine["nx"], mine["nu"]):  # the digest makes this impossible short of a forged file
        raise ReportFormatError(
            f"{where}: correction.nx, nu = {fit.nx}, {fit.nu}; the model has {mine['nx']}, {mine['nu']}"
        )
    return fit


def load_corrected(
    path: str | os.PathLike[str], model: ApproxModel, task: ControlTask | None = None
) -> CorrectedApproxModel:
    """The corrected model saved by :func:`save_corrected` (``report.save_corrected``), for ``model``.

    Args:
        path: The file.
        model: The model the correction was learnt on: its fingerprint must be the file's.
        task: The task the corrected model carries (``model.task`` by default).

    Raises:
        CheckpointError: ``path`` cannot be read.
        ReportFormatError: The file is damaged, edited or not a corrected model (see :func:`read_corrected`).
        RecordingError: The file corrects another model.
    """
    source = Path(path)
    try:
        raw = source.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"cannot read {str(source)!r}: {exc.strerror or exc}") from exc
    fit = read_corrected(raw, model, where=repr(str(source)))
    return CorrectedApproxModel(model, fit, task)
