"""The sensitivities of MPC solutions (`_SensitivityMixin`).

∇θV, ∇θQ and the other Lagrangian gradients; the active set of a solution (`_classify`, polished
by Newton steps when ambiguous); the policy sensitivities ∂π/∂θ, ∂π/∂s by adjoint solves of the
KKT system (the Riccati recursion, else the LU of the full matrix; see kkt.py).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from .kkt import _refined_solve
from .parallel import AUTO_BACKEND, choose_backend
from .solution import ActiveSet, Solution

if TYPE_CHECKING:
    from .transcription import _Transcription

# Active sets and their polishing (see MPC.active_set).
AMBIGUITY_RATIO = 1e2  # multiplier and distance within this factor of each other: the active set is ambiguous
POLISH_TOL = 1e-9  # primal feasibility and multiplier-sign tolerance of a polished solution (problem units)
POLISH_MAX_ITER = 30  # active-set corrections tried by the polishing step (a correction at one stage can
# make the next one's bound wrong: on 256 cold linear_system states, N = 40, three needed 9-12)
REFINE_TOL = 1e-11  # IPOPT tolerance of the re-solve when polishing the solver's solution fails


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


class _SensitivityMixin:
    """MPC's gradients, active sets and policy sensitivities (state: see MPC.__init__)."""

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
