"""The stage-wise KKT system of a transcription (`_StageKKT`) and its linear algebra.

Per-stage blocks (compiled with jit) give the masked KKT matrix, its banded or sparse LU
(`_BandedLU`, `_factorize`, `_refined_solve`), the Riccati recursion of the policy sensitivities,
the θ-adjoints, and the stage-wise Hessian and Jacobian that the solvers take.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
import scipy.linalg.lapack as lapack
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .buffers import _BUILD_LOCK, _BufferedFunction
from .compile_cache import _stage_function

if TYPE_CHECKING:
    from .ocp import ParametricOCP
    from .transcription import _Transcription

BLOCKS_CACHE_SIZE = 8  # KKT stage blocks kept per transcription when they depend on (θ, p) only
FACTORIZATION_CACHE_SIZE = 64  # KKT factorizations kept per transcription then, by (θ, p, active set)
ILL_CONDITIONED_GROWTH = 1e10  # ‖y‖ / ‖rhs‖ beyond this marks a KKT solve as ill-conditioned
REGULARIZATION = 1e-9  # relative primal-dual regularization of a singular KKT matrix
REFINEMENT_STEPS = 5  # iterative-refinement steps after a regularized solve
# In the stage order of the unknowns the KKT matrix is banded; LAPACK's banded LU (partial pivoting)
# factorized and solved it 1.4-2.9x as fast as SuperLU on every task here (half-widths 8-65;
# linear_system N = 40: 14, 1.4x; chain_mass n_mass 5, N = 40: 65, 1.4x)
BAND_MAX_HALF_WIDTH = 80  # wider bands take SuperLU (the banded LU's cost grows as n·width²)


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
# LU factorizations of the masked KKT matrix
# --------------------------------------------------------------------------------------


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
