"""cstr: an exothermic CSTR driven to a concentration setpoint that lies beyond its safety bound.

The classic nonlinear-MPC benchmark: a continuous stirred-tank reactor with a first-order,
irreversible, exothermic reaction A → B and a cooling jacket (Seborg, Edgar & Mellichamp,
"Process Dynamics and Control"; Henson & Seborg, "Nonlinear Process Control", 1997, whose
parameter values are used). State x = [C_A, T]: concentration of A [mol/L] and reactor
temperature [K]; input u = T_c: coolant temperature [K], T_C_MIN_K ≤ T_c ≤ T_C_MAX_K. Time in
minutes:

    dC_A/dt = q/V (C_Af − C_A) − k(T) C_A
    dT/dt   = q/V (T_f − T) + (−ΔH)/(ρ C_p) k(T) C_A + UA/(V ρ C_p) (T_c − T),
    k(T)    = k0 exp(−(E/R) / T),

integrated by RK4 with TRUE_SUBSTEPS substeps per DT_MIN step (the MPC: N_SUBSTEPS; a thermal
runaway passes T ≈ 500 K, where k ≈ 1000 1/min needs the small substeps). At T_c = 300 K the
reactor has three steady states; the middle one, the classic operating point (0.5 mol/L,
350 K), is open-loop unstable (linearization eigenvalues −0.45 and +2.83 1/min).

The task asks for more conversion: the setpoint C_REF_MOL_PER_L = 0.4 mol/L, whose steady state
(355.8 K) lies beyond the safety bound T ≤ T_MAX_K = 355 K, so the best policy rides the bound
(C_A ≈ 0.413 mol/L there). The true system's feed temperature T_f = T_FEED_K + d_k carries a
seeded AR(1) disturbance d_k (DISTURBANCE_AR, DISTURBANCE_STD_K), drawn at reset. Episodes
start at a seeded random state (INITIAL_C_RANGE, INITIAL_T_RANGE) and last N_STEPS steps.
Reward = −cost,

    cost = (Q_WEIGHT (C_A − C_REF)² + R_WEIGHT (T_c − U_REF_K)² + VIOLATION_WEIGHT σ) · DT_MIN,

with σ = max(0, T − T_MAX_K) [K] the violation of the bound by the state after the step
(info["constraint_violation"]; info["stage_cost"] = −reward, which mpc_q_learning.py reads).

The MPC (`make_mpc`) has the reactor's structure with a wrong activation temperature E/R and
heat of reaction (NOMINAL_KINETICS: it underestimates the heat released) and no disturbance
(T_f = T_FEED_K), the same cost with learnable weights, a terminal cost terminal_scale ·
q (C_A,N − C_REF)², and the bound relaxed at every stage including the terminal one
(T ≤ T_MAX_K − backoff + σ, penalty VIOLATION_WEIGHT · σ · DT_MIN). θ: "q", "r",
"terminal_scale" (cost), "E_R", "heat_of_reaction" (model, −ΔH > 0) and "backoff" [K].
`constant_coolant_action` is the trivial baseline (T_c = U_REF_K, open loop).
"""

from __future__ import annotations

from typing import Any, Sequence

import casadi as ca
import gymnasium
import numpy as np

from envs import QLearningDefaults, TaskDefaults

DT_MIN = 0.1  # step [min]
N_SUBSTEPS = 4  # RK4 substeps per step of the MPC's prediction
TRUE_SUBSTEPS = 50  # RK4 substeps per step of the true system (stable through a thermal runaway, T ≈ 500 K)
N_STEPS = 100  # steps per episode (10 min)
FLOW_L_PER_MIN = 100.0  # feed flow q [L/min]
VOLUME_L = 100.0  # reactor volume V [L]
C_FEED_MOL_PER_L = 1.0  # feed concentration C_Af [mol/L]
T_FEED_K = 350.0  # nominal feed temperature T_f [K]
DENSITY_G_PER_L = 1000.0  # ρ [g/L]
HEAT_CAPACITY_J_PER_G_K = 0.239  # C_p [J/(g·K)]
K0_PER_MIN = 7.2e10  # pre-exponential factor k0 [1/min]
UA_J_PER_MIN_K = 5.0e4  # heat transfer coefficient × area UA [J/(min·K)]
TRUE_KINETICS = {"E_R": 8750.0, "heat_of_reaction": 5.0e4}  # E/R [K], −ΔH [J/mol] (Henson & Seborg)
NOMINAL_KINETICS = {"E_R": 8760.0, "heat_of_reaction": 4.9e4}  # what the MPC assumes
T_C_MIN_K, T_C_MAX_K = 270.0, 320.0  # coolant temperature bounds [K]
T_MAX_K = 355.0  # safety bound T ≤ T_MAX_K [K] (relaxed in the MPC)
C_REF_MOL_PER_L = 0.4  # concentration setpoint [mol/L] (its steady state, 355.8 K, lies beyond T_MAX_K)
U_REF_K = 300.0  # coolant temperature of the classic operating point (0.5 mol/L, 350 K) [K]
Q_WEIGHT = 100.0  # tracking weight on (C_A − C_REF)² [L²/mol² per min]
R_WEIGHT = 1e-3  # coolant weight [1/K²] per min
VIOLATION_WEIGHT = 20.0  # temperature-bound penalty per K per min
DISTURBANCE_AR = 0.95  # AR(1) coefficient of the feed-temperature disturbance
DISTURBANCE_STD_K = 0.3  # std of its innovations [K] (stationary std ≈ 0.96 K)
INITIAL_C_RANGE = (0.3, 0.7)  # C_A at reset ~ U(range) [mol/L]
INITIAL_T_RANGE = (336.0, 352.0)  # T at reset ~ U(range) [K]
NX, NU = 2, 1
# The MPC's Arrhenius term sees T clipped to this range [K] (the true system does not): an iterate or
# trial point of a solver at T ≤ 0 or far above the operating range would overflow exp(−(E/R)/T) or
# drive the RK4 substeps unstable (the rate is 63 1/min at 420 K, k·h = 1.6 < 2.8, RK4's limit; 250
# 1/min at 450 K). The episodes stay within 330-360 K, and the MPC's predictions within it too
# (tests/test_cstr.py), where the clip is inactive and leaves the optimum unchanged.
ARRHENIUS_T_RANGE_K = (200.0, 420.0)


def cstr_ode(x: Any, u: Any, t_feed: Any, kinetics: dict) -> Any:
    """dx/dt [mol/(L·min), K/min] of the CSTR (numpy or CasADi), x = [C_A, T], u = [T_c]; the
    CasADi form (the MPC's) clips T in the Arrhenius term to ARRHENIUS_T_RANGE_K."""
    c, t = x[0], x[1]
    if isinstance(x, (ca.SX, ca.MX)):  # the MPC's model: a safe exponent (ARRHENIUS_T_RANGE_K)
        rate = K0_PER_MIN * ca.exp(-kinetics["E_R"] / ca.fmin(ca.fmax(t, ARRHENIUS_T_RANGE_K[0]),
                                                                 ARRHENIUS_T_RANGE_K[1])) * c
    else:
        rate = K0_PER_MIN * np.exp(-kinetics["E_R"] / t) * c  # [mol/(L·min)]
    dilution = FLOW_L_PER_MIN / VOLUME_L  # [1/min]
    dc = dilution * (C_FEED_MOL_PER_L - c) - rate
    dt = (dilution * (t_feed - t) + kinetics["heat_of_reaction"] / (DENSITY_G_PER_L * HEAT_CAPACITY_J_PER_G_K) * rate
          + UA_J_PER_MIN_K / (VOLUME_L * DENSITY_G_PER_L * HEAT_CAPACITY_J_PER_G_K) * (u[0] - t))
    if isinstance(x, np.ndarray):
        return np.array([dc, dt])
    return ca.vertcat(dc, dt)


def cstr_step(x: Any, u: Any, t_feed: Any, kinetics: dict, n_substeps: int = N_SUBSTEPS) -> Any:
    """One DT_MIN step of the CSTR by RK4 with n_substeps substeps (numpy or CasADi), x (2,), u (1,)."""
    h = DT_MIN / n_substeps
    for _ in range(n_substeps):
        k1 = cstr_ode(x, u, t_feed, kinetics)
        k2 = cstr_ode(x + h / 2 * k1, u, t_feed, kinetics)
        k3 = cstr_ode(x + h / 2 * k2, u, t_feed, kinetics)
        k4 = cstr_ode(x + h * k3, u, t_feed, kinetics)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def stage_cost(x: np.ndarray, u: np.ndarray) -> tuple[float, float]:
    """True cost of one step [per step] at the state after it, and the bound's violation [K]."""
    violation = max(0.0, float(x[1]) - T_MAX_K)
    tracking = Q_WEIGHT * (float(x[0]) - C_REF_MOL_PER_L) ** 2 + R_WEIGHT * (float(u[0]) - U_REF_K) ** 2
    return float((tracking + VIOLATION_WEIGHT * violation) * DT_MIN), violation


class CstrEnv(gymnasium.Env):
    """The true reactor. obs = x = [C_A, T] (2,), action T_c (1,) in [T_C_MIN_K, T_C_MAX_K] K,
    reward = −cost; info: "stage_cost" (= −reward), "constraint_violation" [K], "t_feed" [K].

    Args:
        max_steps: episode length [steps] (N_STEPS).
        disturbance_std: std of the feed-temperature disturbance's innovations [K]
            (DISTURBANCE_STD_K; 0: no disturbance).
    """

    metadata = {"render_modes": []}

    def __init__(self, max_steps: int = N_STEPS, disturbance_std: float = DISTURBANCE_STD_K) -> None:
        if max_steps < 1 or disturbance_std < 0:
            raise ValueError(f"max_steps must be ≥ 1 and disturbance_std ≥ 0, got {max_steps}, {disturbance_std}")
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (NX,), dtype=np.float64)
        self.action_space = gymnasium.spaces.Box(T_C_MIN_K, T_C_MAX_K, (NU,), dtype=np.float64)
        self.max_steps, self.disturbance_std = int(max_steps), float(disturbance_std)
        self.state, self.steps = np.array([0.5, 350.0]), 0
        self.t_feed = np.full(self.max_steps, T_FEED_K)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state = np.array([self.np_random.uniform(*INITIAL_C_RANGE), self.np_random.uniform(*INITIAL_T_RANGE)])
        d, innovations = np.zeros(self.max_steps), self.np_random.normal(0.0, self.disturbance_std, self.max_steps)
        for k in range(1, self.max_steps):
            d[k] = DISTURBANCE_AR * d[k - 1] + innovations[k]
        self.t_feed, self.steps = T_FEED_K + d, 0
        return self.state.copy(), {}

    def step(self, action: Any):
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(NU), T_C_MIN_K, T_C_MAX_K)
        t_feed = float(self.t_feed[min(self.steps, self.max_steps - 1)])
        self.state = cstr_step(self.state, u, t_feed, TRUE_KINETICS, TRUE_SUBSTEPS)
        cost, violation = stage_cost(self.state, u)
        self.steps += 1
        info = {"stage_cost": cost, "constraint_violation": violation, "t_feed": t_feed}
        return self.state.copy(), -cost, False, self.steps >= self.max_steps, info


def constant_coolant_action(obs: np.ndarray) -> np.ndarray:
    """The trivial baseline: the operating point's coolant temperature U_REF_K, whatever the state."""
    return np.array([U_REF_K])


THETA_INITIAL = {
    "q": np.array([Q_WEIGHT]),
    "r": np.array([R_WEIGHT]),
    "terminal_scale": np.array([10.0]),
    "E_R": np.array([NOMINAL_KINETICS["E_R"]]),
    "heat_of_reaction": np.array([NOMINAL_KINETICS["heat_of_reaction"]]),
    "backoff": np.array([0.0]),
}


def make_mpc(N: int = 20, solver: str = "auto",
             learn: Sequence[str] = ("q", "r", "E_R", "heat_of_reaction", "backoff"),
             gamma: float = 1.0, theta0: dict | None = None, **options: Any):
    """Tracking MPC with the nominal kinetics and no disturbance, multiple shooting with RK4.

        min Σ_{k<N} [q (C_A,k − C_REF)² + r (T_c,k − U_REF_K)² + VIOLATION_WEIGHT σ_k] DT_MIN
            + [terminal_scale · q (C_A,N − C_REF)² + VIOLATION_WEIGHT σ_N] DT_MIN
        s.t. x_{k+1} = RK4(x_k, u_k; T_FEED_K, E/R, −ΔH),  T_C_MIN_K ≤ T_c,k ≤ T_C_MAX_K,
             T_k − T_MAX_K + backoff ≤ σ_k,  σ_k ≥ 0   (k = 1..N)

    The terminal bound (h_terminal) rules out both SQP solvers; "auto" picks fatrop (~3x as fast as IPOPT).

    Args:
        N: horizon [steps]; solver: NLP solver of mpc_core.MPC; learn: learnable θ groups (the
        others are fixed at their initial value); gamma: discount; theta0: initial θ by group
        (THETA_INITIAL otherwise); options: mpc_core.MPC's (tol, max_iter, jit, ...).
    """
    from mpc_core import MPC, ParametricOCP

    unknown = sorted(set(learn) - set(THETA_INITIAL))
    if unknown:
        raise ValueError(f"unknown learnable parameters {unknown}; choose from {list(THETA_INITIAL)}")
    values = {**THETA_INITIAL, **(theta0 or {})}
    syms = {n: ca.SX.sym(n, np.asarray(v).size) for n, v in THETA_INITIAL.items()}
    par = {n: (syms[n] if n in learn else ca.DM(np.asarray(values[n], float).reshape(-1))) for n in syms}
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    kinetics = {"E_R": par["E_R"], "heat_of_reaction": par["heat_of_reaction"]}
    tracking = par["q"] * (x[0] - C_REF_MOL_PER_L) ** 2
    ocp = ParametricOCP(
        x=x, u=u, theta={n: syms[n] for n in THETA_INITIAL if n in learn},
        dynamics=cstr_step(x, u, T_FEED_K, kinetics),
        stage_cost=(tracking + par["r"] * (u[0] - U_REF_K) ** 2) * DT_MIN,
        terminal_cost=par["terminal_scale"] * tracking * DT_MIN,
        u_lb=[T_C_MIN_K], u_ub=[T_C_MAX_K],
        h=x[1] - T_MAX_K + par["backoff"], h_weight=[VIOLATION_WEIGHT * DT_MIN],
        h_terminal=x[1] - T_MAX_K + par["backoff"],
        N=N, gamma=gamma,
    )
    return MPC(ocp, {n: values[n] for n in learn}, solver=solver, **options)


# the RL scripts' defaults for this task (envs/__init__.py: TaskDefaults)
RL_DEFAULTS = TaskDefaults(
    learn=("q", "r", "E_R", "heat_of_reaction", "backoff"),
    positive=("q", "r", "terminal_scale", "E_R", "heat_of_reaction"),  # weights, E/R, −ΔH (not the backoff)
    # small steps decaying to 0: with 1e-3 constant E/R drifts and the solves slow 15x (docs/defaults.md#cstr)
    theta_lr=1e-4,
    theta_lr_decay=True,
    # the 400 newest transitions: with 1e6 two of five seeds lose their gain after step 2000 (docs/defaults.md#cstr)
    buffer_size=400,
    # the θ guard: a θ that validates worse than the best so far is put back (docs/defaults.md#validation-episodes)
    validation_episodes=5,
    total_timesteps=3000,  # 30 episodes
    horizon=20,
    # not offered: the MPC violates the bound at ~95 of 100 steps and TD barely moves θ (docs/defaults.md#cstr)
    q_learning=None,
)
