"""The solvers: their names and settings, the choice of one from the OCP (`choose_solver`, `is_qp`),
and MPC's solver calls (`_SolverMixin`): CasADi nlpsol instances (IPOPT, fatrop, sqpmethod with
HPIPM) or the direct SQP (`_StructuredSQP`), one per thread, each call bounded by the time limit."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from .buffers import _BUILD_LOCK, _BufferedFunction, _SolverBuffer
from .compile_cache import _deadline_callback, _stage_function
from .parallel import _GuardInterrupted, _GuardTimeout
from .solution import (INTERRUPTED_STATUS, NONFINITE_STATUS, NONFINITE_STATUSES, TIMEOUT_STATUS,
                       TIMEOUT_STATUSES, Solution)
from .sqp import _StructuredSQP

if TYPE_CHECKING:
    from .ocp import ParametricOCP

SOLVERS = ("ipopt", "fatrop", "sqp_hpipm", "sqp_hpipm_direct")  # names accepted by MPC(..., solver=...)
AUTO_SOLVER = "auto"  # MPC(..., solver="auto"), the default: choose_solver picks one of SOLVERS from the OCP
# choose_solver: an OCP with N·nx at least this takes sqp_hpipm_direct, smaller ones sqp_hpipm, whose loop
# in C wins where the QPs are cheap (measured: docs/fast_by_default.md, the constants behind the choices)
DIRECT_MIN_HORIZON_STATES = 200  # nonlinear OCPs
DIRECT_MIN_HORIZON_STATES_QP = 40  # QPs
DEFAULT_TOL = 1e-8  # NLP convergence tolerance (KKT residual, problem units)
DEFAULT_MAX_ITER = 200  # NLP iteration limit
WARM_MU_INIT = 1e-6  # IPOPT initial barrier parameter for warm-started solves
HPIPM_TOL = 1e-8  # residual tolerances of HPIPM's QP solves inside sqp_hpipm (at most MPC tol)
HPIPM_MODE = "speed"  # HPIPM's preset: "speed_abs", "speed", "balance" or "robust"
# HPIPM's initial barrier parameter in sqp_hpipm_direct (option "sqp_hpipm_direct.mu0"): fewer iterations
# than 1e2 on every task measured (docs/fast_by_default.md)
HPIPM_MU0 = 1.0
DIRECT_OPTIONS = ("sqp_hpipm_direct.library_dir", "sqp_hpipm_direct.mu0",
                  "sqp_hpipm_direct.ric_alg")  # solver_options of sqp_hpipm_direct
# IPOPT's statuses that we accept as a solution.
IPOPT_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
# Bounded solves (MPC option time_limit). Each solver call ends within the limit: IPOPT by its max_wall_time,
# sqp_hpipm by an iteration callback (compiled C, ~free), sqp_hpipm_direct by its own loop, and the solvers
# in GUARDED_SOLVERS, which have no time limit of their own, by running in a guard process that is killed
# and replaced when a call overruns (fatrop can loop forever on a NaN at its start; docs/bounded_solves.md).
DEFAULT_TIME_LIMIT = 10.0  # wall-time limit of one solver call [s]: ~100x the slowest cold solve measured here
GUARDED_SOLVERS = ("fatrop",)


def is_qp(ocp: ParametricOCP) -> bool:
    """True if, for fixed θ and p, the OCP is a QP in (x, u): dynamics and path constraints
    affine, stage and terminal costs quadratic (their Hessians free of x and u). Its terminal
    constraints (h_terminal) do not count here (see choose_solver)."""
    z = ca.vertcat(ocp.x, ocp.u)

    def affine(expr: ca.SX) -> bool:
        return expr.numel() == 0 or not ca.depends_on(ca.jacobian(expr, z), z)

    def quadratic(expr: ca.SX) -> bool:
        return not ca.depends_on(ca.hessian(expr, z)[0], z)

    return (affine(ocp.dynamics) and affine(ocp.h) and quadratic(ocp.stage_cost)
            and quadratic(ocp.terminal_cost))


def choose_solver(ocp: ParametricOCP) -> tuple[str, str]:
    """The solver of MPC(..., solver="auto") for this OCP, and the reason (one line).

    - terminal constraints (h_terminal): "fatrop" (neither SQP takes them; on cstr fatrop is about
      3x as fast as IPOPT);
    - otherwise "sqp_hpipm_direct" where the QPs dominate, N·nx ≥ DIRECT_MIN_HORIZON_STATES_QP for
      a QP (`is_qp`: one SQP iteration), ≥ DIRECT_MIN_HORIZON_STATES for a nonlinear OCP, and
      "sqp_hpipm" (CasADi's SQP, its loop in C) on smaller problems.
    Every solver falls back to IPOPT on failure (MPC's `fallback`). A task whose OCP needs
    another solver says so in its make_mpc (cartpole's swing-up: IPOPT)."""
    if ocp.nhf > 0:
        return "fatrop", f"terminal constraints (n_hf = {ocp.nhf}): fatrop, the fastest solver that takes them"
    qp = is_qp(ocp)
    kind, threshold = ("a QP", DIRECT_MIN_HORIZON_STATES_QP) if qp else ("nonlinear", DIRECT_MIN_HORIZON_STATES)
    size = ocp.N * ocp.nx
    if size >= threshold:
        return "sqp_hpipm_direct", f"{kind}, N·nx = {size} ≥ {threshold}: the QPs dominate, HPIPM called directly"
    return "sqp_hpipm", f"{kind}, N·nx = {size} < {threshold}: CasADi's SQP loop in C is faster on small problems"


class _SolverMixin:
    """MPC's solver instances and calls (state: see MPC.__init__)."""

    def _get_solver(self, kind: str, solver: str, warm: bool, tol: float | None = None) -> "_SolverBuffer | _StructuredSQP":
        """The nlpsol of one (problem kind, solver, warm, tol) combination for the calling thread,
        built on first use (tol None: the MPC's tolerance)."""
        key = (kind, solver, warm, tol)
        solvers = self._thread_local.__dict__.setdefault("solvers", {})
        if key not in solvers:
            with _BUILD_LOCK:
                if solver == "sqp_hpipm_direct":
                    tol_nlp = self.tol if tol is None else tol
                    prob = self._problems[kind]
                    library_dir = self._direct_library_dir
                    if library_dir is None:
                        from . import hpipm  # on first use (see _StructuredSQP)
                        library_dir = hpipm.default_library_dir()
                    solvers[key] = _StructuredSQP(prob, prob.stage_kkt(self.jit), tol_nlp, self.max_iter,
                                                  min(HPIPM_TOL, tol_nlp), HPIPM_MODE, self._direct_mu0, library_dir,
                                                  self._direct_ric_alg, self.time_limit, self._interrupt)
                    return solvers[key]
                if key not in self._solver_specs:
                    self._solver_specs[key] = self._solver_spec(*key)
                name, plugin, nlp, opts = self._solver_specs[key]
                solvers[key] = _SolverBuffer(ca.nlpsol(name, plugin, nlp, opts))
        return solvers[key]

    def _solver_spec(self, kind: str, solver: str, warm: bool, tol: float | None) -> tuple[str, str, dict, dict]:
        """(name, plugin, nlp, options) of ca.nlpsol for one combination of `_get_solver`."""
        tol_nlp = self.tol if tol is None else tol
        prob = self._problems[kind]
        nlp = {"x": prob.w, "f": prob.f, "g": prob.g, "p": prob.P}
        opts: dict[str, Any] = {"print_time": False}
        if solver == "ipopt":
            opts.update({"ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": tol_nlp,
                         "ipopt.max_iter": self.max_iter})
            if self.time_limit is not None:
                opts["ipopt.max_wall_time"] = self.time_limit
            if warm:
                opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": WARM_MU_INIT,
                             "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_bound_frac": 1e-9,
                             "ipopt.warm_start_slack_bound_push": 1e-9,
                             "ipopt.warm_start_slack_bound_frac": 1e-9,
                             "ipopt.warm_start_mult_bound_push": 1e-9})
        elif solver == "sqp_hpipm":  # CasADi's exact-Hessian SQP, QPs by its HPIPM plugin
            s, qp_tol = prob.stage_structure, min(HPIPM_TOL, tol_nlp)
            opts.update({"qpsol": "hpipm", "max_iter": self.max_iter, "tol_pr": tol_nlp, "tol_du": tol_nlp,
                         "print_header": False, "print_iteration": False, "print_status": False,
                         "qpsol_options": {"N": s["N"], "nx": s["nx"], "nu": s["nu"], "ng": s["ng"],
                                           "error_on_fail": False,
                                           "hpipm": {"mode": HPIPM_MODE, "iter_max": 100, "res_g_max": qp_tol,
                                                     "res_b_max": qp_tol, "res_d_max": qp_tol,
                                                     "res_m_max": qp_tol}}})
            deadline = None if self.time_limit is None else _deadline_callback(prob.nw, prob.ng, prob.P.numel())
            if deadline is not None:  # stops the SQP once the calling thread's deadline has passed
                opts["iteration_callback"], self._deadline_setters[kind] = deadline
        else:  # fatrop
            opts.update({"structure_detection": "manual", **prob.stage_structure,
                         "equality": [bool(e) for e in prob.is_equality],
                         "fatrop.print_level": 0, "fatrop.tol": tol_nlp, "fatrop.max_iter": self.max_iter})
            if warm:
                opts.update({"fatrop.mu_init": WARM_MU_INIT, "fatrop.bound_push": 1e-9, "fatrop.bound_frac": 1e-9})
        opts.update({k: v for k, v in self.solver_options.items() if k.split(".")[0] in (solver, "print_time")})
        if self.jit and solver in ("ipopt", "sqp_hpipm"):  # compiled stage-wise derivatives
            stages = prob.stage_kkt(True)
            opts["hess_lag"] = stages.hessian_function(upper=solver == "ipopt")
            jac_fg = stages.jac_fg_function()
            if solver == "sqp_hpipm":
                opts["jac_fg"] = jac_fg
            else:
                x, p = ca.MX.sym("x", prob.nw), ca.MX.sym("p", prob.P.numel())
                f, grad_f, g, jac_g = jac_fg(x, p)
                opts["grad_f"] = ca.Function("stagewise_grad_f", [x, p], [f, grad_f], ["x", "p"], ["f", "grad_f_x"])
                opts["jac_g"] = ca.Function("stagewise_jac_g", [x, p], [g, jac_g], ["x", "p"], ["g", "jac_g_x"])
        plugin = "sqpmethod" if solver == "sqp_hpipm" else solver
        if solver == "sqp_hpipm":  # plugin options given as "sqpmethod.<name>"
            opts.update({k.split(".", 1)[1]: v for k, v in self.solver_options.items()
                         if k.startswith("sqpmethod.")})
        return f"mpc_{kind}_{solver}_{'warm' if warm else 'cold'}", plugin, nlp, opts

    def _solve_nlp(self, kind: str, solver: str, P: np.ndarray, warm_start: Solution | None,
                   tol: float | None = None) -> Solution:
        prob = self._problems[kind]
        key = (kind, solver, warm_start is not None, tol)
        nlpsol = self._get_solver(*key)
        guess = self._initial_guess(kind, P, warm_start)
        inputs = {"p": P, "lbx": prob.lbw, "ubx": prob.ubw, "lbg": prob.lbg, "ubg": prob.ubg, **guess}
        limit = self.time_limit
        guarded = limit is not None and solver in GUARDED_SOLVERS
        guard = self._guard_process(key) if guarded else None  # (forked before the clock starts)
        t0 = time.perf_counter()
        res = None
        try:
            if self._interrupt.is_set():
                status = INTERRUPTED_STATUS
            elif limit is None:
                res, stats = nlpsol(**inputs)
            elif guarded:
                status = NONFINITE_STATUS if not self._finite_at(kind, guess["x0"], P) else None
                if status is None:
                    res, stats = guard.call(key, inputs, t0 + limit, self._interrupt)
            else:
                if solver == "sqp_hpipm" and kind in self._deadline_setters:
                    self._deadline_setters[kind](limit)
                res, stats = nlpsol(**inputs)
        except _GuardTimeout:
            status = TIMEOUT_STATUS
        except _GuardInterrupted:
            status = INTERRUPTED_STATUS
        except RuntimeError as err:  # an exception inside the solver plugin
            status = f"exception: {str(err).splitlines()[-1][:200]}"
        solve_time = time.perf_counter() - t0
        if res is not None:
            status = str(stats.get("return_status", "unknown"))
            success = bool(stats.get("success", False)) or status in IPOPT_SUCCESS
            iterations = int(stats.get("iter_count", 0))
            w, lam_g, lam_x, g, value = res["x"], res["lam_g"], res["lam_x"], res["g"], float(res["f"][0])
            if status == "User_Requested_Stop":  # sqp_hpipm's deadline callback
                status = TIMEOUT_STATUS
        else:
            success, iterations = False, 0
            w = guess["x0"].copy()
            lam_g, lam_x, value, g = np.zeros(prob.ng), np.zeros(prob.nw), np.nan, None
        if limit is not None and solve_time > limit and status not in TIMEOUT_STATUSES:  # never silent
            status, success = TIMEOUT_STATUS, False
        finite = np.isfinite(w).all() and np.isfinite(lam_g).all() and np.isfinite(lam_x).all()
        if not finite:
            success = False
            w = np.where(np.isfinite(w), w, guess["x0"])
            lam_g, lam_x = np.nan_to_num(lam_g), np.nan_to_num(lam_x)
        u0 = w[prob.idx_u[0]]
        if not np.all(np.isfinite(u0)):
            u0 = 0.5 * (np.nan_to_num(self.ocp.u_lb) + np.nan_to_num(self.ocp.u_ub))
        u0 = np.clip(u0, self.ocp.u_lb, self.ocp.u_ub)
        return Solution(
            success=success, status=status, iterations=iterations, solve_time=solve_time,
            u0=u0, value=value, x=w[prob.idx_x], u=w[prob.idx_u], kind=kind,
            w=w, lam_g=lam_g, lam_x=lam_x, P=P, solver=solver, g=g if finite else None,
            timed_out=status in TIMEOUT_STATUSES, nonfinite=status in NONFINITE_STATUSES)

    def _finite_at(self, kind: str, w: np.ndarray, P: np.ndarray) -> bool:
        """Whether f and g of problem `kind` are finite at the point w (one evaluation)."""
        if kind not in self._fg:
            with _BUILD_LOCK:
                prob = self._problems[kind]  # compiled with jit: ~1 % of a cstr warm solve in CasADi's VM
                self._fg[kind] = _BufferedFunction(_stage_function(f"mpc_{kind}_fg", [prob.w, prob.P],
                                                                   [prob.f, prob.g], self.jit))
        f, g = self._fg[kind](w, P)
        return bool(np.isfinite(f).all() and np.isfinite(g).all())
