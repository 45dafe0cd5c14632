"""The MPC façade: it holds the problem's transcriptions and θ, p and p_stage, parses them, solves
and warm starts; solver calls, batches and sensitivities are the methods of its mixins
(solvers.py, parallel.py, sensitivity.py)."""

from __future__ import annotations

import dataclasses
import os
import threading
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from .compile_cache import _resolve_jit
from .ocp import ParametricOCP, _entry_names
from .parallel import _ParallelMixin
from .sensitivity import _SensitivityMixin
from .solution import INTERRUPTED_STATUS, Q_FROM_V, Solution
from .solvers import (AUTO_SOLVER, DEFAULT_MAX_ITER, DEFAULT_TIME_LIMIT, DEFAULT_TOL, DIRECT_OPTIONS, HPIPM_MU0,
                      SOLVERS, _SolverMixin, choose_solver)
from .transcription import _Transcription

if TYPE_CHECKING:
    import concurrent.futures

    from .buffers import _BufferedFunction
    from .parallel import _GuardProcess, _WorkerProcess


class MPC(_SolverMixin, _ParallelMixin, _SensitivityMixin):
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
            in threads; see mpc_core.hpipm for a faster HPIPM build); all but IPOPT fall back to
            IPOPT on failure when `fallback` is True.
        p0: default values of the non-learnable parameters, name -> array.
        p_stage0: default values of the stage-varying parameters, name -> array (N+1, dim)
            (stage k's value in row k; the terminal cost and constraints see row N), or a
            (dim,) array used at every stage.
        tol: NLP tolerance; max_iter: iteration limit; fallback: retry a failed structured
            solve with IPOPT; solver_options: extra options passed to casadi.nlpsol (plugin
            options prefixed as CasADi wants, e.g. {"ipopt.linear_solver": "mumps"}); for
            "sqp_hpipm_direct" only "sqp_hpipm_direct.library_dir" (the folder of the libhpipm.so
            to call; "casadi": CasADi's; default: `mpc_core.hpipm.default_library_dir()`) and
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

    This class parses θ, p and p_stage, solves and warm starts; the solver calls, batches and
    sensitivities are inherited from `_SolverMixin` (solvers.py), `_ParallelMixin` (parallel.py)
    and `_SensitivityMixin` (sensitivity.py).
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

    def transcription(self, kind: str) -> "_Transcription":
        """The NLP of problem `kind` ("V" or "Q"): symbols w, g, f, P, index maps, bounds."""
        return self._problems[kind]

    def __getstate__(self) -> dict:
        raise TypeError("MPC objects are not picklable (they hold CasADi solvers and threads)")
