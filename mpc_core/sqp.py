"""sqp_hpipm_direct: an exact-Hessian SQP with its loop in Python and its QPs solved by HPIPM called
directly (`mpc_core.hpipm`), on the stage-wise Jacobian and Hessian of `_StageKKT`."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from .buffers import _FunctionBuffer
from .solution import INTERRUPTED_STATUS, NONFINITE_STATUS, TIMEOUT_STATUS

if TYPE_CHECKING:
    from .kkt import _StageKKT
    from .transcription import _Transcription

HPIPM_TOL_COMP = 1e-12  # HPIPM's complementarity tolerance in sqp_hpipm_direct (at 1e-8 an hvac u0 was 2e-4 off,
# at 1e-10 one was 5e-6 off; at 1e-10, 1e-11, 1e-12 linear_system's cold QPs (mu0 1) took 15.4, 16.4, 17.0
# iterations, their u0 came within 3e-8, 4e-9, 4e-10 of the exact QP's, and 61 %, 34 %, 18 % needed polishing)


class _StructuredSQP:
    """Exact-Hessian SQP whose QPs HPIPM solves by its Riccati-based interior point method,
    called directly (mpc_core.hpipm) instead of through CasADi's conic interface.

    Against CasADi's sqpmethod + 'hpipm' plugin (solver "sqp_hpipm"): that interface puts a box
    on every variable (±1e8 for an infinite bound) and builds HPIPM's workspace on every call.
    Here the QP has boxes only where the NLP has finite bounds (x_0 = s and, in the Q-problem,
    u_0 = a are no HPIPM variables at all: their known steps move into stage 0's data), every
    workspace is allocated once, the QP data are scattered from the compiled
    stage-wise Jacobian and Hessian (`_StageKKT.jac_fg_function`, `hessian_function`) by
    precomputed index maps, and the HPIPM build can be chosen (mpc_core.hpipm: CasADi's generic one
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
        # them (as boxes with equal bounds they cost HPIPM 2-5x the iterations; docs/fast_by_default.md)
        fixed = np.concatenate([prob.idx_x[0], np.asarray(prob.idx_u[0])[:np.asarray(prob.idx_a).size]]).astype(int)
        is_fixed = np.zeros(prob.nw, bool)
        is_fixed[fixed] = True
        x_idx = [np.zeros(0, int)] + [prob.idx_x[k] for k in range(1, N + 1)]
        u_idx = [np.concatenate([prob.idx_u[k], prob.idx_sig[k]]).astype(int) for k in range(N)] + [np.zeros(0, int)]
        u_idx[0] = u_idx[0][~is_fixed[u_idx[0]]]
        boxed = np.isfinite(prob.lbw) | np.isfinite(prob.ubw)  # boxes: every finite variable bound
        idxbx = tuple(tuple(np.flatnonzero(boxed[x_idx[k]]).tolist()) for k in range(N + 1))
        idxbu = tuple(tuple(np.flatnonzero(boxed[u_idx[k]]).tolist()) for k in range(N + 1))
        from . import hpipm  # here, not at the top: loading the package leaves it unloaded (python -m mpc_core.hpipm)
        self._qp_status_names = hpipm.HPIPM_STATUS
        dims = hpipm.OcpQpDims(nx=(0,) + (nx,) * N, nu=tuple(len(u) for u in u_idx), idxbx=idxbx, idxbu=idxbu,
                               ng=tuple(len(r) for r in prob.idx_h) + (0,))
        self.qp = hpipm.OcpQp(dims, mode=qp_mode, tol=qp_tol, mu0=qp_mu0, library_dir=library_dir,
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
                status = f"QP_failed_{self._qp_status_names.get(qp_status, qp_status)}"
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
