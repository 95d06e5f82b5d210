"""Figures, the readable text and the HTML report of a LitmusReport, also after a JSON round trip."""

from __future__ import annotations

import base64
import dataclasses
import html.parser
import re
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import gym_litmus
from gym_litmus import LitmusReport
from gym_litmus.errors import InvalidArgumentError, MissingDependencyError
from gym_litmus.report.figure_data import MAX_POINTS, _sample_rows
from gym_litmus.report.figures import PLOT_KINDS

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402


@pytest.fixture(scope="module")
def report() -> LitmusReport:
    """A small constant-bias check: a learnt correction (three controllers), a bias, several kappa batches."""
    env = gym.make("gym_litmus/CartPole-v0", scenario="constant-bias")
    model = env.unwrapped.approx_model
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym_litmus.check(
            env,
            model,
            task=model.task.replace(n_steps=30),
            seed=0,
            n_trajectories=4,
            batch_size=2,
            min_batches=2,
            max_batches=3,
            n_workers=1,
            n_plant_episodes=2,
            progress=False,
        )


@pytest.fixture(scope="module")
def loaded(report: LitmusReport) -> LitmusReport:
    return LitmusReport.from_json(report.to_json())


@pytest.fixture(params=["report", "loaded"])
def either(request: pytest.FixtureRequest, report: LitmusReport, loaded: LitmusReport) -> LitmusReport:
    return report if request.param == "report" else loaded


def _panels(fig: Figure) -> list:
    return [a for a in fig.axes if a.get_visible() and a.axison]


def test_import_gym_litmus_does_not_import_matplotlib() -> None:
    code = "import sys, gym_litmus; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "False"


def test_figure_data_round_trips_and_stays_out_of_equality(report: LitmusReport, loaded: LitmusReport) -> None:
    assert report.figures is not None and loaded.figures == report.figures
    assert dataclasses.replace(report, figures=None) == report
    sample = report.figures.transitions
    assert sample.n_total == report.n_samples and len(sample.rows) <= MAX_POINTS
    assert report.knowledge.deltas and len(report.knowledge.deltas) == report.n_scenarios
    assert report.kappa == pytest.approx(np.mean(report.knowledge.deltas), abs=1e-15)


def test_replayed_closed_loops_are_the_kappa_scenarios(report: LitmusReport) -> None:
    fd = report.figures
    assert fd is not None and fd.traces_note == "" and fd.scenarios == (0, 1, 2)
    assert all([t.controller for t in fd.traces if t.scenario == s] == ["nominal", "oracle"] for s in fd.scenarios)
    for s in fd.scenarios:
        nominal, oracle = fd.trace(s, "nominal"), fd.trace(s, "oracle")
        # the stepwise replay gives the compiled loops' J to round-off: the same scenario seeds
        assert 1 - oracle.cost / nominal.cost == pytest.approx(report.knowledge.deltas[s], abs=1e-6)
        assert np.asarray(nominal.x).shape == (30, 4) and np.asarray(nominal.u).shape == (30, 1)


def test_plant_traces_are_the_plant_checks_episodes(report: LitmusReport) -> None:
    # the figure of the plant check shows the episodes whose J the plant gain is made of, not a replay
    fd, p = report.figures, report.plant
    assert fd is not None and p is not None and report.correction is not None and not report.correction.null
    assert fd.plant_episodes == (0, 1)  # n_plant_episodes=2, fewer than N_TRACES
    for controller, mean in (("nominal", p.nominal_cost), ("corrected", p.learnt_cost)):
        costs = [fd.plant_trace(e, controller).cost for e in fd.plant_episodes]
        assert np.mean(costs) == pytest.approx(mean, rel=1e-12)
    trace = fd.plant_trace(0, "corrected")
    x, u = np.asarray(trace.x), np.asarray(trace.u)
    assert x.shape == (30, 4) and u.shape == (30, 1)
    assert np.all(np.abs(u) <= 10.0)  # what the env was given: clipped to the input bounds
    # the cost is the task's J of exactly these states and inputs (to the 4 digits the trace keeps)
    task = report.handover.task
    stage = task.stage_cost_function(4, 1)
    J = float(np.sum(np.asarray(stage.map(len(x))(x.T, u.T))))
    assert J == pytest.approx(trace.cost, rel=1e-2)
    assert fd.plant_trace(0, "nominal").x != trace.x  # the two controllers differ on the same episode


def test_plant_loops_figure(either: LitmusReport) -> None:
    fig = either.plot("plant_loops")
    panels = _panels(fig)
    assert len(panels) == (4 + 1) * 2  # (states + inputs) x kept episodes
    assert [line.get_label() for line in panels[0].get_lines()][:2] == ["nominal", "corrected"]  # no true model given
    assert "episode 0: J nominal" in panels[0].get_title() and "real env" in fig.get_suptitle()
    # without a plant check the figure says why it is empty
    fd = dataclasses.replace(either.figures, plant_traces=())
    none = dataclasses.replace(either, plant=None, figures=fd).plot("plant_loops")
    assert "no plant check" in none.axes[0].texts[0].get_text()


def test_a_report_from_before_the_plant_traces_loads_and_draws(report: LitmusReport) -> None:
    import json

    d = json.loads(report.to_json())
    del d["figures"]["plant_traces"]  # older reports kept none, and replayed a "learnt" loop instead
    d["figures"]["traces"].append({**d["figures"]["traces"][0], "controller": "learnt"})
    old = LitmusReport.from_json(json.dumps(d))
    assert old.figures.plant_traces == () and old.figures.trace(0, "learnt") is not None
    labels = [line.get_label() for line in _panels(old.plot("closed_loops"))[0].get_lines()]
    assert "learnt" not in labels  # an experiment no number of the report measured is not drawn
    assert "kept none" in old.plot("plant_loops").axes[0].texts[0].get_text()


def test_the_sample_keeps_the_extremes() -> None:
    rng = np.random.default_rng(0)
    w = rng.normal(size=(10_000, 3))
    rows = _sample_rows([w], len(w), np.random.default_rng(1), 500)
    assert len(rows) == 500 and np.all(np.diff(rows) > 0)
    for j in range(3):
        assert int(np.argmin(w[:, j])) in rows and int(np.argmax(w[:, j])) in rows
    again = _sample_rows([w], len(w), np.random.default_rng(1), 500)
    assert np.array_equal(rows, again)  # from the seed alone


def test_closed_loops_figure(either: LitmusReport) -> None:
    fig = either.plot("closed_loops")
    assert isinstance(fig, Figure)
    panels = _panels(fig)
    assert len(panels) == (4 + 1) * 3  # (states + inputs) x scenarios
    labels = [line.get_label() for line in panels[0].get_lines()]
    assert labels[:2] == ["nominal", "oracle"] and "learnt" not in labels
    assert "kappa's experiment" in fig.get_suptitle()
    u_name = either.names.inputs[0]  # the model's name for its input ("force" for the cart pole)
    u_axes = [a for a in panels if a.get_ylabel().startswith(u_name)]
    bounds = sorted({line.get_ydata()[0] for line in panels[-1].get_lines() if line.get_label() == "input bound"})
    assert bounds == [-10.0, 10.0] and u_axes


def test_kappa_figure(either: LitmusReport) -> None:
    fig = either.plot("kappa")
    hist, history = _panels(fig)
    assert sum(p.get_height() for p in hist.patches) == either.n_scenarios
    line = next(line for line in history.get_lines() if line.get_label() == "kappa")
    np.testing.assert_allclose(line.get_ydata(), either.knowledge.history)
    assert any(isinstance(c, PolyCollection) for c in history.collections)  # the interval band
    threshold = [line for line in history.get_lines() if "threshold" in str(line.get_label())]
    assert threshold and threshold[0].get_ydata()[0] == either.kappa_threshold


def test_disturbances_figure(either: LitmusReport) -> None:
    fig = either.plot("disturbances")
    panels = _panels(fig)
    assert len(panels) == either.W.nw
    for j, a in enumerate(panels):
        box = sorted(line.get_ydata()[0] for line in a.get_lines() if line.get_color() == "C3")
        assert box == pytest.approx(sorted((either.W.lower[j], either.W.upper[j])))
        names = either.names
        assert a.get_ylabel() == f"w on {names.states[j]} [{names.state_units[j]}]"  # e.g. "w on x [m]"


def test_residuals_figure_marks_the_bias(either: LitmusReport) -> None:
    fig = either.plot("residuals")
    panels = np.array(_panels(fig)).reshape(4, 5)
    biased = [c.index for c in either.learnability.columns if c.biased]
    assert biased == [3]
    for i in range(4):
        marks = [line for line in panels[i, 0].get_lines() if line.get_label() == "bias (mean)"]
        assert len(marks) == (1 if i == 3 else 0)
    assert marks[0].get_ydata()[0] == pytest.approx(either.learnability.columns[3].mean)
    assert len(panels[0, 0].collections[0].get_offsets()) == len(either.figures.transitions.rows)


def test_a_figure_can_take_the_place_of_an_axes(report: LitmusReport) -> None:
    fig = Figure()
    ax = fig.add_subplot(1, 2, 2)
    assert report.plot("kappa", ax=ax) is fig
    assert ax not in fig.axes and len(fig.axes) == 2
    with pytest.raises(gym_litmus.LitmusError, match="ax must be a matplotlib Axes"):
        report.plot("kappa", ax="not an axes")


def test_an_unknown_kind_names_the_kinds(report: LitmusReport) -> None:
    kinds = "'closed_loops', 'plant_loops', 'kappa', 'disturbances'"
    with pytest.raises(InvalidArgumentError, match=f"kind must be one of {kinds}"):
        report.plot("histogram")
    with pytest.raises(InvalidArgumentError, match="no figure data"):
        dataclasses.replace(report, figures=None).plot("closed_loops")


def test_without_matplotlib_the_error_says_what_to_install(
    report: LitmusReport, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # import fails as if not installed
    with pytest.raises(MissingDependencyError, match=r"pip install gym-litmus\[plot\]"):
        report.plot("kappa")
    with pytest.raises(ImportError):  # also an ImportError, as a caller would expect
        report.to_html()
    assert "pip install gym-litmus[plot]" in report._repr_html_()  # a notebook still shows the numbers


def test_str_opens_with_plain_sentences_and_prints_no_minus_zero(either: LitmusReport) -> None:
    text = str(either)
    lines = text.splitlines()
    assert lines[0] == "LitmusReport for gym_litmus/CartPole-v0"
    assert lines[1].startswith("  Verdict: ")
    assert either.headline.startswith("Verdict: ") and either.headline.count(". ") <= 3
    assert "kappa" in text and "rho" in text
    assert not re.search(r"(?<![\w.])-0(\.0*)?(?![.\d\w])", text), "a zero printed with a sign"
    assert "omega: the same 0.005 rad/s at every step: a bias, learnable" in text  # the model's name and unit
    for old in ("QPs off the Riccati path", "r[0]:", "p=", "[-0, -0]"):
        assert old not in text


class _Balance(html.parser.HTMLParser):
    """Checks that every element is closed in order (void elements aside) and collects the images."""

    VOID = {"meta", "img", "br", "hr", "link", "input"}

    def __init__(self) -> None:
        super().__init__()
        self.stack: list[str] = []
        self.images: list[str] = []
        self.errors: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "img":
            self.images.append(dict(attrs).get("src") or "")
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag: str) -> None:
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()


def _parse(page: str) -> _Balance:
    parser = _Balance()
    parser.feed(page)
    parser.close()
    assert not parser.errors and not parser.stack, (parser.errors, parser.stack)
    return parser


def _pngs(parser: _Balance) -> list[bytes]:
    prefix = "data:image/png;base64,"
    assert all(src.startswith(prefix) for src in parser.images)
    return [base64.b64decode(src[len(prefix) :]) for src in parser.images]


def test_html_report_is_well_formed_and_embeds_every_figure(report: LitmusReport, tmp_path) -> None:
    path = tmp_path / "report.html"
    page = report.to_html(path)
    assert path.read_text(encoding="utf-8") == page
    assert page.startswith("<!DOCTYPE html>") and "http" not in re.sub(r"data:image/png;base64,[^\"]+", "", page)
    pngs = _pngs(_parse(page))
    assert len(pngs) == len(PLOT_KINDS) and all(p.startswith(b"\x89PNG\r\n\x1a\n") for p in pngs)
    assert report.headline.split(". ")[0] in page
    for needle in ("Settings", "Versions", "casadi", "kappa threshold"):
        assert needle in page


def test_one_page_for_several_reports_links_each(report: LitmusReport, loaded: LitmusReport) -> None:
    from gym_litmus.report.html import write_html

    page = write_html([report, loaded], labels=["first run", "second run"], note="smoke test")
    parser = _parse(page)
    assert len(_pngs(parser)) == 2 * len(PLOT_KINDS)
    assert 'href="#report-first-run"' in page and 'id="report-second-run"' in page
    assert page.count("smoke test") == 3  # at the top and above each verdict
    with pytest.raises(InvalidArgumentError, match="labels must have one entry per report"):
        write_html([report], labels=["a", "b"])


def test_notebook_html_is_a_well_formed_fragment(report: LitmusReport) -> None:
    fragment = report._repr_html_()
    assert fragment.startswith('<section class="litmus-report"')
    assert len(_pngs(_parse(fragment))) == len(PLOT_KINDS)


def _variants(report: LitmusReport) -> dict[str, LitmusReport]:
    paper = dataclasses.replace(report, correction=None, learnable=None, irreducible=None, plant=None)
    high = dataclasses.replace(report.knowledge, kappa=0.5, ci_low=0.4, ci_high=0.6)
    no_bias = dataclasses.replace(
        report.learnability,
        columns=tuple(dataclasses.replace(c, biased=False) for c in report.learnability.columns),
    )
    assert report.irreducible is not None and report.plant is not None
    return {
        "as measured": report,
        "paper's test": paper,
        "paper's test, not learnable": dataclasses.replace(paper, knowledge=high, learnability=no_bias),
        "split, nothing realisable": dataclasses.replace(
            report,
            plant=dataclasses.replace(report.plant, gain=0.01),
            irreducible=dataclasses.replace(report.irreducible, kappa=0.3),
        ),
        "not converged": dataclasses.replace(report, knowledge=dataclasses.replace(report.knowledge, converged=False)),
    }


@pytest.mark.parametrize(
    "case",
    ["as measured", "paper's test", "paper's test, not learnable", "split, nothing realisable", "not converged"],
)
def test_the_opening_says_the_verdict_what_it_means_and_the_number(report: LitmusReport, case: str) -> None:
    from gym_litmus.report.words import _VERDICT_WORDS, pct

    r = _variants(report)[case]
    text = r.headline
    assert text.startswith(f"Verdict: {_VERDICT_WORDS[r.verdict]}.")
    assert "10 % threshold" in text
    number = r.realisable_gain if r.irreducible is not None else r.kappa
    if r.verdict == "rl-unlikely-to-help" and r.irreducible is not None:
        number = r.irreducible.kappa
    # a negative gain reads "raises the cost by x %"
    assert pct(number) in text or (number < 0 and f"raises the cost by {pct(-number)}" in text)
    assert ("Provisional" in text) == (not r.knowledge.converged or r.irreducible_unsettled)
    assert ("kappa_irreducible's side of the threshold" in text) == r.irreducible_unsettled
    assert str(r).splitlines()[1].strip().startswith("Verdict:")


def test_a_report_without_figure_data_still_makes_a_page(report: LitmusReport) -> None:
    page = dataclasses.replace(report, figures=None).to_html()
    parser = _parse(page)
    assert not parser.images and "has no figure data" in page


def test_numbers_that_round_to_zero_print_without_a_sign() -> None:
    from gym_litmus.report.words import fixed, fmt, pct

    assert (fmt(-0.0), fmt(-1e-4, 1), fmt(-0.0123)) == ("0", "-0.0001", "-0.0123")
    assert (pct(-1e-5), pct(0.1234), pct(-0.02)) == ("0 %", "12.3 %", "-2.0 %")
    assert (fixed(-0.001), fixed(-0.02), fixed(0.999)) == ("0.00", "-0.02", "1.00")
    assert fmt(float("inf")) == "infinite"


def test_residual_rows_say_in_words_whether_the_error_varies_and_has_a_bias(either: LitmusReport) -> None:
    from gym_litmus.measure.learnability import ResidualColumn
    from gym_litmus.report.figures import residual_label

    panels = np.array(_panels(either.plot("residuals"))).reshape(4, 5)
    labels = [panels[i, 0].get_ylabel() for i in range(4)]
    assert not any("random" in label for label in labels), labels  # the test's word for "varies"
    columns = either.learnability.columns
    assert [label.splitlines()[-1] for label in labels] == [f"({residual_label(c)})" for c in columns]
    assert labels[3].endswith("a bias)")  # omega's constant bias, the only one
    assert not any(label.endswith("a bias)") for label in labels[:3]), labels
    cases = [("zero", False), ("constant", False), ("constant", True), ("random", False), ("random", True)]
    words = [residual_label(ResidualColumn(0, kind, 0.1, 0.0, None, biased)) for kind, biased in cases]
    assert words == [
        "exact: no error",
        "constant, negligible",
        "constant: a bias",
        "varies, no bias",
        "varies, with a bias",
    ]
    with pytest.raises(InvalidArgumentError, match="column.kind must be .* got 'noise'"):
        residual_label(ResidualColumn(0, "noise", 0.1, 0.2, None, False))  # type: ignore[arg-type]
