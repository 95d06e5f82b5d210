"""Compile CasADi functions to C once per machine, and load them from a disk cache after that.

The SQP's QP data (Hessian, gradients, Jacobians and the Riccati fast path of
:mod:`gym_litmus.riccati`) is a long straight-line SX program; CasADi's virtual machine
runs it about 4x slower than the same program compiled by a C compiler. We generate its
C code, hash it, and compile it with the system's C compiler (``$CC``, else ``cc``) into
``$GYM_LITMUS_CACHE`` (default ``~/.cache/gym_litmus``), so that pool workers and later
runs load the shared library instead of compiling again.

The cache is safe to share between processes. Each library ``<name>_<key>.so`` has a
record ``<name>_<key>.json`` of its size and SHA-256, checked before every load: a
damaged library (loading a truncated one kills the process with SIGBUS) is compiled
again. Compiling holds the key's lock (``<name>_<key>.lock``, ``flock``; none on
platforms without ``fcntl``), so concurrent first runs compile once and the others load.
The build folder ``build-<name>_<key>`` is per key: one left by a killed compile (its
lock is free) is removed by the next compile.

Whether code was compiled is the caller's choice (``jit=True/False``) or, with
``jit=None``, whether a C compiler is on the ``PATH``; reports record which ran.
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
import logging
import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from types import ModuleType

import casadi as ca

from gym_litmus.errors import CompilationError, InvalidArgumentError
from gym_litmus.progress import announce

__all__ = ["cache_dir", "compile_function", "compile_in_background", "compiler", "resolve_jit"]

_log = logging.getLogger(__name__)

fcntl: ModuleType | None
try:
    import fcntl
except ImportError:  # Windows: no flock, so concurrent first runs may each compile (still correct)
    fcntl = None

#: Prefix of the per-key build folders in the cache.
_BUILD = "build-"

#: Optimisation flags: -O1 compiles in a few seconds and runs within ~10 % of -O2 on this code.
#: ``-ffp-contract=off``: no fused multiply-adds (the default on targets that have them,
#: e.g. aarch64), so the C code rounds exactly as CasADi's virtual machine does and a
#: result does not depend on which of the two ran it (see :func:`compile_in_background`).
FLAGS = ("-O1", "-ffp-contract=off", "-shared", "-fPIC")


def compiler() -> str | None:
    """Path of the C compiler (``$CC`` or ``cc``), or ``None`` if there is none."""
    return shutil.which(os.environ.get("CC", "cc"))


def resolve_jit(jit: bool | None) -> bool:
    """``jit`` as a decision: ``None`` means "if a C compiler is available"."""
    if jit is None:
        return compiler() is not None
    if not isinstance(jit, bool):
        raise InvalidArgumentError(f"jit must be True, False or None (auto), got {jit!r}")
    return jit


def cache_dir() -> Path:
    """Where compiled functions are kept: ``$GYM_LITMUS_CACHE`` or ``~/.cache/gym_litmus``."""
    env = os.environ.get("GYM_LITMUS_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "gym_litmus"


def compile_function(fn: ca.Function) -> ca.Function:
    """``fn`` compiled to C and loaded back (from the cache when the same code was compiled before).

    A cached library is loaded only if it matches its record (size and SHA-256); one that
    does not, or has none, is compiled again with a logged warning.

    Args:
        fn: The function; its name names the files in the cache.

    Returns:
        The compiled function, loaded with ``casadi.external``.

    Raises:
        CompilationError: No C compiler was found, it failed (its output is included), the
            cache cannot be read or written, or the compiled library cannot be loaded.
    """
    job = _Job(fn)
    if not job.cached():
        job.build()
    return job.load()


def compile_in_background(fn: ca.Function) -> Future[ca.Function]:
    """``fn`` compiled to C as :func:`compile_function` does, without waiting for the compiler.

    A library already in the cache is loaded at once (the future is done on return);
    otherwise the compile runs in a background thread of this process (the compiler is a
    subprocess, so it takes the other core while the caller goes on with CasADi's virtual
    machine). The code is generated here, so ``fn`` may be dropped after the call. C code
    compiled with :data:`FLAGS` gives the virtual machine's results bit for bit, so a
    caller may switch to it whenever it is ready.

    Raises:
        CompilationError: At once if there is no C compiler or the cache cannot be read;
            a failing compile raises it from the future's ``result()``.
    """
    job = _Job(fn)
    done: Future[ca.Function]
    if job.cached():
        done = Future()
        done.set_result(job.load())
        return done
    # the caller's progress scope decides whether the compile is announced
    return _background().submit(contextvars.copy_context().run, job.build_and_load)


class _Job:
    """One function's generated code, its key in the cache, and the steps to build and load it."""

    def __init__(self, fn: ca.Function) -> None:
        cc = compiler()
        if cc is None:
            raise CompilationError(f"no C compiler found (CC={os.environ.get('CC', 'cc')!r}); pass jit=False")
        self.name, self.cc = fn.name(), cc
        self.n_instructions = fn.n_instructions()
        gen = ca.CodeGenerator(f"{self.name}.c", {"with_header": False})
        gen.add(fn)
        self.code = gen.dump()
        key = hashlib.sha256("\0".join([self.code, cc, *FLAGS, ca.__version__]).encode()).hexdigest()[:20]
        self.folder = cache_dir()
        self.stem = f"{self.name}_{key}"
        self.target = self.folder / f"{self.stem}.so"

    def cached(self) -> bool:
        return _problem(self.target) is None

    def build(self) -> None:
        _build(self.name, self.n_instructions, self.code, self.cc, self.folder, self.stem)

    def load(self) -> ca.Function:
        from gym_litmus.model import SYMBOLIC_LOCK  # a Function is made: not alongside another thread's

        try:
            with SYMBOLIC_LOCK:
                return ca.external(self.name, str(self.target))
        except RuntimeError as exc:  # e.g. a cache on a noexec mount
            raise CompilationError(
                f"cannot load the compiled {self.name!r} from {str(self.target)!r} ({str(exc).splitlines()[-1]}); "
                "delete the file, set GYM_LITMUS_CACHE elsewhere, or pass jit=False"
            ) from exc

    def build_and_load(self) -> ca.Function:
        if not self.cached():
            self.build()
        return self.load()


# One compile thread per process: a forked pool worker must not inherit the parent's
# executor (its thread does not exist in the child, so nothing submitted would run).
_BACKGROUND: tuple[int, ThreadPoolExecutor] | None = None
_BACKGROUND_LOCK = threading.Lock()


def _background() -> ThreadPoolExecutor:
    global _BACKGROUND
    with _BACKGROUND_LOCK:
        if _BACKGROUND is None or _BACKGROUND[0] != os.getpid():
            _BACKGROUND = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="gym-litmus-compile"))
        return _BACKGROUND[1]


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
        size = lib.stat().st_size
    except FileNotFoundError:
        return "not compiled yet"
    except OSError as exc:
        raise CompilationError(
            f"cannot read the compiled library {str(lib)!r} ({exc}); set GYM_LITMUS_CACHE elsewhere or pass jit=False"
        ) from exc
    record = _record(lib)
    try:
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
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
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


def _build(name: str, n_instructions: int, code: str, cc: str, folder: Path, stem: str) -> None:
    """Compile ``code`` (of ``name``) into ``folder/<stem>.so`` with its record, unless another process just did.

    Raises:
        CompilationError: The compiler failed or cannot run, or the cache cannot be written.
    """
    target = folder / f"{stem}.so"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with _lock(folder / f"{stem}.lock", wait=True) as locked:
            problem = _problem(target)  # again under the lock: the holder we waited for compiled it
            if problem is None:
                return
            if target.exists():
                _log.warning("the cached %s is not loaded (%s): compiling it again", target, problem)
            _log.info("compiling %s to C (%d instructions), once: cached in %s", name, n_instructions, folder)
            # the log reaches only those who configured logging; a watcher of progress bars is told too
            announce(f"gym_litmus: compiling {name} to C, once (a few seconds); cached in {folder}")
            if locked:
                _sweep(folder, stem)
                build = folder / f"{_BUILD}{stem}"
                shutil.rmtree(build, ignore_errors=True)  # we hold its lock, so its owner died mid-compile
                build.mkdir()
            else:  # no lock: a private folder, as another process may be compiling the same key
                build = Path(tempfile.mkdtemp(dir=folder, prefix=f"{_BUILD}{stem}-"))
            try:
                _compile(code, cc, name, build, target)
            finally:
                shutil.rmtree(build, ignore_errors=True)
    except OSError as exc:
        raise CompilationError(
            f"cannot build in the compile cache {str(folder)!r} ({exc}); set GYM_LITMUS_CACHE or pass jit=False"
        ) from exc


def _compile(code: str, cc: str, name: str, build: Path, target: Path) -> None:
    """Compile ``code`` in the folder ``build``, then move the library and its record into place.

    Raises:
        CompilationError: The compiler failed or cannot run.
        OSError: A file cannot be written.
    """
    src, lib, record = build / f"{name}.c", build / f"{name}.so", build / "record.json"
    src.write_text(code)
    try:
        run = subprocess.run([cc, *FLAGS, str(src), "-o", str(lib), "-lm"], capture_output=True, text=True)
    except OSError as exc:
        raise CompilationError(
            f"cannot run the C compiler {cc!r} ({exc}); set CC to a C compiler or pass jit=False"
        ) from exc
    if run.returncode != 0:
        raise CompilationError(
            f"{cc} failed on the code of {name!r} for {str(target)!r} ({run.returncode}): {run.stderr[-2000:]}; "
            "set CC to another C compiler or pass jit=False"
        )
    record.write_text(json.dumps({"size": lib.stat().st_size, "sha256": _sha256(lib)}))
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
