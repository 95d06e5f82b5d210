"""Processes a check starts, and the signals that stop it.

A gate runs inside job schedulers that send SIGTERM and sometimes SIGKILL. The pools a
check makes for itself must not outlive it (:func:`own_pool`), and SIGTERM must end a
check as cleanly as Ctrl-C does (:func:`sigterm_as_interrupt`).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Executor, ProcessPoolExecutor

from gym_litmus.errors import Terminated

__all__ = ["executor_workers", "own_pool", "sigterm_as_interrupt"]


def _die_with_parent(parent: int) -> None:
    """Pool-worker initializer: end this worker when the process that made the pool dies.

    A SIGKILL of the parent runs no cleanup, so the worker must notice by itself: on
    Linux the kernel sends it SIGKILL (``PR_SET_PDEATHSIG``); elsewhere, and as a
    backstop, a daemon thread sees the parent pid change within half a second.
    """
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a forked worker inherits check()'s SIGTERM handler
    # Ctrl-C reaches the whole process group: the parent handles it and stops the pool,
    # instead of each worker dying on its own and the parent seeing a broken pool.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    if os.getppid() != parent:  # died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="gym-litmus-parent-watch", daemon=True).start()


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Close a pool we made, stopping the speculative batch still running after convergence.

    Left to finish, it would compete for the cores with the rest of the check (the RDC
    took 4 s instead of 0.2 s after the CSTR's stepwise loops) and with whatever runs next.
    """
    if hasattr(pool, "terminate_workers"):  # Python >= 3.14
        pool.terminate_workers()
        return
    workers = list((getattr(pool, "_processes", None) or {}).values())  # no public handle before 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for process in workers:
        process.terminate()
    for process in workers:
        process.join()


@contextlib.contextmanager
def own_pool(executor: Executor | None, n_workers: int) -> Iterator[Executor | None]:
    """The given executor, or a process pool of our own for one phase (stopped after it)."""
    if executor is not None or n_workers <= 1:
        yield executor
        return
    pool = ProcessPoolExecutor(n_workers, initializer=_die_with_parent, initargs=(os.getpid(),))
    try:
        yield pool
    finally:
        _stop_pool(pool)


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While a check runs in the main thread, SIGTERM (a scheduler's stop) ends it as Ctrl-C does.

    Only the default handler is replaced: a handler the caller installed is theirs.
    """
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) not in (
        signal.SIG_DFL,
        None,
    ):
        yield
        return

    def handler(signum: int, frame: object) -> None:
        raise Terminated(f"signal {signum} (SIGTERM)")

    signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def executor_workers(executor: Executor | None) -> int:
    """How many workers ``executor`` has (process/thread pools, Dask), 4 when it does not say."""
    if executor is None:
        return 1
    n = getattr(executor, "_max_workers", None)
    if isinstance(n, int) and n >= 1:
        return n
    client = getattr(executor, "_client", None)  # distributed.ClientExecutor
    if client is not None:
        threads = client.nthreads()
        if threads:
            return int(sum(threads.values()))
    return 4
