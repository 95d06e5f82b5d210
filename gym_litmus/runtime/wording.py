"""Counts as a person reads them: ``1 transition``, ``3 transitions``."""

from __future__ import annotations

__all__ = ["counted"]


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """``n`` and ``noun``, the noun in the plural unless ``n`` is 1.

    Args:
        n: The count.
        noun: The noun in the singular (``"transition"``).
        plural: Its plural where it is not ``noun + "s"`` (``"batches"``).

    Returns:
        For example ``"1 transition"``, ``"0 transitions"``, ``"2 batches"``.
    """
    return f"{n} {noun if n == 1 else (plural or noun + 's')}"
