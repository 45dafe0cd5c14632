"""Policy gradients where closed-loop training lives: states on and within 1e-4 of a relaxed
state bound, the scripts' loose solver tolerance, and a KKT matrix that is genuinely singular.

The reference is always central finite differences of an independent, tightly solved MPC
(IPOPT at tol 1e-12), with left and right one-sided differences checked to agree.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as ca
import numpy as np
import pytest
import torch

import envs
from mpc_core import MPC, MPCLayer, ParametricOCP

REFERENCE_TOL = 1e-12  # NLP tolerance of the finite-difference reference
FD_STEP = 1e-6  # central-difference step on θ and s
SCRIPT_TOLS = (1e-6, 1e-8)  # the loose tolerance mpc_td3.py uses, and a tighter one
KINK_TOL = 1e-2  # relative left/right FD disagreement above which a state is a true kink
MAX_REL_ERR = 1e-4  # analytic vs FD, relative to the largest FD entry
B0_DERIVATIVE = -32.05128205  # ∂π/∂b_0 at s = [1e-5, -0.1], N = 20 (central FD at tol 1e-12)


def fd_jacobian(fun, x0: np.ndarray, h: float = FD_STEP) -> tuple[np.ndarray, float]:
    """Central-difference Jacobian of fun at x0 and the largest left/right disagreement relative
    to the Jacobian's scale (O(1) at a true kink, O(h) on a smooth piece)."""
    f0 = np.atleast_1d(fun(x0))
    cols, kink = [], 0.0
    for i in range(x0.size):
        e = np.zeros_like(x0)
        e[i] = h
        up, down = np.atleast_1d(fun(x0 + e)), np.atleast_1d(fun(x0 - e))
        cols.append((up - down) / (2 * h))
        kink = max(kink, float(np.max(np.abs((up - f0) / h - (f0 - down) / h))))
    jac = np.stack(cols, axis=-1)
    return jac, kink / max(float(np.abs(jac).max()), 1.0)


def rel_err(analytic: np.ndarray, fd: np.ndarray) -> float:
    return float(np.abs(analytic - fd).max() / max(np.abs(fd).max(), 1e-6))


@pytest.fixture(scope="module")
def reference() -> MPC:
    return envs.make_mpc("linear_system", N=20, tol=REFERENCE_TOL)


def test_state_just_inside_the_bound_gives_the_true_derivative(reference):
    """The reported case: x_0 = 1e-5 above its relaxed lower bound 0 (stage-0 constraint)."""
    s = np.array([1e-5, -0.1])
    mpc = envs.make_mpc("linear_system", N=20, tol=1e-6)
    sol = mpc.solve(s)
    jac = mpc.policy_jacobian(sol)
    b0 = mpc.theta_names.index("b_0")
    assert jac[0, b0] == pytest.approx(B0_DERIVATIVE, rel=1e-4)
    fd, kink = fd_jacobian(lambda th: reference.solve(s, theta=th).u0, reference.theta)
    assert kink < KINK_TOL
    assert rel_err(jac, fd) <= MAX_REL_ERR
    assert mpc.degenerate_gradients == 0


@pytest.mark.parametrize("tol", SCRIPT_TOLS)
@pytest.mark.parametrize("x0", [0.0, 1e-5, 5e-5, 1e-4, -1e-5, -1e-4])
def test_states_on_and_near_the_bound(reference, tol, x0):
    """On, just inside and just outside (violated) the bound x_0 ≥ 0: ∂π/∂θ and ∂π/∂s."""
    mpc = envs.make_mpc("linear_system", N=20, tol=tol)
    s = np.array([x0, -0.1])
    sol = mpc.solve(s)
    assert sol.success
    fd_theta, kink_theta = fd_jacobian(lambda th: reference.solve(s, theta=th).u0, reference.theta)
    fd_s, kink_s = fd_jacobian(lambda x: reference.solve(x).u0, s)
    assert np.abs(fd_theta).max() > 1.0  # a real derivative, so a zero would fail
    if kink_theta < KINK_TOL:
        assert rel_err(mpc.policy_jacobian(sol), fd_theta) <= MAX_REL_ERR
    if kink_s < KINK_TOL:
        assert rel_err(mpc.policy_state_jacobian(sol), fd_s) <= MAX_REL_ERR


def test_closed_loop_states_at_the_scripts_tolerance(reference):
    """60 closed-loop states with exploration noise near the bound x_0 ≥ 0, N = 20, tol 1e-6."""
    mpc = envs.make_mpc("linear_system", N=20, tol=1e-6)
    env = envs.make_env("linear_system")
    rng = np.random.default_rng(3)
    obs, _ = env.reset(seed=3)
    warm, checked, errors = None, 0, []
    for _ in range(60):
        sol = mpc.solve(obs, warm_start=warm)
        fd, kink = fd_jacobian(lambda th: reference.solve(obs, theta=th).u0, reference.theta)
        if kink < KINK_TOL:
            jac = mpc.policy_jacobian(sol)
            assert not (np.all(jac == 0) and np.abs(fd).max() > 1e-6), f"silent zero at {obs}"
            errors.append(rel_err(jac, fd))
            checked += 1
        action = np.clip(sol.u0 + 0.1 * rng.standard_normal(1), -1.0, 1.0)
        obs, *_ = env.step(action)
        warm = mpc.shift(sol)
    assert checked >= 50
    assert max(errors) <= 1e-3, sorted(errors)[-5:]


def duplicate_constraint_mpc(tol: float) -> MPC:
    """A double integrator with the same relaxed constraint x_0 ≤ 0.1 stated twice: where it is
    active with zero slack, its two rows and two slack bounds are linearly dependent (LICQ
    fails) and the KKT matrix is singular."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    A, b = ca.SX.sym("A", 2, 2), ca.SX.sym("b", 2)
    ocp = ParametricOCP(
        x=x, u=u, theta={"A": A, "b": b},
        dynamics=A @ x + ca.vertcat(0.03, 0.25) * u + b,
        stage_cost=ca.sumsqr(x) + 0.1 * u**2, terminal_cost=ca.sumsqr(x),
        u_lb=[-1], u_ub=[1], h=ca.vertcat(x[0] - 0.1, x[0] - 0.1), h_weight=[100.0, 100.0],
        N=10, gamma=0.9)
    return MPC(ocp, {"A": [[1, 0.25], [0, 1]], "b": [0, 0]}, tol=tol)


def test_singular_kkt_matrix_is_counted_and_still_gives_the_fd_gradient():
    mpc, reference = duplicate_constraint_mpc(1e-10), duplicate_constraint_mpc(REFERENCE_TOL)
    s = np.array([0.06, 0.25])  # x_0 reaches 0.1 at stage 2 and stays on it, u0 interior
    sol = mpc.solve(s)
    assert sol.success and abs(sol.u0[0]) < 0.99 and np.isclose(sol.x[2, 0], 0.1, atol=1e-8)
    assert mpc.degenerate_gradients == 0 and not sol.degenerate
    jac = mpc.policy_jacobian(sol)
    assert mpc.degenerate_gradients == 1 and sol.degenerate
    mpc.policy_vjp(sol, np.ones(1))  # the same solution is counted once
    assert mpc.degenerate_gradients == 1
    fd, kink = fd_jacobian(lambda th: reference.solve(s, theta=th).u0, reference.theta)
    assert kink < KINK_TOL
    assert rel_err(jac, fd) <= MAX_REL_ERR

    layer = MPCLayer(mpc)
    obs = torch.tensor(np.stack([s, [0.0, 0.0]]), requires_grad=True)
    layer(obs).sum().backward()
    assert layer.n_degenerate == 1  # the first state is degenerate, the resting one is not
    assert mpc.degenerate_gradients == 2


# cold linear_system states (the batch-throughput benchmark's, N = 40) whose polished active set
# needed 9-12 primal-dual corrections: x_0 approaches its bound 0 along the tail of the horizon
# with multipliers ~1e-7 at distances ~1e-8 from it
LONG_POLISH_STATES = [[0.13654341430088612, -0.37480870579765746], [0.08280857589649471, -0.2945131686071898],
                      [0.01210141567219269, -0.0339831731324014]]
EXACT_FD_STEP = 1e-7  # one-sided differences of the exact QP solution: kinks lie within ~1e-6


def exact_qp_policy(mpc: MPC):
    """P -> u0 of the MPC's V-problem (a QP at fixed θ for linear_system) solved by qpOASES, an
    active-set method: its solution is exact, where an interior-point solution at tolerance 1e-12
    still smooths constraints whose multiplier and distance are both ~1e-8."""
    prob = mpc._problems["V"]
    w, P = prob.w, prob.P
    qp_data = ca.Function("qp_data", [w, P], [ca.hessian(prob.f, w)[0], ca.gradient(prob.f, w), prob.g,
                                              ca.jacobian(prob.g, w)])
    H, _, _, J = qp_data(np.zeros(prob.nw), np.zeros(P.numel()))
    solver = ca.conic("exact", "qpoases", {"h": H.sparsity(), "a": J.sparsity()},
                      {"printLevel": "none", "terminationTolerance": 1e-14})

    def u0(Pv: np.ndarray) -> np.ndarray:
        H, grad, g0, J = qp_data(np.zeros(prob.nw), Pv)  # the QP in w around w = 0
        g0 = np.asarray(g0).ravel()
        res = solver(h=H, g=grad, a=J, lba=prob.lbg - g0, uba=prob.ubg - g0, lbx=prob.lbw, ubx=prob.ubw)
        assert solver.stats()["success"]
        return np.asarray(res["x"]).ravel()[prob.idx_u[0]]

    return u0


def one_sided_error(analytic: np.ndarray, fun, P0: np.ndarray, columns: np.ndarray) -> float:
    """Largest distance of each analytic column from the nearer one-sided difference of fun
    (left or right) w.r.t. P0[columns], relative to the derivative's scale."""
    f0, errors, scale = fun(P0), [], max(float(np.abs(analytic).max()), 1e-6)
    for j, col in enumerate(columns):
        e = np.zeros_like(P0)
        e[col] = EXACT_FD_STEP
        right, left = (fun(P0 + e) - f0) / EXACT_FD_STEP, (f0 - fun(P0 - e)) / EXACT_FD_STEP
        errors.append(min(np.abs(analytic[:, j] - right).max(), np.abs(analytic[:, j] - left).max()) / scale)
    return max(errors)


@pytest.mark.parametrize("s", LONG_POLISH_STATES)
def test_long_polishing_cascades_end_in_the_exact_active_set(s):
    """The loose interior-point solution of sqp_hpipm_direct is
    polished to a consistent active set, not given up as degenerate, and ∂π/∂θ and ∂π/∂s equal
    one-sided differences of the exact QP solution (the derivative of the piece the active set
    picks). Given up after 8 corrections, the rule's guess was off by 8e-6 to 4e-5."""
    mpc = envs.make_mpc("linear_system", N=40, solver="sqp_hpipm_direct")
    sol = mpc.solve(np.asarray(s))
    assert sol.success
    kkt = mpc.active_set(sol)
    assert kkt.polished and not kkt.degenerate
    jac, jac_s = mpc.policy_jacobian(sol), mpc.policy_state_jacobian(sol)
    assert mpc.degenerate_gradients == 0 and np.abs(jac).max() > 1.0
    exact = exact_qp_policy(mpc)
    np.testing.assert_allclose(exact(sol.P), sol.u0, atol=1e-7)
    theta_columns = mpc.nx + mpc.nu + np.arange(mpc.n_theta)  # P = [s, a, θ, ...]
    assert one_sided_error(jac, exact, sol.P, theta_columns) <= 1e-6
    assert one_sided_error(jac_s, exact, sol.P, np.arange(mpc.nx)) <= 1e-6
