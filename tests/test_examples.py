"""Every example runs end to end in --quick mode."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

import gym_litmus

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def import_example(name):
    """The example module ``examples/<name>.py``, imported (the examples are scripts, not a package)."""
    import importlib

    sys.path.insert(0, str(EXAMPLES))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(EXAMPLES))


def run_example(name, out):
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name), "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_sb3_gate_example_stops_the_runs_the_test_rejects(tmp_path):
    out = run_example("sb3_gate.py", tmp_path / "gate.json")
    rows = {r["scenario"]: r for r in json.loads((tmp_path / "gate.json").read_text())}
    assert set(rows) == {"velocity-noise", "state-noise", "constant-bias"}
    for r in rows.values():
        assert r["aborted"] == (r["verdict"] != "rl-recommended")
        if r["aborted"]:
            assert r["timesteps"] <= 4  # one vectorised step of 4 envs
    assert "STOPPED" in out


@pytest.mark.filterwarnings("ignore")
def test_validate_example_scores_rl_and_mpc_side_by_side(tmp_path):
    out = run_example("validate_cartpole.py", tmp_path / "v.json")
    res = json.loads((tmp_path / "v.json").read_text())
    assert set(res) == {"constant-bias", "velocity-noise"}
    for r in res.values():
        assert len(r["rl_costs"]) == len(r["mpc_costs"]) == 2
    assert "ours vs paper" in out


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize(("name", "n_reports"), [("cartpole.py", 3), ("cstr.py", 1), ("quadrotor2d.py", 2)])
def test_benchmark_examples_print_reports_and_save_json(name, n_reports, tmp_path):
    out = run_example(name, tmp_path)
    assert out.count("LitmusReport") == n_reports
    assert out.count("ours vs paper") == n_reports
    reports = list(tmp_path.glob("*.json"))
    assert len(reports) == n_reports
    for path in reports:
        gym_litmus.LitmusReport.from_json(path.read_text())


@pytest.mark.filterwarnings("ignore")
def test_own_wrapper_gate_example_tests_the_wrapped_env(tmp_path):
    out = run_example("own_wrapper_gate.py", tmp_path / "gate.json")
    rows = {r["env"]: r for r in json.loads((tmp_path / "gate.json").read_text())}
    plain, pushed = rows["registered env"], next(r for k, r in rows.items() if k.startswith("with ConstantPush"))
    assert plain["kappa"] < 1e-6 < pushed["kappa"]  # the gate saw the push the model does not know
    assert "'ConstantPush'" in out and "bias: x1" in out


@pytest.mark.filterwarnings("ignore")
def test_calibrate_example_fits_the_constants_and_checks_again(tmp_path):
    out = run_example("calibrate.py", tmp_path)
    assert out.count("LitmusReport") == 2  # before and after calibration
    assert "before -> after" in out and "Calibration of 3 parameter(s)" in out
    for name in ("cartpole_before.json", "cartpole_after.json"):
        gym_litmus.LitmusReport.from_json((tmp_path / name).read_text())
    both = gym_litmus.LitmusReport.from_json((tmp_path / "cartpole_calibrate_true.json").read_text())
    assert both.calibration is not None and both.calibrated is not None  # check(..., calibrate=True) ran twice
    res = json.loads((tmp_path / "calibration.json").read_text())
    assert set(res["cartpole"]["calibration"]["params"]) == {"m_cart", "m_pole", "half_length"}
    if "pointmaze" in res:  # gymnasium-robotics installed
        got, exact = res["pointmaze"]["calibration"]["params"], res["pointmaze"]["mujoco_discrete"]
        assert got["gain"] == pytest.approx(exact["gain"], rel=1e-6)
        assert got["damping"] == pytest.approx(exact["damping"], rel=1e-6)
