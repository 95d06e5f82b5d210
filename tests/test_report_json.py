"""The JSON form of a LitmusReport: strict both ways, versioned, and checked field by field on load."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import pytest

import gym_litmus
from gym_litmus import LitmusReport
from gym_litmus.errors import ReportFormatError


@pytest.fixture(scope="module")
def report() -> LitmusReport:
    """A real report of one scenario (so its standard errors are infinite), with the realisable split."""
    env = gym.make("gym_litmus/CartPole-v0", scenario="constant-bias")
    model = env.unwrapped.approx_model
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # one scenario is not meant to converge
        return gym_litmus.check(
            env,
            model,
            task=model.task.replace(n_steps=20),
            seed=0,
            n_trajectories=3,
            batch_size=1,
            min_batches=1,
            max_batches=1,
            n_workers=1,
            n_plant_episodes=2,
        )


def _refuse(literal: str) -> Any:
    raise AssertionError(f"{literal} is not JSON")


def _strict_loads(text: str) -> Any:
    """What a strict parser (JavaScript, Go, serde) makes of ``text``: no NaN or Infinity literals."""
    return json.loads(text, parse_constant=_refuse)


def _edited(report: LitmusReport, edit: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    d = json.loads(report.to_json())  # lenient, so that this also parses what older code wrote
    edit(d)
    return d


def test_to_json_is_strict_json(report: LitmusReport) -> None:
    text = report.to_json()
    assert _strict_loads(text)["knowledge"]["kappa"] == report.kappa
    assert _strict_loads(report.to_json(indent=None)) == _strict_loads(text)
    json.dumps(report.to_dict(), allow_nan=False)  # to_dict is JSON-ready as it stands


def test_single_scenario_report_round_trips_with_infinite_stderr(report: LitmusReport) -> None:
    assert report.n_scenarios == 1 and report.knowledge.stderr == math.inf and report.knowledge.ci_low == -math.inf
    assert report.learnable is not None and report.learnable.ci_high == math.inf
    d = _strict_loads(report.to_json())
    assert (d["knowledge"]["stderr"], d["knowledge"]["ci_low"]) == ("Infinity", "-Infinity")
    back = LitmusReport.from_json(report.to_json())
    assert back == report and back.knowledge.stderr == math.inf and back.verdict == report.verdict


def test_infinities_inside_tuples_and_optionals_round_trip(report: LitmusReport) -> None:
    assert report.w_concentration is not None
    conc = dataclasses.replace(report.w_concentration, tail_widening=(math.inf,) * len(report.W.lower))
    columns = tuple(dataclasses.replace(c, t_stat=math.inf) for c in report.learnability.columns)
    odd = dataclasses.replace(
        report, w_concentration=conc, learnability=dataclasses.replace(report.learnability, columns=columns)
    )
    text = odd.to_json()
    assert _strict_loads(text)["learnability"]["columns"][0]["t_stat"] == "Infinity"
    assert LitmusReport.from_json(text) == odd


def _set(*path: str | int, value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(d: dict[str, Any]) -> None:
        node: Any = d
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return edit


def _pop(*path: str) -> Callable[[dict[str, Any]], None]:
    def edit(d: dict[str, Any]) -> None:
        node: Any = d
        for key in path[:-1]:
            node = node[key]
        node.pop(path[-1])

    return edit


def _append_to_first_coef_row(d: dict[str, Any]) -> None:
    d["correction"]["coef"][0].append(0.0)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        pytest.param(
            _set("knowledge", "kappa", value="high"),
            r"^knowledge\.kappa: expected a finite number, got 'high'$",
            id="kappa-a-word",
        ),
        pytest.param(
            _set("knowledge", "kappa", value=math.nan), r"^knowledge\.kappa: expected a finite", id="kappa-nan"
        ),
        pytest.param(
            _set("knowledge", "kappa", value="Infinity"), r"^knowledge\.kappa: expected a finite", id="kappa-infinite"
        ),
        pytest.param(_set("knowledge", "stderr", value="NaN"), r"^knowledge\.stderr: ", id="stderr-nan"),
        pytest.param(_set("W", "lower", value="abc"), r"^W\.lower: expected an array, got 'abc'", id="W-lower-word"),
        pytest.param(_set("W", "lower", value=["abc"] * 4), r"^W\.lower\[0\]: expected a finite", id="W-lower-words"),
        pytest.param(_set("W", "lower", value=[1.0] * 4), r"^W: need finite lower <= upper", id="W-lower-above-upper"),
        pytest.param(_set("W", "lower", value=[0.0] * 3), r"^W: lower and upper must be 1-D of equal", id="W-lengths"),
        pytest.param(_pop("learnability", "rho"), r"^learnability\.rho: missing field", id="missing-nested"),
        pytest.param(_pop("w_conformance"), r"^w_conformance: missing field", id="missing-with-a-default"),
        pytest.param(_pop("options", "w_quantile"), r"^options\.w_quantile: missing", id="missing-read-option"),
        pytest.param(_set("options", "w_center", value=3), r"^options\.w_center: expected a string", id="option-type"),
        pytest.param(_set("knowledge", "kapa", value=0.1), r"^knowledge\.kapa: unknown field", id="unknown-nested"),
        pytest.param(_set("colour", value="red"), r"^colour: unknown field", id="unknown-top-level"),
        pytest.param(
            _set("knowledge", "n_scenarios", value=True),
            r"^knowledge\.n_scenarios: expected an integer, got True$",
            id="bool-for-int",
        ),
        pytest.param(
            _set("knowledge", "solver", "n_solves", value=False),
            r"^knowledge\.solver\.n_solves: expected an integer",
            id="bool-for-int-deep",
        ),
        pytest.param(
            _set("learnability", "columns", 0, "kind", value="noise"),
            r"^learnability\.columns\[0\]\.kind: expected one of 'zero', 'constant', 'random'",
            id="not-a-literal",
        ),
        pytest.param(_set("timings", "total", value=None), r"^timings\.total: expected a finite", id="dict-value"),
        pytest.param(_append_to_first_coef_row, r"^correction\.coef\[0\]: expected 4", id="coef-shape"),
    ],
)
def test_an_invalid_field_is_a_report_format_error_naming_it(
    report: LitmusReport, edit: Callable[[dict[str, Any]], None], match: str
) -> None:
    with pytest.raises(ReportFormatError, match=match):
        LitmusReport.from_dict(_edited(report, edit))


def test_an_int_is_a_float_but_a_bool_is_not(report: LitmusReport) -> None:
    back = LitmusReport.from_dict(_edited(report, _set("w_conformance", value=1)))
    assert back.w_conformance == 1.0 and isinstance(back.w_conformance, float)
    with pytest.raises(ReportFormatError, match=r"^options\.kappa_threshold: expected a finite number, got True$"):
        LitmusReport.from_dict(_edited(report, _set("options", "kappa_threshold", value=True)))


def test_a_nan_literal_is_refused_naming_its_field(report: LitmusReport) -> None:
    text = report.to_json()
    needle = f'"kappa": {json.dumps(report.kappa)}'
    assert text.count(needle) >= 1
    with pytest.raises(ReportFormatError, match=r"^knowledge\.kappa: NaN is not JSON"):
        LitmusReport.from_json(text.replace(needle, '"kappa": NaN', 1))
    with pytest.raises(ReportFormatError, match=r"^knowledge\.stderr: Infinity is not JSON"):
        LitmusReport.from_json(text.replace('"stderr": "Infinity"', '"stderr": Infinity', 1))


def test_the_schema_is_written_and_checked(report: LitmusReport) -> None:
    from gym_litmus.report.findings import SCHEMA_VERSION

    assert SCHEMA_VERSION == "gym_litmus.report/2" and report.to_dict()["schema"] == SCHEMA_VERSION
    with pytest.raises(
        ReportFormatError,
        match=r"^schema: expected 'gym_litmus\.report/2' \(or 'gym_litmus\.report/1'\), got 'gym_litmus\.report/3'",
    ):
        LitmusReport.from_dict(_edited(report, _set("schema", value="gym_litmus.report/3")))
    with pytest.raises(ReportFormatError, match=r"^schema: missing"):
        LitmusReport.from_dict(_edited(report, _pop("schema")))


def test_the_summary_is_derived_so_it_is_not_read_but_must_be_an_object(report: LitmusReport) -> None:
    other = "rl-recommended" if report.verdict != "rl-recommended" else "model-based-sufficient"
    assert LitmusReport.from_dict(_edited(report, _set("summary", "verdict", value=other))) == report
    with pytest.raises(ReportFormatError, match=r"^summary: expected an object"):
        LitmusReport.from_dict(_edited(report, _set("summary", value=3)))


def test_text_that_is_not_json_or_not_an_object_is_a_report_format_error() -> None:
    with pytest.raises(ReportFormatError, match="not JSON"):
        LitmusReport.from_json('{"schema": ')
    with pytest.raises(ReportFormatError, match=r"^report: expected an object"):
        LitmusReport.from_json("[1, 2]")


def test_a_report_of_schema_1_still_loads_with_its_options_gathered(report: LitmusReport) -> None:
    """/1 restated five options as fields; /2 keeps every option once, in ``options``."""
    old = report.to_dict()
    old["schema"] = "gym_litmus.report/1"
    five = ("w_center", "w_quantile", "w_sampling", "irreducible_sampling", "kappa_threshold")
    old.update({name: old["options"][name] for name in five})
    for added in ("options", "collection_mode", "model_fingerprint", "env_identity"):  # not in /1
        del old[added]
    back = LitmusReport.from_dict(old)
    assert isinstance(back, LitmusReport) and back.options == {name: report.options[name] for name in five}
    assert (back.verdict, back.kappa_threshold, back.w_sampling) == (
        report.verdict,
        report.kappa_threshold,
        report.w_sampling,
    )
