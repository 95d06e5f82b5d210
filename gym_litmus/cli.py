"""``gym-litmus``: run the litmus test from the command line.

With no arguments it runs the main job: the cart-pole benchmark, all three disturbance
scenarios of the paper, on the defaults of :func:`gym_litmus.check`.

Your own model on any registered env: ``gym-litmus --env Pendulum-v1 --model
mypackage.models:pendulum``. The factory is called once, with no arguments (or with the
first env, if it takes one), and returns the model, or a tuple ``(model, task,
state_fn)`` (task and state_fn optional), or a dict with the keys ``"model"`` and
optionally ``"task"``, ``"state_fn"`` and ``"reset_fn"``.

``--plot DIR`` writes one PNG per figure (:data:`gym_litmus.report.figures.PLOT_KINDS`) per env
and scenario; ``--html FILE`` writes one self-contained HTML page holding every env and
scenario of the run (summary table first), after the last check.

Bad input (an unknown env or scenario, a negative seed, an unwritable output directory,
...) is an argparse error: exit status 2 and a usage message, before any check runs. So is
every failure to import or call the user's code: a ``--model`` or ``--env module:Id``
module that is not found, raises on import or has a syntax error, a factory or env
constructor that raises; the message names the module and the exception (type, message,
and where it was raised). As with ``python -m``, the current folder is importable:
``--model idp:factory`` finds ``./idp.py``.
During a run, an error of the package (:class:`~gym_litmus.errors.LitmusError`) prints
``error: <message>`` and exits 1; Ctrl-C prints ``interrupted`` and exits 130, SIGTERM ``terminated``, 143.
A warning prints ``warning: <message>`` on stderr (not Python's ``file:line: Category: ...``
with a line of gym_litmus's source), and ``--quick`` says once, first, that its result is
no verdict.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import importlib.metadata
import inspect
import json
import logging
import math
import os
import re
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym

import gym_litmus
from gym_litmus.errors import LitmusError, Terminated, UnsupportedActionSpaceError
from gym_litmus.pipeline.options import IDENTIFY_KINDS, SOLVERS, CheckOptions, ExecutionOptions, field_docs
from gym_litmus.type_aliases import RESIDUALS, W_SAMPLINGS

__all__ = ["main"]

DEFAULT_ENV = "gym_litmus/CartPole-v0"
DEFAULT_SCENARIOS = {
    DEFAULT_ENV: ("velocity-noise", "state-noise", "constant-bias"),
    "gym_litmus/Quadrotor2D-v0": ("standard", "near-ground"),
}

#: What ``--quick`` sets where the user did not give a value.
QUICK_N_TRAJECTORIES = 3
QUICK_WORKERS = 1
QUICK_KAPPA = {"batch_size": 4, "min_batches": 2, "max_batches": 2}
QUICK_LABEL = "smoke test (--quick): tiny settings, not a verdict"

#: Seconds the command's exit waits, at most and announced, for the C compiles its next run
#: needs (``gym_litmus.control.jit.wait_at_exit``); not with ``--quick``, a smoke test whose
#: 40-step episodes compile loops a real run does not use. ``GYM_LITMUS_EXIT_COMPILE_WAIT``
#: overrides it.
EXIT_COMPILE_WAIT = 60

#: The columns of the summary table printed after the checks.
SUMMARY_COLUMNS = (
    "scenario",
    "verdict",
    "paper_verdict",
    "plant_gain",
    "kappa",
    "kappa_ci_low",
    "kappa_ci_high",
    "rho",
    "rho_null",
    "bias_detected",
    "n_scenarios",
    "seconds",
)
#: Exit status after Ctrl-C: 128 + SIGINT, what a shell reports for a process it interrupted.
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 128 + 15  # SIGTERM, as a shell reports it


def _version() -> str:
    """The installed distribution's version, or the package's own when not installed."""
    try:
        return importlib.metadata.version("gym-litmus")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree without an install
        return gym_litmus.__version__


def _int_at_least(low: int) -> Callable[[str], int]:
    """An argparse ``type`` that accepts an int ``>= low``.

    Args:
        low: The smallest value accepted.

    Returns:
        A function from the argument's text to its int; it raises
        :class:`argparse.ArgumentTypeError`, which argparse turns into a usage error.
    """

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an int >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an int >= {low}, got {text!r}")
        return value

    parse.__name__ = f"int >= {low}"  # argparse names the type in some messages
    return parse


def _quantile(text: str) -> float:
    """Parse ``--w-quantile``: a fraction in [0, 0.5), what :func:`gym_litmus.check` accepts.

    Args:
        text: The argument's text.

    Returns:
        The fraction.

    Raises:
        argparse.ArgumentTypeError: If it is not a number in [0, 0.5) (NaN included).
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 0.5), got {text!r}") from None
    if not (math.isfinite(value) and 0 <= value < 0.5):
        raise argparse.ArgumentTypeError(f"must be a number in [0, 0.5), got {text!r}")
    return value


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gym-litmus", description=__doc__.splitlines()[0].replace("``", ""))
    p.add_argument("--version", action="version", version=f"gym-litmus {_version()}")
    p.add_argument(
        "--env", default=DEFAULT_ENV, help=f"registered env id, or module:Id for a plugin (default {DEFAULT_ENV})"
    )
    p.add_argument("--scenario", action="append", help="env 'scenario' keyword; repeat for several (default: all)")
    p.add_argument("--seed", type=_int_at_least(0), default=0, metavar="N", help="root seed, an int >= 0 (default 0)")
    # The defaults of --n-trajectories and --workers are None so that --quick can tell a
    # value the user gave (kept, and validated) from one it may replace.
    p.add_argument(
        "--n-trajectories",
        type=_int_at_least(1),
        default=None,
        metavar="N",
        help=f"measured trajectories (default 50; {QUICK_N_TRAJECTORIES} with --quick)",
    )
    p.add_argument(
        "--w-center", choices=("identified", "zero"), default="identified", help="centre of W (default identified)"
    )
    p.add_argument(
        "--w-quantile",
        type=_quantile,
        default=0.0,
        metavar="Q",
        help="robust W: trim this fraction, in [0, 0.5), from each tail (default 0)",
    )
    p.add_argument(
        "--workers",
        type=_int_at_least(1),
        default=None,
        metavar="N",
        help=f"processes for the kappa loops (default: all cores; {QUICK_WORKERS} with --quick)",
    )
    p.add_argument(
        "--loop",
        choices=("compiled", "rti", "stepwise"),
        default="compiled",
        help="kappa closed loops (default compiled)",
    )
    p.add_argument("--no-jit", action="store_true", help="do not compile the MPC to C (slower, same result)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="tiny settings for a smoke test (not a real verdict), compiled to no C; values given explicitly are kept",
    )
    p.add_argument("--json", type=Path, default=None, metavar="DIR", help="directory to write one JSON report per run")
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        metavar="DIR",
        help="directory of checkpoints, one per env and scenario; rerun the same command to resume",
    )
    p.add_argument(
        "--model",
        default=None,
        metavar="MODULE:FACTORY",
        help="your model: a function (importable as module:name) that returns the model, (model, task, state_fn) "
        "or a dict with 'model', 'task', 'state_fn', 'reset_fn'; default: the env's approx_model",
    )
    p.add_argument("--plot", type=Path, default=None, metavar="DIR", help="directory to write each figure as PNG")
    p.add_argument(
        "--html", type=Path, default=None, metavar="FILE", help="one self-contained HTML report of the whole run"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--no-lockstep", action="store_true", help="collect the episodes one after another")
    _add_option_flags(p)
    return p


#: Options whose flags are written out above (their own defaults, help and --quick values).
_WRITTEN_OUT = frozenset({"n_trajectories", "w_center", "w_quantile", "loop"})

#: The choices of the string options (the rest take a number, a flag, or names).
_CHOICES: dict[str, tuple[str, ...]] = {
    "behaviour": ("mpc", "random"),
    "identify": IDENTIFY_KINDS,
    "w_sampling": W_SAMPLINGS,
    "irreducible_sampling": W_SAMPLINGS,
    "solver": SOLVERS,
    "residuals": RESIDUALS,
}


#: Help where the option's docstring speaks of what a command line cannot give.
_CLI_HELP = {
    "behaviour": "The policy that collects the measured trajectories: mpc (the nominal MPC plus noise) or random",
    # the command line always has a model (the env's or --model's); only check(env, None, task=...) identifies one
    "identify": "The kind of model check(env, None, task=...) identifies in Python; refused here, where the "
    "env's model or --model's is checked",
}


def _add_option_flags(p: argparse.ArgumentParser) -> None:
    """One flag per field of :class:`~gym_litmus.pipeline.options.CheckOptions`, from its declaration and docs.

    Each defaults to ``None``, "the option's own default", so that only what the user
    gave reaches :meth:`CheckOptions.of` (which validates it: a bad value is a usage error).
    """
    group = p.add_argument_group(
        "test options", "every field of gym_litmus.CheckOptions; default: the CheckOptions() default"
    )
    defaults = CheckOptions()
    for name, where in CheckOptions.flat_names().items():
        if name in _WRITTEN_OUT:
            continue
        owner = getattr(defaults, where)
        default = getattr(owner, name)
        doc = field_docs(type(owner)).get(name, "")
        # the first sentence, as plain text: no reST markup, and % escaped (argparse formats help)
        plain = re.sub(r":\w+:`~?([^`]+)`", r"\1", doc).replace("``", "")
        text = re.split(r"\.\s+(?=[A-Z])", plain)[0].rstrip(".").replace("%", "%%")
        flag = "--" + name.replace("_", "-")
        text = _CLI_HELP.get(name, text)
        shown = "" if default is None else f" (default {default!r})"
        kw: dict[str, Any] = {"dest": f"option_{name}", "default": None}
        if isinstance(default, bool):
            group.add_argument(flag, action=argparse.BooleanOptionalAction, help=f"{text} (default {default})", **kw)
            continue
        if name == "calibrate_params":
            kw.update(nargs="+", metavar="NAME")
        elif name in _CHOICES:
            kw.update(choices=_CHOICES[name])
        elif isinstance(default, int):
            kw.update(type=int, metavar="N")
        elif isinstance(default, float):
            kw.update(type=float, metavar="X")
        group.add_argument(flag, help=f"{text}{shown}", **kw)


def options_from_args(args: argparse.Namespace) -> tuple[CheckOptions, ExecutionOptions]:
    """The :class:`CheckOptions` and :class:`ExecutionOptions` the parsed flags ask for.

    ``--quick`` fills in tiny settings where the user gave no value.

    Raises:
        LitmusError: A value the options refuse (the caller turns it into a usage error).
    """
    flat: dict[str, Any] = {
        name: getattr(args, f"option_{name}")
        for name in CheckOptions.flat_names()
        if name not in _WRITTEN_OUT and getattr(args, f"option_{name}") is not None
    }
    n_trajectories = args.n_trajectories
    if n_trajectories is None:
        n_trajectories = QUICK_N_TRAJECTORIES if args.quick else 50
    flat.update(n_trajectories=n_trajectories, w_center=args.w_center, w_quantile=args.w_quantile, loop=args.loop)
    if args.quick:
        for name, value in QUICK_KAPPA.items():
            flat.setdefault(name, value)
    workers = args.workers
    if workers is None and args.quick:
        workers = QUICK_WORKERS
    execution = ExecutionOptions(
        # A smoke test compiles nothing: its short episodes' C code would serve no real run,
        # and its exit does not wait for it, so the compiles only took the other core.
        jit=False if args.no_jit or args.quick else None,
        n_workers=workers,
        progress=False if args.no_progress else None,
        lockstep=not args.no_lockstep,
    )
    return CheckOptions.of(**flat), execution


def _check_writable_dir(parser: argparse.ArgumentParser, option: str, path: Path) -> None:
    """Create ``path`` if needed and prove it writable, or end with a usage error.

    A probe file is written and deleted rather than trusting permission bits, which
    say nothing about read-only mounts, ACLs or a full disk.

    Args:
        parser: The parser, to report the error through.
        option: The option's name, for the message.
        path: The directory.
    """
    if path.exists() and not path.is_dir():
        parser.error(f"argument {option}: {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".gym-litmus-probe-")
        try:
            os.write(fd, b"probe")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        parser.error(f"argument {option}: cannot write to {path}: {e.strerror or e}")


def _make_env(
    parser: argparse.ArgumentParser, env_id: str, scenario: str | None, need_model: bool = True
) -> gym.Env[Any, Any]:
    """Make one env of the run, or end with a usage error if the env id or scenario is bad.

    Args:
        parser: The parser, to report the error through.
        env_id: The env id (``module:Id`` plugin ids included: gymnasium imports the module).
        scenario: The ``scenario`` keyword, or None to pass none.
        need_model: Whether the env must bring its model (``approx_model``): without ``--model``.

    Returns:
        The env. One whose actions are not a ``Box`` is a usage error saying so, before
        any ``--model`` is asked for or imported.
    """
    try:
        env = gym.make(env_id) if scenario is None else gym.make(env_id, scenario=scenario)
    except (gym.error.Error, ImportError) as e:  # unknown id, namespace or version; or the module of an entry point
        parser.error(f"argument --env: {e}")
    except (ValueError, TypeError) as e:
        # The env's constructor rejected its keywords: an unknown scenario (ValueError in
        # the benchmark envs), or an env that takes no scenario keyword at all (TypeError).
        option = "--env" if scenario is None else "--scenario"
        parser.error(f"argument {option}: cannot make {env_id} with scenario={scenario!r}: {e}")
    except Exception as e:  # the env's constructor (a plugin's code) failed in any other way
        parser.error(f"argument --env: cannot make {env_id} with scenario={scenario!r}: {_describe(e)}")
    from gym_litmus.data.spaces import require_box_actions  # here: --help needs no CasADi

    try:
        require_box_actions(env)
    except UnsupportedActionSpaceError as e:
        env.close()
        parser.error(f"argument --env: {env_id} cannot be tested: {e}")
    if need_model and getattr(env.unwrapped, "approx_model", None) is None:
        env.close()
        parser.error(
            f"argument --env: {env_id} has no approx_model attribute; pass your model with --model MODULE:FACTORY"
        )
    return env


def _describe(exc: BaseException) -> str:
    """An exception of the user's code in one line: ``Type: message (at file:line)``.

    The place is the innermost frame of the traceback outside the import machinery; a
    ``SyntaxError`` gives its own (the file and line it could not parse).
    """
    if isinstance(exc, SyntaxError) and exc.filename and exc.lineno:  # its str() names the file without its folder
        return f"{type(exc).__name__}: {exc.msg} ({exc.filename}, line {exc.lineno})"
    text = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    if not isinstance(exc, SyntaxError):
        frames = [f for f in traceback.extract_tb(exc.__traceback__) if not f.filename.startswith("<frozen ")]
        if frames:
            text += f" (at {frames[-1].filename}:{frames[-1].lineno})"
    return text


def _current_folder_importable() -> None:
    """Put the current folder first on ``sys.path``, as ``python -m`` does, unless it is there already.

    The ``gym-litmus`` script starts with its own folder (the environment's ``bin``) on
    ``sys.path`` instead, so ``--model idp:factory`` next to ``idp.py`` would not be found.
    Worker processes inherit ``sys.path`` (spawned ones are given the parent's), so they
    unpickle a model of that module too.
    """
    try:
        cwd = os.getcwd()
    except OSError:  # the current folder was deleted: there is nothing to import from it
        return
    if not any(os.path.abspath(p or os.curdir) == cwd for p in sys.path):
        sys.path.insert(0, cwd)


def _import_user_module(parser: argparse.ArgumentParser, option: str, module_name: str, what: str) -> Any:
    """Import the module of ``--model`` or ``--env module:Id``, or end with a usage error naming it.

    Args:
        parser: The parser, to report the error through.
        option: ``"--model"`` or ``"--env"``.
        module_name: The module.
        what: The argument's value, for the message.

    Returns:
        The module.
    """
    _current_folder_importable()
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        top = module_name.partition(".")[0]
        if e.name is not None and (module_name == e.name or module_name.startswith(e.name + ".")):
            where = (
                f"it is not on the Python path, which holds the current folder {os.getcwd()}: run gym-litmus in the "
                f"folder that holds {top}.py (or the package {top}/), add that folder to PYTHONPATH, or pip install "
                "the package"
            )
        else:  # the module was found, but a module it imports was not
            where = f"{module_name!r} was found, but not a module it imports: install {e.name or 'it'}"
        if option == "--env":  # "argument --env: No module named ..." as for any other env id
            parser.error(f"argument --env: {e} (ModuleNotFoundError), the module of {what}; {where}")
        parser.error(f"argument {option}: cannot import {module_name!r}: {e} (ModuleNotFoundError); {where}")
    except Exception as e:  # raises on import, a syntax error, ...
        parser.error(
            f"argument {option}: cannot import {module_name!r}, the module of {what}: {_describe(e)}; fix the "
            f"module there (python -c 'import {module_name}' in this folder shows the whole traceback)"
        )


#: The most names :func:`_callables` lists.
MAX_LISTED = 10


def _callables(owner: Any, module_name: str) -> str:
    """What ``owner`` (a module or class of ``module_name``) offers as a factory, in words for an error.

    Its public callables defined in ``module_name`` itself (not imported into it), at
    most :data:`MAX_LISTED`.
    """
    try:
        found = sorted(
            name
            for name, value in vars(owner).items()
            if not name.startswith("_") and callable(value) and getattr(value, "__module__", module_name) == module_name
        )
    except TypeError:  # an object without __dict__
        found = []
    if not found:
        return "give the name of a function there that returns the model (MODULE:FACTORY)"
    shown = ", ".join(found[:MAX_LISTED]) + (", ..." if len(found) > MAX_LISTED else "")
    return f"pass one of the callables it defines: {shown}"


#: What a ``--model`` factory may return besides the model.
_FACTORY_KEYS = ("model", "task", "state_fn", "reset_fn")


def _load_model(parser: argparse.ArgumentParser, spec: str, env: gym.Env[Any, Any]) -> dict[str, Any]:
    """Import and call the ``--model`` factory; its model, task, state_fn and reset_fn, or a usage error.

    Args:
        parser: The parser, to report the error through.
        spec: ``module:name`` (``name`` may be dotted, ``module:Class.build``).
        env: The first env of the run, passed to a factory that takes one argument.

    Returns:
        A dict with ``"model"`` and the optional entries the factory gave, checked: the
        model follows :class:`~gym_litmus.ApproxModel`, a task is a
        :class:`~gym_litmus.ControlTask`, and there is one (given or ``model.task``).
    """
    module_name, sep, attr = spec.partition(":")
    if not (sep and module_name and attr):
        parser.error(f"argument --model: expected MODULE:FACTORY, e.g. mypackage.models:pendulum, got {spec!r}")
    target: Any = _import_user_module(parser, "--model", module_name, spec)
    for part in attr.split("."):
        try:
            target = getattr(target, part)
        except AttributeError:
            parser.error(
                f"argument --model: {module_name!r} has no attribute {attr!r}; {_callables(target, module_name)}"
            )
        except Exception as e:  # a module __getattr__ or a class property that raises
            parser.error(f"argument --model: getting {attr!r} from {module_name!r} raised {_describe(e)}")
    if not callable(target):
        parser.error(f"argument --model: {spec} is not callable (a function that returns the model)")
    try:
        takes_env = any(
            p.default is inspect.Parameter.empty and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
            for p in inspect.signature(target).parameters.values()
        )
    except (TypeError, ValueError):  # a builtin without a signature: call it bare
        takes_env = False
    try:
        made = target(env) if takes_env else target()
    except Exception as e:  # any failure of the user's factory is a usage error naming it, not a traceback
        parser.error(
            f"argument --model: {spec} raised {_describe(e)}; fix the factory there (calling it in Python shows "
            "the whole traceback)"
        )
    if isinstance(made, dict):
        unknown = sorted(set(made) - set(_FACTORY_KEYS))
        if unknown or "model" not in made:
            parser.error(
                f"argument --model: {spec} returned a dict with keys {sorted(made)}; expected 'model' and optionally "
                "'task', 'state_fn', 'reset_fn'"
            )
        out = dict(made)
    elif isinstance(made, tuple):
        if not 1 <= len(made) <= 3:
            parser.error(f"argument --model: {spec} returned a tuple of {len(made)}; expected (model, task, state_fn)")
        out = dict(zip(_FACTORY_KEYS[: len(made)], made, strict=True))
    else:
        out = {"model": made}
    out = {k: v for k, v in out.items() if v is not None}
    from gym_litmus.model.approx import ControlTask, validate_model  # here: --help needs no CasADi

    try:
        validate_model(out.get("model"))
    except LitmusError as e:
        parser.error(f"argument --model: {spec} returned no valid model: {e}")
    except Exception as e:  # an attribute of the model (a property) raised
        parser.error(f"argument --model: {spec} returned no valid model: checking it raised {_describe(e)}")
    task = out.get("task", getattr(out["model"], "task", None))
    if not isinstance(task, ControlTask):
        parser.error(
            f"argument --model: {spec} gave no ControlTask (got {type(task).__name__}); return (model, task) or "
            "set model.task"
        )
    out["task"] = task
    for name in ("state_fn", "reset_fn"):
        if name in out and not callable(out[name]):
            parser.error(f"argument --model: {spec} returned a {name} that is not callable")
    return out


def _file_stem(env_id: str, scenario: str | None) -> str:
    """The file name (without suffix) of one env and scenario's JSON report and checkpoint.

    Args:
        env_id: The env id.
        scenario: The scenario, or None.

    Returns:
        The id and scenario with every character unsafe in a file name (``/``, and the
        ``:`` of a ``module:Id`` id) replaced by ``_``.
    """
    return re.sub(r"[^A-Za-z0-9._-]", "_", env_id + (f"_{scenario}" if scenario else ""))


def _write(path: Path, text: str) -> bool:
    """Write a JSON file of the run; on failure say so on stderr instead of raising.

    The report was printed before this is called, so a failed write loses no result.

    Args:
        path: The file.
        text: Its content.

    Returns:
        Whether it was written.
    """
    try:
        path.write_text(text)
    except OSError as e:
        print(f"error: cannot write {path}: {e.strerror or e} (the report is printed above)", file=sys.stderr)
        return False
    return True


def _cell(value: Any, scientific: bool) -> str:
    """One figure of :func:`summary_table`."""
    if isinstance(value, float):
        return f"{value:.4e}" if scientific else f"{value:.4f}"
    return "-" if value is None else str(value)


def summary_table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    """``rows``' ``columns`` as a text table: right-aligned, a float to 4 decimals, ``-`` for a missing figure.

    A column with a float below 1e-3 or from 1e6 on shows them all in scientific
    notation. Plain Python: the main job needs no pandas (0.4 s to import) for it.
    """
    cells = []
    for c in columns:
        floats = [abs(r[c]) for r in rows if isinstance(r.get(c), float) and math.isfinite(r[c]) and r[c] != 0]
        scientific = any(v < 1e-3 or v >= 1e6 for v in floats)
        cells.append([c, *(_cell(r.get(c), scientific) for r in rows)])
    widths = [max(len(x) for x in col) for col in cells]
    return "\n".join(
        " ".join(col[i].rjust(w) for col, w in zip(cells, widths, strict=True)) for i in range(len(rows) + 1)
    )


def main(argv: list[str] | None = None) -> int:
    """Run the ``gym-litmus`` command.

    Args:
        argv: The arguments (default: ``sys.argv[1:]``).

    Returns:
        The exit status: 0 on success, 1 after an error of the package or a JSON file
        that could not be written, 130 after Ctrl-C. Bad input raises ``SystemExit(2)``
        (through argparse) before any check runs.
    """
    parser = _parser()
    args = parser.parse_args(argv)
    with _warnings_as_lines():
        return _main(parser, args)


@contextlib.contextmanager
def _warnings_as_lines() -> Iterator[None]:
    """Within the block, print each warning shown as one ``warning: <message>`` line on stderr.

    Python's own format names a file and line of gym_litmus and repeats that source line,
    which tells a user of the command nothing. Filters apply as before (a warning ignored
    stays ignored); the previous ``warnings.showwarning`` is back after the block.
    """

    def show(
        message: Warning | str,
        category: type[Warning],
        filename: str,
        lineno: int,
        file: Any = None,
        line: str | None = None,
    ) -> None:
        print(f"warning: {message}", file=sys.stderr if file is None else file, flush=True)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


def _main(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """:func:`main` after the parse: make the envs, load the model, check the output folders, run."""
    try:
        settings = options_from_args(args)  # every option checked before any env is made
    except LitmusError as e:
        parser.error(str(e))
    if args.option_identify is not None:  # a flag that would change nothing is refused, not ignored
        parser.error(
            f"argument --identify: {args.option_identify!r} chooses the model check(env, None, task=...) identifies "
            "in Python; the command line checks the env's model or --model's, so leave --identify out"
        )
    # A module:Id id names the same env as Id once the module is imported, so it gets its defaults.
    scenarios = args.scenario or DEFAULT_SCENARIOS.get(args.env.rpartition(":")[2], (None,))
    # Every env is made now, so that a bad id or scenario is a usage error before hours of
    # checks on the scenarios before it.
    envs: list[gym.Env[Any, Any]] = []
    try:
        if ":" in args.env:  # a plugin: import its module here, so that its failures name it
            module_name, _, env_name = args.env.partition(":")
            if not module_name or not env_name or ":" in env_name:
                parser.error(f"argument --env: expected a registered id or MODULE:ID, got {args.env!r}")
            _import_user_module(parser, "--env", module_name, args.env)
        for scenario in scenarios:
            envs.append(_make_env(parser, args.env, scenario, need_model=args.model is None))
        own = None if args.model is None else _load_model(parser, args.model, envs[0])
        if args.plot is not None or args.html is not None:
            _check_matplotlib(parser, "--plot" if args.plot is not None else "--html")
        if args.html is not None and args.html.is_dir():
            parser.error(f"argument --html: {args.html} is a directory; give a file name")
        # After the envs, so that a command refused for a bad env leaves no directory behind.
        for option, path in (
            ("--json", args.json),
            ("--checkpoint", args.checkpoint),
            ("--plot", args.plot),
            ("--html", None if args.html is None else args.html.parent),
        ):
            if path is not None:
                _check_writable_dir(parser, option, path)
        return _run(args, settings, scenarios, envs, own)
    except KeyboardInterrupt as interrupt:
        print("terminated" if isinstance(interrupt, Terminated) else "interrupted", file=sys.stderr)
        if args.checkpoint is not None:
            print(f"rerun the same command to resume from {args.checkpoint}", file=sys.stderr)
        return EXIT_TERMINATED if isinstance(interrupt, Terminated) else EXIT_INTERRUPTED
    except LitmusError as e:  # expected failures get a message; any other exception keeps its traceback
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        for env in envs:
            env.close()


def _check_matplotlib(parser: argparse.ArgumentParser, option: str) -> None:
    """End with a usage error, before any check, if the figures cannot be drawn."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        parser.error(f"argument {option}: the figures need matplotlib: pip install gym-litmus[plot]")


def _write_figures(report: gym_litmus.LitmusReport, folder: Path, stem: str) -> bool:
    """Write each figure of ``report`` as ``<stem>_<kind>.png``; on failure say so on stderr.

    Returns:
        Whether every figure was written.
    """
    from gym_litmus.report.figures import PLOT_KINDS, plot, png

    for kind in PLOT_KINDS:
        path = folder / f"{stem}_{kind}.png"
        try:
            path.write_bytes(png(plot(report, kind)))
        except OSError as e:
            print(f"error: cannot write {path}: {e.strerror or e} (the report is printed above)", file=sys.stderr)
            return False
    return True


def _run(
    args: argparse.Namespace,
    settings: tuple[CheckOptions, ExecutionOptions],
    scenarios: Sequence[str | None],
    envs: Sequence[gym.Env[Any, Any]],
    own: dict[str, Any] | None = None,
) -> int:
    """Check each env, print the reports and a summary table, and write the JSON, PNG and HTML files.

    Args:
        args: The parsed, validated arguments.
        settings: The options and the execution they ask for (:func:`options_from_args`).
        scenarios: The scenario of each env.
        envs: The envs, one per scenario.
        own: What the ``--model`` factory gave (model, task, state_fn, reset_fn), or None
            for each env's ``approx_model``.

    Returns:
        The exit status: 0, or 1 if a file could not be written.
    """
    logging.basicConfig(format="  %(message)s")  # say so when the one-time C compile runs
    logging.getLogger("gym_litmus").setLevel(logging.INFO)
    if not args.quick:  # the main job is run again: its next run should find its C code
        from gym_litmus.control.jit import wait_at_exit

        wait_at_exit(EXIT_COMPILE_WAIT)
    check_options, execution = settings
    options: dict[str, Any] = {"seed": args.seed, "options": check_options}
    if args.quick:
        print(QUICK_LABEL, flush=True)  # once, first: every report and the table below are no verdict
    if own is not None:
        options.update({k: v for k, v in own.items() if k in ("task", "state_fn", "reset_fn")})
    json_ok = plot_ok = True
    rows = []
    reports, labels = [], []
    for scenario, env in zip(scenarios, envs, strict=True):
        model = env.unwrapped.approx_model if own is None else own["model"]
        if args.quick:
            task = model.task if own is None else own["task"]
            options["task"] = task.replace(n_steps=40)
        options["execution"] = (
            execution
            if args.checkpoint is None
            else dataclasses.replace(execution, checkpoint=args.checkpoint / _file_stem(args.env, scenario))
        )
        label = args.env if scenario is None else f"{args.env} [{scenario}]"
        print(f"== {label}", flush=True)
        t0 = time.perf_counter()
        report = gym_litmus.check(env, model, **options)  # type: ignore[arg-type]
        print(report)
        print(f"  wall            {time.perf_counter() - t0:.1f}s\n", flush=True)
        row = report.summary_row()
        rows.append({"env_id": row.pop("env_id"), "scenario": scenario, **row})
        reports.append(report)
        labels.append(label)
        # After one failed write the rest would fail the same way: stop trying, keep checking.
        if args.json is not None and json_ok:
            json_ok = _write(args.json / f"{_file_stem(args.env, scenario)}.json", report.to_json())
        if args.plot is not None and plot_ok:
            plot_ok = _write_figures(report, args.plot, _file_stem(args.env, scenario))
    html_ok = True
    if args.html is not None:
        from gym_litmus.report.html import write_html

        try:
            write_html(reports, args.html, labels=labels, note=QUICK_LABEL if args.quick else None)
        except OSError as e:
            print(
                f"error: cannot write {args.html}: {e.strerror or e} (the reports are printed above)", file=sys.stderr
            )
            html_ok = False
    # an env without scenarios has none to show: no column of None
    columns = [c for c in SUMMARY_COLUMNS if c != "scenario" or any(s is not None for s in scenarios)]
    print(summary_table(rows, columns))
    if args.json is not None and json_ok:
        summary = json.dumps(rows, indent=2, default=str)
        json_ok = _write(args.json / "summary.json", summary)
    if not json_ok:
        print(f"error: the JSON reports in {args.json} are incomplete", file=sys.stderr)
    if not plot_ok:
        print(f"error: the figures in {args.plot} are incomplete", file=sys.stderr)
    return 0 if json_ok and plot_ok and html_ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
