"""linear_system: the paper's Q-learning case study (section 5.2; Gros & Zanon 2020).

True system  s+ = A_true s + B_true a + [e, 0],  e ~ U[E_LOW, E_HIGH]  (drives s_0 to its bound)
Stage cost   L(s, a) = ½ (‖s‖² + ‖a‖²) + violation cost, with one of two violation costs:
    "penalty"    ½ wᵀ(max(0, lb − s) + max(0, s − ub)), w = [100, 100]: the paper's text. The
                 paper states the MPC's stage cost ½(‖x‖² + ‖u‖² + wᵀσ) (eq. lti_stage_cost)
                 and no separate cost of the true system; this is that stage cost with the
                 violations as slacks. Continuous: ~0.5 per step for a violation of 0.01.
    "indicator"  100 · [any(s < lb)] + 100 · [any(s > ub)], 100 per violated side: the
                 authors' code whose runs made the paper's figures (mpc4rl,
                 rlmpc/gym/linear_system/environment.py, `_reward_fn`:
                 `any(get_lower_violation(...) > 0) * 1e2` plus the same for the upper side).
                 Any violation, however small, costs 100; with it (charged at s+, below) the
                 paper's α = 1e-4 reproduces the paper's figures (mpc_q_learning.py's defaults).
When L is charged:
    at s (default)       L(s_k, a_k), the paper's MDP (J = E Σ γ^k L(s_k, a_k), section 2.1).
    at s+ (cost_at_successor=True)  L(s_k+1, a_k): the authors' env evaluates `_reward_fn` on
                         the state after the step, so a violation is charged to the action that
                         caused it. info["constraint_violation"] is then that of s_k+1 too.
The MPC's nominal model (A, B) is wrong and has no disturbance: θ = (V0, b, f, A, B) lets RL
fix that (b learns the mean disturbance, V0 and f shape the cost).
"""

from __future__ import annotations

from typing import Any, Literal, Sequence

import casadi as ca
import gymnasium
import numpy as np

from envs import QLearningDefaults, TaskDefaults
import scipy.linalg

A_TRUE = np.array([[0.9, 0.35], [0.0, 1.1]])
B_TRUE = np.array([0.0813, 0.2])
E_LOW, E_HIGH = -0.1, 0.0  # disturbance on the first state, uniform (the paper; the authors' script passes [-0.1, 0.1])
A_NOMINAL = np.array([[1.0, 0.25], [0.0, 1.0]])
B_NOMINAL = np.array([0.0312, 0.25])
S0 = np.array([0.5, 0.5])  # default initial state
S_LB, S_UB = np.array([0.0, -1.0]), np.array([1.0, 1.0])  # state constraints (relaxed)
A_LB, A_UB = -1.0, 1.0  # input bounds
VIOLATION_WEIGHT = np.array([100.0, 100.0])  # w in L(s, a) ("penalty") and in the MPC's slack penalty
INDICATOR_COST = 100.0  # cost per violated side (lower, upper) of the "indicator" violation cost
VIOLATION_COSTS = ("penalty", "indicator")
N_STEPS = 100  # steps per episode
NX, NU = 2, 1


def stage_cost(s: np.ndarray, a: np.ndarray, violation_cost: str = "penalty") -> tuple[float, float]:
    """True stage cost L(s, a) and the constraint violation Σ(max(0, lb−s) + max(0, s−ub)).

    violation_cost: "penalty" (½ wᵀ violation, the paper's text) or "indicator" (100 per
    violated side, the authors' code); see the module docstring.
    """
    lower, upper = np.maximum(0.0, S_LB - s), np.maximum(0.0, s - S_UB)
    if violation_cost == "penalty":
        penalty = 0.5 * VIOLATION_WEIGHT @ (lower + upper)
    elif violation_cost == "indicator":
        penalty = INDICATOR_COST * (float(np.any(lower > 0.0)) + float(np.any(upper > 0.0)))
    else:
        raise ValueError(f"unknown violation_cost {violation_cost!r}; choose from {VIOLATION_COSTS}")
    cost = 0.5 * (s @ s + a @ a) + penalty
    return float(cost), float((lower + upper).sum())


class LinearSystemEnv(gymnasium.Env):
    """The true linear system. obs = s (2,), action a (1,) in [-1, 1], reward = −L(s, a).

    Args:
        random_initial_state: sample s0 uniformly in [0, 1] × [-1, 1] instead of S0.
        max_steps: episode length (truncated afterwards).
        violation_cost: "penalty" (continuous, the paper's text) or "indicator" (100 per
            violated side, the authors' code); see the module docstring.
        cost_at_successor: charge L at the state after the step, L(s+, a), as the authors'
            code does, instead of L(s, a), the paper's MDP.
    """

    metadata = {"render_modes": []}

    def __init__(self, random_initial_state: bool = False, max_steps: int = N_STEPS,
                 violation_cost: Literal["penalty", "indicator"] = "penalty", cost_at_successor: bool = False) -> None:
        if violation_cost not in VIOLATION_COSTS:
            raise ValueError(f"unknown violation_cost {violation_cost!r}; choose from {VIOLATION_COSTS}")
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (NX,), dtype=np.float64)
        self.action_space = gymnasium.spaces.Box(A_LB, A_UB, (NU,), dtype=np.float64)
        self.random_initial_state, self.max_steps = random_initial_state, max_steps
        self.violation_cost, self.cost_at_successor = violation_cost, cost_at_successor
        self.state, self.steps = S0.copy(), 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self.random_initial_state:
            self.state = self.np_random.uniform(S_LB, S_UB)
        else:
            self.state = S0.copy()
        self.steps = 0
        return self.state.copy(), {}

    def step(self, action: Any):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(NU), A_LB, A_UB)
        cost, violation = stage_cost(self.state, a, self.violation_cost)
        e = self.np_random.uniform(E_LOW, E_HIGH)
        self.state = A_TRUE @ self.state + B_TRUE * a[0] + np.array([e, 0.0])
        if self.cost_at_successor:
            cost, violation = stage_cost(self.state, a, self.violation_cost)
        self.steps += 1
        truncated = self.steps >= self.max_steps
        info = {"stage_cost": cost, "constraint_violation": violation}
        return self.state.copy(), -cost, False, truncated, info


THETA_INITIAL = {
    "V0": np.zeros(1),
    "b": np.zeros(NX),
    "f": np.zeros(NX + NU),
    "A": A_NOMINAL,
    "B": B_NOMINAL,
}


def make_mpc(N: int = 40, solver: str = "auto", learn: Sequence[str] = ("V0", "b", "f", "A", "B"),
             gamma: float = 0.9, theta0: dict | None = None, **options: Any):
    """The paper's MPC (section 5.2) with nominal model x+ = A x + B u + b.

        min V0 + γ^N/2 x_Nᵀ S_N x_N + Σ γ^k [ fᵀ[x_k; u_k] + ½(‖x_k‖² + ‖u_k‖² + wᵀσ_k) ]
        s.t. lb − σ_k ≤ x_k ≤ ub + σ_k, |u_k| ≤ 1
    S_N solves the DARE of the initial model. θ entries not in `learn` are fixed at
    their initial value. Returns mpc_core.MPC (options go to it, e.g. tol, max_iter).
    """
    from mpc_core import MPC, ParametricOCP

    unknown = sorted(set(learn) - set(THETA_INITIAL))
    if unknown:
        raise ValueError(f"unknown learnable parameters {unknown}; choose from {list(THETA_INITIAL)}")
    values = {**THETA_INITIAL, **(theta0 or {})}
    syms = {"V0": ca.SX.sym("V0", 1), "b": ca.SX.sym("b", NX), "f": ca.SX.sym("f", NX + NU),
            "A": ca.SX.sym("A", NX, NX), "B": ca.SX.sym("B", NX)}
    par = {n: (syms[n] if n in learn else ca.DM(np.atleast_1d(values[n]))) for n in syms}
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    S_N = scipy.linalg.solve_discrete_are(A_NOMINAL, B_NOMINAL.reshape(NX, NU), np.eye(NX), np.eye(NU))
    ocp = ParametricOCP(
        x=x, u=u, theta={n: syms[n] for n in syms if n in learn},
        dynamics=par["A"] @ x + par["B"] * u + par["b"],
        stage_cost=ca.dot(par["f"], ca.vertcat(x, u)) + 0.5 * (ca.sumsqr(x) + ca.sumsqr(u)),
        terminal_cost=0.5 * ca.bilin(S_N, x, x),
        cost_offset=par["V0"],
        u_lb=np.full(NU, A_LB), u_ub=np.full(NU, A_UB),
        h=ca.vertcat(S_LB - x, x - S_UB), h_weight=0.5 * np.tile(VIOLATION_WEIGHT, 2),
        N=N, gamma=gamma,
    )
    return MPC(ocp, {n: values[n] for n in learn}, solver=solver, **options)


# the RL scripts' defaults for this task (envs/__init__.py: TaskDefaults)
RL_DEFAULTS = TaskDefaults(
    learn=("V0", "b", "f", "A", "B"),
    # θ is signed and unscaled on an open-loop unstable plant: small steps
    theta_lr=1e-4,
    # a decaying step keeps the gain: the critic's policy gradient turns once the MPC has improved
    # (docs/defaults.md#theta-lr-decay)
    theta_lr_decay=True,
    # Adam with one scale for θ: steps along the averaged policy gradient, which per-entry Adam turns
    # away from (docs/defaults.md#theta-optimizer)
    theta_optimizer="shared-scale-adam",
    # no TD3 target policy smoothing: noise 0.2 on actions in [-1, 1] smooths the critic's ∂Q/∂a away (docs/defaults.md#target-policy-noise)
    target_policy_noise=0.0,
    # the 400 newest transitions: the critic lags θ and forgets older policies sooner (docs/defaults.md#buffer-size)
    buffer_size=400,
    # the θ guard: a θ that validates worse than the best so far is put back (docs/defaults.md#validation-episodes)
    validation_episodes=5,
    # 60 episodes: the decay spread over 4500 actor steps keeps the early step near 1e-4, where the gain is (docs/defaults.md#linear_system)
    total_timesteps=6000,
    horizon=10,
    q_learning=QLearningDefaults(
        # the paper's case study (section 5.2) with its stated settings
        horizon=40, learning_rate=1e-4, learn=("V0", "b", "f", "A", "B"), episode_length=N_STEPS,
        # the cost of the authors' code that made the paper's figures (see the module docstring)
        env_options={"violation_cost": "indicator", "cost_at_successor": True},
        plot_lines={"b": float(np.mean([E_LOW, E_HIGH]))},  # b_0 should learn the mean disturbance
        plot_bounds={f"x_{i}": (float(lo), float(hi)) for i, (lo, hi) in enumerate(zip(S_LB, S_UB))},
        # a QP: the exact-Hessian SQP takes one iteration, HPIPM's Riccati recursion solves it
        solver="sqp_hpipm",
    ),
)
