"""Per-sample θ in MPC.solve_batch and MPCLayer (issue 27): `layer(obs, theta=theta)` with θ of
shape (B, n_theta) solves sample i at θ_i, and the backward gives row i = v_iᵀ∂π(s_i; θ_i)/∂θ_i
(and v_i ∇θQ, v_i ∇θV for the value paths), as an actor whose θ a network outputs needs.

Checked on closed-loop states of linear_system and cstr (the env rolled with the MPC), two of
them moved onto and to within 1e-4 of a state bound, each sample at its own θ: the forward
against solving each sample alone, the gradients against central differences of an independent
MPC solved tightly (IPOPT at tol 1e-12); one θ (n_theta,) for the batch against the per-sample
path with θ repeated; warm starts; and the errors of bad θ.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import dataclasses

import numpy as np
import pytest
import torch

import envs
from envs import cstr, linear_system
from mpc_core import FORK_AVAILABLE, PROCESS_MIN_ITEMS, MPC, MPCLayer

HORIZON = 10  # N of both tasks' MPCs (short: the finite differences re-solve every sample 4·n_theta times)
LAYER_TOL = 1e-10  # NLP tolerance of the layer's MPC (its default solver)
REFERENCE_TOL = 1e-12  # IPOPT tolerance of the finite-difference reference
FD_STEP = 1e-6  # central-difference step on θ_j, times max(|θ_j|, 1) (cstr's θ spans 1e-3 to 5e4)
MAX_REL_ERR = 1e-4  # analytic vs finite differences, relative to the largest FD entry of the row
THETA_SPREAD = 0.005  # θ_i = θ0 (1 + THETA_SPREAD·U(-1, 1)) per entry (zero entries: ± THETA_SPREAD)
CLOSED_LOOP_STEPS = 8  # env steps of the rollout that gives the states
# the state bound each task's states are moved onto: (state index, bound, direction into the feasible side)
STATE_BOUNDS = {"linear_system": (0, 0.0, +1.0), "cstr": (1, cstr.T_MAX_K, -1.0)}
NEAR_BOUND = 5e-5  # distance of the "near the bound" state from it (inside)


@dataclasses.dataclass
class Case:
    """One task's batch: the layer's MPC, the reference MPC, states S (B, nx), per-sample θ
    (B, n_theta), Q-actions (B, nu) and cotangents of the actions (B, nu)."""

    task: str
    mpc: MPC
    reference: MPC
    S: np.ndarray
    thetas: np.ndarray
    actions: np.ndarray
    cotangents: np.ndarray


def closed_loop_states(task: str, mpc: MPC) -> np.ndarray:
    """States visited by the env under the MPC (seed 0), CLOSED_LOOP_STEPS of them."""
    env = envs.make_env(task)
    obs, _ = env.reset(seed=0)
    states, warm = [], None
    for _ in range(CLOSED_LOOP_STEPS):
        states.append(obs)
        sol = mpc.solve(obs, warm_start=warm)
        obs, *_ = env.step(sol.u0)
        warm = mpc.shift(sol)
    return np.array(states)


def make_case(task: str) -> Case:
    mpc = envs.make_mpc(task, N=HORIZON, tol=LAYER_TOL)
    reference = envs.make_mpc(task, N=HORIZON, solver="ipopt", tol=REFERENCE_TOL)
    visited = closed_loop_states(task, mpc)
    index, bound, inward = STATE_BOUNDS[task]
    on_bound, near_bound = visited[-1].copy(), visited[-1].copy()
    on_bound[index] = bound
    near_bound[index] = bound + inward * NEAR_BOUND
    S = np.vstack([visited[[1, 4, 7]], on_bound, near_bound])
    rng = np.random.default_rng(7)
    theta0 = mpc.theta
    spread = THETA_SPREAD * np.where(theta0 != 0, np.abs(theta0), 1.0)
    thetas = theta0 + spread * rng.uniform(-1, 1, (len(S), mpc.n_theta))
    u_lb, u_ub = mpc.ocp.u_lb, mpc.ocp.u_ub
    actions = u_lb + (u_ub - u_lb) * rng.uniform(0.2, 0.8, (len(S), mpc.nu))
    actions[0] = u_ub  # a Q-action on the input bound
    return Case(task, mpc, reference, S, thetas, actions, rng.standard_normal((len(S), mpc.nu)))


@pytest.fixture(scope="module", params=["linear_system", "cstr"])
def case(request) -> Case:
    return make_case(request.param)


def fd_step(theta: np.ndarray) -> np.ndarray:
    return FD_STEP * np.maximum(np.abs(theta), 1.0)


def central_fd(fun, theta: np.ndarray) -> np.ndarray:
    """Jacobian (m, n_theta) of fun: θ -> (m,) by central differences with steps fd_step(θ)."""
    steps, cols = fd_step(theta), []
    for j, h in enumerate(steps):
        e = np.zeros_like(theta)
        e[j] = h
        cols.append((np.atleast_1d(fun(theta + e)) - np.atleast_1d(fun(theta - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def rel_err(analytic: np.ndarray, fd: np.ndarray) -> float:
    return float(np.abs(analytic - fd).max() / max(np.abs(fd).max(), 1e-6))


def reference_derivatives(case: Case, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample i's (∂π/∂θ (nu, n_theta), ∇θV (n_theta,), ∇θQ (n_theta,)) at θ_i, by central
    differences of the reference MPC."""
    s, a = case.S[i], case.actions[i]

    def outputs(theta: np.ndarray) -> np.ndarray:
        sol_v, sol_q = case.reference.solve(s, theta=theta), case.reference.solve(s, theta=theta, action=a)
        assert sol_v.success and sol_q.success
        return np.concatenate([sol_v.u0, [sol_v.value, sol_q.value]])

    jac = central_fd(outputs, case.thetas[i])
    nu = case.mpc.nu
    return jac[:nu], jac[nu], jac[nu + 1]


def per_sample_gradients(layer: MPCLayer, case: Case, thetas: torch.Tensor | None = None) -> dict:
    """Actions and θ-gradients of the three paths with θ (B, n_theta) (or the tensor given):
    the policy's of Σ_i v_i·a_i, Q's and V's of Σ_i w_i·Q_i, Σ_i w_i·V_i (w_i = i + 1)."""
    obs, weights = torch.as_tensor(case.S), torch.arange(1.0, len(case.S) + 1, dtype=torch.float64)
    out = {}
    losses = {
        "policy": lambda th: (layer(obs, theta=th) * torch.as_tensor(case.cotangents)).sum(),
        "q_value": lambda th: (layer.q_value(obs, torch.as_tensor(case.actions), theta=th) * weights).sum(),
        "value": lambda th: (layer.value(obs, theta=th) * weights).sum(),
    }
    for name, loss in losses.items():
        theta = (torch.tensor(case.thetas) if thetas is None else thetas.detach().clone()).requires_grad_()
        loss(theta).backward()
        assert layer.n_failed == 0, name
        out[name] = theta.grad.numpy().copy()
        out[name + "_solutions"] = layer.last_solutions
    return out


# ---- (1) the forward solves each sample at its own θ -------------------------------------------


def test_per_sample_forward_equals_solving_each_sample_alone(case):
    layer = MPCLayer(case.mpc)
    actions = layer(torch.as_tensor(case.S), theta=torch.as_tensor(case.thetas)).numpy()
    alone = np.array([case.mpc.solve(s, theta=th).u0 for s, th in zip(case.S, case.thetas)])
    np.testing.assert_array_equal(actions, alone)
    values = layer.value(torch.as_tensor(case.S), theta=torch.as_tensor(case.thetas)).numpy()
    np.testing.assert_array_equal(values, [case.mpc.solve(s, theta=th).value for s, th in zip(case.S, case.thetas)])
    q_values = layer.q_value(torch.as_tensor(case.S), torch.as_tensor(case.actions),
                             theta=torch.as_tensor(case.thetas)).numpy()
    np.testing.assert_array_equal(q_values, [case.mpc.solve(s, theta=th, action=a).value
                                             for s, th, a in zip(case.S, case.thetas, case.actions)])
    # the θs differ enough that solving every sample at one θ would be caught
    shared = layer(torch.as_tensor(case.S), theta=torch.as_tensor(case.thetas[0])).numpy()
    assert np.abs(shared[1:] - actions[1:]).max() > 1e-4


@pytest.fixture(scope="module")
def linear_batch() -> tuple[MPC, np.ndarray, np.ndarray, np.ndarray]:
    """linear_system, a batch large enough for two worker processes: (mpc, S, θ (B, n_theta), V (B, nu))."""
    mpc = envs.make_mpc("linear_system", N=HORIZON, tol=LAYER_TOL)
    rng = np.random.default_rng(11)
    B = 2 * PROCESS_MIN_ITEMS
    S = rng.uniform(linear_system.S_LB, linear_system.S_UB, (B, mpc.nx))
    thetas = mpc.theta + THETA_SPREAD * rng.uniform(-1, 1, (B, mpc.n_theta))
    yield mpc, S, thetas, rng.standard_normal((B, mpc.nu))
    mpc.close()


@pytest.mark.parametrize("backend", ["threads", "processes"])
def test_per_sample_theta_on_both_parallel_backends(linear_batch, backend):
    """Two workers on threads and on worker processes: solutions and per-sample gradients equal
    the samples solved and differentiated one by one in this process."""
    if backend == "processes" and not FORK_AVAILABLE:
        pytest.skip("worker processes need fork")
    mpc, S, thetas, V = linear_batch
    sols = mpc.solve_batch(S, theta=thetas, workers=2, backend=backend)
    alone = [mpc.solve(s, theta=th) for s, th in zip(S, thetas)]
    np.testing.assert_array_equal([s.u0 for s in sols], [s.u0 for s in alone])
    np.testing.assert_array_equal([s.P for s in sols], [s.P for s in alone])

    layer = MPCLayer(mpc, workers=2, backend=backend)
    theta = torch.tensor(thetas, requires_grad=True)
    (layer(torch.as_tensor(S), theta=theta) * torch.as_tensor(V)).sum().backward()
    if backend == "processes":
        assert mpc._processes is not None  # the batch did go to a worker process
    expected = np.array([mpc.policy_vjp(sol, v) for sol, v in zip(alone, V)])
    np.testing.assert_allclose(theta.grad.numpy(), expected, rtol=1e-10, atol=1e-12)


# ---- (2) per-sample gradients against central differences ----------------------------------------


def test_per_sample_gradients_match_finite_differences(case):
    """Row i of θ.grad is v_iᵀ∂π/∂θ, w_i ∇θQ, w_i ∇θV at (s_i, θ_i), on closed-loop states and
    on and near a state bound."""
    grads = per_sample_gradients(MPCLayer(case.mpc), case)
    checked_policy = 0
    for i in range(len(case.S)):
        jac_pi, grad_v, grad_q = reference_derivatives(case, i)
        weight = i + 1.0
        fd_policy = case.cotangents[i] @ jac_pi
        assert rel_err(grads["policy"][i], fd_policy) <= MAX_REL_ERR, (case.task, i, grads["policy"][i], fd_policy)
        assert rel_err(grads["value"][i], weight * grad_v) <= MAX_REL_ERR, (case.task, i)
        assert rel_err(grads["q_value"][i], weight * grad_q) <= MAX_REL_ERR, (case.task, i)
        assert np.abs(grad_v).max() > 1e-3 and np.abs(grad_q).max() > 1e-3  # real derivatives, not zeros
        checked_policy += np.abs(fd_policy).max() > 1e-2  # u0 moves with θ (not at an input bound)
    assert checked_policy >= 3
    on_bound, near_bound = case.S[3], case.S[4]
    index, bound, _ = STATE_BOUNDS[case.task]
    assert on_bound[index] == bound and 0 < abs(near_bound[index] - bound) <= 1e-4


def test_theta_from_a_network_gets_its_gradient(case):
    """The FOP actor's chain: θ = θ0 + W·obs from a linear layer; W.grad = Σ_i (row i of θ.grad) obs_iᵀ."""
    net = torch.nn.Linear(case.mpc.nx, case.mpc.n_theta, dtype=torch.float64)
    with torch.no_grad():
        net.weight.normal_(0.0, 1e-4)
        net.bias.copy_(torch.as_tensor(case.mpc.theta))
    obs = torch.as_tensor(case.S)
    layer = MPCLayer(case.mpc)
    (layer(obs, theta=net(obs)) * torch.as_tensor(case.cotangents)).sum().backward()
    theta = net(obs).detach().requires_grad_()
    (layer(obs, theta=theta) * torch.as_tensor(case.cotangents)).sum().backward()
    np.testing.assert_allclose(net.weight.grad.numpy(), theta.grad.numpy().T @ case.S, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(net.bias.grad.numpy(), theta.grad.numpy().sum(axis=0), rtol=1e-10, atol=1e-14)


# ---- (3) one θ for the batch: unchanged ---------------------------------------------------------


def test_one_theta_for_the_batch_is_the_sum_of_the_per_sample_rows(case):
    theta0 = torch.as_tensor(case.thetas[2])
    repeated = per_sample_gradients(MPCLayer(case.mpc), case, theta0.repeat(len(case.S), 1))
    shared = per_sample_gradients(MPCLayer(case.mpc), case, theta0)
    for name in ("policy", "q_value", "value"):
        assert shared[name].shape == (case.mpc.n_theta,)
        assert repeated[name].shape == (len(case.S), case.mpc.n_theta)
        np.testing.assert_allclose(shared[name], repeated[name].sum(axis=0), rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal([s.u0 for s in shared[name + "_solutions"]],
                                      [s.u0 for s in repeated[name + "_solutions"]])
    # and the layer's own θ (nn.Parameter) accumulates the sum, as before
    layer = MPCLayer(case.mpc)
    with torch.no_grad():
        layer.theta.copy_(theta0)
    (layer(torch.as_tensor(case.S)) * torch.as_tensor(case.cotangents)).sum().backward()
    np.testing.assert_allclose(layer.theta.grad.numpy(), repeated["policy"].sum(axis=0), rtol=1e-12, atol=1e-12)


def test_float32_theta_gets_a_float32_gradient(case):
    """A network's θ is float32: the gradient comes back in its dtype and shape."""
    theta = torch.tensor(case.thetas, dtype=torch.float32, requires_grad=True)
    actions = MPCLayer(case.mpc)(torch.as_tensor(case.S), theta=theta)
    (actions * torch.as_tensor(case.cotangents)).sum().backward()
    assert theta.grad.dtype == torch.float32 and theta.grad.shape == (len(case.S), case.mpc.n_theta)


# ---- (4) warm starts ---------------------------------------------------------------------------


def test_warm_starts_with_per_sample_theta(case):
    """Warm starts from the previous call: at the same θ_i the solutions are the same in no more
    iterations; at θ_i moved a little, the solutions of cold solves at the new θ_i in no more
    iterations in total (fewer, unless every solve takes one SQP iteration: a QP)."""
    layer = MPCLayer(case.mpc)
    obs = torch.as_tensor(case.S)
    cold = layer(obs, theta=torch.as_tensor(case.thetas)).numpy()
    cold_solutions = layer.last_solutions
    warm = layer(obs, theta=torch.as_tensor(case.thetas), warm_starts=cold_solutions).numpy()
    np.testing.assert_allclose(warm, cold, atol=1e-6 * np.abs(case.mpc.ocp.u_ub - case.mpc.ocp.u_lb).max())
    assert all(w.iterations <= c.iterations for w, c in zip(layer.last_solutions, cold_solutions))

    moved = case.thetas * (1 + 1e-3)
    layer(obs, theta=torch.as_tensor(moved))
    cold_iterations = sum(s.iterations for s in layer.last_solutions)
    warm_moved = layer(obs, theta=torch.as_tensor(moved), warm_starts=cold_solutions).numpy()
    assert layer.n_failed == 0
    warm_iterations = sum(s.iterations for s in layer.last_solutions)
    assert warm_iterations <= cold_iterations
    if cold_iterations > len(case.S):  # not a QP solved in one SQP iteration either way (linear_system)
        assert warm_iterations < cold_iterations
    np.testing.assert_allclose(warm_moved, [case.mpc.solve(s, theta=th).u0 for s, th in zip(case.S, moved)],
                               atol=1e-6 * np.abs(case.mpc.ocp.u_ub - case.mpc.ocp.u_lb).max())


# ---- (5) bad θ ---------------------------------------------------------------------------------


def test_bad_theta_gives_clear_errors(linear_batch):
    mpc, S, thetas, _ = linear_batch
    layer, obs, B, n = MPCLayer(mpc), torch.as_tensor(S), len(S), mpc.n_theta
    with pytest.raises(ValueError, match=rf"theta has {B - 1} rows but obs has {B} observations"):
        layer(obs, theta=torch.as_tensor(thetas[:-1]))
    with pytest.raises(ValueError, match=rf"theta has shape \({B}, {n + 1}\), expected \(n_theta,\) = \({n},\)"):
        layer.value(obs, theta=torch.zeros(B, n + 1))
    with pytest.raises(ValueError, match=rf"theta has shape \({n - 1},\)"):
        layer.q_value(obs, obs[:, :1], theta=torch.zeros(n - 1))
    with pytest.raises(ValueError, match=rf"theta has shape \(2, {B}, {n}\)"):
        layer(obs, theta=torch.zeros(2, B, n))
    bad = torch.as_tensor(thetas).clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"theta contains NaN or inf in rows \[3\]"):
        layer(obs, theta=bad)
    with pytest.raises(ValueError, match="theta contains NaN or inf"):
        layer(obs, theta=torch.full((n,), float("inf")))
    # the same from MPC.solve_batch
    with pytest.raises(ValueError, match=rf"theta has shape \({B - 1}, {n}\), expected \({B}, {n}\): one row per state"):
        mpc.solve_batch(S, theta=thetas[:-1])
    with pytest.raises(ValueError, match=r"theta contains NaN or inf in rows \[3\]"):
        mpc.solve_batch(S, theta=bad.numpy())
    with pytest.raises(ValueError, match=rf"theta has shape \(1, {B}, {n}\), expected \({n},\) for all states"):
        mpc.solve_batch(S, theta=thetas[None])
