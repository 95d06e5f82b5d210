"""Compile CasADi functions to C once per machine, and load them from a disk cache after that.

The SQP's QP data (Hessian, gradients, Jacobians and the Riccati fast path of
:mod:`gym_litmus.control.riccati`) is a long straight-line SX program; CasADi's virtual machine
runs it about 4x slower than the same program compiled by a C compiler. We generate its
C code, hash it, and compile it with the system's C compiler (``$CC``, else ``cc``) into
``$GYM_LITMUS_CACHE`` (default ``~/.cache/gym_litmus``), so that pool workers and later
runs load the shared library instead of compiling again.

**Who can plant code.** Loading a library runs its code in this process, so a cache is
used only if no one but its owner can write to it, as ssh's ``StrictModes`` treats a key
file: the cache folder must be owned by the current user and not writable by group or
others; every folder above it must be owned by the user or root and not writable by
group or others unless it has the sticky bit (``/tmp``); a library and its record must be
regular files (no symlinks) with the same owner and no group or other write bits. The
default cache is created ``0700`` whatever the umask. A cache that fails these rules is
not read or written: a :class:`~gym_litmus.errors.LitmusWarning` says why, and this
process compiles into a private temporary cache instead (removed at exit). A shared
cluster cache is an explicit opt-in: ``GYM_LITMUS_SHARED_CACHE=1`` also accepts a cache
folder and files owned by other users and writable by the folder's group, which trusts
every member of that group to run code in your process; a cache writable by others is
refused even then (anyone could plant a library under a key not compiled yet).

The cache is safe to share between processes. Each library ``<name>_<key>.so`` has a
record ``<name>_<key>.json`` of its size and SHA-256, checked before every load: a
damaged library (loading a truncated one kills the process with SIGBUS) is compiled
again, and so is one that matches its record but cannot be loaded. Compiling holds the
key's lock (``<name>_<key>.lock``, ``flock``; none on platforms without ``fcntl``), so
concurrent first runs compile once and the others load. The build folder
``build-<name>_<key>`` is per key: one left by a killed compile (its lock is free) is
removed by the next compile.

**Stopping.** The compiler runs under a small supervisor process that dies with this
one (``PR_SET_PDEATHSIG`` on Linux) and then kills the compiler's whole process group,
so a SIGKILL leaves no ``cc``/``cc1`` behind. At interpreter exit, a normal one included,
queued compiles are cancelled and the running one is killed, without waiting for it: a
script does not wait for C code it will not run. A killed compile leaves nothing that
loads (the library is written in its build folder and moved into place whole, with its
record after it), and the next run that needs the code compiles it again; one line on
stderr says how many were left. ``GYM_LITMUS_EXIT_COMPILE_WAIT=<seconds>`` (or
:func:`wait_at_exit`, which the ``gym-litmus`` command calls) opts in to an exit that
waits (at most that long, announced) for them and for the put-off ones
(:func:`compile_later`), so that the next run finds their C code.

Whether code was compiled is the caller's choice (``jit=True/False``) or, with
``jit=None``, whether a C compiler is on the ``PATH`` and a small probe function compiles
and loads from the cache (a cache on a ``noexec`` mount fails it: then the virtual
machine runs, with a warning); reports record which ran.
"""

from __future__ import annotations

import atexit
import contextlib
import contextvars
import hashlib
import json
import logging
import math
import os
import queue
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
import warnings
import weakref
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from concurrent.futures import wait as futures_wait
from pathlib import Path
from types import ModuleType
from typing import Any, TypeVar

import casadi as ca

from gym_litmus.errors import CompilationError, InvalidArgumentError, LitmusWarning
from gym_litmus.model.approx import SYMBOLIC_LOCK
from gym_litmus.runtime.progress import announce
from gym_litmus.runtime.wording import counted

__all__ = [
    "cached_library",
    "cancel_queued_compiles",
    "charge_vm",
    "compile_later",
    "start_later_compiles",
    "source_key",
    "cache_dir",
    "compile_function",
    "compile_in_background",
    "compiler",
    "compile_flags",
    "faster_helpers",
    "resolve_jit",
    "stop_compiles",
    "wait_at_exit",
]

_log = logging.getLogger(__name__)

fcntl: ModuleType | None
try:
    import fcntl
except ImportError:  # Windows: no flock, so concurrent first runs may each compile (still correct)
    fcntl = None

_T = TypeVar("_T")

#: Prefix of the per-key build folders in the cache.
_BUILD = "build-"

#: The compiler's flags after the optimisation level (:func:`compile_flags`).
#: ``-ffp-contract=off``: no fused multiply-adds (the default on targets that have them,
#: e.g. aarch64), so the C code rounds exactly as CasADi's virtual machine does and a
#: result does not depend on which of the two ran it (see :func:`compile_in_background`).
#: No level reorders floating-point arithmetic without ``-ffast-math``, so every level
#: gives the same results bit for bit (tested). ``-fno-semantic-interposition`` and
#: ``-finline-small-functions``: CasADi's code calls global helpers (``casadi_sq``,
#: ``casadi_fmax``) thousands of times per evaluation, and in position-independent code GCC
#: inlines a global function only when it may assume no other library interposes it; at
#: ``-O1`` it also inlines small functions only when asked. Together they run a learnt
#: correction's closed loops 1.2-1.4x faster (a cart pole's episode: 21.8 ms against 30.9 ms;
#: ``benchmarks/bench_inlining.py``) with a compile no slower (11.7 s against 12.8 s), and
#: change no rounding (inlining reorders no arithmetic). GCC's flags; clang accepts the
#: first and ignores the second, with a warning.
FLAGS = ("-ffp-contract=off", "-fno-semantic-interposition", "-finline-small-functions", "-shared", "-fPIC")

#: CasADi's generic helpers rewritten with the same results (:func:`faster_helpers`): the
#: text CasADi generates, and what replaces it. A closed loop's generated code copies its
#: vectors hundreds of times per control step (every nested Function passes its outputs
#: up), element by element; ``memmove`` does it in a few instructions per call. ``fmax``
#: and ``fmin`` are calls into libm, thousands per step; on x86 they become the inline
#: expression of CasADi's virtual machine (where one operand is NaN, the other; of two
#: zeros, the first), whose signed zeros libm's maxsd/minsd did not match (the second).
HELPER_REWRITES = (
    ("      for (i=0; i<n; ++i) *y++ = *x++;\n", "      memmove(y, x, n * sizeof(casadi_real));\n"),
    *(
        (
            f"  return {op}(x, y);\n",
            "#if defined(__x86_64__) || defined(__i386__)\n"
            f"  return y != y ? x : (x != x ? y : (x {cmp}= y ? x : y));\n"
            f"#else\n  return {op}(x, y);\n#endif\n",
        )
        for op, cmp in (("fmax", ">"), ("fmin", "<"))
    ),
)

#: Part of every cache key: a change to :data:`HELPER_REWRITES` compiles again.
HELPERS_TAG = hashlib.sha256(repr(HELPER_REWRITES).encode()).hexdigest()[:12]


def faster_helpers(code: str) -> str:
    """``code`` (CasADi's generated C) with :data:`HELPER_REWRITES` applied where their text occurs once.

    A helper CasADi generates differently (another version) is left as it is: slower, the same.
    """
    for old, new in HELPER_REWRITES:
        if code.count(old) == 1:
            code = code.replace(old, new)
    return "#include <string.h>\n" + code if "memmove(" in code else code


#: The environment variable that sets one optimisation level, 0 to 3, for every compile (unset:
#: :data:`EAGER_OPT_LEVEL` or :data:`DEFAULT_OPT_LEVEL`, by what is compiled).
OPT_LEVEL_VARIABLE = "GYM_LITMUS_OPT_LEVEL"

#: The level of code whose compile is put off (:func:`compile_later`: a learnt correction's
#: closed loops and MPC step) and of code compiled without a level. -O1 with :data:`FLAGS`'
#: inlining: -O2 runs such code only 1.04-1.12x faster and compiles it 1.4-1.7x longer (a
#: cart pole's corrected closed loop, 81,000 lines of C: 27 s against 19 s), at the exit
#: the next run waits for. -O0 compiles about 6x faster and its code runs about 2x slower
#: (a state-noise check 12.1 s against 6.5 s).
DEFAULT_OPT_LEVEL = 1

#: The level of the code a check compiles at once, in the background while it runs on the
#: virtual machine, and then runs most: the plain model's closed loop (the kappa loops)
#: and MPC step (the plant check, the stepwise loops). -O2 runs them 1.17-1.20x faster than
#: -O1 (a cart pole's closed loop 1.99 ms against 2.38 ms per episode, best of six rounds
#: of ``benchmarks/bench_inlining.py --compare opt-level``) and compiles each of their
#: 30,000 lines of C in 15-20 s instead of 9-11 s, beside the check. The same results bit
#: for bit at every level (tested).
EAGER_OPT_LEVEL = 2

#: The environment variable that opts in to a cache shared with the folder's group.
SHARED_CACHE_VARIABLE = "GYM_LITMUS_SHARED_CACHE"


def compile_flags(opt_level: int = DEFAULT_OPT_LEVEL) -> tuple[str, ...]:
    """The compiler's flags: ``-O<level>``, then :data:`FLAGS`.

    Args:
        opt_level: The level asked for (:data:`DEFAULT_OPT_LEVEL`, :data:`EAGER_OPT_LEVEL`);
            ``$GYM_LITMUS_OPT_LEVEL``, where set, wins for every compile.

    Raises:
        InvalidArgumentError: The variable is set to anything but 0, 1, 2 or 3, or
            ``opt_level`` is not one of them.
    """
    if isinstance(opt_level, bool) or opt_level not in (0, 1, 2, 3):  # checked whether or not the variable wins
        raise InvalidArgumentError(f"opt_level must be 0, 1, 2 or 3 (the C compiler's -O level), got {opt_level!r}")
    raw = os.environ.get(OPT_LEVEL_VARIABLE, "").strip()
    if not raw:
        return (f"-O{opt_level}", *FLAGS)
    if raw not in ("0", "1", "2", "3"):
        raise InvalidArgumentError(
            f"{OPT_LEVEL_VARIABLE} must be 0, 1, 2 or 3 (the C compiler's -O level), got {raw!r}"
        )
    return (f"-O{raw}", *FLAGS)


def compiler() -> str | None:
    """Path of the C compiler (``$CC`` or ``cc``), or ``None`` if there is none."""
    return shutil.which(os.environ.get("CC", "cc"))


def resolve_jit(jit: bool | None) -> bool:
    """``jit`` as a decision: ``None`` means "if a C compiler is available and the cache works".

    With ``None``, a probe function is compiled (once per machine: it is cached) and loaded;
    if that fails (no compiler, a compiler that fails, a cache that cannot be written or a
    library that cannot be loaded), a :class:`~gym_litmus.errors.LitmusWarning` says why and
    the answer is ``False``: the virtual machine runs, with the same results.
    """
    if jit is None:
        return compiler() is not None and _probe_works()
    if not isinstance(jit, bool):
        raise InvalidArgumentError(f"jit must be True, False or None (auto), got {jit!r}")
    return jit


def cache_dir() -> Path:
    """The configured cache: ``$GYM_LITMUS_CACHE`` or ``~/.cache/gym_litmus`` (used only if trusted)."""
    env = os.environ.get("GYM_LITMUS_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "gym_litmus"


def compile_function(fn: ca.Function, *, opt_level: int = DEFAULT_OPT_LEVEL) -> ca.Function:
    """``fn`` compiled to C and loaded back (from the cache when the same code was compiled before).

    A cached library is loaded only if it matches its record (size and SHA-256) and passes
    the ownership rules of this module; one that does not, has none, or cannot be loaded
    is compiled again with a logged warning.

    Args:
        fn: The function; its name names the files in the cache.
        opt_level: The compiler's level (:func:`compile_flags`).

    Returns:
        The compiled function, loaded with ``casadi.external``.

    Raises:
        CompilationError: No C compiler was found, it failed (its output is included), the
            cache cannot be read or written, or the compiled library cannot be loaded.
    """
    return _Job(fn, opt_level=opt_level).build_and_load()


def cached_library(name: str, key: str, *, opt_level: int = DEFAULT_OPT_LEVEL) -> ca.Function | None:
    """The library compiled under ``key`` (:func:`compile_in_background`'s ``key``), loaded, or ``None``.

    It is loaded only if it passes the checks of any cached library (ownership, its
    record's size and SHA-256); a caller that finds nothing builds its graph and compiles
    it. With no C compiler or an untrusted cache it is ``None`` as well. ``opt_level`` is
    the level it was compiled at (part of its key, see :func:`compile_flags`).
    """
    cc = compiler()
    if cc is None:
        return None
    try:
        job = _Job(None, name=name, key=_keyed(key, cc, opt_level), opt_level=opt_level)
        return job.load() if job.cached() else None
    except CompilationError:
        return None


def _keyed(key: str, cc: str, opt_level: int) -> str:
    """The stem's hash of a library filed under a caller's ``key``: the compiler, flags and CasADi added."""
    parts = [key, cc, *compile_flags(opt_level), ca.__version__, HELPERS_TAG]
    return "k" + hashlib.sha256("\0".join(parts).encode()).hexdigest()[:19]


def compile_in_background(
    fn: ca.Function, key: str | None = None, *, opt_level: int = DEFAULT_OPT_LEVEL
) -> Future[ca.Function]:
    """``fn`` compiled to C as :func:`compile_function` does, without waiting for the compiler.

    A library already in the cache is loaded at once (the future is done on return);
    otherwise the compile runs in a background thread of this process (the compiler is a
    subprocess, so it takes the other core while the caller goes on with CasADi's virtual
    machine). The code is generated here, so ``fn`` may be dropped after the call. C code
    compiled with :func:`compile_flags` gives the virtual machine's results bit for bit, so a
    caller may switch to it whenever it is ready.

    Args:
        fn: The function; its name names the files in the cache.
        key: File the library under this key instead of the hash of its code, so that
            :func:`cached_library` finds it without the graph being built (building a
            closed loop's graph costs more than loading its C code). The key must
            determine the graph: whatever it is built from, the code that builds it
            included (:func:`source_key`).
        opt_level: The compiler's level (:func:`compile_flags`).

    Raises:
        CompilationError: At once if there is no C compiler or the cache cannot be read;
            a failing compile raises it from the future's ``result()``.
    """
    if key is not None:
        cc = compiler()
        if cc is None:
            raise CompilationError(f"no C compiler found (CC={os.environ.get('CC', 'cc')!r}); pass jit=False")
        job = _Job(fn, key=_keyed(key, cc, opt_level), opt_level=opt_level)
    else:
        job = _Job(fn, opt_level=opt_level)
    if job.cached():
        done: Future[ca.Function] = Future()
        with contextlib.suppress(CompilationError):  # a library that does not load is rebuilt below
            done.set_result(job.load())
            return done
    # the caller's progress scope decides whether the compile is announced
    return _compiles().submit(contextvars.copy_context().run, job.build_and_load)


_SOURCE_KEYS: dict[tuple[str, ...], str] = {}


def source_key(*modules: str) -> str:
    """SHA-256 of the source of ``modules``: a keyed library is rebuilt when the code building its graph changes."""
    if modules not in _SOURCE_KEYS:
        import importlib

        h = hashlib.sha256()
        for name in modules:
            path = getattr(importlib.import_module(name), "__file__", None)
            h.update(name.encode() + b"\0" + (Path(path).read_bytes() if path else b"?"))
        _SOURCE_KEYS[modules] = h.hexdigest()
    return _SOURCE_KEYS[modules]


#: Compiles put off until the C code can pay (see :func:`compile_later`): key -> (name, build, level).
_LATER: dict[str, tuple[str, Callable[[], ca.Function], int]] = {}
_LATER_LOCK = threading.Lock()
_LATER_PID = [os.getpid()]


#: Seconds of CasADi's virtual machine a put-off function may take in one process before
#: its compile starts after all (:func:`charge_vm`): about what compiling such code takes
#: here (10-20 s at -O1 on one core; a learnt correction's closed loop 20-45 s).
PUT_OFF_VM_SECONDS = 15.0
#: Virtual-machine seconds charged to each put-off key in this process.
_VM_SPENT: dict[str, float] = {}
#: The compiles :func:`charge_vm` started, by key.
_STARTED: dict[str, Future[ca.Function]] = {}


def _own_lists() -> None:
    """Forget the put-off lists of the parent in a forked worker (called under ``_LATER_LOCK``)."""
    if _LATER_PID[0] != os.getpid():
        _LATER.clear()
        _VM_SPENT.clear()
        _STARTED.clear()
        _LATER_PID[0] = os.getpid()


def compile_later(name: str, key: str, build: Callable[[], ca.Function], *, opt_level: int = DEFAULT_OPT_LEVEL) -> None:
    """File the compile of ``build()`` (a function called ``name``) under ``key``, to start later.

    For code whose first use is short (a learnt correction's loops on a fresh cache: a
    check's few seconds on the virtual machine, against 10-20 s of compiling on a core the
    check needs): compiling it while the check runs would slow the check, not speed it.
    The compiles start at :func:`start_later_compiles`, which :func:`~gym_litmus.check` calls
    when it starts (a notebook's next check, the CLI's next scenario) and an exit that waits
    (``GYM_LITMUS_EXIT_COMPILE_WAIT``) calls before its wait, so that the next run finds the
    C code; an exit that does not wait drops them. ``build`` is called then, not now.

    Where the first use turns out long (loops re-run stepwise, a model whose solves fall
    back), the callers charge the virtual machine's time to the key (:func:`charge_vm`),
    and the compile starts once that time reaches what the compile would cost.
    ``opt_level`` is the compiler's level then (:func:`compile_flags`).
    """
    with _LATER_LOCK:
        _own_lists()
        if key not in _STARTED:
            _LATER.setdefault(key, (name, build, opt_level))


def charge_vm(key: str, seconds: float) -> Future[ca.Function] | None:
    """Count ``seconds`` of the virtual machine spent on the put-off function filed under ``key``.

    Once they add up to :data:`PUT_OFF_VM_SECONDS` in this process, its compile starts
    in the background here, as the rent-or-buy rule has it: running on the virtual
    machine until that has cost what the compile costs, then compiling, spends at most
    about twice what the better of the two choices would have, however long the use
    turns out. The C code rounds as the virtual machine does, so the switch changes no
    result, only the speed.

    Returns:
        The compile's future once started (then on every call), else ``None`` (not put
        off, or not yet worth compiling).
    """
    with _LATER_LOCK:
        _own_lists()
        if key in _STARTED:
            return _STARTED[key]
        if key not in _LATER:
            return None
        spent = _VM_SPENT[key] = _VM_SPENT.get(key, 0.0) + seconds
        if spent < PUT_OFF_VM_SECONDS:
            return None
        name, build, level = _LATER.pop(key)
    future = _start_put_off(name, key, build, level)
    with _LATER_LOCK:
        if future is not None:
            _STARTED[key] = future
    return future


def _start_put_off(name: str, key: str, build: Callable[[], ca.Function], level: int) -> Future[ca.Function] | None:
    """The compile of a put-off function started (or its cached library loaded); ``None`` if it cannot start."""
    try:
        cached = cached_library(name, key, opt_level=level)
        if cached is not None:
            done: Future[ca.Function] = Future()
            done.set_result(cached)
            return done
        with SYMBOLIC_LOCK:
            fn = build()
        return compile_in_background(fn, key=key, opt_level=level)
    except Exception as exc:  # noqa: BLE001  (speed only: the code runs on the VM instead)
        _log.warning("the put-off compile of %s was not started: %r", name, exc)
        return None


def start_later_compiles() -> int:
    """Submit the compiles :func:`compile_later` put off (those not cached by now); returns how many."""
    with _LATER_LOCK:
        _own_lists()
        later = list(_LATER.items())
        _LATER.clear()
    n = 0
    for key, (name, build, level) in later:
        future = _start_put_off(name, key, build, level)
        if future is not None:
            with _LATER_LOCK:  # so that a caller still on the virtual machine switches too (charge_vm)
                _STARTED[key] = future
            n += not future.done()  # a cached library is loaded, not compiled
    return n


def cancel_queued_compiles() -> None:
    """Drop this process's compiles that have not started (the running one goes on); their futures are cancelled."""
    compiles = _COMPILES
    if compiles is not None and compiles.pid == os.getpid():
        compiles._cancel_queued()


def stop_compiles() -> int:
    """Cancel this process's queued compiles and kill the running one (called at exit).

    Their futures raise :class:`concurrent.futures.CancelledError` or
    :class:`~gym_litmus.errors.CompilationError`; later compiles start a new queue.

    Returns:
        How many compiles were stopped before they finished (queued or running).
    """
    global _COMPILES
    with _COMPILES_LOCK:
        compiles, _COMPILES = _COMPILES, None
    if compiles is None or compiles.pid != os.getpid():
        return 0
    unfinished = len(compiles.unfinished())
    compiles.stop()
    return unfinished


class _Job:
    """One function's generated code, its key in the cache, and the steps to build and load it."""

    def __init__(
        self,
        fn: ca.Function | None,
        *,
        name: str | None = None,
        key: str | None = None,
        opt_level: int = DEFAULT_OPT_LEVEL,
    ) -> None:
        cc = compiler()
        if cc is None:
            raise CompilationError(f"no C compiler found (CC={os.environ.get('CC', 'cc')!r}); pass jit=False")
        self.cc, self.flags = cc, compile_flags(opt_level)
        if fn is None:  # a lookup by key only (cached_library): nothing to build
            self.name, self.code = str(name), ""
        else:
            self.name = fn.name()
            gen = ca.CodeGenerator(f"{self.name}.c", {"with_header": False})
            gen.add(fn)
            self.code = faster_helpers(gen.dump())
        if key is None:  # the code holds the rewritten helpers
            key = hashlib.sha256("\0".join([self.code, cc, *self.flags, ca.__version__]).encode()).hexdigest()[:20]
        self.folder = _trusted_cache()
        self.stem = f"{self.name}_{key}"
        self.target = self.folder / f"{self.stem}.so"

    def cached(self) -> bool:
        return _problem(self.target) is None

    def build(self, *, again: bool = False) -> None:
        _build(self.name, self.code, (self.cc, *self.flags), self.folder, self.stem, again=again)

    def load(self) -> ca.Function:
        try:
            with SYMBOLIC_LOCK:  # a Function is made: not alongside another thread's
                return ca.external(self.name, str(self.target))
        except RuntimeError as exc:  # e.g. a cache on a noexec mount
            raise CompilationError(
                f"cannot load the compiled {self.name!r} from {str(self.target)!r} ({str(exc).splitlines()[-1]}); "
                "set GYM_LITMUS_CACHE to a folder on a mount that allows executables, or pass jit=False"
            ) from exc

    def build_and_load(self) -> ca.Function:
        """Load the cached library, compiling it first if needed, or again if it does not load."""
        if not self.cached():
            self.build()
            return self.load()  # freshly compiled: a failure is the mount's or the compiler's, not the file's
        try:
            return self.load()
        except CompilationError as exc:
            _log.warning(
                "the cached %s matches its record but does not load (%s): compiling it again", self.target, exc
            )
            self.build(again=True)
            return self.load()


# --- the compile queue: one daemon thread per process, stopped at exit ---


class _CompileQueue:
    """Compiles run one at a time in a daemon thread, so that interpreter exit does not wait for them.

    (A ``ThreadPoolExecutor``'s workers are joined at exit, queue and all: 30 s after a
    SIGTERM.) :meth:`stop` cancels what is queued and kills the running compiler.
    """

    def __init__(self) -> None:
        self.pid = os.getpid()
        self._queue: queue.SimpleQueue[tuple[Future[ca.Function], Callable[[], ca.Function]] | None] = (
            queue.SimpleQueue()
        )
        self._stopped = threading.Event()
        self._lock = threading.Lock()
        # weak: only the exit's wait reads it, and a finished future must die where its owner drops it
        self._submitted: weakref.WeakSet[Future[Any]] = weakref.WeakSet()
        self._thread = threading.Thread(target=self._work, name="gym-litmus-compile", daemon=True)
        self._thread.start()

    def submit(self, run: Callable[..., _T], *args: object) -> Future[_T]:
        future: Future[_T] = Future()
        with self._lock:
            self._submitted.add(future)
        self._queue.put((future, lambda: run(*args)))  # type: ignore[arg-type]
        if self._stopped.is_set():
            future.cancel()
        return future

    def _work(self) -> None:
        while not self._stopped.is_set():
            item = self._queue.get()
            if item is None or self._stopped.is_set():
                break
            future, run = item
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(run())
                except BaseException as exc:  # noqa: B036  (the future carries it to whoever waits)
                    future.set_exception(exc)
            # The last reference to a loaded library may be this thread's (its closed loop is
            # gone): its CasADi Function is then destroyed here, which must not overlap
            # another thread's symbolic work (CasADi's registries are not thread-safe).
            with SYMBOLIC_LOCK:
                del item, future, run
        self._cancel_queued()  # stopped: whatever is left is cancelled

    def _cancel_queued(self) -> None:
        with contextlib.suppress(queue.Empty):
            while True:
                item = self._queue.get_nowait()
                if item is not None:
                    item[0].cancel()

    def unfinished(self) -> list[Future[Any]]:
        """The compiles submitted and not done yet (queued or running)."""
        with self._lock:
            return [f for f in self._submitted if not f.done()]

    def stop(self) -> None:
        self._stopped.set()
        _kill_running()
        self._cancel_queued()
        self._queue.put(None)  # after the cancelling: it wakes an idle worker, which then ends


_COMPILES: _CompileQueue | None = None
_COMPILES_LOCK = threading.Lock()

#: The compiler supervisors running now (see :func:`_run_compiler`).
_RUNNING: set[subprocess.Popen[str]] = set()
_RUNNING_LOCK = threading.Lock()
#: Set at interpreter exit: no compiler starts after it (see :func:`_finish_then_stop`).
_EXITING = threading.Event()


def _compiles() -> _CompileQueue:
    """This process's compile queue (a forked pool worker makes its own: the parent's thread is not in it)."""
    global _COMPILES
    with _COMPILES_LOCK:
        if _COMPILES is None or _COMPILES.pid != os.getpid():
            _COMPILES = _CompileQueue()
        return _COMPILES


def _kill_running() -> None:
    with _RUNNING_LOCK:
        running = list(_RUNNING)
    for proc in running:
        with contextlib.suppress(OSError):
            proc.terminate()  # the supervisor kills the compiler's process group, then exits


#: Seconds a normal exit waits for this process's unfinished and put-off compiles, so that
#: the next run finds their C code in the cache (0, the default: do not wait). An opt-in
#: for a short job run again and again: one shorter than its compiles stops them at every
#: exit and never runs its C code (it runs on CasADi's virtual machine, same results).
EXIT_WAIT_VARIABLE = "GYM_LITMUS_EXIT_COMPILE_WAIT"
#: The wait's default, seconds: none, so that a script does not wait for C code it will not run.
DEFAULT_EXIT_WAIT = 0.0
#: The wait the exit's message suggests, seconds.
SUGGESTED_EXIT_WAIT = 60
#: This process's default wait, as :func:`wait_at_exit` set it (the ``gym-litmus`` command).
_EXIT_DEFAULT = [DEFAULT_EXIT_WAIT]


def wait_at_exit(seconds: float) -> None:
    """Make a normal exit of this process wait up to ``seconds`` for its compiles, unless the variable says otherwise.

    For a job that is run again and again and whose next run should find its C code
    (the ``gym-litmus`` command's main job); ``GYM_LITMUS_EXIT_COMPILE_WAIT`` still wins.
    Worker processes keep the default (no wait).

    Raises:
        InvalidArgumentError: ``seconds`` is not a finite number >= 0.
    """
    if (
        isinstance(seconds, bool)
        or not isinstance(seconds, (int, float))
        or not (math.isfinite(seconds) and seconds >= 0)
    ):
        raise InvalidArgumentError(f"seconds must be a finite number >= 0, got {seconds!r}")
    _EXIT_DEFAULT[0] = float(seconds)


def _exit_wait() -> float:
    default = _EXIT_DEFAULT[0]
    raw = os.environ.get(EXIT_WAIT_VARIABLE, "")
    try:
        value = float(raw) if raw.strip() else default
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):  # at exit an error would help no one: say it, wait the default
        print(
            f"gym_litmus: {EXIT_WAIT_VARIABLE}={raw!r} is not a number of seconds >= 0; using the default "
            f"({default:g} s)",
            file=sys.stderr,
        )
        return default
    return value


def _finish_then_stop() -> None:
    """At exit: stop this process's compiles, after waiting for them where :func:`_exit_wait` asks.

    By default nothing waits: queued and put-off compiles are dropped, the running one is
    killed, and one line on stderr says how many were left (from the main process only:
    a pool worker's compiles end with its pool). With a wait, the put-off compiles start
    and the exit waits at most that long, announced; an exit on an uncaught exception
    (Ctrl-C included) does not wait, and Ctrl-C during the wait ends it.
    """
    with _LATER_LOCK:
        put_off = len(_LATER) if _LATER_PID[0] == os.getpid() else 0
    wait, waited = 0.0, False
    try:
        wait = _exit_wait()
        if wait <= 0 or getattr(sys, "last_type", None):
            return
        waited = True
        start_later_compiles()
        put_off = 0
        compiles = _COMPILES
        if compiles is None or compiles.pid != os.getpid():
            return
        unfinished = compiles.unfinished()
        if unfinished:
            print(
                f"gym_litmus: finishing {counted(len(unfinished), 'C compile')} for the next run (at most "
                f"{wait:.0f} s; Ctrl-C skips them, {EXIT_WAIT_VARIABLE}=0 turns this wait off)",
                file=sys.stderr,
                flush=True,
            )
            futures_wait(unfinished, timeout=wait)
    except KeyboardInterrupt:
        pass
    finally:
        with _RUNNING_LOCK:
            _EXITING.set()  # no compiler starts after this: one would outlive the wait for it
        left = stop_compiles() + put_off
        if left and _main_process():
            what = counted(left, "unfinished C compile")
            if waited:
                told = f"stopped {what} after the wait (a later run compiles again what it needs)"
            elif wait > 0:
                told = f"exited on an error without waiting for {what} (a later run compiles again what it needs)"
            else:
                told = (
                    f"exited without waiting for {what} (a later run compiles again what it needs; "
                    f"{EXIT_WAIT_VARIABLE}={SUGGESTED_EXIT_WAIT} makes an exit wait up to {SUGGESTED_EXIT_WAIT} s, "
                    "so that the next run finds the C code)"
                )
            print(f"gym_litmus: {told}", file=sys.stderr, flush=True)


def _main_process() -> bool:
    """Whether this is not a worker process of ``multiprocessing`` (whose compiles end with its pool)."""
    import multiprocessing

    return multiprocessing.parent_process() is None


atexit.register(_finish_then_stop)

#: Runs the compiler (argv[2:]) in a process group of its own and waits for it. Started by
#: the process argv[1]: when that one dies (Linux: PR_SET_PDEATHSIG) or SIGTERM arrives,
#: the whole group (cc, cc1, as, ld) is killed. SIGINT is ignored: Ctrl-C ends the check,
#: whose exit then stops this; a caught Ctrl-C (a notebook) leaves the compile running.
_SUPERVISOR = r"""
import ctypes, os, signal, subprocess, sys
parent = int(sys.argv[1])
child = None
def stop(*_):
    if child is not None:
        try:
            os.killpg(child.pid, signal.SIGKILL)
        except OSError:
            pass
    os._exit(128 + signal.SIGTERM)
signal.signal(signal.SIGTERM, stop)
signal.signal(signal.SIGINT, signal.SIG_IGN)
if sys.platform.startswith("linux"):
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass
if os.getppid() != parent:
    stop()
# SIGTERM waits until child is set: arriving inside Popen, it would leave the compiler running
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
child = subprocess.Popen(
    sys.argv[2:],
    start_new_session=True,
    preexec_fn=lambda: signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM}),
)
signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
sys.exit(child.wait())
"""


def _run_compiler(argv: list[str]) -> subprocess.CompletedProcess[str]:
    """``argv`` run to its end under the supervisor; killed with this process or by :func:`stop_compiles`.

    Raises:
        OSError: The supervisor or the compiler cannot start.
    """
    if os.name != "posix":  # no process groups to kill: a plain child
        return subprocess.run(argv, capture_output=True, text=True)
    cmd = [sys.executable, "-I", "-S", "-c", _SUPERVISOR, str(os.getpid()), *argv]
    with _RUNNING_LOCK:  # started and listed at once: the exit's kill sees every supervisor that runs
        if _EXITING.is_set():
            raise CompilationError("the C compiler was not started (the interpreter is exiting)")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _RUNNING.add(proc)
    try:
        out, err = proc.communicate()
    finally:
        with _RUNNING_LOCK:
            _RUNNING.discard(proc)
    if proc.returncode == 128 + signal.SIGTERM and not err:
        raise CompilationError("the C compiler was stopped (the check is ending)")
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


# --- which cache may be used ---

#: Private caches made by this process for configured caches that are not trusted, and why.
_PRIVATE: dict[str, Path] = {}
_PRIVATE_LOCK = threading.Lock()


def _trusted_cache() -> Path:
    """The configured cache if no one else can write to it (created ``0700`` if missing), else a private one.

    Raises:
        CompilationError: Not even a private temporary folder can be made.
    """
    folder = cache_dir()
    problem = _folder_problem(folder)
    if problem is None:
        return folder
    with _PRIVATE_LOCK:
        key = f"{os.getpid()}:{folder}"
        private = _PRIVATE.get(key)
        if private is None:
            try:
                private = Path(tempfile.mkdtemp(prefix="gym_litmus-cache-"))  # 0700, ours
            except OSError as exc:
                raise CompilationError(
                    f"the compile cache {str(folder)!r} is not used ({problem}), and no private one can be made "
                    f"({exc}); pass jit=False"
                ) from exc
            _PRIVATE[key] = private
            atexit.register(_remove_private, private, os.getpid())
            warnings.warn(
                f"the compile cache {str(folder)!r} is not used: {problem}. Loading a library from it would run "
                f"code that others could have planted. Compiling into the private cache {str(private)!r} for this "
                f"process instead (removed at exit). Fix: chmod go-w (and chown) the folder, set GYM_LITMUS_CACHE "
                f"to a folder of your own, or, for a cache shared with a group you trust, set "
                f"{SHARED_CACHE_VARIABLE}=1",
                LitmusWarning,
                stacklevel=4,
            )
        return private


def _remove_private(private: Path, pid: int) -> None:
    if os.getpid() == pid:  # not from a forked worker that inherited the handler
        shutil.rmtree(private, ignore_errors=True)


def _shared() -> bool:
    return os.environ.get(SHARED_CACHE_VARIABLE, "").strip().lower() in ("1", "true", "yes")


def _owner_name(uid: int) -> str:
    try:
        import pwd

        return f"{pwd.getpwuid(uid).pw_name} (uid {uid})"
    except (ImportError, KeyError):
        return f"uid {uid}"


def _folder_problem(folder: Path) -> str | None:
    """Why ``folder`` must not be used as a cache (creating it ``0700`` if missing), or ``None``."""
    if not hasattr(os, "geteuid"):  # no POSIX owners (Windows): the user's profile protects the default
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return f"it cannot be created ({exc})"
        return None
    try:
        _make_private_dirs(folder)
        real = Path(os.path.realpath(folder))
        st = os.stat(real)
    except OSError as exc:
        return f"it cannot be created or read ({exc})"
    me, shared = os.geteuid(), _shared()
    if not stat.S_ISDIR(st.st_mode):
        return "it is not a folder"
    if st.st_uid != me and not shared:
        return f"it is owned by {_owner_name(st.st_uid)}, not by the current user ({_owner_name(me)})"
    if st.st_mode & stat.S_IWOTH:
        return f"it is writable by every user (mode {stat.S_IMODE(st.st_mode):o})"
    if st.st_mode & stat.S_IWGRP and not shared:
        return f"it is writable by its group (mode {stat.S_IMODE(st.st_mode):o})"
    for parent in real.parents:  # one who may rename a folder above can swap the cache for their own
        try:
            pst = os.stat(parent)
        except OSError as exc:
            return f"{str(parent)!r} cannot be read ({exc})"
        if pst.st_uid not in (me, 0) and not shared:
            return f"the folder above it, {str(parent)!r}, is owned by {_owner_name(pst.st_uid)}"
        writable = pst.st_mode & (stat.S_IWOTH | (0 if shared else stat.S_IWGRP))
        if writable and not pst.st_mode & stat.S_ISVTX:
            return f"the folder above it, {str(parent)!r}, is writable by others and not sticky"
    return None


def _make_private_dirs(folder: Path) -> None:
    """Create ``folder`` and the missing folders above it with mode ``0700`` (whatever the umask)."""
    missing = []
    for path in (folder, *folder.parents):
        if path.exists():
            break
        missing.append(path)
    for path in reversed(missing):
        with contextlib.suppress(FileExistsError):  # another process made it meanwhile
            path.mkdir(mode=0o700)


def _file_problem(path: Path, st: os.stat_result) -> str | None:
    """Why the cached file ``path`` (its ``lstat``) must not be trusted, or ``None``."""
    if not stat.S_ISREG(st.st_mode):
        return "it is not a regular file (a symlink or other)"
    if not hasattr(os, "geteuid"):
        return None
    shared = _shared()
    if st.st_uid != os.geteuid() and not shared:
        return f"it is owned by {_owner_name(st.st_uid)}, not by the current user"
    if st.st_mode & (stat.S_IWOTH | (0 if shared else stat.S_IWGRP)):
        return f"it is writable by others (mode {stat.S_IMODE(st.st_mode):o})"
    return None


# --- the probe of jit=None ---

_PROBED: dict[tuple[int, str, str], bool] = {}
_PROBE_LOCK = threading.Lock()


def _probe_works() -> bool:
    """Whether a tiny function compiles and loads here (cached per process, compiler and cache)."""
    key = (os.getpid(), compiler() or "", str(cache_dir()))
    with _PROBE_LOCK:
        if key not in _PROBED:
            x = ca.SX.sym("x")
            try:
                probe = compile_function(ca.Function("gym_litmus_probe", [x], [2 * x + 1]))
                ok = float(probe(1.0)) == 3.0
                reason = "" if ok else "the compiled probe computes a wrong value"
            except CompilationError as exc:
                ok, reason = False, str(exc)
            if not ok:
                warnings.warn(
                    f"compiled C is not available ({reason}); running on CasADi's virtual machine (same results, "
                    "about 3-4x slower). Pass jit=False to silence this, or jit=True to make it an error.",
                    LitmusWarning,
                    stacklevel=3,
                )
            _PROBED[key] = ok
        return _PROBED[key]


def _record(lib: Path) -> Path:
    """The record (size and SHA-256) of the cached library ``lib``."""
    return lib.with_suffix(".json")


def _sha256(path: Path) -> str:
    """SHA-256 of the file at ``path``, in hex."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _problem(lib: Path) -> str | None:
    """Why the cached library ``lib`` must not be loaded, or ``None`` if it matches its record.

    Raises:
        CompilationError: The library or its record exists but cannot be read.
    """
    try:
        lib_stat = os.lstat(lib)
    except FileNotFoundError:
        return "not compiled yet"
    except OSError as exc:
        raise CompilationError(
            f"cannot read the compiled library {str(lib)!r} ({exc}); set GYM_LITMUS_CACHE elsewhere or pass jit=False"
        ) from exc
    size = lib_stat.st_size
    record = _record(lib)
    untrusted = _file_problem(lib, lib_stat)
    if untrusted is not None:
        return f"the library is not trusted: {untrusted}"
    try:
        untrusted = _file_problem(record, os.lstat(record))
        if untrusted is not None:
            return f"its record {record.name} is not trusted: {untrusted}"
        saved = json.loads(record.read_text())
        want_size, want_sha = int(saved["size"]), str(saved["sha256"])
    except FileNotFoundError:
        return f"no record {record.name} of its size and hash (written by an older gym_litmus, or a compile died)"
    except (ValueError, TypeError, KeyError) as exc:  # JSONDecodeError is a ValueError
        return f"its record {record.name} is unreadable ({exc!r})"
    except OSError as exc:
        raise CompilationError(
            f"cannot read {str(record)!r} ({exc}); set GYM_LITMUS_CACHE elsewhere or pass jit=False"
        ) from exc
    if size != want_size:  # checked first: a truncated file is the usual damage, and it is free to see
        return f"{size} bytes instead of {want_size} (truncated or overwritten)"
    try:
        sha = _sha256(lib)
    except OSError as exc:
        raise CompilationError(
            f"cannot read the compiled library {str(lib)!r} ({exc}); set GYM_LITMUS_CACHE elsewhere or pass jit=False"
        ) from exc
    if sha != want_sha:
        return "its SHA-256 does not match its record (the file was changed)"
    return None


@contextlib.contextmanager
def _lock(path: Path, *, wait: bool) -> Iterator[bool]:
    """Hold an exclusive ``flock`` on ``path`` (created if missing) for the ``with`` block.

    Closing the file releases the lock, so a process that dies never leaves it held.

    Args:
        path: The lock file.
        wait: Block until the lock is free; otherwise give up at once if it is held.

    Yields:
        Whether the lock is held: ``False`` without ``fcntl``, where the file system has no
        locks, or (``wait=False``) where another process holds it.
    """
    if fcntl is None:
        yield False
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        yield _flock(fcntl, fd, path, wait)  # the module passed: typed as present
    finally:
        # Unlocked before closing: a process forked meanwhile (a pool worker) holds a copy
        # of the descriptor, and a flock lasts until every copy is closed.
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _flock(locks: ModuleType, fd: int, path: Path, wait: bool) -> bool:
    """Take the exclusive ``flock`` on ``fd`` (the open lock file ``path``) with ``locks`` (fcntl); if it was taken."""
    try:
        locks.flock(fd, locks.LOCK_EX | locks.LOCK_NB)
        return True
    except BlockingIOError:
        if not wait:
            return False
    except OSError as exc:  # e.g. an NFS mount without locks: no worse than before locks existed
        if wait:
            _log.warning("cannot lock %s (%s): compiling without a lock", path, exc)
        return False
    _log.info("waiting for another process that is compiling the same code (lock %s)", path)
    try:
        locks.flock(fd, locks.LOCK_EX)
    except OSError as exc:
        _log.warning("cannot lock %s (%s): compiling without a lock", path, exc)
        return False
    return True


def _build(name: str, code: str, command: tuple[str, ...], folder: Path, stem: str, *, again: bool = False) -> None:
    """Compile ``code`` (of ``name``) into ``folder/<stem>.so`` with its record, unless another process just did.

    With ``again``, compile even if the cached library matches its record (it did not load).

    Raises:
        CompilationError: The compiler failed or cannot run, or the cache cannot be written.
    """
    target = folder / f"{stem}.so"
    try:
        _make_private_dirs(folder)
        with _lock(folder / f"{stem}.lock", wait=True) as locked:
            problem = _problem(target)  # again under the lock: the holder we waited for compiled it
            if problem is None and not again:
                return
            if problem is None:
                problem = "it does not load"
            if target.exists():
                _log.warning("the cached %s is not loaded (%s): compiling it again", target, problem)
            # the generated code's size (the Function's own n_instructions counts its outer MX calls only)
            _log.info("compiling %s to C (%d lines), once: cached in %s", name, code.count("\n"), folder)
            # the log reaches only those who configured logging; a watcher of progress bars is told too
            announce(f"gym_litmus: compiling {name} to C, once (a few seconds); cached in {folder}")
            if locked:
                _sweep(folder, stem)
                build = folder / f"{_BUILD}{stem}"
                shutil.rmtree(build, ignore_errors=True)  # we hold its lock, so its owner died mid-compile
                build.mkdir(mode=0o700)
            else:  # no lock: a private folder, as another process may be compiling the same key
                build = Path(tempfile.mkdtemp(dir=folder, prefix=f"{_BUILD}{stem}-"))
            started = time.perf_counter()
            try:
                _compile(code, command, name, build, target)
            finally:
                shutil.rmtree(build, ignore_errors=True)
            seconds = time.perf_counter() - started
            _log.info("compiled %s to C in %.1f s", name, seconds)
            announce(f"gym_litmus: compiled {name} to C in {seconds:.1f} s")
    except OSError as exc:
        raise CompilationError(
            f"cannot build in the compile cache {str(folder)!r} ({exc}); set GYM_LITMUS_CACHE or pass jit=False"
        ) from exc


def _compile(code: str, command: tuple[str, ...], name: str, build: Path, target: Path) -> None:
    """Compile ``code`` in the folder ``build`` with ``command`` (compiler and flags), then move the library into place.

    Raises:
        CompilationError: The compiler failed or cannot run.
        OSError: A file cannot be written.
    """
    src, lib, record = build / f"{name}.c", build / f"{name}.so", build / "record.json"
    src.write_text(code)
    cc = command[0]
    try:
        run = _run_compiler([*command, str(src), "-o", str(lib), "-lm"])
    except OSError as exc:
        raise CompilationError(
            f"cannot run the C compiler {cc!r} ({exc}); set CC to a C compiler or pass jit=False"
        ) from exc
    if run.returncode != 0:
        raise CompilationError(
            f"{cc} failed on the code of {name!r} for {str(target)!r} ({run.returncode}): {run.stderr[-2000:]}; "
            "set CC to another C compiler or pass jit=False"
        )
    # No group or other write bits, whatever the umask: the next load checks them.
    os.chmod(lib, 0o700)
    record.write_text(json.dumps({"size": lib.stat().st_size, "sha256": _sha256(lib)}))
    os.chmod(record, 0o600)
    # Atomic replacements: a reader sees a whole file or none. Between the two it may see
    # the new library with the old record; it then waits for our lock and checks again.
    os.replace(lib, target)
    os.replace(record, _record(target))


def _sweep(folder: Path, own: str) -> None:
    """Remove the build folders in ``folder`` left by dead compiles (their key's lock is free).

    Best effort: a folder that cannot be removed now is left for a later compile.

    Args:
        folder: The cache.
        own: The stem of the key being compiled, whose lock the caller holds.
    """
    try:
        builds = [p for p in folder.iterdir() if p.name.startswith(_BUILD) and p.is_dir()]
    except OSError:
        return
    for build in builds:
        # A lockless compile's private folder is build-<stem>-<random>; names and keys have no "-".
        stem = build.name[len(_BUILD) :].split("-")[0]
        if stem == own:
            continue
        try:
            with _lock(folder / f"{stem}.lock", wait=False) as free:
                if free:
                    _log.info("removing %s, left by a compile that did not finish", build)
                    shutil.rmtree(build, ignore_errors=True)
        except OSError as exc:
            _log.debug("cannot check %s (%s)", build, exc)
