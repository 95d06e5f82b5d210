"""Data collection: drive an env with a behaviour policy through a LitmusWrapper.

The default behaviour policy is the nominal MPC plus Gaussian exploration noise, so
the data cover the closed-loop region the test is about. Initial states are drawn
from X0 and passed as ``reset(options={"initial_state": x0})``; an env that ignores
the option is detected (its first state differs) and its own initial states are used,
which the report records.

Episodes run in lockstep where the env allows it: a batch of episodes steps together,
one env copy per episode, with one batched MPC call per step
(:meth:`~gym_litmus.control.mpc.MPC.solve_batch`) instead of one solve per episode and step.
The recording is the one the sequential loop makes, bit for bit: every episode has its
own seeds (:func:`episode_seeds`), its own env copy made before the batch starts, and
the same arithmetic; finished episodes join the wrapper in index order. Episodes that
cannot be batched (see :func:`collect_trajectories`) run one after another.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import wrappers as gw

from gym_litmus.control.mpc import MPC, SolverName, SolverStats
from gym_litmus.data.trajectory import Trajectory
from gym_litmus.data.wrapper import LitmusWrapper, check_same_shape
from gym_litmus.errors import (
    DimensionMismatchError,
    EnvStepError,
    InvalidArgumentError,
    InvalidTypeError,
    LitmusError,
    NonFiniteDataError,
)
from gym_litmus.model.approx import ControlTask
from gym_litmus.runtime.progress import progress_bar, progress_scope
from gym_litmus.runtime.seeding import scenario_seed
from gym_litmus.type_aliases import Array, Behaviour

__all__ = [
    "Behaviour",
    "CollectionSummary",
    "MAX_LOCKSTEP",
    "collect_trajectories",
    "env_copies",
    "episode_seeds",
    "mpc_threads",
]


#: Most episodes one lockstep batch drives (``lockstep=True``): past a few dozen lanes
#: the batched MPC call costs the same per lane, and each lane holds an env copy.
MAX_LOCKSTEP = 64

#: Most threads a lockstep batch's MPC call runs its lanes on (CasADi's thread map: the
#: same arithmetic per lane, so the same results on any number).
MAX_MPC_THREADS = 4

#: gymnasium's own wrappers that carry nothing from one episode into the next, so copies
#: of an env inside them run each episode as the env itself would. Any other wrapper (a
#: user's step counter, fault injector or curriculum; statistics, video or normalisation
#: wrappers; the Transform* ones, whose function may keep state) may, so such an env's
#: episodes run one after another.
_EPISODIC_WRAPPERS: frozenset[type] = frozenset(
    getattr(gw, name)
    for name in (
        "TimeLimit",
        "OrderEnforcing",
        "PassiveEnvChecker",
        "ClipAction",
        "RescaleAction",
        "ClipReward",
        "DtypeObservation",
        "FilterObservation",
        "FlattenObservation",
        "ReshapeObservation",
        "RescaleObservation",
    )
    if hasattr(gw, name)  # gymnasium >= 1.0 has them all; an older one has fewer
)

#: Render modes under which a copy of the env draws nothing by itself.
_QUIET_RENDER_MODES = (None, "rgb_array", "depth_array", "ansi")


@dataclass(frozen=True)
class CollectionSummary:
    """What collection did, over the episodes it recorded.

    Attributes:
        n_collected: Episodes recorded by gym_litmus's collection.
        initial_states_from_x0: Whether every such episode started from its X0 draw.
        solver: MPC solver stats of the behaviour policy (zeros for other policies).
        reset_method: How the initial states were set (:data:`~gym_litmus.data.reset.RESET_METHODS`;
            ``None`` when nothing was collected).
        n_from_x0: Episodes that started from their X0 draw.
        n_lockstep: Episodes that ran in a lockstep batch (the rest ran one after another).
        sequential_because: Why episodes ran one after another (the last episode's reason),
            ``None`` if every episode ran in lockstep or what recorded them did not say.
    """

    n_collected: int
    initial_states_from_x0: bool
    solver: SolverStats
    reset_method: str | None = None
    n_from_x0: int = 0
    # How the episodes ran, not what they hold: left out of ==, as a report's timings are.
    n_lockstep: int = field(default=0, compare=False)
    sequential_because: str | None = field(default=None, compare=False)

    @property
    def mode(self) -> str | None:
        """How the episodes ran, in words (``None`` when nothing was collected, or its recording does not say)."""
        if not self.n_collected or (not self.n_lockstep and self.sequential_because is None):
            return None  # every sequential episode records why: none did, so they were recorded before this
        if self.n_lockstep == self.n_collected:
            return "lockstep"
        reason = f": {self.sequential_because}" if self.sequential_because else ""
        if not self.n_lockstep:
            return f"sequential{reason}"
        return f"lockstep ({self.n_lockstep} of {self.n_collected} episodes), the rest sequential{reason}"

    @classmethod
    def of(cls, trajectories: Sequence[Trajectory]) -> CollectionSummary:
        """The summary of the collected episodes among ``trajectories`` (their ``info``)."""
        infos = [t.info for t in trajectories if t.info is not None and "collection_index" in t.info]
        n_from_x0 = sum(bool(i["from_x0"]) for i in infos)
        reasons = [i["sequential_because"] for i in infos if i.get("sequential_because")]
        return cls(
            len(infos),
            n_from_x0 == len(infos),
            SolverStats.merge([SolverStats(**i["solver"]) for i in infos]),
            reset_method=infos[-1]["reset_method"] if infos else None,
            n_from_x0=n_from_x0,
            n_lockstep=sum("sequential_because" in i and not i["sequential_because"] for i in infos),
            sequential_because=reasons[-1] if reasons else None,
        )


def episode_seeds(seed: np.random.SeedSequence, index: int) -> tuple[int, np.random.Generator, np.random.Generator]:
    """Env reset seed, X0 generator and noise generator of collection episode ``index``.

    Each episode has its own child of the collection seed, so an episode is the same
    whether it is collected in one call, in two, or after a resume from a checkpoint.
    """
    env_seq, x0_seq, noise_seq = scenario_seed(seed, index).spawn(3)
    return int(env_seq.generate_state(1)[0]), np.random.default_rng(x0_seq), np.random.default_rng(noise_seq)


def _policy_action(behaviour: Callable[..., Any], state: Array, rng: np.random.Generator, nu: int, where: str) -> Array:
    try:
        u = np.asarray(behaviour(state, rng), dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"behaviour raised {exc!r} at {where}; it is called as policy(state, rng)") from exc
    if u.size != nu:
        raise DimensionMismatchError(f"behaviour returned shape {u.shape} at {where}, expected (model.nu,) = ({nu},)")
    if not np.isfinite(u).all():
        raise NonFiniteDataError(f"behaviour returned a non-finite action {u.ravel().tolist()} at {where}")
    return u.ravel()


def _lockstep_size(lockstep: bool | int, n_episodes: int) -> int:
    """Episodes per batch that ``lockstep`` asks for (1: one after another)."""
    if isinstance(lockstep, (bool, np.bool_)):
        return min(int(n_episodes), MAX_LOCKSTEP) if lockstep else 1
    if not isinstance(lockstep, (int, np.integer)):
        raise InvalidTypeError(
            f"lockstep must be True, False or an int >= 1 (episodes per batch), got {type(lockstep).__name__} "
            f"{lockstep!r}"
        )
    if lockstep < 1:
        raise InvalidArgumentError(
            f"lockstep must be True, False or an int >= 1 (episodes per batch), got {lockstep!r}"
        )
    return min(int(lockstep), int(n_episodes))


def mpc_threads() -> int:
    """Threads of a lockstep batch's MPC call: the CPUs this process may use, at most :data:`MAX_MPC_THREADS`."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(n, MAX_MPC_THREADS))


def env_copies(env: LitmusWrapper, n: int, task: ControlTask) -> tuple[list[gym.Env[Any, Any]] | None, str | None]:
    """``n`` independent copies of the env ``env`` records, or ``None`` and why copies would not be faithful.

    A copy is ``copy.deepcopy`` of the env as it is now (its wrappers included), sharing
    only the approximate model and the tasks, which gym_litmus never changes (an env of
    our own holds its model). ``None`` where a wrapper may carry state across episodes
    (see :data:`_EPISODIC_WRAPPERS`), where the env renders by itself, where the env
    cannot be copied, or where copies are not independent (:func:`_copies_step_apart`).
    """
    inner: gym.Env[Any, Any] = env.env
    layer: Any = inner
    while isinstance(layer, gym.Wrapper):
        if type(layer) not in _EPISODIC_WRAPPERS:
            return None, f"the env is wrapped in {type(layer).__name__}, which may carry state across episodes"
        layer = layer.env
    if getattr(layer, "render_mode", None) not in _QUIET_RENDER_MODES:
        return None, f"the env renders by itself (render_mode={layer.render_mode!r})"
    shared = [o for o in (env.model, task, getattr(env.model, "task", None)) if o is not None]

    def copy_env() -> gym.Env[Any, Any]:
        return copy.deepcopy(inner, {id(o): o for o in shared})

    try:
        if not _copies_step_apart(copy_env, task):
            return None, "stepping one copy of the env changed another (they share a simulator or other state)"
        return [copy_env() for _ in range(n)], None
    except Exception as exc:  # anything that cannot be copied (a lock, a C handle, a connection) runs sequentially
        return None, f"the env cannot be copied ({type(exc).__name__}: {exc})"


#: Where in the input box (fractions of its range) the independence probe's steps act.
_PROBE_ACTIONS = (0.9, 0.1, 0.75, 0.3)


def _copies_step_apart(copy_env: Callable[[], gym.Env[Any, Any]], task: ControlTask) -> bool:
    """Whether two copies of the env, reset alike and stepped alike in turn, stay alike.

    ``deepcopy`` copies what the env object holds, not a simulator it reaches through a
    module, a class attribute or a C handle that copies by reference. Lanes of such an
    env would all step one state. Two fresh copies are reset with the same seed and then
    stepped in turn (as lanes are) with the same inputs, spread over the input box: copies
    that are independent give the same transitions, a shared simulator does not. An env
    that is not deterministic given its reset seed fails this too, and so runs sequentially,
    as its recording could not be reproduced lane by lane anyway. The probe's copies are
    dropped, not closed: closing one could close a shared simulator under the env itself.

    Raises:
        Exception: Whatever copying, resetting or stepping a copy raises (the caller runs
            the episodes sequentially).
    """
    a, b = copy_env(), copy_env()
    lb, ub = task.array("u_lb"), task.array("u_ub")
    obs_a, _ = a.reset(seed=0)
    obs_b, _ = b.reset(seed=0)
    if not _same_value(obs_a, obs_b):
        return False
    dtype = a.action_space.dtype if isinstance(a.action_space, gym.spaces.Box) else np.float64
    for frac in _PROBE_ACTIONS:
        u = (lb + frac * (ub - lb)).astype(dtype)
        step_a, step_b = a.step(u), b.step(u.copy())
        if not all(_same_value(x, y) for x, y in zip(step_a[:4], step_b[:4], strict=True)):
            return False
        if step_a[2] or step_a[3]:
            break
    return True


def _same_value(a: Any, b: Any) -> bool:
    """Whether two observations (arrays, dicts, tuples, numbers) are equal, NaN equal to NaN."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_value(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_same_value(x, y) for x, y in zip(a, b, strict=True))
    try:
        x, y = np.asarray(a), np.asarray(b)
        return x.shape == y.shape and bool(np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"))
    except (TypeError, ValueError):
        return bool(a == b)


class _ThreadChoice:
    """How many threads the batched MPC call runs on: the faster of 1 and ``most``, measured as it goes.

    On an idle multi-core machine more threads are faster; on a loaded one, a thread
    that waits for a core holds the whole call up. The results are the same on any
    number, so the choice is made from time alone: every :attr:`PROBE` steps (after the
    first, whose cold solves are slower) the two are tried once each, and the one with
    the smaller recent time per lane runs in between.
    """

    #: Steps between two probes.
    PROBE = 25

    def __init__(self, most: int) -> None:
        self.options = (1, most) if most > 1 else (1,)
        self.recent: dict[int, list[float]] = {n: [] for n in self.options}

    def next(self, step: int) -> int:
        if len(self.options) == 1:
            return 1
        phase = (step - 1) % self.PROBE
        if step >= 1 and phase < 2:
            return self.options[phase]
        if not all(self.recent.values()):
            return 1
        return min(self.options, key=lambda n: min(self.recent[n]))

    def record(self, step: int, threads: int, seconds_per_lane: float) -> None:
        if step >= 1 and threads in self.recent:
            kept = self.recent[threads]
            kept.append(seconds_per_lane)
            del kept[:-3]  # the last few: the load on a shared machine changes


def _as_checked(env: gym.Env[Any, Any]) -> None:
    """Mark the gymnasium ``PassiveEnvChecker`` in ``env`` as done, as the sequential loop leaves it.

    Its checks (a few milliseconds per env at the first step) inspect and warn without
    changing a transition. Sequentially they run in the first episode only; in a batch
    that episode's env (a copy of the env as it was) runs them, and the other lanes' envs
    start as the sequential loop would have left the env after it.
    """
    layer: Any = env
    while isinstance(layer, gym.Wrapper):
        if type(layer) is gw.PassiveEnvChecker:
            layer.checked_reset = layer.checked_step = layer.checked_data_reuse = True
            layer._previous_data = None  # as the checker drops it once it has compared two steps
        layer = layer.env


@dataclass(eq=False)
class _Lane:
    """One episode of a lockstep batch: its env copy and its recording so far."""

    index: int
    env: gym.Env[Any, Any]
    info: dict[str, Any]
    obs: list[Array] = field(default_factory=list)
    states: list[Array] = field(default_factory=list)
    actions: list[Array] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    trajectory: Trajectory | None = None

    @property
    def where(self) -> str:
        return f"collection episode {self.index}"


class _Collection:
    """One call of :func:`collect_trajectories`: its settings, and the episodes it has kept."""

    def __init__(
        self,
        env: LitmusWrapper,
        task: ControlTask,
        seed: np.random.SeedSequence,
        behaviour: Behaviour,
        exploration_noise: float,
        mpc: MPC | None,
        max_steps: int,
        on_episode: Callable[[Trajectory], None] | None,
        bar: Any,
        threads: int = 1,
    ) -> None:
        self.env, self.task, self.seed, self.behaviour, self.mpc = env, task, seed, behaviour, mpc
        self.exploration_noise, self.max_steps = exploration_noise, max_steps
        self.on_episode, self.bar = on_episode, bar
        self.threads = _ThreadChoice(threads)
        self.kind = behaviour if isinstance(behaviour, str) else "policy"
        self.u_lb, self.u_ub = task.array("u_lb"), task.array("u_ub")
        self.half_range = (self.u_ub - self.u_lb) / 2
        self.nu = self.u_lb.shape[0]
        self.dtype = env.action_space.dtype
        self.collected: list[Trajectory] = []
        #: Why episodes run one after another (``None`` while they may run in lockstep).
        self.sequential_because: str | None = None

    def keep(self, episode: Trajectory) -> None:
        """``episode`` is in the wrapper: count it, and tell ``on_episode``."""
        self.collected.append(episode)
        if self.on_episode is not None:
            self.on_episode(episode)
        self.bar.update(1)

    def sequential_episode(self) -> None:
        """Episode ``env.collection_index``, stepped through the wrapper."""
        env, task, mpc, behaviour, nu = self.env, self.task, self.mpc, self.behaviour, self.nu
        u_lb, u_ub, half_range = self.u_lb, self.u_ub, self.half_range
        index = env.collection_index
        env.collection_index += 1  # before any work: a failed episode's seeds are not reused
        env_seed, x0_rng, noise_rng = episode_seeds(self.seed, index)
        mark = mpc.mark() if mpc is not None else None
        where = f"collection episode {index}"
        try:
            x0 = x0_rng.uniform(task.array("x0_lb"), task.array("x0_ub"))
            try:
                obs, _, ok = env.reset_to(x0, seed=env_seed)
            except LitmusError:
                raise
            except Exception as exc:
                raise EnvStepError(f"env.reset raised {exc!r} at the start of {where}") from exc
            info: dict[str, Any] = {
                "collection_index": index,
                "behaviour": self.kind,
                "from_x0": bool(ok),
                "sequential_because": self.sequential_because or "a batch of one episode",
            }
            env._episode_info = info  # the finished Trajectory keeps this dict
            state = env._to_state(obs)
            if mpc is not None:
                mpc.reset()
            for step in range(self.max_steps):
                if mpc is not None:
                    u = mpc.solve(state) + noise_rng.normal(0.0, 1.0, size=nu) * self.exploration_noise * half_range
                elif behaviour == "random":
                    u = noise_rng.uniform(u_lb, u_ub)
                else:
                    u = _policy_action(behaviour, state, noise_rng, nu, f"step {step} of {where}")  # type: ignore[arg-type]
                u = np.clip(u, u_lb, u_ub).astype(self.dtype)
                try:
                    obs, _, terminated, truncated, _ = env.step(u)
                except LitmusError:
                    raise
                except Exception as exc:
                    raise EnvStepError(
                        f"env.step raised {exc!r} at step {step} of {where}; the {len(self.collected)} "
                        "episodes finished before are kept, this one is dropped"
                    ) from exc
                state = env._to_state(obs)
                if terminated or truncated:
                    break
            else:
                env._finish_episode(terminated=False, truncated=True)
            info.update(
                reset_method=env.initial_state_setter.method,
                solver=asdict(mpc.stats(since=mark) if mpc is not None else SolverStats()),
            )
        except BaseException:
            env._discard_episode()  # a partial episode would break "episode k <-> seed k"
            raise
        self.keep(env.trajectories[-1])

    def lockstep_batch(self, envs: list[gym.Env[Any, Any]]) -> None:
        """Episodes ``collection_index, ...``, one per env of ``envs``, in lockstep (see :class:`_Batch`)."""
        env = self.env
        first = env.collection_index
        env.collection_index = first + len(envs)  # before any work: a surprise never reuses this batch's seeds
        batch = _Batch(self, first, len(envs))
        for lane_env in envs[1:]:
            _as_checked(lane_env)
        try:
            batch.drive(envs)
        except BaseException:
            env._discard_episode()
            # The sequential loop would have stopped in the first episode not kept.
            env.collection_index = min(env.collection_index, first + batch.n_kept + 1)
            raise


class _Batch:
    """Episodes ``first, first + 1, ...`` of a collection, stepped together.

    Per step: one :meth:`~gym_litmus.control.mpc.MPC.solve_batch` for every running lane
    (warm-start slot = lane), the noise and clipping as arrays, each lane's env step,
    then its observation recorded with LitmusWrapper's checks (as one array where the
    observation is a Box and its own state). A finished lane is kept once every lane
    before it is. A lane that raises fails as its episode would in the sequential loop:
    the lanes before it run on to their end and are kept, the lanes after it are dropped
    (sequentially they would not have started), and its error is raised.
    """

    def __init__(self, run: _Collection, first: int, size: int) -> None:
        self.run, self.first = run, first
        self.lanes: list[_Lane] = []
        self.failed: float = np.inf  # the lowest failing lane: the episode the sequential loop stops at
        self.error: BaseException | None = None
        self.n_kept = 0
        env = run.env
        # A Box observation without state_fn is its own state: one conversion serves both.
        self.fast = env.state_fn is None and isinstance(env.env.observation_space, gym.spaces.Box)
        self.times = np.zeros((size, run.max_steps))  # per lane and step: the MPC's time
        self.counts = np.zeros((size, 3), dtype=int)  # per lane: retried, failed, general QPs

    def fail(self, j: int, error: BaseException) -> None:
        if j < self.failed:
            self.failed, self.error = j, error

    def drive(self, envs: list[gym.Env[Any, Any]]) -> None:
        run = self.run
        noise = self.reset(envs)
        if run.mpc is not None:
            run.mpc.reset()
        active = np.array([j for j in range(len(self.lanes)) if j < self.failed], dtype=int)
        states = np.array([self.lanes[j].states[0] for j in active]) if run.mpc is not None and len(active) else None
        for step in range(run.max_steps):
            if not len(active):
                break
            active, states = self.step(active, states, noise[active, step], step, run.threads.next(step))
        if self.error is not None:
            run.env.collection_index = self.first + int(self.failed) + 1
            raise self.error

    def reset(self, envs: list[gym.Env[Any, Any]]) -> Array:
        """Reset the lanes in order, as the sequential loop would (up to a failure); their noise draws."""
        run, env = self.run, self.run.env
        nx = int(env.model.nx)
        noise = np.zeros((len(envs), run.max_steps, run.nu))
        for j, lane_env in enumerate(envs):
            index = self.first + j
            env_seed, x0_rng, noise_rng = episode_seeds(run.seed, index)
            where = f"collection episode {index}"
            try:
                x0 = np.asarray(x0_rng.uniform(run.task.array("x0_lb"), run.task.array("x0_ub")), np.float64).ravel()
                if x0.shape != (nx,):  # as LitmusWrapper.reset_to checks
                    raise DimensionMismatchError(f"x0 has {x0.size} values, expected model.nx = {env.model.nx}")
                if j == 0:
                    env._finish_episode(terminated=False, truncated=False)  # a caller's episode in progress ends
                try:
                    obs, _, ok = env.initial_state_setter.reset(lane_env, x0, seed=env_seed)
                    flat, state = env._flat_obs(obs), env._to_state(obs)
                except LitmusError:
                    raise
                except Exception as exc:
                    raise EnvStepError(f"env.reset raised {exc!r} at the start of {where}") from exc
                if run.mpc is not None and state.shape != (nx,):  # as MPC.solve checks
                    raise DimensionMismatchError(f"x has shape {state.shape}, expected ({nx},)")
            except Exception as exc:
                self.fail(j, exc)
                break  # sequentially, the later episodes would not have started
            # Drawn at once: a generator gives the same stream in one draw as in one per step.
            if run.mpc is not None:
                noise[j] = noise_rng.normal(0.0, 1.0, size=(run.max_steps, run.nu))
            else:  # "random"
                noise[j] = noise_rng.uniform(run.u_lb, run.u_ub, size=(run.max_steps, run.nu))
            info: dict[str, Any] = {
                "collection_index": index,
                "behaviour": run.kind,
                "from_x0": bool(ok),
                "sequential_because": None,
            }
            lane = _Lane(index, lane_env, info)
            lane.obs.append(flat)
            lane.states.append(state)
            self.lanes.append(lane)
        return noise

    def step(
        self, active: np.ndarray, states: Array | None, noise: Array, step: int, threads: int = 1
    ) -> tuple[np.ndarray, Array | None]:
        """Step lanes ``active`` (MPC states ``states``) once; the lanes still running, and their states."""
        run = self.run
        js: list[int] = active.tolist()
        if run.mpc is not None:
            solved = run.mpc.solve_batch(states, js, threads=threads, raise_errors=False)  # type: ignore[arg-type]
            run.threads.record(step, threads, float(np.min(solved.seconds)))
            self.times[active, step] = solved.seconds
            self.counts[active] += np.stack([solved.n_retried, solved.n_failed, solved.n_general_qp], axis=1)
            for k, error in enumerate(solved.errors):
                if error is not None:
                    self.fail(js[k], error)
            u = solved.u + noise * run.exploration_noise * run.half_range  # the sequential loop's arithmetic
        else:
            u = noise
        actions = np.clip(u, run.u_lb, run.u_ub).astype(run.dtype)
        stepped: list[int] = []  # positions k in active of the lanes that stepped
        raw: list[Any] = []
        ended: dict[int, tuple[bool, bool]] = {}
        for k, j in enumerate(js):
            if j >= self.failed:
                continue
            lane = self.lanes[j]
            try:
                obs, reward, terminated, truncated, _ = lane.env.step(actions[k])
                lane.rewards.append(float(reward))
            except LitmusError as exc:
                self.fail(j, exc)
                continue
            except Exception as exc:
                self.fail(j, self.step_error(exc, j, step))
                continue
            stepped.append(k)
            raw.append(obs)
            if terminated or truncated:
                ended[k] = (bool(terminated), bool(truncated))
        flats, new_states = self.record(raw, [js[k] for k in stepped], step)
        recorded = actions.astype(np.float64)  # read after the steps, as LitmusWrapper.step reads it
        finite = np.isfinite(recorded).all(axis=1)
        going: list[int] = []  # rows of new_states of the lanes that go on
        for i, k in enumerate(stepped):
            j = js[k]
            if not finite[k]:
                self.fail(j, NonFiniteDataError(f"action has a non-finite value: {recorded[k].tolist()}"))
            if j >= self.failed:
                continue
            lane = self.lanes[j]
            lane.actions.append(recorded[k])
            lane.obs.append(flats[i])
            if not self.fast:
                lane.states.append(new_states[i])
            if k in ended:
                self.finish(j, *ended[k])
            elif step == run.max_steps - 1:
                self.finish(j, False, True)
            else:
                going.append(i)
        going = [i for i in going if js[stepped[i]] < self.failed]  # a lower lane may have failed meanwhile
        if run.mpc is None or not going:
            next_states = None
        elif isinstance(new_states, np.ndarray):
            next_states = new_states[going]
        else:
            next_states = np.array([new_states[i] for i in going])
        return np.array([js[stepped[i]] for i in going], dtype=int), next_states

    def step_error(self, exc: Exception, j: int, step: int) -> EnvStepError:
        error = EnvStepError(
            f"env.step raised {exc!r} at step {step} of {self.lanes[j].where}; the "
            f"{len(self.run.collected) + j} episodes finished before are kept, this one is dropped"
        )
        error.__cause__ = exc
        return error

    def record(self, raw: list[Any], js: list[int], step: int) -> tuple[Sequence[Array], Sequence[Array]]:
        """Flattened observations and model states of lanes ``js`` (rows), checked as LitmusWrapper.step checks.

        A lane whose observation fails a check fails (its rows are then left as they are).
        """
        env = self.run.env
        if self.fast and raw:
            try:  # one conversion for every lane: the same values as each lane's np.array(obs, float64).ravel()
                flat = np.array(raw, dtype=np.float64).reshape(len(raw), -1)
                same = all(self.lanes[j].obs[0].shape == flat.shape[1:] for j in js)
            except (TypeError, ValueError):  # ragged or not numeric: found lane by lane below
                same = False
            if same:
                bad = ~np.isfinite(flat).all(axis=1)
                for i in np.flatnonzero(bad):
                    self.fail(js[i], self.nonfinite(raw[i], js[i], step))
                return flat, flat
        flats, states = [], []
        for obs, j in zip(raw, js, strict=True):
            lane = self.lanes[j]
            try:
                try:
                    if self.fast:
                        f = x = np.array(obs, dtype=np.float64, copy=True).ravel()
                    else:
                        f, x = env._flat_obs(obs), env._to_state(obs, check_finite=False)
                except LitmusError:
                    raise
                except Exception as exc:  # raised inside LitmusWrapper.step: the env's step failed
                    raise self.step_error(exc, j, step) from exc
                if not np.isfinite(x).all():
                    raise self.nonfinite(obs, j, step)
                for name, new, start in (("observation", f, lane.obs[0]), ("state", x, lane.states[0])):
                    check_same_shape(name, new, start, f"step {step} of {lane.where}")
            except LitmusError as exc:
                self.fail(j, exc)
                f, x = lane.obs[0], lane.states[0]  # placeholders of a failed lane, never recorded
            flats.append(f)
            states.append(x)
        return flats, states

    def nonfinite(self, obs: Any, j: int, step: int) -> NonFiniteDataError:
        return NonFiniteDataError(
            f"observation has a non-finite value at step {step} of {self.lanes[j].where}: {obs!r}"
        )

    def finish(self, j: int, terminated: bool, truncated: bool) -> None:
        """Lane ``j`` ended: its Trajectory; then every finished lane up to the first running one is kept."""
        run, lane = self.run, self.lanes[j]
        lane.info.update(reset_method=run.env.initial_state_setter.method, solver=asdict(self.stats(j)))
        observations = np.stack(lane.obs)
        lane.trajectory = Trajectory(
            observations=observations,
            states=np.stack(lane.obs) if self.fast else np.stack(lane.states),
            actions=np.stack(lane.actions),
            rewards=np.asarray(lane.rewards, dtype=np.float64),
            terminated=terminated,
            truncated=truncated,
            info=lane.info,
        )
        while self.n_kept < len(self.lanes):
            episode = self.lanes[self.n_kept].trajectory
            if episode is None:  # an earlier lane still runs: episodes join in index order
                break
            run.env._keep(episode)
            run.keep(episode)
            self.n_kept += 1  # after on_episode: if it raises, this episode is the one the loop stopped in

    def stats(self, j: int) -> SolverStats:
        if self.run.mpc is None:
            return SolverStats()
        n = len(self.lanes[j].actions)  # one solve per step
        retried, failed, general = (int(c) for c in self.counts[j])
        med = float(np.median(self.times[j, :n]) * 1e3) if n else 0.0
        return SolverStats(n, retried, failed, n_general_qp=general, median_solve_ms=med)


def collect_trajectories(
    env: LitmusWrapper,
    task: ControlTask,
    n_episodes: int,
    *,
    seed: np.random.SeedSequence,
    behaviour: Behaviour = "mpc",
    exploration_noise: float = 0.1,
    solver: SolverName = "compiled",
    jit: bool | None = None,
    max_steps: int | None = None,
    progress: bool | None = None,
    on_episode: Callable[[Trajectory], None] | None = None,
    lockstep: bool | int = True,
    mpc: MPC | None = None,
) -> CollectionSummary:
    """Record ``n_episodes`` more episodes in ``env``.

    Episode ``env.collection_index`` (then the next ones) draws its env reset seed, its
    X0 state and its exploration noise from that child of ``seed``
    (:func:`episode_seeds`); the index advances when an episode starts, so a second call
    or a retry after a failure never repeats an episode.

    With ``lockstep``, batches of episodes run together, one copy of the env per episode
    (the env itself runs the last episode of each batch, so it ends where the sequential
    loop leaves it) and one batched MPC call per step. The wrapper then holds exactly
    what the sequential loop records, for an env whose episode is determined by its
    reset seed, as gymnasium's API asks. The episodes run one after another instead
    where that cannot be vouched for or gains nothing: a callable ``behaviour`` (it may
    keep state between calls, as a closure's counter), a wrapper around the env other
    than gymnasium's episodic ones (``TimeLimit``, ``OrderEnforcing``, ``ClipAction``,
    ...; a user's wrapper may count steps across episodes), an env that renders to a
    window, an env that ``copy.deepcopy`` cannot copy, or a batch of one episode.

    Args:
        env: The wrapper to record into.
        task: Gives X0, the input bounds and the default episode length.
        n_episodes: Episodes to record.
        seed: The collection seed.
        behaviour: ``"mpc"`` (nominal MPC + noise), ``"random"`` (uniform inputs) or a
            callable ``policy(state, rng) -> action``.
        exploration_noise: Noise standard deviation as a fraction of the half input range
            (for ``"mpc"``).
        solver: MPC solver for the ``"mpc"`` behaviour.
        jit: Compile the MPC step to C (see :class:`~gym_litmus.control.mpc.MPC`).
        max_steps: Steps per episode if the env does not end it first (``task.n_steps``
            by default).
        progress: Progress bar; ``None`` shows it only on a terminal.
        on_episode: Called with each finished episode, in index order (a checkpoint writes it).
        lockstep: ``True`` runs up to :data:`MAX_LOCKSTEP` episodes per batch, an int
            ``B >= 1`` up to ``B``, ``False`` (or 1) one episode after another.
        mpc: For ``behaviour="mpc"``, the MPC to collect with (one planning with
            ``env.model`` for ``task``, which a check shares with its later stages);
            ``None`` builds one with ``solver`` and ``jit``. Its warm starts are reset
            before each episode and its solves counted from where they stand.

    Raises:
        EnvStepError: The env raised in ``reset`` or ``step``; the episodes finished
            before are kept, the one in progress is dropped.
        InvalidArgumentError: A bad ``n_episodes``, ``exploration_noise``, ``behaviour``
            or ``lockstep`` (below 1).
        InvalidTypeError: ``lockstep`` is neither a bool nor an int, or ``mpc`` is not an MPC.
    """
    if mpc is not None and not isinstance(mpc, MPC):
        raise InvalidTypeError(f"mpc must be an MPC or None, got {type(mpc).__name__}")
    if mpc is not None and (mpc.model is not env.model or mpc.task is not task):
        raise InvalidArgumentError("mpc must plan with env.model for task (MPC(env.model, task, ...))")
    if isinstance(n_episodes, bool) or not (isinstance(n_episodes, (int, np.integer)) and n_episodes >= 0):
        raise InvalidArgumentError(f"n_episodes must be an int >= 0, got {n_episodes!r}")
    if not (np.isfinite(exploration_noise) and exploration_noise >= 0):
        raise InvalidArgumentError(f"exploration_noise must be >= 0, got {exploration_noise!r}")
    if not (behaviour in ("mpc", "random") or callable(behaviour)):
        raise InvalidArgumentError(f"behaviour must be 'mpc', 'random' or a callable, got {behaviour!r}")
    batch = _lockstep_size(lockstep, n_episodes)
    max_steps = task.n_steps if max_steps is None else max_steps
    with progress_scope(progress):  # a one-time C compile is announced where the bar would be
        if behaviour != "mpc":
            mpc = None
        elif mpc is None:
            mpc = MPC(env.model, task, solver=solver, jit=jit)
    bar = progress_bar(n_episodes, "collecting", progress)
    run = _Collection(
        env, task, seed, behaviour, exploration_noise, mpc, max_steps, on_episode, bar, threads=mpc_threads()
    )
    # A callable policy is called in the sequential loop's order; an episode of no steps records nothing.
    if not isinstance(behaviour, str):
        run.sequential_because = "the behaviour is a callable policy (it may keep state between calls)"
    elif max_steps < 1:
        run.sequential_because = "episodes have no steps"
    elif batch < 2:
        run.sequential_because = "lockstep is off" if n_episodes > 1 else "one episode"
    remaining = int(n_episodes)
    while remaining:
        # batches of equal size: 65 episodes are 33 + 32, not 64 + 1
        size = -(-remaining // -(-remaining // batch))
        envs = None
        if run.sequential_because is None and size >= 2:
            # an env that cannot be copied (or copied apart) now will not be later
            envs, run.sequential_because = env_copies(env, size - 1, task)
        if envs is None:
            run.sequential_episode()
            remaining -= 1
        else:
            run.lockstep_batch([*envs, env.env])  # the env itself runs the last lane: it ends where it would
            remaining -= size
    bar.close()
    return CollectionSummary.of(run.collected)
