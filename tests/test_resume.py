"""Kill tests: no orphan worker after SIGKILL or SIGTERM of the parent; resume after SIGKILL.

Each test runs a check in a subprocess (the job below) and kills it: at a chosen point
(the job kills itself right after a checkpoint write, or half-way through one), or
from outside once its pool workers are up.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from gym_litmus import LitmusReport

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc, sends POSIX signals")

JOB = textwrap.dedent(
    """
    import os, signal, sys, warnings
    warnings.simplefilter("ignore")
    import gymnasium as gym
    import gym_litmus
    from gym_litmus.data import checkpoint
    from gym_litmus.data import recording
    out, ckpt, kill_at, workers = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    what, _, count = kill_at.partition(":")
    seen = {"n": 0}

    def maybe_die():
        seen["n"] += 1
        if seen["n"] == int(count):
            os.kill(os.getpid(), signal.SIGKILL)

    if what == "episode":  # right after the n-th episode file is whole
        save = checkpoint.Checkpoint.save_episode
        def save_episode(self, *a):
            save(self, *a); maybe_die()
        checkpoint.Checkpoint.save_episode = save_episode
    elif what == "batch":  # right after the n-th kappa batch file is whole
        save = checkpoint.BatchStore.save
        def save_batch(self, *a):
            save(self, *a); maybe_die()
        checkpoint.BatchStore.save = save_batch
    elif what == "midwrite":  # half-way through the n-th write: the temporary file exists, the rename never comes
        real = recording.os.replace
        def replace(src, dst):
            seen["n"] += str(dst).startswith(ckpt)  # the compile cache renames files too
            if seen["n"] == int(count) and str(dst).startswith(ckpt):
                os.kill(os.getpid(), signal.SIGKILL)
            real(src, dst)
        recording.os.replace = replace

    env = gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise")
    model = env.unwrapped.approx_model
    report = gym_litmus.check(
        env, model, task=model.task.replace(n_steps=40), n_trajectories=6, batch_size=4, min_batches=4,
        max_batches=5, tol=1e-12, n_plant_episodes=3, n_workers=workers, progress=False,
        checkpoint=None if ckpt == "-" else ckpt,
    )
    open(out, "w").write(report.to_json())
    """
)


def _job(tmp_path: Path, out: str, ckpt: str, kill_at: str = "none:0", workers: int = 1) -> subprocess.CompletedProcess:
    script = tmp_path / "job.py"
    script.write_text(JOB)
    return subprocess.run(
        [sys.executable, str(script), out, ckpt, kill_at, str(workers)],
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> LitmusReport:
    tmp = tmp_path_factory.mktemp("uninterrupted")
    out = tmp / "report.json"
    run = _job(tmp, str(out), "-")
    assert run.returncode == 0, run.stderr
    return LitmusReport.from_json(out.read_text())


@pytest.mark.parametrize("kill_at", ["episode:3", "midwrite:4", "batch:2", "midwrite:9"])
def test_resume_after_sigkill_gives_the_uninterrupted_report(tmp_path, uninterrupted, kill_at):
    ckpt, out = tmp_path / "ckpt", tmp_path / "report.json"
    killed = _job(tmp_path, str(out), str(ckpt), kill_at)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert not out.exists()
    kept = sorted((ckpt / "episodes").glob("*.parquet"))
    assert kept, "the killed run left no finished episode"
    first = kept[0].stat().st_mtime_ns
    resumed = _job(tmp_path, str(out), str(ckpt))
    assert resumed.returncode == 0, resumed.stderr
    assert kept[0].stat().st_mtime_ns == first  # loaded, not collected again
    report = LitmusReport.from_json(out.read_text())
    assert report == uninterrupted
    assert not list(ckpt.rglob(".*.tmp-*"))  # a half-written file was never taken for a whole one


def _children(pid: int) -> set[int]:
    out = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        text = (task / "children").read_text() if (task / "children").exists() else ""
        out.update(int(c) for c in text.split())
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_pool_workers_die_with_their_parent(tmp_path, sig):
    script = tmp_path / "long.py"
    script.write_text(
        textwrap.dedent(
            """
            import warnings; warnings.simplefilter("ignore")
            import gymnasium as gym, gym_litmus
            env = gym.make("gym_litmus/CartPole-v0", scenario="velocity-noise")
            m = env.unwrapped.approx_model
            gym_litmus.check(env, m, task=m.task.replace(n_steps=40), n_trajectories=3, batch_size=4,
                             min_batches=400, max_batches=400, loop="stepwise", n_workers=2, progress=False)
            """
        )
    )
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        workers: set[int] = set()
        while time.monotonic() < deadline and len(workers) < 2:
            time.sleep(0.1)
            workers = _children(parent.pid)
            assert parent.poll() is None, parent.stderr.read() if parent.stderr else ""
        assert len(workers) >= 2, "the pool never started"
        time.sleep(0.5)  # let the workers take work
        os.kill(parent.pid, sig)
        _, err = parent.communicate(timeout=30)  # SIGTERM ends the check as Ctrl-C does, within seconds
        if sig == signal.SIGTERM:
            assert parent.returncode != 0
            assert "Terminated" in err, err[-2000:]
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.1)
        assert not [w for w in workers if _alive(w)], "pool workers outlived their parent"
    finally:
        if parent.poll() is None:
            parent.kill()
