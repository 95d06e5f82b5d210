"""Call a CasADi Function on numpy vectors without converting them: CasADi's buffer interface.

A plain ``Function.__call__`` from Python converts each numpy argument to a ``DM`` and
each result back, about 0.1 ms for a call whose arithmetic takes microseconds. The
buffer interface evaluates in place on arrays registered once, so per-step callers (the
MPC, the envs' stage cost, a model step) pay only for the arithmetic.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import casadi as ca
import numpy as np

from gym_litmus.errors import InvalidArgumentError
from gym_litmus.type_aliases import Array

__all__ = ["NumpyCall", "SwitchingCall", "evaluate_dense"]


def evaluate_dense(fn: ca.Function, args: list[Array]) -> list[Array]:
    """``fn`` on its inputs' nonzeros (column-major), through the buffer interface: one flat array per output.

    For a large call (a mapped function over thousands of samples, a batch of closed-loop
    episodes): a plain call converts each numpy argument to a ``DM`` element by element
    and allocates it afresh, which can cost more than the arithmetic. Buffers are made per
    call, so one function may be evaluated in several threads.

    Raises:
        InvalidArgumentError: Not one argument per input, or one that holds another
            number of values than its input.
    """
    if len(args) != fn.n_in():
        raise InvalidArgumentError(f"{fn.name()} takes {fn.n_in()} inputs, got {len(args)}")
    flat = [np.ascontiguousarray(a, dtype=float).ravel() for a in args]
    for i, a in enumerate(flat):
        if a.size != fn.nnz_in(i):
            raise InvalidArgumentError(f"{fn.name()} input {i} takes {fn.nnz_in(i)} values, got {a.size}")
    res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
    _buffer, evaluate = _bound(fn, flat, res)
    evaluate()
    return res


def _bound(fn: ca.Function, args: list[Array], res: list[Array]) -> tuple[Any, Callable[[], None]]:
    """CasADi's buffer of ``fn`` reading ``args`` and writing ``res`` in place (keep the buffer alive)."""
    buffer, evaluate = fn.buffer()
    for i, a in enumerate(args):
        buffer.set_arg(i, memoryview(a))
    for i, r in enumerate(res):
        buffer.set_res(i, memoryview(r))
    return buffer, evaluate


class NumpyCall:
    """``fn`` evaluated on dense numpy vectors in place; results are fresh 1-D arrays.

    Not thread-safe (one set of buffers per object); pickles as the Function alone.
    """

    def __init__(self, fn: ca.Function) -> None:
        for kind, n, nnz, numel in (
            ("input", fn.n_in(), fn.nnz_in, fn.numel_in),
            ("output", fn.n_out(), fn.nnz_out, fn.numel_out),
        ):
            for i in range(n):
                if nnz(i) != numel(i):
                    raise InvalidArgumentError(f"NumpyCall needs dense {kind}s; {fn.name()} {kind} {i} is sparse")
        self.fn = fn
        self._bind()

    def _bind(self) -> None:
        fn = self.fn
        self._args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._buffer, self._evaluate = _bound(fn, self._args, self._res)

    def __call__(self, *args: Array | float) -> Array | list[Array]:
        """The outputs for ``args`` (each flattened into its input); one array, or a list for several."""
        for buf, a in zip(self._args, args, strict=True):
            buf[:] = np.ravel(a)
        self._evaluate()
        if len(self._res) == 1:
            return self._res[0].copy()
        return [r.copy() for r in self._res]

    def __getstate__(self) -> dict[str, Any]:
        return {"fn": self.fn}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.fn = state["fn"]
        self._bind()


class SwitchingCall:
    """A :class:`NumpyCall` of ``fn`` that switches to ``fn``'s compiled C once it is ready.

    The C code comes from :func:`gym_litmus.control.jit.compile_in_background` and rounds exactly
    as CasADi's virtual machine does, so the switch changes no result, only the speed.
    Mapped versions (:meth:`mapped`) switch with it. Not thread-safe, as NumpyCall.

    Args:
        fn: The function (dense inputs and outputs), or a callable that builds it: with C
            code already compiled, the graph is built only if the C code fails a call.
        compiled: Its compiled version, or ``None`` to stay on the virtual machine.
    """

    #: Mapped calls kept (least recently used dropped first): lanes that end early shrink a batch.
    MAPPED_KEPT = 8

    def __init__(self, fn: ca.Function | Callable[[], ca.Function], compiled: Future[ca.Function] | None) -> None:
        self._fn, self._future = fn, compiled
        self._in_c = False
        if compiled is not None and compiled.done() and not compiled.cancelled() and compiled.exception() is None:
            self._call = NumpyCall(compiled.result())
            self._in_c = True
        else:
            self._call = NumpyCall(self.fn)
        self._mapped: dict[tuple[bool, int, int], SwitchingCall] = {}
        self._vm: NumpyCall | None = None
        self._owner: SwitchingCall = self
        #: Calls the C code could not finish, run again on the virtual machine (mapped ones included).
        self.n_vm_fallbacks = 0

    @property
    def fn(self) -> ca.Function:
        """The function on the virtual machine (built now if it was given as a builder)."""
        if not isinstance(self._fn, ca.Function):
            self._fn = self._fn()
        return self._fn

    @property
    def in_c(self) -> bool:
        """Whether calls now run the compiled C (checked, and switched to, here)."""
        if not self._in_c and self._future is not None and self._future.done():
            if self._future.cancelled():  # stopped (at exit): stay on the virtual machine
                self._future = None
                return False
            self._call = NumpyCall(self._future.result())  # a failed compile raises its CompilationError
            self._in_c = True
        return self._in_c

    @property
    def function(self) -> ca.Function:
        """The function calls run now: the compiled one once :attr:`in_c`, else the virtual machine's."""
        return self._call.fn

    def __call__(self, *args: Array | float) -> Array | list[Array]:
        """:meth:`NumpyCall.__call__` on the current function."""
        if not self.in_c:
            return self._call(*args)
        try:
            return self._call(*args)
        except RuntimeError:
            # A general QP solver that fails inside generated C fails the whole call, whatever
            # its error_on_fail; the virtual machine returns its (flagged) result instead.
            self._owner.n_vm_fallbacks += 1
            if self._vm is None:
                self._vm = NumpyCall(self.fn)
            return self._vm(*args)

    def attach(self, compiled: Future[ca.Function]) -> None:
        """Switch to ``compiled`` once it is ready (for a call made with none: a compile started later)."""
        if self._future is None and not self._in_c:
            self._future = compiled

    def mapped(self, n: int, threads: int = 1) -> SwitchingCall:
        """``n`` lanes of this function in one call (``Function.map``, on ``threads`` threads), kept per size.

        It runs the C code's map once the C code is ready, with the same fallback.
        """
        key = (self.in_c, n, threads)
        call = self._mapped.pop(key, None)
        if call is None:

            def lanes(fn: ca.Function) -> ca.Function:
                return fn.map(n) if threads == 1 else fn.map(n, "thread", threads)

            compiled: Future[ca.Function] | None = None
            if self._in_c:
                compiled = Future()
                compiled.set_result(lanes(self._call.fn))
            call = SwitchingCall(lambda: lanes(self.fn), compiled)
            call._owner = self
        self._mapped[key] = call  # most recently used last
        while len(self._mapped) > self.MAPPED_KEPT:
            del self._mapped[next(iter(self._mapped))]
        return call

    def __getstate__(self) -> dict[str, Any]:
        return {"fn": self.fn}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["fn"], None)  # type: ignore[misc]
