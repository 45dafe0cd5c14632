"""cstr: the exothermic CSTR task (concentration setpoint beyond a soft temperature bound)."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs import cstr
from tests.test_mpc_core import FD_STEP, MAX_REL_ERR, SOLVER_TOL, central_fd, rel_err

ALL_GROUPS = tuple(cstr.THETA_INITIAL)  # every θ group learnable: FD over all of them
# (state, horizon): the bound T ≤ T_MAX_K − backoff active over most of the prediction (the MPC
# rides it to lower C_A), and a short prediction that stays 2 K below it; the input interior in both
ACTIVE, INACTIVE = (np.array([0.35, 352.0]), 20), (np.array([0.3, 353.0]), 5)


def run_episode(policy, seed: int) -> dict:
    env = envs.make_env("cstr")
    obs, _ = env.reset(seed=seed)
    totals = {"return": 0.0, "abs_error": 0.0, "violation": 0.0, "failures": 0}
    done = False
    while not done:
        action, failed = policy(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        totals["return"] += reward
        totals["abs_error"] += abs(obs[0] - cstr.C_REF_MOL_PER_L) / cstr.N_STEPS  # mean |C_A − C_ref|
        totals["violation"] += info["constraint_violation"] / cstr.N_STEPS  # mean [K]
        totals["failures"] += failed
        done = terminated or truncated
    return totals


def mpc_policy(mpc):
    previous = {"sol": None}

    def policy(obs):
        sol = mpc.solve(obs, warm_start=None if previous["sol"] is None else mpc.shift(previous["sol"]))
        previous["sol"] = sol
        return sol.u0, not sol.success

    return policy


def test_env_is_a_valid_seeded_gymnasium_env():
    env = envs.make_env("cstr")
    check_env(env.unwrapped, skip_render_check=True)
    first, _ = env.reset(seed=4)
    feed = env.unwrapped.t_feed.copy()
    again, _ = env.reset(seed=4)
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(feed, env.unwrapped.t_feed)
    assert 0.1 < np.std(feed - cstr.T_FEED_K) < 3.0  # a small feed-temperature disturbance
    other, _ = env.reset(seed=5)
    assert not np.allclose(first, other)
    lo, hi = zip(cstr.INITIAL_C_RANGE, cstr.INITIAL_T_RANGE)
    assert np.all(first >= lo) and np.all(first <= hi)
    quiet = envs.make_env("cstr", disturbance_std=0.0)
    quiet.reset(seed=4)
    assert np.all(quiet.unwrapped.t_feed == cstr.T_FEED_K)


def test_classic_operating_point_is_a_steady_state_and_the_model_is_wrong():
    x, u = np.array([0.5, 350.0]), np.array([cstr.U_REF_K])  # Seborg's (0.5 mol/L, 350 K) at T_c = 300 K
    np.testing.assert_allclose(cstr.cstr_ode(x, u, cstr.T_FEED_K, cstr.TRUE_KINETICS), 0.0, atol=1e-2)  # rounded values
    true_next = cstr.cstr_step(x, u, cstr.T_FEED_K, cstr.TRUE_KINETICS, cstr.TRUE_SUBSTEPS)
    nominal_next = cstr.cstr_step(x, u, cstr.T_FEED_K, cstr.NOMINAL_KINETICS)
    assert abs(true_next[1] - nominal_next[1]) > 0.1  # [K] in one step
    # constant coolant from a hot, concentrated state: a thermal runaway the integrator survives
    x = np.array([0.7, 352.0])
    for _ in range(30):
        x = cstr.cstr_step(x, np.array([cstr.T_C_MAX_K]), cstr.T_FEED_K, cstr.TRUE_KINETICS, cstr.TRUE_SUBSTEPS)
    assert np.all(np.isfinite(x)) and x[1] > 380.0 and 0.0 < x[0] < 0.2


def test_untrained_mpc_tracks_better_than_a_constant_coolant():
    """Seeds 1-3: mean |C_A − C_ref| and return of the untrained MPC against T_c = U_REF_K."""
    mpc = cstr.make_mpc()
    for seed in (1, 2, 3):
        baseline = run_episode(lambda obs: (cstr.constant_coolant_action(obs), False), seed)
        controlled = run_episode(mpc_policy(mpc), seed)
        assert controlled["failures"] == 0
        assert controlled["abs_error"] < 0.25 * baseline["abs_error"], (seed, controlled, baseline)
        assert controlled["return"] > baseline["return"], (seed, controlled, baseline)
        assert controlled["violation"] < 2.0  # [K]: the model error costs a little, no runaway


@pytest.mark.parametrize("case", [ACTIVE, INACTIVE], ids=["bound-active", "bound-inactive"])
def test_sensitivities_match_finite_differences(case):
    s, N = case
    mpc = cstr.make_mpc(N=N, solver="ipopt", learn=ALL_GROUPS, tol=SOLVER_TOL)
    sol = mpc.solve(s)
    assert sol.success
    assert cstr.T_C_MIN_K + 1e-3 < sol.u0[0] < cstr.T_C_MAX_K - 1e-3  # the input is interior
    bound = cstr.T_MAX_K - mpc.unflatten(mpc.theta)["backoff"][0]
    at_bound = np.abs(sol.x[1:, 1] - bound) < 1e-6
    if case is ACTIVE:
        assert at_bound.sum() >= N // 2
    else:
        assert sol.x[1:, 1].max() < bound - 1.0
    theta0 = mpc.theta
    scale = np.where(theta0 != 0.0, np.abs(theta0), 1.0)  # relative FD steps: r = 1e-3, −ΔH = 4.9e4 J/mol

    def at(z):
        return mpc.solve(s, theta=theta0 + scale * z, warm_start=sol)

    fd_policy = central_fd(lambda z: at(z).u0, np.zeros_like(theta0), FD_STEP) / scale
    fd_value = central_fd(lambda z: at(z).value, np.zeros_like(theta0), FD_STEP) / scale
    fd_state = central_fd(lambda x: mpc.solve(x, warm_start=sol).u0, s, FD_STEP)
    assert np.abs(fd_policy).max() > 1e-4 and np.abs(fd_state).max() > 1e-2
    errors = (rel_err(mpc.policy_jacobian(sol), fd_policy), rel_err(mpc.value_gradient(sol)[None], fd_value),
              rel_err(mpc.policy_state_jacobian(sol), fd_state))
    assert max(errors) < MAX_REL_ERR, errors


def test_safe_arrhenius_term_is_inactive_where_the_mpc_operates():
    """The MPC's model clips T in exp(−(E/R)/T) to ARRHENIUS_T_RANGE_K: inside that range it equals
    the true system's formula (numpy, no clip), outside it stays finite; along closed-loop episodes
    every predicted temperature lies inside, so the clip leaves those optima unchanged."""
    import casadi as ca

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    ode = ca.Function("ode", [x, u], [cstr.cstr_ode(x, u, cstr.T_FEED_K, cstr.NOMINAL_KINETICS)])
    lo, hi = cstr.ARRHENIUS_T_RANGE_K
    for t in np.linspace(lo, hi, 7):
        state = np.array([0.5, t])
        np.testing.assert_allclose(np.ravel(ode(state, [300.0])),
                                   cstr.cstr_ode(state, np.array([300.0]), cstr.T_FEED_K, cstr.NOMINAL_KINETICS),
                                   rtol=1e-13)
    for t in (-50.0, 0.0, 1e-9, 1e4):  # overflow or division by zero without the clip
        assert np.isfinite(np.ravel(ode([0.5, t], [300.0]))).all()
    mpc = cstr.make_mpc()
    previous = None
    for seed in (1, 2):
        obs, _ = (env := envs.make_env("cstr")).reset(seed=seed)
        for _ in range(cstr.N_STEPS):
            sol = mpc.solve(obs, warm_start=None if previous is None else mpc.shift(previous))
            assert sol.success
            assert lo + 100 < sol.x[:, 1].min() and sol.x[:, 1].max() < hi - 40, sol.x[:, 1]
            previous = sol
            obs, *_ = env.step(sol.u0)
