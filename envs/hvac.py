"""hvac: economic MPC of a building heated by a heat pump, with price and weather forecasts.

True system (15-minute steps, DT_H hours): a 3-node RC thermal model, temperatures in °C,
capacities in kWh/K, resistances in K/kW, powers in kW,

    C_in dT_in/dt = (T_m − T_in)/R_im + (T_e − T_in)/R_ie + SOLAR_GAIN · solar
    C_m  dT_m/dt  = (T_in − T_m)/R_im + COP · P_el              (floor heating / thermal mass)
    C_e  dT_e/dt  = (T_in − T_e)/R_ie + (T_out − T_e)/R_eo      (envelope)

integrated by RK4 with N_SUBSTEPS substeps. The input is the heat pump's electric power
P_el ∈ [0, P_MAX_KW]. The env generates its own seeded series (no downloads): outdoor
temperature (a daily cycle around a mean that drifts from day to day, plus AR(1) noise),
solar irradiance (a clear-sky bell scaled by a daily cloudiness) and an electricity price
(morning and evening peaks, cheaper nights and weekends, noise). Comfort bounds on T_in are
tighter by day (COMFORT_DAY_C from 7 to 22 h) than by night (COMFORT_NIGHT_C).

Reward = −(price · P_el · DT_H + COMFORT_PENALTY · violation · DT_H) [€], violation = K outside
the comfort band at the state after the step. An episode covers N_DAYS days.

Observation (flat): [T_in, T_m, T_e, hour/24, then for stages k = 0..H (H = forecast horizon):
T_out_k, solar_k, price_k, lb_k, ub_k] — forecasts of the next H steps. The T_out and solar
forecasts have errors that grow with the lead time; price and comfort schedule are exact
(day-ahead prices, a known schedule). `mpc_inputs(obs)` turns it into the MPC's state and
stage parameters.

MPC (`make_mpc`): the same RC structure with wrong nominal R and C (NOMINAL_SCALE), the
forecasts taken as exact, economic stage cost price_k · u_k · DT_H + a small input
regularization, and the comfort band relaxed: lb_k + backoff − σ ≤ T_in ≤ ub_k − backoff + σ
with penalty comfort_weight · σ. θ: the six R and C values, backoff [K] and comfort_weight.
`thermostat_action(obs)` is the simple baseline the untrained MPC is compared with.
"""

from __future__ import annotations

from typing import Any, Sequence

import casadi as ca
import gymnasium
import numpy as np

from envs import QLearningDefaults, TaskDefaults

DT_H = 0.25  # step [h]
N_SUBSTEPS = 4  # RK4 substeps per step (true system and MPC)
N_DAYS = 3  # episode length [days]
STEPS_PER_DAY = int(round(24 / DT_H))
FORECAST_HORIZON = 32  # steps of forecast in the observation (8 h), also the MPC's default N
P_MAX_KW = 3.0  # heat pump electric power bound [kW]
COP = 3.0  # heat pump coefficient of performance [-]
SOLAR_GAIN = 2.0  # kW of heat into the air per kW/m² of irradiance [m²]
TRUE_RC = {"R_im": 1.0, "R_ie": 2.0, "R_eo": 4.0, "C_in": 0.5, "C_m": 3.0, "C_e": 10.0}  # K/kW, kWh/K
NOMINAL_SCALE = {"R_im": 1.3, "R_ie": 0.8, "R_eo": 1.25, "C_in": 0.7, "C_m": 1.4, "C_e": 0.8}  # MPC's error
COMFORT_DAY_C = (20.0, 23.0)  # T_in band from DAY_START_H to DAY_END_H [°C]
COMFORT_NIGHT_C = (17.0, 25.0)  # T_in band at night [°C]
DAY_START_H, DAY_END_H = 7.0, 22.0
COMFORT_PENALTY = 1.0  # € per K of comfort violation per hour
T_OUT_MEAN_C, T_OUT_DAILY_AMPLITUDE_C = 4.0, 4.0  # outdoor temperature around a winter mean
T_OUT_FORECAST_STD_C = 0.15  # forecast error std grows as this × sqrt(lead steps) [°C]
PRICE_BASE, PRICE_MORNING_PEAK, PRICE_EVENING_PEAK = 0.20, 0.12, 0.20  # €/kWh
N_STAGE_VALUES = 5  # T_out, solar, price, lb, ub per stage
NX, NU = 3, 1
INITIAL_STATE_C = np.array([20.5, 24.0, 12.0])  # T_in, T_m, T_e at midnight [°C]


def rc_ode(x: Any, u: Any, t_out: Any, solar: Any, rc: dict) -> Any:
    """dx/dt [K/h] of the RC model (numpy or CasADi), x = [T_in, T_m, T_e], u = P_el [kW]."""
    t_in, t_m, t_e = x[0], x[1], x[2]
    q_im, q_ie, q_eo = (t_m - t_in) / rc["R_im"], (t_e - t_in) / rc["R_ie"], (t_out - t_e) / rc["R_eo"]
    d_in = (q_im + q_ie + SOLAR_GAIN * solar) / rc["C_in"]
    d_m = (-q_im + COP * u[0]) / rc["C_m"]
    d_e = (-q_ie + q_eo) / rc["C_e"]
    if isinstance(x, np.ndarray):
        return np.array([d_in, d_m, d_e])
    return ca.vertcat(d_in, d_m, d_e)


def rc_step(x: Any, u: Any, t_out: Any, solar: Any, rc: dict) -> Any:
    """One DT_H step of the RC model by RK4 (N_SUBSTEPS substeps), numpy or CasADi."""
    h = DT_H / N_SUBSTEPS
    for _ in range(N_SUBSTEPS):
        k1 = rc_ode(x, u, t_out, solar, rc)
        k2 = rc_ode(x + h / 2 * k1, u, t_out, solar, rc)
        k3 = rc_ode(x + h / 2 * k2, u, t_out, solar, rc)
        k4 = rc_ode(x + h * k3, u, t_out, solar, rc)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def comfort_band(hour: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) comfort bounds [°C] at the given hours of the day."""
    day = (hour % 24 >= DAY_START_H) & (hour % 24 < DAY_END_H)
    return np.where(day, COMFORT_DAY_C[0], COMFORT_NIGHT_C[0]), np.where(day, COMFORT_DAY_C[1], COMFORT_NIGHT_C[1])


def weather_and_prices(n_steps: int, rng: np.random.Generator, start_day: int) -> dict[str, np.ndarray]:
    """Seeded series of n_steps values: t_out [°C], solar [kW/m²], price [€/kWh], hour [h]."""
    k = np.arange(n_steps)
    hour = (k * DT_H) % 24
    day = start_day + k // STEPS_PER_DAY
    day_mean = T_OUT_MEAN_C + np.cumsum(rng.normal(0.0, 1.5, day.max() + 1))[day - day.min()] * 0.5
    noise = np.zeros(n_steps)
    for i in range(1, n_steps):  # AR(1) weather noise, correlation time ~2 h
        noise[i] = 0.9 * noise[i - 1] + rng.normal(0.0, 0.15)
    t_out = day_mean + T_OUT_DAILY_AMPLITUDE_C * np.cos(2 * np.pi * (hour - 15.0) / 24) + noise
    cloudiness = rng.uniform(0.2, 1.0, day.max() + 1)[day - day.min()]
    solar = 0.5 * cloudiness * np.clip(np.sin(np.pi * (hour - 8.0) / 8.0), 0.0, None) * ((hour > 8) & (hour < 16))
    weekend = (day % 7) >= 5
    peaks = PRICE_MORNING_PEAK * np.exp(-0.5 * ((hour - 8.0) / 1.0) ** 2) \
        + PRICE_EVENING_PEAK * np.exp(-0.5 * ((hour - 18.5) / 1.5) ** 2)
    night = -0.06 * ((hour < 5) | (hour >= 23))
    price = PRICE_BASE + np.where(weekend, 0.5, 1.0) * peaks + night + rng.normal(0.0, 0.01, n_steps)
    return {"t_out": t_out, "solar": solar, "price": np.clip(price, 0.02, None), "hour": hour}


class HvacEnv(gymnasium.Env):
    """The true building. action P_el (1,) in [0, P_MAX_KW] kW, reward −(energy cost + comfort penalty) [€].

    Args:
        n_days: episode length in days (N_DAYS).
        forecast_horizon: stages of forecast in the observation (the MPC's N must equal it).
        forecast_error: add lead-time-growing errors to the T_out and solar forecasts.
        max_steps: episode length in steps instead of n_days days.
    """

    metadata = {"render_modes": []}

    def __init__(self, n_days: int = N_DAYS, forecast_horizon: int = FORECAST_HORIZON,
                 forecast_error: bool = True, max_steps: int | None = None) -> None:
        if n_days < 1 or forecast_horizon < 1 or (max_steps is not None and max_steps < 1):
            raise ValueError("n_days, forecast_horizon and max_steps must be positive")
        self.n_days, self.horizon, self.forecast_error = n_days, forecast_horizon, forecast_error
        self.n_steps = n_days * STEPS_PER_DAY if max_steps is None else int(max_steps)
        n_obs = NX + 1 + N_STAGE_VALUES * (forecast_horizon + 1)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (n_obs,), dtype=np.float64)
        self.action_space = gymnasium.spaces.Box(0.0, P_MAX_KW, (NU,), dtype=np.float64)
        self.series: dict[str, np.ndarray] = {}
        self.state, self.k = INITIAL_STATE_C.copy(), 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        start_day = int(self.np_random.integers(0, 7))
        self.series = weather_and_prices(self.n_steps + self.horizon + 1, self.np_random, start_day)
        lb, ub = comfort_band(self.series["hour"])
        self.series["lb"], self.series["ub"] = lb, ub
        self.state = INITIAL_STATE_C + self.np_random.normal(0.0, 0.3, NX)
        self.k = 0
        return self._observation(), {}

    def _observation(self) -> np.ndarray:
        window = slice(self.k, self.k + self.horizon + 1)
        t_out, solar = self.series["t_out"][window].copy(), self.series["solar"][window].copy()
        if self.forecast_error:
            lead = np.arange(self.horizon + 1)
            t_out[1:] += self.np_random.normal(0.0, 1.0, self.horizon) * T_OUT_FORECAST_STD_C * np.sqrt(lead[1:])
            solar[1:] = np.clip(solar[1:] * (1 + 0.1 * self.np_random.normal(0.0, 1.0, self.horizon)), 0, None)
        stages = np.stack([t_out, solar, self.series["price"][window], self.series["lb"][window],
                           self.series["ub"][window]], axis=1)
        return np.concatenate([self.state, [self.series["hour"][self.k] / 24], stages.ravel()])

    def step(self, action: Any):
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(NU), 0.0, P_MAX_KW)
        k = self.k
        self.state = rc_step(self.state, u, self.series["t_out"][k], self.series["solar"][k], TRUE_RC)
        self.k += 1
        violation = float(max(0.0, self.series["lb"][self.k] - self.state[0])
                          + max(0.0, self.state[0] - self.series["ub"][self.k]))
        energy_cost = float(self.series["price"][k] * u[0] * DT_H)
        cost = energy_cost + COMFORT_PENALTY * violation * DT_H
        info = {"stage_cost": cost, "energy_cost": energy_cost, "constraint_violation": violation}
        return self._observation(), -cost, False, self.k >= self.n_steps, info


def mpc_inputs(obs: np.ndarray, horizon: int = FORECAST_HORIZON) -> tuple[np.ndarray, np.ndarray]:
    """Observation -> (MPC state (NX,), stage parameters (horizon+1, N_STAGE_VALUES)): the first
    horizon + 1 stages of the observation's forecast (the MPC's N may be shorter than it)."""
    obs = np.asarray(obs, dtype=float)
    n_stages, rest = divmod(obs.size - NX - 1, N_STAGE_VALUES)
    if obs.ndim != 1 or rest != 0 or n_stages < 1:
        raise ValueError(f"hvac observation has shape {obs.shape}, expected ({NX + 1} + {N_STAGE_VALUES}·(H + 1),)")
    if horizon + 1 > n_stages:
        raise ValueError(f"MPC horizon {horizon} is longer than the observation's forecast ({n_stages - 1} steps); "
                         f"make the env with forecast_horizon ≥ {horizon}")
    return obs[:NX].copy(), obs[NX + 1:].reshape(n_stages, N_STAGE_VALUES)[: horizon + 1].copy()


THERMOSTAT_SETPOINT_C = COMFORT_DAY_C[0] + 0.5  # the baseline's constant T_in setpoint [°C]
THERMOSTAT_GAIN = 3.0  # kW of electric power per K below the setpoint


def thermostat_action(obs: np.ndarray, horizon: int = FORECAST_HORIZON) -> np.ndarray:
    """The simple baseline: a proportional thermostat holding T_in at THERMOSTAT_SETPOINT_C day
    and night (no setback, so the day band is met at 7 h), blind to prices and forecasts."""
    x, _ = mpc_inputs(obs, horizon)
    return np.clip(np.array([THERMOSTAT_GAIN * (THERMOSTAT_SETPOINT_C - x[0])]), 0.0, P_MAX_KW)


THETA_INITIAL = {
    **{name: np.array([TRUE_RC[name] * NOMINAL_SCALE[name]]) for name in TRUE_RC},
    "backoff": np.array([0.0]),
    "comfort_weight": np.array([5.0]),
}
U_REGULARIZATION = 1e-3  # €/kW² per step: keeps the QP strictly convex in u


def make_mpc(N: int = FORECAST_HORIZON, solver: str = "auto",
             learn: Sequence[str] = ("R_im", "R_ie", "R_eo", "C_in", "C_m", "C_e", "backoff", "comfort_weight"),
             gamma: float = 1.0, theta0: dict | None = None, **options: Any):
    """The economic MPC with the nominal (wrong) RC model and exact-forecast stage parameters.

        min Σ_k [price_k u_k DT_H + U_REGULARIZATION u_k² + comfort_weight DT_H σ_k]
        s.t. x_{k+1} = RK4(x_k, u_k; T_out_k, solar_k, R, C), 0 ≤ u_k ≤ P_MAX_KW,
             lb_k + backoff − T_in,k ≤ σ_k,  T_in,k − ub_k + backoff ≤ σ_k   (k = 1..N−1)

    Stage values per solve: p_stage = mpc_inputs(obs)[1] (columns T_out, solar, price, lb, ub).
    The comfort weight enters both the cost and the slack penalty, so it is a learnable
    weight multiplying the soft-constraint slack through h (h scaled by comfort_weight).
    """
    from mpc_core import MPC, ParametricOCP

    unknown = sorted(set(learn) - set(THETA_INITIAL))
    if unknown:
        raise ValueError(f"unknown learnable parameters {unknown}; choose from {list(THETA_INITIAL)}")
    values = {**THETA_INITIAL, **(theta0 or {})}
    syms = {n: ca.SX.sym(n) for n in THETA_INITIAL}
    par = {n: (syms[n] if n in learn else ca.DM(float(np.asarray(values[n]).ravel()[0]))) for n in syms}
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    t_out, solar, price, lb, ub = (ca.SX.sym(n) for n in ("t_out", "solar", "price", "lb", "ub"))
    rc = {n: par[n] for n in TRUE_RC}
    # comfort_weight scales the soft constraint: σ ≥ w·(violation), penalty DT_H·σ, so the
    # penalty per K is w·DT_H (a learnable weight on the forecast comfort band)
    w = par["comfort_weight"]
    ocp = ParametricOCP(
        x=x, u=u, theta={n: syms[n] for n in THETA_INITIAL if n in learn},
        dynamics=rc_step(x, u, t_out, solar, rc),
        stage_cost=price * u[0] * DT_H + U_REGULARIZATION * u[0] ** 2,
        terminal_cost=0.0,
        u_lb=[0.0], u_ub=[P_MAX_KW],
        h=ca.vertcat(w * (lb + par["backoff"] - x[0]), w * (x[0] - ub + par["backoff"])),
        h_weight=[DT_H, DT_H], N=N, gamma=gamma,
        p_stage={"t_out": t_out, "solar": solar, "price": price, "lb": lb, "ub": ub},
    )
    p_stage0 = {"t_out": [T_OUT_MEAN_C], "solar": [0.0], "price": [PRICE_BASE], "lb": [COMFORT_DAY_C[0]],
                "ub": [COMFORT_DAY_C[1]]}
    return MPC(ocp, {n: values[n] for n in learn}, solver=solver, p_stage0=p_stage0, **options)


# the RL scripts' defaults for this task (envs/__init__.py: TaskDefaults)
RL_DEFAULTS = TaskDefaults(
    learn=tuple(THETA_INITIAL),  # R, C, backoff, comfort_weight
    positive=(*TRUE_RC, "comfort_weight"),
    # steps decaying to 0: the critic's policy gradient turns after ~500 actor updates at 1e-3 (docs/defaults.md#hvac)
    theta_lr=5e-4,
    theta_lr_decay=True,
    # the θ guard: a θ that validates worse than the best so far is put back (docs/defaults.md#validation-episodes)
    validation_episodes=5,
    # 20 episodes of N_DAYS days: at 3000 the decaying step still gained at every evaluation (docs/defaults.md#hvac)
    total_timesteps=6000,
    horizon=FORECAST_HORIZON,
    gamma=0.99,  # the critic sees ~25 h ahead, the daily price and weather cycle (docs/defaults.md#hvac)
    # α = 1: at 1e-4 the back-off does not move in 30 episodes; seeds 1-3 gain 2 % (docs/defaults.md#hvac)
    q_learning=QLearningDefaults(horizon=FORECAST_HORIZON, learning_rate=1.0, learn=("backoff",),
                                 episode_length=STEPS_PER_DAY),
)
