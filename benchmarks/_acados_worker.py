"""acados side of benchmarks/acados_comparison.py; runs in the acados venv, NOT the project's.

It is started by acados_comparison.py as a separate process (with ACADOS_SOURCE_DIR, TERA_PATH and
LD_LIBRARY_PATH set; in the project's process that LD_LIBRARY_PATH makes CasADi's HPIPM plugin load
acados' libhpipm.so and segfault). Protocol (line-based on stdin/stdout, data through files):

    argv: problem.npz   with the discrete dynamics (a serialized CasADi Function x, u -> x+, the
                        project's RK4 map), cost weights, x_ref, bounds, N, dt, tol, the states
    stdin "round <out.npz>" -> solves the closed-loop states once (warm-started: each solve starts
                        from the previous state's solution shifted one stage), writes times, iterations,
                        u0 to out.npz and answers "done" on stdout
    stdin "quit"        -> exits

Only numpy, casadi and acados are imported here.
"""

import json
import os
import sys
import time

import casadi as ca
import numpy as np
from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver


def build_solver(prob: dict, build_dir: str) -> AcadosOcpSolver:
    F = ca.Function.deserialize(str(prob["dynamics"]))
    nx, nu, N, dt = F.size1_in(0), F.size1_in(1), int(prob["N"]), float(prob["dt"])
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)

    model = AcadosModel()
    model.name = f"chain_{nx}"
    model.x, model.u = x, u
    model.disc_dyn_expr = F(x, u)

    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    ocp.solver_options.tf = N * dt
    # stage cost 0.5 (x - x_ref)' diag(q) (x - x_ref) + 0.5 u' diag(r) u. acados 0.2.2 multiplies every
    # stage cost by its time step (terminal cost: not), hence W = diag(q, r) / dt.
    q, r = np.asarray(prob["q"], float), np.asarray(prob["r"], float)
    ocp.cost.cost_type, ocp.cost.cost_type_e = "LINEAR_LS", "LINEAR_LS"
    ocp.cost.Vx = np.vstack([np.eye(nx), np.zeros((nu, nx))])
    ocp.cost.Vu = np.vstack([np.zeros((nx, nu)), np.eye(nu)])
    ocp.cost.W = np.diag(np.concatenate([q, r])) / dt
    ocp.cost.yref = np.concatenate([prob["x_ref"], np.zeros(nu)])
    ocp.cost.Vx_e = np.eye(nx)
    ocp.cost.W_e = np.diag(q) * float(prob["terminal_scale"])
    ocp.cost.yref_e = np.asarray(prob["x_ref"], float)

    ocp.constraints.x0 = np.asarray(prob["states"][0], float)
    ocp.constraints.lbu, ocp.constraints.ubu = np.asarray(prob["u_lb"]), np.asarray(prob["u_ub"])
    ocp.constraints.idxbu = np.arange(nu)

    so = ocp.solver_options
    so.integrator_type = "DISCRETE"
    so.nlp_solver_type = "SQP"
    so.hessian_approx = "EXACT"
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    tol = float(prob["tol"])
    so.nlp_solver_tol_stat = so.nlp_solver_tol_eq = so.nlp_solver_tol_ineq = so.nlp_solver_tol_comp = tol
    so.qp_tol = tol  # HPIPM residual tolerances, as ours (HPIPM_TOL)
    so.nlp_solver_max_iter = int(prob["max_iter"])
    so.qp_solver_iter_max = 100
    so.hpipm_mode = str(prob["hpipm_mode"])  # ours: mpc_core.HPIPM_MODE
    so.qp_solver_warm_start = 0  # ours: HPIPM starts each QP cold as well
    so.print_level = 0
    ocp.code_export_directory = os.path.join(build_dir, "c_generated_code")
    return AcadosOcpSolver(ocp, json_file=os.path.join(build_dir, "acados_ocp.json"), verbose=False)


def one_round(solver: AcadosOcpSolver, prob: dict) -> dict:
    states, N = np.asarray(prob["states"], float), int(prob["N"])
    nx, nu = states.shape[1], len(prob["u_lb"])
    # a fixed starting iterate for the first state (held state, zero input), as ours cold start
    for k in range(N + 1):
        solver.set(k, "x", states[0])
        if k < N:
            solver.set(k, "u", np.zeros(nu))
            solver.set(k, "pi", np.zeros(nx))
        solver.set(k, "lam", np.zeros_like(solver.get(k, "lam")))
    out = {k: [] for k in ("wall_s", "time_tot_s", "time_lin_s", "time_qp_s", "time_reg_s", "time_qp_solver_call_s",
                           "set_s",
                           "iterations", "qp_iterations", "status")}
    u0s = []
    for s in states:
        t0 = time.perf_counter()
        solver.set(0, "lbx", s)
        solver.set(0, "ubx", s)
        t1 = time.perf_counter()
        status = solver.solve()
        t2 = time.perf_counter()
        out["set_s"].append(t1 - t0)
        out["wall_s"].append(t2 - t1)
        for key in ("time_tot", "time_lin", "time_qp", "time_reg", "time_qp_solver_call"):
            out[key + "_s"].append(float(np.ravel(solver.get_stats(key))[0]))
        out["iterations"].append(int(np.ravel(solver.get_stats("sqp_iter"))[0]))
        out["qp_iterations"].append(int(np.sum(solver.get_stats("qp_iter"))))  # HPIPM iterations, all QPs
        out["status"].append(int(status))
        u0s.append(solver.get(0, "u"))
        # shift the iterate one stage for the next state (as MPC.shift: the last stage repeated)
        xs = [solver.get(k, "x") for k in range(N + 1)]
        us = [solver.get(k, "u") for k in range(N)]
        pis = [solver.get(k, "pi") for k in range(N)]
        lams = [solver.get(k, "lam") for k in range(N + 1)]
        for k in range(N + 1):
            solver.set(k, "x", xs[min(k + 1, N)])
            if k < N:
                solver.set(k, "u", us[min(k + 1, N - 1)])
                solver.set(k, "pi", pis[min(k + 1, N - 1)])
            if k + 1 < N:  # lam has stage-dependent sizes (x0 bounds at stage 0, none at N)
                nxt = lams[k + 1]
                solver.set(k, "lam", nxt if nxt.size == lams[k].size else lams[k])
    res = {k: np.asarray(v) for k, v in out.items()}
    res["u0"] = np.asarray(u0s)
    return res


def main() -> None:
    prob_path = sys.argv[1]
    with np.load(prob_path, allow_pickle=False) as f:
        prob = {k: f[k] for k in f.files}
    build_dir = os.path.join(os.path.dirname(os.path.abspath(prob_path)), "acados_build")
    os.makedirs(build_dir, exist_ok=True)
    cwd = os.getcwd()
    os.chdir(build_dir)  # acados writes its build files relative to the working directory
    t0 = time.perf_counter()
    solver = build_solver(prob, build_dir)
    os.chdir(cwd)
    print(json.dumps({"ready": True, "build_s": time.perf_counter() - t0}), flush=True)
    for line in sys.stdin:
        cmd = line.split()
        if not cmd or cmd[0] == "quit":
            break
        if cmd[0] == "round":
            np.savez(cmd[1], **one_round(solver, prob))
            print(json.dumps({"done": cmd[1]}), flush=True)


if __name__ == "__main__":
    main()
