"""Stand-ins the tests share: a report, wrappers (counting, ending early), a model of other equations, a fake check."""

from __future__ import annotations

import json
from typing import Any

import gymnasium as gym
import pytest

import gym_litmus
from gym_litmus import cli

COLUMNS = [c for c in cli.SUMMARY_COLUMNS if c != "scenario"] + ["env_id"]


class EndsEarly(gym.Wrapper):
    """Terminates every episode after ``after`` steps (the plant itself unchanged)."""

    def __init__(self, env, after):
        super().__init__(env)
        self.after, self.k = after, 0

    def reset(self, **kwargs):
        self.k = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        self.k += 1
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated or self.k >= self.after, truncated, info


class FakeReport:
    """Just enough of a LitmusReport for the CLI to print and save it."""

    def __str__(self) -> str:
        return "FakeReport"

    def summary_row(self) -> dict[str, Any]:
        return {c: 0 for c in COLUMNS}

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


class Shifted(gym_litmus.Model):
    """The dimensions and task of ``base``, other equations (a model a recording was not made with)."""

    def __init__(self, base):
        self.base = base
        self.nx, self.nu, self.nw, self.dt, self.task = base.nx, base.nu, base.nw, base.dt, base.task

    def f(self, x, u, w):
        return self.base.f(x, u, w) + 1e-6

    def g(self, x, u, w):
        return self.base.g(x, u, w)


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    """Replace gym_litmus.check by a fake that records each call's env, model and keywords."""
    recorded: list[dict[str, Any]] = []

    def check(env: Any, model: Any, **kwargs: Any) -> FakeReport:
        recorded.append({"env_id": env.spec.id, "model": model, **kwargs})
        return FakeReport()

    monkeypatch.setattr(gym_litmus, "check", check)
    return recorded
