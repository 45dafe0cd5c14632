"""cartpole: the nonlinear swing-up task and its imperfect MPC."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from gymnasium.utils.env_checker import check_env

import envs
from envs import cartpole


def closed_loop(mpc, seed: int, steps: int = cartpole.N_STEPS) -> tuple[float, int, list]:
    """(return, steps with |θ| < 0.2 rad, visited states) of the MPC on the true cart-pole."""
    env = envs.make_env("cartpole")
    obs, _ = env.reset(seed=seed)
    total, upright, previous, states = 0.0, 0, None, []
    for _ in range(steps):
        states.append(obs)
        sol = mpc.solve(obs, warm_start=None if previous is None else mpc.shift(previous))
        assert sol.success, sol.status
        obs, reward, _, _, _ = env.step(sol.u0)
        total += reward
        upright += abs(obs[1]) < 0.2
        previous = sol
    return total, upright, states


def test_env_is_a_valid_seeded_gymnasium_env():
    env = envs.make_env("cartpole")
    check_env(env.unwrapped, skip_render_check=True)
    first, _ = env.reset(seed=2)
    again, _ = env.reset(seed=2)
    np.testing.assert_array_equal(first, again)
    assert abs(abs(first[1]) - np.pi) <= cartpole.INITIAL_ANGLE_SPREAD  # starts hanging


def test_hanging_and_upright_are_equilibria_and_the_model_is_wrong():
    for angle in (0.0, np.pi):
        s = np.array([0.3, angle, 0.0, 0.0])
        np.testing.assert_allclose(cartpole.cartpole_step(s, np.zeros(1), cartpole.TRUE_POLE), s, atol=1e-12)
    s, F = np.array([0.0, 0.5, 0.2, -0.3]), np.array([5.0])
    true_next = cartpole.cartpole_step(s, F, cartpole.TRUE_POLE)
    nominal_next = cartpole.cartpole_step(s, F, cartpole.NOMINAL_POLE)
    assert np.abs(true_next - nominal_next).max() > 1e-2


def test_untrained_mpc_swings_the_true_pole_up_and_balances_it():
    mpc = cartpole.make_mpc(tol=1e-6)
    total, upright, _ = closed_loop(mpc, seed=1)
    assert upright >= 70, upright  # up within the first 30 of 100 steps, and kept there
    assert total > -25.0, total


def test_policy_gradient_matches_finite_differences_mid_swing():
    mpc = cartpole.make_mpc(tol=1e-6)
    _, _, states = closed_loop(mpc, seed=1, steps=30)
    reference = cartpole.make_mpc(tol=1e-11)
    for s in states:  # the first state of the swing with the force inside its bounds
        sol = reference.solve(s)
        if abs(sol.u0[0]) < cartpole.F_MAX_N - 1e-3 and abs(s[1]) > 0.2:
            break
    assert abs(sol.u0[0]) < cartpole.F_MAX_N - 1e-3 and abs(s[1]) > 0.2
    theta, h = reference.theta, 1e-6
    fd = np.zeros((1, theta.size))
    for i in range(theta.size):
        e = np.zeros_like(theta)
        e[i] = h * max(1.0, abs(theta[i]))
        fd[:, i] = (reference.solve(s, theta=theta + e, warm_start=sol).u0
                    - reference.solve(s, theta=theta - e, warm_start=sol).u0) / (2 * e[i])
    assert np.abs(fd).max() > 1e-2
    jac = reference.policy_jacobian(sol)
    assert np.abs(jac - fd).max() <= 1e-4 * np.abs(fd).max()
    loose = mpc.solve(s)  # the scripts' tolerance
    assert np.abs(mpc.policy_jacobian(loose) - fd).max() <= 1e-3 * np.abs(fd).max()
