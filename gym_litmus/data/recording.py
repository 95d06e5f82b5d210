"""Record once, test many times: recorded episodes on disk, as Parquet.

A recording is one Parquet file with one row per observation (an episode of ``T``
steps has ``T + 1`` rows; the action and reward of its last row are null). Its columns
are ``episode``, ``step``, ``obs_i`` (the flattened observation), ``x_i`` (the model
state), ``u_j`` and ``reward``; the schema's metadata (key ``gym_litmus``) holds the
format version, the model's fingerprint, the env's identity and spaces, and per episode
its end flags and collection ``info`` (seed index, behaviour, solver counts).

Why Parquet and not Minari: a Minari dataset stores observations, actions and rewards
but neither the model state nor the identity of the model the data were recorded
against, which is what makes a recording safe to reuse, and it adds a dependency chain
(Minari, h5py or pyarrow datasets) for a few MB of floats. Parquet reads anywhere
(pandas, polars, DuckDB, Spark) with pyarrow, which pandas uses already; a Minari
dataset can still be tested by replaying its episodes into a wrapper.

Every file is written to a temporary name beside the target and renamed into place, so
a kill leaves the old file or the new one, never half of one.

A file is verified when it is read (:func:`read_episodes`), not trusted: its metadata
must be a JSON object of this format with the model, env and per-episode fields; the
columns ``episode``, ``step``, ``reward``, ``obs_0..``, ``x_0..x_{nx-1}`` and
``u_0..u_{nu-1}`` must be there and numeric; the rows of each episode must be together
and in episode order (``episode`` runs 0, 0, ..., 1, 1, ...), with ``step`` running
0..n-1 within each; the number of episodes must be the metadata's; and only the last
row of an episode may lack an action and reward. Every failure is a
:class:`~gym_litmus.errors.RecordingError` naming the file and what is wrong, never a
silent reinterpretation (rows shuffled within an episode are refused, not sorted).
:meth:`gym_litmus.data.wrapper.LitmusWrapper.load` then checks that the file was
recorded against the wrapper's model and env (:func:`check_identity`), as a checkpoint does for its episode files.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from gym_litmus.data.trajectory import Trajectory
from gym_litmus.errors import CheckpointError, RecordingError
from gym_litmus.model.approx import ApproxModel, ModelFunctions

__all__ = [
    "FORMAT",
    "atomic_write",
    "check_identity",
    "env_identity",
    "identity_of",
    "model_fingerprint",
    "space_identity",
    "read_episodes",
    "write_episodes",
]

#: Format tag of a recording; a file with another tag is refused.
FORMAT = "gym_litmus.recording/1"
_KEY = b"gym_litmus"


def _pyarrow() -> Any:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:  # a dependency of the package; only a broken install lacks it
        raise CheckpointError("saving and loading recordings needs pyarrow: pip install pyarrow") from exc
    return pa, pq


def model_fingerprint(model: ApproxModel) -> dict[str, Any]:
    """The model's dimensions and a hash of its traced f and g: equal for the same equations."""
    fns = ModelFunctions(model)
    digest = hashlib.sha256((fns.f.serialize() + "\0" + fns.g.serialize()).encode()).hexdigest()[:32]
    return {"nx": fns.nx, "nu": fns.nu, "nw": fns.nw, "ny": fns.ny, "dt": float(model.dt), "sha256": digest}


def space_identity(space: gym.Space[Any]) -> dict[str, Any]:
    """A space's repr and, for a Box, a hash of its bounds: equal for the same space."""
    out: dict[str, Any] = {"repr": str(space)}
    if isinstance(space, gym.spaces.Box):  # bounds are part of an env's identity, beyond their repr
        out["bounds_sha256"] = hashlib.sha256(
            np.asarray(space.low, np.float64).tobytes() + np.asarray(space.high, np.float64).tobytes()
        ).hexdigest()[:16]
    return out


def env_identity(env: gym.Env[Any, Any]) -> dict[str, Any]:
    """The env's registered id and keyword arguments (where it has a spec) and its spaces."""
    return identity_of(getattr(env, "spec", None), env.observation_space, env.action_space)


def identity_of(spec: Any, observation_space: gym.Space[Any], action_space: gym.Space[Any]) -> dict[str, Any]:
    """:func:`env_identity` from an env's parts (a ``VecEnv`` has them, but is no env)."""
    kwargs = None if spec is None else {k: repr(v) for k, v in sorted((spec.kwargs or {}).items())}
    return {
        "id": None if spec is None else spec.id,
        "kwargs": kwargs,
        "observation_space": space_identity(observation_space),
        "action_space": space_identity(action_space),
    }


def atomic_write(path: Path, write: Any) -> None:
    """Call ``write(tmp_path)``, flush it to disk and rename it to ``path``.

    Raises:
        CheckpointError: The directory cannot be written (read-only, full, missing).
    """
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True) if tmp.parent.exists() else None
        raise CheckpointError(f"cannot write {str(path)!r}: {exc.strerror or exc}") from exc


def _table(trajectories: Sequence[Trajectory], metadata: dict[str, Any]) -> Any:
    pa, _ = _pyarrow()
    cols: dict[str, Any] = {}
    episode, step = [], []
    obs, states, actions, rewards = [], [], [], []
    for i, t in enumerate(trajectories):
        n = len(t) + 1
        episode.append(np.full(n, i, np.int32))
        step.append(np.arange(n, dtype=np.int32))
        obs.append(t.observations)
        states.append(t.states)
        actions.append(np.vstack([t.actions, np.full((1, t.actions.shape[1]), np.nan)]))
        rewards.append(np.append(t.rewards, np.nan))
    cols["episode"], cols["step"] = np.concatenate(episode), np.concatenate(step)
    for prefix, blocks in (("obs", obs), ("x", states), ("u", actions)):
        block = np.vstack(blocks)
        for j in range(block.shape[1]):
            cols[f"{prefix}_{j}"] = block[:, j]
    cols["reward"] = np.concatenate(rewards)
    last = np.concatenate([np.arange(len(t) + 1) == len(t) for t in trajectories])
    arrays = {k: pa.array(v, mask=last if k.startswith("u_") or k == "reward" else None) for k, v in cols.items()}
    table = pa.table(arrays)
    return table.replace_schema_metadata({_KEY: json.dumps(metadata, allow_nan=False).encode()})


def write_episodes(
    path: Path, trajectories: Sequence[Trajectory], model: ApproxModel, env: gym.Env[Any, Any], **extra: Any
) -> str:
    """Write ``trajectories`` to the Parquet file ``path`` atomically, with their metadata.

    Returns:
        The SHA-256 (hex) of the bytes written, for a checkpoint's manifest.
    """
    if not trajectories:
        raise RecordingError("there is no finished episode to save")
    pa, pq = _pyarrow()
    metadata = {
        "format": FORMAT,
        "model": model_fingerprint(model),
        "env": env_identity(env),
        "episodes": [{"terminated": t.terminated, "truncated": t.truncated, "info": t.info} for t in trajectories],
        **extra,
    }
    table = _table(trajectories, metadata)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    data = sink.getvalue().to_pybytes()
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))
    return hashlib.sha256(data).hexdigest()


def _invalid(path: Path, what: str) -> RecordingError:
    return RecordingError(f"{str(path)!r} is not a valid gym_litmus recording: {what}")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _metadata(table: Any, path: Path) -> dict[str, Any]:
    """The recording's metadata, checked to be a JSON object of this format with the fields the reader uses."""
    raw = (table.schema.metadata or {}).get(_KEY)
    if raw is None:
        raise RecordingError(f"{str(path)!r} is a Parquet file but not a gym_litmus recording (no metadata)")
    try:
        meta = json.loads(raw)
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        raise _invalid(path, f"its metadata (key 'gym_litmus') is not valid JSON ({exc}): {bytes(raw[:80])!r}") from exc
    if not isinstance(meta, dict):
        raise _invalid(path, f"its metadata is a JSON {type(meta).__name__} ({meta!r:.80}), not an object")
    if meta.get("format") != FORMAT:
        raise RecordingError(f"{str(path)!r} has format {meta.get('format')!r}; this version reads {FORMAT!r}")
    for key, kind in (("model", dict), ("env", dict), ("episodes", list)):
        if not isinstance(meta.get(key), kind):
            raise _invalid(path, f"its metadata field {key!r} is {meta.get(key)!r:.80}, not a JSON {kind.__name__}")
    for key in ("nx", "nu"):
        value = meta["model"].get(key)
        if not (_is_int(value) and value >= 1):
            raise _invalid(path, f"its metadata field model.{key} is {value!r}, not an int >= 1")
    for i, ep in enumerate(meta["episodes"]):
        if not isinstance(ep, dict):
            raise _invalid(path, f"entry {i} of its metadata field 'episodes' is {ep!r:.80}, not a JSON object")
        for key in ("terminated", "truncated"):
            if not isinstance(ep.get(key), bool):
                raise _invalid(path, f"episode {i} of its metadata has {key} = {ep.get(key)!r}, not a bool")
        if ep.get("info") is not None and not isinstance(ep["info"], dict):
            raise _invalid(path, f"episode {i} of its metadata has info = {ep['info']!r:.80}, not an object or null")
    if "collection_index" in meta and not (_is_int(meta["collection_index"]) and meta["collection_index"] >= 0):
        raise _invalid(path, f"its metadata has collection_index = {meta['collection_index']!r}, not an int >= 0")
    return meta


def _blocks(table: Any, path: Path, meta: dict[str, Any]) -> dict[str, list[str]]:
    """The column names of ``obs``, ``x`` and ``u``, in index order, after checking every column is there."""
    pa, _ = _pyarrow()
    names = table.column_names
    for name in ("episode", "step", "reward"):
        if name not in names:
            raise _invalid(path, f"the column {name!r} is missing (it has {names[:12]})")
    out: dict[str, list[str]] = {}
    for prefix, width in (("obs", None), ("x", meta["model"]["nx"]), ("u", meta["model"]["nu"])):
        cols = [n for n in names if n.startswith(prefix + "_")]
        suffixes = sorted(int(n[len(prefix) + 1 :]) for n in cols if n[len(prefix) + 1 :].isdigit())
        width = len(cols) if width is None else width
        if not cols or len(suffixes) != len(cols) or suffixes != list(range(width)):
            what = "the flattened observation" if prefix == "obs" else f"model.n{prefix} = {width}"
            raise _invalid(
                path,
                f"it needs the columns {prefix}_0 to {prefix}_{max(width - 1, 0)} ({what}), found {sorted(cols)[:12]}",
            )
        out[prefix] = [f"{prefix}_{j}" for j in range(width)]
    for name in ("episode", "step", "reward", *out["obs"], *out["x"], *out["u"]):
        kind = table.schema.field(name).type
        integer = name in ("episode", "step")
        if not (pa.types.is_integer(kind) or (not integer and pa.types.is_floating(kind))):
            raise _invalid(path, f"the column {name!r} has type {kind}, not {'an integer' if integer else 'a number'}")
        if table.column(name).null_count and name not in ("reward", *out["u"]):
            raise _invalid(path, f"the column {name!r} has {table.column(name).null_count} missing values")
    return out


def _episode_rows(table: Any, path: Path, n_meta: int) -> tuple[np.ndarray, np.ndarray]:
    """The first and one-past-last row of each episode, after checking the ``episode`` and ``step`` columns."""
    episode = table.column("episode").to_numpy().astype(np.int64)
    step = table.column("step").to_numpy().astype(np.int64)
    if len(episode) == 0:
        raise _invalid(path, "it has no rows")
    jumps = np.diff(episode)
    bad = np.flatnonzero((jumps != 0) & (jumps != 1))
    if episode[0] != 0 or len(bad):
        row = 0 if episode[0] != 0 else int(bad[0]) + 1
        after = "at the first row" if row == 0 else f"after episode {episode[row - 1]}"
        raise _invalid(
            path,
            f"the episode column must run 0, 0, ..., 1, 1, ... (each episode's rows together, in order); "
            f"row {row} has episode {episode[row]} {after}",
        )
    n_data = int(episode[-1]) + 1
    if n_data != n_meta:
        raise _invalid(path, f"its rows hold {n_data} episodes (episode column) but its metadata describes {n_meta}")
    starts = np.flatnonzero(np.r_[True, jumps != 0])
    ends = np.r_[starts[1:], len(episode)]
    expected = np.arange(len(episode)) - np.repeat(starts, ends - starts)
    wrong = np.flatnonzero(step != expected)
    if len(wrong):
        row = int(wrong[0])
        raise _invalid(
            path,
            f"the step column of episode {episode[row]} must run 0, 1, ..., n-1 in row order; row {row} has step "
            f"{step[row]} where {expected[row]} belongs (rows shuffled, dropped or duplicated)",
        )
    return starts, ends


def read_episodes(path: Path) -> tuple[list[Trajectory], dict[str, Any]]:
    """The episodes and the metadata of a recording written by :func:`write_episodes`.

    Raises:
        RecordingError: The file is not a valid recording (naming the file and what is
            wrong: metadata, a missing or non-numeric column, episode or step order,
            the episode count).
        CheckpointError: The file cannot be read.
    """
    _, pq = _pyarrow()
    try:
        table = pq.read_table(path)
    except OSError as exc:
        raise CheckpointError(f"cannot read the recording {str(path)!r}: {exc}") from exc
    except Exception as exc:  # pyarrow raises its own types on a damaged file
        raise RecordingError(f"{str(path)!r} is not a readable Parquet recording: {exc}") from exc
    meta = _metadata(table, path)
    columns = _blocks(table, path, meta)
    starts, ends = _episode_rows(table, path, len(meta["episodes"]))

    def block(prefix: str) -> np.ndarray:
        return np.column_stack([table.column(c).to_numpy(zero_copy_only=False) for c in columns[prefix]]).astype(
            np.float64
        )

    obs, states, actions = block("obs"), block("x"), block("u")
    rewards = table.column("reward").to_numpy(zero_copy_only=False).astype(np.float64)
    last = np.zeros(len(rewards), bool)
    last[ends - 1] = True
    for name in ("reward", *columns["u"]):
        missing = np.flatnonzero(table.column(name).is_null().to_numpy(zero_copy_only=False) & ~last)
        if len(missing):
            raise _invalid(path, f"the column {name!r} is missing at row {missing[0]}, which is not an episode's last")
    out = []
    for ep, first, end in zip(meta["episodes"], starts, ends, strict=True):
        rows = np.arange(first, end)
        out.append(
            Trajectory(
                observations=obs[rows],
                states=states[rows],
                actions=actions[rows[:-1]],
                rewards=rewards[rows[:-1]],
                terminated=bool(ep["terminated"]),
                truncated=bool(ep["truncated"]),
                info=ep["info"],
            )
        )
    return out, meta


def check_identity(meta: dict[str, Any], model: ApproxModel, env: gym.Env[Any, Any], where: str) -> None:
    """Refuse data recorded against another model or env.

    Raises:
        RecordingError: Naming what differs.
    """
    mine = model_fingerprint(model)
    theirs = meta["model"]
    for key in ("nx", "nu", "nw", "ny", "dt"):
        if theirs.get(key) != mine[key]:
            raise RecordingError(
                f"{where} was recorded with a model of {key} = {theirs.get(key)!r}; this model has {mine[key]!r}"
            )
    if theirs.get("sha256") != mine["sha256"]:
        raise RecordingError(
            f"{where} was recorded with a model whose f or g differ from this model's (same dimensions, "
            "other equations or parameters); load it with the model it was recorded with"
        )
    env_now, env_then = env_identity(env), meta["env"]
    for key in ("observation_space", "action_space", "id", "kwargs"):
        if env_then.get(key) != env_now[key]:
            raise RecordingError(
                f"{where} was recorded on an env with {key} {env_then.get(key)!r}; this env has {env_now[key]!r}"
            )
