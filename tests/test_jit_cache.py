"""The compile cache of :mod:`gym_litmus.control.jit`: damaged libraries, concurrent first runs, dead builds.

Whatever loads a damaged library runs in a subprocess: a truncated one kills the process
(SIGBUS), which would take pytest with it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

import pytest

import gym_litmus
from gym_litmus import CompilationError
from gym_litmus.control.jit import compile_function, compiler

pytestmark = pytest.mark.skipif(compiler() is None, reason="no C compiler")

#: Compiles ``sin(x) * x`` under the name argv[1], checks it, and logs to stderr. With argv[2],
#: it first marks itself ready (argv[2] + ".<pid>") and waits for the file argv[2] to exist.
#: The package is a bare stand-in: its ``__init__`` (pandas, scipy) would cost 1.6 s a child.
_CHILD = """
import logging, math, os, sys, time, types
from pathlib import Path
sys.modules["gym_litmus"] = types.ModuleType("gym_litmus")
sys.modules["gym_litmus"].__path__ = [@PACKAGE@]
import casadi as ca
from gym_litmus.control.jit import compile_function

logging.basicConfig(level=logging.INFO, stream=sys.stderr)
x = ca.SX.sym("x")
fn = ca.Function(sys.argv[1], [x], [ca.sin(x) * x])
if len(sys.argv) > 2:
    Path(f"{sys.argv[2]}.{os.getpid()}").touch()
    while not os.path.exists(sys.argv[2]):
        time.sleep(0.005)
f = compile_function(fn)
assert abs(float(f(2.0)) - 2.0 * math.sin(2.0)) < 1e-12, float(f(2.0))
""".replace("@PACKAGE@", repr(str(Path(gym_litmus.__file__).parent)))


def _child(name: str, *barrier: str) -> subprocess.CompletedProcess[str]:
    """Run :data:`_CHILD` for the function ``name`` to the end (the environment is inherited)."""
    return subprocess.run([sys.executable, "-c", _CHILD, name, *barrier], capture_output=True, text=True, timeout=120)


def _fn(name: str):
    import casadi as ca

    x = ca.SX.sym("x")
    return ca.Function(name, [x], [ca.sin(x) * x])


def _library(cache: Path) -> Path:
    (lib,) = cache.glob("*.so")
    return lib


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty compile cache of this test (never the user's)."""
    monkeypatch.setenv("GYM_LITMUS_CACHE", str(tmp_path))
    return tmp_path


def test_a_truncated_library_is_compiled_again_not_loaded(cache):
    assert _child("f_truncated").returncode == 0
    lib = _library(cache)
    whole = lib.read_bytes()
    lib.write_bytes(whole[: len(whole) // 2])
    run = _child("f_truncated")
    assert run.returncode == 0, (run.returncode, run.stderr)  # -7 (SIGBUS) when it is loaded
    assert "compiling it again" in run.stderr and "truncated" in run.stderr
    assert lib.stat().st_size == len(whole)


def test_a_library_changed_in_place_is_compiled_again(cache):
    assert _child("f_changed").returncode == 0
    lib = _library(cache)
    data = bytearray(lib.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(b ^ 0xFF for b in data[mid : mid + 64])  # the same size
    lib.write_bytes(bytes(data))
    run = _child("f_changed")
    assert run.returncode == 0, (run.returncode, run.stderr)
    assert "SHA-256" in run.stderr and "compiling it again" in run.stderr
    assert lib.read_bytes() != bytes(data)


@pytest.mark.parametrize("record", [None, "{not json", '{"size": 1}'])
def test_a_library_without_a_valid_record_is_compiled_again(cache, caplog, record):
    name = f"f_record_{'none' if record is None else len(record)}"
    assert float(compile_function(_fn(name))(2.0)) == pytest.approx(2.0 * 0.9092974268256817)
    lib = _library(cache)
    saved = lib.with_suffix(".json")
    want = json.loads(saved.read_text())
    assert want == {"size": lib.stat().st_size, "sha256": want["sha256"]}
    if record is None:
        saved.unlink()  # e.g. a cache written by an older gym_litmus
    else:
        saved.write_text(record)
    inode = lib.stat().st_ino
    with caplog.at_level(logging.WARNING, logger="gym_litmus.control.jit"):
        compile_function(_fn(name))
    assert "compiling it again" in caplog.text
    assert lib.stat().st_ino != inode and json.loads(saved.read_text()) == want


def test_a_library_that_matches_its_record_but_cannot_load_is_compiled_again(cache, caplog):
    compile_function(_fn("f_unloadable"))
    lib = _library(cache)
    lib.write_bytes(b"not a shared library")
    digest = hashlib.sha256(lib.read_bytes()).hexdigest()
    lib.with_suffix(".json").write_text(json.dumps({"size": lib.stat().st_size, "sha256": digest}))
    with caplog.at_level(logging.WARNING, logger="gym_litmus.control.jit"):
        f = compile_function(_fn("f_unloadable"))
    assert float(f(2.0)) == pytest.approx(2.0 * 0.9092974268256817)
    assert "does not load" in caplog.text and lib.read_bytes() != b"not a shared library"


def test_a_fresh_library_that_cannot_load_is_a_clear_error(cache, monkeypatch):
    import gym_litmus.control.jit as jit

    def refuse(name, path):
        raise RuntimeError(f"{path}: failed to map segment from shared object")  # what a noexec mount says

    monkeypatch.setattr(jit.ca, "external", refuse)
    with pytest.raises(CompilationError, match="allows executables"):
        compile_function(_fn("f_noexec"))


@pytest.mark.skipif(sys.platform == "win32", reason="needs fcntl and a POSIX shell")
def test_concurrent_first_runs_compile_once(cache, tmp_path_factory, monkeypatch):
    work = tmp_path_factory.mktemp("cc")
    log, go = work / "cc.log", work / "go"
    wrapper = work / "cc"
    # Slow enough that, without a lock, every process would be compiling at once.
    wrapper.write_text(f'#!/bin/sh\necho "$$" >> "{log}"\nsleep 0.5\nexec "{compiler()}" "$@"\n')
    wrapper.chmod(0o755)
    monkeypatch.setenv("CC", str(wrapper))
    children = [
        subprocess.Popen([sys.executable, "-c", _CHILD, "f_concurrent", str(go)], stderr=subprocess.PIPE, text=True)
        for _ in range(3)
    ]
    deadline = time.monotonic() + 60
    while len(list(work.glob("go.*"))) < len(children) and time.monotonic() < deadline:
        time.sleep(0.01)
    go.touch()  # all three are imported and start compile_function together
    errors = [child.communicate(timeout=120)[1] for child in children]
    assert [child.returncode for child in children] == [0, 0, 0], errors
    assert len(log.read_text().split()) == 1, log.read_text()
    assert len(list(cache.glob("*.so"))) == 1 and not list(cache.glob("build-*"))


def test_a_dead_compile_of_the_same_key_leaves_nothing_in_the_way(cache):
    compile_function(_fn("f_dead"))
    lib = _library(cache)
    stem = lib.stem
    lib.unlink()
    lib.with_suffix(".json").unlink()
    dead = cache / f"build-{stem}"  # as left by a compile killed half-way: its lock is free
    dead.mkdir()
    (dead / "f_dead.so").write_bytes(b"half a library")
    assert float(compile_function(_fn("f_dead"))(2.0)) == pytest.approx(2.0 * 0.9092974268256817)
    assert lib.exists() and not dead.exists()


@pytest.mark.skipif(sys.platform == "win32", reason="needs fcntl")
def test_the_sweep_removes_dead_build_folders_and_keeps_live_ones(cache):
    dead, legacy, live = (cache / n for n in ("build-g_0123456789abcdef0123", "build-k3j_x9q2", "build-h_live"))
    for build in (dead, legacy, live):
        build.mkdir()
        (build / "junk.o").write_bytes(b"junk")
    holder = subprocess.Popen(  # another live process compiling h: holds its lock until stdin closes
        [
            sys.executable,
            "-c",
            "import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT); "
            "fcntl.flock(fd, fcntl.LOCK_EX); print('locked', flush=True); sys.stdin.read()",
            str(cache / "h_live.lock"),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        compile_function(_fn("f_sweep"))
        assert not dead.exists() and not legacy.exists()
        assert (live / "junk.o").exists()
    finally:
        holder.communicate("", timeout=10)
    assert holder.returncode == 0


def test_without_fcntl_it_compiles_without_a_lock(cache, monkeypatch):
    import gym_litmus.control.jit as jit

    monkeypatch.setattr(jit, "fcntl", None)
    assert float(compile_function(_fn("f_nolock"))(2.0)) == pytest.approx(2.0 * 0.9092974268256817)
    assert len(list(cache.glob("*.so"))) == 1 and not list(cache.glob("*.lock")) and not list(cache.glob("build-*"))


@pytest.mark.skipif(sys.platform == "win32", reason="needs a POSIX shell")
def test_a_failing_compiler_is_a_clear_error(cache, tmp_path_factory, monkeypatch):
    bad = tmp_path_factory.mktemp("cc") / "cc"
    bad.write_text("#!/bin/sh\necho 'broken compiler' >&2\nexit 3\n")
    bad.chmod(0o755)
    monkeypatch.setenv("CC", str(bad))
    with pytest.raises(CompilationError, match="(?s)broken compiler.*pass jit=False"):
        compile_function(_fn("f_badcc"))
    assert [p.suffix for p in cache.iterdir()] == [".lock"]  # no build folder, no library, no record
