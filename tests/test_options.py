"""The options of check() as public objects (issue 20): documented, validated, reachable from the CLI."""

from __future__ import annotations

import dataclasses
import warnings

import pytest

import gym_litmus
from gym_litmus import CheckOptions, ExecutionOptions, errors
from gym_litmus.cli import _parser, options_from_args
from gym_litmus.pipeline.options import field_docs


def _groups():
    return [type(getattr(CheckOptions(), f.name)) for f in dataclasses.fields(CheckOptions)]


@pytest.mark.parametrize("cls", [CheckOptions, ExecutionOptions, *_groups()], ids=lambda c: c.__name__)
def test_every_option_field_is_documented_where_it_is_declared(cls):
    docs = field_docs(cls)
    missing = [f.name for f in dataclasses.fields(cls) if len(docs.get(f.name, "")) < 10]
    assert not missing, f"{cls.__name__} fields without a docstring entry: {missing}"


def _a_value_other_than_the_default(name, default):
    """A valid value of option ``name`` that differs from ``default``, and its CLI spelling."""
    others = {
        "behaviour": ("random", ["random"]),
        "calibrate_params": (("a", "b"), ["a", "b"]),
        "identify": ("quadratic", ["quadratic"]),
        "w_center": ("zero", ["zero"]),
        "w_sampling": ("block", ["block"]),
        "irreducible_sampling": ("uniform", ["uniform"]),
        "solver": ("ipopt", ["ipopt"]),
        "loop": ("rti", ["rti"]),
        "residuals": ("output", ["output"]),
        "w_quantile": (0.01, ["0.01"]),
    }
    if name in others:
        return others[name]
    if isinstance(default, bool):
        return (not default), []
    if isinstance(default, int):
        return default + 1, [str(default + 1)]
    if isinstance(default, float):
        value = default / 2
        return value, [repr(value)]
    raise AssertionError(f"no test value for {name}")


@pytest.mark.parametrize("name", sorted(CheckOptions.flat_names()))
def test_every_option_is_reachable_from_the_cli(name):
    group = CheckOptions.flat_names()[name]
    default = getattr(getattr(CheckOptions(), group), name)
    value, spelled = _a_value_other_than_the_default(name, default)
    flag = "--" + name.replace("_", "-")
    if isinstance(default, bool):
        flag = flag if value else "--no-" + name.replace("_", "-")
    extra = ["--calibrate"] if name == "calibrate_params" else []
    args = _parser().parse_args([flag, *spelled, *extra])
    options, _ = options_from_args(args)
    assert getattr(getattr(options, group), name) == value


def test_of_routes_flat_names_to_their_groups_and_refuses_unknown_ones():
    options = CheckOptions.of(n_trajectories=7, tol=1e-4, plant_check=False)
    assert (options.collection.n_trajectories, options.kappa.tol, options.realisable.plant_check) == (7, 1e-4, False)
    assert options.replace(tol=1e-2).kappa.tol == 1e-2 and options.kappa.tol == 1e-4  # frozen: a copy
    with pytest.raises(errors.InvalidArgumentError, match="unknown option.*'n_trajectory'"):
        CheckOptions.of(n_trajectory=7)
    with pytest.raises(errors.InvalidArgumentError, match="tol"):
        CheckOptions.of(tol=-1.0)


def test_the_paper_preset_is_the_papers_test():
    paper = CheckOptions.paper()
    assert (paper.kappa.batch_size, paper.kappa.tol, paper.collection.n_trajectories) == (10, 1e-3, 50)
    assert (paper.identification.w_quantile, paper.kappa.w_sampling, paper.learnability.residuals) == (
        0.0,
        "uniform",
        "output",
    )
    assert paper.realisable.realisable is False


def test_flat_keywords_still_work_and_name_the_new_spelling(double_integrator):
    import gymnasium as gym
    from test_exact_model import NoiseFreeCart

    env = gym.wrappers.TimeLimit(NoiseFreeCart(), 40)
    new = gym_litmus.check(
        env,
        double_integrator,
        options=CheckOptions.of(n_trajectories=6),
        execution=ExecutionOptions(progress=False, jit=False),
    )
    with pytest.warns(DeprecationWarning, match=r"CheckOptions\.of\(n_trajectories=6\).*ExecutionOptions\("):
        old = gym_litmus.check(env, double_integrator, n_trajectories=6, progress=False, jit=False)
    assert old == new


def test_a_wrong_options_object_or_keyword_is_a_typed_error(double_integrator):
    import gymnasium as gym
    from test_exact_model import NoiseFreeCart

    env = gym.wrappers.TimeLimit(NoiseFreeCart(), 40)
    with pytest.raises(errors.InvalidTypeError, match="options must be a CheckOptions"):
        gym_litmus.check(env, double_integrator, options={"n_trajectories": 6})
    with pytest.raises(errors.InvalidTypeError, match="execution must be an ExecutionOptions"):
        gym_litmus.check(env, double_integrator, execution=CheckOptions())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        with pytest.raises(errors.InvalidArgumentError, match="unknown keyword.*'n_trajectory'"):
            gym_litmus.check(env, double_integrator, n_trajectory=6)


def test_the_cli_help_lists_every_option_and_renders(capsys):
    with pytest.raises(SystemExit) as done:
        _parser().parse_args(["--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    missing = [n for n in CheckOptions.flat_names() if "--" + n.replace("_", "-") not in out]
    assert not missing and ":func:" not in out and "``" not in out


def test_the_sb3_gate_takes_the_same_objects_and_warns_only_about_flat_options():
    pytest.importorskip("stable_baselines3")
    from gym_litmus.sb3 import LitmusCallback

    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        gate = LitmusCallback(None, seed=3, options=CheckOptions.of(n_trajectories=4), task=None)
    assert gate.check_options["options"].collection.n_trajectories == 4 and gate.check_options["seed"] == 3
    with pytest.warns(
        DeprecationWarning, match="LitmusCallback's flat check keywords are deprecated \\(n_trajectories"
    ):
        LitmusCallback(None, n_trajectories=4)
