"""Compile CasADi functions to C once per machine, and load them from a disk cache after that.

The SQP's QP data (Hessian, gradients, Jacobians and the Riccati fast path of
:mod:`gym_litmus.riccati`) is a long straight-line SX program; CasADi's virtual machine
runs it about 4x slower than the same program compiled by a C compiler. We generate its
C code, hash it, and compile it with the system's C compiler (``$CC``, else ``cc``) into
``$GYM_LITMUS_CACHE`` (default ``~/.cache/gym_litmus``), so that pool workers and later
runs load the shared library instead of compiling again.

Whether code was compiled is the caller's choice (``jit=True/False``) or, with
``jit=None``, whether a C compiler is on the ``PATH``; reports record which ran.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

from gym_litmus.errors import CompilationError, InvalidArgumentError

__all__ = ["cache_dir", "compile_function", "compiler", "resolve_jit"]

_log = logging.getLogger(__name__)

#: Optimisation flags: -O1 compiles in a few seconds and runs within ~10 % of -O2 on this code.
FLAGS = ("-O1", "-shared", "-fPIC")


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

    Raises:
        CompilationError: No C compiler was found, it failed (its output is included), the
            cache cannot be written, or the compiled library cannot be loaded.
    """
    cc = compiler()
    if cc is None:
        raise CompilationError(f"no C compiler found (CC={os.environ.get('CC', 'cc')!r}); pass jit=False")
    name = fn.name()
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    gen.add(fn)
    code = gen.dump()
    key = hashlib.sha256("\0".join([code, cc, *FLAGS, ca.__version__]).encode()).hexdigest()[:20]
    folder = cache_dir()
    target = folder / f"{name}_{key}.so"
    if not target.exists():
        _log.info("compiling %s to C (%d instructions), once: cached in %s", name, fn.n_instructions(), folder)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=folder, prefix="build-") as tmp:
                src, lib = Path(tmp) / f"{name}.c", Path(tmp) / f"{name}.so"
                src.write_text(code)
                run = subprocess.run([cc, *FLAGS, str(src), "-o", str(lib), "-lm"], capture_output=True, text=True)
                if run.returncode != 0:
                    raise CompilationError(
                        f"{cc} failed on the code of {name!r} ({run.returncode}): {run.stderr[-2000:]}"
                    )
                os.replace(lib, target)  # atomic: a concurrent worker sees the whole file or none
        except OSError as exc:
            raise CompilationError(
                f"cannot build in the compile cache {str(folder)!r} ({exc}); set GYM_LITMUS_CACHE or pass jit=False"
            ) from exc
    try:
        return ca.external(name, str(target))
    except RuntimeError as exc:  # e.g. a cache on a noexec mount, or a damaged file
        raise CompilationError(
            f"cannot load the compiled {name!r} from {str(target)!r} ({str(exc).splitlines()[-1]}); "
            "delete the file, set GYM_LITMUS_CACHE elsewhere, or pass jit=False"
        ) from exc
