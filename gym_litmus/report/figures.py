"""Figures of a :class:`~gym_litmus.report.litmus_report.LitmusReport`: what the numbers come from, shown.

:func:`plot` (also ``report.plot(kind)``) draws one of :data:`PLOT_KINDS`:

- ``"closed_loops"``: states and inputs over time of the first kappa scenarios (3),
  nominal against oracle MPC on the model, with the input bounds (kappa's experiment);
- ``"plant_loops"``: the plant check's first episodes (3) on the real env, as they
  ran: the nominal MPC, the MPC with the learnt correction and, where a true model was
  given, the true-model MPC (the plant gain's experiment);
- ``"kappa"``: the histogram of the per-scenario cost reductions delta, and kappa after
  each batch with its 95 % interval and the threshold;
- ``"disturbances"``: per component, the identified ``w_k`` against the step within
  its episode, with the box W, so that the few transitions that set the box show;
- ``"residuals"``: the one-step prediction errors against each state and input
  coordinate (what the learnability test's RDC sees), with a detected bias marked.

They are drawn from the report alone (``report.figures`` and ``report.knowledge``), so
a report loaded from JSON draws the same figures. matplotlib is an optional dependency
(``pip install gym-litmus[plot]``), imported only when a figure is drawn; figures are
made without pyplot, so nothing is left open in a global figure manager.

Every string the figures draw (titles, labels, legend entries, notes) is drawn as plain
text (:data:`PLAIN_TEXT`: no mathtext, no LaTeX, whatever ``rcParams`` say), so a name or
unit of the model such as ``"$"`` or ``"x_{k}"`` shows as written instead of raising
matplotlib's ``ValueError``. Tick labels, which matplotlib formats itself, are left to it.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from gym_litmus.errors import InvalidArgumentError, InvalidTypeError, MissingDependencyError

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from gym_litmus.measure.learnability import ResidualColumn
    from gym_litmus.report.figure_data import ClosedLoopTrace, FigureData
    from gym_litmus.report.findings import Findings as LitmusReport

__all__ = ["PLOT_KINDS", "RESIDUAL_LABELS", "plot", "png", "residual_label"]

#: The figures :func:`plot` draws.
PLOT_KINDS: tuple[str, ...] = ("closed_loops", "plant_loops", "kappa", "disturbances", "residuals")
#: Line colour per controller, the same in every figure.
COLOURS = {"nominal": "C0", "oracle": "C1", "corrected": "C2", "true model": "C3", "learnt": "C2"}
#: Line style per controller.
STYLES = {"nominal": "-", "oracle": "--", "corrected": ":", "true model": "-", "learnt": ":"}
#: The plant check's controllers, in the order their costs are named.
PLANT_CONTROLLERS = ("nominal", "corrected", "true model")
#: ... and drawn: the corrected MPC on top, where it often lies on the true-model MPC's line.
_PLANT_DRAW_ORDER = ("nominal", "true model", "corrected")
#: Most residual components (rows) and coordinates (columns) in the residual figure.
MAX_RESIDUAL_ROWS, MAX_RESIDUAL_COLUMNS = 8, 10
#: Most disturbance components drawn.
MAX_DISTURBANCE_PANELS = 12
#: Text properties of every string drawn: shown as written (a ``$`` in a model's names and
#: units is not mathtext, and no LaTeX runs even with ``rcParams["text.usetex"]``).
PLAIN_TEXT: dict[str, Any] = {"parse_math": False, "usetex": False}


def _matplotlib() -> Any:
    """The ``matplotlib.figure`` module, or a clear error naming the extra to install."""
    try:
        import matplotlib.figure
    except ImportError as exc:
        raise MissingDependencyError(
            "the figures need matplotlib, which is not installed: pip install gym-litmus[plot]"
        ) from exc
    return matplotlib.figure


def _figure_data(report: LitmusReport) -> FigureData:
    if report.figures is None:
        raise InvalidArgumentError(
            "report has no figure data (report.figures is None: it was not made by gym_litmus.check, or by a "
            "version before figures); run the check again"
        )
    return report.figures


def _grid(ax: Axes | None, figsize: tuple[float, float]) -> tuple[Figure, Callable[..., np.ndarray]]:
    """A figure, and a function ``(nrows, ncols, sharex) -> 2-D array of Axes`` in it.

    Without ``ax`` a new figure of ``figsize``; with ``ax`` the panels take its place
    in its figure (the axes is replaced by a grid of as many as the kind needs).
    """
    mfig = _matplotlib()
    if ax is None:
        fig = mfig.Figure(figsize=figsize, layout="constrained")

        def make(nrows: int, ncols: int, sharex: bool | str = False, sharey: bool | str = False) -> np.ndarray:
            return np.asarray(fig.subplots(nrows, ncols, squeeze=False, sharex=sharex, sharey=sharey))

        return fig, make
    spec = ax.get_subplotspec() if hasattr(ax, "get_subplotspec") else None
    if spec is None:
        raise InvalidTypeError(
            f"ax must be a matplotlib Axes made by add_subplot or subplots (its place is split into the panels), "
            f"got {type(ax).__name__}"
        )
    fig = ax.figure

    def make_in(nrows: int, ncols: int, sharex: bool | str = False, sharey: bool | str = False) -> np.ndarray:
        if nrows == ncols == 1:
            return np.array([[ax]])
        sub = spec.subgridspec(nrows, ncols)
        ax.remove()
        out = np.empty((nrows, ncols), dtype=object)
        for i in range(nrows):
            for j in range(ncols):
                out[i, j] = fig.add_subplot(
                    sub[i, j], sharex=_shared(out, i, j, sharex, by_row=False), sharey=_shared(out, i, j, sharey, True)
                )
        return out

    return fig, make_in


def _shared(out: np.ndarray, i: int, j: int, share: bool | str, by_row: bool) -> Axes | None:
    """The axes that panel ``(i, j)`` shares an axis with (``True``: all; ``"col"``/``"row"``), if any."""
    if share is True and (i, j) != (0, 0):
        return out[0, 0]
    if share == "col" and i > 0 and not by_row:
        return out[0, j]
    if share == "row" and j > 0 and by_row:
        return out[i, 0]
    return None


def _legend(fig: Figure, handles: list[Any], labels: list[str]) -> None:
    """One legend for the whole figure, above the panels where the layout allows it."""
    constrained = type(fig.get_layout_engine()).__name__ == "ConstrainedLayoutEngine"
    loc = "outside lower center" if constrained else "lower center"
    _plain_legend(fig.legend(handles, labels, loc=loc, ncols=len(labels), fontsize=8, frameon=False))


def _plain_legend(legend: Any) -> None:
    """Draw a legend's entries as plain text (:data:`PLAIN_TEXT`): a legend takes no text properties."""
    for text in legend.get_texts():
        text.set_parse_math(False)
        text.set_usetex(False)


def _empty(axes: Axes, text: str) -> None:
    axes.text(0.5, 0.5, text, ha="center", va="center", wrap=True, transform=axes.transAxes, **PLAIN_TEXT)
    axes.set_axis_off()


def _trace_grid(
    fd: FigureData,
    ax: Axes | None,
    columns: tuple[int, ...],
    traces: Callable[[int], list[ClosedLoopTrace]],
    title: Callable[[int], str],
    suptitle: str,
    empty: str,
) -> Figure:
    """States and inputs over time, one column per scenario or episode, one line per controller's trace."""
    names = fd.names
    nx, nu = len(names.states), len(names.inputs)
    fig, make = _grid(ax, (3.6 * max(1, len(columns)) + 1, 1.5 * (nx + nu) + 1.2))
    if not columns:
        _empty(make(1, 1)[0, 0], empty)
        return fig
    axes = make(nx + nu, len(columns), sharex=True)
    for col, s in enumerate(columns):
        for trace in traces(s):
            X, U = np.asarray(trace.x).reshape(-1, nx), np.asarray(trace.u).reshape(-1, nu)
            t = np.arange(len(X)) * fd.dt
            style, colour = STYLES[trace.controller], COLOURS[trace.controller]
            for i in range(nx):
                axes[i, col].plot(t, X[:, i], style, color=colour, lw=1.2, label=trace.controller)
            for j in range(nu):
                axes[nx + j, col].step(t, U[:, j], style, where="post", color=colour, lw=1.0)
        for i in range(nx):
            for bounds in (fd.x_lb, fd.x_ub):
                if bounds is not None and bounds[i] is not None:
                    axes[i, col].axhline(bounds[i], color="0.4", ls="-.", lw=0.8)
        for j in range(nu):
            for bound in (fd.u_lb[j], fd.u_ub[j]):
                axes[nx + j, col].axhline(bound, color="0.4", ls="-.", lw=0.8, label="input bound")
        axes[0, col].set_title(title(s), fontsize=9, **PLAIN_TEXT)
        axes[-1, col].set_xlabel("time [s]", **PLAIN_TEXT)
    for i in range(nx):
        axes[i, 0].set_ylabel(names.state(i, unit=True), **PLAIN_TEXT)
    for j in range(nu):
        axes[nx + j, 0].set_ylabel(names.input(j, unit=True), **PLAIN_TEXT)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    handles += axes[nx, 0].get_legend_handles_labels()[0][-1:]
    labels += ["input bound"]
    _legend(fig, handles, labels)
    fig.suptitle(suptitle, fontsize=10, **PLAIN_TEXT)
    return fig


def _closed_loops(report: LitmusReport, ax: Axes | None) -> Figure:
    fd = _figure_data(report)

    def title(s: int) -> str:
        nominal, oracle = fd.trace(s, "nominal"), fd.trace(s, "oracle")
        if nominal is None or oracle is None:
            return f"scenario {s}"
        delta = 0.0 if nominal.cost == 0 else 1 - oracle.cost / nominal.cost
        return f"scenario {s}: J nominal {nominal.cost:.3g}\noracle {oracle.cost:.3g} ({_less(delta)})"

    return _trace_grid(
        fd,
        ax,
        fd.scenarios,
        lambda s: [t for c in ("nominal", "oracle") if (t := fd.trace(s, c)) is not None],
        title,
        "kappa's experiment: its first scenarios, on the model with the scenario's disturbances",
        "no closed loops replayed" + (f": {fd.traces_note}" if fd.traces_note else ""),
    )


def _plant_loops(report: LitmusReport, ax: Axes | None) -> Figure:
    fd = _figure_data(report)

    def title(e: int) -> str:
        parts = [f"{c} {t.cost:.3g}" for c in PLANT_CONTROLLERS if (t := fd.plant_trace(e, c)) is not None]
        return f"episode {e}: J " + ", ".join(parts[:2]) + ("\n" + ", ".join(parts[2:]) if parts[2:] else "")

    if report.plant is None:
        empty = "no plant check in this report (it ran with realisable=False or plant_check=False)"
    else:
        empty = "this report kept none of the plant check's episodes (it was written before they were kept)"
    return _trace_grid(
        fd,
        ax,
        fd.plant_episodes,
        lambda e: [t for c in _PLANT_DRAW_ORDER if (t := fd.plant_trace(e, c)) is not None],
        title,
        "The plant check's experiment: its first episodes on the real env, as they ran",
        empty,
    )


def _less(delta: float) -> str:
    """A relative cost reduction in words: ``"34.3 % less"`` (``"2.0 % more"`` when negative)."""
    return f"{abs(delta):.1%} {'less' if delta >= 0 else 'more'}".replace("%", " %")


def _interval(deltas: np.ndarray, n: int) -> tuple[float, float]:
    d = deltas[:n]
    if len(d) < 2:
        return (np.nan, np.nan)
    half = 1.96 * float(d.std(ddof=1)) / np.sqrt(len(d))
    return float(d.mean()) - half, float(d.mean()) + half


def _kappa(report: LitmusReport, ax: Axes | None) -> Figure:
    k = report.knowledge
    fig, make = _grid(ax, (10, 3.6))
    left, right = make(1, 2)[0]
    deltas = np.asarray(k.deltas, dtype=float)
    threshold = report.kappa_threshold
    if len(deltas):
        left.hist(deltas, bins=int(np.clip(np.sqrt(len(deltas)) * 2, 10, 40)), color="C0", alpha=0.75)
        left.axvline(k.kappa, color="k", lw=1.5, label=f"kappa = {k.kappa:.3f} (mean)")
        left.axvline(threshold, color="C3", ls="--", lw=1.2, label=f"threshold {threshold:g}")
        left.set_xlabel("delta = 1 - J_oracle / J_nominal, per scenario", **PLAIN_TEXT)
        left.set_ylabel("scenarios", **PLAIN_TEXT)
        left.set_title(f"{len(deltas)} scenarios, {k.n_negative} with delta < 0", fontsize=9, **PLAIN_TEXT)
        _plain_legend(left.legend(fontsize=8))
    else:
        _empty(left, "the per-scenario deltas are not in this report")
    history = np.asarray(k.history, dtype=float)
    batch = k.n_scenarios // max(1, len(history))
    n = batch * np.arange(1, len(history) + 1)
    right.plot(n, history, "o-", color="C0", ms=3, label="kappa")
    if len(deltas) == k.n_scenarios and len(history):
        band = np.array([_interval(deltas, int(m)) for m in n])
        right.fill_between(n, band[:, 0], band[:, 1], color="C0", alpha=0.2, label="95 % interval")
    right.axhline(threshold, color="C3", ls="--", lw=1.2, label=f"threshold {threshold:g}")
    right.set_xlabel("scenarios run", **PLAIN_TEXT)
    right.set_ylabel("kappa", **PLAIN_TEXT)
    right.set_title(
        f"kappa after each batch of {batch} ({'converged' if k.converged else 'NOT converged'})",
        fontsize=9,
        **PLAIN_TEXT,
    )
    _plain_legend(right.legend(fontsize=8))
    fig.suptitle(
        "Knowledge advantage: how much cheaper an MPC that knows the future disturbances is", fontsize=10, **PLAIN_TEXT
    )
    return fig


def _disturbances(report: LitmusReport, ax: Axes | None) -> Figure:
    fd = _figure_data(report)
    W = report.W
    nw = min(W.nw, MAX_DISTURBANCE_PANELS)
    ncols = min(max(nw, 1), 2 if nw <= 4 else 3)
    nrows = max(1, -(-nw // ncols))
    fig, make = _grid(ax, (5.0 * ncols, 2.6 * nrows + 1))
    axes = make(nrows, ncols)
    sample = fd.transitions
    if nw == 0:
        _empty(axes[0, 0], "the model has no disturbance input (nw = 0)")
        return fig
    w = np.asarray(sample.w, dtype=float)
    step = np.asarray(sample.step, dtype=float)
    conc = report.w_concentration
    for j in range(nrows * ncols):
        a = axes.flat[j]
        if j >= nw:
            a.set_axis_off()
            continue
        lo, hi = W.lower[j], W.upper[j]
        band = 0.01 * (hi - lo)
        at_bound = (w[:, j] <= lo + band) | (w[:, j] >= hi - band) if hi > lo else np.zeros(len(w), bool)
        a.scatter(step[~at_bound], w[~at_bound, j], s=3, color="C0", alpha=0.35, lw=0, label="identified w_k")
        a.scatter(step[at_bound], w[at_bound, j], s=12, color="C3", lw=0, label="within 1 % of a bound")
        a.axhline(lo, color="C3", lw=1.2, label="box W")
        a.axhline(hi, color="C3", lw=1.2)
        if fd.w_tail_low:
            a.axhline(fd.w_tail_low[j], color="0.4", ls="--", lw=0.8, label="0.1 % / 99.9 % quantiles")
            a.axhline(fd.w_tail_high[j], color="0.4", ls="--", lw=0.8)
        unit = fd.disturbance_units[j]
        a.set_ylabel(fd.disturbance_names[j] + (f" [{unit}]" if unit else ""), **PLAIN_TEXT)
        a.set_xlabel("step within its episode", **PLAIN_TEXT)
        title = f"W = [{_short(lo)}, {_short(hi)}]"
        if hi - lo <= 1e-12 * max(1.0, abs(lo), abs(hi)):
            title += ": no width (a constant, or none at all)"
        elif conc is not None:
            title += f"; {conc.n_at_lower[j]} / {conc.n_at_upper[j]} transitions at the bounds"
            if np.isfinite(conc.tail_widening[j]) and conc.tail_widening[j] > 1.05:
                title += f"; the 0.1 % most extreme widen it {conc.tail_widening[j]:.2g}x"
        a.set_title(title, fontsize=8, **PLAIN_TEXT)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    _legend(fig, handles, labels)
    fig.suptitle(
        f"Identified disturbances and the box W ({len(sample.rows)} of {sample.n_total} transitions shown)",
        fontsize=10,
        **PLAIN_TEXT,
    )
    return fig


def _short(v: float) -> str:
    """A number in 3 significant digits, 0 without a sign."""
    text = f"{v:.3g}"
    return "0" if float(text) == 0 else text


#: What a residual row's label says of its column, by (kind, biased): the learnability
#: test's ``"zero"``, ``"constant"`` and ``"random"`` (varies) in words a reader knows.
RESIDUAL_LABELS: dict[tuple[str, bool], str] = {
    ("zero", False): "exact: no error",
    ("constant", False): "constant, negligible",
    ("constant", True): "constant: a bias",
    ("random", False): "varies, no bias",
    ("random", True): "varies, with a bias",
}


def residual_label(column: ResidualColumn) -> str:
    """The residual figure's words for ``column``: whether its error varies and whether it has a bias.

    Raises:
        InvalidArgumentError: ``column.kind`` is not one the learnability test gives.
    """
    label = RESIDUAL_LABELS.get((column.kind, bool(column.biased)))
    if label is None:
        raise InvalidArgumentError(
            f"column.kind must be 'zero', 'constant' or 'random', got {column.kind!r} (biased={column.biased})"
        )
    return label


def _residuals(report: LitmusReport, ax: Axes | None) -> Figure:
    fd = _figure_data(report)
    lr = report.learnability
    names = fd.names
    sample = fd.transitions
    r = np.asarray(sample.r, dtype=float)
    z = np.asarray(sample.z, dtype=float)
    nr = min(len(fd.residual_names), MAX_RESIDUAL_ROWS)
    coords = [names.state(i, unit=True) for i in range(len(names.states))]
    coords += [names.input(j, unit=True) for j in range(len(names.inputs))]
    nz = min(len(coords), MAX_RESIDUAL_COLUMNS)
    fig, make = _grid(ax, (2.1 * nz + 1, 1.7 * nr + 1.2))
    axes = make(nr, nz, sharex="col", sharey="row")
    for i in range(nr):
        column = lr.columns[i] if i < len(lr.columns) else None
        for j in range(nz):
            a = axes[i, j]
            a.scatter(z[:, j], r[:, i], s=2, color="C0", alpha=0.3, lw=0)
            a.axhline(0.0, color="0.5", lw=0.6)
            if column is not None and column.biased:
                a.axhline(column.mean, color="C3", lw=1.4, label="bias (mean)")
            a.tick_params(labelsize=7)
            if i == nr - 1:
                a.set_xlabel(coords[j], fontsize=8, **PLAIN_TEXT)
        kind = "" if column is None else f"\n({residual_label(column)})"
        axes[i, 0].set_ylabel(f"error on {fd.residual_names[i]}{kind}", fontsize=8, **PLAIN_TEXT)
    cut = []
    if len(fd.residual_names) > nr:
        cut.append(f"first {nr} of {len(fd.residual_names)} errors")
    if len(coords) > nz:
        cut.append(f"first {nz} of {len(coords)} coordinates")
    what = "x_{k+1} - f(x_k, u_k, 0)" if lr.residuals == "state" else "y_{k+1} - g(f(x_k, u_k, 0))"
    fig.suptitle(
        f"One-step prediction errors {what} against state and input: rho {lr.rho:.3f}, null {lr.rho_null:.3f} "
        f"({len(sample.rows)} of {sample.n_total} transitions{'; ' + ', '.join(cut) if cut else ''})",
        fontsize=10,
        **PLAIN_TEXT,
    )
    return fig


_DRAW: dict[str, Callable[[LitmusReport, Any], Figure]] = {
    "closed_loops": _closed_loops,
    "plant_loops": _plant_loops,
    "kappa": _kappa,
    "disturbances": _disturbances,
    "residuals": _residuals,
}


def plot(report: LitmusReport, kind: str, ax: Axes | None = None) -> Figure:
    """Draw one figure of ``report``.

    Args:
        report: A report of :func:`gym_litmus.check` (or loaded from its JSON).
        kind: One of :data:`PLOT_KINDS`.
        ax: Draw into this figure's place of ``ax`` (an Axes made by ``add_subplot`` or
            ``subplots``), which is split into the panels the kind needs; ``None``
            (default) makes a new figure (not registered with pyplot).

    Returns:
        The matplotlib ``Figure`` (``ax.figure`` when ``ax`` is given).

    Raises:
        InvalidArgumentError: ``kind`` is not one of :data:`PLOT_KINDS`, or the report
            has no figure data.
        MissingDependencyError: matplotlib is not installed (``pip install gym-litmus[plot]``).
    """
    if kind not in _DRAW:
        raise InvalidArgumentError(f"kind must be one of {', '.join(map(repr, PLOT_KINDS))}, got {kind!r}")
    return _DRAW[kind](report, ax)


def png(figure: Figure, dpi: int = 90) -> bytes:
    """The PNG bytes of ``figure`` (rendered by matplotlib's Agg canvas, no display needed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(figure)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()
