"""A report as one self-contained HTML page: words, figures (embedded PNG), numbers, settings, versions.

:func:`write_html` writes one page for one or several reports (``gym-litmus --html FILE``
puts every env and scenario of a run into one file, with a summary table and links at
the top); :func:`report_fragment` is one report's part of it, also what a notebook shows
(``report._repr_html_``). Nothing is loaded from elsewhere: the figures are PNGs in
``data:`` URIs and the style sheet is inline, so the file can be mailed or archived.
"""

from __future__ import annotations

import base64
import html
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from gym_litmus.errors import InvalidArgumentError, MissingDependencyError
from gym_litmus.report.words import (
    KAPPA_HEADING,
    LEARNABLE_HEADING,
    W_HEADING,
    fmt,
    learning_pays,
    opening,
    pct,
    sections,
)

if TYPE_CHECKING:
    from gym_litmus.report.findings import Findings as LitmusReport

__all__ = ["CAPTIONS", "report_fragment", "write_html"]

#: What each figure shows, in words (the caption under it).
CAPTIONS = {
    "kappa": (
        "Left: how much cheaper the oracle MPC, which knows every future disturbance, was in each simulated "
        "episode (delta = 1 - J_oracle / J_nominal); kappa is their mean. Right: kappa after each batch of "
        "scenarios, with its 95 % interval; sampling stops once a batch moves it by less than 0.001."
    ),
    "closed_loops": (
        "kappa's experiment: its first scenarios, replayed (the same J as kappa's): states and inputs over time of "
        "the nominal MPC (plans with no disturbance) and the oracle MPC (knows the future disturbances), on the "
        "model with the scenario's disturbance draws. Dash-dotted lines: the bounds."
    ),
    "plant_loops": (
        "The plant check's experiment: its first episodes on the real env, as they ran (the states are the model's "
        "state of each observation): the nominal MPC, the MPC that plans with the learnt correction and, where a "
        "true model was given, the MPC that plans with it, from the same initial states and env seeds. "
        "Dash-dotted lines: the bounds."
    ),
    "disturbances": (
        "The disturbance w_k that explains each recorded transition, against its step within the episode, and the "
        "box W the kappa loops draw from (red lines). Red points lie within 1 % of a bound: where a few of them set "
        "the box, the kappa loops draw disturbances the plant rarely has. Dashed: the 0.1 % and 99.9 % quantiles."
    ),
    "residuals": (
        "The one-step prediction error of the model against each state and input coordinate: what the learnability "
        "test (the RDC) looks at. A pattern means the error depends on state and input and can be learnt; a red line "
        "marks a detected bias (a mean offset), which is learnable too."
    ),
}
_ORDER = ("kappa", "closed_loops", "plant_loops", "disturbances", "residuals")

_STYLE = """
.litmus-report { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; line-height: 1.45;
  max-width: 1100px; color: #1d1d1f; }
.litmus-report h2 { margin-bottom: 0.3em; }
.litmus-report .verdict { font-size: 1.1em; padding: 0.8em 1em; border-left: 6px solid #888; background: #f4f4f6; }
.litmus-report .verdict-rl-recommended { border-color: #1f8a3b; }
.litmus-report .verdict-model-based-sufficient { border-color: #1f5f99; }
.litmus-report .verdict-rl-unlikely-to-help { border-color: #b06d00; }
.litmus-report .note { padding: 0.5em 1em; background: #fff3cd; border: 1px solid #e0c060; }
.litmus-report .warning { color: #8a1f1f; }
.litmus-report figure { margin: 1em 0; }
.litmus-report figure img { max-width: 100%; border: 1px solid #ddd; }
.litmus-report figcaption { font-size: 0.92em; color: #444; }
.litmus-report table { border-collapse: collapse; margin: 0.5em 0; }
.litmus-report td, .litmus-report th { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: left;
  vertical-align: top; }
.litmus-report th { background: #f0f0f3; }
"""


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def _figures(report: LitmusReport, dpi: int) -> list[tuple[str, str]]:
    """``(kind, base64 PNG)`` per figure, in reading order."""
    from gym_litmus.report.figures import plot, png

    out = []
    for kind in _ORDER:
        fig = plot(report, kind)
        out.append((kind, base64.b64encode(png(fig, dpi=dpi)).decode("ascii")))
    return out


def _table(rows: Sequence[tuple[str, object]]) -> str:
    body = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


def _numbers(report: LitmusReport) -> list[tuple[str, object]]:
    k, lr = report.knowledge, report.learnability
    rows: list[tuple[str, object]] = [
        ("verdict", report.verdict),
        ("the paper's verdict", report.paper_verdict),
        ("kappa (perfect foresight)", f"{pct(k.kappa)} (95 % CI {pct(k.ci_low)} to {pct(k.ci_high)})"),
    ]
    if report.learnable is not None:
        rows.append(("kappa_learnable (learnt correction, on the model)", pct(report.learnable.kappa)))
    if report.irreducible is not None:
        rows.append(("kappa_irreducible (foresight of what learning leaves)", pct(report.irreducible.kappa)))
    if report.plant is not None:
        p = report.plant
        rows.append(
            ("plant gain (learnt correction, real env)", f"{pct(p.gain)} (95 % CI {pct(p.ci_low)} to {pct(p.ci_high)})")
        )
        if p.true_gain is not None:
            rows.append(("true model's gain (real env)", pct(p.true_gain)))
        if learning_pays(report):
            rows.append(
                (
                    "the bar for an RL agent (J of the corrected MPC, real env)",
                    f'{fmt(p.learnt_cost)} (nominal MPC {fmt(p.nominal_cost)}): report.policy("corrected")',
                )
            )
    rows += [
        ("rho (dependence on state and input)", f"{fmt(lr.rho)} (shuffled: {fmt(lr.rho_null)})"),
        ("bias detected", "yes" if lr.bias_detected else "no"),
        ("kappa scenarios", f"{k.n_scenarios} ({'converged' if k.converged else 'not converged'})"),
        ("mean J nominal / oracle", f"{fmt(k.nominal_cost)} / {fmt(k.oracle_cost)}"),
    ]
    return rows


def _settings(report: LitmusReport) -> list[tuple[str, object]]:
    lr = report.learnability
    rows: list[tuple[str, object]] = [
        ("env", report.env_id or "(not registered)"),
        ("seed", report.seed),
        ("recorded episodes / transitions", f"{report.n_trajectories} / {report.n_samples}"),
        ("initial states set by", report.reset_method or "unknown"),
        ("W centre", report.w_center),
        ("W quantile trimmed", fmt(report.w_quantile)),
        ("kappa draws", report.w_sampling),
        ("kappa_irreducible draws", report.irreducible_sampling),
        ("kappa threshold", fmt(report.kappa_threshold)),
        ("rho threshold (excess over shuffled)", fmt(lr.rho_threshold)),
        ("bias |t| threshold", fmt(lr.bias_z)),
        ("residuals", lr.residuals),
        ("plant check episodes", report.plant.n_episodes if report.plant is not None else "no plant check"),
        ("MPC in compiled C", "yes" if report.jit else "no"),
    ]
    rows += [(f"time: {name}", f"{sec:.2f} s") for name, sec in report.timings.items()]
    return rows


def _lines_html(lines: list[str]) -> str:
    """Lines of :func:`gym_litmus.report.words.sections` as paragraphs, items (two leading spaces) as lists."""
    out: list[str] = []
    items: list[str] = []
    for line in [*lines, ""]:
        if line.startswith("  "):
            items.append(f"<li>{_e(line.strip())}</li>")
            continue
        if items:
            out.append("<ul>" + "".join(items) + "</ul>")
            items = []
        if line:
            out.append(f"<p>{_e(line)}</p>")
    return "".join(out)


def _anchor(label: str) -> str:
    return "report-" + re.sub(r"[^A-Za-z0-9]+", "-", label).strip("-").lower()


def report_fragment(
    report: LitmusReport,
    *,
    figures: bool | Literal["if-available"] = True,
    label: str | None = None,
    note: str | None = None,
    dpi: int = 80,
    style: bool = True,
) -> str:
    """One report as an HTML ``<section>``, by default with its own (scoped) style sheet.

    Args:
        report: The report.
        figures: Embed the figures (a report without figure data says it has none);
            ``"if-available"`` also leaves them out, saying so, where matplotlib is missing.
        label: The heading (default: ``LitmusReport for <env id>``).
        note: A line shown above the verdict (a smoke test's label).
        dpi: Resolution of the embedded PNGs.
        style: Include the style sheet (a notebook needs it; a page has it in its head).

    Raises:
        MissingDependencyError: ``figures=True`` and matplotlib is missing.
    """
    label = label or f"LitmusReport{f' for {report.env_id}' if report.env_id else ''}"
    parts = [f'<section class="litmus-report" id="{_e(_anchor(label))}">']
    if style:
        parts.append(f"<style>{_STYLE}</style>")
    parts.append(f"<h2>{_e(label)}</h2>")
    if note:
        parts.append(f'<p class="note">{_e(note)}</p>')
    parts.append(f'<p class="verdict verdict-{_e(report.verdict)}">{_e(opening(report))}</p>')
    if report.warnings:
        parts.append("<ul>" + "".join(f'<li class="warning">WARNING: {_e(w)}</li>' for w in report.warnings) + "</ul>")
    parts.append("<h3>Key numbers</h3>" + _table(_numbers(report)))
    if figures not in (True, False, "if-available"):
        raise InvalidArgumentError(f"figures must be True, False or 'if-available', got {figures!r}")
    imgs: list[tuple[str, str]] = []
    why_not = ""
    if figures is not False and report.figures is None:
        why_not = "This report has no figure data (it was not made by gym_litmus.check), so it has no figures."
    elif figures is True:
        imgs = _figures(report, dpi)
    elif figures == "if-available":
        try:
            imgs = _figures(report, dpi)
        except MissingDependencyError:
            why_not = "Figures need matplotlib: pip install gym-litmus[plot]."
    sect = dict(sections(report))
    # each figure next to the words about it (by heading: a calibration or a handover adds a section)
    place = {
        KAPPA_HEADING: ["kappa", "closed_loops", "plant_loops"],
        LEARNABLE_HEADING: ["residuals"],
        W_HEADING: ["disturbances"],
    }
    by_kind = dict(imgs)
    for heading, lines in sect.items():
        parts.append(f"<h3>{_e(heading)}</h3>{_lines_html(lines)}")
        for kind in place.get(heading, []):
            if kind in by_kind:
                parts.append(
                    f'<figure><img src="data:image/png;base64,{by_kind[kind]}" alt="{_e(kind)} figure">'
                    f"<figcaption>{_e(CAPTIONS[kind])}</figcaption></figure>"
                )
    if why_not:
        parts.append(f"<p><em>{_e(why_not)}</em></p>")
    parts.append("<h3>Settings</h3>" + _table(_settings(report)))
    parts.append("<h3>Versions</h3>" + _table(sorted(report.versions.items())))
    parts.append("</section>")
    return "\n".join(parts)


def write_html(
    reports: Sequence[LitmusReport],
    path: str | os.PathLike[str] | None = None,
    *,
    labels: Sequence[str] | None = None,
    title: str | None = None,
    note: str | None = None,
    dpi: int = 80,
) -> str:
    """One self-contained HTML page of ``reports`` (figures embedded), written to ``path`` if given.

    Args:
        reports: One report, or several (e.g. the scenarios of one ``gym-litmus`` run),
            each a section; several get a summary table with links first.
        path: The file to write (UTF-8); ``None`` only returns the page.
        labels: A heading per report (default: ``LitmusReport for <env id>``).
        title: The page title.
        note: A line shown at the top and above each verdict (a smoke test's label).
        dpi: Resolution of the embedded PNGs.

    Returns:
        The HTML text.

    Raises:
        InvalidArgumentError: No reports, or not one label per report.
        MissingDependencyError: matplotlib is missing (``pip install gym-litmus[plot]``).
        OSError: ``path`` cannot be written.
    """
    if not reports:
        raise InvalidArgumentError("reports must hold at least one LitmusReport")
    if labels is not None and len(labels) != len(reports):
        raise InvalidArgumentError(f"labels must have one entry per report ({len(reports)}), got {len(labels)}")
    names = list(labels) if labels is not None else [None] * len(reports)
    heads = [n or f"LitmusReport{f' for {r.env_id}' if r.env_id else ''}" for n, r in zip(names, reports, strict=True)]
    title = title or (heads[0] if len(reports) == 1 else "gym_litmus reports")
    body = []
    if len(reports) > 1:
        body.append(f'<section class="litmus-report"><h1>{_e(title)}</h1>')
        if note:
            body.append(f'<p class="note">{_e(note)}</p>')
        rows = "".join(
            f'<tr><td><a href="#{_e(_anchor(h))}">{_e(h)}</a></td><td>{_e(r.verdict)}</td><td>{_e(pct(r.kappa))}</td>'
            f"<td>{_e('-' if r.realisable_gain is None else pct(r.realisable_gain))}</td><td>{_e(fmt(r.rho))}</td></tr>"
            for h, r in zip(heads, reports, strict=True)
        )
        body.append(
            "<table><tr><th>report</th><th>verdict</th><th>kappa</th><th>learnt correction's gain</th><th>rho</th>"
            f"</tr>{rows}</table></section>"
        )
    body += [report_fragment(r, label=h, note=note, dpi=dpi, style=False) for h, r in zip(heads, reports, strict=True)]
    page = (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f'<meta name="viewport" content="width=device-width, initial-scale=1">\n<title>{_e(title)}</title>\n'
        f"<style>{_STYLE}</style>\n</head>\n<body>\n" + "\n".join(body) + "\n</body>\n</html>\n"
    )
    if path is not None:
        Path(path).write_text(page, encoding="utf-8")
    return page
