"""Tests of envs/chain_mass.py: physics, resting configurations, env API and the MPC."""

import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

from envs import chain_mass as cm  # noqa: E402


def true_ode(x, u, w=None):
    return cm.chain_mass_ode(
        x, u, cm.TRUE_K_N_PER_M, cm.TRUE_L_M, cm.TRUE_D_N_S_PER_M, cm.MASS_KG, w
    )


# ------------------------------------------------------------------------------ physics
@pytest.mark.parametrize("n_mass", [3, 4, 5, 6])
def test_state_dimension(n_mass):
    nx = 6 * n_mass - 9
    assert cm.n_states(n_mass) == nx
    assert cm.n_mass_from_nx(nx) == n_mass
    env = cm.ChainMassEnv(n_mass=n_mass)
    assert env.observation_space.shape == (nx,)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (nx,)
    assert cm.chain_mass_ode(obs, np.zeros(3)).shape == (nx,)


def test_ode_matches_hand_computation():
    """n_mass = 3, ball 1 at (0.1, 0, 0) at rest, end at (0.3, 0, 0) moving at (0.5, 0, 0)."""
    x = np.array([0.1, 0, 0, 0.3, 0, 0, 0, 0, 0])
    u = np.array([0.5, 0.2, 0.0])
    w = np.array([0.033, 0.0, 0.0])
    xdot = cm.chain_mass_ode(x, u, k=1.0, l=0.033, d=0.1, m=0.033, w=w)
    f_left = (1 - 0.033 / 0.1) * 0.1  # spring force of link 0 along x [N]
    f_right = (1 - 0.033 / 0.2) * 0.2 + 0.1 * 0.5  # link 1: length 0.2, plus damping
    expected_acc = np.array(
        [(f_right - f_left + 0.033) / 0.033, 0.1 * 0.2 / 0.033, -9.81]
    )
    np.testing.assert_allclose(xdot[:6], [0, 0, 0, 0.5, 0.2, 0.0], atol=1e-15)
    np.testing.assert_allclose(xdot[6:], expected_acc, rtol=1e-12)


def test_ode_symbolic_equals_numeric_and_anisotropic_params():
    n_mass = 4
    rng = np.random.default_rng(0)
    x_val = cm.reference_state(n_mass) + 0.05 * rng.standard_normal(cm.n_states(n_mass))
    u_val = np.array([0.3, -0.2, 0.1])
    k = 1 + 0.3 * rng.random((n_mass - 1, 3))
    w_val = 0.02 * rng.standard_normal(3 * (n_mass - 2))
    x, u, w = ca.SX.sym("x", x_val.size), ca.SX.sym("u", 3), ca.SX.sym("w", w_val.size)
    k_sym = ca.SX.sym("k", n_mass - 1, 3)
    expr = cm.chain_mass_ode(x, u, k_sym, cm.TRUE_L_M, 0.1, [0.03, 0.04], w)
    f = ca.Function("f", [x, u, k_sym, w], [expr])
    symbolic = np.asarray(f(x_val, u_val, k, w_val)).ravel()
    numeric = cm.chain_mass_ode(x_val, u_val, k, cm.TRUE_L_M, 0.1, [0.03, 0.04], w_val)
    np.testing.assert_allclose(symbolic, numeric, rtol=1e-13, atol=1e-13)
    # link parameters given flattened row-major are the same as (n_links, 3)
    np.testing.assert_allclose(
        cm.chain_mass_ode(x_val, u_val, k.ravel(), cm.TRUE_L_M, 0.1, [0.03, 0.04], w_val),
        numeric,
        rtol=1e-14,
    )
    # the stiffness of the last link, y axis, matters (anisotropy is not averaged away)
    k2 = k.copy()
    k2[-1, 1] += 0.5
    changed = cm.chain_mass_ode(x_val, u_val, k2, cm.TRUE_L_M, 0.1, [0.03, 0.04], w_val)
    assert abs(changed[-2] - numeric[-2]) > 1e-3  # y acceleration of the last free ball


def test_env_step_is_rk4_of_true_ode():
    env = cm.ChainMassEnv(n_mass=4)
    s, _ = env.reset(seed=3)
    a = np.array([0.5, -1.0, 0.25])
    s_next, _, _, _, info = env.step(a)
    w = info["disturbance"]
    assert w.shape == (6,) and 0 < np.max(np.abs(w)) <= cm.TRUE_W_MAX_N
    expected = cm.rk4(lambda x, u: true_ode(x, u, w), s, a, cm.DT_S, cm.N_SUBSTEPS_TRUE)
    np.testing.assert_allclose(s_next, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(s_next[6:9] - s[6:9], cm.DT_S * a, atol=1e-14)  # end ball


# ------------------------------------------------------------------- resting configurations
@pytest.mark.parametrize("n_mass", [3, 4, 5, 6])
def test_resting_configurations_have_zero_net_force(n_mass):
    env = cm.ChainMassEnv(n_mass=n_mass)
    n_pos = 3 * (n_mass - 1)
    states = [env.reference_state] + [env.reset(seed=s)[0] for s in range(5)]
    for x in states:
        xdot = true_ode(x, np.zeros(3))
        assert np.linalg.norm(xdot[n_pos:]) < 1e-8
        assert np.all(x[n_pos:] == 0)
        z = np.r_[0.0, cm.positions(x, n_mass)[:, 2]]  # heights of all balls
        assert np.all(z[1:-1] < 0.5 * (z[:-2] + z[2:]) - 0.05)  # the weight pulls them down
    end = cm.positions(env.reference_state, n_mass)[-1]
    np.testing.assert_array_equal(end, [0.2 * (n_mass - 1), 0, 0])
    # initial end points lie in the box around the reference and differ between seeds
    ends = np.array([cm.positions(x, n_mass)[-1] for x in states[1:]])
    assert np.all(np.abs(ends - end) <= cm.INIT_END_BOX_M)
    assert np.min(np.linalg.norm(ends - end, axis=1)) > 1e-3


def test_rest_configuration_depends_on_parameters():
    end = cm.reference_end_position(3)
    true_rest = cm.resting_state(end, 3)
    nominal_rest = cm.resting_state(end, 3, cm.NOMINAL_K_N_PER_M, cm.NOMINAL_L_M)
    heavy_rest = cm.resting_state(end, 3, m=2 * cm.MASS_KG)
    # a stiffer true spring lifts the free ball: nominal sags more
    assert nominal_rest[2] < true_rest[2] - 0.01
    assert heavy_rest[2] < true_rest[2] - 0.05


# ----------------------------------------------------------------------------------- env
@pytest.mark.parametrize("n_mass", [3, 4])
def test_check_env(n_mass):
    check_env(cm.ChainMassEnv(n_mass=n_mass), skip_render_check=True)


def test_reset_seed_reproducible():
    env1, env2 = cm.ChainMassEnv(n_mass=4), cm.ChainMassEnv(n_mass=4)
    o1, _ = env1.reset(seed=42)
    o2, _ = env2.reset(seed=42)
    np.testing.assert_array_equal(o1, o2)
    a = np.array([0.3, 0.1, -0.2])
    for _ in range(5):
        o1, r1, *_ = env1.step(a)
        o2, r2, *_ = env2.step(a)
    np.testing.assert_array_equal(o1, o2)
    assert r1 == r2
    o3, _ = env1.reset(seed=43)
    assert np.linalg.norm(o3 - env2.reset(seed=42)[0]) > 1e-3


def test_episode_length_reward_and_info():
    env = cm.ChainMassEnv(n_mass=3)
    s, _ = env.reset(seed=0, options={"end_position": cm.reference_end_position(3)})
    np.testing.assert_allclose(s, env.reference_state, atol=1e-12)
    assert env.stage_cost(s, np.zeros(3)) == 0.0
    a = np.array([1.0, 0.0, -1.0])
    expected_first_cost = 0.5 * cm.COST_W_U * 2.0
    for t in range(cm.N_STEPS):
        s_prev = s
        s, reward, terminated, truncated, info = env.step(a if t == 0 else np.zeros(3))
        if t == 0:
            assert info["stage_cost"] == pytest.approx(expected_first_cost, rel=1e-12)
        assert reward == -info["stage_cost"] == -env.stage_cost(s_prev, a if t == 0 else 0 * a)
        assert info["constraint_violation"] == 0.0
        assert not terminated and truncated == (t == cm.N_STEPS - 1)


def test_floor_violation():
    env = cm.ChainMassEnv(n_mass=4, z_min=-0.2)  # reference free balls hang at z = -0.28
    s, _ = env.reset(seed=0, options={"end_position": cm.reference_end_position(4)})
    _, _, _, _, info = env.step(np.zeros(3))
    z_free = cm.positions(s, 4)[:-1, 2]
    assert info["constraint_violation"] == pytest.approx(np.sum(-0.2 - z_free), rel=1e-12)
    assert info["constraint_violation"] > 0.1
    assert info["stage_cost"] == pytest.approx(
        cm.VIOLATION_WEIGHT * info["constraint_violation"], rel=1e-12
    )


def test_nominal_model_differs_from_true_system():
    n_mass = 3
    x_ref = cm.reference_state(n_mass)
    u = np.zeros(3)
    true_next = cm.rk4(true_ode, x_ref, u, cm.DT_S, cm.N_SUBSTEPS_TRUE)
    nominal_next = cm.rk4(cm.chain_mass_ode, x_ref, u, cm.DT_S)  # defaults are nominal
    np.testing.assert_allclose(true_next, x_ref, atol=1e-10)  # true rest stays at rest
    assert np.linalg.norm(nominal_next - true_next) > 0.05  # the nominal ball falls


# ----------------------------------------------------------------------------------- MPC
@pytest.fixture(scope="module")
def mpc_core():
    return pytest.importorskip("mpc_core")


def test_make_mpc_theta_layout(mpc_core):
    nx = cm.n_states(3)
    mpc = cm.make_mpc(n_mass=3, N=5)
    assert mpc.theta_names[0] == "q_diag_0" and mpc.theta_names[-1] == "r_diag_2"
    np.testing.assert_allclose(mpc.theta, np.r_[cm.cost_weights(3)[0], cm.cost_weights(3)[1]])
    assert mpc.theta[0] == cm.COST_W_POS and mpc.theta[nx - 1] == cm.COST_W_VEL
    dense = cm.make_timing_study_mpc(n_mass=4, N=5)
    assert dense.theta.size == cm.n_states(4) ** 2 + 9
    model = cm.make_mpc(n_mass=3, N=5, learn=("k", "l", "d"))
    parts = model.unflatten(model.theta)
    assert set(parts) == {"k", "l", "d"}
    np.testing.assert_allclose(np.reshape(parts["k"], (2, 3)), 1.0)
    np.testing.assert_allclose(np.reshape(parts["l"], (2, 3)), 0.033)
    assert cm.make_mpc(n_mass=3, N=5, learn=("Q", "R", "m")).theta.size == nx + 3 + 1
    with pytest.raises(ValueError, match="unknown"):
        cm.make_mpc(n_mass=3, N=5, learn=("stiffness",))


def test_mpc_solves_from_initial_state(mpc_core):
    env = cm.ChainMassEnv(n_mass=3)
    mpc = cm.make_mpc(n_mass=3)
    s, _ = env.reset(seed=1)
    sol = mpc.solve(s)
    assert sol.success
    assert np.all(np.abs(sol.u0) <= 1.0 + 1e-6)
    assert np.linalg.norm(sol.u0) > 0.05  # the end ball is away from its reference
    np.testing.assert_allclose(sol.x[0], s, atol=1e-6)
    # the prediction follows the nominal model
    nominal_next = cm.rk4(cm.chain_mass_ode, s, sol.u[0], cm.DT_S)
    np.testing.assert_allclose(sol.x[1], nominal_next, atol=1e-5)


def test_mpc_mass_parameter_changes_solution_without_rebuild(mpc_core):
    mpc = cm.make_mpc(n_mass=4, N=10)
    s = cm.resting_state(cm.reference_end_position(4) + 0.1, 4)
    x_ref = cm.reference_state(4)
    light = mpc.solve(s, p={"x_ref": x_ref, "m": np.array([0.033, 0.033])})
    heavy = mpc.solve(s, p={"x_ref": x_ref, "m": np.array([0.033, 0.066])})
    assert light.success and heavy.success
    assert np.linalg.norm(light.x[1:, 5] - heavy.x[1:, 5]) > 1e-3  # z of the 2nd free ball


def test_mpc_closed_loop_lowers_cost(mpc_core):
    env = cm.ChainMassEnv(n_mass=3)
    mpc = cm.make_mpc(n_mass=3)
    s, _ = env.reset(seed=1)
    costs, warm = [], None
    for _ in range(30):
        sol = mpc.solve(s, warm_start=warm)
        assert sol.success
        warm = sol
        s, _, _, _, info = env.step(sol.u0)
        costs.append(info["stage_cost"])
    assert costs[0] > 0.05
    assert np.mean(costs[-5:]) < 0.05 * costs[0]
