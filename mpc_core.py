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
import os
import tempfile
import time
from typing import Any, Mapping, Sequence

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

SOLVERS = ("ipopt", "fatrop", "sqp_hpipm")  # names accepted by MPC(..., solver=...)
DEFAULT_TOL = 1e-8  # NLP convergence tolerance (KKT residual, problem units)
DEFAULT_MAX_ITER = 200  # NLP iteration limit
WARM_MU_INIT = 1e-6  # IPOPT initial barrier parameter for warm-started solves
HPIPM_TOL = 1e-8  # residual tolerances of HPIPM's QP solves inside sqp_hpipm (at most MPC tol)
HPIPM_MODE = "speed"  # HPIPM's preset: "speed_abs", "speed", "balance" or "robust"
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
    """The KKT system of one solution at its active set (see MPC.kkt_system).

    policy_jacobian / policy_vjp solve with the stage-wise system of _StageKKT (a Riccati
    recursion, or one sparse LU `full_lu` of the full masked matrix when the recursion does
    not apply); the reduced matrix K and its θ right-hand sides R are built only when
    MPC.kkt_system asks for them (inspection, benchmarks).
    """

    free: np.ndarray  # (nw,) bool: variable not at an active bound
    keep_rows: np.ndarray  # (ng,) bool: equality or active inequality
    lam_g_clean: np.ndarray  # multipliers with the inactive ones set to zero
    full_lu: Any = None  # SuperLU of the full masked matrix, or None if singular
    full_factorized: bool = False
    stage_blocks: tuple | None = None  # nonzeros of the stage blocks (_StageKKT.blocks)
    matrix: sp.csc_matrix | None = None  # K = [[H_FF, J_EFᵀ], [J_EF, 0]]
    rhs_theta: sp.csc_matrix | None = None  # R = [∂²L/∂w_F∂θ ; ∂g_E/∂θ]
    u0_rows: np.ndarray | None = None  # for each u0 component, its row in K, or -1 if at an active bound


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
        self._lagrangian, self._lam_g = lagrangian, lam_g
        self._kkt_blocks: ca.Function | None = None
        self.lagrangian_gradient = ca.Function(
            "lagrangian_gradient_P", [self.w, lam_g, self.P], [ca.gradient(lagrangian, self.P)])
        self.constraints = ca.Function("constraints", [self.w, self.P], [self.g, self.f])
        self.theta_in_P = theta_in_P
        self.ocp = ocp
        self._stage_kkt: dict[bool, _StageKKT] = {}

    @property
    def kkt_blocks(self) -> ca.Function:
        """(w, lam_g, P) -> whole-NLP H, J, ∂∇L/∂θ, ∂g/∂θ (built on first use: it takes seconds)."""
        if self._kkt_blocks is None:
            grad_w = ca.gradient(self._lagrangian, self.w)
            theta = self.ocp.theta_flat
            self._kkt_blocks = ca.Function(
                "kkt_blocks", [self.w, self._lam_g, self.P],
                [ca.hessian(self._lagrangian, self.w)[0], ca.jacobian(self.g, self.w),
                 ca.jacobian(grad_w, theta), ca.jacobian(self.g, theta)],
                ["w", "lam_g", "P"], ["H", "J", "H_theta", "J_theta"])
        return self._kkt_blocks

    def stage_kkt(self, jit: bool = False) -> "_StageKKT":
        """The per-stage KKT assembly of this transcription (built on first use)."""
        if jit not in self._stage_kkt:
            self._stage_kkt[jit] = _StageKKT(self.ocp, self, jit)
        return self._stage_kkt[jit]


JIT_FLAGS = ["-O1"]  # C compiler flags for jit-compiled per-stage Functions
_JIT_DIR: str | None = None  # one temporary folder per process for the generated C and .so files


def _jit_options() -> dict:
    """CasADi jit options that keep the generated files out of the working directory."""
    global _JIT_DIR
    if _JIT_DIR is None:
        _JIT_DIR = tempfile.mkdtemp(prefix="mpc_core_jit_")
    return {"jit": True, "compiler": "shell",
            "jit_options": {"flags": JIT_FLAGS, "verbose": False, "directory": _JIT_DIR + os.sep}}


def _stage_function(name: str, inputs: list, outputs: list, jit: bool) -> ca.Function:
    """A per-stage Function; with jit, compiled by the C compiler when one is available."""
    fn = ca.Function(name, inputs, outputs)
    if not jit:
        return fn
    try:
        compiled = ca.Function(name, inputs, outputs, _jit_options())
        compiled(*[np.zeros(i.shape) for i in inputs])  # compile now; fails without a compiler
        return compiled
    except Exception as err:  # noqa: BLE001  (no compiler: CasADi's virtual machine)
        import warnings

        warnings.warn(f"jit compilation of {name} failed ({str(err).splitlines()[0][:120]}); using CasADi's VM")
        return fn


def _nonzeros(m: ca.SX) -> ca.SX:
    """The structural nonzeros of m (CCS order) as a dense column."""
    return ca.vertcat(*m.nonzeros()) if m.nnz() else ca.SX(0, 1)


class _StageKKT:
    """The full KKT matrix of a _Transcription, assembled from per-stage blocks.

    Unknowns are [w, λ] in the transcription's order. The Lagrangian is a sum of stage terms
    (stage k: variables z_k = [x_k, u_k, σ_k], constraints [gap_k, h_k]; x_{k+1} enters gap_k
    linearly), so its Hessian is block diagonal and each constraint block touches one stage:
    one mapped Function evaluates all stage blocks, optionally as compiled C code. The pattern
    is fixed; the active set enters by masking: a variable at an active bound gets an identity
    row and column, a dropped inequality row a −identity one. The solution of this system
    equals that of the reduced system of `MPC.kkt_system` (masked unknowns are zero).
    The θ-derivative of the KKT residual is never formed: vᵀ(∂KKT/∂θ) is one adjoint
    evaluation per stage (Jacobian-times-vector).
    """

    def __init__(self, ocp: ParametricOCP, prob: _Transcription, jit: bool) -> None:
        nx, nu, nh, nhf, N = ocp.nx, ocp.nu, ocp.nh, ocp.nhf, ocp.N
        th, pp = ocp.theta_flat, ocp.p_flat
        sig, sigN = ca.SX.sym("sigma", nh), ca.SX.sym("sigma_N", nhf)
        lam, lamN = ca.SX.sym("lam", nx + nh), ca.SX.sym("lam_N", nhf)
        c = ca.SX.sym("discount")
        z, zN = ca.vertcat(ocp.x, ocp.u, sig), ca.vertcat(ocp.x, sigN)
        cons = ca.vertcat(-ocp.dynamics, ocp.h - sig)  # gap_k = x_{k+1} - f: its z-dependent part
        consN = ocp.h_terminal - sigN
        penalty = ca.dot(ocp.h_weight, sig) + 0.5 * ca.dot(ocp.h_quadratic_weight, sig**2)
        penaltyN = ca.dot(ocp.h_terminal_weight, sigN) + 0.5 * ca.dot(ocp.h_terminal_quadratic_weight, sigN**2)
        lag = c * (ocp.stage_cost + penalty) + ca.dot(lam, cons)
        lagN = c * (ocp.terminal_cost + penaltyN) + ca.dot(lamN, consN)
        H, J = ca.hessian(lag, z)[0], ca.jacobian(cons, z)
        HN, JN = ca.hessian(lagN, zN)[0], ca.jacobian(consN, zN)
        dz, dlam = ca.SX.sym("dz", z.numel()), ca.SX.sym("dlam", nx + nh)
        dzN, dlamN = ca.SX.sym("dz_N", zN.numel()), ca.SX.sym("dlam_N", nhf)
        adj = ca.gradient(ca.dot(dz, ca.gradient(lag, z)) + ca.dot(dlam, cons), th)
        adjN = ca.gradient(ca.dot(dzN, ca.gradient(lagN, zN)) + ca.dot(dlamN, consN), th)

        self._sym = dict(z=z, zN=zN, lam=lam, lamN=lamN, th=th, pp=pp, c=c, H=H, J=J, HN=HN, JN=JN,
                         lag=lag, lagN=lagN, cons=cons, consN=consN)
        self._jit, self._pipelines = jit, {}
        stage = _stage_function("stage_kkt", [z, lam, th, pp, c], [_nonzeros(H), _nonzeros(J)], jit)
        terminal = _stage_function("terminal_kkt", [zN, lamN, th, pp, c], [_nonzeros(HN), _nonzeros(JN)], jit)
        stage_adj = _stage_function("stage_adj", [z, lam, th, pp, c, dz, dlam], [adj], jit)
        terminal_adj = _stage_function("terminal_adj", [zN, lamN, th, pp, c, dzN, dlamN], [adjN], jit)
        self.stage_map = stage.map(N)
        self.stage_adj_map = stage_adj.map(N, [False] * 7, [True])  # summed over the stages
        self.terminal, self.terminal_adj = terminal, terminal_adj
        self.discount = (ocp.gamma ** np.arange(N)).reshape(1, N)
        self.discountN = ocp.gamma**N
        self.theta_in_P, self.p_in_P = prob.theta_in_P, slice(prob.theta_in_P.stop, None)
        self._n_P = prob.P.numel()

        nw, ng = prob.nw, prob.ng
        self.nw, self.n = nw, nw + ng
        # Stage-wise index maps: columns are stages.
        self.var_idx = np.concatenate([prob.idx_x[:N], prob.idx_u, prob.idx_sig], axis=1).T  # (nz, N)
        self.con_idx = np.concatenate([prob.idx_gap, prob.idx_h], axis=1).T  # (nx + nh, N)
        self.varN_idx = np.concatenate([prob.idx_x[N], prob.idx_sigN])
        self.conN_idx = np.asarray(prob.idx_hN)

        rows, cols, src = [], [], []  # entries of K: row, column, position in the value vector
        offset = 0

        def add_block(sparsity: ca.Sparsity, row_map: np.ndarray, col_map: np.ndarray, transpose: bool) -> None:
            """Entries of a stage block: local (i, j) -> (row_map[i, k], col_map[j, k]), value per stage."""
            nonlocal offset
            i, j = (np.asarray(a, int) for a in sparsity.get_triplet())
            nnz = i.size
            stages = row_map.shape[1]
            r = row_map[i].T.ravel()  # stage-major: k * nnz + entry
            cl = col_map[j].T.ravel()
            s = offset + np.arange(nnz * stages)
            rows.append(r), cols.append(cl), src.append(s)
            if transpose:
                rows.append(cl), cols.append(r), src.append(s)
            offset += nnz * stages

        self.nz, self.nr, self.nh, self.nzN, self.nhf = z.numel(), nu + nh, nh, zN.numel(), nhf
        self.H_ij, self.HN_ij = (tuple(np.asarray(a, int) for a in m.sparsity().get_triplet()) for m in (H, HN))
        self.idx_x, self.idx_s, self.idx_u0 = prob.idx_x, np.asarray(prob.idx_s), np.asarray(prob.idx_u[0])
        add_block(H.sparsity(), self.var_idx, self.var_idx, False)
        add_block(J.sparsity(), nw + self.con_idx, self.var_idx, True)
        add_block(HN.sparsity(), self.varN_idx[:, None], self.varN_idx[:, None], False)
        add_block(JN.sparsity(), nw + self.conN_idx[:, None], self.varN_idx[:, None], True)
        # Constant unit entries: gap_k w.r.t. x_{k+1}, x_0 - s, u_0 - a.
        unit_rows = [nw + prob.idx_gap.ravel(), nw + np.asarray(prob.idx_s), nw + np.asarray(prob.idx_a, int)]
        unit_cols = [prob.idx_x[1:].ravel(), prob.idx_x[0], prob.idx_u[0][:len(prob.idx_a)]]
        unit_r, unit_c = np.concatenate(unit_rows), np.concatenate(unit_cols)
        rows += [unit_r, unit_c]
        cols += [unit_c, unit_r]
        src += [np.full(unit_r.size, -1)] * 2
        entry_rows, entry_cols, entry_src = np.concatenate(rows), np.concatenate(cols), np.concatenate(src)
        self.entry_rows, self.entry_cols = entry_rows, entry_cols
        self.entry_src = np.where(entry_src < 0, offset, entry_src)  # value vector ends with a 1
        diag = np.arange(self.n)
        keys = np.concatenate([entry_cols * self.n + entry_rows, diag * self.n + diag])
        unique, self.slot = np.unique(keys, return_inverse=True)
        self.indices = (unique % self.n).astype(np.int32)
        self.indptr = np.searchsorted(unique // self.n, np.arange(self.n + 1)).astype(np.int32)
        self.diag_sign = np.concatenate([np.ones(nw), -np.ones(ng)])

    def hessian_function(self, upper: bool) -> ca.Function:
        """Hessian of the Lagrangian lam_f·f + lam_gᵀg w.r.t. w from the (compiled) stage blocks,
        as nlpsol's `hess_lag` option wants it: (x, p, lam_f, lam_g) -> H (upper triangle if
        `upper`, as IPOPT takes it; else the full symmetric matrix)."""
        nz, N, nw = self.nz, self.var_idx.shape[1], self.nw
        x, p = ca.MX.sym("x", nw), ca.MX.sym("p", self._n_P)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.n - nw)
        th, pp = p[self.theta_in_P.start:self.theta_in_P.stop], p[self.p_in_P.start:]
        Z = ca.reshape(x[self.var_idx.ravel(order="F").tolist()], nz, N)
        LAM = ca.reshape(lam_g[self.con_idx.ravel(order="F").tolist()], self.con_idx.shape[0], N)
        Hv, _ = self.stage_map(Z, LAM, th, pp, lam_f * ca.DM(self.discount))
        HNv, _ = self.terminal(x[self.varN_idx.tolist()], lam_g[self.conN_idx.tolist()], th, pp,
                               lam_f * self.discountN)
        values = ca.vertcat(ca.vec(Hv), HNv)
        hi, hj = self.H_ij
        rows = np.concatenate([self.var_idx[hi].T.ravel(), self.varN_idx[self.HN_ij[0]]])
        cols = np.concatenate([self.var_idx[hj].T.ravel(), self.varN_idx[self.HN_ij[1]]])
        keep = np.flatnonzero(rows <= cols) if upper else np.arange(rows.size)
        order = keep[np.lexsort((rows[keep], cols[keep]))]  # column-major (CCS) order
        sparsity = ca.Sparsity.triplet(nw, nw, rows[order].tolist(), cols[order].tolist())
        H = ca.MX(sparsity, values[order.tolist()])
        return ca.Function("stagewise_hess_l", [x, p, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"], ["hess"])

    def _riccati_steps(self) -> tuple[ca.Function, ca.Function, ca.Function]:
        """(backward step, terminal step, θ-adjoint) of the Riccati recursion as SX Functions.

        The backward step evaluates the masked stage blocks and eliminates the stage: inputs
        (z_k, λ_k, θ, p, c_k, mask_z, mask_c, P_{k+1}), outputs (P_k, G_k⁻¹F_k, G_k⁻¹, F_k, [A_k B_k]).
        Eliminating the stage "controls" ρ_k = (u_k, σ_k, μ_k) (μ_k: multipliers of h_k) and the
        dynamics backwards gives λ_k = -P_k x_k, with G_k = [[H_ρρ + BᵀP_{k+1}B, Dᵀ], [D, E]]
        (E: -1 on dropped rows), F_k = [H_ρx + BᵀP_{k+1}A; C] and P_k = H_xx + AᵀP_{k+1}A - F_kᵀG_k⁻¹F_k
        (the Schur complement). ca.solve factorizes G_k symbolically (QR): a singular G_k
        gives non-finite numbers, which the caller detects.
        """
        s = self._sym
        nx, nr, nh, nz = self.idx_x.shape[1], self.nr, self.nh, self.nz
        mz, mc = ca.SX.sym("mask_z", nz), ca.SX.sym("mask_c", nx + nh)
        P_next = ca.SX.sym("P_next", nx, nx)
        Hm = ca.densify(s["H"]) * (mz @ mz.T) + ca.diag(1 - mz)
        Jm = ca.densify(s["J"]) * (mc @ mz.T)
        AB, C, D = -Jm[:nx, :], Jm[nx:, :nx], Jm[nx:, nx:]
        Hh = Hm + AB.T @ P_next @ AB
        G = ca.blockcat([[Hh[nx:, nx:], D.T], [D, ca.diag(mc[nx:] - 1)]])
        F = ca.vertcat(Hh[nx:, :nx], C)
        GF, Ginv = ca.solve(G, F), ca.solve(G, ca.SX.eye(nr + nh))
        P = Hh[:nx, :nx] - F.T @ GF
        backward = ca.Function("riccati_backward", [s["z"], s["lam"], s["th"], s["pp"], s["c"], mz, mc, P_next],
                               [0.5 * (P + P.T), GF, Ginv, F, AB])
        mzN, mcN = ca.SX.sym("mask_zN", self.nzN), ca.SX.sym("mask_cN", self.nhf)
        HNm = ca.densify(s["HN"]) * (mzN @ mzN.T) + ca.diag(1 - mzN)
        JNm = ca.densify(s["JN"]) * (mcN @ mzN.T)
        GN = ca.blockcat([[HNm[nx:, nx:], JNm[:, nx:].T], [JNm[:, nx:], ca.diag(mcN - 1)]])
        FN = ca.vertcat(HNm[nx:, :nx], JNm[:, :nx])
        GFN = ca.solve(GN, FN) if GN.numel() else ca.SX(0, nx)
        PN = HNm[:nx, :nx] - FN.T @ GFN
        terminal = ca.Function("riccati_terminal", [s["zN"], s["lamN"], s["th"], s["pp"], s["c"], mzN, mcN],
                               [0.5 * (PN + PN.T), GFN])
        dz, dlam = ca.SX.sym("dz", nz), ca.SX.sym("dlam", nx + nh)
        dzN, dlamN = ca.SX.sym("dz_N", self.nzN), ca.SX.sym("dlam_N", self.nhf)
        grad = ca.gradient(ca.dot(dz, ca.gradient(s["lag"], s["z"])) + ca.dot(dlam, s["cons"]), s["th"])
        gradN = ca.gradient(ca.dot(dzN, ca.gradient(s["lagN"], s["zN"])) + ca.dot(dlamN, s["consN"]), s["th"])
        adjoint = ca.Function("riccati_adjoint", [s["z"], s["lam"], s["th"], s["pp"], s["c"], dz, dlam], [grad])
        adjointN = ca.Function("riccati_adjoint_N", [s["zN"], s["lamN"], s["th"], s["pp"], s["c"], dzN, dlamN],
                               [gradN])
        if self._jit:
            backward, terminal, adjoint, adjointN = (
                _stage_function(f.name(), f.sx_in(), f.call(f.sx_in()), True)
                for f in (backward, terminal, adjoint, adjointN))
        return backward, terminal, adjoint, adjointN

    def compiled_sensitivity(self, m: int) -> ca.Function:
        """One Function for Vᵀ∂u0/∂θ-type products (V-problems): (w, lam_g, P, mask, V (nu × m))
        -> (n_theta × m) = -Rᵀ K⁻¹ E V, the Riccati recursion and the θ-adjoint included."""
        if m in self._pipelines:
            return self._pipelines[m]
        if "steps" not in self._pipelines:
            self._pipelines["steps"] = self._riccati_steps()
        backward, terminal, adjoint, adjointN = self._pipelines["steps"]
        nx, nr, nh, nz, N, nw = self.idx_x.shape[1], self.nr, self.nh, self.nz, self.var_idx.shape[1], self.nw
        n_rho, nu = nr + nh, self.idx_u0.size
        w, lam_g, P = ca.MX.sym("w", nw), ca.MX.sym("lam_g", self.n - nw), ca.MX.sym("P", self._n_P)
        mask, V = ca.MX.sym("mask", self.n), ca.MX.sym("V", nu, m)
        th, pp = P[self.theta_in_P.start:self.theta_in_P.stop], P[self.p_in_P.start:]
        var_f, con_f = self.var_idx.ravel(order="F").tolist(), (self.nw + self.con_idx).ravel(order="F").tolist()
        Z = ca.reshape(w[var_f], nz, N)
        LAM = ca.reshape(lam_g[self.con_idx.ravel(order="F").tolist()], nx + nh, N)
        MZ, MC = ca.reshape(mask[var_f], nz, N), ca.reshape(mask[con_f], nx + nh, N)
        zN, lamN = w[self.varN_idx.tolist()], lam_g[self.conN_idx.tolist()]
        mzN, mcN = mask[self.varN_idx.tolist()], mask[(self.nw + self.conN_idx).tolist()]
        disc = ca.DM(self.discount)
        PN, GFN = terminal(zN, lamN, th, pp, self.discountN, mzN, mcN)
        # Backward recursion, unrolled (CasADi's mapaccum costs tens of µs per step here).
        P_next, steps = PN, [None] * N
        for k in range(N - 1, -1, -1):
            steps[k] = backward(Z[:, k], LAM[:, k], th, pp, disc[0, k], MZ[:, k], MC[:, k], P_next)
            P_next = steps[k][0]
        x, P_k, GF_k, Ginv_k = ca.SX.sym("x", nx, m), ca.SX.sym("P", nx, nx), ca.SX.sym("GF", n_rho, nx), \
            ca.SX.sym("Ginv", n_rho, n_rho)
        F_k, AB_k, b_k = ca.SX.sym("F", n_rho, nx), ca.SX.sym("AB", nx, nz), ca.SX.sym("b", n_rho, m)
        rho = Ginv_k @ b_k - GF_k @ x
        first = ca.Function("riccati_first", [F_k, Ginv_k, b_k], [Ginv_k @ b_k, -F_k.T @ (Ginv_k @ b_k)])
        step = ca.Function("riccati_forward", [x, P_k, GF_k], [-P_k @ x, -GF_k @ x])
        b0 = ca.vertcat(V * (mask[self.idx_u0.tolist()] @ ca.DM.ones(1, m)), ca.MX(n_rho - nu, m))
        rho0, lam0 = first(steps[0][3], steps[0][2], b0)  # x_0 = 0: the initial state is fixed
        X, LAMs, RHO = [ca.MX(nx, m)], [lam0], [rho0]
        for k in range(1, N):
            X.append(steps[k - 1][4] @ ca.vertcat(X[-1], RHO[-1][:nr, :]))
            lam_k, rho_k = step(X[-1], steps[k][0], steps[k][1])
            LAMs.append(lam_k), RHO.append(rho_k)
        xN = steps[N - 1][4] @ ca.vertcat(X[-1], RHO[-1][:nr, :])
        X, RHO = ca.horzcat(*X), ca.horzcat(*RHO)
        LAM_next = ca.horzcat(*LAMs[1:], -PN @ xN)  # multiplier of gap_k is λ_{k+1}
        rhoN = -GFN @ xN
        rep = [k for k in range(N) for _ in range(m)]
        adj = adjoint.map(N * m)(
            Z[:, rep], LAM[:, rep], th, pp, disc[:, rep], ca.vertcat(X, RHO[:nr, :]),
            ca.vertcat(LAM_next, RHO[nr:, :]))
        grad = ca.horzcat(*[ca.sum2(adj[:, [k * m + j for k in range(N)]]) for j in range(m)])
        gradN = ca.horzcat(*[adjointN(zN, lamN, th, pp, self.discountN, ca.vertcat(xN[:, j], rhoN[:self.nzN - nx, j]),
                                      rhoN[self.nzN - nx:, j]) for j in range(m)])
        fn = ca.Function(f"policy_sensitivity_{m}", [w, lam_g, P, mask, V], [-(grad + gradN)])
        self._pipelines[m] = fn
        return fn

    def _split_P(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return P[self.theta_in_P], P[self.p_in_P]

    def blocks(self, w: np.ndarray, lam_g: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, ...]:
        """Nonzeros of the stage blocks at (w, lam_g): H (nnz, N), J (nnz, N), terminal H, J."""
        th, pp = self._split_P(P)
        Hv, Jv = self.stage_map(w[self.var_idx], lam_g[self.con_idx], th, pp, self.discount)
        HNv, JNv = self.terminal(w[self.varN_idx], lam_g[self.conN_idx], th, pp, self.discountN)
        return np.asarray(Hv), np.asarray(Jv), np.asarray(HNv).ravel(), np.asarray(JNv).ravel()

    def matrix(self, blocks: tuple[np.ndarray, ...], mask: np.ndarray) -> sp.csc_matrix:
        """K from `blocks` with mask (n,) = 1 for kept unknowns [free w, kept rows], 0 for masked ones."""
        Hv, Jv, HNv, JNv = blocks
        values = np.concatenate([Hv.ravel(order="F"), Jv.ravel(order="F"), HNv, JNv, [1.0]])
        entries = values[self.entry_src] * mask[self.entry_rows] * mask[self.entry_cols]
        data = np.bincount(self.slot, weights=np.concatenate([entries, self.diag_sign * (1.0 - mask)]),
                           minlength=self.indices.size)
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    def theta_adjoint(self, w: np.ndarray, lam_g: np.ndarray, P: np.ndarray, y: np.ndarray) -> np.ndarray:
        """yᵀ ∂(KKT residual)/∂θ = y_wᵀ ∂²L/∂w∂θ + y_λᵀ ∂g/∂θ for one y (n,), (n_theta,)."""
        th, pp = self._split_P(P)
        y_w, y_l = y[:self.nw], y[self.nw:]
        out = self.stage_adj_map(w[self.var_idx], lam_g[self.con_idx], th, pp, self.discount,
                                 y_w[self.var_idx], y_l[self.con_idx])
        outN = self.terminal_adj(w[self.varN_idx], lam_g[self.conN_idx], th, pp, self.discountN,
                                 y_w[self.varN_idx], y_l[self.conN_idx])
        return np.asarray(out).ravel() + np.asarray(outN).ravel()


class MPC:
    """A parametric MPC: V/Q solves with warm starts, batches, and analytic sensitivities.

    Args:
        ocp: the problem.
        theta0: initial θ, name -> array (every name of ocp.theta).
        solver: "ipopt" (default), "fatrop" (structure-exploiting interior point) or
            "sqp_hpipm" (exact-Hessian SQP whose QPs HPIPM solves by a Riccati recursion); the
            last two fall back to IPOPT on failure when `fallback` is True.
        p0: default values of the non-learnable parameters, name -> array.
        tol: NLP tolerance; max_iter: iteration limit; fallback: retry a failed structured
            solve with IPOPT; solver_options: extra options passed to casadi.nlpsol (plugin
            options prefixed as CasADi wants, e.g. {"ipopt.linear_solver": "mumps"}).
        active_set_tol: a bound or inequality counts as active when its multiplier exceeds
            max(distance to the bound, active_set_tol).
        jit: compile the per-stage Functions (stage Hessians, Jacobians, θ-adjoints) to C
            and use them for the sensitivities and as the Hessian of the Lagrangian of the
            "ipopt" and "sqp_hpipm" solvers (needs a C compiler, compiles for seconds on first
            use; without a compiler they run in CasADi's virtual machine, with a warning).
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
        jit: bool = False,
    ) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver {solver!r}; known solvers: {', '.join(SOLVERS)}")
        if solver == "sqp_hpipm" and ocp.nhf > 0:  # CasADi's HPIPM interface rejects terminal-stage slacks
            raise ValueError("solver 'sqp_hpipm' does not support terminal constraints (h_terminal); "
                             "use 'ipopt' or 'fatrop'")
        self.ocp, self.solver, self.fallback = ocp, solver, fallback
        self.tol, self.max_iter, self.active_set_tol = float(tol), int(max_iter), float(active_set_tol)
        self.jit = bool(jit)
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
            elif solver == "sqp_hpipm":  # exact-Hessian SQP, structured QPs (Riccati) by HPIPM
                s, qp_tol = prob.stage_structure, min(HPIPM_TOL, self.tol)
                opts.update({"qpsol": "hpipm", "max_iter": self.max_iter, "tol_pr": self.tol, "tol_du": self.tol,
                             "print_header": False, "print_iteration": False, "print_status": False,
                             "qpsol_options": {"N": s["N"], "nx": s["nx"], "nu": s["nu"], "ng": s["ng"],
                                               "error_on_fail": False,
                                               "hpipm": {"mode": HPIPM_MODE, "iter_max": 100, "res_g_max": qp_tol,
                                                         "res_b_max": qp_tol, "res_d_max": qp_tol,
                                                         "res_m_max": qp_tol}}})
            else:  # fatrop
                opts.update({"structure_detection": "manual", **prob.stage_structure,
                             "equality": [bool(e) for e in prob.is_equality],
                             "fatrop.print_level": 0, "fatrop.tol": self.tol, "fatrop.max_iter": self.max_iter})
                if warm:
                    opts.update({"fatrop.mu_init": WARM_MU_INIT, "fatrop.bound_push": 1e-9, "fatrop.bound_frac": 1e-9})
            opts.update({k: v for k, v in self.solver_options.items() if k.split(".")[0] in (solver, "print_time")})
            if self.jit and solver in ("ipopt", "sqp_hpipm"):  # compiled stage-wise Hessian of the Lagrangian
                opts["hess_lag"] = prob.stage_kkt(True).hessian_function(upper=solver == "ipopt")
            plugin = "sqpmethod" if solver == "sqp_hpipm" else solver
            if solver == "sqp_hpipm":  # plugin options given as "sqpmethod.<name>"
                opts.update({k.split(".", 1)[1]: v for k, v in self.solver_options.items()
                             if k.startswith("sqpmethod.")})
            self._solvers[key] = ca.nlpsol(f"mpc_{kind}_{solver}_{'warm' if warm else 'cold'}", plugin, nlp, opts)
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

    def _active_set(self, sol: Solution) -> _KKT:
        """The active set of `sol` and its cleaned multipliers, cached on the solution.

        A bound of u or σ, or an inequality h - σ ≤ 0, is active when its multiplier exceeds
        max(distance to the bound, active_set_tol); all other multipliers are set to zero.
        """
        if sol._kkt is not None:
            return sol._kkt
        prob = self._problems[sol.kind]
        w, lam_g, lam_x = sol.w, sol.lam_g, sol.lam_x
        tol = self.active_set_tol
        ineq = ~prob.is_equality
        keep_rows = prob.is_equality.copy()
        if np.any(ineq):
            g_val = np.asarray(prob.constraints(w, sol.P)[0]).ravel()
            keep_rows |= ineq & (lam_g > np.maximum(prob.ubg - g_val, tol))
            keep_rows |= ineq & (-lam_g > np.maximum(g_val - prob.lbg, tol))
        lam_g_clean = np.where(keep_rows, lam_g, 0.0)
        at_lower = -lam_x > np.maximum(w - prob.lbw, tol)
        at_upper = lam_x > np.maximum(prob.ubw - w, tol)
        sol._kkt = _KKT(free=~(at_lower | at_upper), keep_rows=keep_rows, lam_g_clean=lam_g_clean)
        return sol._kkt

    def kkt_system(self, sol: Solution) -> _KKT:
        """The reduced KKT system at `sol` (cached on the solution), for inspection and baselines.

        Active set as in `_active_set`. Variables at active bounds are removed (their
        sensitivity is zero); equalities and active inequalities are kept:

            K = [[H_FF, J_EFᵀ], [J_EF, 0]],   R = [∂²L/∂w_F∂θ ; ∂g_E/∂θ],
            d(w_F, λ_E)/dθ = -K⁻¹ R.

        K is sparse and symmetric. This is the textbook form, built from whole-NLP
        derivatives (benchmarks compare against it); policy_jacobian and policy_vjp use the
        equivalent stage-wise assembly of _StageKKT instead.
        """
        kkt = self._active_set(sol)
        if kkt.matrix is not None:
            return kkt
        prob = self._problems[sol.kind]
        H, J, H_theta, J_theta = (_to_scipy(m) for m in prob.kkt_blocks(sol.w, kkt.lam_g_clean, sol.P))
        free_idx, row_idx = np.flatnonzero(kkt.free), np.flatnonzero(kkt.keep_rows)
        H_FF = H[free_idx][:, free_idx]
        J_EF = J[row_idx][:, free_idx]
        kkt.matrix = sp.bmat([[H_FF, J_EF.T], [J_EF, None]], format="csc")
        kkt.rhs_theta = sp.vstack([H_theta[free_idx], J_theta[row_idx]], format="csc")
        position = np.full(prob.nw, -1)
        position[free_idx] = np.arange(free_idx.size)
        kkt.u0_rows = position[prob.idx_u[0]] if sol.kind == "V" else np.full(self.nu, -1)  # Q: u0 = a is fixed
        return kkt

    def _full_factorization(self, sol: Solution) -> _KKT:
        """Factorize the full masked KKT matrix of `sol` (stage-wise assembly) once."""
        kkt = self._active_set(sol)
        if not kkt.full_factorized:
            stages = self._problems[sol.kind].stage_kkt(self.jit)
            mask = np.concatenate([kkt.free, kkt.keep_rows]).astype(float)
            K = stages.matrix(self._stage_blocks(sol), mask)
            try:
                kkt.full_lu = spla.splu(K, permc_spec="COLAMD")
            except RuntimeError:  # singular KKT matrix (e.g. LICQ fails)
                kkt.full_lu = None
            kkt.full_factorized = True
        return kkt

    def _stage_blocks(self, sol: Solution) -> tuple[np.ndarray, ...]:
        kkt = self._active_set(sol)
        if kkt.stage_blocks is None:
            stages = self._problems[sol.kind].stage_kkt(self.jit)
            kkt.stage_blocks = stages.blocks(sol.w, kkt.lam_g_clean, sol.P)
        return kkt.stage_blocks

    def _u0_adjoint(self, sol: Solution, v: np.ndarray) -> np.ndarray | None:
        """y = K⁻¹ E v (full masked system) with E selecting the free u0 components, by one
        sparse LU of the full matrix (cached on the solution); None if there is nothing to
        solve (Q-solution, every u0 component at a bound, singular K)."""
        if sol.kind == "Q":  # u0 = a does not move with θ
            return None
        kkt = self._active_set(sol)
        rows = self._problems[sol.kind].idx_u[0]
        sel = kkt.free[rows]
        if not np.any(sel):
            return None
        kkt = self._full_factorization(sol)
        if kkt.full_lu is None:
            return None
        rhs = np.zeros((kkt.full_lu.shape[0],) + v.shape[1:])
        rhs[rows[sel]] = v[sel]
        return kkt.full_lu.solve(rhs)

    def _theta_adjoint(self, sol: Solution, y: np.ndarray) -> np.ndarray:
        stages = self._problems[sol.kind].stage_kkt(self.jit)
        return stages.theta_adjoint(sol.w, sol._kkt.lam_g_clean, sol.P, y)

    def _riccati_sensitivity(self, sol: Solution, V: np.ndarray) -> np.ndarray | None:
        """(n_theta, m) = (Vᵀ ∂π/∂θ)ᵀ by the stage-wise Riccati pipeline (V-problems; compiled
        to C when self.jit), or None when it does not apply or meets a singular stage block
        (then the sparse LU path runs)."""
        if sol.kind == "Q" or not np.any(self._active_set(sol).free[self._problems["V"].idx_u[0]]):
            return None
        kkt = self._active_set(sol)
        mask = np.concatenate([kkt.free, kkt.keep_rows]).astype(float)
        fn = self._problems[sol.kind].stage_kkt(self.jit).compiled_sensitivity(V.shape[1])
        out = np.asarray(fn(sol.w, kkt.lam_g_clean, sol.P, mask, V))
        return out if np.all(np.isfinite(out)) else None

    def policy_jacobian(self, sol: Solution) -> np.ndarray:
        """∂π/∂θ = ∂u0*/∂θ, (nu, n_theta), by the implicit function theorem.

        One factorization of the KKT matrix, nu adjoint solves (K is symmetric), then one
        Jacobian-times-vector product of the KKT residual w.r.t. θ per input. An input
        component at an active bound has a zero row. At weakly active constraints
        (multiplier and distance both ~0) the solution map has a kink; the returned matrix is
        the derivative for the active set chosen by the rule in `kkt_system` (a one-sided
        derivative). A failed solve, a Q-solution (u0 = a is fixed) or a singular KKT
        matrix give zeros.
        """
        if not sol.success:
            return np.zeros((self.nu, self.n_theta))
        riccati = self._riccati_sensitivity(sol, np.eye(self.nu))
        if riccati is not None:
            return riccati.T
        adjoint = self._u0_adjoint(sol, np.eye(self.nu))
        if adjoint is None:
            return np.zeros((self.nu, self.n_theta))
        return -np.stack([self._theta_adjoint(sol, adjoint[:, i]) for i in range(self.nu)])

    def policy_vjp(self, sol: Solution, v: Any) -> np.ndarray:
        """vᵀ ∂π/∂θ, (n_theta,), with one adjoint solve and no Jacobian. v: (nu,).

        Same conventions as `policy_jacobian` (zeros for failed solves).
        """
        v = self._parse_vector(v, self.nu, "v")
        if not sol.success:
            return np.zeros(self.n_theta)
        riccati = self._riccati_sensitivity(sol, v.reshape(-1, 1))
        if riccati is not None:
            return riccati.ravel()
        adjoint = self._u0_adjoint(sol, v)
        if adjoint is None:
            return np.zeros(self.n_theta)
        return -self._theta_adjoint(sol, adjoint)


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
