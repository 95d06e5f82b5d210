"""The litmus test as a Stable-Baselines3 callback: stop a training run that would be wasted.

Import it explicitly (``from gym_litmus.sb3 import LitmusCallback``); ``import
gym_litmus`` does not import stable-baselines3 or torch.

Example:
    >>> model = PPO("MlpPolicy", "gym_litmus/CartPole-v0")
    >>> gate = LitmusCallback(None)           # the env's approx_model, check() defaults
    >>> model.learn(100_000, callback=gate)   # returns at once unless RL is recommended
    >>> gate.aborted, gate.abort_reason, gate.report.verdict
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import unwrap_vec_normalize

from gym_litmus.data.envspec import remake_env
from gym_litmus.data.recording import identity_of, model_fingerprint
from gym_litmus.data.reset import InitialStateSetter, make_to_state
from gym_litmus.errors import InvalidArgumentError, InvalidTypeError, TrainingAborted
from gym_litmus.measure.rollout import initial_states, paired_gain, rollouts
from gym_litmus.model.approx import ApproxModel, ControlTask
from gym_litmus.pipeline.check import check
from gym_litmus.pipeline.options import CheckOptions, ExecutionOptions
from gym_litmus.report.litmus_report import LitmusReport
from gym_litmus.runtime.seeding import phase_seed

__all__ = ["AgentComparison", "LitmusCallback", "RawObservationAgent"]


@dataclass(frozen=True)
class AgentComparison:
    """The trained agent against the report's corrected MPC, on the same initial states and env seeds.

    Attributes:
        agent_costs: The agent's ``J`` per episode (the task's stage cost summed).
        corrected_costs: The corrected MPC's ``J`` on the same episodes.
        gain: ``1 - mean J_agent / mean J_corrected``: above 0, the agent beat the MPC.
        ci_low: 2.5 % point of its paired bootstrap over episodes.
        ci_high: 97.5 % point.
    """

    agent_costs: tuple[float, ...]
    corrected_costs: tuple[float, ...]
    gain: float
    ci_low: float
    ci_high: float

    @property
    def agent_cost(self) -> float:
        """The agent's mean ``J``."""
        return float(np.mean(self.agent_costs))

    @property
    def corrected_cost(self) -> float:
        """The corrected MPC's mean ``J``."""
        return float(np.mean(self.corrected_costs))


class RawObservationAgent:
    """An SB3 agent acting on the env's own observations, normalised as in training where it was.

    An agent trained on a ``VecNormalize`` env expects normalised observations; scored
    on a plain env (:func:`gym_litmus.measure.rollout.rollouts`) it gets them through
    this, with the training statistics frozen.

    Args:
        agent: The SB3 algorithm (anything with ``predict``).
        normalize: The training env's ``VecNormalize`` (``unwrap_vec_normalize(venv)``), or ``None``.
    """

    def __init__(self, agent: Any, normalize: Any = None) -> None:
        self.agent, self.normalize = agent, normalize

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[Any, Any]:
        """SB3's ``predict`` on a raw observation (normalised first, where the agent trained on normalised ones)."""
        if self.normalize is not None:
            observation = self.normalize.normalize_obs(observation)
        return self.agent.predict(observation, state=state, episode_start=episode_start, deterministic=deterministic)


class LitmusCallback(BaseCallback):
    """Run the litmus test when training starts, and stop training unless RL is recommended.

    When the verdict is not ``"rl-recommended"``, ``_on_step`` returns False on its
    first call, so ``learn()`` returns after one vectorised step (``n_envs`` env steps)
    and before any gradient update. SB3's ``learn()`` returns normally after a stop;
    :attr:`aborted` and :attr:`abort_reason` say that it happened and why. With
    ``on_fail="raise"`` a :class:`~gym_litmus.errors.TrainingAborted` is raised from
    ``learn()`` instead, before any env step.

    The test runs on a fresh copy of the training env, made from its spec (reached
    through ``VecEnv.get_attr``, so it works with ``DummyVecEnv`` and ``SubprocVecEnv``)
    with the wrappers the training env has (:func:`gym_litmus.data.envspec.remake_env`; a
    wrapper that cannot be rebuilt is an error naming ``env_fn``), or from ``env_fn``;
    the training env itself is not stepped, so SB3's first observation stays valid.

    Args:
        approx_model: The approximate model; ``None`` takes the training env's
            ``approx_model`` attribute. (Not ``model``: SB3 callbacks use ``self.model``
            for the RL algorithm.)
        report: A report computed earlier; honoured without running the test again.
        env_fn: Makes the env to test, instead of a copy of the training env.
        on_fail: ``"stop"`` (default) or ``"raise"``.
        verbose: SB3 verbosity; 1 prints the report when the test ran.
        verify_report: Refuse a ``report`` whose env (id, keyword arguments, observation
            and action spaces) or model (fingerprint of ``f`` and ``g``) differs from the
            ones trained, or that lacks either (written before reports had them): a
            verdict is about one env and one model. ``False`` trusts the report as it is.
        seed: The check's root seed.
        options: What the check computes (:class:`~gym_litmus.pipeline.options.CheckOptions`).
        execution: How it runs (:class:`~gym_litmus.pipeline.options.ExecutionOptions`).
        compare_episodes: At the end of a training run the gate let through, score the
            trained agent and the report's corrected MPC (``report.policy("corrected")``)
            on this many episodes from the same initial states (drawn from X0 with the
            check's ``seed``) and env seeds, on a fresh copy of the env, by the task's J
            (:mod:`gym_litmus.measure.rollout`); log both to SB3's logger
            (``litmus/agent_cost``, ``litmus/corrected_mpc_cost``, ``litmus/agent_gain`` and its
            interval) and keep them in :attr:`comparison`. An agent trained on a
            ``VecNormalize`` env sees observations normalised as in training. 0 (default): off.
        **check_options: Passed to :func:`gym_litmus.check`: for an env of your own its
            ``task=``, ``state_fn=``, ``reset_fn=`` and ``true_model=``; also its flat
            option keywords (deprecated there: pass ``options`` and ``execution``).

    Attributes:
        report: The :class:`LitmusReport`, once training started.
        aborted: Whether this callback stopped training.
        abort_reason: Why, in words (``None`` while not aborted).
        comparison: The agent against the corrected MPC (:class:`AgentComparison`), once
            a run with ``compare_episodes`` ended; ``None`` before, or when off.
    """

    def __init__(
        self,
        approx_model: ApproxModel | None = None,
        *,
        report: LitmusReport | None = None,
        env_fn: Callable[[], gym.Env[Any, Any]] | None = None,
        on_fail: Literal["stop", "raise"] = "stop",
        verbose: int = 0,
        verify_report: bool = True,
        seed: int = 0,
        options: CheckOptions | None = None,
        execution: ExecutionOptions | None = None,
        compare_episodes: int = 0,
        **check_options: Any,
    ) -> None:
        super().__init__(verbose)
        if isinstance(compare_episodes, bool) or not isinstance(compare_episodes, int) or compare_episodes < 0:
            raise InvalidArgumentError(f"compare_episodes must be an int >= 0, got {compare_episodes!r}")
        if report is not None and not isinstance(report, LitmusReport):
            raise InvalidTypeError(f"report must be a LitmusReport or None, got {type(report).__name__}")
        if env_fn is not None and not callable(env_fn):
            raise InvalidTypeError(f"env_fn must be callable or None, got {type(env_fn).__name__}")
        if on_fail not in ("stop", "raise"):
            raise InvalidArgumentError(f"on_fail must be 'stop' or 'raise', got {on_fail!r}")
        for reserved in ("env", "model"):
            if reserved in check_options:
                raise InvalidArgumentError(f"{reserved!r} is not a check option here; use approx_model/env_fn")
        self.approx_model = approx_model
        self.report = report
        self.verify_report = bool(verify_report)
        self.env_fn = env_fn
        self.on_fail = on_fail
        flat = [k for k in check_options if k in CheckOptions.flat_names() or k in ExecutionOptions.names()]
        if flat:
            warnings.warn(
                f"LitmusCallback's flat check keywords are deprecated ({', '.join(flat)}); pass "
                "options=CheckOptions.of(...) and execution=ExecutionOptions(...)",
                DeprecationWarning,
                stacklevel=2,
            )
        self.check_options: dict[str, Any] = {"seed": seed, "options": options, "execution": execution, **check_options}
        self.aborted = False
        self.abort_reason: str | None = None
        self.ran_check = False
        self.compare_episodes = compare_episodes
        self.comparison: AgentComparison | None = None

    # --- reaching the env -----------------------------------------------------------
    def _test_env(self) -> gym.Env[Any, Any]:
        if self.env_fn is not None:
            return self.env_fn()
        # The env as trained: its spec with every wrapper that changes the dynamics.
        return remake_env(self.training_env.get_attr("spec", indices=[0])[0], instead="env_fn= to LitmusCallback")

    def _model_for(self, env: gym.Env[Any, Any]) -> ApproxModel:
        if self.approx_model is not None:
            return self.approx_model
        model = getattr(env.unwrapped, "approx_model", None)
        if model is None:
            raise InvalidArgumentError("approx_model is None and the env has no approx_model attribute")
        return model

    def _check_report_is_of_this_training(self, report: LitmusReport) -> None:
        """Refuse a report of another env or model than the ones trained (the gate would check nothing).

        The training env is read through ``VecEnv`` (its spec and spaces), not stepped.

        Raises:
            InvalidArgumentError: What differs, or that the report carries no identity.
        """
        missing = [
            what
            for what, value in (("env identity", report.env_identity), ("model fingerprint", report.model_fingerprint))
            if value is None
        ]
        if missing:
            raise InvalidArgumentError(
                f"report= carries no {' and no '.join(missing)} (written before gym_litmus recorded them, or "
                "removed), so the gate cannot tell whether it is a report of this training; run the check again "
                "(drop report=) or pass verify_report=False"
            )
        problems = []
        if report.env_identity is not None:
            venv = self.training_env
            trained = identity_of(venv.get_attr("spec", indices=[0])[0], venv.observation_space, venv.action_space)
            kwargs = trained.pop("kwargs")
            for key, value in trained.items():
                if report.env_identity.get(key) != value:
                    problems.append(f"env {key}: the report's {report.env_identity.get(key)!r}, trained {value!r}")
            for key, value in (report.env_identity.get("kwargs") or {}).items():
                if kwargs is not None and key in kwargs and kwargs[key] != value:  # a default on one side is no clash
                    problems.append(f"env keyword {key}: the report's {value}, trained {kwargs[key]}")
        if report.model_fingerprint is not None:
            model = self.approx_model
            if model is None:
                try:  # through every wrapper to the env's own attribute (VecEnv.get_attr)
                    model = self.training_env.get_attr("approx_model", indices=[0])[0]
                except AttributeError:
                    model = None
            if model is None:
                problems.append("model: the training env has no approx_model and none was given to compare")
            elif model_fingerprint(model) != report.model_fingerprint:
                problems.append("model: another f or g than the report's (their fingerprints differ)")
        if problems:
            raise InvalidArgumentError(
                "report= is not a report of this training: " + "; ".join(problems) + ". A verdict is about one env "
                "and one model: run the check on this env (drop report=), or pass the report of it"
            )

    # --- SB3 hooks --------------------------------------------------------------------
    def _on_training_start(self) -> None:
        if self.report is None:
            env = self._test_env()
            try:
                with warnings.catch_warnings():  # warned about once, above, where the caller wrote them
                    warnings.filterwarnings("ignore", "check\\(\\)'s flat option keywords", DeprecationWarning)
                    self.report = check(env, self._model_for(env), **self.check_options)
            finally:
                env.close()
            self.ran_check = True
            if self.verbose >= 1:
                print(self.report)
        elif self.verify_report:
            self._check_report_is_of_this_training(self.report)
        r = self.report
        self.logger.record("litmus/kappa", r.kappa)
        self.logger.record("litmus/rho", r.rho)
        self.logger.record("litmus/rho_null", r.rho_null)
        self.logger.record("litmus/bias_detected", int(r.bias_detected))
        self.logger.record("litmus/verdict", r.verdict)
        for key in ("kappa_learnable", "kappa_irreducible", "plant_gain"):
            value = getattr(r, key)
            if value is not None:
                self.logger.record(f"litmus/{key}", value)
        self.logger.record("litmus/passed", int(r.passed))
        self.logger.record("litmus/doubts", len(r.doubts))
        self.logger.dump(step=self.num_timesteps)
        if not r.passed:
            self.aborted = True
            self.abort_reason = (
                f"litmus verdict {r.verdict!r} (kappa={r.kappa:.4f}, rho={r.rho:.4f} vs null {r.rho_null:.4f}, "
                f"bias={'yes' if r.bias_detected else 'no'}): training an RL agent is not expected to pay off. "
                + r.explanation
                + "".join(f" Doubt: {d}" for d in r.doubts)  # the gate says where its verdict may be wrong
            )
            if self.on_fail == "raise":
                raise TrainingAborted(self.abort_reason, r)

    def _on_step(self) -> bool:
        return not self.aborted

    def _on_training_end(self) -> None:
        if self.compare_episodes and not self.aborted and self.report is not None:
            self.comparison = self._compare(self.report)
            c = self.comparison
            self.logger.record("litmus/agent_cost", c.agent_cost)
            self.logger.record("litmus/corrected_mpc_cost", c.corrected_cost)
            self.logger.record("litmus/agent_gain", c.gain)
            self.logger.record("litmus/agent_gain_ci_low", c.ci_low)
            self.logger.record("litmus/agent_gain_ci_high", c.ci_high)
            self.logger.dump(step=self.num_timesteps)
            if self.verbose >= 1:
                print(
                    f"litmus: the trained agent's J {c.agent_cost:.4g} against {c.corrected_cost:.4g} for the "
                    f"corrected MPC on {len(c.agent_costs)} episodes (agent gain {c.gain:.1%}, 95 % CI "
                    f"{c.ci_low:.1%} to {c.ci_high:.1%})"
                )

    def _compare(self, report: LitmusReport) -> AgentComparison:
        """The trained agent and the corrected MPC on the same initial states (see ``compare_episodes``)."""
        held = report.handover
        env = self._test_env()
        try:
            if held is not None:  # the check's model, task and state map
                model, task, state_fn, reset_fn = held.model, held.task, held.state_fn, held.reset_fn
            else:  # a report passed in, loaded from JSON: the gate's model and check keywords
                model = self._model_for(env)
                task = self.check_options.get("task") or getattr(model, "task", None)
                state_fn, reset_fn = self.check_options.get("state_fn"), self.check_options.get("reset_fn")
            if not isinstance(task, ControlTask):
                raise InvalidArgumentError(
                    f"compare_episodes needs the check's task: pass task= to LitmusCallback, got {type(task).__name__}"
                )
            mpc = report.policy(
                "corrected", model, task=task, state_fn=state_fn, observation_space=env.observation_space
            )
            setter = InitialStateSetter(make_to_state(state_fn), reset_fn)
            ss_states, ss_boot = phase_seed(int(self.check_options.get("seed", 0)), "compare").spawn(2)
            x0s, env_seeds = initial_states(task, self.compare_episodes, ss_states)
            agent = RawObservationAgent(self.model, unwrap_vec_normalize(self.training_env))
            j_agent = rollouts(env, agent, task, setter, x0s, env_seeds).costs
            j_mpc = rollouts(env, mpc, task, setter, x0s, env_seeds).costs
        finally:
            env.close()
        gain, lo, hi = paired_gain(np.array(j_mpc), np.array(j_agent), ss_boot)
        return AgentComparison(j_agent, j_mpc, gain, lo, hi)
