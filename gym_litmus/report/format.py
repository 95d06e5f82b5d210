"""Numbers as the report prints them: significant digits, fixed decimals, percentages."""

from __future__ import annotations

import math

__all__ = ["cost_change", "fixed", "fmt", "pct"]


def fmt(value: float, digits: int = 3) -> str:
    """``value`` in ``digits`` significant digits; ``0`` (no sign) when it rounds to zero."""
    if not math.isfinite(value):
        return "infinite" if value > 0 else ("minus infinite" if value < 0 else "undefined")
    text = f"{value:.{digits}g}"
    return "0" if float(text) == 0 else text


def fixed(value: float, decimals: int = 2) -> str:
    """``value`` with ``decimals`` decimals; ``0.00`` (no sign) when it rounds to zero."""
    text = f"{value:.{decimals}f}"
    return text.lstrip("-") if float(text) == 0 else text


def pct(value: float, digits: int = 1) -> str:
    """A fraction as a percentage with ``digits`` decimals (``0 %`` when it rounds to zero)."""
    if not math.isfinite(value):
        return fmt(value)
    text = f"{100 * value:.{digits}f}"
    return "0 %" if float(text) == 0 else f"{text} %"


def cost_change(gain: float) -> str:
    """A gain ``1 - J_new / J_ref`` in words: ``cuts the cost by x %``, or ``raises the cost by x %``."""
    return f"cuts the cost by {pct(gain)}" if gain >= 0 else f"raises the cost by {pct(-gain)}"


def change_interval(gain: float, low: float, high: float) -> str:
    """The 95 % interval of a gain, in the sense :func:`cost_change` states the gain in.

    A cut is given as the gain's interval; a rise as the rise's, ``-high`` to ``-low``, so
    that "raises the cost by 454 %" is followed by "95 % CI 235 % to 715 %", not by the
    gain's "-715 % to -235 %".
    """
    if not (math.isfinite(low) and math.isfinite(high)):
        return "95 % interval undefined: too few samples"
    lo, hi = (low, high) if gain >= 0 else (-high, -low)
    return f"95 % CI {pct(lo)} to {pct(hi)}"
