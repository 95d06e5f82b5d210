"""Resume after a kill: ``check(..., checkpoint=path)`` keeps its finished work on disk.

The checkpoint is a directory::

    manifest.json            format, and the fingerprint of the call (options, model, task, env)
    episodes/000000.parquet  one file per episode the check uses (gym_litmus.recording format)
    kappa/<phase>/0000.json  one file per finished kappa batch: its scenario costs and solver counts

Every file is written atomically (a temporary name, fsync, rename), so a SIGKILL at any
moment leaves only whole files. The same call on the same directory loads what is there
and does the rest; because each collection episode and each kappa scenario has its own
child of the seed, the result is the report an uninterrupted run gives (timings aside).
A directory written by a call with other options, another model, task or env is refused.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from gym_litmus.closed_loop import ScenarioResult
from gym_litmus.data import Trajectory
from gym_litmus.errors import CheckpointError, RecordingError
from gym_litmus.model import ApproxModel, ControlTask, ModelFunctions
from gym_litmus.mpc import SolverStats
from gym_litmus.recording import atomic_write, env_identity, model_fingerprint, read_episodes, write_episodes

__all__ = ["Checkpoint", "BatchStore", "FORMAT", "task_fingerprint"]

#: Format tag of a checkpoint directory.
FORMAT = "gym_litmus.checkpoint/1"


def task_fingerprint(task: ControlTask, model: ApproxModel) -> str:
    """A hash of the task's bounds, horizon, episode length and traced costs."""
    fns = ModelFunctions(model)
    parts = [task.stage_cost_function(fns.nx, fns.nu).serialize(), str(task.horizon), str(task.n_steps)]
    if task.terminal_cost is not None:
        import casadi as ca

        x = ca.SX.sym("x", fns.nx)
        parts.append(ca.Function("V", [x], [task.terminal_cost(x)]).serialize())
    for name in ("u_lb", "u_ub", "x0_lb", "x0_ub", "x_lb", "x_ub"):
        arr = task.array(name)
        parts.append("-" if arr is None else arr.tobytes().hex())
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:32]


def _same(a: Trajectory, b: Trajectory) -> bool:
    return all(np.array_equal(getattr(a, n), getattr(b, n)) for n in ("observations", "states", "actions", "rewards"))


class BatchStore:
    """The finished kappa batches of one phase (``kappa``, ``irreducible``)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder

    def _path(self, batch: int) -> Path:
        return self.folder / f"{batch:04d}.json"

    def has(self, batch: int) -> bool:
        return self._path(batch).is_file()

    def load(self, batch: int) -> tuple[list[ScenarioResult], SolverStats] | None:
        """Batch ``batch`` as written by :meth:`save`, or ``None`` if it never finished."""
        path = self._path(batch)
        if not path.is_file():
            return None
        try:
            d = json.loads(path.read_text())
            results = [ScenarioResult(int(i), float.fromhex(n), float.fromhex(o)) for i, n, o in d["results"]]
            stats = SolverStats(**{**d["solver"], "median_solve_ms": float.fromhex(d["solver"]["median_solve_ms"])})
        except OSError as exc:
            raise CheckpointError(f"cannot read {str(path)!r}: {exc}") from exc
        except (ValueError, KeyError, TypeError) as exc:
            raise RecordingError(f"{str(path)!r} is not a kappa batch of this format: {exc!r}") from exc
        return results, stats

    def save(self, batch: int, results: list[ScenarioResult], stats: SolverStats) -> None:
        """Write batch ``batch`` atomically (floats as hex: exact, and strict JSON)."""
        d = {
            "results": [[r.index, float(r.nominal_cost).hex(), float(r.oracle_cost).hex()] for r in results],
            "solver": {
                "n_solves": stats.n_solves,
                "n_retried": stats.n_retried,
                "n_failed": stats.n_failed,
                "n_flagged": stats.n_flagged,
                "n_rerun": stats.n_rerun,
                "n_general_qp": stats.n_general_qp,
                "median_solve_ms": float(stats.median_solve_ms).hex(),
            },
        }
        text = json.dumps(d)
        atomic_write(self._path(batch), lambda tmp: Path(tmp).write_text(text))


class Checkpoint:
    """A checkpoint directory for one ``check()`` call.

    Args:
        path: The directory (created if missing).
        fingerprint: What decides the result of the call: options, seed, model, task and
            env identity (JSON-ready). A directory written with another is refused.
        model: The model (its fingerprint guards the episode files).
        env: The env (its identity guards the episode files).

    Raises:
        CheckpointError: The directory cannot be created or written (checked up front
            with the manifest, before any work).
        RecordingError: The directory holds a checkpoint of another call.
    """

    def __init__(
        self, path: str | os.PathLike[str], fingerprint: dict[str, Any], model: ApproxModel, env: gym.Env[Any, Any]
    ) -> None:
        self.path = Path(path)
        self.model, self.env = model, env
        self.fingerprint = json.loads(json.dumps(fingerprint))  # the form it has after a round trip
        manifest = self.path / "manifest.json"
        if self.path.exists() and not self.path.is_dir():
            raise CheckpointError(f"checkpoint {str(self.path)!r} exists and is not a directory")
        self._lock = self._take_lock()
        if manifest.is_file():
            try:
                written = json.loads(manifest.read_text())
            except (OSError, ValueError) as exc:
                raise RecordingError(f"{str(manifest)!r} is not a readable checkpoint manifest: {exc}") from exc
            if written.get("format") != FORMAT:
                raise RecordingError(f"{str(manifest)!r} has format {written.get('format')!r}, expected {FORMAT!r}")
            theirs = written.get("fingerprint", {})
            differ = sorted(k for k in set(theirs) | set(self.fingerprint) if theirs.get(k) != self.fingerprint.get(k))
            if differ:
                shown = ", ".join(f"{k}: {theirs.get(k)!r} then, {self.fingerprint.get(k)!r} now" for k in differ[:4])
                raise RecordingError(
                    f"checkpoint {str(self.path)!r} was written by a check with other settings ({shown}); "
                    "rerun with the same arguments to resume, or use another checkpoint path"
                )
            self.resumed = True
        else:
            text = json.dumps({"format": FORMAT, "fingerprint": self.fingerprint}, indent=2)
            atomic_write(manifest, lambda tmp: Path(tmp).write_text(text))  # fails now on a read-only disk
            self.resumed = False

    def _take_lock(self) -> Any:
        """One check per checkpoint at a time; with the lock held, any temporary file is a dead writer's."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            handle = open(self.path / ".lock", "a+")  # noqa: SIM115  (held until close())
        except OSError as exc:
            raise CheckpointError(f"cannot use {str(self.path)!r} as a checkpoint: {exc.strerror or exc}") from exc
        try:
            import fcntl
        except ImportError:  # no flock (Windows): one writer is the caller's promise
            return handle
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            handle.close()
            raise CheckpointError(f"checkpoint {str(self.path)!r} is in use by another running check") from exc
        for stale in self.path.rglob(".*.tmp-*"):  # a write a kill cut short
            stale.unlink(missing_ok=True)
        return handle

    def close(self) -> None:
        """Release the directory for another check."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    # --- episodes -----------------------------------------------------------------
    def _episode_path(self, position: int) -> Path:
        return self.path / "episodes" / f"{position:06d}.parquet"

    def episodes(self) -> list[Trajectory]:
        """The saved episodes in order (a gap ends the list: later files are from a lost write)."""
        out: list[Trajectory] = []
        while (path := self._episode_path(len(out))).is_file():
            (trajectory,), _ = read_episodes(path)
            out.append(trajectory)
        return out

    def save_episode(self, position: int, trajectory: Trajectory) -> None:
        write_episodes(self._episode_path(position), [trajectory], self.model, self.env)

    def sync_episodes(self, held: list[Trajectory]) -> list[Trajectory]:
        """Merge the wrapper's episodes ``held`` with the saved ones; returns the episodes to use.

        The saved episodes must start with the held ones (a fresh wrapper holds none),
        or the held ones with the saved ones (more were recorded since); the longer
        list is written back and returned.

        Raises:
            RecordingError: The wrapper holds episodes that differ from the saved ones.
        """
        saved = self.episodes()
        common = min(len(saved), len(held))
        for i in range(common):
            if not _same(saved[i], held[i]):
                raise RecordingError(
                    f"episode {i} held by the wrapper differs from episode {i} of the checkpoint "
                    f"{str(self.path)!r}; use a fresh wrapper (the checkpoint restores the episodes) or another path"
                )
        for i in range(len(saved), len(held)):
            self.save_episode(i, held[i])
        return saved if len(saved) > len(held) else held

    # --- kappa batches --------------------------------------------------------------
    def batches(self, phase: str) -> BatchStore:
        return BatchStore(self.path / "kappa" / phase)


def call_fingerprint(
    options: dict[str, Any], model: ApproxModel, task: ControlTask, env: gym.Env[Any, Any], jit: bool
) -> dict[str, Any]:
    """Everything that decides a check's result, for the manifest."""
    return {
        **{f"option.{k}": v for k, v in options.items()},
        "jit": jit,
        "model": model_fingerprint(model),
        "task": task_fingerprint(task, model),
        "env": env_identity(env),
    }
