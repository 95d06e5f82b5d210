"""The golden reports: small default-path checks whose JSON must not change when code moves.

``python tests/_golden.py`` writes ``tests/golden/<case>.json``; ``test_golden_reports``
runs the same checks and compares. Only what is timed (wall seconds, median solve times)
and the package versions are left out of the comparison: everything else is a function
of the seed, to the bit.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym

GOLDEN = Path(__file__).resolve().parent / "golden"

#: Keys whose values are times, versions or where a loop ran (C or the VM), not results.
UNTIMED = frozenset({"timings", "median_solve_ms", "seconds", "versions", "n_c_episodes", "n_vm_episodes"})

#: Small settings: the default path (lockstep collection, compiled loops, the realisable split
#: and the plant check), fewer episodes and batches so that four checks take seconds.
SMALL = {"n_trajectories": 8, "max_batches": 3}

#: The packages whose arithmetic the reports depend on, recorded beside the golden files:
#: the comparison guards moves of our own code, so another release of these skips it.
PINNED = ("casadi", "numpy", "scipy", "gymnasium", "mujoco")

CASES = ("cartpole-velocity-noise", "cartpole-constant-bias", "cartpole-state-noise", "pendulum-v1-torque-noise")


def report_dict(case: str) -> dict[str, Any]:
    """The JSON of case ``case``'s report, as a dict, without its times and versions."""
    import warnings

    import gym_litmus

    if case.startswith("cartpole-"):
        env = gym.make("gym_litmus/CartPole-v0", scenario=case.removeprefix("cartpole-"))
        model, state_fn = env.unwrapped.approx_model, None
    else:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from _third_party import PendulumModel, TorqueNoise, pendulum_angle

        env = TorqueNoise(gym.make("Pendulum-v1", max_episode_steps=60))
        model, state_fn = PendulumModel(), pendulum_angle
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # max_batches=3 does not converge: said in the report itself
        report = gym_litmus.check(
            env,
            model,
            state_fn=state_fn,
            seed=0,
            options=gym_litmus.CheckOptions.of(**SMALL),
            execution=gym_litmus.ExecutionOptions(progress=False),
        )
    return _untimed(json.loads(report.to_json()))


def _untimed(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if k not in UNTIMED}
    if isinstance(value, list):
        return [_untimed(v) for v in value]
    return value


def versions() -> dict[str, str]:
    """The installed versions of :data:`PINNED`."""
    from importlib import metadata

    out = {}
    for name in PINNED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


if __name__ == "__main__":
    GOLDEN.mkdir(exist_ok=True)
    (GOLDEN / "VERSIONS.json").write_text(json.dumps(versions(), indent=1, sort_keys=True) + "\n")
    for name in sys.argv[1:] or CASES:
        (GOLDEN / f"{name}.json").write_text(json.dumps(report_dict(name), indent=1, sort_keys=True) + "\n")
        print("wrote", GOLDEN / f"{name}.json")
