"""hvac: the economic-MPC task (RC building, heat pump, price and weather forecasts)."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs import hvac

HORIZON = 16  # a shorter forecast/MPC horizon keeps the tests fast


def run_episode(policy, seed: int, n_days: int = 1) -> dict:
    env = envs.make_env("hvac", n_days=n_days, forecast_horizon=HORIZON)
    obs, _ = env.reset(seed=seed)
    totals = {"return": 0.0, "energy": 0.0, "violation_kh": 0.0, "failures": 0}
    done = False
    while not done:
        action, failed = policy(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        totals["return"] += reward
        totals["energy"] += info["energy_cost"]
        totals["violation_kh"] += info["constraint_violation"] * hvac.DT_H
        totals["failures"] += failed
        done = terminated or truncated
    return totals


def mpc_policy(mpc):
    previous = {"sol": None}

    def policy(obs):
        x, stages = hvac.mpc_inputs(obs, HORIZON)
        warm = None if previous["sol"] is None else mpc.shift(previous["sol"])
        sol = mpc.solve(x, p_stage=stages, warm_start=warm)
        previous["sol"] = sol
        return sol.u0, not sol.success

    return policy


def test_env_is_a_valid_seeded_gymnasium_env():
    env = envs.make_env("hvac", forecast_horizon=HORIZON)
    check_env(env.unwrapped, skip_render_check=True)
    first, _ = env.reset(seed=4)
    again, _ = env.reset(seed=4)
    np.testing.assert_array_equal(first, again)
    other, _ = env.reset(seed=5)
    assert not np.allclose(first, other)
    x, stages = hvac.mpc_inputs(first, HORIZON)
    assert x.shape == (hvac.NX,) and stages.shape == (HORIZON + 1, hvac.N_STAGE_VALUES)
    assert np.all(stages[:, 2] > 0)  # prices
    with pytest.raises(ValueError, match="MPC horizon 17 is longer than the observation's forecast"):
        hvac.mpc_inputs(first, HORIZON + 1)
    with pytest.raises(ValueError, match="hvac observation has shape"):
        hvac.mpc_inputs(first[:-2], HORIZON)
    np.testing.assert_array_equal(hvac.mpc_inputs(first, 5)[1], stages[:6])  # a shorter MPC horizon


def test_rc_model_reaches_the_analytic_steady_state():
    """Constant T_out and heat: T_in settles where the heat flow through R_ie + R_eo equals COP·P."""
    x, power, t_out = np.array([15.0, 15.0, 10.0]), 1.0, 0.0
    for _ in range(4000):
        x = hvac.rc_step(x, np.array([power]), t_out, 0.0, hvac.TRUE_RC)
    rc = hvac.TRUE_RC
    t_in = t_out + hvac.COP * power * (rc["R_ie"] + rc["R_eo"])
    np.testing.assert_allclose(x, [t_in, t_in + hvac.COP * power * rc["R_im"], t_out + hvac.COP * power * rc["R_eo"]],
                               atol=1e-6)


def test_nominal_model_differs_from_the_true_building():
    x, u = hvac.INITIAL_STATE_C, np.array([1.5])
    nominal = {n: float(hvac.THETA_INITIAL[n][0]) for n in hvac.TRUE_RC}
    true_next = hvac.rc_step(x, u, 2.0, 0.1, hvac.TRUE_RC)
    nominal_next = hvac.rc_step(x, u, 2.0, 0.1, nominal)
    assert np.abs(true_next - nominal_next).max() > 0.05


def test_untrained_mpc_beats_the_thermostat():
    """One day, seed 11: the economic MPC heats when power is cheap and pre-heats before 7 h."""
    thermostat = run_episode(lambda obs: (hvac.thermostat_action(obs, HORIZON), False), seed=11)
    mpc = run_episode(mpc_policy(hvac.make_mpc(N=HORIZON)), seed=11)
    assert mpc["failures"] == 0
    assert thermostat["violation_kh"] < 0.05  # the baseline is comfortable, just not economic
    assert mpc["return"] > thermostat["return"] + 0.05 * abs(thermostat["return"]), (mpc, thermostat)


def test_policy_gradient_matches_finite_differences_with_the_comfort_bound_active():
    env = envs.make_env("hvac", n_days=1, forecast_horizon=HORIZON)
    obs, _ = env.reset(seed=3)
    mpc = hvac.make_mpc(N=HORIZON, solver="ipopt", tol=1e-11)
    lower_active = False
    for _ in range(hvac.STEPS_PER_DAY):  # closed loop until the MPC heats with the comfort bound active
        x, stages = hvac.mpc_inputs(obs, HORIZON)
        sol = mpc.solve(x, p_stage=stages)
        lower = stages[:, 3] + mpc.unflatten(mpc.theta)["backoff"][0]
        lower_active = bool(np.any(np.abs(sol.x[1:-1, 0] - lower[1:-1]) < 1e-6))
        if sol.success and 1e-3 < sol.u0[0] < hvac.P_MAX_KW - 1e-3 and lower_active:
            break
        obs, *_ = env.step(sol.u0)
    assert lower_active and 1e-3 < sol.u0[0] < hvac.P_MAX_KW - 1e-3
    theta, h = mpc.theta, 1e-6
    fd = np.zeros((1, theta.size))
    for i in range(theta.size):
        e = np.zeros_like(theta)
        e[i] = h * max(1.0, abs(theta[i]))
        up = mpc.solve(x, theta=theta + e, p_stage=stages, warm_start=sol).u0
        down = mpc.solve(x, theta=theta - e, p_stage=stages, warm_start=sol).u0
        fd[:, i] = (up - down) / (2 * e[i])
    jac = mpc.policy_jacobian(sol)
    assert np.abs(fd).max() > 1e-2
    assert np.abs(jac - fd).max() <= 1e-4 * np.abs(fd).max()
