"""``LitmusReport``: the result of the litmus test, and its verdict."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

import pandas as pd

from gym_litmus.correction import ResidualFit
from gym_litmus.errors import InvalidArgumentError
from gym_litmus.identify import BoxConcentration, DisturbanceSet
from gym_litmus.knowledge import KnowledgeAdvantage
from gym_litmus.learnability import Learnability, ResidualColumn
from gym_litmus.mpc import SolverStats
from gym_litmus.preflight import ModelCheck
from gym_litmus.realisable import LearnableGain, PlantGain
from gym_litmus.sanity import Sanity
from gym_litmus.type_aliases import Verdict

__all__ = ["LitmusReport", "VERDICTS"]

VERDICTS: tuple[Verdict, ...] = ("model-based-sufficient", "rl-unlikely-to-help", "rl-recommended")


def _tuples(d: dict[str, Any]) -> dict[str, Any]:
    """JSON lists back to the tuples the frozen dataclasses hold."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def _with_solver(d: dict[str, Any]) -> dict[str, Any]:
    return {**d, "solver": SolverStats(**d["solver"])}


def _knowledge(d: dict[str, Any]) -> KnowledgeAdvantage:
    return KnowledgeAdvantage(**{**_with_solver(d), "history": tuple(d["history"])})


def _residual_fit(d: dict[str, Any]) -> ResidualFit:
    out = _tuples(d)
    out["centres"] = tuple(tuple(c) for c in d["centres"])
    out["coef"] = tuple(tuple(c) for c in d["coef"])
    return ResidualFit(**out)


@dataclass(frozen=True)
class LitmusReport:
    """Everything the litmus test measured, and the verdict it implies.

    Attributes:
        knowledge: Part 1, the knowledge advantage kappa with its interval and history.
        learnability: Part 2, rho with its permutation null, and the bias finding.
        W: The identified disturbance set.
        w_center: How its centre was chosen (``"identified"`` or ``"zero"``).
        max_containment_violation: Largest distance of a measured ``w`` outside W.
        n_trajectories: Measured trajectories used.
        n_samples: Measured transitions used.
        initial_states_from_x0: Whether collected episodes started from X0 draws.
        collection_solver: MPC solver stats of the data-collection policy.
        kappa_threshold: kappa below which model-based control is judged sufficient.
        timings: Wall seconds per phase (left out of equality: the same seed gives an
            equal report).
        seed: The root seed.
        versions: Package versions.
        env_id: The env's registered id, if any.
        jit: Whether the MPC's QP data ran as compiled C (:mod:`gym_litmus.jit`).
        model_check: The pre-flight :class:`~gym_litmus.preflight.ModelCheck`.
        sanity: Sanity figures of the data, W and the kappa loops
            (:class:`~gym_litmus.sanity.Sanity`).
        reset_method: How episodes were started in X0 (:data:`~gym_litmus.reset.RESET_METHODS`).
        w_quantile: Tail fraction trimmed from W (0: the paper's smallest box).
        w_conformance: Fraction of the measured transitions whose disturbance lies in W.
        w_concentration: How few transitions set each bound of the box
            (:class:`~gym_litmus.identify.BoxConcentration`).
        w_sampling: How the kappa loops drew w (:mod:`gym_litmus.sampling`).
        irreducible_sampling: How the kappa_irreducible loops drew what the fit leaves.
        correction: The residual fit ``m_hat(x, u)`` (:mod:`gym_litmus.correction`).
        learnable: ``kappa_learnable``: the learnt correction's gain on the model.
        irreducible: ``kappa_irreducible``: the paper's kappa on what the fit leaves.
        plant: The learnt correction's gain on the real env (the plant check).
    """

    knowledge: KnowledgeAdvantage
    learnability: Learnability
    W: DisturbanceSet
    w_center: str
    max_containment_violation: float
    n_trajectories: int
    n_samples: int
    initial_states_from_x0: bool
    collection_solver: SolverStats
    kappa_threshold: float
    timings: dict[str, float] = field(compare=False)
    seed: int
    versions: dict[str, str]
    env_id: str | None = None
    jit: bool = False
    model_check: ModelCheck | None = None
    sanity: Sanity | None = None
    reset_method: str | None = None
    w_quantile: float = 0.0
    w_conformance: float = 1.0
    w_concentration: BoxConcentration | None = None
    w_sampling: str = "uniform"
    irreducible_sampling: str = "empirical"
    correction: ResidualFit | None = None
    learnable: LearnableGain | None = None
    irreducible: KnowledgeAdvantage | None = None
    plant: PlantGain | None = None

    # --- headline numbers ---------------------------------------------------------
    @property
    def kappa(self) -> float:
        return self.knowledge.kappa

    @property
    def kappa_ci(self) -> tuple[float, float]:
        return (self.knowledge.ci_low, self.knowledge.ci_high)

    @property
    def rho(self) -> float:
        return self.learnability.rho

    @property
    def rho_null(self) -> float:
        return self.learnability.rho_null

    @property
    def bias_detected(self) -> bool:
        return self.learnability.bias_detected

    @property
    def warnings(self) -> tuple[str, ...]:
        """Every doubt the pre-flight and the sanity checks raised, in words."""
        out: tuple[str, ...] = ()
        if self.model_check is not None:
            out += self.model_check.warnings
        if self.sanity is not None:
            out += self.sanity.warnings
        return out

    @property
    def n_scenarios(self) -> int:
        return self.knowledge.n_scenarios

    @property
    def paper_verdict(self) -> Verdict:
        """The paper's verdict: ``"model-based-sufficient"`` when kappa < kappa_threshold;
        otherwise ``"rl-recommended"`` if the uncertainty is learnable (rho or a bias),
        else ``"rl-unlikely-to-help"``."""
        if self.kappa < self.kappa_threshold:
            return "model-based-sufficient"
        return "rl-recommended" if self.learnability.learnable else "rl-unlikely-to-help"

    @property
    def kappa_learnable(self) -> float | None:
        """What a correction learnt from the data gains, on the model (None without the split)."""
        return None if self.learnable is None else self.learnable.kappa

    @property
    def kappa_irreducible(self) -> float | None:
        """The paper's kappa on what the learnt correction leaves (None without the split)."""
        return None if self.irreducible is None else self.irreducible.kappa

    @property
    def plant_gain(self) -> float | None:
        """The learnt correction's gain measured on the real env (None without the plant check)."""
        return None if self.plant is None else self.plant.gain

    @property
    def realisable_gain(self) -> float | None:
        """What learning could realise: the plant gain where measured, else ``kappa_learnable``."""
        return self.plant_gain if self.plant is not None else self.kappa_learnable

    @property
    def verdict(self) -> Verdict:
        """What to do, from what a learner could realise (the paper's verdict without the split).

        ``"rl-recommended"`` when the realisable gain (the plant gain, else
        ``kappa_learnable``) reaches ``kappa_threshold``: learning from (x, u) pays.
        Otherwise ``"rl-unlikely-to-help"`` when ``kappa_irreducible`` does: knowing
        the future would pay, but what is left after learning cannot be learnt. Otherwise
        ``"model-based-sufficient"``.
        """
        realisable = self.realisable_gain
        if realisable is None or self.irreducible is None:
            return self.paper_verdict
        if realisable >= self.kappa_threshold:
            return "rl-recommended"
        if self.irreducible.kappa >= self.kappa_threshold:
            return "rl-unlikely-to-help"
        return "model-based-sufficient"

    @property
    def explanation(self) -> str:
        """One plain sentence on which figure the verdict follows, and why."""
        if self.realisable_gain is None:
            return (
                f"An MPC that knew every future disturbance would cut the cost by {self.kappa:.1%} (the paper's "
                "kappa); the verdict is the paper's."
            )
        where = "on the real env" if self.plant is not None else "on the model"
        learnt = f"a correction learnt from the recorded data cuts the cost by {self.realisable_gain:.1%} {where}" + (
            f" (95 % CI {self.plant.ci_low:.1%} to {self.plant.ci_high:.1%})" if self.plant is not None else ""
        )
        paper = f"the paper's kappa, which prices perfect knowledge of i.i.d. draws from W, is {self.kappa:.1%}"
        if self.paper_verdict != self.verdict:
            return (
                f"The verdict follows what learning can realise: {learnt}, while {paper}; believe the measured "
                "figure, because W's draws need not resemble the plant's own uncertainty."
            )
        return f"The paper's kappa and what learning can realise agree: {learnt}, and {paper}."

    @property
    def passed(self) -> bool:
        """True only for ``"rl-recommended"``: training an RL agent is worth it."""
        return self.verdict == "rl-recommended"

    # --- serialisation ------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (the verdict and headline numbers included)."""
        d = dataclasses.asdict(self)
        d["W"] = {"lower": list(self.W.lower), "upper": list(self.W.upper)}
        d["knowledge"]["history"] = list(self.knowledge.history)
        d["summary"] = {
            "verdict": self.verdict,
            "passed": self.passed,
            "kappa": self.kappa,
            "rho": self.rho,
            "rho_null": self.rho_null,
            "bias_detected": self.bias_detected,
            "paper_verdict": self.paper_verdict,
            "kappa_learnable": self.kappa_learnable,
            "kappa_irreducible": self.kappa_irreducible,
            "plant_gain": self.plant_gain,
            "explanation": self.explanation,
            "warnings": list(self.warnings),
        }
        return d

    def to_json(self, **kwargs: Any) -> str:
        """JSON text; ``kwargs`` go to :func:`json.dumps` (``indent=2`` by default)."""
        kwargs.setdefault("indent", 2)
        return json.dumps(self.to_dict(), **kwargs)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LitmusReport:
        """Inverse of :meth:`to_dict`."""
        try:
            d = dict(d)
            d.pop("summary", None)
            k = d.pop("knowledge")
            lr = dict(d.pop("learnability"))
            lr["columns"] = tuple(ResidualColumn(**c) for c in lr["columns"])
            W = d.pop("W")
            mc, sanity, conc = d.pop("model_check", None), d.pop("sanity", None), d.pop("w_concentration", None)
            fit, learnable, irr, plant = (d.pop(k, None) for k in ("correction", "learnable", "irreducible", "plant"))
            return cls(
                correction=None if fit is None else _residual_fit(fit),
                learnable=None if learnable is None else LearnableGain(**_with_solver(learnable)),
                irreducible=None if irr is None else _knowledge(irr),
                plant=None if plant is None else PlantGain(**_with_solver(plant)),
                model_check=None if mc is None else ModelCheck(**_tuples(mc)),
                sanity=None if sanity is None else Sanity(**_tuples(sanity)),
                w_concentration=None if conc is None else BoxConcentration(**_tuples(conc)),
                knowledge=_knowledge(k),
                learnability=Learnability(**lr),
                W=DisturbanceSet(tuple(W["lower"]), tuple(W["upper"])),
                collection_solver=SolverStats(**d.pop("collection_solver")),
                **d,
            )
        except (KeyError, TypeError) as exc:
            raise InvalidArgumentError(f"not a LitmusReport dict: {exc}") from exc

    @classmethod
    def from_json(cls, text: str) -> LitmusReport:
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))

    def to_frame(self) -> pd.DataFrame:
        """One row of headline figures; ``pd.concat`` several reports into a table."""
        k, lr = self.knowledge, self.learnability
        return pd.DataFrame(
            [
                {
                    "env_id": self.env_id,
                    "verdict": self.verdict,
                    "passed": self.passed,
                    "paper_verdict": self.paper_verdict,
                    "kappa": k.kappa,
                    "kappa_learnable": self.kappa_learnable,
                    "kappa_irreducible": self.kappa_irreducible,
                    "plant_gain": self.plant_gain,
                    "kappa_ci_low": k.ci_low,
                    "kappa_ci_high": k.ci_high,
                    "kappa_converged": k.converged,
                    "n_scenarios": k.n_scenarios,
                    "n_negative_delta": k.n_negative,
                    "nominal_cost": k.nominal_cost,
                    "oracle_cost": k.oracle_cost,
                    "rho": lr.rho,
                    "rho_null": lr.rho_null,
                    "rho_p_value": lr.p_value,
                    "naive_rho": lr.naive_rho,
                    "bias_detected": lr.bias_detected,
                    "n_trajectories": self.n_trajectories,
                    "n_samples": self.n_samples,
                    "solver_failures": k.solver.n_failed,
                    "median_solve_ms": k.solver.median_solve_ms,
                    "jit": self.jit,
                    "residuals": lr.residuals,
                    "reset_method": self.reset_method,
                    "w_quantile": self.w_quantile,
                    "w_conformance": self.w_conformance,
                    "n_warnings": len(self.warnings),
                    "seconds": self.timings["total"],
                    "seed": self.seed,
                }
            ]
        )

    def _realisable_lines(self) -> list[str]:
        out = []
        if self.learnable is not None and self.correction is not None:
            r2 = ", ".join(f"x{j} {v:.2f}" for j, v in enumerate(self.correction.cv_r2))
            out.append(
                f"  learnable       kappa_learnable {self.learnable.kappa:.4f} [{self.learnable.ci_low:.4f}, "
                f"{self.learnable.ci_high:.4f}] ({self.learnable.n_scenarios} scenarios); residual fit CV R^2 {r2}"
            )
        if self.irreducible is not None:
            irr = self.irreducible
            out.append(
                f"  irreducible     kappa_irreducible {irr.kappa:.4f} [{irr.ci_low:.4f}, {irr.ci_high:.4f}] "
                f"({irr.n_scenarios} scenarios, {self.irreducible_sampling} draws): the paper's kappa on what "
                "the fit leaves"
            )
        if self.plant is not None:
            p = self.plant
            out.append(
                f"  plant check     gain {p.gain:.4f} [{p.ci_low:.4f}, {p.ci_high:.4f}] on the real env, "
                f"J nominal {p.nominal_cost:.4g} / learnt {p.learnt_cost:.4g} over {p.n_episodes} episodes each"
                + (
                    ""
                    if p.true_gain is None
                    else f"; the true model's MPC gains {p.true_gain:.4f} [{p.true_ci_low:.4f}, {p.true_ci_high:.4f}]"
                )
            )
        return out

    def __str__(self) -> str:
        k, lr = self.knowledge, self.learnability
        bias = [c for c in lr.columns if c.biased]
        bias_txt = (
            ", ".join(
                f"r[{c.index}] mean {c.mean:.3g} "
                + ("(deterministic)" if c.t_stat is None else f"(varies; t = {c.t_stat:.3g})")
                for c in bias
            )
            or "none"
        )
        kinds = " ".join(f"r[{c.index}]:{c.kind}" for c in lr.columns)
        w = ", ".join(f"[{lo:.4g}, {hi:.4g}]" for lo, hi in zip(self.W.lower, self.W.upper, strict=True))
        t = self.timings
        lines = [
            f"LitmusReport{f' for {self.env_id}' if self.env_id else ''}",
            f"  verdict         {self.verdict}  (passed={self.passed}; the paper's verdict: {self.paper_verdict})",
            f"  why             {self.explanation}",
            *self._realisable_lines(),
            f"  kappa (paper)   {k.kappa:.4f}  95% CI [{k.ci_low:.4f}, {k.ci_high:.4f}]  "
            f"threshold {self.kappa_threshold}",
            f"                  {k.n_scenarios} scenarios, converged={k.converged}, "
            f"mean J nominal {k.nominal_cost:.4g} / oracle {k.oracle_cost:.4g}, delta<0 in {k.n_negative}",
            f"  rho (paper)     {lr.rho:.4f}  null {lr.rho_null:.4f} (q95 {lr.rho_null_q95:.4f}, p={lr.p_value:.3g}), "
            f"excess threshold {lr.rho_threshold}; naive rho {lr.naive_rho:.4f}",
            f"  residuals       ({lr.residuals}) {kinds}",
            f"  bias            {bias_txt}",
            f"  learnable       {lr.learnable}",
            f"  W ({self.w_center}{f', quantile {self.w_quantile:g}' if self.w_quantile else ''})  {w}"
            + (f"  (contains {self.w_conformance:.1%} of the transitions)" if self.w_quantile else ""),
            f"  data            {self.n_trajectories} trajectories, {self.n_samples} transitions, "
            f"X0 starts={self.initial_states_from_x0} (reset method {self.reset_method})",
            f"  MPC solves      {k.solver.n_solves} (median {k.solver.median_solve_ms:.3f} ms, "
            f"{k.solver.n_retried} retried by a fallback solver, {k.solver.n_failed} failed; "
            f"{k.solver.n_general_qp} QPs off the Riccati path; compiled C={self.jit})",
            "  time            " + ", ".join(f"{name} {sec:.1f}s" for name, sec in t.items()),
            f"  seed            {self.seed}",
        ]
        lines[3:3] = [f"  WARNING         {msg}" for msg in self.warnings]
        return "\n".join(lines)
