"""benchmarks/rl_confirmation.py: its --quick mode on one case, resumed from its file, a damaged file refused."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "rl_confirmation.py"
CASE = "cartpole-constant-bias"


def _module():
    spec = importlib.util.spec_from_file_location("rl_confirmation", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("rl_confirmation", module)  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rl_confirmation")
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--only", CASE, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc.stdout


def test_quick_mode_scores_the_agent_beside_the_three_mpcs_on_the_same_episodes(quick_run):
    out, stdout = quick_run
    saved = json.loads((out / f"{CASE}.json").read_text())
    assert saved["settings"] == {"budget": 300, "seeds": 1, "n_eval": 2, "seed": 0, "quick": True}
    r = saved["results"]
    assert r["verdict"] == "rl-recommended"
    c = r["controllers"]
    assert len(c["agent"]["costs"]) == 1 and len(c["agent"]["costs"][0]) == 2
    for name in ("nominal MPC", "corrected MPC", "true-model MPC"):
        assert len(c[name]["costs"]) == 2 and c[name]["ci"][0] <= c[name]["mean"] <= c[name]["ci"][1]
    # the bias is all the model lacks: the corrected MPC plans as the true model's does, and beats the nominal
    assert c["corrected MPC"]["mean"] < c["nominal MPC"]["mean"]
    assert c["corrected MPC"]["mean"] == pytest.approx(c["true-model MPC"]["mean"], rel=1e-3)
    assert c["agent"]["mean"] > c["corrected MPC"]["mean"]  # 300 steps of SAC learn nothing yet
    assert "agent over corrected MPC" in stdout and "written to" in stdout


def test_a_rerun_resumes_from_the_verified_file_and_a_damaged_one_is_refused(quick_run, capsys):
    out, _ = quick_run
    module = _module()
    path = out / f"{CASE}.json"
    args = ["--quick", "--only", CASE, "--out", str(out)]
    assert module.main(args) == 0
    assert "resumed from" in capsys.readouterr().out  # no training the second time
    settings = {"budget": 300, "seeds": 1, "n_eval": 2, "seed": 0, "quick": True}
    with pytest.raises(module.ResultError, match="settings"):
        module.load(path, CASE, dict(settings, budget=301))
    text = path.read_text()
    try:
        edited = text.replace('"verdict": "rl-recommended"', '"verdict": "model-based-sufficient"')
        assert edited != text
        path.write_text(edited)  # still valid JSON of the right shape: only the digest tells
        assert module.main(args) == 1
        assert "sha256 does not match" in capsys.readouterr().err
        path.write_text(text[:-40])
        with pytest.raises(module.ResultError, match="cannot be read as JSON"):
            module.load(path, CASE, settings)
    finally:
        path.write_text(text)
    assert module.load(path, CASE, settings)["verdict"] == "rl-recommended"
