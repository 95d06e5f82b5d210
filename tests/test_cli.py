"""The ``gym-litmus`` command: bad input is a usage error, failures during a run have messages."""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from _fakes import FakeReport

import gym_litmus
from gym_litmus import cli
from gym_litmus.errors import InvalidArgumentError


@pytest.fixture
def no_check(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if a check starts: bad input must be refused before any work."""

    def check(*args: Any, **kwargs: Any) -> None:
        pytest.fail("gym_litmus.check ran although the input was bad")

    monkeypatch.setattr(gym_litmus, "check", check)


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    """Replace gym_litmus.check by a fake that records each call's env, scenario and keywords."""
    recorded: list[dict[str, Any]] = []

    def check(env: Any, model: Any, **kwargs: Any) -> FakeReport:
        recorded.append({"env_id": env.spec.id, "scenario": getattr(env.unwrapped, "scenario", None), **kwargs})
        return FakeReport()

    monkeypatch.setattr(gym_litmus, "check", check)
    return recorded


def _raising_check(monkeypatch: pytest.MonkeyPatch, error: BaseException) -> None:
    def check(*args: Any, **kwargs: Any) -> None:
        raise error

    monkeypatch.setattr(gym_litmus, "check", check)


def _usage_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """Run the CLI, assert argparse's exit status 2, and return stderr."""
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: gym-litmus")
    return err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--scenario", "bogus"], "argument --scenario: cannot make gym_litmus/CartPole-v0 with scenario='bogus'"),
        (["--seed", "-1"], "argument --seed: must be an int >= 0, got '-1'"),
        (["--workers", "0"], "argument --workers: must be an int >= 1, got '0'"),
        (["--n-trajectories", "-5"], "argument --n-trajectories: must be an int >= 1, got '-5'"),
        (["--w-quantile", "0.7"], "argument --w-quantile: must be a number in [0, 0.5), got '0.7'"),
        (["--w-quantile", "-0.1"], "argument --w-quantile: must be a number in [0, 0.5), got '-0.1'"),
        (["--w-quantile", "nan"], "argument --w-quantile: must be a number in [0, 0.5), got 'nan'"),
        (["--env", "Nope-v0"], "argument --env: Environment `Nope` doesn't exist"),
        (["--env", "no_such_module:Nope-v0"], "argument --env: No module named 'no_such_module'"),
        # a Discrete action space is refused for what it is, before any model is asked for or imported
        (["--env", "CartPole-v1"], "argument --env: CartPole-v1 cannot be tested: env.action_space is Discrete(2): "),
        (["--env", "CartPole-v1", "--model", "no_such_module_xyz:f"], "supports continuous (Box) inputs only"),
        (["--env", "MountainCar-v0"], "What to do: use a continuous version of the env (here: MountainCarContinuous"),
        # --quick must not paper over a bad value the user gave
        (["--quick", "--workers", "0"], "argument --workers: must be an int >= 1, got '0'"),
        (["--quick", "--n-trajectories", "0"], "argument --n-trajectories: must be an int >= 1, got '0'"),
        # the command line always has a model: a flag that would change nothing is refused, not ignored
        (["--identify", "quadratic"], "argument --identify: 'quadratic' chooses the model check(env, None, task=...)"),
    ],
)
def test_bad_value_is_a_usage_error_before_any_check(
    no_check: None, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    assert message in _usage_error(capsys, argv)


@pytest.mark.parametrize("option", ["--json", "--checkpoint"])
def test_output_dir_that_is_a_file_is_a_usage_error(
    no_check: None, capsys: pytest.CaptureFixture[str], tmp_path: Path, option: str
) -> None:
    file = tmp_path / "file"
    file.write_text("not a directory")
    err = _usage_error(capsys, [option, str(file)])
    assert f"argument {option}: {file} exists and is not a directory" in err


@pytest.mark.parametrize("option", ["--json", "--checkpoint"])
def test_output_dir_that_cannot_be_created_is_a_usage_error(
    no_check: None, capsys: pytest.CaptureFixture[str], tmp_path: Path, option: str
) -> None:
    (tmp_path / "file").write_text("not a directory")
    target = tmp_path / "file" / "out"  # a file in the way: fails even as root
    err = _usage_error(capsys, [option, str(target)])
    assert f"argument {option}: cannot write to {target}" in err


@pytest.mark.parametrize("option", ["--json", "--checkpoint"])
def test_read_only_output_dir_is_a_usage_error(
    no_check: None, capsys: pytest.CaptureFixture[str], tmp_path: Path, option: str
) -> None:
    d = tmp_path / "ro"
    d.mkdir()
    os.chmod(d, 0o500)
    try:
        try:
            (d / "probe").write_text("x")
        except OSError:
            target = d
        else:  # root writes through permission bits; /sys refuses everyone
            (d / "probe").unlink()
            target = Path("/sys/gym_litmus_out")
            if not Path("/sys").is_dir():
                pytest.skip("no read-only directory to try")
        err = _usage_error(capsys, [option, str(target)])
        assert f"argument {option}: cannot" in err and str(target) in err
    finally:
        os.chmod(d, 0o700)


def test_json_write_failing_after_a_check_prints_the_report_and_exits_1(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "out"

    def check(*args: Any, **kwargs: Any) -> FakeReport:
        # the directory passed the up-front check, then something replaced it by a file
        shutil.rmtree(out)
        out.write_text("in the way")
        return FakeReport()

    monkeypatch.setattr(gym_litmus, "check", check)
    assert cli.main(["--scenario", "velocity-noise", "--json", str(out)]) == 1
    captured = capsys.readouterr()
    assert "FakeReport" in captured.out
    assert f"error: cannot write {out / 'gym_litmus_CartPole-v0_velocity-noise.json'}" in captured.err
    assert f"error: the JSON reports in {out} are incomplete" in captured.err
    assert "Traceback" not in captured.err


def test_checkpoint_passes_one_path_per_env_and_scenario(calls: list[dict[str, Any]], tmp_path: Path) -> None:
    ckpt = tmp_path / "ckpt"
    assert cli.main(["--checkpoint", str(ckpt), "--scenario", "velocity-noise", "--scenario", "constant-bias"]) == 0
    assert ckpt.is_dir()
    assert [c["execution"].checkpoint for c in calls] == [
        ckpt / "gym_litmus_CartPole-v0_velocity-noise",
        ckpt / "gym_litmus_CartPole-v0_constant-bias",
    ]


def test_module_id_gets_the_env_defaults_and_safe_file_names(calls: list[dict[str, Any]], tmp_path: Path) -> None:
    env_id = "gym_litmus_envs:gym_litmus/CartPole-v0"
    assert cli.main(["--env", env_id, "--json", str(tmp_path)]) == 0
    assert [c["scenario"] for c in calls] == ["velocity-noise", "state-noise", "constant-bias"]
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [
        "gym_litmus_envs_gym_litmus_CartPole-v0_constant-bias.json",
        "gym_litmus_envs_gym_litmus_CartPole-v0_state-noise.json",
        "gym_litmus_envs_gym_litmus_CartPole-v0_velocity-noise.json",
        "summary.json",
    ]


def test_quick_changes_only_values_the_user_did_not_give(calls: list[dict[str, Any]]) -> None:
    assert cli.main(["--quick", "--scenario", "state-noise"]) == 0
    assert cli.main(["--quick", "--scenario", "state-noise", "--n-trajectories", "7", "--workers", "2"]) == 0
    got = [(c["options"].collection.n_trajectories, c["execution"].n_workers) for c in calls]
    assert got == [(3, 1), (7, 2)]
    assert all(c["task"].n_steps == 40 and c["options"].kappa.max_batches == 2 for c in calls)
    assert all(c["execution"].jit is False for c in calls)  # a smoke test's C code would serve no real run
    calls.clear()
    assert cli.main(["--quick", "--scenario", "state-noise", "--max-batches", "5"]) == 0
    assert calls[0]["options"].kappa.max_batches == 5  # given, so kept
    calls.clear()
    # without --quick: the three cart-pole checks on check()'s defaults, and no checkpoint keyword
    assert cli.main([]) == 0
    assert [(c["env_id"], c["scenario"]) for c in calls] == [
        ("gym_litmus/CartPole-v0", "velocity-noise"),
        ("gym_litmus/CartPole-v0", "state-noise"),
        ("gym_litmus/CartPole-v0", "constant-bias"),
    ]
    assert all(
        c["options"] == gym_litmus.CheckOptions() and c["execution"] == gym_litmus.ExecutionOptions() for c in calls
    )
    assert not any("task" in c for c in calls)


def test_ctrl_c_prints_interrupted_and_exits_130(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _raising_check(monkeypatch, KeyboardInterrupt())
    try:
        code = cli.main(["--scenario", "velocity-noise"])
    except KeyboardInterrupt:  # let it out and pytest would stop the whole session
        pytest.fail("KeyboardInterrupt escaped gym-litmus")
    assert code == 130
    assert capsys.readouterr().err == "interrupted\n"


def test_package_error_prints_its_message_and_exits_1_other_errors_keep_their_traceback(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _raising_check(monkeypatch, InvalidArgumentError("something the user can fix"))
    assert cli.main(["--scenario", "velocity-noise"]) == 1
    assert capsys.readouterr().err == "error: something the user can fix\n"
    _raising_check(monkeypatch, RuntimeError("a bug"))
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["--scenario", "velocity-noise"])


@pytest.mark.filterwarnings("ignore:kappa did not converge")  # expected of --quick's two batches
def test_quick_run_is_labelled_a_smoke_test_and_writes_json(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    argv = ["--scenario", "velocity-noise", "--quick", "--no-progress", "--workers", "1", "--json", str(tmp_path)]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    label = "smoke test (--quick): tiny settings, not a verdict"
    assert out.startswith(label) and out.count(label) == 1
    saved = json.loads((tmp_path / "gym_litmus_CartPole-v0_velocity-noise.json").read_text())
    report = gym_litmus.LitmusReport.from_dict(saved)
    assert report.n_trajectories == 3
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [row["scenario"] for row in summary] == ["velocity-noise"]


def test_python_m_gym_litmus_version() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "gym_litmus", "--version"], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip() == f"gym-litmus {importlib.metadata.version('gym-litmus')}"


def test_quick_is_announced_once_first(calls: list[dict[str, Any]], capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--quick", "--scenario", "state-noise", "--scenario", "constant-bias"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(cli.QUICK_LABEL + "\n") and out.count(cli.QUICK_LABEL) == 1, out
    assert len(calls) == 2


def test_the_table_of_an_env_without_scenarios_has_no_scenario_column(
    calls: list[dict[str, Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["--env", "Pendulum-v1", "--model", "_cli_model:pendulum", "--no-progress"]) == 0
    header = capsys.readouterr().out.splitlines()[-2]
    assert header.split()[0] == "verdict" and "None" not in header, header
    assert cli.main(["--scenario", "state-noise"]) == 0  # an env with scenarios keeps the column
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2].split()[0] == "scenario" and lines[-1].split()[0] == "state-noise"


def test_warnings_print_as_warning_lines_without_a_source_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import warnings

    def check(*args: Any, **kwargs: Any) -> FakeReport:
        warnings.warn("the kappa loops' nominal MPC costs 10x the plant's", gym_litmus.LitmusWarning, stacklevel=2)
        warnings.warn("kappa did not converge to tol=0.001", RuntimeWarning, stacklevel=2)
        return FakeReport()

    monkeypatch.setattr(gym_litmus, "check", check)
    before = warnings.showwarning
    assert cli.main(["--scenario", "state-noise", "--no-progress"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert "warning: the kappa loops' nominal MPC costs 10x the plant's" in err
    assert "warning: kappa did not converge to tol=0.001" in err
    assert not [line for line in err if "Warning:" in line or ".py:" in line or "gym_litmus.check(" in line], err
    assert warnings.showwarning is before  # only the command's run prints them so


def test_the_main_job_waits_at_exit_for_its_compiles_and_quick_does_not(
    calls: list[dict[str, Any]], monkeypatch: pytest.MonkeyPatch
) -> None:
    from gym_litmus.control import jit

    monkeypatch.setattr(jit, "_EXIT_DEFAULT", [jit.DEFAULT_EXIT_WAIT])
    monkeypatch.delenv(jit.EXIT_WAIT_VARIABLE, raising=False)
    assert cli.main(["--quick", "--scenario", "state-noise"]) == 0
    assert jit._exit_wait() == 0.0  # a smoke test: no wait, as any script
    assert cli.main(["--scenario", "state-noise"]) == 0
    assert jit._exit_wait() == cli.EXIT_COMPILE_WAIT == 60  # the job that is run again
    monkeypatch.setenv(jit.EXIT_WAIT_VARIABLE, "0")
    assert jit._exit_wait() == 0.0  # the variable wins


def test_the_summary_table_aligns_its_columns_and_marks_missing_figures() -> None:
    rows = [
        {"scenario": "a", "plant_gain": 0.0, "kappa": 0.03205, "rho": None, "bias_detected": False, "n_scenarios": 40},
        {
            "scenario": "bb",
            "plant_gain": 6.4057e-05,
            "kappa": 0.3321,
            "rho": 0.5,
            "bias_detected": True,
            "n_scenarios": 200,
        },
    ]
    columns = ["scenario", "plant_gain", "kappa", "rho", "bias_detected", "n_scenarios"]
    lines = cli.summary_table(rows, columns).splitlines()
    assert lines[0].split() == columns
    assert lines[1].split() == ["a", "0.0000e+00", "0.0321", "-", "False", "40"]  # a tiny figure: the column in e
    assert lines[2].split() == ["bb", "6.4057e-05", "0.3321", "0.5000", "True", "200"]
    assert len({len(line) for line in lines}) == 1  # right-aligned to one width
    assert lines[1].index("0.0321") == lines[2].index("0.3321")
