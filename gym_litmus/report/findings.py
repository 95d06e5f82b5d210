"""``Findings``: what the litmus test measured, and its verdict, as data (no views).

:class:`~gym_litmus.report.litmus_report.LitmusReport` is this with its views (words,
figures, HTML); everything that reads or writes a report's data works on ``Findings``.

JSON format (:data:`SCHEMA_VERSION` ``"gym_litmus.report/2"``; ``/1`` files still load)
    :meth:`Findings.to_json` writes strict JSON (RFC 8259): an object with
    ``"schema"``, one member per field of the report (nested dataclasses as objects,
    tuples as arrays) and ``"summary"``, the derived headline figures (verdict, kappa,
    rho, ...) for readers that do not load the report. JSON has no infinity or NaN, so a
    non-finite float is written as one of the strings ``"Infinity"``, ``"-Infinity"``
    and ``"NaN"``. No float field ever holds a string, so this is unambiguous, and the
    infinities round-trip exactly (``null`` is not used for them: it already means
    ``None`` in the optional fields). No field may be NaN, so a report holding one is
    written (as ``"NaN"``, still JSON) but refused on load.

    :meth:`Findings.from_json` is strict too: it refuses the non-standard literals
    ``NaN``/``Infinity``, an object with a key twice (which JSON parsers resolve each their
    own way), nesting deeper than :data:`MAX_JSON_DEPTH`, and checks every field against the
    dataclasses' type hints (see :meth:`Findings.from_dict`), raising
    :class:`~gym_litmus.errors.ReportFormatError` with the path of the offending field.
    Every field must be present, except those added to ``/2`` later (:data:`ADDED_LATER`:
    ``KnowledgeAdvantage.decided``, ``SolverStats.n_c_episodes`` and ``n_vm_episodes``,
    ``ModelCheck.state_names``, the lost-loop counts and bounds, ``FigureData.plant_traces``),
    which reports written before them lack; they load with their defaults.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import re
import types
import typing
from contextvars import ContextVar
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, TypeVar, Union

import numpy as np

from gym_litmus.control.mpc import SolverStats
from gym_litmus.errors import ReportFormatError
from gym_litmus.fit.calibration import CalibrationSummary
from gym_litmus.fit.correction import ResidualFit
from gym_litmus.measure.identify import BoxConcentration
from gym_litmus.measure.knowledge import KnowledgeAdvantage
from gym_litmus.measure.learnability import Learnability, ResidualColumn
from gym_litmus.measure.preflight import ModelCheck
from gym_litmus.measure.realisable import LearnableGain, PlantGain, planner_fails
from gym_litmus.measure.sanity import Sanity
from gym_litmus.model.disturbance import DisturbanceSet
from gym_litmus.model.names import VariableNames
from gym_litmus.report.figure_data import FigureData
from gym_litmus.report.format import change_interval, cost_change, pct
from gym_litmus.type_aliases import Verdict

if TYPE_CHECKING:  # pandas only where a frame is made: a check needs none (0.4 s to import)
    import pandas as pd

__all__ = ["Findings", "NON_FINITE_FIELDS", "SCHEMA_VERSION", "VERDICTS", "check_correction", "parse_strict_json"]

#: The verdicts a report can give, from "do not train" to "train".
VERDICTS: tuple[Verdict, ...] = (
    "model-based-sufficient",
    "rl-unlikely-to-help",
    "rl-recommended",
    "model-based-sufficient-after-calibration",
)

#: The format :meth:`Findings.to_dict` writes and :meth:`Findings.from_dict` reads.
#: Bump it whenever a field is added, removed, renamed or changes meaning.
SCHEMA_VERSION = "gym_litmus.report/2"

#: Earlier formats that :meth:`Findings.from_dict` still reads. ``/1`` restated five options
#: as fields of their own; ``/2`` keeps every option once, in ``options``.
_SCHEMA_1 = "gym_litmus.report/1"

#: Fields added with ``/2`` (all optional): a ``/1`` report loads with them ``None``.
_ADDED_IN_2 = ("collection_mode", "model_fingerprint", "env_identity")

#: The options a report reads itself (its verdict, words and figures), with their JSON types.
_READ_OPTIONS: dict[str, type] = {
    "w_center": str,
    "w_quantile": float,
    "w_sampling": str,
    "irreducible_sampling": str,
    "kappa_threshold": float,
}

#: The fields that may hold an infinity, as ``(dataclass, field name)`` (for a tuple, each
#: element); every other float of a report must be finite, and none may be NaN (nothing
#: in the litmus test leaves one undefined). Standard errors and normal intervals are
#: infinite from fewer than two scenarios or episodes; a t-statistic is infinite for a
#: residual whose batch means do not vary; a tail widening is infinite where the inner
#: quantile box has zero width.
NON_FINITE_FIELDS: frozenset[tuple[type, str]] = frozenset(
    {
        (KnowledgeAdvantage, "stderr"),
        (KnowledgeAdvantage, "ci_low"),
        (KnowledgeAdvantage, "ci_high"),
        (LearnableGain, "ci_low"),
        (LearnableGain, "ci_high"),
        (PlantGain, "ci_low"),
        (PlantGain, "ci_high"),
        (PlantGain, "true_ci_low"),
        (PlantGain, "true_ci_high"),
        (ResidualColumn, "t_stat"),
        (BoxConcentration, "tail_widening"),
        (CalibrationSummary, "stderrs"),
    }
)

_R = TypeVar("_R", bound="Findings")

#: The class :meth:`Findings.from_dict` is building: its nested reports are of it too.
_REPORT_CLASS: ContextVar[type] = ContextVar("report_class")

# JSON has no literal for these; strings are unambiguous because no float field holds one.
_INFINITY, _NEG_INFINITY, _NAN = "Infinity", "-Infinity", "NaN"
_FROM_STRING = {_INFINITY: math.inf, _NEG_INFINITY: -math.inf}
# The members of the serialised report that are not dataclass fields.
_SCHEMA_KEY, _SUMMARY_KEY = "schema", "summary"


def _to_json_value(value: Any) -> Any:
    """``value`` with tuples as lists and non-finite floats as their strings, ready for strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return _NAN if math.isnan(value) else (_INFINITY if value > 0 else _NEG_INFINITY)
    if isinstance(value, dict):
        return {k: _to_json_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_json_value(v) for v in value]
    return value


# An indented JSON array holding only numbers (and null, true, false). The newline after
# "[" is what indentation writes and what no JSON string holds, so no string is touched.
_NUMBER_ARRAY = re.compile(r"\[\n[ \t\n\-+.,0-9eEnulltruefas]*\]")


def _one_line(match: re.Match[str]) -> str:
    return "[" + ", ".join(item.strip() for item in match.group(0)[1:-1].split(",")) + "]"


def _pct(value: float) -> str:
    """A fraction as a percentage, as the printed report writes it (``0 %``, never ``-0.0 %``)."""
    return pct(value)


def _fail(path: str, message: str) -> ReportFormatError:
    return ReportFormatError(f"{path or 'report'}: {message}")


def _show(value: Any) -> str:
    """``repr(value)``, cut short: an error message should not print a 10,000-element list."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


@functools.cache
def _field_types(cls: type) -> tuple[tuple[str, Any, bool], ...]:
    """Per init field of dataclass ``cls``: its name, resolved type hint, and whether it may be infinite."""
    # the modules use ``from __future__ import annotations``: the hints are strings until resolved
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name], (cls, f.name) in NON_FINITE_FIELDS) for f in dataclasses.fields(cls) if f.init)


def _load_float(value: Any, path: str, infinite_ok: bool) -> float:
    if isinstance(value, str) and infinite_ok and value in _FROM_STRING:
        return _FROM_STRING[value]
    # bool is an int in Python, but true is no number in a report
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        try:
            out = float(value)
        except OverflowError:  # an int beyond the float range would not round-trip
            out = math.nan
        if math.isfinite(out) or (infinite_ok and not math.isnan(out)):
            return out
    if infinite_ok:
        raise _fail(path, f"expected a number, {_INFINITY!r} or {_NEG_INFINITY!r}, got {_show(value)}")
    raise _fail(path, f"expected a finite number, got {_show(value)}")


def _load(tp: Any, value: Any, path: str, infinite_ok: bool = False) -> Any:
    """``value`` (parsed JSON) checked against type hint ``tp`` and turned into it.

    Raises:
        ReportFormatError: ``value`` does not fit ``tp``; the message starts with ``path``.
    """
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if tp is Findings:  # a nested report (``calibrated``) is of the class being loaded
        tp = _REPORT_CLASS.get()
    if dataclasses.is_dataclass(tp):
        return _load_dataclass(typing.cast(type, tp), value, path)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:
            return _load(options[0], value, path, infinite_ok)
        for option in options:  # no field has such a union yet; the first that fits wins
            try:
                return _load(option, value, path, infinite_ok)
            except ReportFormatError:
                pass
        raise _fail(path, f"expected {tp}, got {_show(value)}")
    if origin is Literal:
        if isinstance(value, str) and value in args:
            return value
        raise _fail(path, f"expected one of {', '.join(map(repr, args))}, got {_show(value)}")
    if tp is float:
        return _load_float(value, path, infinite_ok)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _fail(path, f"expected true or false, got {_show(value)}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _fail(path, f"expected an integer, got {_show(value)}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise _fail(path, f"expected a string, got {_show(value)}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise _fail(path, f"expected an array, got {_show(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            kinds = (args[0],) * len(value)
        elif len(args) != len(value):
            raise _fail(path, f"expected an array of {len(args)} elements, got {len(value)}")
        else:
            kinds = args
        return tuple(
            _load(k, v, f"{path}[{i}]", infinite_ok) for i, (k, v) in enumerate(zip(kinds, value, strict=True))
        )
    if origin is dict:
        if not isinstance(value, dict):
            raise _fail(path, f"expected an object, got {_show(value)}")
        key_type, value_type = args
        return {
            _load(key_type, k, path, infinite_ok): _load(value_type, v, _join(path, str(k)), infinite_ok)
            for k, v in value.items()
        }
    raise ReportFormatError(f"{path}: no loader for the type hint {tp!r}")  # a field of a type added without one


#: Fields added after schema /2 was first written, with defaults that say what older
#: reports meant: a report without them loads with the default.
ADDED_LATER = frozenset(
    {
        (KnowledgeAdvantage, "decided"),
        (KnowledgeAdvantage, "not_needed"),
        (SolverStats, "n_c_episodes"),
        (SolverStats, "n_vm_episodes"),
        # lost loops (gym_litmus.control.lost): older reports ran without a bound
        (KnowledgeAdvantage, "cost_bound"),
        (KnowledgeAdvantage, "n_lost_nominal"),
        (KnowledgeAdvantage, "n_lost_oracle"),
        (LearnableGain, "cost_bound"),
        (LearnableGain, "n_lost_nominal"),
        (LearnableGain, "n_lost_learnt"),
        (PlantGain, "cost_bound"),
        (PlantGain, "n_lost_nominal"),
        (PlantGain, "n_lost_learnt"),
        (Sanity, "loops_distrusted"),
        # the correction's taper and hinges (gym_litmus.fit.correction): older fits had neither
        (ResidualFit, "z_low"),
        (ResidualFit, "z_high"),
        (ResidualFit, "knots"),
        # the control-affine family (gym_litmus.fit.correction.FAMILIES): older fits were full
        (ResidualFit, "family"),
        (ModelCheck, "state_names"),
        # the plant check's episodes, kept for the figures (older reports replayed a "learnt" loop instead)
        (FigureData, "plant_traces"),
    }
)


#: Fields of the report itself (:class:`Findings` and its subclasses) added after schema /2
#: was first written, as :data:`ADDED_LATER`'s.
REPORT_ADDED_LATER = frozenset(
    {
        # the searched plant check (gym_litmus.control.search): older reports never ran one
        "plant_searched",
    }
)


def _added_later(cls: type, name: str) -> bool:
    """Whether field ``name`` of ``cls`` may be missing from a report written before it existed."""
    return (cls, name) in ADDED_LATER or (name in REPORT_ADDED_LATER and issubclass(cls, Findings))


def _load_dataclass(cls: type, value: Any, path: str, extra: frozenset[str] = frozenset()) -> Any:
    """An instance of dataclass ``cls`` from a dict with exactly its init fields (plus ``extra``, ignored)."""
    if not isinstance(value, dict):
        raise _fail(path, f"expected an object ({cls.__name__}), got {_show(value)}")
    fields = _field_types(cls)
    names = [name for name, _, _ in fields]  # a list: the first missing one is reported in field order
    unknown = [k for k in value if k not in names and k not in extra]
    if unknown:
        raise _fail(_join(path, str(unknown[0])), f"unknown field of {cls.__name__}")
    # a field added within schema /2 may be missing from reports written before it: it takes its default
    missing = [name for name in names if name not in value and not _added_later(cls, name)]
    if missing:
        raise _fail(_join(path, missing[0]), f"missing field of {cls.__name__}")
    present = [(name, tp, infinite_ok) for name, tp, infinite_ok in fields if name in value]
    kwargs = {name: _load(tp, value[name], _join(path, name), infinite_ok) for name, tp, infinite_ok in present}
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:  # the dataclass's own checks (DisturbanceSet: lower <= upper)
        raise _fail(path, str(exc)) from exc


def _from_schema_1(d: dict[str, Any]) -> dict[str, Any]:
    """A ``/1`` report as ``/2``: its five option fields gathered into ``options`` (nested reports too)."""
    out = dict(d)
    defaults = {"w_quantile": 0.0, "w_sampling": "uniform", "irreducible_sampling": "empirical"}
    options = {}
    for name in _READ_OPTIONS:
        if name in out:
            options[name] = out.pop(name)
        elif name in defaults:  # fields with a default in /1
            options[name] = defaults[name]
    out["options"] = options
    for name in _ADDED_IN_2:  # fields added with /2, which a /1 file cannot hold
        out.setdefault(name, None)
    if isinstance(out.get("calibrated"), dict):
        out["calibrated"] = _from_schema_1(out["calibrated"])
    return out


def _check_options(report: Findings, path: str) -> None:
    """The options the report reads itself are there, of their JSON type (and nested reports' too)."""
    for name, kind in _READ_OPTIONS.items():
        where = _join(_join(path, "options"), name)
        if name not in report.options:
            raise _fail(where, "missing")
        value = report.options[name]
        if kind is float:
            _load_float(value, where, infinite_ok=False)
        elif not isinstance(value, kind):
            raise _fail(where, f"expected a string, got {_show(value)}")
    if report.calibrated is not None:
        _check_options(report.calibrated, _join(path, "calibrated"))


def _check_lengths(report: Findings) -> None:
    """Tuples that describe the same components have the lengths the report's dimensions imply."""
    nw = len(report.W.lower)
    need: list[tuple[str, int, tuple[int, ...]]] = []
    if report.w_concentration is not None:
        c = report.w_concentration
        need += [
            ("w_concentration.n_at_lower", len(c.n_at_lower), (nw,)),
            ("w_concentration.n_at_upper", len(c.n_at_upper), (nw,)),
            ("w_concentration.tail_widening", len(c.tail_widening), (nw,)),
            ("w_concentration.std", len(c.std), (0, nw)),
        ]
    if report.model_check is not None:
        m = report.model_check
        need += [
            ("model_check.nw", m.nw, (nw,)),
            ("model_check.prediction_rms", len(m.prediction_rms), (m.nx,)),
            ("model_check.step_rms", len(m.step_rms), (m.nx,)),
            ("model_check.state_names", len(m.state_names), (0, m.nx)),
        ]
    if report.correction is not None:
        need += _correction_lengths(report.correction, "correction")
    need += [(f"learnability.columns[{i}].index", c.index, (i,)) for i, c in enumerate(report.learnability.columns)]
    _require_lengths(need)


def _correction_lengths(fit: ResidualFit, path: str) -> list[tuple[str, int, tuple[int, ...]]]:
    """``(path, length, allowed lengths)`` of each tuple of ``fit`` that the fit's dimensions fix."""
    nz = fit.nx + fit.nu
    # the features of correction._features: 1, z, the products z_i z_j of the family, one bump
    # per centre, one hinge per knot of each input
    n_knots = len(fit.knots[0]) if fit.knots else 0
    n_features = 1 + nz + fit.n_pairs + len(fit.centres) + nz * n_knots
    return [
        (f"{path}.z_mean", len(fit.z_mean), (nz,)),
        (f"{path}.z_scale", len(fit.z_scale), (nz,)),
        (f"{path}.z_low", len(fit.z_low), (0, nz)),
        (f"{path}.z_high", len(fit.z_high), (len(fit.z_low),)),
        (f"{path}.knots", len(fit.knots), (0, nz)),
        *((f"{path}.knots[{i}]", len(k), (n_knots,)) for i, k in enumerate(fit.knots)),
        *((f"{path}.centres[{i}]", len(c), (fit.bump_dims,)) for i, c in enumerate(fit.centres)),
        (f"{path}.coef", len(fit.coef), (n_features,)),
        *((f"{path}.coef[{i}]", len(row), (fit.nx,)) for i, row in enumerate(fit.coef)),
        (f"{path}.cv_r2", len(fit.cv_r2), (fit.nx,)),
        (f"{path}.residual_std", len(fit.residual_std), (fit.nx,)),
        (f"{path}.leftover_std", len(fit.leftover_std), (fit.nx,)),
        (f"{path}.lag1", len(fit.lag1), (0, fit.nx)),
    ]


def _require_lengths(need: list[tuple[str, int, tuple[int, ...]]]) -> None:
    for path, got, allowed in need:
        if got not in allowed:
            raise _fail(path, f"expected {' or '.join(map(str, allowed))} (a length or index), got {got}")


def check_correction(fit: ResidualFit, path: str = "correction") -> None:
    """Refuse a loaded residual fit whose tuples do not have the lengths its dimensions imply.

    The check :meth:`Findings.from_dict` runs on ``report.correction``, for files that hold
    a fit alone (:mod:`gym_litmus.report.handover`).

    Raises:
        ReportFormatError: The first tuple of the wrong length, by its path.
    """
    _require_lengths(_correction_lengths(fit, path))


#: Deepest nesting of arrays and objects :meth:`Findings.from_json` reads. A report
#: nests about 6 deep; the limit stays far below Python's recursion limit, which the JSON
#: parser and the checks of the parsed value would otherwise run into.
MAX_JSON_DEPTH = 32
#: A JSON string literal (escapes included), skipped when measuring the nesting. An
#: unterminated one runs to the end of the text: every match succeeds at its first try, so
#: the scan stays linear on any text.
_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.?)*"?', re.DOTALL)
_NOT_BRACKET = re.compile(r"[^\[\]{}]+")


def _json_depth(text: str) -> int:
    """How deep the arrays and objects of JSON ``text`` nest, brackets inside strings aside.

    Linear in the text and without recursion, so it runs before the parser sees a
    100,000-deep nesting. On text that is not JSON the count may be off; the parser then
    refuses it anyway.
    """
    brackets = _NOT_BRACKET.sub("", _JSON_STRING.sub("", text))
    return max(itertools.accumulate(1 if c in "[{" else -1 for c in brackets), default=0)


class _Constant:
    """What ``from_json`` parses ``NaN``, ``Infinity`` and ``-Infinity`` to, so that the error names the field."""

    __slots__ = ("literal",)

    def __init__(self, literal: str) -> None:
        self.literal = literal


class _DuplicateKeys(dict[str, Any]):
    """What ``from_json`` parses an object with a repeated key to, so that the error names the object."""

    def __init__(self, pairs: list[tuple[str, Any]], key: str) -> None:
        super().__init__(pairs)
        self.key = key


def _object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``object_pairs_hook`` of ``from_json``: a dict, marked where a key comes twice."""
    seen: set[str] = set()
    for key, _ in pairs:
        if key in seen:
            return _DuplicateKeys(pairs, key)
        seen.add(key)
    return dict(pairs)


def _find_constant(value: Any, path: str) -> tuple[str, str] | None:
    """The path of the first non-JSON literal or repeated key in parsed ``value``, and what is wrong there."""
    if isinstance(value, _Constant):
        return path, (
            f"{value.literal} is not JSON (strict parsers reject it); a report writes non-finite numbers as the "
            f"strings {_INFINITY!r}, {_NEG_INFINITY!r} and {_NAN!r}"
        )
    if isinstance(value, _DuplicateKeys):
        return path, (
            f"duplicate key {value.key!r}: an object may hold each key once (JSON parsers disagree on which "
            "value wins; a report never writes one twice)"
        )
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, item in items:
        found = _find_constant(item, _join(path, key) if isinstance(key, str) else f"{path}[{key}]")
        if found is not None:
            return found
    return None


def parse_strict_json(text: str | bytes, what: str = "report") -> Any:
    """Parse ``text`` as strict JSON: no ``NaN``/``Infinity`` literals, no key twice, nesting bounded.

    Args:
        text: The JSON text (bytes are decoded as :func:`json.loads` decodes them).
        what: What the text should be, for the messages (``"report"``).

    Raises:
        ReportFormatError: ``text`` is not JSON, holds a non-standard literal or an object
            with a key twice (named by its path), or nests deeper than :data:`MAX_JSON_DEPTH`.
    """
    try:
        if isinstance(text, (bytes, bytearray)):  # as json.loads decodes bytes
            raw = bytes(text)
            text = raw.decode(json.detect_encoding(raw), "surrogatepass")
        depth = _json_depth(text) if isinstance(text, str) else 0
    except ValueError as exc:  # UnicodeDecodeError
        raise ReportFormatError(f"not JSON: {exc}") from exc
    if depth > MAX_JSON_DEPTH:
        raise ReportFormatError(
            f"not a {what}: arrays and objects nested {depth} deep; a {what} nests at most {MAX_JSON_DEPTH} deep"
        )
    try:
        parsed = json.loads(text, parse_constant=_Constant, object_pairs_hook=_object)
        found = _find_constant(parsed, "")
    except RecursionError as exc:  # a nesting the depth count missed: refused, typed, not a crash
        raise ReportFormatError(
            f"not a {what}: arrays and objects nested too deep to read (a {what} nests at most {MAX_JSON_DEPTH} deep)"
        ) from exc
    except ValueError as exc:  # json.JSONDecodeError
        raise ReportFormatError(f"not JSON: {exc}") from exc
    if found is not None:
        raise _fail(*found)
    return parsed


@dataclass(frozen=True)
class Findings:
    """Everything the litmus test measured, and the verdict it implies.

    Attributes:
        knowledge: Part 1, the knowledge advantage kappa with its interval and history.
        learnability: Part 2, rho with its permutation null, and the bias finding.
        W: The identified disturbance set.
        options: Every option that decides the result, by its flat name, JSON-ready
            (:meth:`gym_litmus.pipeline.options.CheckOptions.fingerprint`, the seed aside);
            ``w_center``, ``w_quantile``, ``w_sampling``, ``irreducible_sampling`` and
            ``kappa_threshold`` are read as attributes too.
        max_containment_violation: Largest distance of a measured ``w`` outside W.
        n_trajectories: Measured trajectories used.
        n_samples: Measured transitions used.
        initial_states_from_x0: Whether collected episodes started from X0 draws.
        collection_solver: MPC solver stats of the data-collection policy.
        timings: Wall seconds per phase (left out of equality: the same seed gives an
            equal report).
        seed: The root seed.
        versions: Package versions.
        env_id: The env's registered id, if any.
        jit: Whether the MPC's QP data ran as compiled C (:mod:`gym_litmus.control.jit`).
        model_check: The pre-flight :class:`~gym_litmus.measure.preflight.ModelCheck`.
        sanity: Sanity figures of the data, W and the kappa loops
            (:class:`~gym_litmus.measure.sanity.Sanity`).
        reset_method: How episodes were started in X0 (:data:`~gym_litmus.data.reset.RESET_METHODS`).
        w_conformance: Fraction of the measured transitions whose disturbance lies in W.
        w_concentration: How few transitions set each bound of the box
            (:class:`~gym_litmus.measure.identify.BoxConcentration`).
        correction: The residual fit ``m_hat(x, u)`` (:mod:`gym_litmus.fit.correction`).
        learnable: ``kappa_learnable``: the learnt correction's gain on the model.
        irreducible: ``kappa_irreducible``: the paper's kappa on what the fit leaves.
        plant: The learnt correction's gain on the real env (the plant check).
        plant_searched: The plant check again, in the same episodes, with both MPCs
            searching (:class:`~gym_litmus.control.search.SearchingMPC`): run where the MPC
            fails on the learnt model itself (:attr:`planner_fails_on_correction`), and
            then the figure the verdict follows.
        figures: What the figures need beyond the numbers (a sample of the data, the
            replayed closed loops, the names of states and inputs;
            :class:`~gym_litmus.report.figure_data.FigureData`); left out of equality, so that
            reports stay comparable.
        calibration: The parameters ``check(..., calibrate=True)`` fitted
            (:class:`~gym_litmus.fit.calibration.CalibrationSummary`).
        calibrated: The whole test again on the calibrated model, on the same data and
            seeds; the verdict follows it.
        model_source: ``"given"``, or how the model was identified when ``check()`` got
            none (``"identified: linear least squares ..."``, :func:`gym_litmus.fit_model`).
        model_fingerprint: The model's dimensions and a hash of its traced ``f`` and ``g``
            (:func:`gym_litmus.data.recording.model_fingerprint`): the SB3 gate refuses a
            report of another model.
        env_identity: The env's id, keyword arguments and spaces
            (:func:`gym_litmus.data.recording.env_identity`): the gate refuses a report of
            another env.
        collection_mode: How the collected episodes ran: ``"lockstep"``, or ``"sequential: <why>"``
            (:attr:`gym_litmus.data.collect.CollectionSummary.mode`; the recording is the same
            either way, so it is left out of equality).
    """

    knowledge: KnowledgeAdvantage
    learnability: Learnability
    W: DisturbanceSet
    options: dict[str, Any]
    max_containment_violation: float
    n_trajectories: int
    n_samples: int
    initial_states_from_x0: bool
    collection_solver: SolverStats
    timings: dict[str, float] = field(compare=False)
    seed: int
    versions: dict[str, str]
    env_id: str | None = None
    jit: bool = False
    model_check: ModelCheck | None = None
    sanity: Sanity | None = None
    reset_method: str | None = None
    w_conformance: float = 1.0
    w_concentration: BoxConcentration | None = None
    correction: ResidualFit | None = None
    learnable: LearnableGain | None = None
    irreducible: KnowledgeAdvantage | None = None
    plant: PlantGain | None = None
    plant_searched: PlantGain | None = None
    figures: FigureData | None = field(default=None, compare=False)
    calibration: CalibrationSummary | None = None
    calibrated: Findings | None = None
    model_source: str = "given"
    model_fingerprint: dict[str, Any] | None = None
    env_identity: dict[str, Any] | None = None
    collection_mode: str | None = field(default=None, compare=False)

    # --- the options it reads ---------------------------------------------------------
    @property
    def w_center(self) -> str:
        """How W's centre was chosen (``"identified"`` or ``"zero"``)."""
        return str(self.options["w_center"])

    @property
    def w_quantile(self) -> float:
        """Tail fraction trimmed from W (0: the paper's smallest box)."""
        return float(self.options["w_quantile"])

    @property
    def w_sampling(self) -> str:
        """How the kappa loops drew w (:mod:`gym_litmus.model.sampling`)."""
        return str(self.options["w_sampling"])

    @property
    def irreducible_sampling(self) -> str:
        """How the kappa_irreducible loops drew what the fit leaves."""
        return str(self.options["irreducible_sampling"])

    @property
    def kappa_threshold(self) -> float:
        """kappa below which model-based control is judged sufficient."""
        return float(self.options["kappa_threshold"])

    # --- headline numbers ---------------------------------------------------------
    @property
    def kappa(self) -> float:
        return self.knowledge.kappa

    @property
    def kappa_ci(self) -> tuple[float, float]:
        return (self.knowledge.ci_low, self.knowledge.ci_high)

    @property
    def rho(self) -> float:
        return self.learnability.rho

    @property
    def rho_null(self) -> float:
        return self.learnability.rho_null

    @property
    def bias_detected(self) -> bool:
        return self.learnability.bias_detected

    @property
    def warnings(self) -> tuple[str, ...]:
        """Every doubt the pre-flight and the sanity checks raised, and the report's own, in words."""
        out: tuple[str, ...] = ()
        if self.model_check is not None:
            out += self.model_check.warnings
        if self.sanity is not None:
            out += self.sanity.warnings
        return out + self.doubts

    @property
    def doubts(self) -> tuple[str, ...]:
        """The report's own doubts about its verdict, in words (a part of :attr:`warnings`)."""
        if not (self.planner_fails_on_correction and self.learnable is not None):
            return ()
        fails = (
            f"The MPC that plans with the learnt correction costs {1 - self.learnable.kappa:.3g}x what the nominal "
            "MPC costs on the learnt model itself (kappa_learnable's 95 % interval lies below "
            f"-{_pct(self.kappa_threshold)}), the very dynamics it plans with: its solver fails on them, as it does "
            "where a kink or flat region in the input (a deadzone) hides the effect of small inputs."
        )
        p = self.plant_searched
        if p is not None:
            return (
                f"{fails} So the plant check ran again, in the same episodes, with a planner that searches (each "
                "solve also starts from the best of a cross-entropy search over input sequences on the same model, "
                f"for the nominal and the corrected MPC alike): there the learnt correction {cost_change(p.gain)} "
                f"({change_interval(p.gain, p.ci_low, p.ci_high)}; with the check's MPC it "
                f"{cost_change(self.plant_gain or 0.0)}), and the verdict follows that figure. kappa_learnable and "
                "kappa_irreducible measure the failing solver and do not enter it; a controller that plans better "
                "still may realise more.",
            )
        return (
            f"{fails} The gains measured with that MPC measure its solver, not what learning can realise: a learner, "
            "or a controller that compensates the nonlinearity, may realise more (the paper's kappa is "
            f"{_pct(self.kappa)}). If you know the nonlinearity, compensate it in the env (an action wrapper that "
            "inverts it) and check again; otherwise an RL agent is the way to find out.",
        )

    @property
    def n_scenarios(self) -> int:
        return self.knowledge.n_scenarios

    @property
    def paper_verdict(self) -> Verdict:
        """The paper's verdict: ``"model-based-sufficient"`` when kappa < kappa_threshold;
        otherwise ``"rl-recommended"`` if the uncertainty is learnable (rho or a bias),
        else ``"rl-unlikely-to-help"``."""
        if self.kappa < self.kappa_threshold:
            return "model-based-sufficient"
        return "rl-recommended" if self.learnability.learnable else "rl-unlikely-to-help"

    @property
    def kappa_learnable(self) -> float | None:
        """What a correction learnt from the data gains, on the model (None without the split)."""
        return None if self.learnable is None else self.learnable.kappa

    @property
    def kappa_irreducible(self) -> float | None:
        """The paper's kappa on what the learnt correction leaves (None without the split)."""
        return None if self.irreducible is None else self.irreducible.kappa

    @property
    def plant_gain(self) -> float | None:
        """The learnt correction's gain measured on the real env (None without the plant check)."""
        return None if self.plant is None else self.plant.gain

    @property
    def realisable_plant(self) -> PlantGain | None:
        """The plant check the verdict follows: the searched one where it ran, else the plant check."""
        return self.plant_searched if self.plant_searched is not None else self.plant

    @property
    def realisable_gain(self) -> float | None:
        """What learning could realise: :attr:`realisable_plant`'s gain where measured, else ``kappa_learnable``."""
        plant = self.realisable_plant
        return plant.gain if plant is not None else self.kappa_learnable

    @property
    def verdict(self) -> Verdict:
        """What to do, from what a learner could realise (the paper's verdict without the split).

        ``"rl-recommended"`` when the realisable gain (the plant gain, else
        ``kappa_learnable``; the searched plant gain where the MPC fails on the learnt
        model) reaches ``kappa_threshold``: learning from (x, u) pays.
        Otherwise ``"rl-unlikely-to-help"`` when ``kappa_irreducible`` does: knowing
        the future would pay, but what is left after learning cannot be learnt. Otherwise
        ``"model-based-sufficient"``.

        Where the kappa loops do not represent the plant (:attr:`loops_distrusted`), the
        verdict follows the gain measured on the plant alone: ``"rl-recommended"`` when it
        reaches the threshold, else ``"model-based-sufficient"`` (kappa_irreducible comes
        from the same distrusted loops, so it cannot make ``"rl-unlikely-to-help"``). So
        too where the searched plant check ran: kappa_irreducible's loops plan with the
        MPC that fails on the learnt model.

        With a calibration (``check(..., calibrate=True)``) the test on the calibrated
        model decides; when it says ``"model-based-sufficient"`` and the model as given
        did not, the verdict is ``"model-based-sufficient-after-calibration"``: fit the
        parameters (``report.calibration``) and use MPC. ``passed`` stays False then.
        """
        if self.calibrated is not None:
            # the calibrated model explains the same data better, so its test decides
            after = self.calibrated.verdict
            if after == "model-based-sufficient" and self.uncalibrated_verdict != "model-based-sufficient":
                return "model-based-sufficient-after-calibration"
            return after
        return self.uncalibrated_verdict

    @property
    def uncalibrated_verdict(self) -> Verdict:
        """The verdict on the model as given (without ``check(..., calibrate=True)``'s second test)."""
        realisable = self.realisable_gain
        if realisable is None or self.irreducible is None:
            return self.paper_verdict
        if realisable >= self.kappa_threshold:
            return "rl-recommended"
        if self.loops_distrusted or self.plant_searched is not None:
            return "model-based-sufficient"
        if self.irreducible.kappa >= self.kappa_threshold:
            return "rl-unlikely-to-help"
        return "model-based-sufficient"

    @property
    def loops_distrusted(self) -> bool:
        """The kappa loops do not represent the plant, and the plant check ran: the verdict follows the plant.

        See :attr:`gym_litmus.measure.sanity.Sanity.loops_distrusted`.
        """
        return self.plant is not None and self.sanity is not None and self.sanity.loops_distrusted

    @property
    def irreducible_unsettled(self) -> bool:
        """The verdict rests on kappa_irreducible's side of the threshold, which it neither settled nor decided.

        True where the realisable gain is below the threshold, the kappa loops are trusted
        (so kappa_irreducible chooses between ``"rl-unlikely-to-help"`` and
        ``"model-based-sufficient"``), and its sampling hit ``max_batches`` without
        converging or deciding its side: the headline then says the verdict is provisional.
        """
        irr, gain = self.irreducible, self.realisable_gain
        if irr is None or gain is None or gain >= self.kappa_threshold or self.loops_distrusted:
            return False
        if self.plant_searched is not None:
            return False
        return not (irr.converged or irr.decided or irr.not_needed)

    @property
    def planner_fails_on_correction(self) -> bool:
        """The MPC fails on the learnt model itself: the realisable gains are lower bounds.

        In kappa_learnable's loops the plant is ``f + m̂ + e``, and the learnt MPC plans
        with ``f + m̂``: it knows the very dynamics it runs on, up to the leftovers. An MPC
        that finds its optimum there cannot cost more than the nominal one, which plans
        with a wrong model, by more than horizon effects and noise; where it costs more by
        the threshold's share, with 95 % confidence, its solver fails on the learnt
        dynamics (a deadzone: inside it the model shows no effect of a small input, so
        the plans never push). The MPC-based gains (kappa_learnable, kappa_irreducible,
        the plant gain) then measure that solver, not what learning can realise. The
        verdict still follows them, so the check errs on the side it can afford (not
        recommending training); the report says so in its warnings and its first screen.
        """
        lg, fit = self.learnable, self.correction
        return lg is not None and fit is not None and planner_fails(lg, fit, self.kappa_threshold)

    @property
    def learnt_lost(self) -> str:
        """Where the learnt correction lost the system (its loops passed the cost bound), in words; "" if nowhere."""
        parts = []
        if self.learnable is not None and self.learnable.n_lost_learnt > self.learnable.n_lost_nominal:
            parts.append(f"{self.learnable.n_lost_learnt} of {self.learnable.n_scenarios} loops on the model")
        if self.plant is not None and self.plant.n_lost_learnt > self.plant.n_lost_nominal:
            parts.append(f"{self.plant.n_lost_learnt} of {self.plant.n_episodes} episodes on the real env")
        return " and ".join(parts)

    @property
    def explanation(self) -> str:
        """One plain sentence on which figure the verdict follows, and why."""
        if self.calibration is not None and self.calibrated is not None:
            fitted = self.calibration.describe()
            if self.verdict == "model-based-sufficient-after-calibration":
                return (
                    f"Model-based control is sufficient after calibration: fit {fitted} and use MPC. The model as "
                    f"given left a gap ({self.uncalibrated_verdict}); with these parameters it does not. "
                    + self.calibrated.explanation
                )
            moved = f"kappa went from {_pct(self.kappa)} to {_pct(self.calibrated.kappa)}"
            before, after = self.realisable_gain, self.calibrated.realisable_gain
            if before is not None and after is not None:
                moved = f"what learning can realise went from {_pct(before)} to {_pct(after)}, " + moved
            return (
                f"The test was repeated with calibrated parameters ({fitted}): {moved}. " + self.calibrated.explanation
            )
        if self.realisable_gain is None:
            return (
                f"An MPC that knew every future disturbance would cut the cost by {_pct(self.kappa)} (the paper's "
                "kappa); the verdict is the paper's."
            )
        where = "on the real env" if self.plant is not None else "on the model"
        gain, plant = self.realisable_gain, self.realisable_plant
        change = cost_change(gain)
        learnt = f"a correction learnt from the recorded data {change} {where}" + (
            f" ({change_interval(gain, plant.ci_low, plant.ci_high)})" if plant is not None else ""
        )
        paper = f"the paper's kappa, which prices perfect knowledge of i.i.d. draws from W, is {_pct(self.kappa)}"
        lost = self.learnt_lost
        if lost:
            learnt += (
                f"; the learnt correction lost the system in {lost} (their cost passed the bound of a loop gone "
                "where the data never were), so it realises no gain there"
            )
        if self.loops_distrusted:
            ratio = self.sanity.loops_ratio if self.sanity is not None else None
            off = f" (their nominal MPC costs {ratio:.3g}x what it costs on the real env)" if ratio is not None else ""
            return (
                f"The verdict follows what was measured on the real env: {learnt}. The kappa loops do not represent "
                f"this plant{off}, so the paper's kappa ({_pct(self.kappa)}) and kappa_irreducible are not "
                "meaningful here."
            )
        if self.plant_searched is not None and self.learnable is not None:
            return (
                f"The verdict follows what was measured on the real env with a planner that searches: {learnt}, "
                f"while {paper}. The check's MPC fails on the learnt model itself (kappa_learnable "
                f"{_pct(self.learnable.kappa)}), so the figures measured with it (kappa_learnable, kappa_irreducible, "
                "the first plant check) measure its solver, not what learning can realise."
            )
        if self.planner_fails_on_correction and self.learnable is not None and self.verdict != "rl-recommended":
            return (
                f"The verdict follows what learning can realise as this check's MPC measures it: {learnt}, while "
                f"{paper}; but that MPC fails on the learnt model itself (kappa_learnable {_pct(self.learnable.kappa)}"
                "), so the figure measures its solver, and the verdict errs on the side of not training."
            )
        if self.paper_verdict != self.verdict:
            return (
                f"The verdict follows what learning can realise: {learnt}, while {paper}; believe the measured "
                "figure, because W's draws need not resemble the plant's own uncertainty."
            )
        return f"The paper's kappa and what learning can realise agree: {learnt}, and {paper}."

    @property
    def passed(self) -> bool:
        """True only for ``"rl-recommended"``: training an RL agent is worth it."""
        return self.verdict == "rl-recommended"

    # --- serialisation ------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A dict ready for strict JSON: the format described in the module docstring.

        ``"schema"`` is :data:`SCHEMA_VERSION`; then every field, nested dataclasses as
        dicts, tuples as lists, and non-finite floats as the strings ``"Infinity"``,
        ``"-Infinity"`` or ``"NaN"``; then ``"summary"``, the derived headline figures
        (the verdict, kappa, rho, ...), which :meth:`from_dict` does not read.
        """
        summary = {
            "verdict": self.verdict,
            "passed": self.passed,
            "kappa": self.kappa,
            "rho": self.rho,
            "rho_null": self.rho_null,
            "bias_detected": self.bias_detected,
            "paper_verdict": self.paper_verdict,
            "kappa_learnable": self.kappa_learnable,
            "kappa_irreducible": self.kappa_irreducible,
            "plant_gain": self.plant_gain,
            "plant_gain_searched": None if self.plant_searched is None else self.plant_searched.gain,
            "explanation": self.explanation,
            "warnings": list(self.warnings),
        }
        # asdict recurses into the nested dataclasses and copies, so nothing is shared with self
        body = dataclasses.asdict(self)
        return _to_json_value({_SCHEMA_KEY: SCHEMA_VERSION, **body, _SUMMARY_KEY: summary})

    def to_json(self, **kwargs: Any) -> str:
        """Strict JSON text (no ``NaN``/``Infinity`` literals); ``kwargs`` go to :func:`json.dumps`.

        ``indent=2`` is the default, with each array of numbers on one line;
        ``allow_nan`` is always False (:meth:`to_dict` has already written the
        non-finite floats as strings).
        """
        kwargs.setdefault("indent", 2)
        kwargs["allow_nan"] = False
        text = json.dumps(self.to_dict(), **kwargs)
        # an indented array of numbers takes a line per number: the figures' samples would fill 20,000 lines
        return text if kwargs["indent"] is None else _NUMBER_ARRAY.sub(_one_line, text)

    @classmethod
    def from_dict(cls: type[_R], d: dict[str, Any]) -> _R:
        """Inverse of :meth:`to_dict`, checking every field.

        ``d["schema"]`` must be :data:`SCHEMA_VERSION`. Reports written before the schema
        existed carry none and are refused rather than guessed at: they may hold the
        non-JSON literal ``Infinity`` and lack fields added since; run the check again.

        Every field of the report and of its nested dataclasses must be present, and no
        other (``"summary"`` aside: it is derived from the rest, so it is ignored rather
        than trusted; the rules that derive it may change between versions of the same
        schema). Each value must fit the field's type hint: a bool is not an int, an int
        is a float; tuples are lists. Floats must be finite, except that the fields in
        :data:`NON_FINITE_FIELDS` may be infinite (written ``"Infinity"`` or
        ``"-Infinity"``, or given as a float); NaN is refused everywhere. ``W`` needs
        ``lower <= upper`` of equal length, and the tuples that describe the same
        components (of ``w``, of the state) need matching lengths.

        Raises:
            ReportFormatError: ``d`` is not such a report; the message starts with the
                path of the field, e.g. ``knowledge.kappa: expected a finite number, got 'high'``.
        """
        if not isinstance(d, dict):
            raise _fail("", f"expected an object, got {_show(d)}")
        schema = d.get(_SCHEMA_KEY)
        if schema is None:
            raise _fail(
                _SCHEMA_KEY,
                f"missing; expected {SCHEMA_VERSION!r} (a report written before gym_litmus wrote a schema is not "
                "read: run the check again)",
            )
        if schema == _SCHEMA_1:
            d = _from_schema_1(d)
        elif schema != SCHEMA_VERSION:
            raise _fail(_SCHEMA_KEY, f"expected {SCHEMA_VERSION!r} (or {_SCHEMA_1!r}), got {_show(schema)}")
        summary = d.get(_SUMMARY_KEY)
        if summary is not None and not isinstance(summary, dict):
            raise _fail(_SUMMARY_KEY, f"expected an object, got {_show(summary)}")
        token = _REPORT_CLASS.set(cls)
        try:
            report = _load_dataclass(cls, d, "", extra=frozenset({_SCHEMA_KEY, _SUMMARY_KEY}))
        finally:
            _REPORT_CLASS.reset(token)
        _check_options(report, "")
        _check_lengths(report)
        return typing.cast(_R, report)

    @classmethod
    def from_json(cls: type[_R], text: str | bytes) -> _R:
        """Inverse of :meth:`to_json`: strict JSON, checked as :meth:`from_dict` does.

        Raises:
            ReportFormatError: ``text`` is not JSON, holds a ``NaN`` or ``Infinity``
                literal or an object with a key twice (named by the path of its field),
                nests arrays and objects deeper than :data:`MAX_JSON_DEPTH`, or is not a
                valid report.
        """
        return cls.from_dict(parse_strict_json(text))

    def to_frame(self) -> pd.DataFrame:
        """One row of headline figures (:meth:`summary_row`); ``pd.concat`` several reports into a table."""
        import pandas as pd

        return pd.DataFrame([self.summary_row()])

    def summary_row(self) -> dict[str, Any]:
        """The headline figures by name, as plain Python values (None where a stage did not run)."""
        k, lr = self.knowledge, self.learnability
        return {
            name: value.item() if isinstance(value, np.generic) else value
            for name, value in {
                "env_id": self.env_id,
                "verdict": self.verdict,
                "passed": self.passed,
                "paper_verdict": self.paper_verdict,
                "kappa": k.kappa,
                "kappa_learnable": self.kappa_learnable,
                "kappa_irreducible": self.kappa_irreducible,
                "plant_gain": self.plant_gain,
                "kappa_ci_low": k.ci_low,
                "kappa_ci_high": k.ci_high,
                "kappa_converged": k.converged,
                "n_scenarios": k.n_scenarios,
                "n_negative_delta": k.n_negative,
                "nominal_cost": k.nominal_cost,
                "oracle_cost": k.oracle_cost,
                "rho": lr.rho,
                "rho_null": lr.rho_null,
                "rho_p_value": lr.p_value,
                "naive_rho": lr.naive_rho,
                "bias_detected": lr.bias_detected,
                "n_trajectories": self.n_trajectories,
                "n_samples": self.n_samples,
                "solver_failures": k.solver.n_failed,
                "median_solve_ms": k.solver.median_solve_ms,
                "jit": self.jit,
                "residuals": lr.residuals,
                "reset_method": self.reset_method,
                "w_quantile": self.w_quantile,
                "w_conformance": self.w_conformance,
                "n_warnings": len(self.warnings),
                "seconds": self.timings["total"],
                "seed": self.seed,
            }.items()
        }

    # --- in words, in figures, in HTML ----------------------------------------------
    @property
    def names(self) -> VariableNames:
        """What to call the states and inputs, with their units (the model's, else ``x0, ...``, ``u0, ...``)."""
        if self.figures is not None:
            return self.figures.names
        nx = self.model_check.nx if self.model_check is not None else len(self.learnability.columns)
        nu = self.model_check.nu if self.model_check is not None else 0
        return VariableNames.default(nx, nu)
