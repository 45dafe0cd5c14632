"""Parametric MPC as a differentiable function approximator for reinforcement learning.

The MPC scheme V_θ(s) (paper eq. V_NLP), its action-value twin Q_θ(s, a) (eq. Q_NLP, first
input fixed to a) and the policy π_θ(s) = u0* are solved with CasADi. Their sensitivities
come analytically from the primal-dual solution:

- ∇θV, ∇θQ (and ∂/∂s, ∂Q/∂a) are the gradient of the Lagrangian at the solution
  (eq. V_Q_gradient): `MPC.value_gradient`, `MPC.lagrangian_gradient`;
- ∂π/∂θ and ∂π/∂s follow from the implicit function theorem on the KKT conditions at the
  active set (`MPC.active_set`: multipliers cleaned, stage-0 constraints on x_0 = s treated
  as constants, ambiguous solutions polished by a Newton step). The KKT system is assembled
  from per-stage blocks and solved by a Riccati recursion, one adjoint solve per direction
  (`policy_vjp`) or per input (`policy_jacobian`); a singular stage block falls back to an
  LU of the full system (banded in the stage order; sparse and regularized if the system is
  singular), and such degenerate gradients are counted (`MPC.degenerate_gradients`,
  `Solution.degenerate`).

Per-stage Functions are compiled to C when a compiler is available and cached on disk.

Reading order: ParametricOCP (the problem), Solution and ActiveSet (what a solve returns),
MPC (solvers, solve/solve_batch, sensitivities), MPCLayer (torch); internals after them.
"""

from __future__ import annotations

import collections
import concurrent.futures
import ctypes
import dataclasses
import hashlib
import itertools
import multiprocessing
import os
import pickle
import platform
import queue
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import warnings
import weakref
from typing import Any, Mapping, Sequence

import casadi as ca
import numpy as np
import scipy.linalg.lapack as lapack
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

import hpipm_qp

SOLVERS = ("ipopt", "fatrop", "sqp_hpipm", "sqp_hpipm_direct")  # names accepted by MPC(..., solver=...)
AUTO_SOLVER = "auto"  # MPC(..., solver="auto"), the default: choose_solver picks one of SOLVERS from the OCP
# choose_solver: an OCP with N·nx at least this takes sqp_hpipm_direct, smaller ones sqp_hpipm (whose loop in C
# wins where the QPs are cheap). Nonlinear, measured (benchmarks/acados_comparison.py, sqp_hpipm_builds.py; ms per
# warm solve): chain_mass n_mass 3 N 40 (N·nx 360) 1.79 direct vs 1.91 sqp_hpipm with CasADi's HPIPM build
# (1.27 with the AVX2 build), n_mass 5 (840) 9.3 vs 10.9; n_mass 3 N 10 (90, the main job's) in two threads
# 1.89 vs 1.12. QPs (one SQP iteration), MPCLayer forward + backward of 32 cold states, 2 threads, samples/s
# direct vs sqp_hpipm: linear_system N 10 (N·nx 20) 1064 vs 1419, N 40 (80) 540 vs 465; hvac (96) 590 vs 185.
DIRECT_MIN_HORIZON_STATES = 200  # nonlinear OCPs
DIRECT_MIN_HORIZON_STATES_QP = 40  # QPs
DEFAULT_TOL = 1e-8  # NLP convergence tolerance (KKT residual, problem units)
DEFAULT_MAX_ITER = 200  # NLP iteration limit
WARM_MU_INIT = 1e-6  # IPOPT initial barrier parameter for warm-started solves
HPIPM_TOL = 1e-8  # residual tolerances of HPIPM's QP solves inside sqp_hpipm (at most MPC tol)
HPIPM_MODE = "speed"  # HPIPM's preset: "speed_abs", "speed", "balance" or "robust"
HPIPM_MU0 = 1.0  # HPIPM's initial barrier parameter in sqp_hpipm_direct (option "sqp_hpipm_direct.mu0"); HPIPM
# iterations per QP at 1 and 1e2: linear_system's cold V-solves 16.2 and 18.3, its cold Q-solves 16.9 and 18.9
# (some QPs stop at HPIPM's limit of 100 at 1e2), closed-loop V-solves of hvac 15.2 and 16.2, chain_mass 3.3 and 3.9
DIRECT_OPTIONS = ("sqp_hpipm_direct.library_dir", "sqp_hpipm_direct.mu0",
                  "sqp_hpipm_direct.ric_alg")  # solver_options of sqp_hpipm_direct
HPIPM_TOL_COMP = 1e-12  # HPIPM's complementarity tolerance in sqp_hpipm_direct (at 1e-8 an hvac u0 was 2e-4 off,
# at 1e-10 one was 5e-6 off; at 1e-10, 1e-11, 1e-12 linear_system's cold QPs (mu0 1) took 15.4, 16.4, 17.0
# iterations, their u0 came within 3e-8, 4e-9, 4e-10 of the exact QP's, and 61 %, 34 %, 18 % needed polishing)
# IPOPT's statuses that we accept as a solution.
IPOPT_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
# Bounded solves (MPC option time_limit). Each solver call ends within the limit: IPOPT by its max_wall_time,
# sqp_hpipm by an iteration callback (compiled C, ~free), sqp_hpipm_direct by its own loop, and the solvers
# in GUARDED_SOLVERS, which have no time limit of their own, by running in a guard process that is killed
# and replaced when a call overruns (fatrop: on a NaN evaluation at its starting point it loops forever,
# whatever its max_iter; measured on a 1-state OCP, CasADi 3.8.2).
DEFAULT_TIME_LIMIT = 10.0  # wall-time limit of one solver call [s]: ~100x the slowest cold solve measured
# here (chain_mass n_mass 6, N 40, IPOPT: 0.1-0.16 s), ~1000x a closed-loop warm solve (1.5-9 ms)
GUARDED_SOLVERS = ("fatrop",)
TIMEOUT_STATUS = "Time_Limit_Exceeded"  # status of a solve that reached time_limit
NONFINITE_STATUS = "Non_finite_initial_point"  # status of a solve whose f or g is NaN/inf at its starting point
INTERRUPTED_STATUS = "Interrupted"  # status of a solve ended or skipped by MPC.interrupt()
# the solvers' own statuses of the same two causes (IPOPT's, sqp_hpipm_direct's)
TIMEOUT_STATUSES = (TIMEOUT_STATUS, "Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded")
NONFINITE_STATUSES = (NONFINITE_STATUS, "Invalid_Number_Detected", "Non_finite_step")
Q_FROM_V = "Q_from_V"  # status of a Q-solution taken from the V-solution at the same point (see MPC.solve)
# Active sets and KKT solves of the policy sensitivities (see MPC.active_set).
AMBIGUITY_RATIO = 1e2  # multiplier and distance within this factor of each other: the active set is ambiguous
POLISH_TOL = 1e-9  # primal feasibility and multiplier-sign tolerance of a polished solution (problem units)
BLOCKS_CACHE_SIZE = 8  # KKT stage blocks kept per transcription when they depend on (θ, p) only
FACTORIZATION_CACHE_SIZE = 64  # KKT factorizations kept per transcription then, by (θ, p, active set)
POLISH_MAX_ITER = 30  # active-set corrections tried by the polishing step (a correction at one stage can
# make the next one's bound wrong: on 256 cold linear_system states, N = 40, three needed 9-12)
REFINE_TOL = 1e-11  # IPOPT tolerance of the re-solve when polishing the solver's solution fails
ILL_CONDITIONED_GROWTH = 1e10  # ‖y‖ / ‖rhs‖ beyond this marks a KKT solve as ill-conditioned
REGULARIZATION = 1e-9  # relative primal-dual regularization of a singular KKT matrix
REFINEMENT_STEPS = 5  # iterative-refinement steps after a regularized solve
# In the stage order of the unknowns the KKT matrix is banded; LAPACK's banded LU (partial pivoting)
# factorized and solved it 1.4-2.9x as fast as SuperLU on every task here (half-widths 8-65;
# linear_system N = 40: 14, 1.4x; chain_mass n_mass 5, N = 40: 65, 1.4x)
BAND_MAX_HALF_WIDTH = 80  # wider bands take SuperLU (the banded LU's cost grows as n·width²)
# Parallel batches (MPC.solve_batch, MPC.policy_vjps_batch): threads, or worker processes forked from
# this one. Processes pay where Python holds the GIL for most of an item's time (sqp_hpipm_direct, the
# full-LU backward: linear_system's batch 1.5x as fast on 2 processes, 1.1x on 2 threads), not where
# CasADi's solvers release it (sqp_hpipm on chain_mass: threads were faster) or items are cheap.
PARALLEL_BACKENDS = ("threads", "processes")
AUTO_BACKEND = "auto"  # backend="auto", the default of batches: choose_backend picks one of PARALLEL_BACKENDS per batch
# choose_backend: batches of sqp_hpipm_direct solves this large go to worker processes. Measured (MPCLayer forward +
# backward, cold states, 2 workers, samples/s threads vs processes): hvac batch 32 590 vs 518, 64 464 vs 552,
# 128 398 vs 534; linear_system N 40 batch 32 540 vs 519, 256 (benchmarks/batch_throughput.py) 478 vs 578
PROCESS_AUTO_MIN_BATCH = 64
PROCESS_MIN_ITEMS = 8  # items per worker below which a batch stays in this process (a round trip is ~1 ms)
PROCESS_MIN_CHUNK, PROCESS_MAX_CHUNK = 4, 16  # items sent to a worker process at a time (see _process_map)
FORK_AVAILABLE = "fork" in multiprocessing.get_all_start_methods()
# CasADi's symbolic construction is not thread-safe: every Function built on first use (solvers,
# stage blocks, sensitivity pipelines) is built while holding this lock
_BUILD_LOCK = threading.RLock()
# the MPCs that have worker processes, by id: a worker, forked from this process, finds its copy here
_FORKED_MPCS: "weakref.WeakValueDictionary[int, MPC]" = weakref.WeakValueDictionary()


# --------------------------------------------------------------------------------------
# The problem
# --------------------------------------------------------------------------------------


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
        p: optional non-learnable parameters, name -> symbolic SX, the same at every stage.
        p_stage: optional stage-varying non-learnable parameters, name -> column symbol
            (dim,) (forecasts, references): stage k's stage cost, dynamics and h see the
            stage-k value, the terminal cost and h_terminal the stage-N value. Values
            (N+1, dim) are given per solve (MPC.solve(p_stage=...)); θ may multiply them.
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
        p_stage: Mapping[str, ca.SX] | None = None,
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
        self.p_stage = dict(p_stage or {})
        for group, syms in (("theta", self.theta), ("p", self.p), ("p_stage", self.p_stage)):
            for name, sym in syms.items():
                _check_symbolic(sym, f"{group}[{name!r}]")
        for name, sym in self.p_stage.items():
            if sym.size2() != 1:
                raise ValueError(f"p_stage[{name!r}] must be a column vector symbol (one value per stage "
                                 f"is given at solve time), got shape {sym.shape}")
        self.theta_flat = ca.vertcat(*[_row_major(s) for s in self.theta.values()]) if self.theta else ca.SX(0, 1)
        self.p_flat = ca.vertcat(*[_row_major(s) for s in self.p.values()]) if self.p else ca.SX(0, 1)
        self.p_stage_flat = ca.vertcat(*self.p_stage.values()) if self.p_stage else ca.SX(0, 1)
        self.n_p_stage = self.p_stage_flat.numel()
        # what one stage's functions see besides x, u, θ: [p; p_stage at that stage]
        self.p_local = ca.vertcat(self.p_flat, self.p_stage_flat)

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

        allowed_stage = [self.x, self.u, self.theta_flat, self.p_local]
        self._check_depends_only(self.dynamics, allowed_stage, "dynamics")
        self._check_depends_only(self.stage_cost, allowed_stage, "stage_cost")
        self._check_depends_only(self.h, allowed_stage, "h")
        allowed_terminal = [self.x, self.theta_flat, self.p_local]
        self._check_depends_only(self.terminal_cost, allowed_terminal, "terminal_cost")
        self._check_depends_only(self.h_terminal, allowed_terminal, "h_terminal")
        self._check_depends_only(self.cost_offset, [self.theta_flat, self.p_flat], "cost_offset")

    def slack_penalty(self, sigma: ca.SX, terminal: bool = False) -> ca.SX:
        """ρ(σ) = h_weightᵀσ + ½ σᵀ diag(h_quadratic_weight) σ (the terminal weights if `terminal`)."""
        if terminal:
            w, w2 = self.h_terminal_weight, self.h_terminal_quadratic_weight
        else:
            w, w2 = self.h_weight, self.h_quadratic_weight
        return ca.dot(w, sigma) + 0.5 * ca.dot(w2, sigma**2)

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
            raise ValueError(f"{name} depends on symbols that are neither x, u, θ, p nor p_stage "
                             f"(cost_offset: θ and p only): {unknown}")


# --------------------------------------------------------------------------------------
# What a solve returns
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class Solution:
    """One solve of the V-problem (action is None) or the Q-problem (u0 = action).

    Public fields: success, status, iterations, solve_time [s], u0 (nu,), value (float),
    x (N+1, nx), u (N, nu); timed_out, nonfinite: whether a solver call behind it (the first
    attempt or the IPOPT fallback) reached the time limit or met NaN/inf values. The primal-dual
    internals (w, lam_g, lam_x in the layout of the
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
    g: np.ndarray | None = dataclasses.field(default=None, repr=False)  # constraint values at w (from the solver)
    timed_out: bool = False  # a solver call behind this solution reached MPC.time_limit (TIMEOUT_STATUSES)
    nonfinite: bool = False  # one met NaN/inf values of f or g (NONFINITE_STATUSES)
    _kkt: Any = dataclasses.field(default=None, repr=False, compare=False)  # cached ActiveSet

    @property
    def degenerate(self) -> bool:
        """True once a policy sensitivity of this solution met a singular or ill-conditioned
        KKT system (the gradient returned is a regularized best effort); see MPC.active_set."""
        return bool(self._kkt is not None and self._kkt.degenerate)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_kkt"] = None  # factorizations stay in the process that made them
        return state


@dataclasses.dataclass
class ActiveSet:
    """The active set of one solution and the primal-dual point its sensitivities use.

    Returned (and cached on the solution) by `MPC.active_set`. Masks are in the layout of
    the problem that was solved (`MPC.transcription(sol.kind)`):
        free (nw,) bool: the variable is not at an active bound;
        keep_rows (ng,) bool: equality or active inequality kept in the KKT system
            (stage-0 rows that act on fixed quantities only are constants, not kept);
        w (nw,), lam_g (ng,): the point of the sensitivities, the solver's solution with
            inactive multipliers set to zero, or its polished version (`polished`);
        polished: a Newton step on the identified active set refined the solution;
        degenerate: the KKT matrix was singular or ill-conditioned, or polishing found no
            consistent active set: gradients at this solution are best-effort (counted);
        riccati_singular: a stage block of the Riccati recursion was singular, so the
            adjoint solves take the LU of the full matrix.
    """

    free: np.ndarray
    keep_rows: np.ndarray
    w: np.ndarray
    lam_g: np.ndarray
    polished: bool = False
    degenerate: bool = False
    matrix: Any = None  # the full masked KKT matrix (fallback path) if SuperLU factorized it
    full_lu: Any = None  # the LU of the full masked KKT matrix (banded or sparse), once factorized
    regularized: bool = False  # full_lu factorizes the regularized matrix (K singular)
    counted: bool = False  # already counted in MPC.degenerate_gradients
    riccati_singular: bool = False

    def portable(self) -> "ActiveSet":
        """A copy without the factorization (which cannot leave its process) and the matrix."""
        return dataclasses.replace(self, matrix=None, full_lu=None)

    @property
    def mask(self) -> np.ndarray:
        """(nw + ng,) 1.0 for kept unknowns [free w, kept rows], 0.0 for masked ones."""
        return np.concatenate([self.free, self.keep_rows]).astype(float)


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


# --------------------------------------------------------------------------------------
# The MPC
# --------------------------------------------------------------------------------------


class MPC:
    """A parametric MPC: V/Q solves with warm starts, batches, and analytic sensitivities.

    Args:
        ocp: the problem.
        theta0: initial θ, name -> array (every name of ocp.theta).
        solver: "auto" (default: `choose_solver(ocp)` picks one of the following from the OCP and
            says why in `self.solver_reason`; `self.solver` is the one chosen), "ipopt",
            "fatrop" (structure-exploiting interior point),
            "sqp_hpipm" (CasADi's exact-Hessian sqpmethod whose QPs HPIPM solves by a Riccati
            recursion, through CasADi's HPIPM plugin) or "sqp_hpipm_direct" (the same
            algorithm with its loop in Python and HPIPM called directly, `_StructuredSQP`:
            faster for large stages (chain_mass n_mass ≥ 5, N = 40), slower for small ones and
            in threads; see hpipm_qp for a faster HPIPM build); all but IPOPT fall back to
            IPOPT on failure when `fallback` is True.
        p0: default values of the non-learnable parameters, name -> array.
        p_stage0: default values of the stage-varying parameters, name -> array (N+1, dim)
            (stage k's value in row k; the terminal cost and constraints see row N), or a
            (dim,) array used at every stage.
        tol: NLP tolerance; max_iter: iteration limit; fallback: retry a failed structured
            solve with IPOPT; solver_options: extra options passed to casadi.nlpsol (plugin
            options prefixed as CasADi wants, e.g. {"ipopt.linear_solver": "mumps"}); for
            "sqp_hpipm_direct" only "sqp_hpipm_direct.library_dir" (the folder of the libhpipm.so
            to call; "casadi": CasADi's; default: `hpipm_qp.default_library_dir()`) and
            "sqp_hpipm_direct.mu0" (HPIPM's initial barrier parameter, default HPIPM_MU0 = 1;
            the best value depends on the problem's scale) and "sqp_hpipm_direct.ric_alg" (HPIPM's Riccati recursion:
            1 square-root, the default; 0 classical: per IPM iteration 12% faster on
            linear_system with the same iterates, 5% on chain_mass, 19% on hvac; as accurate on
            48 closed-loop V- and Q-solves of each, but less robust in theory, so not the default).
        active_set_tol: a bound or inequality counts as active when its multiplier exceeds
            max(distance to the bound, active_set_tol).
        jit: compile the per-stage Functions (stage Hessians, Jacobians, θ-adjoints, Riccati
            steps) to C and use them for the sensitivities and, in the "ipopt", "sqp_hpipm" and
            "sqp_hpipm_direct" solvers, for the Hessian of the Lagrangian, the objective gradient and the
            constraint Jacobian (assembled from the stages). None (default): compile if a C compiler
            exists, else CasADi's virtual machine with one warning per process; True: compile
            (VM with a warning if that fails); False: VM. Compiled code is cached on disk
            (`cache_dir()`: $MPC_RL_CACHE_DIR, else ~/.cache/mpc-rl), keyed by the generated
            C source: the first process compiles for seconds (~15 s for chain_mass with
            n_mass=5), later ones with the same problem load it (`compile_stats()`).
            `self.jit` is the resolved bool.
        time_limit: wall-time limit of each solver call [s] (DEFAULT_TIME_LIMIT; None: unbounded,
            the code path without the mechanism, for benchmarks). A call that reaches it fails with
            `timed_out` set (status in TIMEOUT_STATUSES) and is not retried with IPOPT, so that
            `solve` ends within about the limit; see GUARDED_SOLVERS for how each solver is bounded.
            A starting point where f or g is not finite fails at once (`nonfinite`, NONFINITE_STATUS);
            the IPOPT fallback then starts cold. `solve_timeouts` and `solve_nonfinite` count both
            kinds of solves; `interrupt()` ends the running solver calls and fails the next ones.

    Solves and sensitivities may run in several threads at once (`solve_batch(workers=...)`,
    `parallel_map`): each thread builds its own solver instances, and Functions built on
    first use are built under one lock.
    """

    def __init__(
        self,
        ocp: ParametricOCP,
        theta0: Mapping[str, Any],
        solver: str = AUTO_SOLVER,
        p0: Mapping[str, Any] | None = None,
        tol: float = DEFAULT_TOL,
        max_iter: int = DEFAULT_MAX_ITER,
        fallback: bool = True,
        solver_options: Mapping[str, Any] | None = None,
        active_set_tol: float = 1e-12,
        jit: bool | None = None,
        p_stage0: Mapping[str, Any] | None = None,
        time_limit: float | None = DEFAULT_TIME_LIMIT,
    ) -> None:
        if solver == AUTO_SOLVER:
            solver, self.solver_reason = choose_solver(ocp)
        elif solver in SOLVERS:
            self.solver_reason = "chosen by the caller"
        else:
            raise ValueError(f"unknown solver {solver!r}; known solvers: {', '.join((AUTO_SOLVER,) + SOLVERS)}")
        if solver in ("sqp_hpipm", "sqp_hpipm_direct") and ocp.nhf > 0:  # no terminal-stage slacks in either
            raise ValueError(f"solver {solver!r} does not support terminal constraints (h_terminal); "
                             "use 'ipopt' or 'fatrop'")
        if time_limit is not None and (isinstance(time_limit, bool) or not isinstance(time_limit, (int, float))
                                       or not 0 < time_limit < np.inf):
            raise ValueError(f"time_limit must be a positive number of seconds or None, got {time_limit!r}")
        self.time_limit = None if time_limit is None else float(time_limit)
        self.ocp, self.solver, self.fallback = ocp, solver, fallback
        self.tol, self.max_iter, self.active_set_tol = float(tol), int(max_iter), float(active_set_tol)
        self.jit = _resolve_jit(jit)
        self.solver_options = dict(solver_options or {})
        unknown = [k for k in self.solver_options
                   if k.startswith("sqp_hpipm_direct.") and k not in DIRECT_OPTIONS]
        if unknown:
            raise ValueError(f"unknown sqp_hpipm_direct options {unknown}; it takes only {list(DIRECT_OPTIONS)}")
        library_dir = self.solver_options.get("sqp_hpipm_direct.library_dir")  # None: the default, at first use
        if library_dir not in (None, "casadi") and not os.path.exists(os.path.join(library_dir, "libhpipm.so")):
            raise ValueError(f"sqp_hpipm_direct.library_dir: no libhpipm.so in {library_dir!r}")
        mu0 = self.solver_options.get("sqp_hpipm_direct.mu0", HPIPM_MU0)
        if isinstance(mu0, bool) or not isinstance(mu0, (int, float)) or not np.isfinite(mu0) or mu0 <= 0:
            raise ValueError(f"sqp_hpipm_direct.mu0 must be a positive number, got {mu0!r}")
        self._direct_library_dir, self._direct_mu0 = library_dir, float(mu0)
        ric_alg = self.solver_options.get("sqp_hpipm_direct.ric_alg")  # None: HPIPM's mode's (1)
        if ric_alg is not None and (isinstance(ric_alg, bool) or ric_alg not in (0, 1)):
            raise ValueError(f"sqp_hpipm_direct.ric_alg must be 0 or 1, got {ric_alg!r}")
        self._direct_ric_alg = None if ric_alg is None else int(ric_alg)
        self.N, self.nx, self.nu = ocp.N, ocp.nx, ocp.nu
        self._u_rest = np.clip(0.0, ocp.u_lb, ocp.u_ub)  # the inputs of a cold start (nu,)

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
        self._p_stage_dims = {n: s.numel() for n, s in ocp.p_stage.items()}
        self.p_stage_names = [e for n, d in self._p_stage_dims.items() for e in _entry_names(n, (d, 1))]
        self.n_p_stage = len(self.p_stage_names)
        p_stage0 = dict(p_stage0 or {})
        missing_ps = set(self._p_stage_dims) - set(p_stage0)
        if missing_ps:
            raise ValueError(f"p_stage0 misses values for {sorted(missing_ps)}")
        self.p_stage0 = self._parse_p_stage(p_stage0, np.zeros((self.N + 1, self.n_p_stage)))

        self._problems = {"V": _Transcription(ocp, with_action=False), "Q": _Transcription(ocp, with_action=True)}
        Q = self._problems["Q"]
        self._q_rows_in_v = np.setdiff1d(np.arange(Q.ng), Q.idx_a)  # rows of Q that V also has, in V's order
        # nlpsol Functions keep per-call state, so each thread has its own (built from one spec)
        self._solver_specs: dict[tuple, tuple[str, str, dict, dict]] = {}
        self._thread_local = threading.local()
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._pool_workers = 0
        self._count_lock = threading.Lock()
        self.degenerate_gradients = 0  # sensitivities so far whose KKT matrix was singular or ill-conditioned
        self.solve_timeouts = 0  # solves so far with a solver call that reached time_limit (Solution.timed_out)
        self.solve_nonfinite = 0  # solves so far with a solver call that met NaN/inf (Solution.nonfinite)
        self._interrupt = threading.Event()  # set by interrupt()
        self._guards: list[_GuardProcess] = []  # every thread's guard process (GUARDED_SOLVERS)
        self._fg: dict[str, _BufferedFunction] = {}  # f and g of each problem, for the starting-point check
        self._deadline_setters: dict[str, Any] = {}  # problem kind -> its sqp_hpipm deadline callback's setter
        # worker processes of solve_batch / policy_vjps_batch (see _process_map)
        self._processes: list[_WorkerProcess] | None = None
        self._processes_config: tuple = ()
        self._processes_failed = False
        self._owner_pid = os.getpid()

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
        """θ as given to solve (None, flat (n_theta,) or partial dict) -> flat copy."""
        return self._parse_group(theta, self._theta_shapes, self._theta, "theta")

    def _parse_p(self, p: Any) -> np.ndarray:
        """p as given to solve (None, flat (n_p,) or partial dict) -> flat copy."""
        return self._parse_group(p, self._p_shapes, self.p0, "p")

    def _parse_p_stage(self, value: Any, default: np.ndarray | None = None) -> np.ndarray:
        """Stage-varying parameters as given to solve -> array (N+1, n_p_stage), row k = stage k.

        value: None (self.p_stage0), an array (N+1, n_p_stage) laid out as
        mpc.p_stage_names, or a dict name -> (N+1, dim) / (N+1,) / (dim,) overriding the
        default for those names ((dim,): the same value at every stage)."""
        base = self.p_stage0 if default is None else default
        if value is None:
            return base.copy()
        rows = self.N + 1
        if isinstance(value, Mapping):
            unknown = sorted(set(value) - set(self._p_stage_dims))
            if unknown:
                raise ValueError(f"unknown p_stage names {unknown}; known: {list(self._p_stage_dims)}")
            out, col = base.copy(), 0
            for name, dim in self._p_stage_dims.items():
                if name in value:
                    arr = np.asarray(value[name], dtype=float)
                    if arr.shape == (dim,):
                        arr = np.tile(arr, (rows, 1))
                    elif arr.shape == (rows,) and dim == 1:
                        arr = arr.reshape(rows, 1)
                    if arr.shape != (rows, dim):
                        raise ValueError(f"p_stage[{name!r}] has shape {np.shape(value[name])}, expected "
                                         f"(N+1, {dim}) = ({rows}, {dim}), ({rows},) if dim is 1, or ({dim},)")
                    out[:, col:col + dim] = arr
                col += dim
        else:
            out = np.asarray(value, dtype=float)
            if out.shape != (rows, self.n_p_stage):
                raise ValueError(f"p_stage has shape {out.shape}, expected (N+1, n_p_stage) = "
                                 f"({rows}, {self.n_p_stage}) laid out as mpc.p_stage_names")
        if not np.all(np.isfinite(out)):
            raise ValueError("p_stage contains NaN or inf")
        return out.copy()

    @staticmethod
    def shift_stage_values(p_stage: np.ndarray) -> np.ndarray:
        """Stage values (N+1, n) moved one stage forward, the last row repeated: the stage
        parameters of the next closed-loop step when no newer forecast exists."""
        p_stage = np.asarray(p_stage, dtype=float)
        return np.concatenate([p_stage[1:], p_stage[-1:]], axis=0)

    def _parse_group(self, value: Any, shapes: dict, default: np.ndarray, group: str) -> np.ndarray:
        if value is None:
            return default.copy()
        if isinstance(value, Mapping):
            return self._flatten(value, shapes, default, group)
        vec = np.asarray(value, dtype=float)
        if vec.shape != default.shape:
            raise ValueError(f"{group} has shape {vec.shape}, expected {default.shape} laid out as mpc.{group}_names")
        if not np.all(np.isfinite(vec)):
            raise ValueError(f"{group} contains NaN or inf")
        return vec.copy()

    def _parse_vector(self, v: Any, n: int, name: str) -> np.ndarray:
        vec = np.asarray(v, dtype=float)
        if vec.shape != (n,):
            raise ValueError(f"{name} has shape {vec.shape}, expected ({n},)")
        if not np.all(np.isfinite(vec)):
            raise ValueError(f"{name} contains NaN or inf")
        return vec

    # ---- solvers --------------------------------------------------------------------------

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
                        library_dir = hpipm_qp.default_library_dir()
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

    # ---- solving -----------------------------------------------------------------------

    def solve(self, s: Any, theta: Any = None, action: Any = None, p: Any = None,
              warm_start: Solution | None = None, p_stage: Any = None) -> Solution:
        """Solve the V-problem (action None) or the Q-problem (u0 = action) at state s.

        Args:
            s: state (nx,). theta: None (self.theta), flat (n_theta,) or dict (partial dicts
            override self.theta). action: None or (nu,) within the input bounds. p: None
            (self.p0), flat (n_p,) or dict. warm_start: a previous Solution (V or Q, e.g.
            from `shift`) whose primal and dual values start the solver. p_stage: None
            (self.p_stage0), (N+1, n_p_stage) or dict (see `_parse_p_stage`).

        Returns a Solution. A failed solve returns success=False with u0 clipped into the
        input bounds (from the last iterate, else the warm start, else the bound midpoint);
        it never raises. Malformed input raises ValueError. A failed structured solve is
        retried with IPOPT (`fallback`), cold if the failure was a non-finite starting point,
        and not at all if it reached the time limit or the MPC was interrupted; when the retry
        of a non-finite warm start fails too, u0 stays the warm start's (the last good plan's).

        A Q-solve whose warm start is a successful V-solution with the same s, θ, p and p_stage
        and whose action is that solution's u0 needs no solver call: the V-solution is then the
        Q-solution (status Q_FROM_V, 0 iterations; the multiplier of u0's bound becomes that of
        u0 = a).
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
        P = np.concatenate([s, a, theta_vec, p_vec, self._parse_p_stage(p_stage).ravel()])
        if kind == "Q" and warm_start is not None:
            reused = self._q_from_v(warm_start, P)
            if reused is not None:
                return reused
        sol = self._solve_nlp(kind, self.solver, P, warm_start)
        if (not sol.success and self.fallback and self.solver != "ipopt" and not sol.timed_out
                and sol.status != INTERRUPTED_STATUS):
            retry = self._solve_nlp(kind, "ipopt", P, None if sol.nonfinite else warm_start)
            retry.iterations += sol.iterations
            retry.solve_time += sol.solve_time
            retry.timed_out |= sol.timed_out
            retry.nonfinite |= sol.nonfinite
            if not retry.success and sol.nonfinite:
                retry.u0 = sol.u0
            sol = retry
        self._count(sol)
        return sol

    def _count(self, sol: Solution) -> None:
        """Count a solve's timeouts and non-finite evaluations (solve_timeouts, solve_nonfinite)."""
        if sol.timed_out or sol.nonfinite:
            with self._count_lock:
                self.solve_timeouts += sol.timed_out
                self.solve_nonfinite += sol.nonfinite

    def interrupt(self) -> None:
        """End the running solver calls as soon as they can be (guard processes at once, IPOPT and
        the SQPs within their time limit) and fail every later solve with INTERRUPTED_STATUS: what a
        training script's SIGINT/SIGTERM handler calls so that the run stops within a solve limit."""
        self._interrupt.set()

    @property
    def interrupted(self) -> bool:
        return self._interrupt.is_set()

    def _q_from_v(self, sol_v: Solution, P: np.ndarray) -> Solution | None:
        """The Q-solution at P from the V-solution `sol_v` when they are the same point (see
        `solve`), else None."""
        a, iu0 = P[self.nx:self.nx + self.nu], self._problems["V"].idx_u[0]
        same_inputs = np.array_equal(np.delete(P, np.s_[self.nx:self.nx + self.nu]),
                                     np.delete(sol_v.P, np.s_[self.nx:self.nx + self.nu]))
        if (sol_v.kind != "V" or not sol_v.success or not same_inputs or not np.array_equal(a, sol_v.u0)
                or np.max(np.abs(sol_v.w[iu0] - a)) > self.tol):
            return None
        lam_g, lam_x = self._convert_duals(sol_v, "Q")
        Q = self._problems["Q"]
        g = None
        if sol_v.g is not None:
            g = np.empty(Q.ng)
            g[self._q_rows_in_v] = sol_v.g
            g[Q.idx_a] = sol_v.w[iu0] - a
        return Solution(success=True, status=Q_FROM_V, iterations=0, solve_time=0.0, u0=a.copy(), value=sol_v.value,
                        x=sol_v.x, u=sol_v.u, kind="Q", w=sol_v.w, lam_g=lam_g, lam_x=lam_x, P=P,
                        solver=sol_v.solver, g=g)

    def _initial_guess(self, kind: str, P: np.ndarray, warm_start: Solution | None) -> dict[str, np.ndarray]:
        prob = self._problems[kind]
        if warm_start is None:
            w0 = np.zeros(prob.nw)
            w0[prob.idx_x] = P[:self.nx]  # hold the initial state
            w0[prob.idx_u] = self._u_rest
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
        keep_q = self._q_rows_in_v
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

    def _guard_process(self, key: tuple) -> "_GuardProcess":
        """The calling thread's guard process, forked anew if it has none, is not this process's
        (a worker process forked from it), died, or lacks the solver `key` (built here first)."""
        guard = getattr(self._thread_local, "guard", None)
        if guard is None or not guard.usable(key):
            if guard is not None:
                guard.close()
            with self._count_lock:
                self._guards = [g for g in self._guards if g is not guard]
            guard = _GuardProcess(self, set(self._thread_local.solvers))
            self._thread_local.guard = guard
            with self._count_lock:
                self._guards.append(guard)
        return guard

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
                                   u0=np.clip(w[prob.idx_u[0]], self.ocp.u_lb, self.ocp.u_ub), _kkt=None, g=None)

    def solve_batch(self, S: Any, theta: Any = None, actions: Any = None, p: Any = None,
                    warm_starts: Sequence[Solution | None] | None = None, workers: int = 1,
                    p_stage: Any = None, backend: str = AUTO_BACKEND) -> list[Solution]:
        """Solve for each row of S (B, nx); results equal sequential `solve` calls.

        actions: None or (B, nu) (Q-problems); theta, p: one value for all, or per-sample
        arrays (B, n_theta) / (B, n_p); p_stage: one value for all (as in `solve`) or
        per-sample (B, N+1, n_p_stage); warm_starts: None or a list of B Solutions/None.
        workers > 1 spreads the solves over that many threads (backend "threads": CasADi's
        solvers release the GIL while they solve; each thread has its own solver instances), or
        over this process and workers - 1 worker processes (backend "processes", see
        `_process_map`; batches of fewer than PROCESS_MIN_ITEMS per worker stay in this process).
        Processes pay when Python holds the GIL for most of a solve
        (sqp_hpipm_direct, whose loop is Python; see PARALLEL_BACKENDS); backend "auto" (default)
        takes `choose_backend(self.solver, workers, B)`.
        """
        self._check_backend(backend)
        S = np.asarray(S, dtype=float)
        if S.ndim != 2 or S.shape[1] != self.nx:
            raise ValueError(f"S has shape {S.shape}, expected (B, {self.nx})")
        B = S.shape[0]
        if backend == AUTO_BACKEND:
            backend = choose_backend(self.solver, workers, B)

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
        if p_stage is not None and not isinstance(p_stage, Mapping) and np.ndim(p_stage) == 3:
            p_stage = np.asarray(p_stage, dtype=float)
            if p_stage.shape != (B, self.N + 1, self.n_p_stage):
                raise ValueError(f"p_stage has shape {p_stage.shape}, expected (B, N+1, n_p_stage) = "
                                 f"({B}, {self.N + 1}, {self.n_p_stage})")
            p_stages = [self._parse_p_stage(row) for row in p_stage]
        else:
            p_stages = [self._parse_p_stage(p_stage)] * B
        jobs = list(zip(S, thetas, acts, ps, warm_starts, p_stages))
        if backend == "processes":
            return self._process_map("solve", jobs, workers)
        return self.parallel_map(lambda job: self.solve(*job), jobs, workers)

    @staticmethod
    def _check_backend(backend: str) -> None:
        if backend not in (AUTO_BACKEND,) + PARALLEL_BACKENDS:
            raise ValueError(f"unknown parallel backend {backend!r}; choose from {(AUTO_BACKEND,) + PARALLEL_BACKENDS}")

    def _process_map(self, method: str, items: Sequence[tuple], workers: int) -> list:
        """[getattr(self, method)(*item) for item in items] over this process and workers - 1
        worker processes, scheduled dynamically: the workers get contiguous chunks that shrink
        as the batch runs out (guided scheduling, PROCESS_MIN_CHUNK to PROCESS_MAX_CHUNK items), each holding
        up to two (one to work on, one waiting in its pipe), and this process takes the next item
        itself, serving the workers after each. So whoever runs faster does more: on this 2-core
        VM one core ran these solves up to 2x as fast as the other (pinned processes, ad hoc).

        The workers are forked from this process on first use and kept: each has a copy of this
        MPC as it was then (its solvers included), so every input a solve depends on travels
        with the item (solve_batch parses θ, p and p_stage here), and a change of the solver
        settings (solver, tol, max_iter, fallback, active_set_tol) forks new workers. Items and
        results are pickled (a linear_system N = 40 Solution is ~10 kB). Runs in this process
        alone when workers ≤ 1, the batch has fewer than PROCESS_MIN_ITEMS items per worker,
        the platform has no fork, or in a worker itself. A worker that dies or raises hands its
        items back to this process, with a warning; this MPC then uses threads.
        """
        items = list(items)
        workers = max(1, min(int(workers), len(items) // PROCESS_MIN_ITEMS))
        if workers > 1 and not self._processes_usable():
            return self.parallel_map(lambda item: getattr(self, method)(*item), items, workers)
        if workers == 1 or os.getpid() != self._owner_pid:
            return [getattr(self, method)(*item) for item in items]
        pool = list(self._worker_processes(workers - 1))
        results: list = [None] * len(items)
        start = 0
        inflight: dict[_WorkerProcess, collections.deque] = {worker: collections.deque() for worker in pool}
        interrupted = False

        def next_chunk() -> range:
            nonlocal start
            size = min(max(PROCESS_MIN_CHUNK, (len(items) - start) // (4 * workers)), PROCESS_MAX_CHUNK)
            chunk = range(start, min(start + size, len(items)))
            start = chunk.stop
            return chunk

        def run_here(chunk: range) -> None:
            for i in chunk:
                results[i] = getattr(self, method)(*items[i])

        def fail(worker: _WorkerProcess, err: Exception) -> None:
            """Take the worker's chunks back and stop using it (after MPC.interrupt(): kill it; its
            items then fail at once here, and the next batch forks new workers)."""
            nonlocal interrupted
            if isinstance(err, _GuardInterrupted):
                interrupted = True
                worker.process.kill()
            else:
                if not self._processes_failed:
                    warnings.warn(f"an MPC worker process failed ({err!r}); its items are solved in this process, "
                                  "and this MPC uses threads from now on", RuntimeWarning, stacklevel=4)
                self._processes_failed = True
            pool.remove(worker)
            for chunk in inflight.pop(worker):
                run_here(chunk)

        def serve(worker: _WorkerProcess, wait: bool) -> None:
            """Read the worker's finished chunks (all of them if `wait`) and top it up to two."""
            try:
                while inflight[worker] and (wait or worker.ready()):
                    chunk = inflight[worker][0]
                    for i, result in zip(chunk, worker.result(self._interrupt), strict=True):
                        results[i] = result
                        if method == "solve":  # counted in the worker's copy of this MPC, not here
                            self._count(result)
                    inflight[worker].popleft()
                while not wait and len(inflight[worker]) < 2 and start < len(items):
                    chunk = next_chunk()
                    inflight[worker].append(chunk)
                    worker.submit(method, [items[i] for i in chunk])
            except Exception as err:  # the worker died or raised
                fail(worker, err)

        for worker in list(pool):
            serve(worker, wait=False)
        while start < len(items):  # this process takes one item at a time, serving the workers in between
            start += 1
            run_here(range(start - 1, start))
            for worker in list(pool):
                serve(worker, wait=False)
        for worker in list(pool):
            serve(worker, wait=True)
        if self._processes_failed or interrupted:
            self.close()
        return results

    def _processes_usable(self) -> bool:
        """Whether batches can go to worker processes: the platform forks and no worker failed."""
        return FORK_AVAILABLE and not self._processes_failed

    def _worker_processes(self, n: int) -> list["_WorkerProcess"]:
        """n worker processes forked from this process (see `_process_map`)."""
        config = (n, self.solver, self.tol, self.max_iter, self.fallback, self.active_set_tol, self.time_limit)
        if self._processes is None or self._processes_config != config:
            self.close()
            _FORKED_MPCS[id(self)] = self
            with _BUILD_LOCK:  # fork while no thread is building a CasADi Function
                self._processes = [_WorkerProcess(id(self)) for _ in range(n)]
            self._processes_config = config
        return self._processes

    def parallel_map(self, fn, items: Sequence, workers: int) -> list:
        """[fn(item) for item in items], spread over `workers` threads (the calling thread and a
        pool kept between calls), each taking the next item when it is done with one.
        fn must only call this MPC's solves and sensitivities (they are thread-safe)."""
        items = list(items)
        workers = max(1, min(int(workers), len(items)))
        if workers == 1 or getattr(self._thread_local, "in_pool", False):  # no nested pools (deadlock)
            return [fn(item) for item in items]
        if self._pool is None or self._pool_workers < workers - 1:
            self.close()
            self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers - 1, thread_name_prefix="mpc")
            self._pool_workers = workers - 1
        results: list = [None] * len(items)
        next_index = itertools.count()  # next() on it is atomic under the GIL

        def work(in_pool: bool) -> None:
            self._thread_local.in_pool = in_pool
            try:
                for i in iter(next_index.__next__, None):
                    if i >= len(items):
                        return
                    results[i] = fn(items[i])
            finally:
                self._thread_local.in_pool = False

        futures = [self._pool.submit(work, True) for _ in range(workers - 1)]
        work(False)
        for future in futures:
            future.result()
        return results

    def close(self) -> None:
        """Shut down the threads and worker processes of solve_batch and parallel_map, if any."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            self._pool_workers = 0
        if self._processes is not None:
            for worker in self._processes:
                worker.close()
            self._processes = None
        with self._count_lock:
            guards, self._guards = self._guards, []
        for guard in guards:
            guard.close()

    def __getstate__(self) -> dict:
        raise TypeError("MPC objects are not picklable (they hold CasADi solvers and threads)")

    # ---- sensitivities ---------------------------------------------------------------------

    def transcription(self, kind: str) -> "_Transcription":
        """The NLP of problem `kind` ("V" or "Q"): symbols w, g, f, P, index maps, bounds."""
        return self._problems[kind]

    def lagrangian_gradient(self, sol: Solution) -> np.ndarray:
        """∇_P L at the solution, (nx + nu + n_theta + n_p + (N+1)·n_p_stage,), laid out as
        P = [s, a, θ, p, p_stage (stage-major)].

        Its parts are ∂V/∂s (or ∂Q/∂s), ∂Q/∂a (zero for a V-solution), ∇θV (or ∇θQ) and the
        derivative w.r.t. p. Zeros for a failed solve.
        """
        if not sol.success:
            return np.zeros(sol.P.size)
        prob = self._problems[sol.kind]
        return prob.lagrangian_gradient_values(sol.w, sol.lam_g, sol.P)[0].ravel()

    def value_gradient(self, sol: Solution) -> np.ndarray:
        """∇θV (V-solution) or ∇θQ (Q-solution): ∇θ of the Lagrangian at the solution, (n_theta,).

        Returns zeros for a failed solve.
        """
        return self.lagrangian_gradient(sol)[self._problems[sol.kind].theta_in_P]

    def value_state_gradient(self, sol: Solution) -> np.ndarray:
        """∂V/∂s or ∂Q/∂s, (nx,): the negated multiplier of x_0 = s. Zeros if the solve failed."""
        return self.lagrangian_gradient(sol)[:self.nx]

    def value_action_gradient(self, sol: Solution) -> np.ndarray:
        """∂Q/∂a, (nu,), for a Q-solution (the negated multiplier of u_0 = a); zeros for V."""
        return self.lagrangian_gradient(sol)[self.nx:self.nx + self.nu]

    def active_set(self, sol: Solution) -> ActiveSet:
        """The active set of `sol` and the point its sensitivities use (cached on the solution).

        A bound of u or σ, or an inequality h - σ ≤ 0, is active when its multiplier exceeds
        max(distance to the bound, active_set_tol); all other multipliers are set to zero
        (IPOPT leaves ~1e-10 on inactive ones). Stage-0 rows on fixed quantities only
        (h_0(x_0) with x_0 = s) and their slacks are constants for the sensitivities.

        At a loose solver tolerance an interior-point solution leaves a constraint near its
        bound with multiplier·distance ≈ μ, and the rule can pick the wrong side. When some
        multiplier and distance lie within AMBIGUITY_RATIO of each other, the solution is
        polished: a Newton step on the KKT conditions of the guessed active set, then the
        guess is corrected (primal-dual active-set iterations) until the point is primal
        feasible with multipliers of the right sign (tolerance POLISH_TOL). A constraint
        that is weakly active after polishing (multiplier and distance both ≤ POLISH_TOL)
        counts as inactive: the derivative is then the one-sided one for perturbations that
        move the solution off that bound.
        """
        if sol._kkt is not None:
            return sol._kkt
        prob = self._problems[sol.kind]
        g_val = sol.g if sol.g is not None else prob.constraint_values(sol.w, sol.P)[0].ravel()
        lower, upper, rows_lower, rows_upper, ambiguous = _classify(
            prob, sol.w, sol.lam_x, g_val, sol.lam_g, self.active_set_tol)
        fixed_active = np.zeros(prob.ng, bool)
        fixed_active[prob.fixed_rows] = (rows_lower | rows_upper)[prob.fixed_rows]
        kkt = self._active_set_point(prob, sol, lower, upper, rows_lower, rows_upper, fixed_active)
        if ambiguous:
            polished = self._polish(prob, sol, lower, upper, rows_lower, rows_upper, fixed_active)
            if polished is None:  # re-solve tightly (IPOPT, warm) and polish from there
                refined = self._solve_nlp(sol.kind, "ipopt", sol.P, sol, tol=REFINE_TOL)
                if refined.success:
                    classes = _classify(prob, refined.w, refined.lam_x, refined.g, refined.lam_g, self.active_set_tol)
                    polished = self._polish(prob, refined, *classes[:4], fixed_active)
            if polished is None:
                kkt.degenerate = True  # no consistent active set found: best effort at the rule's guess
            else:
                kkt = polished
        sol._kkt = kkt
        return kkt

    def _active_set_point(self, prob: "_Transcription", sol: Solution, lower: np.ndarray, upper: np.ndarray,
                          rows_lower: np.ndarray, rows_upper: np.ndarray, fixed_active: np.ndarray,
                          w: np.ndarray | None = None, lam_g: np.ndarray | None = None) -> ActiveSet:
        """The ActiveSet of given bound/row classifications at (w, lam_g) (default: the solution's)."""
        w = sol.w if w is None else w
        lam_g = sol.lam_g if lam_g is None else lam_g
        free = ~(lower | upper)
        free[prob.fixed_slacks] = False
        keep_rows = prob.is_equality | rows_lower | rows_upper
        keep_rows[prob.fixed_rows] = False
        lam_clean = np.where(keep_rows | fixed_active, lam_g, 0.0)
        return ActiveSet(free=free, keep_rows=keep_rows, w=w, lam_g=lam_clean)

    def _polish(self, prob: "_Transcription", sol: Solution, lower: np.ndarray, upper: np.ndarray,
                rows_lower: np.ndarray, rows_upper: np.ndarray, fixed_active: np.ndarray) -> ActiveSet | None:
        """Newton steps on the KKT conditions of a guessed active set, correcting the guess until
        the new point is consistent (see active_set). None if no consistent set was found."""
        stages = self._problems[sol.kind].stage_kkt(self.jit)
        lower, upper, rows_lower, rows_upper = lower.copy(), upper.copy(), rows_lower.copy(), rows_upper.copy()
        fixed_var = np.zeros(prob.nw, bool)
        fixed_var[prob.fixed_slacks] = True
        fixed_row = np.zeros(prob.ng, bool)
        fixed_row[prob.fixed_rows] = True
        ineq = ~prob.is_equality & ~fixed_row
        for _ in range(POLISH_MAX_ITER):
            guess = self._active_set_point(prob, sol, lower, upper, rows_lower, rows_upper, fixed_active)
            w = np.where(lower & ~fixed_var, prob.lbw, np.where(upper & ~fixed_var, prob.ubw, sol.w))
            lam_g = guess.lam_g
            g_val = prob.constraint_values(w, sol.P)[0].ravel()
            target = np.where(rows_upper, prob.ubg, prob.lbg)
            residual = np.concatenate([
                prob.stationarity_values(w, lam_g, sol.P)[0].ravel() * guess.free,
                np.where(guess.keep_rows, g_val - target, 0.0)])
            K, lu, regularized = stages.point_factorization(w, lam_g, sol.P, guess.mask)
            step, _ = _refined_solve(K, lu, -residual, regularized)
            w_new, lam_new = w + step[:prob.nw], lam_g + step[prob.nw:]
            g_new = prob.constraint_values(w_new, sol.P)[0].ravel()
            lam_x = -prob.stationarity_values(w_new, lam_new, sol.P)[0].ravel() * ~guess.free
            tol = POLISH_TOL
            free = guess.free & ~fixed_var
            leave_bound = (lower & (lam_x > tol)) | (upper & (lam_x < -tol))  # wrong-sign bound multiplier
            hit_lower, hit_upper = free & (w_new < prob.lbw - tol), free & (w_new > prob.ubw + tol)
            drop_row = ineq & ((rows_upper & (lam_new < -tol)) | (rows_lower & (lam_new > tol)))
            rows_free = ineq & ~rows_lower & ~rows_upper
            add_upper, add_lower = rows_free & (g_new > prob.ubg + tol), rows_free & (g_new < prob.lbg - tol)
            if not (leave_bound.any() or hit_lower.any() or hit_upper.any() or drop_row.any()
                    or add_upper.any() or add_lower.any()):
                # weakly active after polishing: counts as inactive (see active_set)
                weak_bound = ((lower & (w_new - prob.lbw <= tol)) | (upper & (prob.ubw - w_new <= tol))) \
                    & (np.abs(lam_x) <= tol) & ~fixed_var
                weak_row = ineq & (rows_lower | rows_upper) & (np.abs(lam_new) <= tol)
                lower, upper = lower & ~weak_bound, upper & ~weak_bound
                rows_lower, rows_upper = rows_lower & ~weak_row, rows_upper & ~weak_row
                out = self._active_set_point(prob, sol, lower, upper, rows_lower, rows_upper, fixed_active,
                                             w=w_new, lam_g=lam_new)
                out.polished = True
                return out
            lower, upper = (lower & ~leave_bound) | hit_lower, (upper & ~leave_bound) | hit_upper
            rows_lower = (rows_lower & ~drop_row) | add_lower
            rows_upper = (rows_upper & ~drop_row) | add_upper
        return None

    def _full_factorization(self, sol: Solution) -> ActiveSet:
        """Factorize the full masked KKT matrix of `sol` (stage-wise assembly) once; a singular
        matrix is regularized (and the solution marked degenerate)."""
        kkt = self.active_set(sol)
        if kkt.full_lu is None:
            stages = self._problems[sol.kind].stage_kkt(self.jit)
            kkt.matrix, kkt.full_lu, kkt.regularized = stages.point_factorization(kkt.w, kkt.lam_g, sol.P, kkt.mask)
        return kkt

    def _policy_sensitivity(self, sol: Solution, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((Vᵀ∂π/∂θ)ᵀ (n_theta, m), (Vᵀ∂π/∂s)ᵀ (nx, m)) for V (nu, m), from one adjoint solve
        y = K⁻¹ E V: the Riccati recursion (compiled when self.jit), else the LU of the full
        masked matrix (banded, or sparse and regularized if singular; `_StageKKT.factorization`),
        a singular or ill-conditioned one counted as degenerate.
        Zeros for failed solves, Q-solutions (u0 = a is fixed) and u0 at active bounds."""
        m = V.shape[1]
        zeros = (np.zeros((self.n_theta, m)), np.zeros((self.nx, m)))
        if not sol.success or sol.kind == "Q":
            return zeros
        prob = self._problems[sol.kind]
        kkt = self.active_set(sol)
        rows = prob.idx_u[0]
        sel = kkt.free[rows]
        if not np.any(sel):
            return zeros
        stages = prob.stage_kkt(self.jit)
        result = None
        kkt.riccati_singular = kkt.riccati_singular or stages.singular_stage_block(kkt.keep_rows, kkt.free)
        if not kkt.riccati_singular:  # Riccati, unless a stage block is singular
            fn = stages.compiled_sensitivity(m)
            g_theta, g_s = fn(kkt.w, kkt.lam_g, sol.P, kkt.mask[stages.maskable], V)
            if np.all(np.isfinite(g_theta)) and np.all(np.isfinite(g_s)):
                result = g_theta, g_s
            else:
                kkt.riccati_singular = True
        if result is None:  # a singular stage block: the LU of the full matrix
            kkt = self._full_factorization(sol)
            rhs = np.zeros((stages.n, m))
            rhs[rows[sel]] = V[sel]
            y, ill = _refined_solve(kkt.matrix, kkt.full_lu, rhs, kkt.regularized)
            kkt.degenerate = kkt.degenerate or ill
            g_theta = -stages.theta_adjoint(kkt.w, kkt.lam_g, sol.P, y)
            result = g_theta, y[prob.nw + prob.idx_s]
        if kkt.degenerate and not kkt.counted:
            with self._count_lock:
                self.degenerate_gradients += 1
            kkt.counted = True
        return result

    def policy_jacobian(self, sol: Solution) -> np.ndarray:
        """∂π/∂θ = ∂u0*/∂θ, (nu, n_theta), by the implicit function theorem on the KKT system
        at the active set of `active_set` (polished when ambiguous).

        nu adjoint solves with one factorization (K is symmetric), then one Jacobian-times-
        vector product of the KKT residual w.r.t. θ per input. An input component at an
        active bound has a zero row. At weakly active constraints the solution map has a
        kink and the result is a one-sided derivative (see `active_set`). A failed solve or
        a Q-solution (u0 = a is fixed) give zeros; a singular or ill-conditioned KKT matrix
        gives a regularized solve, counted in `degenerate_gradients` and `sol.degenerate`.
        """
        return self._policy_sensitivity(sol, np.eye(self.nu))[0].T

    def policy_state_jacobian(self, sol: Solution) -> np.ndarray:
        """∂π/∂s = ∂u0*/∂s, (nu, nx), by the same adjoint solves as `policy_jacobian`."""
        return self._policy_sensitivity(sol, np.eye(self.nu))[1].T

    def policy_vjp(self, sol: Solution, v: Any) -> np.ndarray:
        """vᵀ ∂π/∂θ, (n_theta,), with one adjoint solve and no Jacobian. v: (nu,).

        Same conventions as `policy_jacobian` (zeros for failed solves).
        """
        return self.policy_vjps(sol, v)[0]

    def policy_vjps(self, sol: Solution, v: Any) -> tuple[np.ndarray, np.ndarray]:
        """(vᵀ ∂π/∂θ (n_theta,), vᵀ ∂π/∂s (nx,)) from one adjoint solve. v: (nu,)."""
        v = self._parse_vector(v, self.nu, "v")
        g_theta, g_s = self._policy_sensitivity(sol, v.reshape(-1, 1))
        return g_theta.ravel(), g_s.ravel()

    def policy_vjps_batch(self, sols: Sequence[Solution], V: Any, workers: int = 1,
                          backend: str = AUTO_BACKEND) -> tuple[np.ndarray, np.ndarray]:
        """`policy_vjps` of each solution: (vᵢᵀ∂π/∂θ (B, n_theta), vᵢᵀ∂π/∂s (B, nx)) for V (B, nu).

        workers > 1 with backend "processes" spreads them over worker processes as
        `solve_batch` does; each solution then gets the active set its worker found (so
        `sol.degenerate` and `degenerate_gradients` count as if computed here). Threads do not
        pay here (the many small numpy and CasADi calls of a VJP contend for the GIL: 2 threads
        were 1.5x slower than one), so backend "threads" computes them in this thread, as does
        "processes" once a worker process failed or where the platform cannot fork; "auto" (default)
        decides as `solve_batch` does.
        """
        self._check_backend(backend)
        sols = list(sols)
        if backend == AUTO_BACKEND:
            backend = choose_backend(self.solver, workers, len(sols))
        V = np.asarray(V, dtype=float)
        if V.shape != (len(sols), self.nu):
            raise ValueError(f"V has shape {V.shape}, expected ({len(sols)}, {self.nu})")
        if backend == "threads" or not self._processes_usable():
            workers = 1
        results = self._process_map("_policy_vjps_with_active_set", list(zip(sols, V)), workers)
        for sol, (_, _, kkt) in zip(sols, results):
            if kkt is not None and sol._kkt is not kkt:  # computed in a worker process
                seen = sol._kkt is not None and sol._kkt.counted
                if kkt.degenerate and not seen:
                    with self._count_lock:
                        self.degenerate_gradients += 1
                kkt.counted = kkt.degenerate
                sol._kkt = kkt
        G_theta = np.array([r[0] for r in results]).reshape(len(sols), self.n_theta)
        G_s = np.array([r[1] for r in results]).reshape(len(sols), self.nx)
        return G_theta, G_s

    def _policy_vjps_with_active_set(self, sol: Solution, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, ActiveSet | None]:
        """policy_vjps and the active set it used (portable: it may travel back from a worker)."""
        g_theta, g_s = self.policy_vjps(sol, v)
        if sol._kkt is None:
            return g_theta, g_s, None
        if os.getpid() != self._owner_pid:
            return g_theta, g_s, sol._kkt.portable()
        return g_theta, g_s, sol._kkt


# --------------------------------------------------------------------------------------
# The torch layer
# --------------------------------------------------------------------------------------


def choose_backend(solver: str, workers: int, batch: int) -> str:
    """The parallel backend of a batch with backend "auto": worker processes for batches of at least
    PROCESS_AUTO_MIN_BATCH sqp_hpipm_direct solves (its SQP loop and the KKT solves hold the GIL),
    threads otherwise (CasADi's solvers release the GIL; small batches do not repay the round trips)."""
    if workers > 1 and batch >= PROCESS_AUTO_MIN_BATCH and solver == "sqp_hpipm_direct" and FORK_AVAILABLE:
        return "processes"
    return "threads"


class MPCLayer(torch.nn.Module):
    """The MPC as a torch module (float64). `layer.theta` is an nn.Parameter (n_theta,).

        a = layer(obs)                (B, nx) -> (B, nu); backward via policy_vjps (θ and obs)
        q = layer.q_value(obs, act)   (B,);  backward via ∇θQ, ∂Q/∂s, ∂Q/∂a
        v = layer.value(obs)          (B,);  backward via ∇θV, ∂V/∂s

    Each call takes optional `theta` (a tensor (n_theta,) to use instead of layer.theta, e.g.
    a transformed or target parameter; gradients flow into it), `warm_starts` (list of
    Solutions), `p` and `p_stage` (as in MPC.solve_batch). After a call, `last_solutions` holds the Solutions and `n_failed`
    counts the failed solves: their actions are clipped fallbacks, their values 0, and
    their gradients zero. After a policy backward, `n_degenerate` counts the gradients
    whose KKT system was singular or ill-conditioned (regularized best effort, see
    MPC.active_set). `workers` > 1 spreads the batch solves over threads (backend "threads"),
    or the solves and the policy VJPs over this process and worker processes forked from it
    (backend "processes"; see MPC.solve_batch and PARALLEL_BACKENDS for which pays when);
    backend "auto" (default) lets `choose_backend` pick per batch.
    """

    def __init__(self, mpc: MPC, workers: int = 1, backend: str = AUTO_BACKEND) -> None:
        super().__init__()
        MPC._check_backend(backend)
        self.mpc, self.workers, self.backend = mpc, workers, backend
        self.theta = torch.nn.Parameter(torch.as_tensor(mpc.theta, dtype=torch.float64))
        self.last_solutions: list[Solution] = []
        self.n_failed = 0
        self.n_degenerate = 0  # degenerate policy gradients (singular/ill-conditioned KKT) in the last backward
        self.last_solve_time = 0.0
        self.last_sensitivity_time = 0.0

    def _solve(self, obs: torch.Tensor, theta: torch.Tensor, act: torch.Tensor | None, warm_starts,
               params: tuple) -> list[Solution]:
        p, p_stage = params
        S = obs.detach().cpu().numpy().astype(float)
        A = None if act is None else act.detach().cpu().numpy().astype(float)
        t0 = time.perf_counter()
        sols = self.mpc.solve_batch(S, theta=theta.detach().cpu().numpy(), actions=A, p=p, p_stage=p_stage,
                                    warm_starts=warm_starts, workers=self.workers, backend=self.backend)
        self.last_solve_time = time.perf_counter() - t0
        self.last_solutions = sols
        self.n_failed = sum(not s.success for s in sols)
        return sols

    @staticmethod
    def _batch(x: torch.Tensor) -> tuple[torch.Tensor, bool]:
        x = torch.as_tensor(x, dtype=torch.float64)
        return (x.unsqueeze(0), True) if x.ndim == 1 else (x, False)

    def forward(self, obs: torch.Tensor, theta: torch.Tensor | None = None, warm_starts=None, p=None,
                p_stage=None) -> torch.Tensor:
        obs, single = self._batch(obs)
        a = _PolicyFunction.apply(self.theta if theta is None else theta, obs, self, warm_starts, (p, p_stage))
        return a[0] if single else a

    def q_value(self, obs: torch.Tensor, act: torch.Tensor, theta: torch.Tensor | None = None,
                warm_starts=None, p=None, p_stage=None) -> torch.Tensor:
        obs, single = self._batch(obs)
        act, _ = self._batch(act)
        q = _ValueFunction.apply(self.theta if theta is None else theta, obs, act, self, warm_starts, (p, p_stage))
        return q[0] if single else q

    def value(self, obs: torch.Tensor, theta: torch.Tensor | None = None, warm_starts=None, p=None,
              p_stage=None) -> torch.Tensor:
        obs, single = self._batch(obs)
        v = _ValueFunction.apply(self.theta if theta is None else theta, obs, None, self, warm_starts, (p, p_stage))
        return v[0] if single else v


# --------------------------------------------------------------------------------------
# Internals: symbols, the NLP transcription and the stage-wise KKT system
# --------------------------------------------------------------------------------------


class _WorkerProcess:
    """A process forked from this one that runs methods of its copy of an MPC on lists of items
    over a pipe (MPC._process_map): requests are answered one at a time, in order, and several
    may be outstanding (`pending`). It ignores Ctrl-C (the parent handles it) and ends with the
    parent (daemon) or on `close`.

    Requests are written to the pipe by a helper thread: a pipe holds 64 kB, so writing the
    Solutions of a chunk waits for the worker to read them, and the caller can meanwhile work on
    its own chunk (the write releases the GIL)."""

    POLL_S = 0.05  # how often `result` checks MPC.interrupt() and that the process is alive while it waits

    def __init__(self, mpc_id: int) -> None:
        context = multiprocessing.get_context("fork")
        self.conn, child_end = context.Pipe()
        self.process = context.Process(target=_worker_loop, args=(child_end, mpc_id), daemon=True,
                                       name="mpc-worker")
        self.process.start()
        child_end.close()
        self.pending = 0  # requests sent whose results have not been read
        self.items_sent = 0  # items of all requests so far
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._send_error: BaseException | None = None
        self._sender = threading.Thread(target=self._send_loop, name="mpc-worker-send", daemon=True)
        self._sender.start()

    def _send_loop(self) -> None:
        while (payload := self._outbox.get()) is not None:
            try:
                self.conn.send_bytes(payload)
            except BaseException as err:  # the worker is gone: reported by result()
                self._send_error = err

    def submit(self, method: str, items: list[tuple]) -> None:
        self._outbox.put(pickle.dumps((method, items), protocol=pickle.HIGHEST_PROTOCOL))
        self.pending += 1
        self.items_sent += len(items)

    def ready(self) -> bool:
        """Whether the oldest pending result can be read without waiting."""
        return self.pending > 0 and self.conn.poll(0)

    def result(self, interrupt: threading.Event | None = None) -> list:
        """The oldest pending request's results (waits for them; raises _GuardInterrupted once
        `interrupt` is set)."""
        self.pending -= 1
        while not self.conn.poll(self.POLL_S):
            if interrupt is not None and interrupt.is_set():
                raise _GuardInterrupted()
            if self._send_error is not None:
                raise RuntimeError(f"worker process {self.process.pid} did not take a request: {self._send_error!r}")
            if not self.process.is_alive():
                raise RuntimeError(f"worker process {self.process.pid} died (exit code {self.process.exitcode})")
        ok, value = self.conn.recv()  # EOFError if it died while sending
        if not ok:
            raise RuntimeError(f"worker process {self.process.pid} raised: {value}")
        return value

    def close(self) -> None:
        self._outbox.put(pickle.dumps(None))
        self._outbox.put(None)
        self._sender.join(timeout=5.0)
        self.process.join(timeout=5.0)
        if self.process.is_alive():
            self.process.terminate()
        self.conn.close()


def _worker_loop(conn: Any, mpc_id: int) -> None:
    """The body of a _WorkerProcess: receive (method, items), send back (True, results) or
    (False, the error), until None or the parent's end closes."""
    import gc
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    gc.freeze()  # the objects inherited from the parent: the collector leaves them alone (and unwritten)
    mpc = _FORKED_MPCS[mpc_id]
    while True:
        try:
            request = pickle.loads(conn.recv_bytes())
        except EOFError:
            return
        if request is None:
            return
        method, items = request
        try:
            reply = (True, [getattr(mpc, method)(*item) for item in items])
        except Exception as err:
            reply = (False, repr(err))
        conn.send(reply)


class _GuardTimeout(Exception):
    """A guarded solver call reached its deadline (the guard process was killed)."""


class _GuardInterrupted(Exception):
    """A guarded solver call was ended by MPC.interrupt() (the guard process was killed)."""


class _GuardProcess:
    """A process forked from the calling thread that makes that thread's solver calls of the
    GUARDED_SOLVERS one at a time, so that a call that overruns its deadline can be ended: the
    process is killed, and the thread's next call forks a new one (MPC._guard_process).

    The fork copies this MPC with the thread's solvers as they are (`keys`: their keys), so a
    request carries only the solver's key and its inputs, and a reply its outputs and statistics.
    A call costs ~0.9 ms more than the same solve in this process (cstr: 9.3 ms, about 10 %;
    measured: 0.25 ms from the request to the solve's start in the guard, 0.4 ms from its end to
    the reply read here, ~0.1 ms of both pickling; the rest is the processes' wake-ups on these
    VMs, which busy polling here did not shorten). The process ignores
    SIGINT and SIGTERM (the parent handles them) and dies with the parent (PR_SET_PDEATHSIG)."""

    POLL_S = 0.05  # how often a waiting call checks MPC.interrupt() [s]

    def __init__(self, mpc: "MPC", keys: set) -> None:
        self.conn, child_end = multiprocessing.Pipe()
        self.keys, self.owner, self.exitcode = keys, os.getpid(), None
        with _BUILD_LOCK:  # fork while no thread is building a CasADi Function
            # os.fork, not multiprocessing.Process: a worker process of solve_batch (a daemon) may not
            # start Processes, and it needs guards of its own
            self.pid = os.fork()
        if self.pid == 0:  # the guard process
            code = 1
            try:
                self.conn.close()
                _guard_loop(child_end, mpc)
                code = 0
            finally:
                os._exit(code)
        child_end.close()

    def is_alive(self) -> bool:
        if self.exitcode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.exitcode = os.waitstatus_to_exitcode(status)
        return self.exitcode is None

    def usable(self, key: tuple) -> bool:
        return os.getpid() == self.owner and key in self.keys and self.is_alive()

    def call(self, key: tuple, inputs: dict, deadline: float, interrupt: threading.Event) -> tuple[dict, dict]:
        """The solver's (outputs, stats) for `inputs`; raises _GuardTimeout once time.perf_counter()
        passes `deadline`, _GuardInterrupted once `interrupt` is set, RuntimeError if it failed."""
        self.conn.send_bytes(pickle.dumps((key, inputs), protocol=pickle.HIGHEST_PROTOCOL))
        while not self.conn.poll(min(self.POLL_S, max(deadline - time.perf_counter(), 0.0))):
            if interrupt.is_set():
                self.close()
                raise _GuardInterrupted()
            if time.perf_counter() >= deadline:
                self.close()
                raise _GuardTimeout()
            if not self.is_alive():
                raise RuntimeError(f"the solver's guard process died (exit code {self.exitcode})")
        try:
            ok, value = pickle.loads(self.conn.recv_bytes())
        except EOFError:
            raise RuntimeError("the solver's guard process died") from None
        if not ok:
            raise RuntimeError(value)
        return value

    def close(self) -> None:
        """End the process at once (it may be in the middle of a call that never ends)."""
        if os.getpid() == self.owner and self.is_alive():
            os.kill(self.pid, signal.SIGKILL)
            self.exitcode = os.waitstatus_to_exitcode(os.waitpid(self.pid, 0)[1])
        self.conn.close()


def _guard_loop(conn: Any, mpc: "MPC") -> None:
    """The body of a _GuardProcess: receive (solver key, inputs), send back (True, (outputs,
    stats)) or (False, the error message), until the parent's end closes."""
    import gc
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:  # Linux: die with the parent, even when it is killed
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    gc.freeze()
    solvers = mpc._thread_local.solvers
    while True:
        try:
            key, inputs = pickle.loads(conn.recv_bytes())
        except EOFError:
            return
        try:
            res, stats = solvers[key](**inputs)
            reply = (True, (res, {k: v for k, v in stats.items() if isinstance(v, (bool, int, float, str))}))
        except Exception as err:  # noqa: BLE001 (a solver plugin's exception goes back to the caller)
            reply = (False, f"{type(err).__name__}: {str(err).splitlines()[-1][:200] if str(err) else ''}")
        conn.send_bytes(pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL))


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


class _Transcription:
    """Multiple-shooting NLP of one problem kind, variables and constraints in stage order.

    Stage k < N has variables [x_k, u_k, σ_k] and constraints [gap_k, (x_0 - s), (u_0 - a), h_k - σ_k];
    stage N has [x_N, σ_N] and [h^f - σ_N]. This is the order fatrop needs.
    """

    def __init__(self, ocp: ParametricOCP, with_action: bool) -> None:
        nx, nu, nh, nhf, N = ocp.nx, ocp.nu, ocp.nh, ocp.nhf, ocp.N
        s, a = ca.SX.sym("s", nx), ca.SX.sym("a", nu)
        p_stage = ca.SX.sym("p_stage", ocp.n_p_stage, N + 1)  # column k: stage k's values
        self.P = ca.vertcat(s, a, ocp.theta_flat, ocp.p_flat, ca.vec(p_stage))
        stage_fn = ca.Function("stage", [ocp.x, ocp.u, ocp.theta_flat, ocp.p_local],
                               [ocp.dynamics, ocp.stage_cost, ocp.h])
        term_fn = ca.Function("terminal", [ocp.x, ocp.theta_flat, ocp.p_local], [ocp.terminal_cost, ocp.h_terminal])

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
            f_k, l_k, h_k = stage_fn(xs[k], us[k], th, ca.vertcat(pp, p_stage[:, k]))
            self.idx_gap.append(add_con(xs[k + 1] - f_k, np.zeros(nx), np.zeros(nx)))
            ng_gap = ng
            if k == 0:
                self.idx_s = add_con(xs[0] - s, np.zeros(nx), np.zeros(nx))
                if with_action:
                    self.idx_a = add_con(us[0] - a, np.zeros(nu), np.zeros(nu))
            self.idx_h.append(add_con(h_k - sig[k], np.full(nh, -np.inf), np.zeros(nh)))
            stage_nx.append(nx), stage_nu.append(nu + nh), stage_ng.append(ng - ng_gap)
            objective += ocp.gamma**k * (l_k + ocp.slack_penalty(sig[k]))
        self.idx_x.append(add_var(xs[N], np.full(nx, -np.inf), np.full(nx, np.inf)))
        self.idx_sigN = add_var(sigN, np.zeros(nhf), np.full(nhf, np.inf))
        vf, hf = term_fn(xs[N], th, ca.vertcat(pp, p_stage[:, N]))
        ng_before = ng
        self.idx_hN = add_con(hf - sigN, np.full(nhf, -np.inf), np.zeros(nhf))
        stage_nx.append(nx), stage_nu.append(nhf), stage_ng.append(ng - ng_before)
        objective += ocp.gamma**N * (vf + ocp.slack_penalty(sigN, terminal=True))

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
        self.lam_g_sym = lam_g
        self.lagrangian_gradient = ca.Function(
            "lagrangian_gradient_P", [self.w, lam_g, self.P], [ca.gradient(lagrangian, self.P)])
        self.stationarity = ca.Function(  # ∇_w L without the bound multipliers
            "lagrangian_gradient_w", [self.w, lam_g, self.P], [ca.gradient(lagrangian, self.w)])
        self.constraints = ca.Function("constraints", [self.w, self.P], [self.g, self.f])
        # the same three on numpy buffers (no argument conversion; ~5x faster for linear_system at N = 40)
        self.lagrangian_gradient_values = _BufferedFunction(self.lagrangian_gradient)
        self.stationarity_values = _BufferedFunction(self.stationarity)
        self.constraint_values = _BufferedFunction(self.constraints)
        self.theta_in_P = slice(nx + nu, nx + nu + ocp.theta_flat.numel())
        self.p_in_P = slice(self.theta_in_P.stop, self.theta_in_P.stop + ocp.p_flat.numel())
        self.p_stage_in_P = slice(self.p_in_P.stop, self.P.numel())  # stage-major: [p_stage_0; ...; p_stage_N]
        self.ocp = ocp
        self._stage_kkt: dict[Any, _StageKKT] = {}

        # Stage-0 rows h_0(x_0, u_0) - σ_0 ≤ 0 that act on fixed quantities only (x_0 = s, and
        # u_0 = a in the Q-problem): with their slacks they are constants for the sensitivities,
        # and keeping them next to x_0 = s would make the KKT matrix singular.
        depends_on_u = np.zeros(nh, bool)
        if nh and not with_action:
            depends_on_u[np.unique(np.asarray(ca.jacobian(ocp.h, ocp.u).sparsity().get_triplet()[0], int))] = True
        self.fixed_rows = np.asarray(self.idx_h[0][~depends_on_u], int) if N else np.zeros(0, int)
        self.fixed_slacks = np.asarray(self.idx_sig[0][~depends_on_u], int) if N else np.zeros(0, int)

    def stage_kkt(self, jit: bool = False) -> "_StageKKT":
        """The per-stage KKT assembly of this transcription (built on first use)."""
        if jit not in self._stage_kkt:
            with _BUILD_LOCK:
                if jit not in self._stage_kkt:
                    self._stage_kkt[jit] = _StageKKT(self.ocp, self, jit)
        return self._stage_kkt[jit]


class _FunctionBuffer:
    """A Function evaluated on numpy arrays allocated once (CasADi's Function.buffer): `inputs[i]`
    and `outputs[i]` hold the nonzeros (column-major); `()` evaluates in place. The one wrapper
    of Function.buffer: _SolverBuffer, _BufferedFunction and _StructuredSQP use it."""

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self._buffer, self._evaluate = fn.buffer()
        self.inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outputs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, a in enumerate(self.inputs):
            self._buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(a))

    def __call__(self) -> None:
        self._evaluate()
        if self._buffer.ret() != 0:
            raise RuntimeError(f"{self.fn.name()} failed (return code {self._buffer.ret()})")

    def stats(self) -> dict:
        """The statistics in the buffer's memory (timers and call counters summed over calls)."""
        return self._buffer.stats()


class _SolverBuffer:
    """An nlpsol evaluated on numpy arrays allocated once (Function.buffer): a keyword call
    converts its eight inputs and five outputs between numpy and CasADi, ~0.2 ms per solve
    for chain_mass (n_mass=3, N=10), a fifth of a warm solve. One instance per thread (an
    nlpsol keeps per-call state); `stats()` are the last call's (the buffer's memory sums its
    timers and call counters over calls: they are differenced).

    f(**inputs) -> ({output name: new array}, stats); inputs not given are zero (lam_x0, lam_g0).
    """

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self._buffer = _FunctionBuffer(fn)
        self._in = {fn.name_in(i): a for i, a in enumerate(self._buffer.inputs)}
        self._out = {fn.name_out(i): a for i, a in enumerate(self._buffer.outputs)}
        self._raw: dict = {}  # the buffer memory's statistics after the last call and before it
        self._raw_before: dict = {}

    def __call__(self, **inputs: np.ndarray) -> tuple[dict[str, np.ndarray], dict]:
        unknown = set(inputs) - set(self._in)
        if unknown:
            raise ValueError(f"{self.fn.name()}: unknown inputs {sorted(unknown)}")
        for name, buf in self._in.items():
            buf[:] = inputs[name] if name in inputs else 0.0
        self._buffer()
        self._raw_before, self._raw = self._raw, self._buffer.stats()
        return {name: out.copy() for name, out in self._out.items()}, self._raw  # iter_count etc.: this call's

    def stats(self) -> dict:
        """The last call's statistics, timers and call counters included."""
        return {key: value - self._raw_before.get(key, 0) if key.startswith(("t_wall_", "t_proc_", "n_call_"))
                else value for key, value in self._raw.items()}


class _StructuredSQP:
    """Exact-Hessian SQP whose QPs HPIPM solves by its Riccati-based interior point method,
    called directly (hpipm_qp) instead of through CasADi's conic interface.

    Against CasADi's sqpmethod + 'hpipm' plugin (solver "sqp_hpipm"): that interface puts a box
    on every variable (±1e8 for an infinite bound) and builds HPIPM's workspace on every call.
    Here the QP has boxes only where the NLP has finite bounds (x_0 = s and, in the Q-problem,
    u_0 = a are no HPIPM variables at all: their known steps move into stage 0's data), every
    workspace is allocated once, the QP data are scattered from the compiled
    stage-wise Jacobian and Hessian (`_StageKKT.jac_fg_function`, `hessian_function`) by
    precomputed index maps, and the HPIPM build can be chosen (hpipm_qp: CasADi's generic one
    or an AVX2 one, 2.4-3.2x faster per iteration). The loop runs in Python and holds the GIL
    between its calls: slower than sqp_hpipm for small stages and in threads (README, "Forward
    solves against acados"). No Hessian regularization: an indefinite Hessian makes HPIPM fail
    and the MPC falls back to IPOPT.

    Stage k of the QP: HPIPM state x_k (none at k = 0), HPIPM input [u_k; σ_k]; the steps
    d = w⁺ - w are the unknowns. Iteration (as CasADi's sqpmethod): stop when the primal infeasibility and the
    Lagrangian gradient (with the bound multipliers) are ≤ tol; else solve the QP at (w, λ),
    take a step α·d with an ℓ1-merit Armijo backtracking line search, λ ← λ + α(λ_QP − λ).

    Called like `_SolverBuffer`: f(x0=, lam_x0=, lam_g0=, p=, lbx=, ubx=, lbg=, ubg=) ->
    ({"x", "f", "g", "lam_x", "lam_g"}, stats); stats: return_status, success, iter_count,
    qp_iterations (HPIPM's, all QPs), t_wall_{total,jac_fg,hess,qp,hpipm} (s; qp: assembling and
    solving the QPs, hpipm: HPIPM's part of it). One instance per thread.
    """

    MAX_LINE_SEARCH = 3  # backtracking steps (CasADi sqpmethod's max_iter_ls)
    ARMIJO = 1e-4  # sufficient-decrease constant of the line search
    BACKTRACK = 0.8  # step reduction per backtracking step (0.5 after a non-finite trial point)
    MIN_STEP = 1e-8  # smallest step fraction tried

    def __init__(self, prob: "_Transcription", stages: "_StageKKT", tol: float, max_iter: int, qp_tol: float,
                 qp_mode: str, qp_mu0: float | None = None, library_dir: str | None = None,
                 ric_alg: int | None = None, time_limit: float | None = None,
                 interrupt: threading.Event | None = None) -> None:
        if prob.idx_sigN.size or prob.idx_hN.size:
            raise ValueError("solver 'sqp_hpipm_direct' does not support terminal constraints (h_terminal)")
        self.tol, self.max_iter = tol, max_iter
        self.time_limit, self.interrupt = time_limit, interrupt  # checked before each SQP iteration
        self.nw, self.ng = prob.nw, prob.ng
        self.jac_fg = _FunctionBuffer(stages.jac_fg_function())
        self.hess = _FunctionBuffer(stages.hessian_function(upper=False))
        self.hess.inputs[2][:] = 1.0  # lam_f
        N, nx = prob.idx_x.shape[0] - 1, prob.idx_x.shape[1]
        # x_0 (= s) and, in the Q-problem, u_0 (= a) are not HPIPM variables (nx_0 = 0): their
        # step δ = (s, a) - (x_0, u_0) is known, so it moves into b_0, r_0 and the bounds of stage
        # 0's rows, and the multipliers of x_0 = s and u_0 = a come from the QP's stationarity in
        # them. As boxes with equal bounds they cost HPIPM many more iterations: on linear_system's
        # cold QPs 35.5 instead of 18.3 per V-solve (mu0 1: 17.0 instead of 16.2) and 100, HPIPM's
        # limit, instead of 18 per Q-solve; on hvac's closed-loop V-solves 59 instead of 22.
        fixed = np.concatenate([prob.idx_x[0], np.asarray(prob.idx_u[0])[:np.asarray(prob.idx_a).size]]).astype(int)
        is_fixed = np.zeros(prob.nw, bool)
        is_fixed[fixed] = True
        x_idx = [np.zeros(0, int)] + [prob.idx_x[k] for k in range(1, N + 1)]
        u_idx = [np.concatenate([prob.idx_u[k], prob.idx_sig[k]]).astype(int) for k in range(N)] + [np.zeros(0, int)]
        u_idx[0] = u_idx[0][~is_fixed[u_idx[0]]]
        boxed = np.isfinite(prob.lbw) | np.isfinite(prob.ubw)  # boxes: every finite variable bound
        idxbx = tuple(tuple(np.flatnonzero(boxed[x_idx[k]]).tolist()) for k in range(N + 1))
        idxbu = tuple(tuple(np.flatnonzero(boxed[u_idx[k]]).tolist()) for k in range(N + 1))
        dims = hpipm_qp.OcpQpDims(nx=(0,) + (nx,) * N, nu=tuple(len(u) for u in u_idx), idxbx=idxbx, idxbu=idxbu,
                         ng=tuple(len(r) for r in prob.idx_h) + (0,))
        self.qp = hpipm_qp.OcpQp(dims, mode=qp_mode, tol=qp_tol, mu0=qp_mu0, library_dir=library_dir,
                                 tol_comp=min(qp_tol, HPIPM_TOL_COMP), ric_alg=ric_alg)
        off = self.qp.offsets
        self.w_of_x = np.concatenate(x_idx)  # HPIPM's x buffer (all stages) -> w
        self.w_of_u = np.concatenate(u_idx)
        # HPIPM's bound order per stage: [boxed u; boxed x]
        self.w_of_box = np.concatenate([np.concatenate([u_idx[k][list(idxbu[k])], x_idx[k][list(idxbx[k])]])
                                        for k in range(N + 1)]).astype(int)
        self.box_is_u = np.concatenate([np.r_[np.ones(len(idxbu[k]), bool), np.zeros(len(idxbx[k]), bool)]
                                        for k in range(N + 1)])
        self.g_of_lg = np.concatenate([prob.idx_h[k] for k in range(N)]).astype(int)
        self.g_of_b = np.concatenate([prob.idx_gap[k] for k in range(N)]).astype(int)

        # stage and position of each variable in HPIPM's blocks
        stage_of, in_x, pos = np.full(prob.nw, -1), np.zeros(prob.nw, bool), np.zeros(prob.nw, int)
        for k in range(N + 1):
            stage_of[prob.idx_x[k]], in_x[prob.idx_x[k]], pos[prob.idx_x[k]] = k, True, np.arange(nx)
            stage_of[u_idx[k]], pos[u_idx[k]] = k, np.arange(len(u_idx[k]))
        stage_of[fixed] = 0
        pos[fixed] = np.arange(fixed.size)  # the fixed variables: position in δ
        nu = np.array(dims.nu)
        row_stage, row_pos, row_kind = np.full(prob.ng, -1), np.zeros(prob.ng, int), np.zeros(prob.ng, int)
        for k in range(N):  # kind 1: dynamics gap (x_{k+1} - f_k), 2: general row; 0: fixing row
            row_stage[prob.idx_gap[k]], row_pos[prob.idx_gap[k]], row_kind[prob.idx_gap[k]] = k, np.arange(nx), 1
            nh = len(prob.idx_h[k])
            row_stage[prob.idx_h[k]], row_pos[prob.idx_h[k]], row_kind[prob.idx_h[k]] = k, np.arange(nh), 2
        ng_k = np.array(dims.ng)

        jac_sp = self.jac_fg.fn.sparsity_out(3)
        ji, jj = (np.asarray(a, int) for a in jac_sp.get_triplet())
        k_row, k_col = row_stage[ji], stage_of[jj]
        self._scatter = []  # (data field, destination, source nonzero, sign) per block

        def add(field: str, dest: np.ndarray, src: np.ndarray, sign: float, source: str) -> None:
            self._scatter.append((field, dest.astype(int), src.astype(int), sign, source))

        free = ~is_fixed
        gap = (row_kind[ji] == 1) & (k_col == k_row) & free[jj]  # entries of x_{k+1} (identity) are left out
        sel = np.flatnonzero(gap & in_x[jj])
        add("A", off["A"][k_row[sel]] + row_pos[ji[sel]] + pos[jj[sel]] * nx, sel, -1.0, "jac")
        sel = np.flatnonzero(gap & ~in_x[jj])
        add("B", off["B"][k_row[sel]] + row_pos[ji[sel]] + pos[jj[sel]] * nx, sel, -1.0, "jac")
        ident = np.flatnonzero((row_kind[ji] == 1) & (k_col == k_row + 1))
        if ident.size != N * nx or not np.all(in_x[jj[ident]]):
            raise AssertionError("the dynamics rows must be x_{k+1} - f_k(x_k, u_k)")
        general = row_kind[ji] == 2
        if np.any(general & (k_col != k_row)):
            raise AssertionError("a general constraint couples two stages")
        general &= free[jj]
        sel = np.flatnonzero(general & in_x[jj])
        add("C", off["C"][k_row[sel]] + row_pos[ji[sel]] + pos[jj[sel]] * ng_k[k_row[sel]], sel, 1.0, "jac")
        sel = np.flatnonzero(general & ~in_x[jj])
        add("D", off["D"][k_row[sel]] + row_pos[ji[sel]] + pos[jj[sel]] * ng_k[k_row[sel]], sel, 1.0, "jac")

        hess_sp = self.hess.fn.sparsity_out(0)
        hi, hj = (np.asarray(a, int) for a in hess_sp.get_triplet())
        if np.any(stage_of[hi] != stage_of[hj]):
            raise AssertionError("the Hessian of the Lagrangian couples two stages")
        k = stage_of[hi]
        both_free = free[hi] & free[hj]
        sel = np.flatnonzero(in_x[hi] & in_x[hj] & both_free)
        add("Q", off["Q"][k[sel]] + pos[hi[sel]] + pos[hj[sel]] * nx, sel, 1.0, "hess")
        sel = np.flatnonzero(~in_x[hi] & ~in_x[hj] & both_free)
        add("R", off["R"][k[sel]] + pos[hi[sel]] + pos[hj[sel]] * nu[k[sel]], sel, 1.0, "hess")
        sel = np.flatnonzero(~in_x[hi] & in_x[hj] & both_free)  # S_k: rows u, columns x (the mirror entries are implied)
        add("S", off["S"][k[sel]] + pos[hi[sel]] + pos[hj[sel]] * nu[k[sel]], sel, 1.0, "hess")
        # the fixed variables' step δ in stage 0 (b_0 -= J_F δ, bounds of stage 0's rows -= J_F δ,
        # r_0 += H_u0,F δ), as (source nonzero, position in δ, destination) triplets
        self._fixed = fixed
        self._fixed_rows = np.concatenate([prob.idx_s, prob.idx_a]).astype(int)  # x_0 - s, u_0 - a: in fixed's order
        sel = np.flatnonzero(is_fixed[jj] & (row_kind[ji] == 1))
        self._fixed_b = (sel, pos[jj[sel]], row_pos[ji[sel]])
        sel = np.flatnonzero(is_fixed[jj] & (row_kind[ji] == 2))
        self._fixed_g = (sel, pos[jj[sel]], row_pos[ji[sel]])
        sel = np.flatnonzero(is_fixed[hj] & free[hi])  # stage 0 has no HPIPM states: u_0's rest and σ_0
        self._fixed_r = (sel, pos[hj[sel]], pos[hi[sel]])
        if np.any(k_row[self._fixed_b[0]] != 0) or np.any(k_row[self._fixed_g[0]] != 0):
            raise AssertionError("x_0 or u_0 enters a row of another stage")
        self._nx1, self._nu0, self._ng0 = nx if N else 0, int(nu[0]), int(ng_k[0])
        # their rows' multipliers: -(H d + ∇f + Jᵀλ) in them, over the other rows (the fixing rows are unit)
        sel = np.flatnonzero(is_fixed[hi])
        self._fixed_hd = (sel, pos[hi[sel]], hj[sel])
        sel = np.flatnonzero(is_fixed[jj] & (row_kind[ji] != 0))
        self._fixed_jl = (sel, pos[jj[sel]], ji[sel])
        self._jac_ij = ji, jj  # Jᵀλ = bincount(jj, J·λ[ji]) (J's nonzeros in CasADi's order)
        # masks of the infinite sides of the boxes and general rows
        qp_masks = {}
        lower_inf, upper_inf = np.isinf(prob.lbw[self.w_of_box]), np.isinf(prob.ubw[self.w_of_box])
        is_u = self.box_is_u
        qp_masks["lbu_mask"], qp_masks["ubu_mask"] = (~lower_inf[is_u]).astype(float), (~upper_inf[is_u]).astype(float)
        qp_masks["lbx_mask"], qp_masks["ubx_mask"] = (~lower_inf[~is_u]).astype(float), (~upper_inf[~is_u]).astype(float)
        qp_masks["lg_mask"] = np.isfinite(prob.lbg[self.g_of_lg]).astype(float)
        qp_masks["ug_mask"] = np.isfinite(prob.ubg[self.g_of_lg]).astype(float)
        self.qp.set_masks(**qp_masks)
        self.n_box_u = int(is_u.sum())
        # a QP at fixed (θ, p) (`_StageKKT.blocks_constant`): the Hessian and Jacobian blocks in
        # `self.qp.data` stay valid while `stages.blocks_key(p)` does not change
        self._blocks_key_of = stages.blocks_key if stages.blocks_constant else None
        self._blocks_key: bytes | None = None  # the key of the blocks now in self.qp.data
        self._stats: dict = {}

    def __call__(self, x0: np.ndarray, p: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, lbg: np.ndarray,
                 ubg: np.ndarray, lam_x0: np.ndarray | None = None,
                 lam_g0: np.ndarray | None = None) -> tuple[dict[str, np.ndarray], dict]:
        t_start = time.perf_counter()
        t_jac = t_hess = t_qp = t_hpipm = 0.0
        qp, data, sol = self.qp, self.qp.data, self.qp.sol
        w = np.array(x0, float)
        lam_g = np.zeros(self.ng) if lam_g0 is None else np.array(lam_g0, float)
        lam_x = np.zeros(self.nw) if lam_x0 is None else np.array(lam_x0, float)
        jf, hs = self.jac_fg, self.hess
        jf.inputs[1][:] = p
        hs.inputs[1][:] = p
        f_out, grad, g, jac = jf.outputs

        def evaluate(point: np.ndarray) -> bool:
            nonlocal t_jac
            t = time.perf_counter()
            jf.inputs[0][:] = point
            jf()
            t_jac += time.perf_counter() - t
            return bool(np.isfinite(f_out[0]) and np.isfinite(g).all())

        def infeasibility(point: np.ndarray) -> np.ndarray:
            """Violations of the constraint rows and of the variable bounds."""
            return np.concatenate([np.maximum(lbg - g, 0.0) + np.maximum(g - ubg, 0.0),
                                   np.maximum(lbx - point, 0.0) + np.maximum(point - ubx, 0.0)])

        lb_box, ub_box = lbx[self.w_of_box], ubx[self.w_of_box]
        inf_lb, inf_ub = ~np.isfinite(lb_box), ~np.isfinite(ub_box)
        lg_row, ug_row = lbg[self.g_of_lg], ubg[self.g_of_lg]
        inf_lg, inf_ug = ~np.isfinite(lg_row), ~np.isfinite(ug_row)
        is_u = self.box_is_u
        status, success, iterations, qp_iterations, sigma = "unknown", False, 0, 0, 0.0
        deadline = np.inf if self.time_limit is None else t_start + self.time_limit
        if not evaluate(w):
            status = NONFINITE_STATUS
        else:
            viol = infeasibility(w)
        blocks_key = None if self._blocks_key_of is None else self._blocks_key_of(p)
        hess = hs.outputs[0]
        ji, jj = self._jac_ij
        while status == "unknown":
            if viol.max() <= self.tol and np.abs(grad + np.bincount(jj, jac * lam_g[ji], self.nw) + lam_x).max() <= self.tol:
                status, success = "Solve_Succeeded", True
                break
            if iterations == self.max_iter:
                status = "Maximum_Iterations_Exceeded"
                break
            if time.perf_counter() > deadline:
                status = TIMEOUT_STATUS
                break
            if self.interrupt is not None and self.interrupt.is_set():
                status = INTERRUPTED_STATUS
                break
            t = time.perf_counter()
            if blocks_key is None or blocks_key != self._blocks_key:
                hs.inputs[0][:] = w
                hs.inputs[3][:] = lam_g
                hs()
                t_hess += time.perf_counter() - t
                t = time.perf_counter()
                values = {"jac": jac, "hess": hess}
                for field, dest, src, sign, source in self._scatter:
                    data[field][dest] = sign * values[source][src]
                self._blocks_key = blocks_key
            n_b, n_x, n_u = self.g_of_b.size, self.w_of_x.size, self.w_of_u.size
            data["b"][:n_b] = -g[self.g_of_b]
            data["q"][:n_x] = grad[self.w_of_x]
            data["r"][:n_u] = grad[self.w_of_u]
            w_box = w[self.w_of_box]
            lb, ub = np.where(inf_lb, 0.0, lb_box - w_box), np.where(inf_ub, 0.0, ub_box - w_box)
            data["lbu"][:self.n_box_u], data["ubu"][:self.n_box_u] = lb[is_u], ub[is_u]
            data["lbx"][:lb.size - self.n_box_u], data["ubx"][:lb.size - self.n_box_u] = lb[~is_u], ub[~is_u]
            g_rows = g[self.g_of_lg]
            data["lg"][:g_rows.size] = np.where(inf_lg, 0.0, lg_row - g_rows)
            data["ug"][:g_rows.size] = np.where(inf_ug, 0.0, ug_row - g_rows)
            delta = -g[self._fixed_rows]  # the step of x_0 and u_0 (rows x_0 - s, u_0 - a)
            src, col, dest = self._fixed_b
            data["b"][:self._nx1] -= np.bincount(dest, jac[src] * delta[col], self._nx1)
            src, col, dest = self._fixed_g
            j_delta = np.bincount(dest, jac[src] * delta[col], self._ng0)
            data["lg"][:self._ng0] -= j_delta
            data["ug"][:self._ng0] -= j_delta
            src, col, dest = self._fixed_r
            data["r"][:self._nu0] += np.bincount(dest, hess[src] * delta[col], self._nu0)
            t_call = time.perf_counter()
            qp_status, qp_iter = qp.solve()
            t_hpipm += time.perf_counter() - t_call
            t_qp += time.perf_counter() - t
            iterations += 1
            qp_iterations += qp_iter
            step = np.empty(self.nw)
            step[self._fixed] = delta
            step[self.w_of_x] = sol["x"][:n_x]
            step[self.w_of_u] = sol["u"][:n_u]
            lam_box = sol["lam_ub"][:lb.size] - sol["lam_lb"][:lb.size]
            lam_g_qp = np.zeros(self.ng)
            lam_g_qp[self.g_of_b] = -sol["pi"][:n_b]
            lam_g_qp[self.g_of_lg] = sol["lam_ug"][:g_rows.size] - sol["lam_lg"][:g_rows.size]
            src, row, col = self._fixed_hd
            src_j, row_j, lam_row = self._fixed_jl
            n_fixed = self._fixed.size
            lam_g_qp[self._fixed_rows] = -(grad[self._fixed] + np.bincount(row, hess[src] * step[col], n_fixed)
                                           + np.bincount(row_j, jac[src_j] * lam_g_qp[lam_row], n_fixed))
            lam_x_qp = np.zeros(self.nw)
            lam_x_qp[self.w_of_box] = lam_box
            if qp_status == 3 or not (np.isfinite(step).all() and np.isfinite(lam_box).all()):
                status = f"QP_failed_{hpipm_qp.HPIPM_STATUS.get(qp_status, qp_status)}"
                break
            # ℓ1-merit backtracking line search
            sigma = max(sigma, 1.01 * max(np.abs(lam_g_qp).max(), np.abs(lam_x_qp).max()))  # ng, nw > 0
            phi0 = f_out[0] + sigma * viol.sum()
            slope = grad @ step - sigma * viol.sum()
            alpha = 1.0
            trial = 0
            while True:  # Armijo trials; a trial point where f or g is not finite does not count
                trial_w = w + alpha * step
                finite = evaluate(trial_w)
                trial_viol = infeasibility(trial_w) if finite else None
                if finite and f_out[0] + sigma * trial_viol.sum() <= phi0 + self.ARMIJO * alpha * slope:
                    break
                trial += finite
                if trial >= self.MAX_LINE_SEARCH and finite or alpha < self.MIN_STEP:
                    break
                alpha *= self.BACKTRACK if finite else 0.5
            if not finite:
                status = "Non_finite_step"
                break
            w, viol = trial_w, trial_viol  # f, ∇f, g and the Jacobian are already those at trial_w
            lam_g += alpha * (lam_g_qp - lam_g)
            lam_x += alpha * (lam_x_qp - lam_x)
        total = time.perf_counter() - t_start
        self._stats = {"return_status": status, "success": success, "iter_count": iterations,
                       "qp_iterations": qp_iterations, "t_wall_total": total, "t_wall_jac_fg": t_jac,
                       "t_wall_hess": t_hess, "t_wall_qp": t_qp, "t_wall_hpipm": t_hpipm}
        return {"x": w, "f": f_out.copy(), "g": g.copy(), "lam_x": lam_x, "lam_g": lam_g}, self._stats

    def stats(self) -> dict:
        """The last call's statistics."""
        return dict(self._stats)


class _BufferedFunction:
    """A Function with dense inputs and outputs, evaluated on numpy arrays allocated once
    (CasADi's Function.buffer). A plain call converts every input number to CasADi (~0.1 µs
    each) and sets up the work vectors anew; for the policy-sensitivity pipeline of chain_mass
    (n_mass=5, N=40) that was ~0.4 of its 1.2 ms. Each thread gets its own buffers.

    f(*args) -> tuple of outputs, each a new (rows, columns) array; inputs of any layout with
    the right number of entries (column-major, as CasADi).
    """

    def __init__(self, fn: ca.Function) -> None:
        if not all(fn.sparsity_in(i).is_dense() for i in range(fn.n_in())) or \
                not all(fn.sparsity_out(i).is_dense() for i in range(fn.n_out())):
            raise ValueError(f"{fn.name()}: _BufferedFunction needs dense inputs and outputs")
        self.fn = fn
        self._out_shapes = [fn.size_out(i) for i in range(fn.n_out())]
        self._local = threading.local()

    def _buffer(self) -> _FunctionBuffer:
        """The calling thread's buffer, allocated on its first call."""
        if not hasattr(self._local, "buffer"):
            with _BUILD_LOCK:
                self._local.buffer = _FunctionBuffer(self.fn)
        return self._local.buffer

    def __call__(self, *args: Any) -> tuple[np.ndarray, ...]:
        buffer = self._buffer()
        for buf, a in zip(buffer.inputs, args, strict=True):
            buf[:] = np.asarray(a, float).ravel(order="F")
        buffer()
        return tuple(out.reshape(shape, order="F").copy() for out, shape in zip(buffer.outputs, self._out_shapes))


def _mirror_upper(m: ca.SX) -> ca.SX:
    """The symmetric matrix with m's upper triangle (m square). The lower-triangle entries of
    m are never evaluated: a Function evaluates only the expressions its outputs use."""
    return ca.triu(m) + ca.triu(m, False).T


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
    row and column, a dropped inequality row a −identity one. Its solution equals that of
    the textbook reduced system (free variables, kept rows), whose masked unknowns are zero.
    The θ-derivative of the KKT residual is never formed: vᵀ(∂KKT/∂θ) is one adjoint
    evaluation per stage (Jacobian-times-vector).
    """

    def __init__(self, ocp: ParametricOCP, prob: _Transcription, jit: bool) -> None:
        nx, nu, nh, nhf, N = ocp.nx, ocp.nu, ocp.nh, ocp.nhf, ocp.N
        th, pp = ocp.theta_flat, ocp.p_local  # pp: [p; p_stage_k] of the stage
        sig, sigN = ca.SX.sym("sigma", nh), ca.SX.sym("sigma_N", nhf)
        lam, lamN = ca.SX.sym("lam", nx + nh), ca.SX.sym("lam_N", nhf)
        c = ca.SX.sym("discount")
        z, zN = ca.vertcat(ocp.x, ocp.u, sig), ca.vertcat(ocp.x, sigN)
        cons = ca.vertcat(-ocp.dynamics, ocp.h - sig)  # gap_k = x_{k+1} - f: its z-dependent part
        consN = ocp.h_terminal - sigN
        lag = c * (ocp.stage_cost + ocp.slack_penalty(sig)) + ca.dot(lam, cons)
        lagN = c * (ocp.terminal_cost + ocp.slack_penalty(sigN, terminal=True)) + ca.dot(lamN, consN)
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
        stage_adj = _stage_function("stage_adj", [z, lam, th, pp, c, dz, dlam], [ca.densify(adj)], jit)
        terminal_adj = _stage_function("terminal_adj", [zN, lamN, th, pp, c, dzN, dlamN], [ca.densify(adjN)], jit)
        self.stage_map = stage.map(N)
        self._stage_map_values, self._terminal_values = _BufferedFunction(self.stage_map), _BufferedFunction(terminal)
        # A QP at fixed (θ, p) (dynamics and h affine in z, costs quadratic): the blocks depend on
        # neither the point nor the multipliers, and `blocks` keeps the last few by (θ, p)
        self.blocks_constant = not (ca.depends_on(ca.vertcat(_nonzeros(H), _nonzeros(J)), ca.vertcat(z, lam))
                                    or ca.depends_on(ca.vertcat(_nonzeros(HN), _nonzeros(JN)), ca.vertcat(zN, lamN)))
        self._blocks_cache: dict[bytes, tuple[np.ndarray, ...]] = {}
        self._factorization_cache: dict[bytes, tuple] = {}
        # objective term, its gradient, constraint values and Jacobian of a stage (for jac_fg_function)
        obj = c * (ocp.stage_cost + ocp.slack_penalty(sig))
        objN = c * (ocp.terminal_cost + ocp.slack_penalty(sigN, terminal=True))
        self.stage_fg_map = _stage_function("stage_fg", [z, th, pp, c],
                                            [obj, ca.gradient(obj, z), cons, _nonzeros(J)], jit).map(N)
        self.terminal_fg = _stage_function("terminal_fg", [zN, th, pp, c],
                                           [objN, ca.gradient(objN, zN), consN, _nonzeros(JN)], jit)
        self.cost_offset = ca.Function("cost_offset", [th, ocp.p_flat], [ocp.cost_offset])
        self.stage_adj, self._adjoint_maps = stage_adj, {}  # theta_adjoint's Functions, by m
        self.terminal, self.terminal_adj = terminal, terminal_adj
        self.discount = (ocp.gamma ** np.arange(N)).reshape(1, N)
        self.discountN = ocp.gamma**N
        self.theta_in_P, self.p_in_P, self.p_stage_in_P = prob.theta_in_P, prob.p_in_P, prob.p_stage_in_P
        self.n_p_stage = ocp.n_p_stage
        self._n_P = prob.P.numel()

        nw, ng = prob.nw, prob.ng
        self.nw, self.n = nw, nw + ng
        # Stage-wise index maps: columns are stages.
        self.var_idx = np.concatenate([prob.idx_x[:N], prob.idx_u, prob.idx_sig], axis=1).T  # (nz, N)
        self.con_idx = np.concatenate([prob.idx_gap, prob.idx_h], axis=1).T  # (nx + nh, N)
        self.varN_idx = np.concatenate([prob.idx_x[N], prob.idx_sigN])
        self.conN_idx = np.asarray(prob.idx_hN)
        # Unknowns [w, λ] whose mask can be 0 (u_k, σ_k; h_k rows; σ_N; h_N rows), the input
        # layout of compiled_sensitivity: states have no bounds and gaps are equalities.
        if not (np.all(np.isinf(prob.lbw[prob.idx_x])) and np.all(np.isinf(prob.ubw[prob.idx_x]))
                and np.all(prob.is_equality[prob.idx_gap])):
            raise AssertionError("the Riccati steps assume unbounded states and equality gaps")
        self.maskable = np.concatenate([self.var_idx[nx:].ravel(order="F"), nw + self.con_idx[nx:].ravel(order="F"),
                                        self.varN_idx[nx:], nw + self.conN_idx])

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
        self.idx_a, self.idx_gap, self.idx_h, self.ng = np.asarray(prob.idx_a, int), prob.idx_gap, prob.idx_h, ng
        self.J_ij, self.JN_ij = (tuple(np.asarray(a, int) for a in m.sparsity().get_triplet()) for m in (J, JN))
        ji, jj = self.J_ij
        h_on_u = np.zeros(nh, bool)
        h_on_u[ji[(ji >= nx) & (jj >= nx) & (jj < nx + nu)] - nx] = True
        # the h rows that depend on no input, and their slacks, at every stage (see singular_stage_block)
        self._pure_h_rows = np.asarray(prob.idx_h, int).reshape(N, nh)[:, ~h_on_u].ravel()
        self._pure_h_slacks = np.asarray(prob.idx_sig, int).reshape(N, nh)[:, ~h_on_u].ravel()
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
        self._band_structure(prob, N)

    def _band_structure(self, prob: _Transcription, N: int) -> None:
        """The stage order of the unknowns (stage k: x_k, [x_0 - s], u_k, [u_0 - a], σ_k, h_k rows,
        gap_k rows; then x_N, σ_N, h_N rows), the half-widths (kl, ku) of the whole K in that order
        (which decide `banded`), and the stage-order positions of K's entries (not of its diagonal's mask terms)."""
        nw = self.nw
        order = [np.asarray(prob.idx_x[0]), nw + self.idx_s, np.asarray(prob.idx_u[0]), nw + self.idx_a]
        order += [np.asarray(prob.idx_sig[0]), nw + np.asarray(prob.idx_h[0]), nw + np.asarray(prob.idx_gap[0])]
        for k in range(1, N):
            order += [np.asarray(prob.idx_x[k]), np.asarray(prob.idx_u[k]), np.asarray(prob.idx_sig[k]),
                      nw + np.asarray(prob.idx_h[k]), nw + np.asarray(prob.idx_gap[k])]
        order += [np.asarray(prob.idx_x[N]), np.asarray(prob.idx_sigN), nw + np.asarray(prob.idx_hN)]
        order = np.concatenate(order).astype(int)
        if not np.array_equal(np.sort(order), np.arange(self.n)):
            raise AssertionError("the stage order must hold every unknown once")
        position = np.empty(self.n, int)
        position[order] = np.arange(self.n)
        diag = np.arange(self.n)
        rows = position[np.concatenate([self.entry_rows, diag])]
        cols = position[np.concatenate([self.entry_cols, diag])]
        kl, ku = int(np.max(rows - cols)), int(np.max(cols - rows))
        self.band_order, self.band_half_widths = order, (kl, ku)
        # K's entries (not the diagonal's mask terms, which are 0 between kept unknowns) in the stage order
        n_entries = self.entry_rows.size
        self._band_rows, self._band_cols = rows[:n_entries], cols[:n_entries]
        self.banded = max(kl, ku) <= BAND_MAX_HALF_WIDTH

    def factorization(self, blocks: tuple[np.ndarray, ...], mask: np.ndarray) -> tuple[sp.csc_matrix | None, Any, bool]:
        """(K or None, LU, regularized) of the masked KKT matrix of `blocks` (see `matrix`): the
        banded LU of its kept unknowns in the stage order when the band is narrow and the matrix
        not singular (K is then not assembled: None), else SuperLU of K (`_factorize`). Solve
        with `_refined_solve`. The masked unknowns are left out of the banded LU (a fixed slack
        or a dropped row only has its ±1 on the diagonal): on 64 cold linear_system states (N = 40)
        ~207 of the 524 unknowns were kept, at half-widths 5-6 instead of 14."""
        if self.banded:
            kept = mask[self.band_order] > 0.0
            position = np.cumsum(kept) - 1  # in the kept unknowns' stage order
            n_kept = int(position[-1]) + 1
            pair = np.flatnonzero(kept[self._band_rows] & kept[self._band_cols])
            rows, cols = position[self._band_rows[pair]], position[self._band_cols[pair]]
            offset = rows - cols
            kl, ku = int(offset.max(initial=0)), -int(offset.min(initial=0))
            values = self._block_values(blocks)[self.entry_src[pair]]  # masks are 1 between kept unknowns
            ab = np.bincount((kl + ku + offset) * n_kept + cols, weights=values,
                             minlength=(2 * kl + ku + 1) * n_kept).reshape(2 * kl + ku + 1, n_kept)
            lu, pivots, info = lapack.dgbtrf(ab, kl, ku, overwrite_ab=1)
            if info == 0:
                masked = self.band_order[~kept]
                return None, _BandedLU(lu, pivots, kl, ku, self.band_order[kept], masked, self.diag_sign[masked]), False
        K = self.matrix(blocks, mask)
        lu, regularized = _factorize(K, self.nw)
        return K, lu, regularized

    def point_factorization(self, w: np.ndarray, lam_g: np.ndarray, P: np.ndarray,
                            mask: np.ndarray) -> tuple[sp.csc_matrix | None, Any, bool]:
        """`factorization` of the blocks at (w, lam_g, P) (read-only: it may be shared). With
        `blocks_constant` K depends on θ, p and the active set only: the last
        FACTORIZATION_CACHE_SIZE are kept by those (256 cold linear_system states had 89 active sets)."""
        if not self.blocks_constant:
            return self.factorization(self.blocks(w, lam_g, P), mask)
        return self._cached("_factorization_cache", FACTORIZATION_CACHE_SIZE, self.blocks_key(P) + mask.tobytes(),
                            lambda: self.factorization(self.blocks(w, lam_g, P), mask))

    def singular_stage_block(self, keep_rows: np.ndarray, free: np.ndarray) -> bool:
        """Whether the Riccati recursion meets a singular stage block at this active set: a kept
        h row that depends on no input, with its slack at its bound, is a zero row of that
        stage's G_k (see `_riccati_steps`). Other singular blocks show as non-finite results."""
        return bool(np.any(keep_rows[self._pure_h_rows] & ~free[self._pure_h_slacks]))

    def hessian_function(self, upper: bool) -> ca.Function:
        """Hessian of the Lagrangian lam_f·f + lam_gᵀg w.r.t. w from the (compiled) stage blocks,
        as nlpsol's `hess_lag` option wants it: (x, p, lam_f, lam_g) -> H (upper triangle if
        `upper`, as IPOPT takes it; else the full symmetric matrix)."""
        nz, N, nw = self.nz, self.var_idx.shape[1], self.nw
        x, p = ca.MX.sym("x", nw), ca.MX.sym("p", self._n_P)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.n - nw)
        th, PL = self._split_P_symbolic(p)
        Z = ca.reshape(x[self.var_idx.ravel(order="F").tolist()], nz, N)
        LAM = ca.reshape(lam_g[self.con_idx.ravel(order="F").tolist()], self.con_idx.shape[0], N)
        Hv, _ = self.stage_map(Z, LAM, th, PL[:, :N], lam_f * ca.DM(self.discount))
        HNv, _ = self.terminal(x[self.varN_idx.tolist()], lam_g[self.conN_idx.tolist()], th, PL[:, N],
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

    def jac_fg_function(self) -> ca.Function:
        """Objective, its gradient, constraints and their Jacobian from the (compiled) stage
        terms, as sqpmethod's `jac_fg` option wants it: (x, p) -> (f, grad_f_x, g, jac_g_x)."""
        nz, N, nw, nx = self.nz, self.var_idx.shape[1], self.nw, self.idx_x.shape[1]
        x, p = ca.MX.sym("x", nw), ca.MX.sym("p", self._n_P)
        th, PL = self._split_P_symbolic(p)
        Z = ca.reshape(x[self.var_idx.ravel(order="F").tolist()], nz, N)
        obj, grad, cons, Jv = self.stage_fg_map(Z, th, PL[:, :N], ca.DM(self.discount))
        objN, gradN, consN, JNv = self.terminal_fg(x[self.varN_idx.tolist()], th, PL[:, N], self.discountN)
        f = self.cost_offset(th, p[self.p_in_P.start:self.p_in_P.stop]) + ca.sum2(obj) + objN
        # every variable belongs to exactly one stage: permute the stacked stage gradients
        var_order = np.concatenate([self.var_idx.ravel(order="F"), self.varN_idx])
        grad_f = ca.vertcat(ca.vec(grad), gradN)[np.argsort(var_order).tolist()]
        s, a = p[:nx], p[nx:nx + self.idx_a.size]
        X_next = ca.reshape(x[self.idx_x[1:].T.ravel(order="F").tolist()], nx, N)
        pieces = [ca.vec(X_next + cons[:nx, :]), ca.vec(cons[nx:, :]), x[self.idx_x[0].tolist()] - s,
                  x[self.idx_u0[:self.idx_a.size].tolist()] - a, consN]
        row_order = np.concatenate([self.idx_gap.ravel(), self.idx_h.ravel(), self.idx_s, self.idx_a, self.conN_idx])
        g = ca.vertcat(*pieces)[np.argsort(row_order).tolist()]
        ji, jj = self.J_ij
        jni, jnj = self.JN_ij
        n_unit = self.idx_gap.size + self.idx_s.size + self.idx_a.size
        rows = np.concatenate([self.con_idx[ji].T.ravel(), self.conN_idx[jni], self.idx_gap.ravel(), self.idx_s,
                               self.idx_a])
        cols = np.concatenate([self.var_idx[jj].T.ravel(), self.varN_idx[jnj], self.idx_x[1:].ravel(), self.idx_x[0],
                               self.idx_u0[:self.idx_a.size]])
        values = ca.vertcat(ca.vec(Jv), JNv, ca.DM.ones(n_unit))
        order = np.lexsort((rows, cols))  # column-major (CCS) order
        sparsity = ca.Sparsity.triplet(self.ng, nw, rows[order].tolist(), cols[order].tolist())
        jac = ca.MX(sparsity, values[order.tolist()])
        return ca.Function("stagewise_jac_fg", [x, p], [f, grad_f, g, jac], ["x", "p"],
                           ["f", "grad_f_x", "g", "jac_g_x"])

    def _riccati_steps(self) -> tuple[ca.Function, ca.Function, ca.Function, ca.Function]:
        """(backward step, terminal step, stage and terminal θ-adjoints) of the Riccati recursion.

        The backward step evaluates the masked stage blocks and eliminates the stage: inputs
        (z_k (nz,), λ_k (nx + nh,), θ, p, c_k, mask_ρ (nz - nx,), mask_h (nh,), P_{k+1} (nx, nx)),
        outputs (P_k (nx, nx), G_k⁻¹F_k (n_ρ, nx), G_k⁻¹ (n_ρ, n_ρ), F_k (n_ρ, nx), [A_k B_k] (nx, nz)),
        n_ρ = nu + 2·nh. Eliminating the stage "controls" ρ_k = (u_k, σ_k, μ_k) (μ_k: multipliers
        of h_k) and the dynamics backwards gives λ_k = -P_k x_k, with G_k = [[H_ρρ + BᵀP_{k+1}B, Dᵀ],
        [D, E]] (E: -1 on dropped rows), F_k = [H_ρx + BᵀP_{k+1}A; C] and P_k = H_xx + AᵀP_{k+1}A -
        F_kᵀG_k⁻¹F_k (the Schur complement). ca.solve factorizes G_k symbolically (QR): a singular
        G_k gives non-finite numbers, which the caller detects.

        The symmetric products (H + [A B]ᵀP[A B] and P_k) are evaluated on their upper triangle
        only and mirrored (`_mirror_upper`): this is most of the step's arithmetic. The masks
        (1 kept, 0 masked, see `matrix`) are those of (u_k, σ_k) and of the h_k rows: the mask of
        x_k and of the gap rows is always 1 (states have no bounds, gaps are equalities). The
        terminal step takes (z_N, λ_N, θ, p, c_N, mask_σN (nhf,), mask_hN (nhf,)) -> (P_N, G_N⁻¹F_N).
        """
        s = self._sym
        nx, nr, nh, nz = self.idx_x.shape[1], self.nr, self.nh, self.nz
        mask_rho, mask_h = ca.SX.sym("mask_rho", nz - nx), ca.SX.sym("mask_h", nh)
        P_next = ca.SX.sym("P_next", nx, nx)
        mz, mc = ca.vertcat(ca.DM.ones(nx), mask_rho), ca.vertcat(ca.DM.ones(nx), mask_h)
        Hm = ca.densify(s["H"]) * (mz @ mz.T) + ca.diag(1 - mz)
        Jm = ca.densify(s["J"]) * (mc @ mz.T)
        AB, C, D = -Jm[:nx, :], Jm[nx:, :nx], Jm[nx:, nx:]
        Hh = _mirror_upper(Hm + AB.T @ (P_next @ AB))
        G = ca.blockcat([[Hh[nx:, nx:], D.T], [D, ca.diag(mask_h - 1)]])
        F = ca.vertcat(Hh[nx:, :nx], C)
        GF, Ginv = ca.solve(G, F), ca.solve(G, ca.SX.eye(nr + nh))
        P = _mirror_upper(Hh[:nx, :nx] - F.T @ GF)
        backward = _stage_function("riccati_backward", [s["z"], s["lam"], s["th"], s["pp"], s["c"], mask_rho, mask_h,
                                                        P_next], [P, GF, Ginv, F, AB], self._jit)
        mask_sigN, mcN = ca.SX.sym("mask_sigma_N", self.nzN - nx), ca.SX.sym("mask_hN", self.nhf)
        mzN = ca.vertcat(ca.DM.ones(nx), mask_sigN)
        HNm = ca.densify(s["HN"]) * (mzN @ mzN.T) + ca.diag(1 - mzN)
        JNm = ca.densify(s["JN"]) * (mcN @ mzN.T)
        GN = ca.blockcat([[HNm[nx:, nx:], JNm[:, nx:].T], [JNm[:, nx:], ca.diag(mcN - 1)]])
        FN = ca.vertcat(HNm[nx:, :nx], JNm[:, :nx])
        GFN = ca.solve(GN, FN) if GN.numel() else ca.SX(0, nx)
        PN = _mirror_upper(HNm[:nx, :nx] - FN.T @ GFN)
        terminal = _stage_function("riccati_terminal", [s["zN"], s["lamN"], s["th"], s["pp"], s["c"], mask_sigN, mcN],
                                   [PN, GFN], self._jit)
        return backward, terminal, self.stage_adj, self.terminal_adj

    def compiled_sensitivity(self, m: int) -> "_BufferedFunction":
        """One Function for the policy VJPs of V-problems: (w, lam_g, P, mask[maskable], V (nu × m))
        -> ((Vᵀ∂u0/∂θ)ᵀ (n_theta × m), (Vᵀ∂u0/∂s)ᵀ (nx × m)), from the adjoint y = K⁻¹ E V by the
        Riccati recursion, then -yᵀ∂F/∂θ (Jacobian-times-vector per stage) and yᵀ∂F/∂s.

        `mask` (n,) is ActiveSet.mask; only its entries that can be 0 are passed (`self.maskable`:
        u, σ and h rows), which also keeps the conversion of the inputs to CasADi short."""
        if m in self._pipelines:
            return self._pipelines[m]
        with _BUILD_LOCK:
            if m not in self._pipelines:
                self._pipelines[m] = self._build_sensitivity(m)
        return self._pipelines[m]

    def _build_sensitivity(self, m: int) -> "_BufferedFunction":
        if "steps" not in self._pipelines:
            self._pipelines["steps"] = self._riccati_steps()
        backward, terminal, adjoint, adjointN = self._pipelines["steps"]
        nx, nr, nh, nz, N, nw = self.idx_x.shape[1], self.nr, self.nh, self.nz, self.var_idx.shape[1], self.nw
        n_rho, nu = nr + nh, self.idx_u0.size
        w, lam_g, P = ca.MX.sym("w", nw), ca.MX.sym("lam_g", self.n - nw), ca.MX.sym("P", self._n_P)
        mask, V = ca.MX.sym("mask", self.maskable.size), ca.MX.sym("V", nu, m)
        th, PL = self._split_P_symbolic(P)
        Z = ca.reshape(w[self.var_idx.ravel(order="F").tolist()], nz, N)
        LAM = ca.reshape(lam_g[self.con_idx.ravel(order="F").tolist()], nx + nh, N)
        n_rho_masks, n_h_masks = (nz - nx) * N, nh * N  # layout of `mask`: see self.maskable
        M_RHO = ca.reshape(mask[:n_rho_masks], nz - nx, N)
        M_H = ca.reshape(mask[n_rho_masks:n_rho_masks + n_h_masks], nh, N)
        mask_sigN, mask_hN = mask[n_rho_masks + n_h_masks:self.maskable.size - self.nhf], mask[self.maskable.size - self.nhf:]
        zN, lamN = w[self.varN_idx.tolist()], lam_g[self.conN_idx.tolist()]
        disc = ca.DM(self.discount)
        PN, GFN = terminal(zN, lamN, th, PL[:, N], self.discountN, mask_sigN, mask_hN)
        # Backward recursion, unrolled (CasADi's mapaccum costs tens of µs per step here).
        P_next, steps = PN, [None] * N
        for k in range(N - 1, -1, -1):
            steps[k] = backward(Z[:, k], LAM[:, k], th, PL[:, k], disc[0, k], M_RHO[:, k], M_H[:, k], P_next)
            P_next = steps[k][0]
        x, P_k, GF_k, Ginv_k = ca.SX.sym("x", nx, m), ca.SX.sym("P", nx, nx), ca.SX.sym("GF", n_rho, nx), \
            ca.SX.sym("Ginv", n_rho, n_rho)
        F_k, AB_k, b_k = ca.SX.sym("F", n_rho, nx), ca.SX.sym("AB", nx, nz), ca.SX.sym("b", n_rho, m)
        rho = Ginv_k @ b_k - GF_k @ x
        first = _stage_function("riccati_first", [F_k, Ginv_k, b_k], [Ginv_k @ b_k, -F_k.T @ (Ginv_k @ b_k)],
                                self._jit)
        rho_prev = ca.SX.sym("rho_prev", n_rho, m)
        x_next = AB_k @ ca.vertcat(x, rho_prev[:nr, :])  # x_k from stage k-1
        step = _stage_function("riccati_forward", [x, rho_prev, AB_k, P_k, GF_k],
                               [x_next, -P_k @ x_next, -GF_k @ x_next], self._jit)
        b0 = ca.vertcat(V * (M_RHO[:nu, 0] @ ca.DM.ones(1, m)), ca.MX(n_rho - nu, m))  # u_0 comes first in ρ_0
        rho0, lam0 = first(steps[0][3], steps[0][2], b0)  # x_0 = 0: the initial state is fixed
        X, LAMs, RHO = [ca.MX(nx, m)], [lam0], [rho0]
        for k in range(1, N):
            x_k, lam_k, rho_k = step(X[-1], RHO[-1], steps[k - 1][4], steps[k][0], steps[k][1])
            X.append(x_k), LAMs.append(lam_k), RHO.append(rho_k)
        xN = steps[N - 1][4] @ ca.vertcat(X[-1], RHO[-1][:nr, :])
        X, RHO = ca.horzcat(*X), ca.horzcat(*RHO)
        LAM_next = ca.horzcat(*LAMs[1:], -PN @ xN)  # multiplier of gap_k is λ_{k+1}
        rhoN = -GFN @ xN
        rep = [k for k in range(N) for _ in range(m)]
        adj = adjoint.map(N * m)(
            Z[:, rep], LAM[:, rep], th, PL[:, rep], disc[:, rep], ca.vertcat(X, RHO[:nr, :]),
            ca.vertcat(LAM_next, RHO[nr:, :]))
        grad = ca.horzcat(*[ca.sum2(adj[:, [k * m + j for k in range(N)]]) for j in range(m)])
        gradN = ca.horzcat(*[adjointN(zN, lamN, th, PL[:, N], self.discountN, ca.vertcat(xN[:, j], rhoN[:self.nzN - nx, j]),
                                      rhoN[self.nzN - nx:, j]) for j in range(m)])
        # -yᵀ∂F/∂θ, and the multiplier of x_0 = s, which is yᵀ∂F/∂s (x_0 - s = 0 is the only row with s)
        fn = ca.Function(f"policy_sensitivity_{m}", [w, lam_g, P, mask, V], [ca.densify(-(grad + gradN)), ca.densify(lam0)])
        return _BufferedFunction(fn)

    def _split_P(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(θ, PL) from P: PL (n_p + n_p_stage, N + 1), column k = [p; p_stage_k] of stage k."""
        N = self.var_idx.shape[1]
        p = P[self.p_in_P]
        p_stage = P[self.p_stage_in_P].reshape(N + 1, self.n_p_stage).T
        return P[self.theta_in_P], np.vstack([np.tile(p[:, None], (1, N + 1)), p_stage])

    def _split_P_symbolic(self, P: ca.MX) -> tuple[ca.MX, ca.MX]:
        """_split_P for a symbolic P (MX)."""
        N = self.var_idx.shape[1]
        p = P[self.p_in_P.start:self.p_in_P.stop]
        p_stage = ca.reshape(P[self.p_stage_in_P.start:self.p_stage_in_P.stop], self.n_p_stage, N + 1)
        return P[self.theta_in_P.start:self.theta_in_P.stop], ca.vertcat(ca.repmat(p, 1, N + 1), p_stage)

    def blocks(self, w: np.ndarray, lam_g: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, ...]:
        """Nonzeros of the stage blocks at (w, lam_g): H (nnz, N), J (nnz, N), terminal H, J
        (read-only: with `blocks_constant` the same arrays are returned for the same θ and p)."""
        if not self.blocks_constant:
            return self._point_blocks(w, lam_g, P)
        return self._cached("_blocks_cache", BLOCKS_CACHE_SIZE, self.blocks_key(P),
                            lambda: self._point_blocks(w, lam_g, P))

    def blocks_key(self, P: np.ndarray) -> bytes:
        """What constant blocks (`blocks_constant`) depend on: θ, p and p_stage, all of P but s and a."""
        return P[self.theta_in_P.start:].tobytes()

    def _cached(self, name: str, size: int, key: bytes, compute):
        """getattr(self, name)[key], computed on a miss and kept among the last `size`. The dict is
        replaced, not updated: threads may read the old one meanwhile (no lock, so that a worker
        process forked while another thread fills a cache cannot inherit it held)."""
        cache = getattr(self, name)
        value = cache.get(key)
        if value is None:
            value = compute()
            setattr(self, name, dict(list(cache.items())[1 - size:] + [(key, value)]))
        return value

    def _point_blocks(self, w: np.ndarray, lam_g: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, ...]:
        th, PL = self._split_P(P)
        N = self.var_idx.shape[1]
        th_stages = np.repeat(th[:, None], N, axis=1)  # the map's buffer takes every stage's copy
        Hv, Jv = self._stage_map_values(w[self.var_idx], lam_g[self.con_idx], th_stages, PL[:, :N], self.discount)
        HNv, JNv = self._terminal_values(w[self.varN_idx], lam_g[self.conN_idx], th, PL[:, N], self.discountN)
        return Hv, Jv, HNv.ravel(), JNv.ravel()

    def matrix(self, blocks: tuple[np.ndarray, ...], mask: np.ndarray) -> sp.csc_matrix:
        """K from `blocks` with mask (n,) = 1 for kept unknowns [free w, kept rows], 0 for masked ones."""
        entries = self._block_values(blocks)[self.entry_src] * mask[self.entry_rows] * mask[self.entry_cols]
        data = np.bincount(self.slot, weights=np.concatenate([entries, self.diag_sign * (1.0 - mask)]),
                           minlength=self.indices.size)
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    @staticmethod
    def _block_values(blocks: tuple[np.ndarray, ...]) -> np.ndarray:
        """The blocks' nonzeros, stage by stage, then a 1 (the constant unit entries): indexed by entry_src."""
        Hv, Jv, HNv, JNv = blocks
        return np.concatenate([Hv.ravel(order="F"), Jv.ravel(order="F"), HNv, JNv, [1.0]])

    def theta_adjoint(self, w: np.ndarray, lam_g: np.ndarray, P: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Yᵀ ∂(KKT residual)/∂θ = Y_wᵀ ∂²L/∂w∂θ + Y_λᵀ ∂g/∂θ for Y (n, m): (n_theta, m), by one
        Function per m (the stage adjoints mapped over the N·m stage-columns, then the terminal
        stage's), evaluated on numpy buffers."""
        m = Y.shape[1]
        if m not in self._adjoint_maps:
            with _BUILD_LOCK:
                if m not in self._adjoint_maps:
                    self._adjoint_maps[m] = self._build_theta_adjoint(m)
        return self._adjoint_maps[m](w, lam_g, P, Y)[0]

    def _build_theta_adjoint(self, m: int) -> "_BufferedFunction":
        nz, N, nw = self.nz, self.var_idx.shape[1], self.nw
        w, lam_g, P, Y = ca.MX.sym("w", nw), ca.MX.sym("lam_g", self.n - nw), ca.MX.sym("P", self._n_P), \
            ca.MX.sym("Y", self.n, m)
        th, PL = self._split_P_symbolic(P)
        var, con = self.var_idx.ravel(order="F").tolist(), self.con_idx.ravel(order="F").tolist()
        n_con = self.con_idx.shape[0]
        Z, LAM = ca.reshape(w[var], nz, N), ca.reshape(lam_g[con], n_con, N)
        Y_w, Y_l = Y[:nw, :], Y[nw:, :]
        columns = [k for _ in range(m) for k in range(N)]  # column j·N + k: stage k of direction j
        DZ = ca.horzcat(*[ca.reshape(Y_w[var, j], nz, N) for j in range(m)])
        DLAM = ca.horzcat(*[ca.reshape(Y_l[con, j], n_con, N) for j in range(m)])
        adj = self.stage_adj.map(N * m)(Z[:, columns], LAM[:, columns], th, PL[:, columns],
                                        ca.DM(self.discount)[:, columns], DZ, DLAM)
        zN, lamN = w[self.varN_idx.tolist()], lam_g[self.conN_idx.tolist()]
        grad = ca.horzcat(*[ca.sum2(adj[:, j * N:(j + 1) * N])
                            + self.terminal_adj(zN, lamN, th, PL[:, N], self.discountN, Y_w[self.varN_idx.tolist(), j],
                                                Y_l[self.conN_idx.tolist(), j]) for j in range(m)])
        return _BufferedFunction(ca.Function(f"theta_adjoint_{m}", [w, lam_g, P, Y], [ca.densify(grad)]))


# --------------------------------------------------------------------------------------
# Internals: compiled per-stage Functions and their disk cache
# --------------------------------------------------------------------------------------


JIT_FLAGS = ["-O1"]  # C compiler flags of the compiled per-stage Functions (-O2: 5x the compile time, no faster)
CACHE_DIR_ENV = "MPC_RL_CACHE_DIR"  # environment variable that overrides the cache folder, see cache_dir()
_COMPILE_STATS = {"compiled": 0, "loaded": 0, "compile_seconds": 0.0}  # this process, see compile_stats()
_COMPILER_ID: dict[str, str] = {}  # compiler path -> its identity in cache keys (path, `--version`)
_NO_COMPILER_WARNED = False  # the "no C compiler" warning is given once per process


def cache_dir() -> str:
    """Folder of the compiled per-stage Functions: $MPC_RL_CACHE_DIR if set, else
    $XDG_CACHE_HOME/mpc-rl, else ~/.cache/mpc-rl. Each entry is a shared library named by a
    hash of its C source, compiler, flags and CasADi version (a changed problem gets a new
    entry, an unchanged one is reused by every process); delete the folder to clear it."""
    path = os.environ.get(CACHE_DIR_ENV)
    if not path:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = os.path.join(base, "mpc-rl")
    return path


def c_compiler() -> str | None:
    """The C compiler of the compiled Functions: $CC, else cc, gcc or clang on PATH; None if none."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        found = shutil.which(name) if name else None
        if found:
            return found
    return None


def compile_stats() -> dict:
    """Compiled Functions of this process: {"compiled": C compilations run, "loaded": taken
    from the disk cache, "compile_seconds": time spent compiling}."""
    return dict(_COMPILE_STATS)


def _resolve_jit(jit: bool | None) -> bool:
    """MPC's jit option as a bool: None compiles if a C compiler exists (else one warning)."""
    if jit is None:
        if c_compiler() is None:
            _warn_no_compiler()
            return False
        return True
    return bool(jit)


def _warn_no_compiler() -> None:
    global _NO_COMPILER_WARNED
    if not _NO_COMPILER_WARNED:
        _NO_COMPILER_WARNED = True
        warnings.warn("mpc_core: no C compiler found ($CC, cc, gcc or clang): the per-stage Functions run in "
                      "CasADi's virtual machine, and sensitivities and solves are several times slower. Install "
                      "a C compiler, or pass MPC(..., jit=False) to silence this warning.", RuntimeWarning,
                      stacklevel=4)


def _cache_entry(fn: ca.Function, compiler: str) -> tuple[str, str]:
    """(path of fn's library in cache_dir(), fn's generated C source)."""
    gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    gen.add(fn)
    source = gen.dump()
    return _library_path(fn.name(), source, compiler), source


def _library_path(name: str, source: str, compiler: str) -> str:
    """The path in cache_dir() of the library `name` compiled from C `source`."""
    if compiler not in _COMPILER_ID:
        try:
            version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60).stdout
        except (OSError, subprocess.SubprocessError):
            version = ""
        _COMPILER_ID[compiler] = os.path.realpath(compiler) + "\n" + (version.splitlines() or [""])[0]
    key = hashlib.sha256("\0".join([source, _COMPILER_ID[compiler], " ".join(JIT_FLAGS), ca.__version__,
                                    platform.machine()]).encode()).hexdigest()[:32]
    return os.path.join(cache_dir(), f"{name}_{key}.so")


def _compiled_function(fn: ca.Function, compiler: str) -> ca.Function:
    """fn as C code compiled to a shared library in cache_dir(), reused by later processes.

    Content-addressed: the key hashes the generated C source, the compiler, JIT_FLAGS and
    the CasADi version. The library is written under a temporary name and renamed, so
    concurrent processes never load a half-written file (at worst both compile it)."""
    name = fn.name()
    path, source = _cache_entry(fn, compiler)
    if os.path.exists(path):
        try:
            loaded = ca.external(name, path)
            _COMPILE_STATS["loaded"] += 1
            return loaded
        except RuntimeError:  # unloadable (e.g. damaged) entry: compile it again
            if os.path.exists(path):
                os.remove(path)
    return ca.external(name, _compiled_library(name, source, compiler))


def _compiled_library(name: str, source: str, compiler: str) -> str:
    """The path of C `source` compiled to a shared library in cache_dir() (compiled if not there yet)."""
    path = _library_path(name, source, compiler)
    if os.path.exists(path):
        return path
    folder = os.path.dirname(path)
    os.makedirs(folder, exist_ok=True)
    t0 = time.perf_counter()
    fd, c_file = tempfile.mkstemp(suffix=".c", prefix="." + os.path.basename(path)[:-3] + "_", dir=folder)
    so_file = c_file[:-2] + ".so"
    try:
        with os.fdopen(fd, "w") as f:
            f.write(source)
        result = subprocess.run([compiler, *JIT_FLAGS, "-fPIC", "-shared", c_file, "-o", so_file, "-lm"],
                                capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"{os.path.basename(compiler)} failed: {result.stderr.strip()[:300]}")
        os.replace(so_file, path)  # atomic: other processes see the whole library or none
    finally:
        for leftover in (c_file, so_file):
            if os.path.exists(leftover):
                os.remove(leftover)
    _COMPILE_STATS["compiled"] += 1
    _COMPILE_STATS["compile_seconds"] += time.perf_counter() - t0
    return path


# The iteration callback that bounds sqp_hpipm's time: a CasADi external Function in C that asks
# sqpmethod to stop (returns 1) once the calling thread's deadline has passed; MPC._solve_nlp sets
# the deadline before each call through `mpc_deadline_set` (ctypes, ~1 us). A Python Callback
# costs ~27 us per SQP iteration (measured), ~5 % of chain_mass's warm solves.
_DEADLINE_SOURCE = r"""
#include <time.h>
typedef long long int casadi_int;
static __thread double deadline = 1e300;
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
void mpc_deadline_set(double seconds) { deadline = now() + seconds; }
static const casadi_int s_x[3] = {NW, 1, 1}, s_g[3] = {NG, 1, 1}, s_p[3] = {NP, 1, 1}, s_1[3] = {1, 1, 1};
int NAME(const double** arg, double** res, casadi_int* iw, double* w, int mem) {
  if (res[0]) res[0][0] = now() > deadline ? 1.0 : 0.0;
  return 0;
}
casadi_int NAME_n_in(void) { return 6; }
casadi_int NAME_n_out(void) { return 1; }
const casadi_int* NAME_sparsity_in(casadi_int i) {
  switch (i) { case 0: case 3: return s_x; case 1: return s_1; case 2: case 4: return s_g; case 5: return s_p; }
  return 0;
}
const casadi_int* NAME_sparsity_out(casadi_int i) { return i == 0 ? s_1 : 0; }
int NAME_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {
  if (sz_arg) *sz_arg = 6; if (sz_res) *sz_res = 1; if (sz_iw) *sz_iw = 0; if (sz_w) *sz_w = 0;
  return 0;
}
"""
_DEADLINE_FUNCTIONS: dict[tuple, tuple] = {}  # (nw, ng, np) -> (Function, its library's mpc_deadline_set)


def _deadline_callback(nw: int, ng: int, n_p: int) -> tuple[ca.Function, Any] | None:
    """(sqpmethod's iteration_callback for a problem of nw variables, ng rows and n_p parameters,
    the function of its library that sets the calling thread's deadline [s from now]), compiled
    and cached like the per-stage Functions; None (sqp_hpipm then ends by its iteration limits
    alone, and an overrun is reported after the call) without a C compiler."""
    key = (nw, ng, n_p)
    if key in _DEADLINE_FUNCTIONS:
        return _DEADLINE_FUNCTIONS[key]
    compiler = c_compiler()
    if compiler is None:
        _warn_no_compiler()
        return None
    name = f"mpc_deadline_{nw}_{ng}_{n_p}"
    source = (_DEADLINE_SOURCE.replace("NAME", name).replace("NW", str(nw)).replace("NG", str(ng))
              .replace("NP", str(n_p)))
    try:
        path = _compiled_library(name, source, compiler)
        fn = ca.external(name, path)
        setter = ctypes.CDLL(path).mpc_deadline_set  # the library CasADi loaded: one deadline per thread
        setter.argtypes, setter.restype = [ctypes.c_double], None
    except Exception as err:  # noqa: BLE001 (compiler error, unwritable cache)
        warnings.warn(f"compiling sqp_hpipm's deadline callback failed ({str(err).splitlines()[0][:200]}); "
                      "its solves end by their iteration limits alone")
        return None
    _DEADLINE_FUNCTIONS[key] = (fn, setter)
    return _DEADLINE_FUNCTIONS[key]


def _stage_function(name: str, inputs: list, outputs: list, jit: bool) -> ca.Function:
    """A per-stage Function; with jit, compiled C code from the disk cache (compiled on first
    use, see cache_dir) when a C compiler exists, else CasADi's VM with one warning per process."""
    fn = ca.Function(name, inputs, outputs, {"cse": True})  # common subexpressions eliminated once
    if not jit:
        return fn
    compiler = c_compiler()
    if compiler is None:
        _warn_no_compiler()
        return fn
    try:
        return _compiled_function(fn, compiler)
    except Exception as err:  # noqa: BLE001  (compiler error, unwritable cache: CasADi's virtual machine)
        warnings.warn(f"compiling {name} failed ({str(err).splitlines()[0][:200]}); using CasADi's VM")
        return fn


# --------------------------------------------------------------------------------------
# Internals: active sets and KKT solves
# --------------------------------------------------------------------------------------


def _classify(prob: "_Transcription", w: np.ndarray, lam_x: np.ndarray, g_val: np.ndarray, lam_g: np.ndarray,
              tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """Active bounds and rows by "multiplier > max(distance, tol)": (at lower, at upper, rows at
    lower, rows at upper, ambiguous), the last True if some multiplier and distance are both
    above tol and within AMBIGUITY_RATIO of each other."""
    ineq = ~prob.is_equality

    def side(lam: np.ndarray, dist_lo: np.ndarray, dist_up: np.ndarray, where: np.ndarray):
        lo = where & (-lam > np.maximum(dist_lo, tol))
        up = where & (lam > np.maximum(dist_up, tol))
        dist = np.where(lam > 0, dist_up, dist_lo)
        mag, d = np.abs(lam), np.maximum(dist, 0.0)
        small, big = np.minimum(mag, d), np.maximum(mag, d)
        amb = where & (small > tol) & (big < AMBIGUITY_RATIO * small)
        return lo, up, amb

    lower, upper, amb_w = side(lam_x, w - prob.lbw, prob.ubw - w, np.isfinite(prob.lbw) | np.isfinite(prob.ubw))
    rows_lower, rows_upper, amb_g = side(lam_g, g_val - prob.lbg, prob.ubg - g_val, ineq)
    amb_g[prob.fixed_rows] = False
    amb_w[prob.fixed_slacks] = False
    return lower, upper, rows_lower, rows_upper, bool(amb_w.any() or amb_g.any())


def _factorize(K: sp.csc_matrix, n_primal: int) -> tuple[Any, bool]:
    """Sparse LU of K, or of K + δ·diag(+1 primal, −1 dual) when K is singular: (lu, regularized).

    The dual regularization gives the minimum-norm multipliers when constraints are linearly
    dependent (LICQ fails); iterative refinement (_refined_solve) then removes the bias."""
    try:
        return spla.splu(K, permc_spec="COLAMD"), False
    except RuntimeError:  # exactly singular
        pass
    sign = np.where(np.arange(K.shape[0]) < n_primal, 1.0, -1.0)
    delta = REGULARIZATION * max(1.0, float(abs(K).max()))
    return spla.splu((K + sp.diags(delta * sign)).tocsc(), permc_spec="COLAMD"), True


def _refined_solve(K: sp.csc_matrix, lu: Any, rhs: np.ndarray, regularized: bool) -> tuple[np.ndarray, bool]:
    """Solve K y = rhs with `lu` (of K or its regularization), with iterative refinement in the
    regularized case: (y, degenerate), degenerate if K was singular or the solve ill-conditioned."""
    y = lu.solve(rhs)
    if regularized:
        for _ in range(REFINEMENT_STEPS):
            y = y + lu.solve(rhs - K @ y)
    scale = max(float(np.max(np.abs(rhs))), 1e-300)
    ill = (not np.all(np.isfinite(y))) or float(np.max(np.abs(y))) > ILL_CONDITIONED_GROWTH * scale
    if not np.all(np.isfinite(y)):
        y = np.zeros_like(y)
    return y, regularized or ill


class _BandedLU:
    """LAPACK's LU with partial pivoting (dgbtrf) of the kept unknowns' block of a masked KKT
    matrix, banded in the order `order`; the masked unknowns have ±1 on the diagonal and nothing
    else (`sign`). solve(rhs) solves the whole system, rhs (n,) or (n, m) (SuperLU's interface)."""

    def __init__(self, lu: np.ndarray, pivots: np.ndarray, kl: int, ku: int, order: np.ndarray,
                 masked: np.ndarray, sign: np.ndarray) -> None:
        self.lu, self.pivots, self.kl, self.ku, self.order = lu, pivots, kl, ku, order
        self.masked, self.sign = masked, sign

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        x, info = lapack.dgbtrs(self.lu, self.kl, self.ku, rhs[self.order], self.pivots)
        y = np.empty(rhs.shape)
        y[self.order] = x
        y[self.masked] = rhs[self.masked] * (self.sign if rhs.ndim == 1 else self.sign[:, None])
        return y


# --------------------------------------------------------------------------------------
# Internals: the torch autograd Functions
# --------------------------------------------------------------------------------------


class _PolicyFunction(torch.autograd.Function):
    """a = π_θ(obs); backward: (grad_θ, grad_obs_b) = Σ_b / per b of policy_vjps(sol_b, grad_a_b)."""

    @staticmethod
    def forward(ctx, theta: torch.Tensor, obs: torch.Tensor, layer: "MPCLayer", warm_starts, params):
        sols = layer._solve(obs, theta, None, warm_starts, params)
        ctx.layer, ctx.sols = layer, sols
        return torch.as_tensor(np.stack([s.u0 for s in sols]), dtype=torch.float64)

    @staticmethod
    def backward(ctx, grad_a: torch.Tensor):
        mpc = ctx.layer.mpc
        g = grad_a.detach().cpu().numpy()
        t0 = time.perf_counter()
        before = mpc.degenerate_gradients
        G_theta, grad_obs = mpc.policy_vjps_batch(ctx.sols, g, ctx.layer.workers, ctx.layer.backend)
        ctx.layer.last_sensitivity_time = time.perf_counter() - t0
        ctx.layer.n_degenerate = mpc.degenerate_gradients - before
        grad_theta = G_theta.sum(axis=0)
        return torch.as_tensor(grad_theta, dtype=torch.float64), torch.as_tensor(grad_obs, dtype=torch.float64), \
            None, None, None


class _ValueFunction(torch.autograd.Function):
    """V_θ(obs) or Q_θ(obs, act); backward by the Lagrangian gradient w.r.t. θ, s and a."""

    @staticmethod
    def forward(ctx, theta: torch.Tensor, obs: torch.Tensor, act: torch.Tensor | None, layer: "MPCLayer",
                warm_starts, params):
        sols = layer._solve(obs, theta, act, warm_starts, params)
        ctx.layer, ctx.sols, ctx.has_action = layer, sols, act is not None
        return torch.as_tensor(np.array([s.value if s.success else 0.0 for s in sols]), dtype=torch.float64)

    @staticmethod
    def backward(ctx, grad_v: torch.Tensor):
        mpc = ctx.layer.mpc
        g = grad_v.detach().cpu().numpy()
        grads_P = np.stack([g[i] * mpc.lagrangian_gradient(sol) for i, sol in enumerate(ctx.sols)])
        theta_slice = mpc.transcription("V").theta_in_P
        grad_theta = torch.as_tensor(grads_P[:, theta_slice].sum(axis=0), dtype=torch.float64)
        grad_obs = torch.as_tensor(grads_P[:, :mpc.nx], dtype=torch.float64)
        grad_act = torch.as_tensor(grads_P[:, mpc.nx:mpc.nx + mpc.nu], dtype=torch.float64) if ctx.has_action else None
        return grad_theta, grad_obs, grad_act, None, None, None
