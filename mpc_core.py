"""Parametric MPC as a differentiable function approximator for reinforcement learning.

The MPC scheme V_θ(s) (paper eq. V_NLP), its action-value twin Q_θ(s, a) (eq. Q_NLP, first
input fixed to a) and the policy π_θ(s) = u0* are solved with CasADi. Their sensitivities
come analytically from the primal-dual solution:

- ∇θV and ∇θQ are the gradient of the Lagrangian w.r.t. θ at the solution (eq. V_Q_gradient);
- ∂π/∂θ follows from the implicit function theorem on the KKT conditions restricted to the
  active set. The reduced KKT matrix is sparse and factorized once (sparse LU) per solution,
  then reused for every right-hand side (Jacobian rows, vector-Jacobian products).

Reading order: ParametricOCP (the problem), Solution (what a solve returns), MPC (transcription,
solvers, solve/solve_batch, sensitivities), MPCLayer (torch).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import time
from typing import Any, Mapping, Sequence

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

SOLVERS = ("ipopt", "fatrop")  # names accepted by MPC(..., solver=...)
DEFAULT_TOL = 1e-8  # NLP convergence tolerance (KKT residual, problem units)
DEFAULT_MAX_ITER = 200  # NLP iteration limit
WARM_MU_INIT = 1e-6  # IPOPT initial barrier parameter for warm-started solves
# IPOPT's statuses that we accept as a solution.
IPOPT_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


# --------------------------------------------------------------------------------------
# The problem
# --------------------------------------------------------------------------------------


def _as_column(expr: Any, name: str) -> ca.SX:
    """Return expr as an SX column vector or raise naming `name`."""
    if expr is None:
        return ca.SX(0, 1)
    expr = ca.SX(expr)
    if expr.size2() != 1 and expr.size1() == 1:
        expr = expr.T
    if expr.size2() != 1:
        raise ValueError(f"{name} must be a vector expression, got shape {expr.shape}")
    return expr


def _check_symbolic(sym: ca.SX, name: str) -> None:
    if not isinstance(sym, ca.SX) or not sym.is_valid_input():
        raise TypeError(f"{name} must be a purely symbolic casadi.SX (from ca.SX.sym)")


def _row_major(sym: ca.SX) -> ca.SX:
    """Entries of a symbolic matrix as a column, in numpy's (row-major) order."""
    return ca.vec(sym.T)


def _entry_names(name: str, shape: tuple[int, int]) -> list[str]:
    """Names of the scalar entries of a parameter: b -> b_0, b_1; A -> A_0_0, A_0_1, ..."""
    rows, cols = shape
    if cols == 1:
        return [f"{name}_{i}" for i in range(rows)]
    return [f"{name}_{i}_{j}" for i in range(rows) for j in range(cols)]


class ParametricOCP:
    """A discounted optimal control problem whose model, cost and constraints depend on θ.

        min  cost_offset + Σ_{k<N} γ^k [ℓ(x_k, u_k) + ρ(σ_k)] + γ^N [V^f(x_N) + ρ^f(σ_N)]
        s.t. x_0 = s,  x_{k+1} = f(x_k, u_k),  u_lb ≤ u_k ≤ u_ub,
             h(x_k, u_k) ≤ σ_k,  h^f(x_N) ≤ σ_N,  σ ≥ 0,
        ρ(σ) = h_weightᵀσ + ½ σᵀ diag(h_quadratic_weight) σ.

    Args:
        x, u: state (nx,) and input (nu,) symbols.
        theta: learnable parameters, name -> symbolic SX of any 2-D shape.
        dynamics: f_θ(x, u), (nx,) expression, discrete time.
        stage_cost, terminal_cost: scalar expressions ℓ_θ(x, u) and V^f_θ(x).
        u_lb, u_ub: hard input bounds, (nu,) arrays (never relaxed).
        h, h_terminal: optional path (function of x, u) and terminal (function of x)
            inequality constraints ≤ 0, each relaxed by its own slacks.
        h_weight, h_terminal_weight: linear slack penalties (n_h,), (n_hf,) (> 0). The terminal
            weight defaults to h_weight when the sizes agree.
        h_quadratic_weight, h_terminal_quadratic_weight: optional quadratic slack penalties.
        cost_offset: optional scalar expression of θ and p added undiscounted (e.g. V0).
        N: horizon (number of inputs); gamma: discount factor.
        p: optional non-learnable parameters, name -> symbolic SX (references, forecasts).
    """

    def __init__(
        self,
        x: ca.SX,
        u: ca.SX,
        theta: Mapping[str, ca.SX],
        dynamics: Any,
        stage_cost: Any,
        terminal_cost: Any,
        u_lb: Any,
        u_ub: Any,
        h: Any = None,
        h_weight: Any = None,
        h_terminal: Any = None,
        h_terminal_weight: Any = None,
        h_quadratic_weight: Any = None,
        h_terminal_quadratic_weight: Any = None,
        cost_offset: Any = None,
        N: int = 40,
        gamma: float = 1.0,
        p: Mapping[str, ca.SX] | None = None,
    ) -> None:
        _check_symbolic(x, "x")
        _check_symbolic(u, "u")
        self.x, self.u = _as_column(x, "x"), _as_column(u, "u")
        self.nx, self.nu = self.x.numel(), self.u.numel()
        if not isinstance(N, (int, np.integer)) or N < 1:
            raise ValueError(f"N must be a positive integer, got {N!r}")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma}")
        self.N, self.gamma = int(N), float(gamma)

        self.theta = dict(theta)
        self.p = dict(p or {})
        for group, syms in (("theta", self.theta), ("p", self.p)):
            for name, sym in syms.items():
                _check_symbolic(sym, f"{group}[{name!r}]")
        self.theta_flat = ca.vertcat(*[_row_major(s) for s in self.theta.values()]) if self.theta else ca.SX(0, 1)
        self.p_flat = ca.vertcat(*[_row_major(s) for s in self.p.values()]) if self.p else ca.SX(0, 1)

        self.dynamics = _as_column(dynamics, "dynamics")
        if self.dynamics.numel() != self.nx:
            raise ValueError(f"dynamics has {self.dynamics.numel()} entries, expected nx = {self.nx}")
        self.stage_cost = ca.SX(stage_cost)
        self.terminal_cost = ca.SX(terminal_cost)
        self.cost_offset = ca.SX(0) if cost_offset is None else ca.SX(cost_offset)
        for name, expr in (("stage_cost", self.stage_cost), ("terminal_cost", self.terminal_cost),
                           ("cost_offset", self.cost_offset)):
            if expr.numel() != 1:
                raise ValueError(f"{name} must be scalar, got shape {expr.shape}")

        self.u_lb = np.broadcast_to(np.asarray(u_lb, float), (self.nu,)).copy()
        self.u_ub = np.broadcast_to(np.asarray(u_ub, float), (self.nu,)).copy()
        if np.any(self.u_lb > self.u_ub):
            raise ValueError("u_lb must not exceed u_ub")

        self.h = _as_column(h, "h")
        self.h_terminal = _as_column(h_terminal, "h_terminal")
        self.nh, self.nhf = self.h.numel(), self.h_terminal.numel()
        self.h_weight = self._weight(h_weight, self.nh, "h_weight", required=True)
        if h_terminal_weight is None and self.nhf == self.nh:
            h_terminal_weight = h_weight
        self.h_terminal_weight = self._weight(h_terminal_weight, self.nhf, "h_terminal_weight", required=True)
        self.h_quadratic_weight = self._weight(h_quadratic_weight, self.nh, "h_quadratic_weight")
        self.h_terminal_quadratic_weight = self._weight(
            h_terminal_quadratic_weight if h_terminal_quadratic_weight is not None
            else (h_quadratic_weight if self.nhf == self.nh else None),
            self.nhf, "h_terminal_quadratic_weight")

        allowed_stage = [self.x, self.u, self.theta_flat, self.p_flat]
        self._check_depends_only(self.dynamics, allowed_stage, "dynamics")
        self._check_depends_only(self.stage_cost, allowed_stage, "stage_cost")
        self._check_depends_only(self.h, allowed_stage, "h")
        allowed_terminal = [self.x, self.theta_flat, self.p_flat]
        self._check_depends_only(self.terminal_cost, allowed_terminal, "terminal_cost")
        self._check_depends_only(self.h_terminal, allowed_terminal, "h_terminal")
        self._check_depends_only(self.cost_offset, [self.theta_flat, self.p_flat], "cost_offset")

    @staticmethod
    def _weight(w: Any, n: int, name: str, required: bool = False) -> np.ndarray:
        if w is None:
            if required and n > 0:
                raise ValueError(f"{name} is required when its constraint has {n} rows")
            return np.zeros(n)
        w = np.broadcast_to(np.asarray(w, float), (n,)).copy()
        if np.any(w < 0) or not np.all(np.isfinite(w)):
            raise ValueError(f"{name} must be finite and non-negative")
        return w

    @staticmethod
    def _check_depends_only(expr: ca.SX, allowed: list[ca.SX], name: str) -> None:
        free = ca.symvar(expr)
        known = {s.name() for a in allowed for s in ca.symvar(a)}
        unknown = sorted({s.name() for s in free} - known)
        if unknown:
            raise ValueError(f"{name} depends on symbols that are neither x, u, θ nor p: {unknown}")


# --------------------------------------------------------------------------------------
# What a solve returns
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class Solution:
    """One solve of the V-problem (action is None) or the Q-problem (u0 = action).

    Public fields: success, status, iterations, solve_time [s], u0 (nu,), value (float),
    x (N+1, nx), u (N, nu). The primal-dual internals (w, lam_g, lam_x in the layout of the
    problem that was solved, and the parameter vector P = [s, a, θ, p]) make the solution
    a valid warm start and let the MPC compute sensitivities without re-solving.
    """

    success: bool
    status: str
    iterations: int
    solve_time: float
    u0: np.ndarray
    value: float
    x: np.ndarray
    u: np.ndarray
    kind: str  # "V" or "Q"
    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    P: np.ndarray
    solver: str = "ipopt"
    _kkt: Any = dataclasses.field(default=None, repr=False, compare=False)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_kkt"] = None  # factorizations stay in the process that made them
        return state


@dataclasses.dataclass
class _KKT:
    """The factorized reduced KKT system of one solution (see MPC.kkt_system)."""

    matrix: sp.csc_matrix  # K = [[H_FF, J_EFᵀ], [J_EF, 0]]
    rhs_theta: sp.csc_matrix  # R = [∂²L/∂w_F∂θ ; ∂g_E/∂θ]
    u0_rows: np.ndarray  # for each u0 component, its row in K, or -1 if at an active bound
    lu: Any  # scipy SuperLU of `matrix`, or None if it was singular


# --------------------------------------------------------------------------------------
# The MPC
# --------------------------------------------------------------------------------------


class _Transcription:
    """Multiple-shooting NLP of one problem kind, variables and constraints in stage order.

    Stage k < N has variables [x_k, u_k, σ_k] and constraints [gap_k, (x_0 - s), (u_0 - a), h_k - σ_k];
    stage N has [x_N, σ_N] and [h^f - σ_N]. This is the order fatrop needs.
    """

    def __init__(self, ocp: ParametricOCP, with_action: bool) -> None:
        nx, nu, nh, nhf, N = ocp.nx, ocp.nu, ocp.nh, ocp.nhf, ocp.N
        s, a = ca.SX.sym("s", nx), ca.SX.sym("a", nu)
        self.P = ca.vertcat(s, a, ocp.theta_flat, ocp.p_flat)
        stage_fn = ca.Function("stage", [ocp.x, ocp.u, ocp.theta_flat, ocp.p_flat],
                               [ocp.dynamics, ocp.stage_cost, ocp.h])
        term_fn = ca.Function("terminal", [ocp.x, ocp.theta_flat, ocp.p_flat], [ocp.terminal_cost, ocp.h_terminal])

        xs = [ca.SX.sym(f"x_{k}", nx) for k in range(N + 1)]
        us = [ca.SX.sym(f"u_{k}", nu) for k in range(N)]
        sig = [ca.SX.sym(f"sigma_{k}", nh) for k in range(N)]
        sigN = ca.SX.sym("sigma_N", nhf)

        w, lbw, ubw, g, lbg, ubg = [], [], [], [], [], []
        self.idx_x, self.idx_u, self.idx_sig = [], [], []
        self.idx_gap, self.idx_h = [], []
        self.idx_s = self.idx_a = np.zeros(0, int)
        stage_nx, stage_nu, stage_ng = [], [], []
        nw = ng = 0
        objective = ocp.cost_offset
        th, pp = ocp.theta_flat, ocp.p_flat

        def add_var(v: ca.SX, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
            nonlocal nw
            w.append(v), lbw.append(lb), ubw.append(ub)
            nw += v.numel()
            return np.arange(nw - v.numel(), nw)

        def add_con(c: ca.SX, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
            nonlocal ng
            g.append(c), lbg.append(lb), ubg.append(ub)
            ng += c.numel()
            return np.arange(ng - c.numel(), ng)

        for k in range(N):
            self.idx_x.append(add_var(xs[k], np.full(nx, -np.inf), np.full(nx, np.inf)))
            u_lb, u_ub = (np.full(nu, -np.inf), np.full(nu, np.inf)) if (with_action and k == 0) else (ocp.u_lb, ocp.u_ub)
            self.idx_u.append(add_var(us[k], u_lb, u_ub))
            self.idx_sig.append(add_var(sig[k], np.zeros(nh), np.full(nh, np.inf)))
            f_k, l_k, h_k = stage_fn(xs[k], us[k], th, pp)
            self.idx_gap.append(add_con(xs[k + 1] - f_k, np.zeros(nx), np.zeros(nx)))
            ng_gap = ng
            if k == 0:
                self.idx_s = add_con(xs[0] - s, np.zeros(nx), np.zeros(nx))
                if with_action:
                    self.idx_a = add_con(us[0] - a, np.zeros(nu), np.zeros(nu))
            self.idx_h.append(add_con(h_k - sig[k], np.full(nh, -np.inf), np.zeros(nh)))
            stage_nx.append(nx), stage_nu.append(nu + nh), stage_ng.append(ng - ng_gap)
            penalty = ca.dot(ocp.h_weight, sig[k]) + 0.5 * ca.dot(ocp.h_quadratic_weight, sig[k] ** 2)
            objective += ocp.gamma**k * (l_k + penalty)
        self.idx_x.append(add_var(xs[N], np.full(nx, -np.inf), np.full(nx, np.inf)))
        self.idx_sigN = add_var(sigN, np.zeros(nhf), np.full(nhf, np.inf))
        vf, hf = term_fn(xs[N], th, pp)
        ng_before = ng
        self.idx_hN = add_con(hf - sigN, np.full(nhf, -np.inf), np.zeros(nhf))
        stage_nx.append(nx), stage_nu.append(nhf), stage_ng.append(ng - ng_before)
        penaltyN = ca.dot(ocp.h_terminal_weight, sigN) + 0.5 * ca.dot(ocp.h_terminal_quadratic_weight, sigN**2)
        objective += ocp.gamma**N * (vf + penaltyN)

        self.idx_x, self.idx_u = np.array(self.idx_x), np.array(self.idx_u)
        self.idx_sig = np.array(self.idx_sig).reshape(N, nh)
        self.idx_gap, self.idx_h = np.array(self.idx_gap), np.array(self.idx_h).reshape(N, nh)
        self.w, self.g, self.f = ca.vertcat(*w), ca.vertcat(*g), objective
        self.lbw, self.ubw = np.concatenate(lbw), np.concatenate(ubw)
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        self.is_equality = self.lbg == self.ubg
        self.stage_structure = dict(N=N, nx=stage_nx, nu=stage_nu, ng=stage_ng)
        self.nw, self.ng = nw, ng
        self.with_action = with_action

        # Sensitivity building blocks, one CasADi Function each, built once.
        lam_g = ca.SX.sym("lam_g", ng)
        lagrangian = self.f + ca.dot(lam_g, self.g)
        n_s, n_a, n_theta = nx, nu, ocp.theta_flat.numel()
        theta_in_P = slice(n_s + n_a, n_s + n_a + n_theta)
        grad_w = ca.gradient(lagrangian, self.w)
        self.kkt_blocks = ca.Function(
            "kkt_blocks", [self.w, lam_g, self.P],
            [ca.hessian(lagrangian, self.w)[0], ca.jacobian(self.g, self.w),
             ca.jacobian(grad_w, ocp.theta_flat), ca.jacobian(self.g, ocp.theta_flat)],
            ["w", "lam_g", "P"], ["H", "J", "H_theta", "J_theta"])
        self.lagrangian_gradient = ca.Function(
            "lagrangian_gradient_P", [self.w, lam_g, self.P], [ca.gradient(lagrangian, self.P)])
        self.constraints = ca.Function("constraints", [self.w, self.P], [self.g, self.f])
        self.theta_in_P = theta_in_P


class MPC:
    """A parametric MPC: V/Q solves with warm starts, batches, and analytic sensitivities.

    Args:
        ocp: the problem.
        theta0: initial θ, name -> array (every name of ocp.theta).
        solver: "ipopt" (default) or "fatrop" (structure-exploiting interior point; falls
            back to IPOPT on failure when `fallback` is True).
        p0: default values of the non-learnable parameters, name -> array.
        tol: NLP tolerance; max_iter: iteration limit; fallback: retry a failed structured
            solve with IPOPT; solver_options: extra options passed to casadi.nlpsol (plugin
            options prefixed as CasADi wants, e.g. {"ipopt.linear_solver": "mumps"}).
        active_set_tol: a bound or inequality counts as active when its multiplier exceeds
            max(distance to the bound, active_set_tol).
    """

    def __init__(
        self,
        ocp: ParametricOCP,
        theta0: Mapping[str, Any],
        solver: str = "ipopt",
        p0: Mapping[str, Any] | None = None,
        tol: float = DEFAULT_TOL,
        max_iter: int = DEFAULT_MAX_ITER,
        fallback: bool = True,
        solver_options: Mapping[str, Any] | None = None,
        active_set_tol: float = 1e-12,
    ) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver {solver!r}; known solvers: {', '.join(SOLVERS)}")
        self.ocp, self.solver, self.fallback = ocp, solver, fallback
        self.tol, self.max_iter, self.active_set_tol = float(tol), int(max_iter), float(active_set_tol)
        self.solver_options = dict(solver_options or {})
        self.N, self.nx, self.nu = ocp.N, ocp.nx, ocp.nu

        self._theta_shapes = {n: s.shape for n, s in ocp.theta.items()}
        self._p_shapes = {n: s.shape for n, s in ocp.p.items()}
        self.theta_names = [e for n, shp in self._theta_shapes.items() for e in _entry_names(n, shp)]
        self.p_names = [e for n, shp in self._p_shapes.items() for e in _entry_names(n, shp)]
        self.n_theta, self.n_p = len(self.theta_names), len(self.p_names)
        missing = set(self._theta_shapes) - set(theta0)
        if missing:
            raise ValueError(f"theta0 misses values for {sorted(missing)}")
        self._theta = self._flatten(theta0, self._theta_shapes, None, "theta")
        p0 = dict(p0 or {})
        missing_p = set(self._p_shapes) - set(p0)
        if missing_p:
            raise ValueError(f"p0 misses values for {sorted(missing_p)}")
        self.p0 = self._flatten(p0, self._p_shapes, None, "p")

        self._problems = {"V": _Transcription(ocp, with_action=False), "Q": _Transcription(ocp, with_action=True)}
        self._solvers: dict[tuple[str, str, bool], ca.Function] = {}
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._pool_workers = 0

    # ---- θ and p handling -------------------------------------------------------------

    @property
    def theta(self) -> np.ndarray:
        """Current θ, flat (n_theta,), laid out as self.theta_names."""
        return self._theta.copy()

    @theta.setter
    def theta(self, value: Any) -> None:
        self._theta = self._parse_theta(value)

    def unflatten(self, vec: Any) -> dict[str, np.ndarray]:
        """Flat θ (n_theta,) -> dict name -> array of the declared shape (row-major)."""
        vec = self._parse_theta(vec)
        out, i = {}, 0
        for name, (r, c) in self._theta_shapes.items():
            out[name] = vec[i:i + r * c].reshape(r, c) if c > 1 else vec[i:i + r]
            i += r * c
        return out

    def _flatten(self, values: Mapping[str, Any], shapes: dict, base: np.ndarray | None, group: str) -> np.ndarray:
        unknown = sorted(set(values) - set(shapes))
        if unknown:
            raise ValueError(f"unknown {group} names {unknown}; known: {list(shapes)}")
        parts, i = [], 0
        for name, (r, c) in shapes.items():
            if name in values:
                arr = np.asarray(values[name], dtype=float)
                if arr.size != r * c or (arr.ndim == 2 and arr.shape != (r, c) and c > 1):
                    raise ValueError(f"{group}[{name!r}] has shape {arr.shape}, expected {(r, c) if c > 1 else (r,)}")
                parts.append(arr.reshape(-1))
            else:
                parts.append(base[i:i + r * c])
            i += r * c
        flat = np.concatenate(parts) if parts else np.zeros(0)
        if not np.all(np.isfinite(flat)):
            raise ValueError(f"{group} contains NaN or inf")
        return flat

    def _parse_theta(self, theta: Any) -> np.ndarray:
        if theta is None:
            return self._theta.copy()
        if isinstance(theta, Mapping):
            return self._flatten(theta, self._theta_shapes, self._theta, "theta")
        vec = np.asarray(theta, dtype=float)
        if vec.shape != (self.n_theta,):
            raise ValueError(f"theta has shape {vec.shape}, expected ({self.n_theta},) laid out as mpc.theta_names")
        if not np.all(np.isfinite(vec)):
            raise ValueError("theta contains NaN or inf")
        return vec.copy()

    def _parse_p(self, p: Any) -> np.ndarray:
        if p is None:
            return self.p0
        if isinstance(p, Mapping):
            return self._flatten(p, self._p_shapes, self.p0, "p")
        vec = np.asarray(p, dtype=float)
        if vec.shape != (self.n_p,):
            raise ValueError(f"p has shape {vec.shape}, expected ({self.n_p},) laid out as mpc.p_names")
        if not np.all(np.isfinite(vec)):
            raise ValueError("p contains NaN or inf")
        return vec

    def _parse_vector(self, v: Any, n: int, name: str) -> np.ndarray:
        vec = np.asarray(v, dtype=float)
        if vec.shape != (n,):
            raise ValueError(f"{name} has shape {vec.shape}, expected ({n},)")
        if not np.all(np.isfinite(vec)):
            raise ValueError(f"{name} contains NaN or inf")
        return vec

    # ---- solvers --------------------------------------------------------------------------

    def _get_solver(self, kind: str, solver: str, warm: bool) -> ca.Function:
        """The nlpsol of one (problem kind, solver, warm) combination, built on first use."""
        key = (kind, solver, warm)
        if key not in self._solvers:
            prob = self._problems[kind]
            nlp = {"x": prob.w, "f": prob.f, "g": prob.g, "p": prob.P}
            opts: dict[str, Any] = {"print_time": False}
            if solver == "ipopt":
                opts.update({"ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": self.tol,
                             "ipopt.max_iter": self.max_iter})
                if warm:
                    opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": WARM_MU_INIT,
                                 "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_bound_frac": 1e-9,
                                 "ipopt.warm_start_slack_bound_push": 1e-9,
                                 "ipopt.warm_start_slack_bound_frac": 1e-9,
                                 "ipopt.warm_start_mult_bound_push": 1e-9})
            else:  # fatrop
                opts.update({"structure_detection": "manual", **prob.stage_structure,
                             "equality": [bool(e) for e in prob.is_equality],
                             "fatrop.print_level": 0, "fatrop.tol": self.tol, "fatrop.max_iter": self.max_iter})
                if warm:
                    opts.update({"fatrop.mu_init": WARM_MU_INIT, "fatrop.bound_push": 1e-9, "fatrop.bound_frac": 1e-9})
            opts.update({k: v for k, v in self.solver_options.items() if k.split(".")[0] in (solver, "print_time")})
            self._solvers[key] = ca.nlpsol(f"mpc_{kind}_{solver}_{'warm' if warm else 'cold'}", solver, nlp, opts)
        return self._solvers[key]

    # ---- solving -----------------------------------------------------------------------

    def solve(self, s: Any, theta: Any = None, action: Any = None, p: Any = None,
              warm_start: Solution | None = None) -> Solution:
        """Solve the V-problem (action None) or the Q-problem (u0 = action) at state s.

        Args:
            s: state (nx,). theta: None (self.theta), flat (n_theta,) or dict (partial dicts
            override self.theta). action: None or (nu,) within the input bounds. p: None
            (self.p0), flat (n_p,) or dict. warm_start: a previous Solution (V or Q, e.g.
            from `shift`) whose primal and dual values start the solver.

        Returns a Solution. A failed solve returns success=False with u0 clipped into the
        input bounds (from the last iterate, else the warm start, else the bound midpoint);
        it never raises. Malformed input raises ValueError.
        """
        s = self._parse_vector(s, self.nx, "state s")
        theta_vec, p_vec = self._parse_theta(theta), self._parse_p(p)
        kind = "V" if action is None else "Q"
        a = np.zeros(self.nu)
        if action is not None:
            a = self._parse_vector(action, self.nu, "action")
            slack = 1e-6 * (1.0 + np.abs(self.ocp.u_ub - self.ocp.u_lb))
            if np.any(a < self.ocp.u_lb - slack) or np.any(a > self.ocp.u_ub + slack):
                raise ValueError(f"action {a} lies outside the input bounds [{self.ocp.u_lb}, {self.ocp.u_ub}]")
            a = np.clip(a, self.ocp.u_lb, self.ocp.u_ub)
        if warm_start is not None and not isinstance(warm_start, Solution):
            raise TypeError("warm_start must be a Solution returned by MPC.solve or MPC.shift")
        P = np.concatenate([s, a, theta_vec, p_vec])
        sol = self._solve_nlp(kind, self.solver, P, warm_start)
        if not sol.success and self.fallback and self.solver != "ipopt":
            retry = self._solve_nlp(kind, "ipopt", P, warm_start)
            retry.iterations += sol.iterations
            retry.solve_time += sol.solve_time
            sol = retry
        return sol

    def _initial_guess(self, kind: str, P: np.ndarray, warm_start: Solution | None) -> dict[str, np.ndarray]:
        prob = self._problems[kind]
        if warm_start is None:
            w0 = np.zeros(prob.nw)
            s = P[:self.nx]
            w0[prob.idx_x.reshape(-1)] = np.tile(s, self.N + 1)  # hold the initial state
            w0[prob.idx_u.reshape(-1)] = np.tile(np.clip(0.0, self.ocp.u_lb, self.ocp.u_ub), self.N)
            if kind == "Q":
                w0[prob.idx_u[0]] = P[self.nx:self.nx + self.nu]
            return {"x0": w0}
        lam_g, lam_x = self._convert_duals(warm_start, kind)
        w0 = warm_start.w.copy()
        w0[prob.idx_x[0]] = P[:self.nx]
        if kind == "Q":
            w0[prob.idx_u[0]] = P[self.nx:self.nx + self.nu]
        return {"x0": w0, "lam_g0": lam_g, "lam_x0": lam_x}

    def _convert_duals(self, sol: Solution, kind: str) -> tuple[np.ndarray, np.ndarray]:
        """Multipliers of `sol` in the layout of problem `kind` (V <-> Q: ζ ↔ u0 bound multiplier)."""
        if sol.kind == kind:
            return sol.lam_g, sol.lam_x
        V, Q = self._problems["V"], self._problems["Q"]
        keep_q = np.setdiff1d(np.arange(Q.ng), Q.idx_a)  # rows of Q that V also has, in order
        lam_x = sol.lam_x.copy()
        iu0 = V.idx_u[0]
        if kind == "Q":  # V -> Q: the u0 bound multiplier becomes ζ
            lam_g = np.zeros(Q.ng)
            lam_g[keep_q] = sol.lam_g
            lam_g[Q.idx_a] = sol.lam_x[iu0]
            lam_x[iu0] = 0.0
        else:  # Q -> V
            lam_g = sol.lam_g[keep_q]
            zeta = sol.lam_g[Q.idx_a]
            u0 = sol.w[iu0]
            at_bound = np.isclose(u0, self.ocp.u_lb) & (zeta < 0) | np.isclose(u0, self.ocp.u_ub) & (zeta > 0)
            lam_x[iu0] = np.where(at_bound, zeta, 0.0)
        return lam_g, lam_x

    def _solve_nlp(self, kind: str, solver: str, P: np.ndarray, warm_start: Solution | None) -> Solution:
        prob = self._problems[kind]
        nlpsol = self._get_solver(kind, solver, warm_start is not None)
        guess = self._initial_guess(kind, P, warm_start)
        t0 = time.perf_counter()
        try:
            res = nlpsol(p=P, lbx=prob.lbw, ubx=prob.ubw, lbg=prob.lbg, ubg=prob.ubg, **guess)
            stats = nlpsol.stats()
            status = str(stats.get("return_status", "unknown"))
            success = bool(stats.get("success", False)) or status in IPOPT_SUCCESS
            iterations = int(stats.get("iter_count", 0))
            w = np.asarray(res["x"]).ravel()
            lam_g, lam_x = np.asarray(res["lam_g"]).ravel(), np.asarray(res["lam_x"]).ravel()
            value = float(res["f"])
        except RuntimeError as err:  # an exception inside the solver plugin
            status, success, iterations = f"exception: {str(err).splitlines()[-1][:200]}", False, 0
            w = guess["x0"].copy()
            lam_g, lam_x, value = np.zeros(prob.ng), np.zeros(prob.nw), np.nan
        solve_time = time.perf_counter() - t0
        finite = np.all(np.isfinite(w)) and np.all(np.isfinite(lam_g)) and np.all(np.isfinite(lam_x))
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
            w=w, lam_g=lam_g, lam_x=lam_x, P=P, solver=solver)

    def shift(self, sol: Solution) -> Solution:
        """A warm start for the next closed-loop step: every stage moved one step forward.

        The last input stage and the terminal stage are repeated. Primal and dual values
        are shifted alike; use it as `warm_start` (it is a V-problem guess if sol is one).
        """
        prob = self._problems[sol.kind]
        w, lam_g, lam_x = sol.w.copy(), sol.lam_g.copy(), sol.lam_x.copy()

        def shift_stages(vec: np.ndarray, idx: np.ndarray) -> None:
            if idx.size and idx.shape[0] > 1:
                vec[idx[:-1].reshape(-1)] = vec[idx[1:].reshape(-1)]

        for idx in (prob.idx_x, prob.idx_u, prob.idx_sig):
            shift_stages(w, idx)
            shift_stages(lam_x, idx)
        for idx in (prob.idx_gap, prob.idx_h):
            shift_stages(lam_g, idx)
        return dataclasses.replace(sol, w=w, lam_g=lam_g, lam_x=lam_x, x=w[prob.idx_x], u=w[prob.idx_u],
                                   u0=np.clip(w[prob.idx_u[0]], self.ocp.u_lb, self.ocp.u_ub), _kkt=None)

    def solve_batch(self, S: Any, theta: Any = None, actions: Any = None, p: Any = None,
                    warm_starts: Sequence[Solution | None] | None = None, workers: int = 1) -> list[Solution]:
        """Solve for each row of S (B, nx); results equal sequential `solve` calls.

        actions: None or (B, nu) (Q-problems); theta, p: one value for all, or per-sample
        arrays (B, n_theta) / (B, n_p); warm_starts: None or a list of B Solutions/None.
        workers > 1 spreads the solves over that many forked worker processes (kept alive
        between calls).
        """
        S = np.asarray(S, dtype=float)
        if S.ndim != 2 or S.shape[1] != self.nx:
            raise ValueError(f"S has shape {S.shape}, expected (B, {self.nx})")
        B = S.shape[0]

        def per_sample(value: Any, n: int, parse, name: str) -> list:
            if value is None or isinstance(value, Mapping):
                one = parse(value)
                return [one] * B
            arr = np.asarray(value, dtype=float)
            if arr.ndim == 2:
                if arr.shape != (B, n):
                    raise ValueError(f"{name} has shape {arr.shape}, expected ({B}, {n})")
                return [parse(row) for row in arr]
            one = parse(arr)
            return [one] * B

        thetas = per_sample(theta, self.n_theta, self._parse_theta, "theta")
        ps = per_sample(p, self.n_p, self._parse_p, "p")
        if actions is None:
            acts = [None] * B
        else:
            actions = np.asarray(actions, dtype=float)
            if actions.shape != (B, self.nu):
                raise ValueError(f"actions has shape {actions.shape}, expected ({B}, {self.nu})")
            acts = list(actions)
        if warm_starts is None:
            warm_starts = [None] * B
        if len(warm_starts) != B:
            raise ValueError(f"warm_starts has {len(warm_starts)} entries, expected {B}")
        jobs = list(zip(S, thetas, acts, ps, warm_starts))
        if workers <= 1 or B == 1:
            return [self.solve(*job) for job in jobs]
        pool = self._worker_pool(workers)
        chunk = max(1, B // (4 * workers))
        return list(pool.map(_worker_solve, jobs, chunksize=chunk))

    def _worker_pool(self, workers: int) -> concurrent.futures.ProcessPoolExecutor:
        if self._pool is None or self._pool_workers != workers:
            self.close()
            ctx = multiprocessing.get_context("fork")
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=workers, mp_context=ctx, initializer=_worker_init, initargs=(self,))
            self._pool_workers = workers
        return self._pool

    def close(self) -> None:
        """Shut down the worker processes of solve_batch, if any."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __getstate__(self) -> dict:
        raise TypeError("MPC objects are not picklable; solve_batch(workers=...) forks them instead")

    # ---- sensitivities ---------------------------------------------------------------------

    def value_gradient(self, sol: Solution) -> np.ndarray:
        """∇θV (V-solution) or ∇θQ (Q-solution): ∇θ of the Lagrangian at the solution, (n_theta,).

        Returns zeros for a failed solve.
        """
        grad_P = self._lagrangian_gradient_P(sol)
        return grad_P[self._problems[sol.kind].theta_in_P]

    def value_state_gradient(self, sol: Solution) -> np.ndarray:
        """∂V/∂s or ∂Q/∂s, (nx,): the negated multiplier of x_0 = s. Zeros if the solve failed."""
        return self._lagrangian_gradient_P(sol)[:self.nx]

    def value_action_gradient(self, sol: Solution) -> np.ndarray:
        """∂Q/∂a, (nu,), for a Q-solution (the negated multiplier of u_0 = a); zeros for V."""
        return self._lagrangian_gradient_P(sol)[self.nx:self.nx + self.nu]

    def _lagrangian_gradient_P(self, sol: Solution) -> np.ndarray:
        n_P = sol.P.size
        if not sol.success:
            return np.zeros(n_P)
        prob = self._problems[sol.kind]
        return np.asarray(prob.lagrangian_gradient(sol.w, sol.lam_g, sol.P)).ravel()

    def kkt_system(self, sol: Solution) -> _KKT:
        """The reduced KKT system at `sol`, factorized once and cached on the solution.

        Active set: a bound of u or σ, or an inequality h - σ ≤ 0, is active when its
        multiplier exceeds max(distance to the bound, active_set_tol); all other multipliers
        are set to zero ("cleaned") before the Hessian is built. Variables at active bounds
        are removed (their sensitivity is zero); equalities and active inequalities are kept:

            K = [[H_FF, J_EFᵀ], [J_EF, 0]],   R = [∂²L/∂w_F∂θ ; ∂g_E/∂θ],
            d(w_F, λ_E)/dθ = -K⁻¹ R.

        K is sparse and symmetric; it is factorized with SuperLU (COLAMD ordering).
        """
        if sol._kkt is not None:
            return sol._kkt
        prob = self._problems[sol.kind]
        w, lam_g, lam_x = sol.w, sol.lam_g, sol.lam_x
        g_val = np.asarray(prob.constraints(w, sol.P)[0]).ravel()
        tol = self.active_set_tol
        ineq = ~prob.is_equality
        active_upper_g = ineq & (lam_g > np.maximum(prob.ubg - g_val, tol))
        active_lower_g = ineq & (-lam_g > np.maximum(g_val - prob.lbg, tol))
        keep_rows = prob.is_equality | active_upper_g | active_lower_g
        lam_g_clean = np.where(keep_rows, lam_g, 0.0)
        at_lower = -lam_x > np.maximum(w - prob.lbw, tol)
        at_upper = lam_x > np.maximum(prob.ubw - w, tol)
        free = ~(at_lower | at_upper)

        H, J, H_theta, J_theta = (_to_scipy(m) for m in prob.kkt_blocks(w, lam_g_clean, sol.P))
        free_idx, row_idx = np.flatnonzero(free), np.flatnonzero(keep_rows)
        H_FF = H[free_idx][:, free_idx]
        J_EF = J[row_idx][:, free_idx]
        K = sp.bmat([[H_FF, J_EF.T], [J_EF, None]], format="csc")
        R = sp.vstack([H_theta[free_idx], J_theta[row_idx]], format="csc")
        position = np.full(prob.nw, -1)
        position[free_idx] = np.arange(free_idx.size)
        u0_rows = position[prob.idx_u[0]]
        if sol.kind == "Q":
            u0_rows = np.full(self.nu, -1)  # u0 = a does not move with θ
        try:
            lu = spla.splu(K, permc_spec="COLAMD")
        except RuntimeError:  # singular reduced KKT matrix (e.g. LICQ fails)
            lu = None
        sol._kkt = _KKT(matrix=K, rhs_theta=R, u0_rows=u0_rows, lu=lu)
        return sol._kkt

    def _u0_adjoint(self, sol: Solution, v: np.ndarray) -> np.ndarray | None:
        """λ = K⁻¹ E v with E selecting the free u0 rows; None if there is nothing to solve."""
        kkt = self.kkt_system(sol)
        rows = kkt.u0_rows
        if kkt.lu is None or not np.any(rows >= 0):
            return None
        rhs = np.zeros((kkt.matrix.shape[0],) + v.shape[1:])
        sel = rows >= 0
        rhs[rows[sel]] = v[sel]
        return kkt.lu.solve(rhs)

    def policy_jacobian(self, sol: Solution) -> np.ndarray:
        """∂π/∂θ = ∂u0*/∂θ, (nu, n_theta), by the implicit function theorem.

        One factorization of the reduced KKT matrix, nu adjoint solves (K is symmetric).
        An input component at an active bound has a zero row. At weakly active constraints
        (multiplier and distance both ~0) the solution map has a kink; the returned matrix is
        the derivative for the active set chosen by the rule in `kkt_system` (a one-sided
        derivative). A failed solve, a Q-solution (u0 = a is fixed) or a singular KKT
        matrix give zeros.
        """
        if not sol.success:
            return np.zeros((self.nu, self.n_theta))
        adjoint = self._u0_adjoint(sol, np.eye(self.nu))
        if adjoint is None:
            return np.zeros((self.nu, self.n_theta))
        return -np.asarray(self.kkt_system(sol).rhs_theta.T @ adjoint).T

    def policy_vjp(self, sol: Solution, v: Any) -> np.ndarray:
        """vᵀ ∂π/∂θ, (n_theta,), with one adjoint solve and no Jacobian. v: (nu,).

        Same conventions as `policy_jacobian` (zeros for failed solves).
        """
        v = self._parse_vector(v, self.nu, "v")
        if not sol.success:
            return np.zeros(self.n_theta)
        adjoint = self._u0_adjoint(sol, v)
        if adjoint is None:
            return np.zeros(self.n_theta)
        return -np.asarray(self.kkt_system(sol).rhs_theta.T @ adjoint).ravel()


def _to_scipy(m: ca.DM) -> sp.csc_matrix:
    """CasADi sparse DM -> scipy CSC matrix with the same pattern."""
    sparsity = m.sparsity()
    colind, row = sparsity.get_ccs()
    return sp.csc_matrix((np.asarray(m.nonzeros()), row, colind), shape=m.shape)


_WORKER_MPC: MPC | None = None


def _worker_init(mpc: MPC) -> None:
    global _WORKER_MPC
    _WORKER_MPC = mpc


def _worker_solve(job: tuple) -> Solution:
    assert _WORKER_MPC is not None
    return _WORKER_MPC.solve(*job)


# --------------------------------------------------------------------------------------
# torch layer
# --------------------------------------------------------------------------------------

import torch  # noqa: E402  (kept next to the code that needs it)


class _PolicyFunction(torch.autograd.Function):
    """a = π_θ(obs); backward: grad_θ = Σ_b policy_vjp(sol_b, grad_a_b)."""

    @staticmethod
    def forward(ctx, theta: torch.Tensor, obs: torch.Tensor, layer: "MPCLayer", warm_starts, p):
        sols = layer._solve(obs, theta, None, warm_starts, p)
        ctx.layer, ctx.sols = layer, sols
        return torch.as_tensor(np.stack([s.u0 for s in sols]), dtype=torch.float64)

    @staticmethod
    def backward(ctx, grad_a: torch.Tensor):
        mpc = ctx.layer.mpc
        g = grad_a.detach().cpu().numpy()
        t0 = time.perf_counter()
        grad_theta = sum((mpc.policy_vjp(sol, g[i]) for i, sol in enumerate(ctx.sols)), np.zeros(mpc.n_theta))
        ctx.layer.last_sensitivity_time = time.perf_counter() - t0
        return torch.as_tensor(grad_theta, dtype=torch.float64), None, None, None, None


class _ValueFunction(torch.autograd.Function):
    """V_θ(obs) or Q_θ(obs, act); backward by the Lagrangian gradient w.r.t. θ, s and a."""

    @staticmethod
    def forward(ctx, theta: torch.Tensor, obs: torch.Tensor, act: torch.Tensor | None, layer: "MPCLayer",
                warm_starts, p):
        sols = layer._solve(obs, theta, act, warm_starts, p)
        ctx.layer, ctx.sols, ctx.has_action = layer, sols, act is not None
        return torch.as_tensor(np.array([s.value if s.success else 0.0 for s in sols]), dtype=torch.float64)

    @staticmethod
    def backward(ctx, grad_v: torch.Tensor):
        mpc = ctx.layer.mpc
        g = grad_v.detach().cpu().numpy()
        grads_P = np.stack([g[i] * mpc._lagrangian_gradient_P(sol) for i, sol in enumerate(ctx.sols)])
        theta_slice = mpc._problems["V"].theta_in_P
        grad_theta = torch.as_tensor(grads_P[:, theta_slice].sum(axis=0), dtype=torch.float64)
        grad_obs = torch.as_tensor(grads_P[:, :mpc.nx], dtype=torch.float64)
        grad_act = torch.as_tensor(grads_P[:, mpc.nx:mpc.nx + mpc.nu], dtype=torch.float64) if ctx.has_action else None
        return grad_theta, grad_obs, grad_act, None, None, None


class MPCLayer(torch.nn.Module):
    """The MPC as a torch module (float64). `layer.theta` is an nn.Parameter (n_theta,).

        a = layer(obs)                (B, nx) -> (B, nu); backward via policy_vjp
        q = layer.q_value(obs, act)   (B,);  backward via ∇θQ, ∂Q/∂s, ∂Q/∂a
        v = layer.value(obs)          (B,);  backward via ∇θV, ∂V/∂s

    Each call takes optional `theta` (a tensor (n_theta,) to use instead of layer.theta, e.g.
    a transformed or target parameter; gradients flow into it), `warm_starts` (list of
    Solutions) and `p`. After a call, `last_solutions` holds the Solutions and `n_failed`
    counts the failed solves: their actions are clipped fallbacks, their values 0, and
    their gradients zero. `workers` > 1 spreads batch solves over processes.
    """

    def __init__(self, mpc: MPC, workers: int = 1) -> None:
        super().__init__()
        self.mpc, self.workers = mpc, workers
        self.theta = torch.nn.Parameter(torch.as_tensor(mpc.theta, dtype=torch.float64))
        self.last_solutions: list[Solution] = []
        self.n_failed = 0
        self.last_solve_time = 0.0
        self.last_sensitivity_time = 0.0

    def _solve(self, obs: torch.Tensor, theta: torch.Tensor, act: torch.Tensor | None, warm_starts, p) -> list[Solution]:
        S = obs.detach().cpu().numpy().astype(float)
        A = None if act is None else act.detach().cpu().numpy().astype(float)
        t0 = time.perf_counter()
        sols = self.mpc.solve_batch(S, theta=theta.detach().cpu().numpy(), actions=A, p=p,
                                    warm_starts=warm_starts, workers=self.workers)
        self.last_solve_time = time.perf_counter() - t0
        self.last_solutions = sols
        self.n_failed = sum(not s.success for s in sols)
        return sols

    @staticmethod
    def _batch(x: torch.Tensor) -> tuple[torch.Tensor, bool]:
        x = torch.as_tensor(x, dtype=torch.float64)
        return (x.unsqueeze(0), True) if x.ndim == 1 else (x, False)

    def forward(self, obs: torch.Tensor, theta: torch.Tensor | None = None, warm_starts=None, p=None) -> torch.Tensor:
        obs, single = self._batch(obs)
        a = _PolicyFunction.apply(self.theta if theta is None else theta, obs, self, warm_starts, p)
        return a[0] if single else a

    def q_value(self, obs: torch.Tensor, act: torch.Tensor, theta: torch.Tensor | None = None,
                warm_starts=None, p=None) -> torch.Tensor:
        obs, single = self._batch(obs)
        act, _ = self._batch(act)
        q = _ValueFunction.apply(self.theta if theta is None else theta, obs, act, self, warm_starts, p)
        return q[0] if single else q

    def value(self, obs: torch.Tensor, theta: torch.Tensor | None = None, warm_starts=None, p=None) -> torch.Tensor:
        obs, single = self._batch(obs)
        v = _ValueFunction.apply(self.theta if theta is None else theta, obs, None, self, warm_starts, p)
        return v[0] if single else v
