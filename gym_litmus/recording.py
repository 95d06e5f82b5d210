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
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from gym_litmus.data import Trajectory
from gym_litmus.errors import CheckpointError, RecordingError
from gym_litmus.model import ApproxModel, ModelFunctions

if TYPE_CHECKING:
    from gym_litmus.wrapper import LitmusWrapper

__all__ = ["FORMAT", "save_recording", "load_recording", "model_fingerprint", "env_identity", "atomic_write"]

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


def _space(space: gym.Space[Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"repr": str(space)}
    if isinstance(space, gym.spaces.Box):  # bounds are part of an env's identity, beyond their repr
        out["bounds_sha256"] = hashlib.sha256(
            np.asarray(space.low, np.float64).tobytes() + np.asarray(space.high, np.float64).tobytes()
        ).hexdigest()[:16]
    return out


def env_identity(env: gym.Env[Any, Any]) -> dict[str, Any]:
    """The env's registered id and keyword arguments (where it has a spec) and its spaces."""
    spec = getattr(env, "spec", None)
    kwargs = None if spec is None else {k: repr(v) for k, v in sorted((spec.kwargs or {}).items())}
    return {
        "id": None if spec is None else spec.id,
        "kwargs": kwargs,
        "observation_space": _space(env.observation_space),
        "action_space": _space(env.action_space),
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
) -> None:
    """Write ``trajectories`` to the Parquet file ``path`` atomically, with their metadata."""
    if not trajectories:
        raise RecordingError("there is no finished episode to save")
    _, pq = _pyarrow()
    metadata = {
        "format": FORMAT,
        "model": model_fingerprint(model),
        "env": env_identity(env),
        "episodes": [{"terminated": t.terminated, "truncated": t.truncated, "info": t.info} for t in trajectories],
        **extra,
    }
    table = _table(trajectories, metadata)
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def read_episodes(path: Path) -> tuple[list[Trajectory], dict[str, Any]]:
    """The episodes and the metadata of a recording written by :func:`write_episodes`."""
    _, pq = _pyarrow()
    try:
        table = pq.read_table(path)
    except OSError as exc:
        raise CheckpointError(f"cannot read the recording {str(path)!r}: {exc}") from exc
    except Exception as exc:  # pyarrow raises its own types on a damaged file
        raise RecordingError(f"{str(path)!r} is not a readable Parquet recording: {exc}") from exc
    raw = (table.schema.metadata or {}).get(_KEY)
    if raw is None:
        raise RecordingError(f"{str(path)!r} is a Parquet file but not a gym_litmus recording (no metadata)")
    meta = json.loads(raw)
    if meta.get("format") != FORMAT:
        raise RecordingError(f"{str(path)!r} has format {meta.get('format')!r}; this version reads {FORMAT!r}")
    names = table.column_names

    def block(prefix: str) -> np.ndarray:
        cols = sorted((n for n in names if n.startswith(prefix + "_")), key=lambda n: int(n.rsplit("_", 1)[1]))
        return np.column_stack([table.column(c).to_numpy(zero_copy_only=False) for c in cols]).astype(np.float64)

    episode = table.column("episode").to_numpy()
    obs, states, actions = block("obs"), block("x"), block("u")
    rewards = table.column("reward").to_numpy(zero_copy_only=False).astype(np.float64)
    out = []
    for i, ep in enumerate(meta["episodes"]):
        rows = np.flatnonzero(episode == i)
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


def _check_states(wrapper: LitmusWrapper, trajectory: Trajectory, source: Path) -> None:
    """Refuse a ``state_fn`` that maps the stored observations to other states than those stored.

    New episodes would get their states from this ``state_fn`` and the stored ones keep
    theirs: mixed, they would describe two different state vectors. A few rows per
    episode suffice to tell.
    """
    space = wrapper.env.observation_space
    rows = sorted({0, len(trajectory.observations) // 2, len(trajectory.observations) - 1})
    for i in rows:
        flat = trajectory.observations[i]
        if isinstance(space, gym.spaces.Box):  # as the env gave it: its shape and dtype
            obs = flat.reshape(space.shape).astype(space.dtype)
        else:
            obs = gym.spaces.unflatten(space, flat)
        state = wrapper._to_state(obs, check_finite=False)
        if state.shape != trajectory.states[i].shape or not np.allclose(
            state, trajectory.states[i], rtol=1e-6, atol=1e-9
        ):
            raise RecordingError(
                f"the state_fn of this wrapper maps the observations of {str(source)!r} to other states than the "
                f"recorded ones (e.g. {state.tolist()} for {trajectory.states[i].tolist()}); load it with the "
                "state_fn it was recorded with"
            )


def save_recording(wrapper: LitmusWrapper, path: str | os.PathLike[str]) -> Path:
    """Write the wrapper's finished episodes to ``path`` (Parquet); returns the path."""
    target = Path(path)
    write_episodes(
        target,
        wrapper.trajectories,
        wrapper.model,
        wrapper.env,
        collection_index=wrapper.collection_index,
    )
    return target


def load_recording(wrapper: LitmusWrapper, path: str | os.PathLike[str]) -> None:
    """Append the episodes saved at ``path`` to ``wrapper``, after checking they were recorded on its model and env."""
    source = Path(path)
    if not source.is_file():
        raise CheckpointError(f"no recording at {str(source)!r}")
    trajectories, meta = read_episodes(source)
    check_identity(meta, wrapper.model, wrapper.env, f"the recording {str(source)!r}")
    for t in trajectories:
        if t.states.shape[1] != int(wrapper.model.nx) or t.actions.shape[1] != int(wrapper.model.nu):
            raise RecordingError(f"an episode of {str(source)!r} has states or actions of the wrong width")
        _check_states(wrapper, t, source)
    for t in trajectories:
        wrapper._keep(t)
    wrapper.collection_index = max(wrapper.collection_index, int(meta.get("collection_index", 0)))
