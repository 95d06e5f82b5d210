"""Benchmark environments of gym_litmus, installed as ``gym_litmus_envs``.

Importing this package (which ``import gym_litmus`` does) registers the envs with
gymnasium. Entry points are strings, so no env module is imported until it is made.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

__all__ = ["ENV_IDS"]

#: Registered id -> (entry point, episode length).
_ENVS = {
    "gym_litmus/CartPole-v0": ("gym_litmus_envs.cartpole:CartPoleEnv", 200),
    "gym_litmus/CSTR-v0": ("gym_litmus_envs.cstr:CSTREnv", 600),
    "gym_litmus/Quadrotor2D-v0": ("gym_litmus_envs.quadrotor2d:Quadrotor2DEnv", 150),
}
ENV_IDS = tuple(_ENVS)

for _id, (_entry, _steps) in _ENVS.items():
    if _id not in registry:
        register(id=_id, entry_point=_entry, max_episode_steps=_steps)
