"""Benchmark environments of gym_litmus, installed as ``gym_litmus_envs``.

Importing this package (which ``import gym_litmus`` does) registers the envs with
gymnasium. Entry points are strings, so no env module is imported until it is made.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

__all__ = ["ENV_IDS"]

ENV_IDS = ("gym_litmus/CartPole-v0",)

if "gym_litmus/CartPole-v0" not in registry:
    register(
        id="gym_litmus/CartPole-v0",
        entry_point="gym_litmus_envs.cartpole:CartPoleEnv",
        max_episode_steps=200,
    )
