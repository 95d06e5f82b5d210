"""Call a CasADi Function on numpy vectors without converting them: CasADi's buffer interface.

A plain ``Function.__call__`` from Python converts each numpy argument to a ``DM`` and
each result back, about 0.1 ms for a call whose arithmetic takes microseconds. The
buffer interface evaluates in place on arrays registered once, so per-step callers (the
MPC, the envs' stage cost, a model step) pay only for the arithmetic.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from gym_litmus.errors import InvalidArgumentError
from gym_litmus.type_aliases import Array

__all__ = ["NumpyCall"]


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
        self._buffer, self._evaluate = fn.buffer()
        for i, a in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buffer.set_res(i, memoryview(r))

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
