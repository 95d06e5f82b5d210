"""The action spaces gym_litmus can drive: continuous ``Box`` inputs, and what to do with any other.

The MPC of the litmus test optimises over a continuous input ``u`` (a nonlinear program
solved with derivatives in ``u``), so an env must take a ``Box`` action. A ``Discrete``
or ``MultiDiscrete`` one is refused before any work, with the two ways out.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from gym_litmus.errors import UnsupportedActionSpaceError

__all__ = ["CONTINUOUS_VERSIONS", "require_box_actions"]

#: A continuous version of well-known envs with discrete actions, by the name in their spec.
CONTINUOUS_VERSIONS: dict[str, str] = {
    "CartPole": "gym_litmus/CartPole-v0, the cart pole pushed by a continuous force, with its model",
    "MountainCar": "MountainCarContinuous-v0",
    "LunarLander": 'gym.make("LunarLander-v3", continuous=True)',
}


def require_box_actions(env: gym.Env[Any, Any]) -> None:
    """Refuse an env whose action space is not a ``Box``, saying why and what to do.

    Args:
        env: The env (its ``action_space`` and, for the advice, its ``spec``).

    Raises:
        UnsupportedActionSpaceError: ``env.action_space`` is not a ``gymnasium.spaces.Box``.
    """
    space = env.action_space
    if isinstance(space, gym.spaces.Box):
        return
    spec = getattr(env, "spec", None)
    known = CONTINUOUS_VERSIONS.get(getattr(spec, "name", None) or "")
    version = "a continuous version of the env" + (f" (here: {known})" if known else "")
    raise UnsupportedActionSpaceError(
        f"env.action_space is {space}: gym_litmus supports continuous (Box) inputs only, because its MPC "
        "optimises over a continuous input u (a nonlinear program solved with derivatives in u; a choice among "
        f"discrete actions has none). What to do: use {version}, or wrap the env in a gymnasium.ActionWrapper "
        "whose action_space is a Box and whose action(u) maps u to a discrete action (e.g. the sign of u for two "
        "actions), and model the env as driven by that u"
    )
