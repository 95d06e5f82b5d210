"""Names and units of a model's states and inputs, for reports a person reads.

A model may declare ``state_names`` and ``input_names`` (sequences of strings, one per
state and input) and ``state_units`` and ``input_units`` (``""`` where a quantity has no
unit); each is optional. Without names, states are ``x0, x1, ...`` and inputs
``u0, u1, ...``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from gym_litmus.errors import DimensionMismatchError, InvalidModelError

__all__ = ["VariableNames", "variable_names"]


@dataclass(frozen=True)
class VariableNames:
    """What to call each state and input, and their units.

    Attributes:
        states: One name per state.
        inputs: One name per input.
        state_units: One unit per state (``""``: none given).
        input_units: One unit per input.
    """

    states: tuple[str, ...]
    inputs: tuple[str, ...]
    state_units: tuple[str, ...]
    input_units: tuple[str, ...]

    def __post_init__(self) -> None:
        for names, units, what in ((self.states, self.state_units, "state"), (self.inputs, self.input_units, "input")):
            if len(names) != len(units):
                raise DimensionMismatchError(f"{len(names)} {what} names but {len(units)} {what} units")

    @classmethod
    def default(cls, nx: int, nu: int) -> VariableNames:
        """``x0, x1, ...`` and ``u0, u1, ...`` without units."""
        return cls(tuple(f"x{i}" for i in range(nx)), tuple(f"u{j}" for j in range(nu)), ("",) * nx, ("",) * nu)

    def state(self, i: int, unit: bool = False) -> str:
        """The name of state ``i`` (with its unit in brackets when ``unit`` and it has one)."""
        return _label(self.states[i], self.state_units[i], unit)

    def input(self, j: int, unit: bool = False) -> str:
        """The name of input ``j`` (with its unit in brackets when ``unit`` and it has one)."""
        return _label(self.inputs[j], self.input_units[j], unit)


def _label(name: str, unit: str, with_unit: bool) -> str:
    return f"{name} [{unit}]" if with_unit and unit else name


def _strings(model: Any, attr: str, n: int, default: tuple[str, ...]) -> tuple[str, ...]:
    given = getattr(model, attr, None)
    if given is None:
        return default
    if isinstance(given, str) or not all(isinstance(v, str) for v in given):
        raise InvalidModelError(f"model.{attr} must be a sequence of strings, one per component, got {given!r}")
    out = tuple(given)
    if len(out) != n:
        raise DimensionMismatchError(f"model.{attr} has {len(out)} entries, but the model has {n} of them")
    return out


def variable_names(model: Any) -> VariableNames:
    """The names and units ``model`` declares, with defaults for what it does not.

    Args:
        model: An :class:`~gym_litmus.model.approx.ApproxModel`, optionally with ``state_names``,
            ``input_names``, ``state_units`` and ``input_units``.

    Raises:
        InvalidModelError: One of them is not a sequence of strings.
        DimensionMismatchError: One of them does not have ``nx`` (or ``nu``) entries.
    """
    nx, nu = int(model.nx), int(model.nu)
    default = VariableNames.default(nx, nu)
    return VariableNames(
        states=_strings(model, "state_names", nx, default.states),
        inputs=_strings(model, "input_names", nu, default.inputs),
        state_units=_strings(model, "state_units", nx, default.state_units),
        input_units=_strings(model, "input_units", nu, default.input_units),
    )
