"""An SB3 logger output that keeps what was dumped, for the tests of what the gate logs (imports SB3)."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.logger import KVWriter


class Collect(KVWriter):
    """An SB3 logger output that keeps what was dumped."""

    def __init__(self, records: list[dict[str, Any]]) -> None:
        self.records = records

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.records.append(dict(key_values))
