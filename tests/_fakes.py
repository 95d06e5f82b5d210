"""Stand-ins the CLI tests share."""

from __future__ import annotations

import json

import gymnasium as gym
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


class CountingEnv(gym.Wrapper):
    """A user's wrapper that counts steps across episodes, so a test can assert what ran (copies would count apart)."""

    def __init__(self, env):
        super().__init__(env)
        self.n_steps = 0

    def step(self, action):
        self.n_steps += 1
        return self.env.step(action)
