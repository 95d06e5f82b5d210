"""A bounded RL-versus-MPC comparison, to check a verdict by experiment.

:func:`validate` trains a Stable-Baselines3 agent whose reward is ``-l(x, u)``, the
task's stage cost (so its return is ``-J``), then scores the agent and the nominal
MPC on the same initial states and env seeds (hence the same disturbance draws in an
env that draws one per step) by the same ``J``. stable-baselines3 is imported only
when :func:`validate` is called.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, SupportsFloat

import casadi as ca
import gymnasium as gym
import numpy as np

from gym_litmus.control.mpc import MPC
from gym_litmus.data.envspec import remake_env
from gym_litmus.data.reset import InitialStateSetter, ResetFn, make_to_state
from gym_litmus.errors import InvalidArgumentError, InvalidModelError
from gym_litmus.measure.rollout import Predictor, rollouts
from gym_litmus.model.approx import ApproxModel, ControlTask, ModelFunctions
from gym_litmus.runtime.progress import showing
from gym_litmus.type_aliases import Array, StateFn

if TYPE_CHECKING:  # pandas only where a frame is made: a check needs none (0.4 s to import)
    import pandas as pd

__all__ = ["CostReward", "ValidationResult", "validate"]


class CostReward(gym.Wrapper[Any, Any, Any, Any]):
    """Replace the env's reward with ``-l(x, u)``, the task's stage cost.

    ``x`` is the state before the step (from the observation through ``state_fn``) and
    ``u`` the action clipped to the task's input bounds, as the MPC's ``J`` counts it.
    """

    def __init__(self, env: gym.Env[Any, Any], task: ControlTask, nx: int, state_fn: StateFn | None = None) -> None:
        super().__init__(env)
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", len(task.u_lb))
        self._cost = ca.Function("l", [x, u], [task.stage_cost(x, u)])
        self._lb, self._ub = task.array("u_lb"), task.array("u_ub")
        self._state_fn = state_fn
        self._state: Array | None = None

    def _to_state(self, obs: Any) -> Array:
        return np.asarray(self._state_fn(obs) if self._state_fn else obs, dtype=float).ravel()

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._state = self._to_state(obs)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        u = np.clip(np.asarray(action, dtype=float).ravel(), self._lb, self._ub)
        cost = float(self._cost(self._state, u))
        obs, _, terminated, truncated, info = self.env.step(action)
        self._state = self._to_state(obs)
        return obs, -cost, terminated, truncated, info


@dataclass(frozen=True)
class ValidationResult:
    """RL and MPC costs on the same evaluation scenarios.

    Attributes:
        algo: SB3 algorithm name.
        total_timesteps: Training budget.
        seed: Root seed.
        rl_costs: ``J`` of the trained agent per evaluation scenario.
        mpc_costs: ``J`` of the nominal MPC on the same scenarios.
        learning_curve: ``(timesteps, mean RL J)`` after each training chunk.
        train_seconds: Wall time of training.
    """

    algo: str
    total_timesteps: int
    seed: int
    rl_costs: tuple[float, ...]
    mpc_costs: tuple[float, ...]
    learning_curve: tuple[tuple[int, float], ...]
    train_seconds: float

    @property
    def rl_mean(self) -> float:
        return float(np.mean(self.rl_costs))

    @property
    def mpc_mean(self) -> float:
        return float(np.mean(self.mpc_costs))

    @property
    def rl_std(self) -> float:
        return float(np.std(self.rl_costs, ddof=1)) if len(self.rl_costs) > 1 else 0.0

    @property
    def mpc_std(self) -> float:
        return float(np.std(self.mpc_costs, ddof=1)) if len(self.mpc_costs) > 1 else 0.0

    @property
    def rl_better(self) -> bool:
        """The agent's mean cost is below the MPC's."""
        return self.rl_mean < self.mpc_mean

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.update(rl_mean=self.rl_mean, rl_std=self.rl_std, mpc_mean=self.mpc_mean, mpc_std=self.mpc_std)
        return d

    def to_frame(self) -> pd.DataFrame:
        """One row per evaluation scenario: RL and MPC cost side by side."""
        import pandas as pd

        return pd.DataFrame(
            {"scenario": range(len(self.rl_costs)), "rl_cost": self.rl_costs, "mpc_cost": self.mpc_costs}
        )

    def __str__(self) -> str:
        curve = ", ".join(f"{t}: {c:.3g}" for t, c in self.learning_curve)
        return (
            f"ValidationResult ({self.algo}, {self.total_timesteps} steps, {self.train_seconds:.0f}s training, "
            f"{len(self.rl_costs)} scenarios)\n"
            f"  RL  J = {self.rl_mean:.4g} +- {self.rl_std:.3g}\n"
            f"  MPC J = {self.mpc_mean:.4g} +- {self.mpc_std:.3g}\n"
            f"  learning curve (steps: mean RL J)  {curve}"
        )


def _algo_class(algo: str | type) -> type:
    if isinstance(algo, type):
        return algo
    import stable_baselines3

    cls = getattr(stable_baselines3, str(algo).upper(), None)
    if cls is None:
        raise InvalidArgumentError(f"algo must name a stable_baselines3 algorithm (PPO, SAC, TD3, ...), got {algo!r}")
    return cls


def validate(
    env: gym.Env[Any, Any],
    model: ApproxModel | None = None,
    *,
    task: ControlTask | None = None,
    algo: str | type = "SAC",
    total_timesteps: int = 20_000,
    n_eval: int = 20,
    seed: int = 0,
    state_fn: StateFn | None = None,
    algo_kwargs: dict[str, Any] | None = None,
    curve_points: int = 5,
    eval_env: gym.Env[Any, Any] | None = None,
    reset_fn: ResetFn | None = None,
    progress: bool | None = None,
    torch_threads: int | None = 1,
) -> ValidationResult:
    """Train an SB3 agent on ``env`` for a bounded budget and compare it with the nominal MPC.

    Args:
        env: The training env (its reward is replaced by ``-l(x, u)``).
        model: Approximate model for the MPC; ``env.unwrapped.approx_model`` by default.
        task: Control task; ``model.task`` by default.
        algo: ``"SAC"``, ``"TD3"``, ``"PPO"``, ... or an SB3 algorithm class.
        total_timesteps: Training budget.
        n_eval: Evaluation scenarios (initial state from X0 and env seed).
        seed: Root seed of the agent, the scenarios and the env seeds.
        state_fn: Observation -> model state, for envs whose observation is not the state.
        algo_kwargs: Extra keyword arguments of the algorithm (``policy_kwargs``, ...).
        curve_points: The budget is trained in this many chunks, each followed by an
            evaluation of the agent, giving the learning curve.
        eval_env: Env to evaluate on; by default a fresh copy made from ``env.spec``,
            with the env's wrappers (:func:`gym_litmus.data.envspec.remake_env`).
        reset_fn: ``reset_fn(env, x0) -> observation`` for an env that ignores
            ``reset(options={"initial_state": x0})`` (see :mod:`gym_litmus.data.reset`);
            evaluation episodes start from the same X0 draws for RL and MPC.
        progress: SB3's own progress bar over each training chunk (it needs ``tqdm`` and
            ``rich``; without them there is none); ``None`` (default) shows it only on a
            terminal, as gym_litmus's bars do.
        torch_threads: Threads torch may use while this trains and evaluates (restored
            afterwards): 1 by default, because small SB3 networks on a machine whose
            cores are busy run several times slower with more; ``None`` leaves torch's
            setting alone.

    Raises:
        InvalidArgumentError: A budget or count is not a positive int, ``algo`` names no
            SB3 algorithm, or ``torch_threads`` is neither None nor a positive int.
        InvalidModelError: No model, or no control task.
    """
    if torch_threads is not None and (
        isinstance(torch_threads, bool) or not isinstance(torch_threads, (int, np.integer)) or torch_threads < 1
    ):
        raise InvalidArgumentError(f"torch_threads must be None or an int >= 1, got {torch_threads!r}")
    if model is None:
        model = getattr(env.unwrapped, "approx_model", None)
        if model is None:
            raise InvalidModelError("model is required for an env without an approx_model attribute")
    task = getattr(model, "task", None) if task is None else task
    if not isinstance(task, ControlTask):
        raise InvalidModelError(f"task must be a ControlTask (or model.task must be set), got {type(task).__name__}")
    for name, v in (("total_timesteps", total_timesteps), ("n_eval", n_eval), ("curve_points", curve_points)):
        if not (isinstance(v, (int, np.integer)) and v >= 1):
            raise InvalidArgumentError(f"{name} must be an int >= 1, got {v!r}")
    with _torch_threads(torch_threads):
        return _validate(
            env,
            model,
            task,
            algo,
            total_timesteps,
            n_eval,
            seed,
            state_fn,
            algo_kwargs,
            curve_points,
            eval_env,
            reset_fn,
            showing(progress),
        )


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    """torch limited to ``n`` threads inside the block (the previous count restored after it); None: untouched."""
    if n is None:
        yield
        return
    import torch  # SB3 needs it anyway

    before = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _sb3_progress_bar(wanted: bool) -> bool:
    """Whether SB3's progress bar can be shown: wanted, and its tqdm and rich are importable."""
    if not wanted:
        return False
    try:
        import rich  # noqa: F401
        import tqdm  # noqa: F401
    except ImportError:
        return False
    return True


def _validate(
    env: gym.Env[Any, Any],
    model: ApproxModel,
    task: ControlTask,
    algo: str | type,
    total_timesteps: int,
    n_eval: int,
    seed: int,
    state_fn: StateFn | None,
    algo_kwargs: dict[str, Any] | None,
    curve_points: int,
    eval_env: gym.Env[Any, Any] | None,
    reset_fn: ResetFn | None,
    progress: bool,
) -> ValidationResult:
    """:func:`validate` after its argument checks, with torch's threads set."""
    if eval_env is None:
        eval_env = remake_env(env.spec, instead="eval_env=")
    fns = ModelFunctions(model)
    ss_agent, ss_x0, ss_env = np.random.SeedSequence(seed).spawn(3)
    x0s = np.random.default_rng(ss_x0).uniform(task.array("x0_lb"), task.array("x0_ub"), size=(n_eval, fns.nx))
    env_seeds = [int(s) for s in ss_env.generate_state(n_eval)]

    setter = InitialStateSetter(make_to_state(state_fn), reset_fn)

    def score(policy: Predictor) -> list[float]:
        # each episode starts with episode_start=True: the MPC drops its warm start there
        return list(rollouts(eval_env, policy, task, setter, x0s, env_seeds).costs)

    mpc = MPC(model, task, state_fn=state_fn, observation_space=eval_env.observation_space)
    mpc_costs = score(mpc)

    cls = _algo_class(algo)
    kwargs = {"verbose": 0, "device": "cpu", **(algo_kwargs or {})}
    policy = "MultiInputPolicy" if isinstance(env.observation_space, gym.spaces.Dict) else "MlpPolicy"
    agent = cls(policy, CostReward(env, task, fns.nx, state_fn), seed=int(ss_agent.generate_state(1)[0]), **kwargs)
    curve: list[tuple[int, float]] = []
    chunk = max(1, total_timesteps // curve_points)
    train_seconds = 0.0
    bar = _sb3_progress_bar(progress)
    while agent.num_timesteps < total_timesteps:
        t0 = time.perf_counter()
        agent.learn(min(chunk, total_timesteps - agent.num_timesteps), reset_num_timesteps=False, progress_bar=bar)
        train_seconds += time.perf_counter() - t0
        costs = score(agent)
        curve.append((int(agent.num_timesteps), float(np.mean(costs))))
    return ValidationResult(
        algo=cls.__name__,
        total_timesteps=int(total_timesteps),
        seed=int(seed),
        rl_costs=tuple(costs),
        mpc_costs=tuple(mpc_costs),
        learning_curve=tuple(curve),
        train_seconds=train_seconds,
    )
