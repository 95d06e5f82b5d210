"""A model's physical parameters: declared values, given values, and copies with others."""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from gym_litmus.errors import InvalidArgumentError, InvalidModelError
from gym_litmus.model.approx import ApproxModel

__all__ = ["declared_params", "merge_params", "with_params"]


def merge_params(nominal: Mapping[str, float], given: Mapping[str, Any], owner: str) -> dict[str, float]:
    """``nominal`` with the values in ``given``: a model constructor's ``**params``, checked.

    Raises:
        InvalidArgumentError: An unknown name, or a value that is not a finite number.
    """
    unknown = sorted(set(given) - set(nominal))
    if unknown:
        raise InvalidArgumentError(f"unknown parameter {unknown[0]!r}; {owner} has {list(nominal)}")
    for key, value in given.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InvalidArgumentError(f"{key} must be a finite number, got {value!r}")
    return {**nominal, **{k: float(v) for k, v in given.items()}}


def declared_params(model: object, name: str = "model") -> dict[str, float]:
    """The model's declared parameters as a plain ``dict`` of floats.

    Raises:
        InvalidModelError: ``model`` declares no ``params``, or a name is not a string, or
            a value is not a finite number.
    """
    params = getattr(model, "params", None)
    if params is None:
        raise InvalidModelError(
            f"{name} has no params: declare the parameters to calibrate as {name}.params = {{'name': nominal, ...}} "
            "and read them in f at call time (self.params['name'])"
        )
    if not isinstance(params, Mapping) or not params:
        raise InvalidModelError(f"{name}.params must be a non-empty mapping name -> value, got {params!r}")
    out: dict[str, float] = {}
    for key, value in params.items():
        if not isinstance(key, str):
            raise InvalidModelError(f"{name}.params must have string names, got {key!r}")
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise InvalidModelError(f"{name}.params[{key!r}] must be a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise InvalidModelError(f"{name}.params[{key!r}] must be finite, got {value!r}")
        out[key] = float(value)
    return out


def _replace_params(model: Any, values: Mapping[str, Any]) -> Any:
    """A shallow copy of ``model`` whose ``params`` is a new dict with ``values`` replaced (not checked)."""
    cls = type(model)
    if hasattr(model, "__dict__"):
        # Not copy.copy: a model's __reduce__ may rebuild it from scratch (from its class
        # alone) and so lose its state; this copies the instance's attributes as they are.
        new = cls.__new__(cls)
        new.__dict__.update(model.__dict__)
    else:
        new = copy.copy(model)
    try:
        object.__setattr__(new, "params", {**dict(model.params), **values})
    except (AttributeError, TypeError) as exc:
        raise InvalidModelError(f"cannot set params on a copy of {cls.__name__}: {exc!r}") from exc
    return new


def _require_params_survive_pickle(model: Any) -> None:
    """Raise if pickling drops the params (a ``__reduce__`` that rebuilds the model from its class alone).

    Worker processes get the model pickled, so such a copy would run there with other
    values, silently. A model that does not pickle at all is not judged here (the
    pre-flight reports it, and it can run in one process).
    """
    import pickle

    try:
        again = pickle.loads(pickle.dumps(model))
    except Exception:  # not picklable at all: not this check's business
        return
    if dict(getattr(again, "params", {}) or {}) != dict(model.params):
        raise InvalidModelError(
            f"{type(model).__name__} loses its params when pickled (they come back as "
            f"{dict(getattr(again, 'params', {}) or {})}, not {dict(model.params)}), so worker processes would run "
            "another model: remove its __reduce__, or make it carry self.params"
        )


def with_params(model: ApproxModel, **values: float) -> ApproxModel:
    """A shallow copy of ``model`` with some parameters changed.

    The copy shares every attribute with ``model`` (its task included) except
    ``params``, which is a new dict: the declared parameters with ``values`` replaced.
    ``f`` must read ``self.params`` at call time for this to change anything;
    whatever ``__init__`` derived from the parameters (an LQR terminal cost, say) is
    not recomputed.

    Args:
        model: A model that declares ``params``.
        **values: New values, by parameter name.

    Raises:
        InvalidModelError: ``model`` declares no ``params``, or its copy loses them when
            pickled (a ``__reduce__`` that rebuilds it from its class alone), which would
            run another model in worker processes.
        InvalidArgumentError: An unknown name, or a value that is not a finite number.
    """
    declared = declared_params(model)
    for key, value in values.items():
        if key not in declared:
            raise InvalidArgumentError(f"unknown parameter {key!r}: the model declares {sorted(declared)}")
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise InvalidArgumentError(f"{key} must be a finite number, got {value!r}")
        if not math.isfinite(float(value)):
            raise InvalidArgumentError(f"{key} must be a finite number, got {value!r}")
    new = _replace_params(model, {k: float(v) for k, v in values.items()})
    _require_params_survive_pickle(new)
    return new


# --- data -------------------------------------------------------------------------------
