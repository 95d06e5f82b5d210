"""A report in words: what ``str(report)`` prints and the HTML report shows.

:func:`opening` is the two or three sentences a reader needs for the decision: the
verdict, what it means, and the one number behind it. :func:`sections` gives the rest,
each figure with words a control engineer who has not read the paper can follow.
Numbers are printed without a sign when they round to zero, and with the model's
units where it gives them (:mod:`gym_litmus.model.names`).
"""

from __future__ import annotations

import math
import textwrap
from typing import TYPE_CHECKING

from gym_litmus.measure.knowledge import DECISION_CLIP
from gym_litmus.report.format import change_interval, cost_change, fixed, fmt, pct
from gym_litmus.runtime.wording import counted

if TYPE_CHECKING:
    from gym_litmus.measure.learnability import ResidualColumn
    from gym_litmus.model.names import VariableNames
    from gym_litmus.report.findings import Findings as LitmusReport

__all__ = [
    "HANDOVER_HEADING",
    "KAPPA_HEADING",
    "LEARNABLE_HEADING",
    "W_HEADING",
    "learning_pays",
    "opening",
    "sections",
    "text",
]

#: Width of the printed report.
WIDTH = 110
#: The headings of the sections the HTML report puts figures beside.
KAPPA_HEADING, LEARNABLE_HEADING, W_HEADING = (
    "What knowing more is worth",
    "Is the model's error learnable?",
    "What the disturbances look like",
)
#: The heading of the section on the fix a report hands over (where learning pays).
HANDOVER_HEADING = "The fix, handed over: the bar for an RL agent"

_VERDICT_WORDS = {
    "model-based-sufficient": "model-based control is sufficient; training RL is not worth it",
    "rl-unlikely-to-help": "RL is unlikely to help",
    "rl-recommended": "RL is worth training",
    "model-based-sufficient-after-calibration": (
        "model-based control is sufficient once the model's parameters are calibrated; training RL is not worth it"
    ),
}
_RESET_WORDS = {
    "options": "through reset(options={'initial_state': x0})",
    "reset_fn": "through your reset_fn",
    "state-attribute": "by setting env.unwrapped.state",
    "mujoco-set_state": "through MuJoCo's set_state",
    "none": "not: the env could not be put into a requested initial state",
}
_TIMING_WORDS = {
    "check_model": "pre-flight",
    "collect": "collecting data",
    "identify": "identifying W",
    "kappa": "kappa loops",
    "rho": "learnability",
    "fit": "residual fit",
    "realisable": "learnt correction",
    "plant": "plant check",
    "plant_searched": "plant check with a planner that searches",
    "figures": "figure data",
}


def _ci(low: float, high: float) -> str:
    if not (math.isfinite(low) and math.isfinite(high)):
        return "95 % interval undefined: too few samples"
    return f"95 % CI {pct(low)} to {pct(high)}"


def _unit(names: VariableNames, i: int) -> str:
    unit = names.state_units[i] if i < len(names.state_units) else ""
    return f" {unit}" if unit else ""


def opening(report: LitmusReport) -> str:
    """Two or three sentences: the verdict, what it means for the decision, and the number behind it."""
    if report.calibration is not None and report.calibrated is not None:
        inner = opening(report.calibrated)
        inner = inner[len(f"Verdict: {_VERDICT_WORDS[report.calibrated.verdict]}. ") :]
        fitted = report.calibration.describe()
        if report.verdict == "model-based-sufficient-after-calibration":
            how = (
                f"The model as given left a gap ({report.uncalibrated_verdict}); fitted to the recorded data "
                f"({fitted}), it does not: use MPC with these values."
            )
        else:
            how = f"With its parameters fitted to the recorded data ({fitted}):"
        return f"Verdict: {_VERDICT_WORDS[report.verdict]}. {how} {inner}"
    k = report.knowledge
    verdict = report.verdict
    threshold = pct(report.kappa_threshold, 0)
    head = f"Verdict: {_VERDICT_WORDS[verdict]}."
    gain = report.realisable_gain
    if gain is None or report.irreducible is None:  # the paper's test alone
        ci = _ci(k.ci_low, k.ci_high)
        foresight = f"An MPC that knew every future disturbance would cut the cost by {pct(k.kappa)} ({ci})"
        if verdict == "model-based-sufficient":
            body = f"{foresight}: below the {threshold} threshold, not enough to justify training RL."
        elif verdict == "rl-recommended":
            what = "has a constant bias" if report.bias_detected else "depends on the state and input"
            body = (
                f"{foresight}, above the {threshold} threshold, and the model's error {what}, so a learner can pick "
                "it up: training RL is likely to pay."
            )
        else:
            body = (
                f"{foresight}, above the {threshold} threshold, but the model's error behaves like noise that does not "
                "depend on the state or input: no learner, RL included, can predict it."
            )
    else:
        where = "on the real env" if report.plant is not None else "on the model"
        src = report.realisable_plant if report.plant is not None else report.learnable
        ci = "" if src is None else f" ({change_interval(gain, src.ci_low, src.ci_high)})"
        if report.plant_searched is not None:
            ci += ", planned by an MPC that searches, because the check's own MPC fails on the learnt model"
        irr = report.irreducible.kappa
        nothing = report.correction is not None and report.correction.null
        learnt = (
            "Nothing in the model's error could be learnt from the state and input"
            if nothing
            else f"A correction learnt from the recorded data {cost_change(gain)} {where}{ci}"
        )
        lost = report.learnt_lost
        if lost and not nothing:
            learnt += f", because it loses the system in {lost} (their cost passed the bound of a runaway loop)"
        if verdict == "rl-recommended":
            body = (
                f"{learnt}: above the {threshold} threshold, so learning from state and input data pays here "
                "(an RL agent, or an MPC with a learnt model)."
            )
        elif report.loops_distrusted or report.plant_searched is not None:
            body = f"{learnt}: below the {threshold} threshold, not enough to justify training RL."
        elif verdict == "rl-unlikely-to-help":
            body = (
                f"{learnt}; an MPC that knew the future of what is left would cut the cost by {pct(irr)}, above the "
                f"{threshold} threshold, but that part cannot be predicted from the state and input, so no learner, "
                "RL included, can realise it."
            )
        else:
            cut = f"cut the cost by only {pct(irr)}" if irr >= 0 else f"not cut the cost (kappa_irreducible {pct(irr)})"
            body = (
                f"{learnt}, and even an MPC that knew every future disturbance that learning leaves would {cut}: "
                f"below the {threshold} threshold, not enough to justify training RL."
            )
    out = f"{head} {body}"
    if report.loops_distrusted:
        out += (
            f" The paper's kappa ({pct(k.kappa)}) is not meaningful here: its simulated loops do not represent this "
            "plant (see the warnings), so the verdict rests on the gain measured on the real env."
        )
    if report.planner_fails_on_correction and verdict != "rl-recommended" and report.plant_searched is None:
        out += (
            " Doubtful: the MPC that plans with the learnt correction fails on the learnt model itself (see the "
            "warnings), so this check cannot measure what learning would realise, and an RL agent may still gain "
            f"(the paper's kappa is {pct(k.kappa)})."
        )
    if not k.converged and not report.loops_distrusted:
        out += (
            f" Provisional: kappa had not settled after {counted(k.n_scenarios, 'scenario')} (the batch limit was "
            "reached), so rerun with more batches before acting on it."
        )
    if report.irreducible_unsettled and report.irreducible is not None:
        out += (
            " Provisional: the verdict rests on kappa_irreducible's side of the threshold, and it had neither "
            f"settled nor decided its side after {counted(report.irreducible.n_scenarios, 'scenario')} (the batch "
            "limit was reached), so rerun with more batches before acting on it."
        )
    return out


def _kappa_lines(report: LitmusReport) -> list[str]:
    k = report.knowledge
    n_batches = len(k.history)
    batch = k.n_scenarios // max(1, n_batches)
    settled = (
        f"kappa settled after {counted(n_batches, 'batch', 'batches')} of {counted(batch, 'scenario')}"
        if k.converged
        else f"kappa did NOT settle within {counted(n_batches, 'batch', 'batches')} of {counted(batch, 'scenario')}"
    )
    worse = (
        "foresight never cost more"
        if k.n_negative == 0
        else f"in {counted(k.n_negative, 'scenario')} foresight cost more (an MPC is not optimal for the whole episode)"
    )
    lines = [
        f"Perfect foresight (the paper's kappa): {pct(k.kappa)} ({_ci(k.ci_low, k.ci_high)}; threshold "
        f"{pct(report.kappa_threshold, 0)}). Over {counted(k.n_scenarios, 'simulated episode')} on the model, with "
        f"disturbances drawn {_sampling_words(report.w_sampling)}, an MPC told every future disturbance cost "
        f"{fmt(k.oracle_cost)} on average and the nominal MPC, which plans with no disturbance, "
        f"{fmt(k.nominal_cost)}. {settled}; {worse}."
    ]
    if report.learnable is not None and report.correction is not None:
        fit, lg = report.correction, report.learnable
        names = _error_names(report)
        columns = report.learnability.columns
        # a component the model predicts up to round-off has nothing to learn: its R^2 says nothing
        shown = [j for j in range(fit.nx) if not (len(columns) == fit.nx and columns[j].kind == "zero")]
        r2 = ", ".join(f"{names[j]} {fixed(fit.cv_r2[j])}" for j in shown)
        if fit.null and not shown:
            lines.append(
                "Learnt correction: none. The model predicts every component exactly (up to round-off), so there is "
                "nothing to learn: the MPC with a learnt model is the nominal MPC and gains 0 %."
            )
        elif fit.null:
            lines.append(
                f"Learnt correction: none. A regression of the one-step error on state and input predicts nothing on "
                f"held-out episodes (R^2 {r2}), so the MPC with a learnt model is the nominal MPC: it gains 0 %."
            )
        else:
            lines.append(
                f"Learnt correction, on the model: {pct(lg.kappa)} ({_ci(lg.ci_low, lg.ci_high)}; "
                f"{counted(lg.n_scenarios, 'episode')}). A regression of the one-step error on state and input "
                f"predicts it on held-out episodes with R^2 {r2 or '1 (a constant)'} (1 = all of it); an MPC that "
                + (
                    "plans with it costs that much less than the nominal MPC."
                    if lg.kappa >= 0
                    else f"plans with it costs {pct(-lg.kappa)} more than the nominal MPC."
                )
            )
    if report.irreducible is not None:
        irr = report.irreducible
        lines.append(
            f"Left after learning (kappa_irreducible): {pct(irr.kappa)} ({_ci(irr.ci_low, irr.ci_high)}; "
            f"{counted(irr.n_scenarios, 'episode')}, {_sampling_words(report.irreducible_sampling)}): what "
            "foresight of the part no regression on state and input can predict would still be worth."
            + (
                f" Sampling stopped after {counted(irr.n_scenarios, 'episode')}, before converging, because the "
                f"estimate's {_decision_pct(report)} interval already lay wholly "
                + (
                    f"below the threshold {pct(report.kappa_threshold)} (each episode's figure counted at no less "
                    f"than {pct(DECISION_CLIP)}, which can only raise the mean: one lost loop would otherwise "
                    "widen the interval past any threshold)"
                    if irr.kappa < report.kappa_threshold
                    else f"above the threshold {pct(report.kappa_threshold)}"
                )
                + ": more episodes would not change the verdict."
                if irr.decided
                else ""
            )
            + (
                f" Sampling stopped after {counted(irr.n_scenarios, 'episode')}, the batches always run, because "
                + (
                    "its loops plan with the MPC that fails on the learnt model, and the verdict follows the plant "
                    "check with a planner that searches"
                    if report.plant_searched is not None
                    else f"the plant gain had already reached the threshold {pct(report.kappa_threshold)}"
                )
                + ": the verdict does not depend on this figure, which has not converged."
                if irr.not_needed
                else ""
            )
        )
    if report.plant is not None:
        p = report.plant
        line = (
            f"On the real env (plant check): the MPC with the learnt correction {cost_change(p.gain)} "
            f"({change_interval(p.gain, p.ci_low, p.ci_high)}; {counted(p.n_episodes, 'episode')} each, from the "
            f"same initial states and env seeds: J {fmt(p.learnt_cost)} against {fmt(p.nominal_cost)} for the "
            "nominal MPC)"
        )
        if p.n_terminated:
            line += f"; the env ended {counted(p.n_terminated, 'episode')} early"
        if p.true_gain is not None:
            line += f". An MPC with the plant's true model gains {pct(p.true_gain)}"
            if p.true_ci_low is not None and p.true_ci_high is not None:
                line += f" ({_ci(p.true_ci_low, p.true_ci_high)})"
        lines.append(line + ".")
    if report.plant_searched is not None:
        p = report.plant_searched
        lines.append(
            "On the real env, with a planner that searches (the check's MPC fails on the learnt model; each solve "
            "also starts from the best of a cross-entropy search over input sequences on the same model, for the "
            f"nominal and the corrected model alike): the MPC with the learnt correction {cost_change(p.gain)} "
            f"({change_interval(p.gain, p.ci_low, p.ci_high)}; the same {counted(p.n_episodes, 'episode')}: J "
            f"{fmt(p.learnt_cost)} against {fmt(p.nominal_cost)} for the nominal MPC). The verdict follows this "
            "figure."
        )
    lines.append(f"Why this verdict: {report.explanation}")
    if report.paper_verdict != report.verdict:
        lines.append(f"The paper's test alone would say: {report.paper_verdict}.")
    return lines


def learning_pays(report: LitmusReport) -> bool:
    """Whether a learnt correction reaches the threshold, so that there is a fix to hand over.

    True where the realisable gain (the plant gain, else ``kappa_learnable``) of a
    non-empty correction is at least ``kappa_threshold``: the case of ``"rl-recommended"``
    on the model as given.
    """
    gain, fit = report.realisable_gain, report.correction
    return gain is not None and fit is not None and not fit.null and gain >= report.kappa_threshold


def _handover_lines(report: LitmusReport) -> list[str]:
    """What the learnt correction hands over, and the bar it sets an RL agent (where learning pays)."""
    if not learning_pays(report):
        return []
    tools = (
        'report.policy("corrected") is that MPC as a policy with SB3\'s predict() (for evaluate_policy, or to '
        "deploy; it maps observations to states as the check did, one MPC solve per step), "
        "report.corrected_model() the model plus the learnt correction (for check(), MPC or your own CasADi code), "
        "and report.save_corrected(path) keeps the correction as JSON, tied to your model's fingerprint."
    )
    p = report.plant
    if p is None:
        lg = report.learnable
        if lg is None:  # learning_pays found a realisable gain: without a plant check it is this one
            return []
        return [
            f"The MPC that plans with the learnt correction gains {pct(lg.kappa)} on the model "
            f"({_ci(lg.ci_low, lg.ci_high)}); the plant check did not run, so measure it on the env first: "
            'stable_baselines3.common.evaluation.evaluate_policy(report.policy("corrected"), env). ' + tools,
            "An RL agent is worth its training only if it beats that MPC, not merely the nominal one.",
        ]
    return [
        f"Without any training, the MPC that plans with the learnt correction cost J {fmt(p.learnt_cost)} on the "
        f"real env against {fmt(p.nominal_cost)} for the nominal MPC: {pct(p.gain)} less "
        f"({_ci(p.ci_low, p.ci_high)}; {p.n_episodes} episodes each, from the same initial states). " + tools,
        f"An RL agent is worth its training only if it beats that MPC, not merely the nominal one: on this task its "
        f"mean J has to fall below {fmt(p.learnt_cost)}, a gain over the nominal MPC of more than {pct(p.gain)} "
        f"(the corrected MPC's own gain may be as high as {pct(p.ci_high)}, its interval's upper end). "
        "LitmusCallback(compare_episodes=...) measures both on the same initial states when training ends.",
    ]


def _decision_pct(report: LitmusReport) -> str:
    """The two-sided level of the early-stopping interval (:func:`~gym_litmus.measure.knowledge.decision_z`)."""
    max_batches = report.options.get("max_batches") if isinstance(report.options, dict) else None
    if not isinstance(max_batches, int) or max_batches < 1:
        return "union-bound"
    return f"{100 * (1 - 0.05 / max_batches):.4g} %"


def _sampling_words(kind: str) -> str:
    return {
        "uniform": "uniformly from the box W, independently at every step (the paper's way)",
        "empirical": "by resampling the measured disturbances, independently at every step",
        "block": "by resampling 20-step runs of the measured disturbances",
    }.get(kind, kind)


def _error_names(report: LitmusReport) -> tuple[str, ...]:
    """The name of each residual component (states for state residuals, y0, y1, ... for output residuals)."""
    if report.figures is not None:
        return report.figures.residual_names
    n = len(report.learnability.columns)
    names = report.names
    if report.learnability.residuals == "state" and n == len(names.states):
        return names.states
    return tuple(f"y{i}" for i in range(n))


def _column_words(c: ResidualColumn, unit: str) -> str:
    if c.kind == "zero":
        return "zero up to round-off: the model predicts it exactly"
    if c.kind == "constant":
        return f"the same {fmt(c.mean)}{unit} at every step" + (
            ": a bias, learnable" if c.biased else ", too small to matter"
        )
    t = "" if c.t_stat is None else f", t = {fmt(c.t_stat, 2)}"
    spread = f"varies (standard deviation {fmt(c.std)}{unit}) around a mean of {fmt(c.mean)}{unit}{t}"
    return spread + (": the mean is a bias, learnable" if c.biased else "; no bias")


def _learnability_lines(report: LitmusReport) -> list[str]:
    lr = report.learnability
    what = "x_{k+1} - f(x_k, u_k, 0)" if lr.residuals == "state" else "y_{k+1} - g(f(x_k, u_k, 0))"
    random = [c for c in lr.columns if c.kind == "random"]
    if random:
        excess = lr.rho - lr.rho_null
        found = (
            "a dependence: part of the error is a function of the state and input"
            if lr.dependent
            else "no dependence beyond what chance gives"
        )
        rho = (
            f"Dependence on state and input (the paper's rho): {fmt(lr.rho)} on a scale from 0 (independent) to 1 (a "
            f"function of them). Shuffled data of this size score {fmt(lr.rho_null)} on average (95 % of shuffles "
            f"below {fmt(lr.rho_null_q95)}; permutation p-value {fmt(lr.p_value, 2)}, that is (1 + the shuffles "
            f"scoring {fmt(lr.rho)} or more) / (1 + the shuffles), so never below 1 / (1 + the shuffles)). "
            f"The excess {fmt(excess)} is {'at least' if lr.dependent else 'below'} the "
            f"{fmt(lr.rho_threshold)} required: {found}."
        )
    else:
        rho = (
            "Dependence on state and input (the paper's rho): 0, as no error component varies beyond round-off, "
            "so there is nothing to test."
        )
    lines = [rho]
    if not math.isclose(lr.naive_rho, lr.rho, abs_tol=5e-4):
        lines.append(
            f"Computed on every component, round-off included (as the paper does), rho would be "
            f"{fmt(lr.naive_rho)}: ranking round-off makes noise look like structure."
        )
    names = _error_names(report)
    state_names = report.names
    units = [_unit(state_names, i) if lr.residuals == "state" else "" for i in range(len(lr.columns))]
    lines.append(f"One-step prediction error {what}, per component, on {counted(lr.n_samples, 'transition')}:")
    lines += [f"  {names[c.index]}: {_column_words(c, units[c.index])}" for c in lr.columns]
    if lr.learnable:
        learnable = "yes" + (" (a bias)" if lr.bias_detected else "") + (" (a dependence)" if lr.dependent else "")
    elif all(c.kind == "zero" for c in lr.columns):
        learnable = "no: there is no error to learn, the model predicts every component up to round-off"
    else:
        learnable = "no: the error looks like noise independent of state and input"
    lines.append(f"Learnable: {learnable}.")
    return lines


def _w_lines(report: LitmusReport) -> list[str]:
    W = report.W
    if W.nw == 0:
        return ["The model has no disturbance input."]
    fd = report.figures
    w_names = fd.disturbance_names if fd is not None else tuple(f"w{j}" for j in range(W.nw))
    w_units = fd.disturbance_units if fd is not None else ("",) * W.nw
    if report.w_quantile:
        how = (
            f"each component between its {pct(report.w_quantile, 2)} and {pct(1 - report.w_quantile, 2)} quantiles, "
            f"holding {pct(report.w_conformance)} of the measured disturbances"
        )
    else:
        how = "the smallest box holding every measured disturbance"
    centre = "wherever it lies" if report.w_center == "identified" else "centred at 0"
    scale = max([1.0, *map(abs, W.lower), *map(abs, W.upper)])
    lines = [f"Disturbance box W ({how}, {centre}), per component:"]
    conc = report.w_concentration
    columns = report.learnability.columns
    # where w_j is the additive error of state j, the residual's own round-off test says if it is anything
    on_state = report.learnability.residuals == "state" and len(columns) == W.nw and fd is not None
    for j in range(W.nw):
        lo, hi = W.lower[j], W.upper[j]
        unit = f" {w_units[j]}" if w_units[j] else ""
        if max(abs(lo), abs(hi)) <= 1e-12 * scale:
            line = f"  {w_names[j]}: 0 (none measured beyond round-off)"
        elif on_state and w_names[j].startswith("w on ") and columns[j].kind == "zero":
            line = f"  {w_names[j]}: 0 up to round-off (from {fmt(lo)} to {fmt(hi)}{unit})"
        elif hi - lo <= 1e-12 * scale:
            line = f"  {w_names[j]}: always {fmt(lo)}{unit}, a constant"
        else:
            line = f"  {w_names[j]}: from {fmt(lo)} to {fmt(hi)}{unit}"
            if conc is not None:
                at = (conc.n_at_lower[j], conc.n_at_upper[j])
                line += f"; {counted(at[0], 'transition')} within 1 % of the lower bound, {at[1]} of the upper"
                widening = conc.tail_widening[j]
                if math.isfinite(widening) and widening > 1.05:
                    line += f"; the 0.1 % most extreme transitions widen it {fmt(widening, 2)}-fold"
                elif not math.isfinite(widening):
                    line += "; a few transitions set all of its width"
        lines.append(line)
    return lines


def _data_lines(report: LitmusReport) -> list[str]:
    started = "all started in their X0 draw" if report.initial_states_from_x0 else "NOT all started in their X0 draw"
    reset = _RESET_WORDS.get(report.reset_method or "", report.reset_method or "unknown")
    lines = [
        f"Data: {counted(report.n_trajectories, 'episode')}, {counted(report.n_samples, 'transition')}; {started} "
        f"(initial states set {reset})."
    ]
    if report.collection_mode is not None and report.collection_mode != "lockstep":
        lines.append(f"Collection ran {report.collection_mode}.")
    if report.model_source != "given":
        lines.append(f"Model: none was given; the test ran on a model {report.model_source}.")
    s = report.knowledge.solver
    # where the loops ran, by their own counts (a first run's ran on the VM while their C compiled)
    if not report.jit or (s.n_vm_episodes and not s.n_c_episodes):
        where = "CasADi virtual machine"
    elif s.n_vm_episodes:
        where = "compiled C, and the virtual machine while it compiled"
    else:
        where = "compiled C"
    mpc = (
        f"MPC: {counted(s.n_solves, 'solve')} in the kappa loops, median {fmt(s.median_solve_ms, 2)} ms each"
        f" ({where}); {s.n_retried} needed a fallback solver and "
        f"{s.n_failed} failed (then the previous plan was applied)"
    )
    if s.n_rerun:
        mpc += (
            f"; {counted(s.n_rerun, 'scenario')} {'was' if s.n_rerun == 1 else 'were'} rerun stepwise after a compiled "
            "step was flagged"
        )
    if s.n_general_qp:
        mpc += (
            f"; {s.n_general_qp} QPs could not take the fast Riccati path and went to the general QP solver "
            "(same answer, slower)"
        )
    lines.append(mpc + ".")
    stats = [report.knowledge.solver]
    stats += [x.solver for x in (report.irreducible, report.learnable) if x is not None and x is not report.knowledge]
    n_c, n_vm = sum(x.n_c_episodes for x in stats), sum(x.n_vm_episodes for x in stats)
    if n_c + n_vm:
        # the virtual machine ran them while the C code compiled, or for good with jit off
        why = "while their C code was compiled, once per machine" if report.jit else "jit off: no C code"
        on_vm = f", {n_vm} on CasADi's virtual machine ({why}; the same results either way)" if n_vm else ""
        lines.append(f"Closed loops on the model: {counted(n_c, 'episode')} ran as compiled C{on_vm}.")
    t = report.timings
    parts = [f"{_TIMING_WORDS.get(name, name)} {sec:.1f} s" for name, sec in t.items() if name != "total"]
    if "total" in t:
        parts.append(f"total {t['total']:.1f} s")
    overlap = "total" in t and sum(sec for name, sec in t.items() if name != "total") > t["total"]
    # with a pool, kappa includes rho and the fit, and the learnt correction its plant check
    lines.append("Time: " + ", ".join(parts) + (" (stages that ran side by side overlap)" if overlap else "") + ".")
    lines.append(f"Seed: {report.seed} (the same seed gives the same report).")
    return lines


def sections(report: LitmusReport) -> list[tuple[str, list[str]]]:
    """The report after its opening: ``(heading, lines)`` per section, the figures' numbers in words.

    A line that starts with two spaces is an item of the list the line before it opens.
    """
    out = []
    if report.calibration is not None:
        c = report.calibration
        lines = [
            f"Fitted to {counted(c.n_transitions, 'recorded transition')} by least squares on the one-step error: "
            f"{c.describe()}" + ("" if c.converged else " (the fit did NOT converge)") + "."
        ]
        names = report.names.states
        moved = ", ".join(
            f"{names[j] if j < len(names) else f'x{j}'} {fmt(b)} -> {fmt(a)}"
            for j, (b, a) in enumerate(zip(c.cv_rms_before, c.cv_rms_after, strict=True))
        )
        lines.append(f"One-step prediction error (RMS on held-out episodes), before -> after: {moved}.")
        if c.at_bound:
            lines.append(f"On a bound, so their standard errors do not describe them: {', '.join(c.at_bound)}.")
        lines.append("The sections below are the test on the model as given; report.calibrated is the test again.")
        out.append(("Calibration", lines))
    handover = _handover_lines(report)
    return out + [
        (KAPPA_HEADING, _kappa_lines(report)),
        *([(HANDOVER_HEADING, handover)] if handover else []),
        (LEARNABLE_HEADING, _learnability_lines(report)),
        (W_HEADING, _w_lines(report)),
        ("How the test ran", _data_lines(report)),
    ]


def _wrap(line: str, indent: str) -> str:
    item = line.startswith("  ")
    body = line[2:] if item else line
    first = indent + ("  " if item else "")
    rest = first + "  "
    return textwrap.fill(body, WIDTH, initial_indent=first, subsequent_indent=rest, break_on_hyphens=False)


def text(report: LitmusReport) -> str:
    """The whole printed report: the title, the opening, warnings, then :func:`sections`."""
    title = f"LitmusReport{f' for {report.env_id}' if report.env_id else ''}"
    out = [title, _wrap(opening(report), "  ")]
    out += [_wrap(f"WARNING: {msg}", "  ") for msg in report.warnings]
    for heading, lines in sections(report):
        out.append(f"  {heading}")
        out += [_wrap(line, "    ") for line in lines]
    return "\n".join(out)
