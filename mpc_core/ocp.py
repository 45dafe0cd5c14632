"""The problem: `ParametricOCP`, a discounted OCP whose model, cost and constraints depend on the
learnable θ and the non-learnable p and p_stage, and the helpers that check and lay out its symbols."""

from __future__ import annotations

from typing import Any, Mapping

import casadi as ca
import numpy as np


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
