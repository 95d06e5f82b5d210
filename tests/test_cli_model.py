"""``gym-litmus --env ID --model module:factory``: your own model on any registered env; ``--plot`` and ``--html``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

from gym_litmus import cli
from gym_litmus.report.figures import PLOT_KINDS


def _usage_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


@pytest.mark.filterwarnings("ignore::gym_litmus.LitmusWarning", "ignore:kappa did not converge")
def test_own_model_on_a_classic_control_env_writes_figures_and_html(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    figs, page = tmp_path / "figs", tmp_path / "out" / "report.html"
    argv = ["--env", "Pendulum-v1", "--model", "_cli_model:pendulum", "--quick", "--no-progress"]
    assert cli.main([*argv, "--plot", str(figs), "--html", str(page)]) == 0
    out = capsys.readouterr().out
    label = cli.QUICK_LABEL
    assert out.startswith(label + "\n") and out.count(label) == 1  # said once, first (not before each report)
    assert "theta" in out and "rad/s" in out  # the model's names and units
    assert sorted(p.name for p in figs.iterdir()) == [f"Pendulum-v1_{kind}.png" for kind in sorted(PLOT_KINDS)]
    text = page.read_text(encoding="utf-8")
    assert text.count("data:image/png;base64,") == len(PLOT_KINDS) and label in text


@pytest.mark.parametrize("factory", ["_cli_model:pendulum", "_cli_model:pendulum_tuple", "_cli_model:pendulum_for"])
def test_each_factory_form_passes_model_task_and_state_fn(calls: list[dict[str, Any]], factory: str) -> None:
    import _cli_model

    assert cli.main(["--env", "Pendulum-v1", "--model", factory, "--no-progress"]) == 0
    (call,) = calls
    assert call["env_id"] == "Pendulum-v1" and isinstance(call["model"], _cli_model.Pendulum)
    assert call["task"] == _cli_model.pendulum_task() and call["state_fn"] is _cli_model.angle_state


def test_a_plugin_id_with_a_model(calls: list[dict[str, Any]]) -> None:
    env_id = "gym_litmus_envs:gym_litmus/CartPole-v0"
    factory = "gym_litmus_envs.cartpole:CartPoleModel"  # a class is a factory too
    assert cli.main(["--env", env_id, "--scenario", "state-noise", "--model", factory]) == 0
    assert type(calls[0]["model"]).__name__ == "CartPoleModel" and calls[0]["task"] == calls[0]["model"].task


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("_cli_model", "argument --model: expected MODULE:FACTORY"),
        ("no_such_module_xyz:f", "argument --model: cannot import 'no_such_module_xyz'"),
        ("_cli_model:nope", "argument --model: '_cli_model' has no attribute 'nope'"),
        ("_cli_model:DT", "is not callable"),
        ("_cli_model:not_a_model", "argument --model: _cli_model:not_a_model returned no valid model: model.nx"),
        ("_cli_model:model_only", "gave no ControlTask (got NoneType); return (model, task) or set model.task"),
    ],
)
def test_a_bad_model_is_a_usage_error_before_any_check(
    calls: list[dict[str, Any]], capsys: pytest.CaptureFixture[str], spec: str, message: str
) -> None:
    assert message in _usage_error(capsys, ["--env", "Pendulum-v1", "--model", spec])
    assert not calls


def test_an_env_without_a_model_asks_for_model(calls: list[dict[str, Any]], capsys: pytest.CaptureFixture[str]) -> None:
    err = _usage_error(capsys, ["--env", "Pendulum-v1"])
    assert "Pendulum-v1 has no approx_model attribute; pass your model with --model MODULE:FACTORY" in err


@pytest.mark.parametrize("option", ["--plot", "--html"])
def test_figures_without_matplotlib_are_a_usage_error(
    calls: list[dict[str, Any]],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    option: str,
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    err = _usage_error(capsys, ["--scenario", "state-noise", option, str(tmp_path / "x")])
    assert f"argument {option}: the figures need matplotlib: pip install gym-litmus[plot]" in err
    assert not calls


def test_html_that_is_a_directory_is_a_usage_error(
    calls: list[dict[str, Any]], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    err = _usage_error(capsys, ["--scenario", "state-noise", "--html", str(tmp_path)])
    assert f"argument --html: {tmp_path} is a directory" in err
