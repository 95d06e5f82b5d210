"""Progress that tells the truth: kappa's bar counts scenarios, a one-time compile is announced, validate()'s bar."""

from __future__ import annotations

from typing import Any

import casadi as ca
import pytest

import gym_litmus
from gym_litmus.measure import knowledge
from gym_litmus.runtime.progress import announce, progress_scope


@pytest.fixture(autouse=True)
def quiet_log() -> Any:
    """gym_litmus's log not showing INFO, as in library use (the CLI's tests turn it on for the process)."""
    import logging

    log = logging.getLogger("gym_litmus")
    level = log.level
    log.setLevel(logging.WARNING)
    yield
    log.setLevel(level)


class FakeBar:
    def __init__(self, total: int | None, desc: str, enabled: bool | None, **kwargs: Any) -> None:
        self.total, self.desc, self.kwargs = total, desc, kwargs
        self.n, self.postfixes, self.closed = 0, [], False

    def update(self, n: int) -> None:
        self.n += n

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        self.postfixes.append(text)

    def close(self) -> None:
        self.closed = True


def test_the_kappa_bar_counts_scenarios_and_shows_kappa_with_its_interval(
    monkeypatch: pytest.MonkeyPatch, double_integrator: Any
) -> None:
    bars: list[FakeBar] = []

    def progress_bar(*args: Any, **kwargs: Any) -> FakeBar:
        bars.append(FakeBar(*args, **kwargs))
        return bars[-1]

    monkeypatch.setattr(knowledge, "progress_bar", progress_bar)
    W = gym_litmus.DisturbanceSet((-0.01, -0.01), (0.01, 0.01))
    result = knowledge.knowledge_advantage(
        double_integrator, W, batch_size=3, min_batches=2, max_batches=50, loop="stepwise", jit=False
    )
    (bar,) = bars
    assert bar.total is None  # kappa converges long before max_batches: no total it would never reach
    assert bar.n == result.n_scenarios and bar.closed and bar.kwargs == {"unit": "scenario"}
    assert len(bar.postfixes) == len(result.history)
    assert bar.postfixes[-1].startswith(f"kappa {result.kappa:.3f} (95% CI ")


def test_announce_follows_the_scope_and_defers_to_a_configured_log(capsys: pytest.CaptureFixture[str]) -> None:
    with progress_scope(True):
        announce("compiling now")
    with progress_scope(False):
        announce("not shown")
    assert capsys.readouterr().err == "compiling now\n"
    import logging

    log = logging.getLogger("gym_litmus")
    handler = logging.NullHandler()
    log.setLevel(logging.INFO)  # as the CLI does: the compile is logged, so no second line (quiet_log restores)
    log.addHandler(handler)
    try:
        with progress_scope(True):
            announce("the log says it")
    finally:
        log.removeHandler(handler)
    assert capsys.readouterr().err == ""


def test_a_one_time_compile_is_announced_when_progress_is_on(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Any
) -> None:
    from gym_litmus.control.jit import compile_function, compiler

    if compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    x = ca.SX.sym("x")
    with progress_scope(True):
        f = compile_function(ca.Function("announced", [x], [3 * x]))
        compile_function(ca.Function("announced", [x], [3 * x]))  # cached: no second line
    assert float(f(2.0)) == 6.0
    err = capsys.readouterr().err
    assert err.count("gym_litmus: compiling announced to C, once") == 1
    start, end = err.index("compiling announced to C"), err.index("gym_litmus: compiled announced to C in ")
    assert start < end and err.count("compiled announced to C in ") == 1  # its end is said too, once


def test_validate_limits_torch_threads_and_restores_them() -> None:
    torch = pytest.importorskip("torch")
    from gym_litmus.validate import _torch_threads

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with _torch_threads(1):
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with _torch_threads(None):
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    with pytest.raises(gym_litmus.InvalidArgumentError, match="torch_threads must be None or an int >= 1"):
        gym_litmus.validate(None, object(), torch_threads=0)  # type: ignore[arg-type]


def test_validate_shows_sb3s_own_progress_bar(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("stable_baselines3")
    import gymnasium as gym
    from stable_baselines3 import PPO

    seen: list[Any] = []
    real = PPO.learn

    def learn(self: Any, *args: Any, **kwargs: Any) -> Any:
        seen.append(kwargs.get("progress_bar"))
        kwargs["progress_bar"] = False  # the bar itself is SB3's; keep the test's output clean
        return real(self, *args, **kwargs)

    monkeypatch.setattr(PPO, "learn", learn)
    env = gym.make("gym_litmus/CartPole-v0", scenario="none")
    model = env.unwrapped.approx_model
    task = model.task.replace(n_steps=10)
    kwargs = dict(task=task, algo="PPO", total_timesteps=64, n_eval=1, curve_points=1, algo_kwargs={"n_steps": 64})
    gym_litmus.validate(env, model, progress=True, **kwargs)
    gym_litmus.validate(env, model, progress=False, **kwargs)
    assert seen == [True, False]


@pytest.mark.parametrize("progress", [None, False])
def test_without_a_terminal_each_stage_writes_one_line(progress: bool | None) -> None:
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(
        f"""
        import gymnasium as gym, gym_litmus
        env = gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise")
        options = gym_litmus.CheckOptions.of(n_trajectories=8, max_batches=3, n_plant_episodes=2)
        execution = gym_litmus.ExecutionOptions(n_workers=1, progress={progress!r})
        gym_litmus.check(env, seed=0, options=options, execution=execution)
        """
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    ours = [ln.removeprefix("gym_litmus: ") for ln in done.stderr.splitlines() if ln.startswith("gym_litmus: ")]
    lines = [ln for ln in ours if " done in " in ln]
    if progress is False:
        assert lines == []
    else:
        stages = [ln.split(" done in ")[0] for ln in lines]
        assert stages[:3] == ["pre-flight", "collecting data", "identifying W"]
        assert "kappa loops" in stages and "plant check" in stages and "figure data" in stages
        assert all(ln.endswith(" s") for ln in lines)
        # each stage also says when it starts, so a log tells a slow stage from a hung one
        for stage in stages:
            start, end = (
                ours.index(f"{stage} ..."),
                next(i for i, ln in enumerate(ours) if ln.startswith(stage + " done")),
            )
            assert start < end
