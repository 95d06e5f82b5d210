"""Run the Python examples of the documentation, page by page, so that they cannot go stale.

Every fenced ```python block of ``docs/**/*.md`` runs, unless the last non-blank line
before its opening fence is the HTML comment ``<!-- no-run -->`` (invisible on GitHub and
in the Sphinx site). The blocks of one page run in order in one fresh Python process and
share its namespace, as a reader pasting them one after another into a session would;
they run as ``__main__``, so classes they define pickle into fork-started worker
processes. Each page runs in its own empty temporary folder (files the examples write
land there and are removed), with matplotlib on its ``Agg`` backend, under a time limit.

    python docs/run_code_blocks.py                     # every page
    python docs/run_code_blocks.py docs/quickstart.md  # some pages
    python docs/run_code_blocks.py --list              # what would run, without running it
    python docs/run_code_blocks.py --show              # also print what each page printed

One line per page that has runnable blocks (``PASS`` or ``FAIL``, blocks, seconds); a
failure prints the page's output and the block's line in the page. The exit status is 1
when any page failed or a page has a block that never closes, else 0.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

DOCS = Path(__file__).resolve().parent
NO_RUN = "<!-- no-run -->"
#: Seconds a page may take, all its blocks together.
DEFAULT_TIMEOUT = 300.0
#: Lines of a failed page's output that are printed.
TAIL_LINES = 60

_OPEN = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})[ \t]*(?P<info>[^`]*)$")

#: Runs in the page's process: executes each block in ``__main__``'s namespace and names
#: the block that failed. Reads the blocks from the JSON file given as its argument.
_DRIVER = """
import json, sys, traceback
_blocks = json.load(open(sys.argv[1], encoding="utf-8"))
_main = vars(sys.modules["__main__"])
for _block in _blocks:
    _code = compile("\\n" * (_block["line"] - 1) + _block["code"], _block["page"], "exec")
    print(f"--- block at {_block['page']}:{_block['line']}", flush=True)
    try:
        exec(_code, _main)
    except BaseException:
        traceback.print_exc()
        print(f"FAILED: the block at {_block['page']}:{_block['line']}", flush=True)
        sys.exit(1)
"""


@dataclass(frozen=True)
class Block:
    """One runnable code block: the page it is on, the line of its first code line, its code."""

    page: str
    line: int
    code: str


def blocks_of(path: Path) -> tuple[list[Block], int]:
    """The runnable Python blocks of one Markdown page, and how many were marked no-run.

    Raises:
        ValueError: A fence that is never closed.
    """
    lines = path.read_text(encoding="utf-8").splitlines()
    shown = _shown(path)
    runnable: list[Block] = []
    skipped = 0
    previous = ""  # the last non-blank line outside a block
    i = 0
    while i < len(lines):
        match = _OPEN.match(lines[i])
        if match is None:
            if lines[i].strip():
                previous = lines[i].strip()
            i += 1
            continue
        indent, fence, info = match["indent"], match["fence"], match["info"].strip()
        start = i + 1
        end = start
        closing = re.compile(rf"^[ \t]*{re.escape(fence[0])}{{{len(fence)},}}[ \t]*$")
        while end < len(lines) and not closing.match(lines[end]):
            end += 1
        if end == len(lines):
            raise ValueError(f"{shown}:{i + 1}: the code fence {fence!r} is never closed")
        if info.split(maxsplit=1)[:1] in (["python"], ["py"]):
            if previous == NO_RUN:
                skipped += 1
            else:
                body = [line[len(indent) :] if line.startswith(indent) else line.lstrip() for line in lines[start:end]]
                runnable.append(Block(shown, start + 1, "\n".join(body) + "\n"))
        previous = lines[end].strip()
        i = end + 1
    return runnable, skipped


def run_page(blocks: list[Block], timeout: float) -> tuple[bool, float, str]:
    """Run one page's blocks in a fresh process; whether they all passed, seconds, the output."""
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
    with tempfile.TemporaryDirectory(prefix="gym_litmus-docs-") as folder:
        spec = Path(folder) / "blocks.json"
        spec.write_text(json.dumps([b.__dict__ for b in blocks]), encoding="utf-8")
        work = Path(folder) / "work"
        work.mkdir()
        t0 = time.perf_counter()
        try:
            done = subprocess.run(
                [sys.executable, "-c", _DRIVER, str(spec)],
                cwd=work,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                timeout=timeout,
            )
        except subprocess.TimeoutExpired as exc:
            out = exc.stdout if isinstance(exc.stdout, str) else (exc.stdout or b"").decode(errors="replace")
            return False, time.perf_counter() - t0, f"{out}\nTIMEOUT: the page took more than {timeout:g} s"
        return done.returncode == 0, time.perf_counter() - t0, done.stdout


def _shown(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pages", nargs="*", type=Path, help="Markdown pages (default: docs/**/*.md)")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT, help="seconds per page (default 300)")
    parser.add_argument("--list", action="store_true", help="list the runnable blocks and run nothing")
    parser.add_argument("--show", action="store_true", help="print every page's output, not only a failed one's")
    args = parser.parse_args(argv)
    pages = args.pages or sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.relative_to(DOCS).parts)

    n_failed = n_blocks = n_skipped = 0
    t_all = time.perf_counter()
    for page in pages:
        try:
            blocks, skipped = blocks_of(page)
        except (OSError, ValueError) as exc:
            print(f"FAIL  {_shown(page)}: {exc}")
            n_failed += 1
            continue
        n_skipped += skipped
        if not blocks:
            continue
        n_blocks += len(blocks)
        if args.list:
            for b in blocks:
                print(f"{b.page}:{b.line}  ({len(b.code.splitlines())} lines)")
            continue
        passed, seconds, output = run_page(blocks, args.timeout)
        print(f"{'PASS' if passed else 'FAIL'}  {blocks[0].page}  {len(blocks)} blocks  {seconds:.1f} s", flush=True)
        if args.show and passed:
            print("\n".join("      " + line for line in output.rstrip().splitlines()), flush=True)
        if not passed:
            n_failed += 1
            tail = output.rstrip().splitlines()[-TAIL_LINES:]
            print("\n".join("      " + line for line in tail), flush=True)
    verb = "listed" if args.list else "ran"
    print(
        f"{verb} {n_blocks} blocks ({n_skipped} marked no-run) of {len(pages)} pages in "
        f"{time.perf_counter() - t_all:.1f} s; {n_failed} pages failed"
    )
    return 1 if n_failed else 0


if __name__ == "__main__":
    sys.exit(main())
