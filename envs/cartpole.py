"""cartpole: nonlinear swing-up of a pole on a cart, with an MPC whose pole model is wrong.

State s = [p, θ, v, ω]: cart position [m], pole angle [rad] (0 upright, π hanging), cart
velocity [m/s], angular velocity [rad/s]; input F: horizontal force on the cart [N],
|F| ≤ F_MAX_N. Dynamics (pendulum on a cart, point mass at the pole's end, θ = 0 upright):

    ṗ = v,  θ̇ = ω,
    v̇ = (−m l sinθ ω² + m g cosθ sinθ + F − c v) / (M + m − m cos²θ)
    ω̇ = (−m l cosθ sinθ ω² + (F − c v) cosθ + (M + m) g sinθ) / (l (M + m − m cos²θ))

with cart friction c v in the true system, integrated by RK4 (N_SUBSTEPS per DT_S step).
Episodes start hanging (θ = π ± INITIAL_ANGLE_SPREAD) and last N_STEPS steps. Reward
= −(½ sᵀ diag(Q_DIAG) s + ½ R F² + violation penalty) · DT_S with the cart track
|p| ≤ P_MAX_M (relaxed, VIOLATION_WEIGHT per metre).

The MPC (`make_mpc`) uses the nominal pole (mass, length wrong, NOMINAL_*), no friction, the
same quadratic cost with learnable diagonal weights, a terminal weight, and the track as a
relaxed constraint. θ: "q_diag", "r", "terminal_scale" (cost) and "m", "l" (model).
"""

from __future__ import annotations

from typing import Any, Sequence

import casadi as ca
import gymnasium
import numpy as np

from envs import QLearningDefaults, TaskDefaults

DT_S = 0.05  # step [s]
N_SUBSTEPS = 2  # RK4 substeps per step
N_STEPS = 100  # steps per episode (5 s)
F_MAX_N = 40.0  # force bound [N]
P_MAX_M = 1.5  # cart track |p| ≤ P_MAX_M [m] (relaxed)
GRAVITY = 9.81  # [m/s²]
CART_MASS_KG = 1.0
TRUE_POLE = {"m": 0.12, "l": 0.9, "c": 0.2}  # pole mass [kg], length [m], cart friction [N·s/m]
NOMINAL_POLE = {"m": 0.1, "l": 0.8, "c": 0.0}  # what the MPC assumes
Q_DIAG = np.array([10.0, 10.0, 0.1, 0.1])  # state cost weights (p, θ, v, ω)
R_WEIGHT = 1e-3  # force cost weight [1/N²]
VIOLATION_WEIGHT = 100.0  # track violation penalty per metre
INITIAL_ANGLE_SPREAD = 0.1  # θ0 ~ π + U(−spread, spread) [rad]
NX, NU = 4, 1


def cartpole_ode(s: Any, F: Any, pole: dict) -> Any:
    """ds/dt of the cart-pole (numpy or CasADi)."""
    theta, v, omega = s[1], s[2], s[3]
    m, l, c = pole["m"], pole["l"], pole["c"]
    sin, cos = (ca.sin, ca.cos) if isinstance(s, (ca.SX, ca.MX)) else (np.sin, np.cos)
    force = F[0] - c * v
    den = CART_MASS_KG + m - m * cos(theta) ** 2
    dv = (-m * l * sin(theta) * omega**2 + m * GRAVITY * cos(theta) * sin(theta) + force) / den
    domega = (-m * l * cos(theta) * sin(theta) * omega**2 + force * cos(theta)
              + (CART_MASS_KG + m) * GRAVITY * sin(theta)) / (l * den)
    if isinstance(s, np.ndarray):
        return np.array([v, omega, dv, domega])
    return ca.vertcat(v, omega, dv, domega)


def cartpole_step(s: Any, F: Any, pole: dict) -> Any:
    """One DT_S step by RK4 with N_SUBSTEPS substeps (numpy or CasADi)."""
    h = DT_S / N_SUBSTEPS
    for _ in range(N_SUBSTEPS):
        k1 = cartpole_ode(s, F, pole)
        k2 = cartpole_ode(s + h / 2 * k1, F, pole)
        k3 = cartpole_ode(s + h / 2 * k2, F, pole)
        k4 = cartpole_ode(s + h * k3, F, pole)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def stage_cost(s: np.ndarray, F: np.ndarray) -> tuple[float, float]:
    """True stage cost [per step] and track violation [m]."""
    violation = max(0.0, abs(float(s[0])) - P_MAX_M)
    cost = 0.5 * (Q_DIAG @ s**2 + R_WEIGHT * float(F[0]) ** 2) + VIOLATION_WEIGHT * violation
    return float(cost * DT_S), violation


class CartpoleEnv(gymnasium.Env):
    """The true cart-pole. obs = s (4,), action F (1,) in [−F_MAX_N, F_MAX_N], reward = −cost.

    The angle in the observation is wrapped to (−π, π]."""

    metadata = {"render_modes": []}

    def __init__(self, max_steps: int = N_STEPS) -> None:
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (NX,), dtype=np.float64)
        self.action_space = gymnasium.spaces.Box(-F_MAX_N, F_MAX_N, (NU,), dtype=np.float64)
        self.max_steps = max_steps
        self.state, self.steps = np.array([0.0, np.pi, 0.0, 0.0]), 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        spread = INITIAL_ANGLE_SPREAD
        self.state = np.array([0.0, np.pi + self.np_random.uniform(-spread, spread), 0.0, 0.0])
        self.steps = 0
        return self._observation(), {}

    def _observation(self) -> np.ndarray:
        s = self.state.copy()
        s[1] = (s[1] + np.pi) % (2 * np.pi) - np.pi
        return s

    def step(self, action: Any):
        F = np.clip(np.asarray(action, dtype=np.float64).reshape(NU), -F_MAX_N, F_MAX_N)
        self.state = cartpole_step(self.state, F, TRUE_POLE)
        self.state[1] = (self.state[1] + np.pi) % (2 * np.pi) - np.pi
        cost, violation = stage_cost(self.state, F)
        self.steps += 1
        info = {"stage_cost": cost, "constraint_violation": violation}
        return self._observation(), -cost, False, self.steps >= self.max_steps, info


THETA_INITIAL = {
    "q_diag": Q_DIAG.copy(),
    "r": np.array([R_WEIGHT]),
    "terminal_scale": np.array([10.0]),
    "m": np.array([NOMINAL_POLE["m"]]),
    "l": np.array([NOMINAL_POLE["l"]]),
}


# The swing-up is non-convex, so the default solver is IPOPT rather than mpc_core's "auto" choice. Measured
# (closed-loop evaluation episodes, env seeds 10000/10001, no IPOPT fallback): IPOPT returns −19.63/−19.10,
# 0 failed solves; sqp_hpipm ("auto" at N·nx = 160) failed 62/100 and 42/100 solves; sqp_hpipm_direct
# converged on all but found a worse local solution on seed 10001 (return −39.08).
DEFAULT_SOLVER = "ipopt"


def make_mpc(N: int = 40, solver: str = DEFAULT_SOLVER, learn: Sequence[str] = ("q_diag", "r", "m", "l"),
             gamma: float = 1.0, theta0: dict | None = None, **options: Any):
    """Swing-up MPC with the nominal pole (no friction), multiple shooting with RK4.

        min Σ_k ½(x_kᵀ diag(q) x_k + r u_k²) DT_S + terminal_scale · ½ x_Nᵀ diag(q) x_N DT_S
            + VIOLATION_WEIGHT DT_S σ_k,   |u_k| ≤ F_MAX_N,   |p_k| ≤ P_MAX_M + σ_k

    The angle is measured from upright and not wrapped inside the prediction (pass the
    wrapped observation; the prediction then turns the shorter way).
    """
    from mpc_core import MPC, ParametricOCP

    unknown = sorted(set(learn) - set(THETA_INITIAL))
    if unknown:
        raise ValueError(f"unknown learnable parameters {unknown}; choose from {list(THETA_INITIAL)}")
    values = {**THETA_INITIAL, **(theta0 or {})}
    shapes = {"q_diag": NX, "r": 1, "terminal_scale": 1, "m": 1, "l": 1}
    syms = {n: ca.SX.sym(n, shapes[n]) for n in THETA_INITIAL}
    par = {n: (syms[n] if n in learn else ca.DM(np.asarray(values[n], float).reshape(-1))) for n in syms}
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    pole = {"m": par["m"], "l": par["l"], "c": 0.0}
    quadratic = 0.5 * ca.dot(par["q_diag"], x**2)
    ocp = ParametricOCP(
        x=x, u=u, theta={n: syms[n] for n in THETA_INITIAL if n in learn},
        dynamics=cartpole_step(x, u, pole),
        stage_cost=(quadratic + 0.5 * par["r"] * u[0] ** 2) * DT_S,
        terminal_cost=par["terminal_scale"] * quadratic * DT_S,
        u_lb=[-F_MAX_N], u_ub=[F_MAX_N],
        h=ca.vertcat(x[0] - P_MAX_M, -x[0] - P_MAX_M), h_weight=[VIOLATION_WEIGHT * DT_S] * 2,
        N=N, gamma=gamma,
    )
    return MPC(ocp, {n: values[n] for n in learn}, solver=solver, **options)


# the RL scripts' defaults for this task (envs/__init__.py: TaskDefaults)
RL_DEFAULTS = TaskDefaults(
    learn=("q_diag", "r", "m", "l"),
    positive=tuple(THETA_INITIAL),  # weights, pole mass and length
    # relative steps of 0.03 % decaying to 0: the critic stays right here, the step limits the gain (docs/defaults.md#cartpole)
    theta_lr=3e-4,
    theta_lr_decay=True,
    # 60 episodes with the θ guard: at 3000 every seed still improved while the step decayed to 0
    # (docs/defaults.md#cartpole; 11 min idle)
    total_timesteps=6000,
    validation_episodes=5,
    horizon=20,  # 1 s of prediction swings up as well as 2 s, at 60 % of the time (docs/defaults.md#cartpole)
    # α = 1e-2: at 1e-5 m and l do not move in 30 episodes; seeds 1-3 gain 0.3-0.4 % (docs/defaults.md#cartpole)
    q_learning=QLearningDefaults(horizon=20, learning_rate=1e-2, learn=("m", "l")),
)
