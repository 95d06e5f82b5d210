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
from typing import Any, Literal

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback

from gym_litmus.data.envspec import remake_env
from gym_litmus.data.recording import identity_of, model_fingerprint
from gym_litmus.errors import InvalidArgumentError, InvalidTypeError, TrainingAborted
from gym_litmus.model.approx import ApproxModel
from gym_litmus.pipeline.check import check
from gym_litmus.pipeline.options import CheckOptions, ExecutionOptions
from gym_litmus.report.litmus_report import LitmusReport

__all__ = ["LitmusCallback"]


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
        **check_options: The flat keywords of :func:`gym_litmus.check` (deprecated there:
            pass ``options`` and ``execution``).

    Attributes:
        report: The :class:`LitmusReport`, once training started.
        aborted: Whether this callback stopped training.
        abort_reason: Why, in words (``None`` while not aborted).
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
        **check_options: Any,
    ) -> None:
        super().__init__(verbose)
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
        self.logger.dump(step=self.num_timesteps)
        if not r.passed:
            self.aborted = True
            self.abort_reason = (
                f"litmus verdict {r.verdict!r} (kappa={r.kappa:.4f}, rho={r.rho:.4f} vs null {r.rho_null:.4f}, "
                f"bias={'yes' if r.bias_detected else 'no'}): training an RL agent is not expected to pay off. "
                + r.explanation
            )
            if self.on_fail == "raise":
                raise TrainingAborted(self.abort_reason, r)

    def _on_step(self) -> bool:
        return not self.aborted
