"""Progress bars that stay silent when nobody is watching."""

from __future__ import annotations

from typing import Any

__all__ = ["progress_bar"]


def progress_bar(total: int, desc: str, enabled: bool | None) -> Any:
    """A tqdm bar. ``enabled=None`` shows it only on a terminal; False never."""
    from tqdm.auto import tqdm

    return tqdm(
        total=total, desc=desc, leave=False, disable=True if enabled is False else (None if enabled is None else False)
    )
