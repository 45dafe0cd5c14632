"""The torch layer: `MPCLayer` (policy, Q and V of an MPC as a module whose θ is an nn.Parameter)
and the autograd Functions behind it."""

from __future__ import annotations

import time

import numpy as np
import torch

from .mpc import MPC
from .parallel import AUTO_BACKEND
from .solution import Solution


class MPCLayer(torch.nn.Module):
    """The MPC as a torch module (float64). `layer.theta` is an nn.Parameter (n_theta,).

        a = layer(obs)                (B, nx) -> (B, nu); backward via policy_vjps (θ and obs)
        q = layer.q_value(obs, act)   (B,);  backward via ∇θQ, ∂Q/∂s, ∂Q/∂a
        v = layer.value(obs)          (B,);  backward via ∇θV, ∂V/∂s

    Each call takes optional `theta` (a tensor to use instead of layer.theta; gradients flow into
    it): (n_theta,) is one θ for the whole batch (e.g. a transformed or target parameter; its
    gradient is the sum over the batch), (B, n_theta) one θ per observation (e.g. produced by a
    network from the observation: sample i is solved at θ_i, and row i of the gradient is
    v_iᵀ∂π(s_i; θ_i)/∂θ_i, or v_i ∇θQ(s_i, a_i; θ_i), v_i ∇θV(s_i; θ_i) for the value paths).
    Also `warm_starts` (list of Solutions), `p` and `p_stage` (as in MPC.solve_batch). After a
    call, `last_solutions` holds the Solutions and `n_failed`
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

    def _theta_of_call(self, theta: torch.Tensor | None, batch: int) -> torch.Tensor:
        """The θ a call solves at: layer.theta if None, else `theta` as a tensor, checked to be
        (n_theta,) (one θ for the batch) or (batch, n_theta) (one per observation) and finite."""
        if theta is None:
            return self.theta
        if not isinstance(theta, torch.Tensor):
            theta = torch.as_tensor(np.asarray(theta, dtype=float))
        n = self.mpc.n_theta
        expected = f"expected (n_theta,) = ({n},) for the whole batch or (B, n_theta) = ({batch}, {n}), one row per observation"
        if theta.ndim not in (1, 2) or theta.shape[-1] != n:
            raise ValueError(f"theta has shape {tuple(theta.shape)}, {expected}")
        if theta.ndim == 2 and theta.shape[0] != batch:
            raise ValueError(f"theta has {theta.shape[0]} rows but obs has {batch} observations; {expected}")
        finite = torch.isfinite(theta.detach())
        if not bool(finite.all()):
            where = "" if theta.ndim == 1 else f" in rows {torch.nonzero(~finite.all(dim=1)).ravel()[:10].tolist()}"
            raise ValueError(f"theta contains NaN or inf{where}")
        return theta

    def forward(self, obs: torch.Tensor, theta: torch.Tensor | None = None, warm_starts=None, p=None,
                p_stage=None) -> torch.Tensor:
        obs, single = self._batch(obs)
        theta = self._theta_of_call(theta, obs.shape[0])
        a = _PolicyFunction.apply(theta, obs, self, warm_starts, (p, p_stage))
        return a[0] if single else a

    def q_value(self, obs: torch.Tensor, act: torch.Tensor, theta: torch.Tensor | None = None,
                warm_starts=None, p=None, p_stage=None) -> torch.Tensor:
        obs, single = self._batch(obs)
        act, _ = self._batch(act)
        theta = self._theta_of_call(theta, obs.shape[0])
        q = _ValueFunction.apply(theta, obs, act, self, warm_starts, (p, p_stage))
        return q[0] if single else q

    def value(self, obs: torch.Tensor, theta: torch.Tensor | None = None, warm_starts=None, p=None,
              p_stage=None) -> torch.Tensor:
        obs, single = self._batch(obs)
        theta = self._theta_of_call(theta, obs.shape[0])
        v = _ValueFunction.apply(theta, obs, None, self, warm_starts, (p, p_stage))
        return v[0] if single else v


def _theta_gradient(per_sample_rows: np.ndarray, per_sample_theta: bool) -> torch.Tensor:
    """The gradient of a call's θ from its per-sample rows (B, n_theta): the rows themselves for a
    per-sample θ (B, n_theta), their sum for one θ (n_theta,) shared by the batch."""
    return torch.as_tensor(per_sample_rows if per_sample_theta else per_sample_rows.sum(axis=0), dtype=torch.float64)


class _PolicyFunction(torch.autograd.Function):
    """a = π_θ(obs); backward: grad_θ = Σ_b (θ (n_theta,)) or per b (θ (B, n_theta)) of the
    θ-part of policy_vjps(sol_b, grad_a_b), grad_obs_b its s-part."""

    @staticmethod
    def forward(ctx, theta: torch.Tensor, obs: torch.Tensor, layer: "MPCLayer", warm_starts, params):
        sols = layer._solve(obs, theta, None, warm_starts, params)
        ctx.layer, ctx.sols, ctx.per_sample_theta = layer, sols, theta.ndim == 2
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
        return _theta_gradient(G_theta, ctx.per_sample_theta), torch.as_tensor(grad_obs, dtype=torch.float64), \
            None, None, None


class _ValueFunction(torch.autograd.Function):
    """V_θ(obs) or Q_θ(obs, act); backward by the Lagrangian gradient w.r.t. θ (summed over the
    batch or per sample, as for _PolicyFunction), s and a."""

    @staticmethod
    def forward(ctx, theta: torch.Tensor, obs: torch.Tensor, act: torch.Tensor | None, layer: "MPCLayer",
                warm_starts, params):
        sols = layer._solve(obs, theta, act, warm_starts, params)
        ctx.layer, ctx.sols, ctx.has_action = layer, sols, act is not None
        ctx.per_sample_theta = theta.ndim == 2
        return torch.as_tensor(np.array([s.value if s.success else 0.0 for s in sols]), dtype=torch.float64)

    @staticmethod
    def backward(ctx, grad_v: torch.Tensor):
        mpc = ctx.layer.mpc
        g = grad_v.detach().cpu().numpy()
        grads_P = np.stack([g[i] * mpc.lagrangian_gradient(sol) for i, sol in enumerate(ctx.sols)])
        theta_slice = mpc.transcription("V").theta_in_P
        grad_theta = _theta_gradient(grads_P[:, theta_slice], ctx.per_sample_theta)
        grad_obs = torch.as_tensor(grads_P[:, :mpc.nx], dtype=torch.float64)
        grad_act = torch.as_tensor(grads_P[:, mpc.nx:mpc.nx + mpc.nu], dtype=torch.float64) if ctx.has_action else None
        return grad_theta, grad_obs, grad_act, None, None, None
