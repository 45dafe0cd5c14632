"""The multiple-shooting NLP of a ParametricOCP (`_Transcription`, one per problem kind, V and Q):
variables and constraints in stage order, their bounds and index maps, and the Lagrangian's
derivatives used by the sensitivities."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from .buffers import _BUILD_LOCK, _BufferedFunction
from .kkt import _StageKKT

if TYPE_CHECKING:
    from .ocp import ParametricOCP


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
