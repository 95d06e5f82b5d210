"""The Reacher example (a newcomer's model of Reacher-v5, a target carried in the state) runs end to end."""

import pytest
from test_examples import run_example

import gym_litmus

pytest.importorskip("mujoco")


def test_reacher_example_runs_and_its_corrected_mpc_converges(tmp_path):
    stdout = run_example("reacher.py", tmp_path)
    assert "ModelCheck" in stdout
    report = gym_litmus.LitmusReport.from_json((tmp_path / "reacher.json").read_text())
    assert report.env_id == "Reacher-v5" and report.reset_method == "mujoco-set_state"
    assert report.correction is not None and report.irreducible is not None
    # the corrected MPC's compiled steps converge (few fall back to IPOPT). The mechanism
    # that once broke them on this env's default check, the target's velocity standardised
    # by a spread of nothing, is held by test_correction_family: --quick's small fit does
    # not show it
    for stage in (report.learnable, report.irreducible, report.plant):
        assert stage.solver.n_retried <= 0.05 * stage.solver.n_solves, stage.solver
