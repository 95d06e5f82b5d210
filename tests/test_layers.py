"""The wings import only downward (issue 20): import-linter's contracts hold, and catch a break."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytest.importorskip("importlinter", reason="import-linter is in the [test] extra")


def _lint(tree: Path) -> subprocess.CompletedProcess[str]:
    """``lint-imports`` on the package copy in ``tree`` (gym_litmus/ and gym_litmus_envs/ side by side)."""
    shutil.copy(ROOT / "pyproject.toml", tree / "pyproject.toml")
    env = {**os.environ, "PYTHONPATH": str(tree)}
    lint = Path(sys.executable).with_name("lint-imports")
    return subprocess.run([str(lint), "--no-cache"], cwd=tree, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    shutil.copytree(ROOT / "gym_litmus", tmp_path / "gym_litmus", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "envs", tmp_path / "gym_litmus_envs", ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def test_the_contracts_hold(tree: Path) -> None:
    run = _lint(tree)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "2 kept, 0 broken" in run.stdout


@pytest.mark.parametrize(
    "module, upward",
    [
        ("model/names.py", "    from gym_litmus.report import findings  # noqa: F401\n"),  # a deferred import counts
        ("data/wrapper.py", "from gym_litmus.measure import sanity  # noqa: F401\n"),
    ],
)
def test_an_upward_import_breaks_the_build(tree: Path, module: str, upward: str) -> None:
    path = tree / "gym_litmus" / module
    text = path.read_text()
    if upward.startswith("    "):  # inside a function, as the circle's old dodges were
        text += "\n\ndef _dodge() -> None:\n" + upward
    else:
        text = text.replace("from __future__ import annotations\n", "from __future__ import annotations\n" + upward, 1)
    path.write_text(text)
    run = _lint(tree)
    assert run.returncode != 0 and "BROKEN" in run.stdout, run.stdout
