"""Stand-ins the CLI tests share."""

from __future__ import annotations

import json

import pandas as pd

from gym_litmus import cli

COLUMNS = [c for c in cli.SUMMARY_COLUMNS if c != "scenario"] + ["env_id"]


class FakeReport:
    """Just enough of a LitmusReport for the CLI to print and save it."""

    def __str__(self) -> str:
        return "FakeReport"

    def to_frame(self) -> pd.DataFrame:
        return pd.DataFrame([{c: 0 for c in COLUMNS}])

    def to_json(self) -> str:
        return json.dumps({"fake": True})
