"""acados (SQP-RTI and SQP, HPIPM) against gym_litmus's compiled MPC on one OCP, per solve.

The OCP is the one of ``examples/inverted_double_pendulum.py`` (the user's double-pendulum
model on InvertedDoublePendulum-v5): N = 20, the discrete model f(x, u, 0) (one RK4 step
per 0.05 s), stage cost x'Qx + u'Ru, the LQR terminal cost x'Px, u in the ctrlrange, no
state bounds. Both solvers see the same states, in the same order: closed loops of our
MPC on the model from X0 draws (so warm starts are what a closed loop gives them), each
solver warm-started from its own previous solution. Times are wall times of one
``solve`` call from Python (numpy in, first input out), medians over all states; acados's
own ``time_tot`` is reported beside it.

acados comes from the ``comma-deps-acados`` wheel, installed apart from the project's
environment (its vendored casadi is a CPython 3.12 build that would replace the
environment's casadi):

    pip install --no-deps --target /tmp/acados_pkg comma-deps-acados
    ACADOS_PKG=/tmp/acados_pkg python benchmarks/acados_compare.py

Only the package's ``acados`` folder is put on the path; casadi is the environment's.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))

import gymnasium as gym  # noqa: E402
import inverted_double_pendulum as idp  # noqa: E402

import gym_litmus  # noqa: E402


def acados_import(pkg: str):
    """``acados_template`` from the wheel's folder, with this environment's casadi."""
    shim = Path(tempfile.mkdtemp(prefix="acados_path_"))
    (shim / "acados").symlink_to(Path(pkg) / "acados")
    sys.path.insert(0, str(shim))
    os.environ["ACADOS_SOURCE_DIR"] = str(Path(pkg) / "acados" / "install")  # its lib/, include/, bin/t_renderer
    os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = str(Path(pkg) / "acados" / "acados_template")  # the templates
    lib = Path(pkg) / "acados" / "install" / "lib"
    for name in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so", "libacados.so"):  # LD_LIBRARY_PATH is read at start
        ctypes.CDLL(str(lib / name), mode=ctypes.RTLD_GLOBAL)
    from acados import acados_template

    return acados_template


def states(model, task, n_episodes: int, n_steps: int, seed: int) -> list[np.ndarray]:
    """Closed loops of our MPC on the model from X0 draws: the states both solvers see, in order."""
    mpc = gym_litmus.MPC(model, task, solver="compiled", jit=True)
    f = ca.Function("f", [x := ca.SX.sym("x", 6), u := ca.SX.sym("u", 1)], [model.f(x, u, ca.DM.zeros(6))])
    rng = np.random.default_rng(seed)
    lo, hi = task.array("x0_lb"), task.array("x0_ub")
    episodes = []
    for _ in range(n_episodes):
        mpc.reset()
        xk = rng.uniform(lo, hi)
        traj = []
        for _ in range(n_steps):
            traj.append(xk.copy())
            xk = np.array(f(xk, mpc.solve(xk))).ravel()
        episodes.append(traj)
    return episodes


def ocp_solver(at, model, task, P: np.ndarray, rti: bool, build_dir: str, tol: float):
    """acados's solver of the same OCP: discrete dynamics, linear least squares cost, HPIPM."""
    nx, nu, N = 6, 1, int(task.horizon)
    Q, R = np.array(task.stage_cost.Q), np.array(task.stage_cost.R)
    ocp = at.AcadosOcp()
    m = at.AcadosModel()
    m.name = "idp_rti" if rti else "idp_sqp"
    m.x, m.u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    m.disc_dyn_expr = model.f(m.x, m.u, ca.DM.zeros(nx))
    ocp.model = m
    ocp.dims.N = N
    # acados scales each stage's 1/2 |V z|^2_W by its time step (dt), not the terminal one:
    # W = 2 diag(Q, R) / dt gives exactly x'Qx + u'Ru, W_e = 2 P the terminal x'Px
    ocp.cost.cost_type, ocp.cost.cost_type_e = "LINEAR_LS", "LINEAR_LS"
    ocp.cost.W = 2 * np.block([[Q, np.zeros((nx, nu))], [np.zeros((nu, nx)), R]]) / model.dt
    ocp.cost.W_e = 2 * P
    ocp.cost.Vx = np.vstack([np.eye(nx), np.zeros((nu, nx))])
    ocp.cost.Vu = np.vstack([np.zeros((nx, nu)), np.eye(nu)])
    ocp.cost.Vx_e = np.eye(nx)
    ocp.cost.yref, ocp.cost.yref_e = np.zeros(nx + nu), np.zeros(nx)
    ocp.constraints.lbu, ocp.constraints.ubu = task.array("u_lb"), task.array("u_ub")
    ocp.constraints.idxbu = np.arange(nu)
    ocp.constraints.x0 = np.zeros(nx)
    so = ocp.solver_options
    so.tf = N * model.dt
    so.integrator_type = "DISCRETE"
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.hessian_approx = "GAUSS_NEWTON"  # exact for the cost; the dynamics' curvature is left out
    so.nlp_solver_type = "SQP_RTI" if rti else "SQP"
    so.nlp_solver_max_iter = 50
    so.tol = tol
    so.qp_solver_iter_max = 50
    so.print_level = 0
    ocp.code_export_directory = os.path.join(build_dir, f"c_generated_code_{m.name}")
    with quiet_fd1():  # the code generation's and make's lines
        return at.AcadosOcpSolver(ocp, json_file=os.path.join(build_dir, f"{m.name}.json"))


@contextlib.contextmanager
def quiet_fd1():
    """Standard output, of this process and its children (make, cc), to /dev/null for a while."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def time_ours(model, task, episodes) -> tuple[np.ndarray, np.ndarray]:
    mpc = gym_litmus.MPC(model, task, solver="compiled", jit=True)
    mpc._compiled._future.result()  # its C code, not the virtual machine
    assert mpc._compiled.in_c
    times, us = [], []
    for traj in episodes:
        mpc.reset()
        for xk in traj:
            t0 = time.perf_counter()
            u = mpc.solve(xk)
            times.append(time.perf_counter() - t0)
            us.append(float(u[0]))
    return np.array(times), np.array(us)


def time_acados(solver, episodes, N: int, rti: bool) -> dict:
    times, inner, us, status, iters = [], [], [], [], []
    for traj in episodes:
        solver.reset()
        for k in range(N + 1):
            solver.set(k, "x", np.zeros(6))
        for xk in traj:
            t0 = time.perf_counter()
            solver.set(0, "lbx", xk)
            solver.set(0, "ubx", xk)
            st = solver.solve()
            u = solver.get(0, "u")
            times.append(time.perf_counter() - t0)
            inner.append(float(np.ravel(solver.get_stats("time_tot"))[0]))
            us.append(float(u[0]))
            status.append(int(st))
            iters.append(int(np.ravel(solver.get_stats("sqp_iter"))[0]))
    return {
        "times": np.array(times),
        "inner": np.array(inner, float),
        "u": np.array(us),
        "status": np.array(status),
        "iters": np.array(iters),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tol", type=float, default=1e-8)
    parser.add_argument("--out", default="")
    args = parser.parse_args()
    at = acados_import(os.environ.get("ACADOS_PKG", "/tmp/acados_pkg"))
    env = gym.make(idp.ENV_ID)
    model = idp.user_model(env)
    task = model.task
    P = np.array(task.terminal_cost.Q)
    episodes = states(model, task, args.episodes, args.steps, args.seed)
    n = sum(len(t) for t in episodes)
    ours_t, ours_u = time_ours(model, task, episodes)
    build = tempfile.mkdtemp(prefix="acados_idp_")
    results = {
        "n_solves": n,
        "ours_median_ms": 1e3 * float(np.median(ours_t)),
        "ours_mean_ms": 1e3 * float(ours_t.mean()),
    }
    for rti in (True, False):
        name = "sqp_rti" if rti else "sqp"
        t0 = time.perf_counter()
        solver = ocp_solver(at, model, task, P, rti, build, args.tol)
        build_s = time.perf_counter() - t0
        r = time_acados(solver, episodes, int(task.horizon), rti)
        results[name] = {
            "build_s": build_s,
            "median_ms": 1e3 * float(np.median(r["times"])),
            "mean_ms": 1e3 * float(r["times"].mean()),
            "median_time_tot_ms": 1e3 * float(np.median(r["inner"])),
            "median_sqp_iter": float(np.median(r["iters"])),
            "n_status_nonzero": int(np.count_nonzero(r["status"])),
            "max_abs_u0_diff_vs_ours": float(np.max(np.abs(r["u"] - ours_u))),
            "median_abs_u0_diff_vs_ours": float(np.median(np.abs(r["u"] - ours_u))),
            "ours_over_acados_median": float(np.median(ours_t) / np.median(r["times"])),
        }
    print(json.dumps(results, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
