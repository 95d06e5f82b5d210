"""Resume after a kill: ``check(..., checkpoint=path)`` keeps its finished work on disk.

The checkpoint is a directory::

    manifest.json            format, the fingerprint of the call (options, seed, model, task,
                             env) and one entry per finished file: its SHA-256 and what it holds
    episodes/000000.parquet  one file per episode the check uses (gym_litmus.data.recording format)
    kappa/<phase>/0000.json  one file per finished kappa batch: its scenario costs and solver counts

Every file is written atomically (a temporary name, fsync, rename), then entered in the
manifest (rewritten the same way), so a SIGKILL at any moment leaves only whole files,
and a file the manifest does not list is one whose entry a kill cut short: it is not
used, and is written again. The same call on the same directory loads what is there
and does the rest; because each collection episode and each kappa scenario has its own
child of the seed, the result is the report an uninterrupted run gives (timings aside).

Nothing on disk is trusted because the manifest matches; every file is verified when
it is read:

- an episode file must be a valid recording (:func:`gym_litmus.data.recording.read_episodes`)
  of exactly one episode, pass the recording identity check (model fingerprint, env
  identity: :func:`gym_litmus.data.recording.check_identity`), carry in its own metadata the
  seed, call fingerprint and position of this checkpoint, and match its manifest entry
  (position, collection index, seed, SHA-256);
- a kappa batch must say which phase and batch it is, hold ``batch_size`` results, for
  exactly the scenarios ``batch * batch_size ...`` of that batch, carry this call's seed
  and fingerprint, and match its manifest entry (SHA-256, the hash of the W it was
  computed on).

A file that fails is refused with a typed error naming it (:class:`CheckpointError` for
a damaged, cut, swapped or missing file; :class:`RecordingError` for a file of another
model, env, seed or settings). One case is not damage: a batch that is whole but was
computed on another W than this run's (the data changed legitimately, e.g. the wrapper
holds episodes recorded since, and the check uses the latest ones). It is computed again
on this W and overwritten, with a :class:`~gym_litmus.errors.LitmusWarning` saying so.

A directory written by a call with other options, another model, task or env is
refused; so is one written in another format (the manifest layout of
``gym_litmus.checkpoint/1`` had no per-file hashes), and a non-empty directory without a
manifest (its files could not be verified).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from gym_litmus.control.closed_loop import ScenarioResult
from gym_litmus.control.mpc import SolverStats
from gym_litmus.data.recording import (
    atomic_write,
    check_identity,
    env_identity,
    model_fingerprint,
    read_episodes,
    write_episodes,
)
from gym_litmus.data.trajectory import Trajectory
from gym_litmus.errors import CheckpointError, LitmusWarning, RecordingError
from gym_litmus.model.approx import ApproxModel, ControlTask, ModelFunctions
from gym_litmus.model.disturbance import DisturbanceSet

__all__ = ["Checkpoint", "BatchStore", "FORMAT", "task_fingerprint", "w_identity"]

#: Format tag of a checkpoint directory (2: the manifest lists every file with its SHA-256).
FORMAT = "gym_litmus.checkpoint/2"
MANIFEST = "manifest.json"
_EPISODE = re.compile(r"episodes/(\d{6})\.parquet")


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


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from exc


def w_identity(W: DisturbanceSet) -> dict[str, Any]:
    """The box bounds of ``W`` and a hash of all its arrays (a resampled W's samples too)."""
    h = hashlib.sha256(type(W).__qualname__.encode())
    names = [f.name for f in dataclasses.fields(W)] if dataclasses.is_dataclass(W) else ["lower", "upper"]
    for name in names:
        arr = np.ascontiguousarray(getattr(W, name))
        h.update(f"\0{name}\0{arr.dtype.str}\0{arr.shape}\0".encode())
        h.update(arr.tobytes())
    return {"lower": list(W.lower), "upper": list(W.upper), "sha256": h.hexdigest()[:32]}


class BatchStore:
    """The finished kappa batches of one phase (``kappa``, ``irreducible``) of a checkpoint.

    Args:
        checkpoint: The checkpoint (its manifest lists each batch file).
        phase: The phase, a folder under ``kappa/``.
        W: The disturbance set this run's batches are computed on; a batch saved on
            another W is computed again (with a warning), not reused.
        batch_size: Scenarios per batch: batch ``b`` holds scenarios
            ``b * batch_size`` to ``(b + 1) * batch_size - 1``.
    """

    def __init__(self, checkpoint: Checkpoint, phase: str, W: DisturbanceSet, batch_size: int) -> None:
        self.checkpoint, self.phase, self.batch_size = checkpoint, phase, int(batch_size)
        self.folder = checkpoint.path / "kappa" / phase
        self.W = w_identity(W)
        self._warned = False

    def _rel(self, batch: int) -> str:
        return f"kappa/{self.phase}/{batch:04d}.json"

    def _path(self, batch: int) -> Path:
        return self.folder / f"{batch:04d}.json"

    def has(self, batch: int) -> bool:
        """Whether batch ``batch`` finished on this W (by the manifest; :meth:`load` verifies the file)."""
        entry = self.checkpoint._files.get(self._rel(batch))
        return isinstance(entry, dict) and entry.get("W_sha256") == self.W["sha256"]

    def load(self, batch: int) -> tuple[list[ScenarioResult], SolverStats] | None:
        """Batch ``batch`` as written by :meth:`save`, verified; ``None`` if it never finished or is of another W.

        Raises:
            CheckpointError: The file is missing, damaged, cut short, or another batch's
                (its phase, batch number, size, scenario indices or SHA-256 are not
                those its manifest entry and position call for).
            RecordingError: The file was written by a check with another seed or settings.
        """
        ck, path = self.checkpoint, self._path(batch)
        entry = ck._files.get(self._rel(batch))
        if entry is None:  # never finished; a file there is a write whose manifest entry a kill cut short
            return None
        if not path.is_file():
            raise CheckpointError(
                f"{str(path)!r} is listed in the manifest {str(ck.manifest)!r} but missing: the checkpoint is damaged; "
                "restore the file, or delete the checkpoint directory to start again"
            )
        raw = _read_bytes(path)
        first = batch * self.batch_size
        expected = list(range(first, first + self.batch_size))
        try:
            d = json.loads(raw)
            results = [ScenarioResult(int(i), float.fromhex(n), float.fromhex(o)) for i, n, o in d["results"]]
            stats = SolverStats(**{**d["solver"], "median_solve_ms": float.fromhex(d["solver"]["median_solve_ms"])})
            their_w = d["W"]["sha256"]
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise CheckpointError(f"{str(path)!r} is not a kappa batch of this format (damaged?): {exc!r}") from exc
        where = f"batch {batch} of {self.phase}"
        if (d.get("phase"), d.get("batch")) != (self.phase, batch):
            raise CheckpointError(
                f"{str(path)!r} holds batch {d.get('batch')!r} of {d.get('phase')!r}, but it is the file of {where}: "
                "files were swapped or copied in; delete the checkpoint directory to start again"
            )
        if len(results) != self.batch_size:
            n = len(results)
            raise CheckpointError(
                f"{str(path)!r} holds {n} result{'' if n == 1 else 's'}; {where} holds batch_size = {self.batch_size} "
                f"(scenarios {first} to {expected[-1]}): the file was cut short or edited"
            )
        indices = [r.index for r in results]
        if indices != expected:
            raise CheckpointError(
                f"{str(path)!r} holds the scenarios {indices}; {where} holds the scenarios {expected}: "
                "the file was edited or is another batch's"
            )
        ck._check_origin(path, d.get("seed"), d.get("fingerprint_sha256"))
        listed = (entry.get("phase"), entry.get("batch"), entry.get("first"), entry.get("size"))
        if listed != (self.phase, batch, first, self.batch_size) or entry.get("W_sha256") != their_w:
            raise CheckpointError(
                f"{str(path)!r} does not match its entry in the manifest {str(ck.manifest)!r} ({entry!r:.200}): "
                "the file or the manifest was edited"
            )
        ck._check_hash(path, raw, entry)
        if their_w != self.W["sha256"]:
            if not self._warned:
                self._warned = True
                warnings.warn(
                    f"the kappa batches of {str(self.folder)!r} from {where} on were computed on another W "
                    f"(lower {d['W'].get('lower')}, upper {d['W'].get('upper')}, hash {their_w}) than this run's "
                    f"(lower {self.W['lower']}, upper {self.W['upper']}, hash {self.W['sha256']}): the data changed "
                    "since they were written (e.g. the wrapper holds episodes recorded since, and the check uses "
                    "the latest); they are computed again on this W and overwritten",
                    LitmusWarning,
                    stacklevel=2,
                )
            return None
        return results, stats

    def save(self, batch: int, results: list[ScenarioResult], stats: SolverStats) -> None:
        """Write batch ``batch`` atomically (floats as hex: exact, and strict JSON), then enter it in the manifest."""
        ck = self.checkpoint
        d = {
            "phase": self.phase,
            "batch": batch,
            "seed": ck.seed,
            "fingerprint_sha256": ck.fingerprint_sha256,
            "W": self.W,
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
        data = json.dumps(d).encode()
        atomic_write(self._path(batch), lambda tmp: Path(tmp).write_bytes(data))
        entry = {
            "sha256": _sha256(data),
            "phase": self.phase,
            "batch": batch,
            "first": batch * self.batch_size,
            "size": len(results),
            "W_sha256": self.W["sha256"],
        }
        ck._register(self._rel(batch), entry)


class Checkpoint:
    """A checkpoint directory for one ``check()`` call.

    Args:
        path: The directory (created if missing).
        fingerprint: What decides the result of the call: options, seed, model, task and
            env identity (JSON-ready). A directory written with another is refused. Its
            ``"option.seed"`` is the seed each saved file records.
        model: The model (its fingerprint guards the episode files).
        env: The env (its identity guards the episode files).

    Raises:
        CheckpointError: The directory cannot be created or written (checked up front
            with the manifest, before any work), is in use, its manifest is damaged, or
            it is not empty but has no manifest.
        RecordingError: The directory holds a checkpoint of another call, or of another
            format.
    """

    def __init__(
        self, path: str | os.PathLike[str], fingerprint: dict[str, Any], model: ApproxModel, env: gym.Env[Any, Any]
    ) -> None:
        self.path = Path(path)
        self.model, self.env = model, env
        self.fingerprint = json.loads(json.dumps(fingerprint))  # the form it has after a round trip
        self.fingerprint_sha256 = _sha256(json.dumps(self.fingerprint, sort_keys=True).encode())[:32]
        self.seed = self.fingerprint.get("option.seed")
        self.manifest = self.path / MANIFEST
        self._files: dict[str, dict[str, Any]] = {}
        if self.path.exists() and not self.path.is_dir():
            raise CheckpointError(f"checkpoint {str(self.path)!r} exists and is not a directory")
        self._lock = self._take_lock()
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        manifest = self.manifest
        if not manifest.is_file():
            others = sorted(p.name for p in self.path.iterdir() if p.name != ".lock" and ".tmp-" not in p.name)
            if others:
                raise CheckpointError(
                    f"{str(self.path)!r} is not empty ({', '.join(others[:6])}) but has no {MANIFEST}: it is not a "
                    "checkpoint, or its manifest was deleted, and its files cannot be verified; use an empty or new "
                    "directory as the checkpoint, or delete this one"
                )
            self._write_manifest(self._files)  # fails now on a read-only disk
            self.resumed = False
            return
        try:
            written = json.loads(_read_bytes(manifest))
        except ValueError as exc:
            raise CheckpointError(f"{str(manifest)!r} is not a readable checkpoint manifest: {exc}") from exc
        if not isinstance(written, dict):
            raise CheckpointError(f"{str(manifest)!r} is not a checkpoint manifest (a JSON {type(written).__name__})")
        if written.get("format") != FORMAT:
            raise RecordingError(
                f"{str(manifest)!r} has format {written.get('format')!r}; this version of gym_litmus reads only "
                f"{FORMAT!r} (whose manifest lists every file with its SHA-256, so that each is verified); "
                "delete the checkpoint directory or use another path"
            )
        theirs, files = written.get("fingerprint"), written.get("files")
        if (
            not isinstance(theirs, dict)
            or not isinstance(files, dict)
            or not all(isinstance(v, dict) and isinstance(v.get("sha256"), str) for v in files.values())
        ):
            raise CheckpointError(
                f"{str(manifest)!r} is damaged: its 'fingerprint' or 'files' (each with a 'sha256') are missing or "
                "not JSON objects"
            )
        differ = sorted(k for k in set(theirs) | set(self.fingerprint) if theirs.get(k) != self.fingerprint.get(k))
        if differ:
            shown = ", ".join(f"{k}: {theirs.get(k)!r} then, {self.fingerprint.get(k)!r} now" for k in differ[:4])
            raise RecordingError(
                f"checkpoint {str(self.path)!r} was written by a check with other settings ({shown}); "
                "rerun with the same arguments to resume, or use another checkpoint path"
            )
        self._files = files
        self.resumed = True

    def _write_manifest(self, files: dict[str, dict[str, Any]]) -> None:
        text = json.dumps({"format": FORMAT, "fingerprint": self.fingerprint, "files": files}, indent=1)
        atomic_write(self.manifest, lambda tmp: Path(tmp).write_text(text))

    def _register(self, rel: str, entry: dict[str, Any]) -> None:
        """Enter the file ``rel`` (written whole) in the manifest."""
        files = {**self._files, rel: entry}
        self._write_manifest(files)
        self._files = files

    def _check_origin(self, path: Path, seed: Any, fingerprint_sha256: Any) -> None:
        """Refuse a file that a check with another seed or other settings saved."""
        if seed != self.seed:
            raise RecordingError(
                f"{str(path)!r} was saved by a check with seed {seed!r}; this check has seed {self.seed!r}: the file "
                "was copied in from another checkpoint; delete it with its checkpoint directory, or rerun with "
                "the same seed"
            )
        if fingerprint_sha256 != self.fingerprint_sha256:
            raise RecordingError(
                f"{str(path)!r} was saved by a check with other settings (fingerprint {fingerprint_sha256!r}; "
                f"this check's is {self.fingerprint_sha256!r}): the file was copied in from another checkpoint"
            )

    def _check_hash(self, path: Path, data: bytes, entry: dict[str, Any]) -> None:
        digest = _sha256(data)
        if digest != entry["sha256"]:
            raise CheckpointError(
                f"{str(path)!r} has SHA-256 {digest[:16]}..., but the manifest {str(self.manifest)!r} lists "
                f"{str(entry['sha256'])[:16]}... for it: the file was changed or replaced after it was written; "
                "restore it, or delete the checkpoint directory to start again"
            )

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
        """The saved episodes in order, each verified (see the module docstring).

        Raises:
            CheckpointError: The manifest lists episodes with a gap, or an episode file is
                missing, damaged, holds more than one episode, is another position's or
                does not match its SHA-256.
            RecordingError: An episode file is not a valid recording, or was recorded
                with another model or env, or saved by a check with another seed or
                other settings.
        """
        positions = sorted(int(m.group(1)) for rel in self._files if (m := _EPISODE.fullmatch(rel)))
        if positions != list(range(len(positions))):
            gap = next(i for i, p in enumerate(positions) if p != i)
            raise CheckpointError(
                f"the manifest {str(self.manifest)!r} lists the episode files {positions[:8]} but not episode {gap}: "
                "the checkpoint is damaged; delete the checkpoint directory to start again"
            )
        return [self._episode(position) for position in positions]

    def _episode(self, position: int) -> Trajectory:
        """Episode file ``position``, verified against its metadata and its manifest entry."""
        path = self._episode_path(position)
        entry = self._files[f"episodes/{position:06d}.parquet"]
        if not path.is_file():
            raise CheckpointError(
                f"{str(path)!r} is listed in the manifest {str(self.manifest)!r} but missing: the checkpoint is "
                "damaged; restore the file, or delete the checkpoint directory to start again"
            )
        trajectories, meta = read_episodes(path)
        if len(trajectories) != 1:
            raise CheckpointError(
                f"{str(path)!r} holds {len(trajectories)} episodes; a checkpoint episode file holds one (episode "
                f"{position}): it was replaced by another recording"
            )
        check_identity(meta, self.model, self.env, f"the checkpoint episode file {str(path)!r}")
        own = meta.get("checkpoint")
        if not isinstance(own, dict):
            raise CheckpointError(
                f"{str(path)!r} is a recording but not a checkpoint episode file (its metadata has no 'checkpoint' "
                "entry): it was copied in"
            )
        self._check_origin(path, own.get("seed"), own.get("fingerprint_sha256"))
        (trajectory,) = trajectories
        index = None if trajectory.info is None else trajectory.info.get("collection_index")
        if own.get("position") != position:
            raise CheckpointError(
                f"{str(path)!r} holds episode {own.get('position')!r} of its checkpoint, but it is the file of "
                f"episode {position}: files were swapped or copied in"
            )
        if (entry.get("position"), entry.get("collection_index"), entry.get("seed")) != (position, index, self.seed):
            raise CheckpointError(
                f"{str(path)!r} (episode {position}, collection index {index!r}, seed {self.seed!r}) does not match "
                f"its entry in the manifest {str(self.manifest)!r} ({entry!r:.200}): the file or the manifest "
                "was edited"
            )
        self._check_hash(path, _read_bytes(path), entry)
        return trajectory

    def save_episode(self, position: int, trajectory: Trajectory) -> None:
        """Write episode ``position`` atomically, then enter it in the manifest."""
        own = {"position": position, "seed": self.seed, "fingerprint_sha256": self.fingerprint_sha256}
        digest = write_episodes(self._episode_path(position), [trajectory], self.model, self.env, checkpoint=own)
        index = None if trajectory.info is None else trajectory.info.get("collection_index")
        entry = {"sha256": digest, "position": position, "collection_index": index, "seed": self.seed}
        self._register(f"episodes/{position:06d}.parquet", entry)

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
    def batches(self, phase: str, W: DisturbanceSet, batch_size: int) -> BatchStore:
        """The kappa batches of ``phase``, computed on ``W`` with ``batch_size`` scenarios each."""
        return BatchStore(self, phase, W, batch_size)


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
