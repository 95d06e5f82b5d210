"""Rebuild the env a user trains, wrappers included, from its ``EnvSpec``.

The SB3 gate and :func:`gym_litmus.validate` must test the env that is trained, not the
env as registered: a wrapper that pushes the cart or adds noise changes the answer.
gymnasium records, in ``env.spec.additional_wrappers``, every wrapper applied after
``gym.make`` together with its constructor arguments when it inherits
:class:`gymnasium.utils.RecordConstructorArgs`; :func:`remake_env` replays them. A
wrapper that records no arguments cannot be replayed faithfully, so it is an error
that names the argument to pass instead, except for wrappers known only to observe
(SB3's ``Monitor``, our ``LitmusWrapper``), which are left out.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec

from gym_litmus.errors import InvalidArgumentError

__all__ = ["OBSERVING_WRAPPERS", "remake_env"]

#: Wrappers that record and never change what the env does; left out of a rebuild.
OBSERVING_WRAPPERS = frozenset(
    {
        "stable_baselines3.common.monitor:Monitor",
        "gym_litmus.data.wrapper:LitmusWrapper",
    }
)


def remake_env(spec: EnvSpec | None, *, instead: str) -> gym.Env[Any, Any]:
    """A fresh env made from ``spec``, with every dynamics-relevant wrapper re-applied.

    Args:
        spec: The spec of the env to copy (``env.spec``), wrappers included.
        instead: The argument the caller offers instead (``"env_fn="``, ``"eval_env="``),
            named in the error when the spec cannot reproduce the env.

    Raises:
        InvalidArgumentError: No spec, or a wrapper that cannot be rebuilt from it.
    """
    if spec is None:
        raise InvalidArgumentError(
            f"the env has no spec (it was not made with gymnasium.make), so it cannot be copied; pass {instead}"
        )
    kept = []
    for wrapper in spec.additional_wrappers:
        if wrapper.entry_point in OBSERVING_WRAPPERS:
            continue
        if wrapper.kwargs is None:
            raise InvalidArgumentError(
                f"the env is wrapped in {wrapper.name} ({wrapper.entry_point}), which does not record its "
                "constructor arguments (it does not inherit gymnasium.utils.RecordConstructorArgs), so the env "
                f"cannot be rebuilt from its spec without changing what is tested; pass {instead} that makes "
                "the env to test, or let the wrapper inherit RecordConstructorArgs"
            )
        kept.append(wrapper)
    try:
        return gym.make(dataclasses.replace(spec, additional_wrappers=tuple(kept)))
    except Exception as exc:
        raise InvalidArgumentError(
            f"the env could not be rebuilt from its spec {spec.id!r} with wrappers "
            f"{[w.name for w in kept]}: {exc!r}; pass {instead}"
        ) from exc
