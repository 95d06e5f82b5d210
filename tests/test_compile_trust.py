"""Who can plant code in the compile cache, and whether a compile outlives the check.

A library loaded from the cache runs its constructor in our process. These tests plant one
whose constructor leaves a marker file, in caches that others could write to, and check
that it is never loaded; then they stop a process in the middle of a compile and check
that no compiler is left running. Each runs in a child process: a planted library that
*were* loaded would run inside it, not inside pytest.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import gym_litmus
from gym_litmus.control.jit import compile_function, compiler

pytestmark = [
    pytest.mark.skipif(compiler() is None, reason="no C compiler"),
    pytest.mark.skipif(os.name != "posix", reason="POSIX owners and modes"),
]

_PACKAGE = repr(str(Path(gym_litmus.__file__).parent))

#: Compiles ``sin(x) * x`` named argv[1] and prints its value at 2 and any warnings, as JSON.
#: The package is a bare stand-in: its ``__init__`` (pandas, scipy) would cost 1.6 s a child.
_CHILD = f"""
import json, sys, types, warnings
sys.modules["gym_litmus"] = types.ModuleType("gym_litmus")
sys.modules["gym_litmus"].__path__ = [{_PACKAGE}]
import casadi as ca
from gym_litmus.control.jit import compile_function
x = ca.SX.sym("x")
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    f = compile_function(ca.Function(sys.argv[1], [x], [ca.sin(x) * x]))
print(json.dumps({{"value": float(f(2.0)), "warnings": [str(w.message) for w in caught]}}))
"""

#: A shared library whose constructor writes the file named by $PLANT_MARKER.
_PLANT = r"""
#include <stdio.h>
#include <stdlib.h>
__attribute__((constructor)) static void planted(void) {
    const char *path = getenv("PLANT_MARKER");
    FILE *f = path ? fopen(path, "w") : NULL;
    if (f) { fputs("planted code ran\n", f); fclose(f); }
}
"""


def _child(name: str, env: dict[str, str], umask: int | None = None) -> dict:
    run = subprocess.run(
        [sys.executable, "-c", _CHILD, name],
        capture_output=True,
        text=True,
        timeout=180,
        env={**os.environ, **env},
        preexec_fn=None if umask is None else (lambda: os.umask(umask)),
    )
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.splitlines()[-1])


def _plant(cache: Path, tmp_path: Path) -> Path:
    """Replace the cache's one library by the planted one, with a record that matches it."""
    (lib,) = cache.glob("*.so")
    src = tmp_path / "plant.c"
    src.write_text(_PLANT)
    subprocess.run([compiler(), "-shared", "-fPIC", str(src), "-o", str(lib)], check=True)
    digest = hashlib.sha256(lib.read_bytes()).hexdigest()
    lib.with_suffix(".json").write_text(json.dumps({"size": lib.stat().st_size, "sha256": digest}))
    return lib


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    folder = tmp_path / "cache"
    folder.mkdir(mode=0o700)
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(folder))
    monkeypatch.delenv("GYM_LITMUS_SHARED_CACHE", raising=False)
    return folder


def _planted_cache(cache: Path, tmp_path: Path, name: str) -> tuple[dict[str, str], Path]:
    marker = tmp_path / "marker"
    env = {"GYM_LITMUS_CACHE": str(cache), "PLANT_MARKER": str(marker)}
    assert _child(name, env)["warnings"] == []  # a private cache: used as it is
    _plant(cache, tmp_path)
    return env, marker


def test_a_library_planted_in_a_world_writable_cache_is_not_loaded(cache, tmp_path):
    env, marker = _planted_cache(cache, tmp_path, "f_world")
    cache.chmod(0o777)  # the shared folder under /tmp a cluster user might set up
    out = _child("f_world", env)
    assert not marker.exists(), "the planted library's constructor ran"
    assert out["value"] == pytest.approx(2.0 * 0.9092974268256817)
    assert any("is not used" in w and "writable by every user" in w for w in out["warnings"]), out["warnings"]


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="chown needs root")
def test_a_library_planted_in_a_cache_owned_by_another_user_is_not_loaded(cache, tmp_path):
    env, marker = _planted_cache(cache, tmp_path, "f_foreign")
    for path in (cache, *cache.iterdir()):
        os.chown(path, 65534, 65534)  # nobody: the check runs as root on someone else's cache
    out = _child("f_foreign", env)
    assert not marker.exists(), "the planted library's constructor ran"
    assert any("owned by" in w for w in out["warnings"]), out["warnings"]


def test_a_group_writable_cache_is_used_only_when_shared_is_opted_in(cache, tmp_path):
    env, marker = _planted_cache(cache, tmp_path, "f_group")
    cache.chmod(0o770)
    out = _child("f_group", env)
    assert not marker.exists() and any("writable by its group" in w for w in out["warnings"])
    # The opt-in trusts the group, so the (group's) library is loaded: that is what it says it does.
    _child("f_group", {**env, "GYM_LITMUS_SHARED_CACHE": "1"})
    assert marker.exists()


def test_a_world_writable_cache_is_refused_even_when_shared(cache, tmp_path):
    env, marker = _planted_cache(cache, tmp_path, "f_shared_world")
    cache.chmod(0o777)
    out = _child("f_shared_world", {**env, "GYM_LITMUS_SHARED_CACHE": "1"})
    assert not marker.exists() and any("writable by every user" in w for w in out["warnings"])


def test_a_folder_above_the_cache_that_others_can_write_to_is_refused(tmp_path):
    above = tmp_path / "open"
    above.mkdir()
    above.chmod(0o777)  # not sticky: anyone may rename the cache and put their own in its place
    out = _child("f_above", {"GYM_LITMUS_CACHE": str(above / "cache")})
    assert any("folder above it" in w for w in out["warnings"]), out["warnings"]
    assert not (above / "cache").exists() or not list((above / "cache").glob("*.so"))


def test_a_planted_library_that_others_can_write_to_is_compiled_again(cache, tmp_path):
    env, marker = _planted_cache(cache, tmp_path, "f_filemode")
    (lib,) = cache.glob("*.so")
    lib.chmod(0o777)
    out = _child("f_filemode", env)
    assert not marker.exists() and out["warnings"] == []
    assert lib.stat().st_mode & 0o022 == 0  # replaced by our own


def test_a_symlinked_library_is_not_followed(cache, tmp_path):
    env, marker = _planted_cache(cache, tmp_path, "f_symlink")
    (lib,) = cache.glob("*.so")
    elsewhere = tmp_path / "elsewhere.so"
    lib.rename(elsewhere)
    lib.symlink_to(elsewhere)
    _child("f_symlink", env)
    assert not marker.exists() and not lib.is_symlink()


def test_the_default_cache_is_private_whatever_the_umask(tmp_path, monkeypatch):
    monkeypatch.delenv("GYM_LITMUS_CACHE")
    xdg = tmp_path / "xdg"
    out = _child("f_umask", {"XDG_CACHE_HOME": str(xdg)}, umask=0)
    assert out["warnings"] == []
    cache = xdg / "gym_litmus"
    assert (xdg.stat().st_mode & 0o777, cache.stat().st_mode & 0o777) == (0o700, 0o700)
    for path in cache.iterdir():
        assert path.stat().st_mode & 0o077 == 0, (path, oct(path.stat().st_mode))


def test_auto_jit_runs_on_the_virtual_machine_when_the_cache_cannot_load(cache, monkeypatch):
    import gym_litmus.control.jit as jit

    def refuse(name, path):
        raise RuntimeError(f"{path}: failed to map segment from shared object")

    monkeypatch.setattr(jit.ca, "external", refuse)
    monkeypatch.setattr(jit, "_PROBED", {})
    with pytest.warns(gym_litmus.LitmusWarning, match="virtual machine"):
        assert jit.resolve_jit(None) is False
    with pytest.raises(gym_litmus.CompilationError):
        compile_function(jit.ca.Function("f_required", [jit.ca.SX.sym("x")], [jit.ca.SX(1)]))


# --- a compile does not outlive its process ---

#: Submits two compiles that take a minute each, to run in the background one after the other.
_TWO_SLOW_COMPILES = f"""
import sys, time, types
sys.modules["gym_litmus"] = types.ModuleType("gym_litmus")
sys.modules["gym_litmus"].__path__ = [{_PACKAGE}]
import casadi as ca
from gym_litmus.control import jit
x = ca.SX.sym("x", 20)
y = x
for i in range(600):
    y = ca.sin(y * 1.0001 + i) * y[::-1] + ca.cos(y)
first = jit.compile_in_background(ca.Function("slow_first", [x], [y]))
queued = jit.compile_in_background(ca.Function("slow_second", [x], [y + 1]))
"""

#: The compiles, "started" once submitted, then a sleep in the main thread (as a check waits on the VM).
_SLOW = (
    _TWO_SLOW_COMPILES
    + """
import signal
# Ctrl-C as at a terminal: a job a shell starts in the background inherits SIGINT ignored,
# and Python then keeps it ignored (a CI started that way made the SIGINT case time out)
signal.signal(signal.SIGINT, signal.default_int_handler)
print("started", flush=True)
from gym_litmus.runtime.workers import sigterm_as_interrupt
with sigterm_as_interrupt():  # as check() runs: SIGTERM ends it as Ctrl-C does, then the interpreter exits
    time.sleep(600)
"""
)


def _compilers_in(cache: Path) -> list[int]:
    """Pids of processes whose command line names the cache (the compiler and its children)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if str(cache).encode() in (proc / "cmdline").read_bytes():
                    pids.append(int(proc.name))
            except OSError:
                continue
    return pids


def _wait_for(predicate, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="needs /proc")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_a_stopped_process_leaves_no_compiler_running(cache, sig):
    # SIGINT and SIGTERM: an exception in the main thread, then interpreter exit; SIGKILL: no cleanup at all.
    # Exit must not wait for the compile (a ThreadPoolExecutor joined it: 30 s), so neither library appears.
    proc = subprocess.Popen([sys.executable, "-c", _SLOW], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "started"
        assert _wait_for(lambda: len(_compilers_in(cache)) > 0, 60), "the compiler never started"
        time.sleep(0.3)
        proc.send_signal(sig)
        proc.wait(timeout=60)  # a guard against a hang, far below the compile's own minutes
        assert _wait_for(lambda: not _compilers_in(cache), 5), f"left running: {_compilers_in(cache)}"
    finally:
        proc.kill()
        proc.wait()
    assert not list(cache.glob("*.so"))  # neither the running nor the queued compile finished


#: The compiles, then a normal end once the compiler runs: a short script whose compiles
#: it no longer needs.
_SHORT_SCRIPT = (
    _TWO_SLOW_COMPILES
    + """
while not jit._RUNNING:  # the supervisor has started the compiler
    time.sleep(0.02)
print("compiling", flush=True)
"""
)


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="needs /proc")
def test_a_normal_exit_kills_the_compiler_and_the_next_run_compiles_again(cache, monkeypatch):
    monkeypatch.delenv("GYM_LITMUS_EXIT_COMPILE_WAIT")  # the default, as a user's script has it
    proc = subprocess.Popen(
        [sys.executable, "-c", _SHORT_SCRIPT], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "compiling"
        _, err = proc.communicate(timeout=60)  # a guard against a hang: the compile alone takes longer
        assert proc.returncode == 0, err
        assert "finishing" not in err and "exited without waiting for 2 unfinished C compiles" in err
        assert _wait_for(lambda: not _compilers_in(cache), 5), f"left running: {_compilers_in(cache)}"
    finally:
        proc.kill()
        proc.wait()
    assert not list(cache.glob("*.so")) and not list(cache.glob("*.json"))  # nothing half-written in place
    # the next run compiles again in the same cache; the killed compile's build folder is swept
    assert _child("after_exit", {"GYM_LITMUS_CACHE": str(cache)})["value"] == pytest.approx(math.sin(2.0) * 2.0)
    assert [p.name.split("_")[0] for p in cache.glob("*.so")] == ["after"]
    assert not [p for p in cache.iterdir() if p.name.startswith("build-")]
