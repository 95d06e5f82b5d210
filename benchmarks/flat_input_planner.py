"""Is the deadzone in the learnt correction, and only the MPC's solver unable to use it?

On a deadzone the check's verdict is a false ``model-based-sufficient`` (docs/verdicts.md):
the learnt correction fits the deadzone, but the MPC that plans with it linearises inside
the flat region, sees no effect of a small input and never pushes. This script keeps the
learnt correction and changes only the planner: at each step a cross-entropy search over
input sequences on the learnt model ``f + m_hat`` (which crosses the flat region), then
IPOPT from the best sequence found (single shooting, the task's cost and terminal cost);
the plan of lower cost is applied. It prints, side by side on the same episodes of the
real env, the nominal MPC, the controller that compensates the deadzone (the validity
benchmark's truth) and this planner, with their gains over the nominal MPC.

It was the measurement that led to the check's own searching planner
(:class:`gym_litmus.control.search.SearchingMPC`, run where the MPC fails on its learnt
model: the same search, refined by the MPC's SQP rather than IPOPT, as C); it stays as
that measurement, with IPOPT, about 50 ms a step on CasADi's virtual machine.

    python benchmarks/flat_input_planner.py              # both deadzone cases, 6 episodes each
    python benchmarks/flat_input_planner.py --cases 14 --episodes 20
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import validity  # noqa: E402  (the cases and their compensating controllers)

import gym_litmus  # noqa: E402
from gym_litmus.fit.correction import CorrectedModel  # noqa: E402

SAMPLES, ROUNDS, ELITE = 128, 3, 16  # the cross-entropy search per step


class SearchingPlanner:
    """Cross-entropy search on ``model`` (from the shifted last plan), then IPOPT from the best sequence."""

    def __init__(self, model, task, spread: float, seed: int) -> None:
        nx, nu, self.N = int(model.nx), int(model.nu), task.horizon
        if nu != 1:
            raise ValueError(f"this prototype plans one input, the model has nu = {nu}")
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        step = ca.Function("f", [x, u], [model.f(x, u, ca.DM.zeros(int(model.nw)))])
        stage = task.stage_cost_function(nx, nu)
        x0, U = ca.SX.sym("x0", nx), ca.SX.sym("U", self.N)
        xk, J = x0, 0
        for k in range(self.N):
            J += stage(xk, U[k])
            xk = step(xk, U[k])
        J += task.terminal_cost(xk) if task.terminal_cost is not None else 0
        self.cost = ca.Function("J", [x0, U], [J]).map(SAMPLES)
        opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.max_iter": 100, "ipopt.tol": 1e-8}
        self.nlp = ca.nlpsol("refine", "ipopt", {"x": U, "p": x0, "f": J}, opts)
        self.lb, self.ub = float(task.array("u_lb")[0]), float(task.array("u_ub")[0])
        self.spread, self.seed = spread, seed

        self.episode = -1

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """SB3's ``predict`` for one observation (here the state itself); a new episode starts from a zero plan."""
        if episode_start is not None and np.asarray(episode_start).any():
            self.episode += 1
            self.plan = np.zeros(self.N)
            self.rng = np.random.default_rng([self.seed, self.episode])
        return self._first_input(np.asarray(observation, dtype=float).ravel()), state

    def _first_input(self, x: np.ndarray) -> np.ndarray:
        X = np.tile(x[:, None], (1, SAMPLES))
        mean, sd = self.plan.copy(), np.full(self.N, self.spread)
        best = self.plan.copy()
        best_J = float(np.asarray(self.cost(X, np.tile(best[:, None], (1, SAMPLES))))[0, 0])
        for _ in range(ROUNDS):
            S = np.clip(mean[:, None] + sd[:, None] * self.rng.standard_normal((self.N, SAMPLES)), self.lb, self.ub)
            S[:, 0] = self.plan  # the shifted last plan stays a candidate
            costs = np.asarray(self.cost(X, S)).ravel()
            elite = np.argsort(costs)[:ELITE]
            if costs[elite[0]] < best_J:
                best, best_J = S[:, elite[0]].copy(), float(costs[elite[0]])
            mean, sd = S[:, elite].mean(axis=1), S[:, elite].std(axis=1) + 1e-3
        sol = self.nlp(x0=best, p=x, lbx=self.lb, ubx=self.ub)
        if self.nlp.stats()["success"] and float(sol["f"]) <= best_J:
            best = np.asarray(sol["x"]).ravel()
        self.plan = np.concatenate([best[1:], best[-1:]])
        return best[:1]


def measure(index: int, n_episodes: int) -> None:
    case = validity.CASES[index]
    env, model, _, options = case.make()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # two batches do not converge; only the fit is used
        report = gym_litmus.check(
            env,
            model,
            seed=0,
            options=gym_litmus.CheckOptions.of(min_batches=2, max_batches=2, plant_check=False),
            execution=gym_litmus.ExecutionOptions(progress=False),
        )
    task, fit, comp = model.task, report.correction, case.compensation
    spread = 2 * float(fit.z_scale[int(model.nx)])  # twice the recorded inputs' standard deviation
    compensated = validity.mpc_policy(model, comp.task(task), "compensated")
    policies = {
        "nominal MPC": validity.mpc_policy(model, task),
        "compensating": validity.CompensatingPolicy(compensated, comp.command),
        "search on f + m_hat": SearchingPlanner(CorrectedModel(model, fit, task), task, spread=spread, seed=0),
    }
    print(f"[{index}] {case.name} (held-out R^2 of the fit {np.round(fit.cv_r2, 3).tolist()}):")
    t0 = time.perf_counter()
    costs = validity.plant_policies_costs(env, task, options, policies, n_episodes)
    for name, J in costs.items():
        gain = 1 - J.mean() / costs["nominal MPC"].mean()
        print(f"    {name:22s} mean J {J.mean():9.4f}   gain over the nominal MPC {gain:7.3f}")
    print(f"    ({time.perf_counter() - t0:.0f} s, the search nearly all of it)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, nargs="*", default=[14, 18], help="validity case numbers (deadzones)")
    parser.add_argument("--episodes", type=int, default=6)
    args = parser.parse_args()
    for index in args.cases:
        measure(index, args.episodes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
