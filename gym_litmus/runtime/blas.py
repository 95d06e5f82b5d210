"""Limit the threads of numpy's OpenBLAS for a block of code (best effort, speed only).

OpenBLAS splits even a 16k x 21 QR over every core; on two cores that runs the RDC's
block QRs about 2x *slower* than one thread, and it keeps a spinning helper thread
that competes with our own threads. :func:`blas_threads` sets the count through
OpenBLAS's own ``openblas_set_num_threads`` (found by symbol in the library numpy
loaded) and restores it afterwards. Where numpy uses another BLAS, or on a platform
without ``/proc/self/maps``, it does nothing: results do not depend on it.
"""

from __future__ import annotations

import contextlib
import ctypes
import re
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["blas_threads"]

_PREFIXES = ("scipy_openblas_", "openblas_")
_SUFFIXES = ("64_", "")
_LOCK = threading.Lock()
_FOUND: list[tuple[Any, Any] | None] = []  # the (get, set) ctypes functions, once looked up


def _numpy_openblas() -> tuple[Any, Any] | None:
    """(get, set) of the thread count of the OpenBLAS that numpy loaded, or None."""
    import numpy  # noqa: F401  (make sure numpy's BLAS is loaded)

    try:
        with open("/proc/self/maps") as fh:
            paths = sorted(set(re.findall(r"(/\S*openblas\S*\.so\S*)", fh.read())))
    except OSError:
        return None
    for path in sorted(paths, key=lambda p: "numpy" not in p):  # numpy's own copy first
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for prefix in _PREFIXES:
            for suffix in _SUFFIXES:
                get = getattr(lib, f"{prefix}get_num_threads{suffix}", None)
                put = getattr(lib, f"{prefix}set_num_threads{suffix}", None)
                if get is not None and put is not None:
                    get.restype, put.argtypes = ctypes.c_int, [ctypes.c_int]
                    return get, put
    return None


@contextlib.contextmanager
def blas_threads(n: int) -> Iterator[bool]:
    """Run the block with numpy's OpenBLAS on ``n`` threads; yields whether that was possible."""
    with _LOCK:
        if not _FOUND:
            _FOUND.append(_numpy_openblas())
        funcs = _FOUND[0]
    if funcs is None:
        yield False
        return
    get, put = funcs
    before = int(get())
    put(n)
    try:
        yield True
    finally:
        put(before)
