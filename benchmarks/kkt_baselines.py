"""The textbook reduced KKT system of an MPC solution, for the baselines of the benchmarks.

    K = [[H_FF, J_EFᵀ], [J_EF, 0]],   R = [∂²L/∂w_F∂θ ; ∂g_E/∂θ],   d(w_F, λ_E)/dθ = -K⁻¹ R,

with F the free variables and E the kept rows of `mpc.active_set(sol)`, built from whole-NLP
CasADi derivatives (as a rebuilt NLP would give them). mpc_core itself never forms K or R:
it assembles the same system stage by stage and solves it by a Riccati recursion.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.sparse as sp

_BLOCKS: dict[tuple[int, str], ca.Function] = {}  # (id of the transcription, kind) -> Function


def kkt_blocks(mpc, kind: str) -> ca.Function:
    """(w, lam_g, P) -> whole-NLP H, J, ∂∇L/∂θ, ∂g/∂θ of problem `kind` (built once: seconds)."""
    prob = mpc.transcription(kind)
    key = (id(prob), kind)
    if key not in _BLOCKS:
        lagrangian = prob.f + ca.dot(prob.lam_g_sym, prob.g)
        theta = prob.ocp.theta_flat
        grad_w = ca.gradient(lagrangian, prob.w)
        _BLOCKS[key] = ca.Function(
            "kkt_blocks", [prob.w, prob.lam_g_sym, prob.P],
            [ca.hessian(lagrangian, prob.w)[0], ca.jacobian(prob.g, prob.w),
             ca.jacobian(grad_w, theta), ca.jacobian(prob.g, theta)])
    return _BLOCKS[key]


def to_scipy(m: ca.DM) -> sp.csc_matrix:
    """CasADi sparse DM -> scipy CSC matrix with the same pattern."""
    colind, row = m.sparsity().get_ccs()
    return sp.csc_matrix((np.asarray(m.nonzeros()), row, colind), shape=m.shape)


def reduced_kkt(mpc, sol) -> tuple[sp.csc_matrix, sp.csc_matrix, np.ndarray]:
    """(K, R, u0_rows) at the solution's active set; u0_rows[i] is the row of u0_i in K, or -1
    when u0_i is at an active bound (or fixed, in a Q-solution)."""
    kkt = mpc.active_set(sol)
    prob = mpc.transcription(sol.kind)
    H, J, H_theta, J_theta = (to_scipy(m) for m in kkt_blocks(mpc, sol.kind)(kkt.w, kkt.lam_g, sol.P))
    free_idx, row_idx = np.flatnonzero(kkt.free), np.flatnonzero(kkt.keep_rows)
    K = sp.bmat([[H[free_idx][:, free_idx], J[row_idx][:, free_idx].T], [J[row_idx][:, free_idx], None]],
                format="csc")
    R = sp.vstack([H_theta[free_idx], J_theta[row_idx]], format="csc")
    position = np.full(prob.nw, -1)
    position[free_idx] = np.arange(free_idx.size)
    u0_rows = position[prob.idx_u[0]] if sol.kind == "V" else np.full(mpc.nu, -1)
    return K, R, u0_rows
