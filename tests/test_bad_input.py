"""Bad input reaches a typed error or warning, never a traceback (issues 19 and 23).

- the CLI: a ``--model`` or ``--env module:Id`` module that raises on import, has a syntax
  error, or whose factory (env constructor) raises is a usage error naming the module and
  the exception; a module in the current folder is importable, as with ``python -m``;
- names and units reach matplotlib as plain text, not mathtext;
- ``LitmusReport.from_json`` refuses deep nesting and duplicate keys with ReportFormatError;
- ``fit_model`` warns on gross outliers and on inputs that never vary.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import gym_litmus
from gym_litmus import ControlTask, LitmusReport, LitmusWarning, QuadraticCost, fit_model
from gym_litmus.cli import main
from gym_litmus.data.trajectory import Transitions
from gym_litmus.errors import ReportFormatError
from gym_litmus_envs.cartpole import CartPoleModel

# --- the CLI: --model and --env modules -----------------------------------------------------


@pytest.fixture
def user_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder on sys.path for the user's modules; they and their envs are forgotten afterwards."""
    monkeypatch.syspath_prepend(str(tmp_path))
    before, envs = set(sys.modules), set(gym.envs.registry)
    yield tmp_path
    for name in set(sys.modules) - before:
        if name.startswith("user_"):
            del sys.modules[name]
    for env_id in set(gym.envs.registry) - envs:
        del gym.envs.registry[env_id]


def _write(folder: Path, name: str, source: str) -> None:
    (folder / f"{name}.py").write_text(textwrap.dedent(source))


def _usage_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: gym-litmus") and "gym-litmus: error: " in err
    return err


MODEL_MODULES = {
    "import": ("raise RuntimeError('no licence server')\n", "RuntimeError: no licence server"),
    "syntax": ("def factory(:\n    pass\n", "SyntaxError"),
    "factory": ("def factory():\n    raise ZeroDivisionError('bad gain')\n", "ZeroDivisionError: bad gain"),
    "factory_env": ("def factory(env):\n    return env.nope\n", "AttributeError"),
    "missing_dependency": ("import no_such_dependency_q\n", "No module named 'no_such_dependency_q'"),
}


@pytest.mark.parametrize("case", sorted(MODEL_MODULES))
def test_a_model_module_or_factory_that_raises_is_a_usage_error(
    calls: list[dict[str, Any]], capsys: pytest.CaptureFixture[str], user_dir: Path, case: str
) -> None:
    source, error = MODEL_MODULES[case]
    name = f"user_model_{case}"
    _write(user_dir, name, source)
    err = _usage_error(capsys, ["--env", "Pendulum-v1", "--model", f"{name}:factory"])
    assert "argument --model:" in err and name in err
    assert error in err, err
    assert "Traceback" not in err and not calls


ENV_MODULES = {
    "import": ("raise RuntimeError('no simulator')\n", "RuntimeError: no simulator"),
    "syntax": ("x = (\n", "SyntaxError"),
    "constructor": (
        """
        import gymnasium as gym

        def make(**kwargs):
            raise OSError('cannot open the simulator')

        gym.register('UserBroken-v0', entry_point=make)
        """,
        "OSError: cannot open the simulator",
    ),
}


@pytest.mark.parametrize("case", sorted(ENV_MODULES))
def test_an_env_plugin_that_raises_is_a_usage_error(
    calls: list[dict[str, Any]], capsys: pytest.CaptureFixture[str], user_dir: Path, case: str
) -> None:
    source, error = ENV_MODULES[case]
    name = f"user_env_{case}"
    _write(user_dir, name, source)
    err = _usage_error(capsys, ["--env", f"{name}:UserBroken-v0", "--model", "_cli_model:pendulum"])
    assert "argument --env:" in err and name in err and error in err, err
    assert "Traceback" not in err and not calls


@pytest.fixture
def cwd_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The current folder is ``tmp_path``, and not on sys.path: what the ``gym-litmus`` script sees."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", ".", str(tmp_path))])
    yield tmp_path
    sys.modules.pop("user_idp", None)


def test_a_model_file_in_the_current_folder_is_importable(calls: list[dict[str, Any]], cwd_only: Path) -> None:
    _write(cwd_only, "user_idp", "from _cli_model import pendulum as factory\n")
    assert main(["--env", "Pendulum-v1", "--model", "user_idp:factory", "--no-progress"]) == 0
    assert type(calls[0]["model"]).__name__ == "Pendulum"


def test_a_module_that_is_nowhere_says_what_to_do(capsys: pytest.CaptureFixture[str], cwd_only: Path) -> None:
    err = _usage_error(capsys, ["--env", "Pendulum-v1", "--model", "user_nowhere_q:factory"])
    assert "cannot import 'user_nowhere_q'" in err
    assert str(cwd_only) in err and "PYTHONPATH" in err  # where it looked, and how to point elsewhere


def test_the_gym_litmus_script_imports_from_the_current_folder_and_reports_a_raising_factory(tmp_path: Path) -> None:
    script = shutil.which("gym-litmus", path=str(Path(sys.executable).parent))
    if script is None:
        pytest.skip("the gym-litmus script is not installed next to this Python")
    _write(tmp_path, "idp", "def factory():\n    raise RuntimeError('boom')\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = subprocess.run(
        [script, "--env", "Pendulum-v1", "--model", "idp:factory"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2, result.stderr
    assert "gym-litmus: error: argument --model: idp:factory raised RuntimeError: boom" in result.stderr
    assert "Traceback" not in result.stderr


#: The worktree these tests run, first on the path of a child process: the ``gym-litmus``
#: script imports this package then, not an installed one elsewhere.
_SOURCE = str(Path(gym_litmus.__file__).resolve().parents[1])


def _launchers() -> list[list[str]]:
    launchers = [[sys.executable, "-m", "gym_litmus"]]
    script = shutil.which("gym-litmus", path=str(Path(sys.executable).parent))
    if script is not None:  # its sys.path starts with its own folder, not the current one
        launchers.append([script])
    return launchers


@pytest.mark.parametrize("launcher", _launchers(), ids=lambda argv: Path(argv[-1]).name)
def test_both_commands_import_a_model_file_from_the_current_folder_and_say_what_to_do(
    tmp_path: Path, launcher: list[str]
) -> None:
    _write(tmp_path, "user_cwd_model", "def factory():\n    raise RuntimeError('found in the current folder')\n")
    env = {**os.environ, "PYTHONPATH": _SOURCE}
    argv = [*launcher, "--env", "Pendulum-v1", "--model"]
    found = subprocess.run(
        [*argv, "user_cwd_model:factory"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert found.returncode == 2, found.stderr
    assert "argument --model: user_cwd_model:factory raised RuntimeError: found in the current folder" in found.stderr
    assert "fix the factory there" in found.stderr and "Traceback" not in found.stderr
    missing = subprocess.run(
        [*argv, "user_cwd_nowhere:factory"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert missing.returncode == 2, missing.stderr
    # where it looked, and what to do
    assert f"which holds the current folder {tmp_path}: run gym-litmus in the folder that holds" in missing.stderr
    assert "user_cwd_nowhere.py" in missing.stderr and "PYTHONPATH" in missing.stderr


def test_a_model_attribute_that_is_not_there_lists_the_callables_there(
    calls: list[dict[str, Any]], capsys: pytest.CaptureFixture[str], user_dir: Path
) -> None:
    _write(user_dir, "user_attr", "import math\n\ndef pendulum():\n    pass\n\nclass Maker:\n    pass\n")
    err = _usage_error(capsys, ["--env", "Pendulum-v1", "--model", "user_attr:pendulm"])
    assert "'user_attr' has no attribute 'pendulm'; pass one of the callables it defines: Maker, pendulum" in err
    assert not calls


# --- names reach matplotlib as plain text ---------------------------------------------------
class DollarNames(CartPoleModel):
    """The cart pole with names and units that are broken mathtext."""

    state_names = ("$x^{", "v", "theta", "omega")
    state_units = ("$", "m/s", "rad", "rad/s")
    input_names = ("$f$",)
    input_units = ("$",)


@pytest.fixture(scope="module")
def dollar_report() -> LitmusReport:
    env = gym.make("gym_litmus/CartPole-v0", scenario="constant-bias")
    task = env.unwrapped.approx_model.task.replace(n_steps=20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym_litmus.check(
            env,
            DollarNames(),
            task=task,
            seed=0,
            n_trajectories=3,
            batch_size=2,
            min_batches=1,
            max_batches=1,
            n_workers=1,
            n_plant_episodes=1,
            progress=False,
            jit=False,
        )


def test_names_and_units_with_dollars_are_drawn_as_plain_text(dollar_report: LitmusReport) -> None:
    pytest.importorskip("matplotlib")
    from gym_litmus.report.figures import PLOT_KINDS

    page = dollar_report.to_html()  # draws every figure (mathtext is parsed when a figure is rendered)
    assert page.count("data:image/png;base64,") == len(PLOT_KINDS)
    loaded = LitmusReport.from_json(dollar_report.to_json())
    texts = []
    for kind in PLOT_KINDS:
        fig = loaded.plot(kind)
        texts += [t.get_text() for t in fig.findobj(lambda a: hasattr(a, "get_parse_math")) if not t.get_parse_math()]
    assert {"$x^{ [$]", "$f$ [$]", "w on $x^{ [$]"} <= set(texts)  # drawn as written
    assert any(t.startswith("error on $x^{\n") for t in texts)


# --- from_json: deep nesting, duplicate keys --------------------------------------------------
@pytest.mark.parametrize(
    "text",
    [
        "[" * 100_000,
        "[" * 100_000 + "]" * 100_000,
        '{"a": ' * 100_000 + "1" + "}" * 100_000,
        b"[" * 100_000,
        "[" * 500 + "]" * 500,  # within the parser's recursion limit: still far deeper than a report
    ],
    ids=["open-arrays", "arrays", "objects", "bytes", "500-deep"],
)
def test_deep_nesting_is_a_report_format_error(text: str | bytes) -> None:
    with pytest.raises(ReportFormatError, match=r"nested \d+ deep"):
        LitmusReport.from_json(text)


def test_duplicate_keys_are_refused_with_their_path(dollar_report: LitmusReport) -> None:
    text = dollar_report.to_json()
    assert text.count('"kappa": ') >= 1
    nested = text.replace('"kappa": ', '"kappa": 0.5, "kappa": ', 1)
    with pytest.raises(ReportFormatError, match=r"^knowledge: duplicate key 'kappa'"):
        LitmusReport.from_json(nested)
    top = text.replace('"schema": ', '"schema": "x", "schema": ', 1)
    assert top != text
    with pytest.raises(ReportFormatError, match=r"^report: duplicate key 'schema'"):
        LitmusReport.from_json(top)
    assert LitmusReport.from_json(text) == dollar_report


# --- fit_model: outliers, inputs that never vary ------------------------------------------------
A_TRUE = np.array([[1.0, 0.1], [-0.2, 0.95]])
B_TRUE = np.array([[0.0, 0.05], [0.1, 0.0]])


def _transitions(n_episodes: int = 10, n_steps: int = 50, held: dict[int, float] | None = None) -> Transitions:
    """Episodes of ``x+ = A x + B u + noise`` under uniform random inputs (``held``: input -> its constant value)."""
    rng = np.random.default_rng(0)
    xs, us, episode = [], [], []
    for e in range(n_episodes):
        x = [rng.uniform(-1, 1, 2)]
        for _ in range(n_steps):
            u = rng.uniform(-1, 1, 2)
            for j, v in (held or {}).items():
                u[j] = v
            us.append(u)
            x.append(A_TRUE @ x[-1] + B_TRUE @ u + rng.normal(0, 1e-3, 2))
        xs.append(np.array(x))
        episode += [e] * n_steps
    X = np.concatenate([s[:-1] for s in xs])
    XN = np.concatenate([s[1:] for s in xs])
    return Transitions(x=X, u=np.array(us), x_next=XN, y_next=XN.copy(), episode=np.array(episode))


def _fit(data: Transitions, **kwargs: Any) -> tuple[Any, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = fit_model(data, dt=0.1, **kwargs)
    return model, [str(w.message) for w in caught if issubclass(w.category, LitmusWarning)]


def test_clean_data_gives_no_warning() -> None:
    model, messages = _fit(_transitions())
    assert not messages and model.fit.n_outliers == 0 and model.fit.unidentified_inputs == ()
    np.testing.assert_allclose(model.B, B_TRUE, atol=2e-3)


@pytest.mark.parametrize("where", ["state", "input"])
def test_one_gross_outlier_is_warned_about(where: str) -> None:
    data = _transitions()
    if where == "state":  # one glitched measurement: the next state of one step, the state of the next
        data.x_next[137, 0] = data.x[138, 0] = 1e12
    else:
        data.u[137, 1] = 1e12
    model, messages = _fit(data)
    (message,) = messages
    assert "outlier" in message and "median absolute deviation" in message
    assert ("x0" if where == "state" else "u1") in message
    assert model.fit.n_outliers >= 1
    assert "outlier" in str(model)


def test_an_input_that_never_varies_is_unidentified_not_zero() -> None:
    model, messages = _fit(_transitions(held={1: 0.3}))
    (message,) = messages
    assert "u1" in message and "never varies" in message and "cannot be identified" in message
    assert model.fit.unidentified_inputs == (1,)
    np.testing.assert_allclose(model.B[:, 0], B_TRUE[:, 0], atol=2e-3)  # the other input is still identified
    assert "u1: NOT identified" in str(model)


def test_an_input_the_task_pins_at_its_held_value_needs_no_warning() -> None:
    task = ControlTask(
        u_lb=(-1.0, 0.3),
        u_ub=(1.0, 0.3),
        x0_lb=(-1.0, -1.0),
        x0_ub=(1.0, 1.0),
        stage_cost=QuadraticCost.from_arrays(np.eye(2), np.eye(2) * 0.1),
        horizon=5,
        n_steps=20,
    )
    model, messages = _fit(_transitions(held={1: 0.3}), task=task)
    assert not messages and model.fit.unidentified_inputs == (1,)


def test_collecting_with_an_mpc_of_another_model_or_a_non_mpc_is_refused_before_any_episode():
    from gym_litmus.control.mpc import MPC
    from gym_litmus.data.collect import collect_trajectories

    env = gym.make("gym_litmus/CartPole-v0")
    model = env.unwrapped.approx_model
    wrapper = gym_litmus.LitmusWrapper(env, model)
    other = MPC(CartPoleModel(), model.task, solver="compiled", jit=False)
    with pytest.raises(gym_litmus.InvalidArgumentError, match="mpc must plan with env.model"):
        collect_trajectories(wrapper, model.task, 2, seed=np.random.SeedSequence(0), mpc=other)
    with pytest.raises(gym_litmus.InvalidTypeError, match="mpc must be an MPC or None, got str"):
        collect_trajectories(wrapper, model.task, 2, seed=np.random.SeedSequence(0), mpc="mpc")
    assert wrapper.trajectories == [] and wrapper.collection_index == 0
