"""mpc_core: analytic sensitivities against central finite differences, solvers, warm starts,
batches, failures and bad input, on both tasks."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest
import torch

import envs
from envs import chain_mass
from mpc_core import MPC, MPCLayer, ParametricOCP

FD_STEP = 1e-5  # central finite-difference step on θ and s
SOLVER_TOL = 1e-11  # tight NLP tolerance so that FD noise stays ~1e-6
MAX_REL_ERR = 1e-4  # acceptance: max relative error of analytic vs FD derivatives
BOUND_TOL = 1e-7  # |u0 - bound| below this counts as "at the bound"
SLACK_ACTIVE = 1e-6  # a slack above this means a relaxed constraint is active


def rel_err(analytic: np.ndarray, fd: np.ndarray) -> float:
    """‖analytic − fd‖∞ / ‖fd‖∞ (absolute error when the FD result is ~0)."""
    scale = np.abs(fd).max()
    err = np.abs(analytic - fd).max()
    return err / scale if scale > 1e-6 else err


def central_fd(fun, x0: np.ndarray, h: float = FD_STEP) -> np.ndarray:
    """Jacobian (m, n) of fun: R^n -> R^m (or scalar) by central differences."""
    cols = []
    for i in range(x0.size):
        e = np.zeros_like(x0)
        e[i] = h
        cols.append((np.atleast_1d(fun(x0 + e)) - np.atleast_1d(fun(x0 - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def active_set(mpc: MPC, sol) -> dict:
    """Which constraints are active at a solution (tests only: reads the stage indices).

    A relaxed state constraint h - σ ≤ 0 (stages 1..N) counts as active when it holds with
    equality and a multiplier above SLACK_ACTIVE, whether its slack σ is zero or not."""
    prob = mpc._problems[sol.kind]
    lb, ub = mpc.ocp.u_lb, mpc.ocp.u_ub
    at_bound = bool(np.any(np.abs(sol.u0 - lb) < BOUND_TOL) or np.any(np.abs(sol.u0 - ub) < BOUND_TOL))
    rows = np.concatenate([prob.idx_h[1:].ravel(), prob.idx_hN])
    g = np.asarray(prob.constraints(sol.w, sol.P)[0]).ravel()[rows]
    active = (sol.lam_g[rows] > SLACK_ACTIVE) & (np.abs(g) < BOUND_TOL)
    return {"input_bound": at_bound, "state_constraint": bool(np.any(active))}


# ---- the test problems --------------------------------------------------------------------

LINEAR_CASES = {
    # name: (state, θ overrides, expected active set)
    "nothing_active": ([0.3, 0.0], {}, {"input_bound": False, "state_constraint": False}),
    "input_bound": ([0.3, 0.8], {}, {"input_bound": True, "state_constraint": False}),
    "state_constraint": ([0.3, -0.4], {}, {"input_bound": False, "state_constraint": True}),
    "both": ([0.9, 0.9], {}, {"input_bound": True, "state_constraint": True}),
    # a model bias that drives x_0 towards its lower bound 0
    "state_constraint_biased_model": ([0.6, 0.0], {"b": [-0.05, 0.0]}, {"input_bound": False, "state_constraint": True}),
}

CHAIN_FLOOR_M = -0.05  # relaxed floor z ≥ z_min for the free ball in the chain tests
CHAIN_CASES = {
    # name: (z_min, end-ball offset, expected active set)
    "nothing_active": (None, 0.02, {"input_bound": False, "state_constraint": False}),
    "input_bound": (None, 0.3, {"input_bound": True, "state_constraint": False}),
    # the floor is active and one input component is at its bound, the others interior
    "floor_and_input_bound": (CHAIN_FLOOR_M, 0.05, {"input_bound": True, "state_constraint": True}),
}


@pytest.fixture(scope="module")
def linear_mpc() -> MPC:
    return envs.make_mpc("linear_system", N=20, tol=SOLVER_TOL)


@pytest.fixture(scope="module")
def chain_mpcs() -> dict:
    """n_mass 3, N 10, θ = diagonal cost weights and link stiffness; with/without floor."""
    return {z: envs.make_mpc("chain_mass", n_mass=3, N=10, learn=("Q", "R", "k"), z_min=z, tol=SOLVER_TOL)
            for z in (None, CHAIN_FLOOR_M)}


def chain_state(offset: float) -> np.ndarray:
    """The reference resting state with the end ball displaced by `offset` in every axis.

    The hanging free ball stays where it is, so its z lies below CHAIN_FLOOR_M."""
    x = chain_mass.reference_state(3).copy()
    x[3:6] += offset
    return x


def linear_case(mpc: MPC, name: str):
    s, overrides, expected = LINEAR_CASES[name]
    theta = mpc.unflatten(mpc.theta)
    theta.update({k: np.asarray(v, float) for k, v in overrides.items()})
    return np.array(s, float), mpc._parse_theta(theta), expected


def chain_case(mpcs: dict, name: str):
    z_min, offset, expected = CHAIN_CASES[name]
    mpc = mpcs[z_min]
    return mpc, chain_state(offset), mpc.theta, expected


def check_all_derivatives(mpc: MPC, s: np.ndarray, theta: np.ndarray, expected: dict) -> None:
    sol = mpc.solve(s, theta=theta)
    assert sol.success, sol.status
    assert active_set(mpc, sol) == expected

    def policy(th):
        out = mpc.solve(s, theta=th, warm_start=sol)
        assert out.success
        return out.u0

    def value(th, action=None):
        out = mpc.solve(s, theta=th, action=action, warm_start=sol)
        assert out.success
        return out.value

    jac_fd = central_fd(policy, theta)
    assert rel_err(mpc.policy_jacobian(sol), jac_fd) <= MAX_REL_ERR
    v = np.linspace(1.0, -0.5, mpc.nu)
    assert rel_err(mpc.policy_vjp(sol, v), v @ jac_fd) <= MAX_REL_ERR
    jac_s_fd = central_fd(lambda x: mpc.solve(x, theta=theta, warm_start=sol).u0, s)
    assert rel_err(mpc.policy_state_jacobian(sol), jac_s_fd) <= MAX_REL_ERR
    vjp_theta, vjp_s = mpc.policy_vjps(sol, v)
    assert rel_err(vjp_theta, v @ jac_fd) <= MAX_REL_ERR and rel_err(vjp_s, v @ jac_s_fd) <= MAX_REL_ERR
    assert rel_err(mpc.value_gradient(sol), central_fd(value, theta)[0]) <= MAX_REL_ERR

    # Q-problem at an action away from π(s), inside the bounds
    action = np.clip(sol.u0 * 0.5 + 0.1, mpc.ocp.u_lb, mpc.ocp.u_ub)
    q_sol = mpc.solve(s, theta=theta, action=action, warm_start=sol)
    assert q_sol.success
    q_fd = central_fd(lambda th: value(th, action), theta)[0]
    assert rel_err(mpc.value_gradient(q_sol), q_fd) <= MAX_REL_ERR
    ds_fd = central_fd(lambda x: mpc.solve(x, theta=theta, action=action, warm_start=q_sol).value, s)[0]
    assert rel_err(mpc.value_state_gradient(q_sol), ds_fd) <= MAX_REL_ERR
    da_fd = central_fd(lambda a: mpc.solve(s, theta=theta, action=a, warm_start=q_sol).value, action)[0]
    if not active_set(mpc, sol)["input_bound"]:  # ∂Q/∂a is one-sided at a bound
        assert rel_err(mpc.value_action_gradient(q_sol), da_fd) <= MAX_REL_ERR


@pytest.mark.parametrize("case", list(LINEAR_CASES))
def test_linear_system_derivatives_match_finite_differences(linear_mpc, case):
    s, theta, expected = linear_case(linear_mpc, case)
    check_all_derivatives(linear_mpc, s, theta, expected)


@pytest.mark.parametrize("case", list(CHAIN_CASES))
def test_chain_mass_derivatives_match_finite_differences(chain_mpcs, case):
    mpc, s, theta, expected = chain_case(chain_mpcs, case)
    check_all_derivatives(mpc, s, theta, expected)


@pytest.mark.parametrize("task", ["linear_system", "chain_mass"])
def test_mpc_layer_backward_matches_finite_differences(linear_mpc, chain_mpcs, task):
    if task == "linear_system":
        mpc = linear_mpc
        obs = np.array([LINEAR_CASES["state_constraint"][0], LINEAR_CASES["both"][0]])
    else:
        mpc = chain_mpcs[CHAIN_FLOOR_M]
        obs = np.stack([chain_state(0.05), chain_state(1.0)])
    layer = MPCLayer(mpc)
    theta0 = mpc.theta
    weights = torch.linspace(1.0, 2.0, mpc.nu, dtype=torch.float64)
    actions = np.clip(np.full((2, mpc.nu), 0.2), mpc.ocp.u_lb, mpc.ocp.u_ub)

    losses = {
        "policy": lambda th: (layer(torch.as_tensor(obs), theta=th) * weights).sum(),
        "q_value": lambda th: (layer.q_value(torch.as_tensor(obs), torch.as_tensor(actions), theta=th) ** 2).sum(),
        "value": lambda th: layer.value(torch.as_tensor(obs), theta=th).sum(),
    }
    for name, loss_fn in losses.items():
        theta = torch.tensor(theta0, requires_grad=True)
        loss_fn(theta).backward()
        assert layer.n_failed == 0
        fd = central_fd(lambda th: loss_fn(torch.as_tensor(th)).item(), theta0)[0]
        assert rel_err(theta.grad.numpy(), fd) <= MAX_REL_ERR, name

    # gradients of V and of the policy w.r.t. the observation
    obs_t = torch.tensor(obs, requires_grad=True)
    layer.value(obs_t).sum().backward()
    fd_obs = central_fd(lambda x: layer.value(torch.as_tensor(x.reshape(obs.shape))).sum().item(), obs.ravel())[0]
    assert rel_err(obs_t.grad.numpy().ravel(), fd_obs) <= MAX_REL_ERR
    obs_t = torch.tensor(obs, requires_grad=True)
    (layer(obs_t) * weights).sum().backward()
    fd_obs = central_fd(lambda x: (layer(torch.as_tensor(x.reshape(obs.shape))) * weights).sum().item(), obs.ravel())[0]
    assert np.abs(fd_obs).max() > 1e-3  # the test point's policy moves with the state
    assert rel_err(obs_t.grad.numpy().ravel(), fd_obs) <= MAX_REL_ERR


def test_value_is_the_objective_at_a_known_optimum():
    """A one-step scalar problem with a closed-form optimum: min (x1 - θ)² + r u², x1 = x0 + u."""
    x, u, th = (casadi_sym(n) for n in ("x", "u", "th"))
    r = 0.5
    ocp = ParametricOCP(x=x, u=u, theta={"th": th}, dynamics=x + u, stage_cost=r * u**2,
                        terminal_cost=(x - th) ** 2, u_lb=[-10], u_ub=[10], N=1, gamma=1.0)
    mpc = MPC(ocp, {"th": [2.0]}, tol=1e-12)
    sol = mpc.solve([0.5])
    u_star = (2.0 - 0.5) / (1 + r)  # d/du [(x0 + u - θ)² + r u²] = 0
    assert sol.u0[0] == pytest.approx(u_star, abs=1e-8)
    assert sol.value == pytest.approx((0.5 + u_star - 2.0) ** 2 + r * u_star**2, abs=1e-8)
    assert mpc.policy_jacobian(sol)[0, 0] == pytest.approx(1 / (1 + r), abs=1e-8)


def casadi_sym(name: str):
    import casadi as ca

    return ca.SX.sym(name, 1)


# ---- solvers, warm starts, batches ----------------------------------------------------------


@pytest.mark.parametrize("task", ["linear_system", "chain_mass"])
def test_ipopt_and_fatrop_agree(task):
    kwargs = {"N": 20} if task == "linear_system" else {"N": 10, "n_mass": 3, "z_min": CHAIN_FLOOR_M}
    states = ([np.array(c[0]) for c in LINEAR_CASES.values()] if task == "linear_system"
              else [chain_state(0.02), chain_state(1.0), chain_state(-0.1)])
    ipopt = envs.make_mpc(task, solver="ipopt", tol=1e-10, **kwargs)
    fatrop = envs.make_mpc(task, solver="fatrop", tol=1e-10, fallback=False, **kwargs)
    for s in states:
        a, b = ipopt.solve(s), fatrop.solve(s)
        assert a.success and b.success, (a.status, b.status)
        assert np.abs(a.u0 - b.u0).max() < 1e-6
        assert abs(a.value - b.value) < 1e-6 * max(1.0, abs(a.value))
        assert np.abs(ipopt.policy_jacobian(a) - fatrop.policy_jacobian(b)).max() < 1e-4


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_q_solve_at_policy_warm_started_from_v_takes_almost_no_iterations(chain_mpcs, solver):
    mpc = envs.make_mpc("chain_mass", n_mass=3, N=10, solver=solver, fallback=False)
    for s in (chain_state(0.02), chain_state(1.0)):
        v = mpc.solve(s)
        q = mpc.solve(s, action=v.u0, warm_start=v)
        assert v.success and q.success
        assert q.iterations <= 2 < v.iterations
        assert q.value == pytest.approx(v.value, rel=1e-6, abs=1e-8)


def test_shifted_warm_start_saves_iterations_in_closed_loop():
    env = envs.make_env("chain_mass", n_mass=3)
    mpc = envs.make_mpc("chain_mass", n_mass=3, N=10)
    s, _ = env.reset(seed=3)
    sol = mpc.solve(s)
    cold_its, warm_its = [], []
    for _ in range(15):
        s, *_ = env.step(sol.u0)
        cold_its.append(mpc.solve(s).iterations)
        sol = mpc.solve(s, warm_start=mpc.shift(sol))
        assert sol.success
        warm_its.append(sol.iterations)
    assert np.mean(warm_its) < 0.8 * np.mean(cold_its)


@pytest.mark.parametrize("workers", [1, 2])
def test_solve_batch_equals_sequential(linear_mpc, workers):
    rng = np.random.default_rng(0)
    S = rng.uniform([-0.2, -1.0], [1.2, 1.0], size=(6, 2))
    actions = rng.uniform(-1, 1, size=(6, 1))
    seq_v = [linear_mpc.solve(s) for s in S]
    seq_q = [linear_mpc.solve(s, action=a, warm_start=v) for s, a, v in zip(S, actions, seq_v)]
    bat_v = linear_mpc.solve_batch(S, workers=workers)
    bat_q = linear_mpc.solve_batch(S, actions=actions, warm_starts=seq_v, workers=workers)
    linear_mpc.close()
    for seq, bat in ((seq_v, bat_v), (seq_q, bat_q)):
        for a, b in zip(seq, bat):
            assert a.success == b.success
            np.testing.assert_allclose(a.u0, b.u0, atol=1e-12)
            assert a.value == pytest.approx(b.value, abs=1e-12)
            np.testing.assert_allclose(linear_mpc.value_gradient(a), linear_mpc.value_gradient(b), atol=1e-10)


# ---- failures and bad input -------------------------------------------------------------------


def test_failed_solve_returns_clipped_input_and_zero_gradients():
    mpc = envs.make_mpc("chain_mass", n_mass=3, N=10, max_iter=1)
    sol = mpc.solve(chain_state(1.0))
    assert not sol.success
    assert np.all(sol.u0 >= mpc.ocp.u_lb) and np.all(sol.u0 <= mpc.ocp.u_ub)
    assert not np.any(mpc.value_gradient(sol))
    assert not np.any(mpc.policy_jacobian(sol))
    assert not np.any(mpc.policy_vjp(sol, np.ones(3)))

    layer = MPCLayer(mpc)
    obs = torch.as_tensor(np.stack([chain_state(1.0), chain_state(0.5)]))
    a = layer(obs)
    assert layer.n_failed == 2 and torch.all(a.abs() <= 1.0)
    a.sum().backward()
    assert torch.all(torch.isfinite(layer.theta.grad)) and not torch.any(layer.theta.grad)


def test_bad_input_raises_with_a_clear_message(linear_mpc):
    s = np.array([0.5, 0.5])
    with pytest.raises(ValueError, match="state s has shape"):
        linear_mpc.solve(np.zeros(3))
    with pytest.raises(ValueError, match="state s contains NaN"):
        linear_mpc.solve(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="theta has shape"):
        linear_mpc.solve(s, theta=np.zeros(3))
    with pytest.raises(ValueError, match="theta contains NaN"):
        linear_mpc.solve(s, theta=np.full(linear_mpc.n_theta, np.inf))
    with pytest.raises(ValueError, match="unknown theta names \\['C'\\]"):
        linear_mpc.solve(s, theta={"C": 1.0})
    with pytest.raises(ValueError, match="theta\\['A'\\] has shape"):
        linear_mpc.solve(s, theta={"A": np.zeros(3)})
    with pytest.raises(ValueError, match="action has shape"):
        linear_mpc.solve(s, action=np.zeros(2))
    with pytest.raises(ValueError, match="outside the input bounds"):
        linear_mpc.solve(s, action=np.array([3.0]))
    with pytest.raises(ValueError, match="S has shape"):
        linear_mpc.solve_batch(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="unknown solver 'snopt'; known solvers: auto, ipopt, fatrop"):
        envs.make_mpc("linear_system", solver="snopt")
    with pytest.raises(ValueError, match="unknown env 'pendulum'; known envs: linear_system, chain_mass, hvac, cartpole"):
        envs.make_env("pendulum")
    with pytest.raises(ValueError, match="unknown env"):
        envs.make_mpc("pendulum")


# ---- envs ---------------------------------------------------------------------------------------


def test_linear_system_env_is_a_valid_seeded_gymnasium_env():
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    check_env(envs.make_env("linear_system").unwrapped)
    trajectories = []
    for _ in range(2):
        env = gymnasium.make("linear_system")
        obs, _ = env.reset(seed=7)
        traj = [obs]
        for _ in range(5):
            obs, reward, terminated, truncated, info = env.step(np.array([0.1]))
            traj.append(obs)
            assert reward == pytest.approx(-info["stage_cost"])
        trajectories.append(np.array(traj))
    np.testing.assert_array_equal(trajectories[0], trajectories[1])
    # the disturbance is random: another seed gives another trajectory
    env = envs.make_env("linear_system")
    env.reset(seed=8)
    assert not np.allclose(env.step(np.array([0.1]))[0], trajectories[0][1])


@pytest.mark.parametrize("solver,jit", [("sqp_hpipm", False), ("ipopt", True), ("sqp_hpipm", True),
                                        ("sqp_hpipm_direct", True)])
def test_fast_options_derivatives_match_finite_differences(solver, jit):
    """The structured SQPs and the compiled stage functions give the same, correct derivatives."""
    # the SQPs take no terminal constraints, so they get the chain without the floor
    case = "input_bound" if solver.startswith("sqp_hpipm") else "floor_and_input_bound"
    z_min, offset, expected = CHAIN_CASES[case]
    mpc = envs.make_mpc("chain_mass", n_mass=3, N=10, learn=("Q", "R", "k"), z_min=z_min,
                        tol=SOLVER_TOL, solver=solver, jit=jit, fallback=False)
    check_all_derivatives(mpc, chain_state(offset), mpc.theta, expected)
    linear = envs.make_mpc("linear_system", N=20, tol=SOLVER_TOL, solver=solver, jit=jit, fallback=False)
    s, theta, expected = linear_case(linear, "state_constraint")
    check_all_derivatives(linear, s, theta, expected)


@pytest.mark.parametrize("solver", ["sqp_hpipm", "sqp_hpipm_direct"])
def test_sqp_hpipm_rejects_terminal_constraints(solver):
    with pytest.raises(ValueError, match=f"'{solver}' does not support terminal constraints"):
        envs.make_mpc("chain_mass", n_mass=3, N=10, z_min=CHAIN_FLOOR_M, solver=solver)
