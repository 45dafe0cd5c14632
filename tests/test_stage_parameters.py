"""Stage-varying parameters (forecasts, references): each stage sees its own value, and every
sensitivity stays exact when cost, dynamics and constraints depend on them (central FD)."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as ca
import numpy as np
import pytest
import torch

from mpc_core import MPC, MPCLayer, ParametricOCP
from test_mpc_core import central_fd, rel_err  # the same FD step (1e-5) and error measure

N = 8
SOLVER_TOL = 1e-11
MAX_REL_ERR = 1e-4


def forecast_mpc(**options) -> MPC:
    """An economic tracking OCP whose cost, dynamics and constraint all use stage values:
    reference r_k, price c_k (weighted by the learnable w), disturbance d_k (scaled by the
    learnable g) and an upper bound ub_k on x_0, relaxed with weight 10."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    A, g, q, w = ca.SX.sym("A", 2, 2), ca.SX.sym("g"), ca.SX.sym("q"), ca.SX.sym("w")
    r, c, d, ub = ca.SX.sym("r"), ca.SX.sym("c"), ca.SX.sym("d", 2), ca.SX.sym("ub")
    ocp = ParametricOCP(
        x=x, u=u, theta={"A": A, "g": g, "q": q, "w": w},
        dynamics=A @ x + ca.vertcat(0.05, 0.3) * u + g * d,
        stage_cost=q * (x[0] - r) ** 2 + 0.1 * x[1] ** 2 + 0.2 * u**2 + w * c * u,
        terminal_cost=q * (x[0] - r) ** 2 + x[1] ** 2,
        u_lb=[-1], u_ub=[1], h=x[0] - ub, h_weight=[10.0], N=N, gamma=0.95,
        p_stage={"r": r, "c": c, "d": d, "ub": ub})
    theta0 = {"A": [[1.0, 0.2], [0.0, 0.95]], "g": 1.0, "q": 2.0, "w": 0.5}
    p_stage0 = {"r": np.zeros(N + 1), "c": np.zeros(N + 1), "d": np.zeros(2), "ub": np.full(N + 1, 1.0)}
    return MPC(ocp, theta0, tol=SOLVER_TOL, p_stage0=p_stage0, **options)


def forecast(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    k = np.arange(N + 1)
    return {"r": 0.4 * np.sin(k / 2.0), "c": 1.0 + 0.5 * np.cos(k), "d": 0.02 * rng.standard_normal((N + 1, 2)),
            "ub": np.where(k >= 3, 0.1, 1.0)}  # the bound tightens from stage 3 on, below the reference


def test_each_stage_sees_its_own_value():
    """x+ = x + u, cost (x - r_k)² + 1e-6 u²: the optimal prediction is x_k = r_k for k ≥ 1."""
    x, u, r = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("r")
    ocp = ParametricOCP(x=x, u=u, theta={}, dynamics=x + u, stage_cost=(x - r) ** 2 + 1e-6 * u**2,
                        terminal_cost=(x - r) ** 2, u_lb=[-10], u_ub=[10], N=N, p_stage={"r": r})
    mpc = MPC(ocp, {}, tol=1e-12, p_stage0={"r": [0.0]})
    reference = np.linspace(0.0, 1.0, N + 1) ** 2 - 0.3
    sol = mpc.solve([0.0], p_stage={"r": reference})
    assert sol.success
    np.testing.assert_allclose(sol.x[1:, 0], reference[1:], atol=1e-4)
    assert abs(sol.x[0, 0]) < 1e-12


@pytest.mark.parametrize("options", [{"jit": False}, {"jit": True}, {"solver": "sqp_hpipm", "fallback": False}],
                         ids=["vm", "compiled", "sqp_hpipm"])
def test_sensitivities_match_finite_differences(options):
    mpc = forecast_mpc(**options)
    ps = forecast()
    s = np.array([0.1, 0.3])
    theta = mpc.theta
    sol = mpc.solve(s, p_stage=ps)
    assert sol.success
    assert np.any(sol.x[3:, 0] > 0.1 - 1e-6), "the stage-varying bound should be active"
    assert abs(sol.u0[0]) < 0.99

    def policy(th=theta, x=s):
        out = mpc.solve(x, theta=th, p_stage=ps, warm_start=sol)
        assert out.success
        return out.u0

    jac_fd = central_fd(lambda th: policy(th=th), theta)
    assert np.abs(jac_fd).max() > 1e-2
    assert rel_err(mpc.policy_jacobian(sol), jac_fd) <= MAX_REL_ERR
    assert rel_err(mpc.policy_state_jacobian(sol), central_fd(lambda x: policy(x=x), s)) <= MAX_REL_ERR
    v_fd = central_fd(lambda th: mpc.solve(s, theta=th, p_stage=ps, warm_start=sol).value, theta)[0]
    assert rel_err(mpc.value_gradient(sol), v_fd) <= MAX_REL_ERR

    action = np.array([0.3])
    q_sol = mpc.solve(s, action=action, p_stage=ps, warm_start=sol)
    q_fd = central_fd(lambda th: mpc.solve(s, theta=th, action=action, p_stage=ps, warm_start=q_sol).value, theta)[0]
    assert rel_err(mpc.value_gradient(q_sol), q_fd) <= MAX_REL_ERR

    # ∂V/∂p_stage from the Lagrangian gradient, laid out stage-major at the end of P. The FD
    # reference is IPOPT: sqpmethod does not check complementarity, so a warm start that a
    # loosened bound leaves stationary and feasible is returned unchanged (a one-sided FD).
    reference = forecast_mpc(jit=False)
    flat = mpc._parse_p_stage(ps).ravel()
    dv_dps = mpc.lagrangian_gradient(sol)[-flat.size:]
    fd = central_fd(lambda f: reference.solve(s, p_stage=f.reshape(N + 1, -1)).value, flat)[0]
    assert rel_err(dv_dps, fd) <= MAX_REL_ERR


def test_batches_and_the_torch_layer_take_per_sample_stage_values():
    mpc = forecast_mpc(jit=False)
    S = np.array([[0.1, 0.3], [0.0, -0.2]])
    per_sample = np.stack([mpc._parse_p_stage(forecast(0)), mpc._parse_p_stage(forecast(1))])
    batch = mpc.solve_batch(S, p_stage=per_sample)
    for i, sol in enumerate(batch):
        single = mpc.solve(S[i], p_stage=per_sample[i])
        np.testing.assert_allclose(sol.u0, single.u0, atol=1e-10)
    assert not np.allclose(batch[0].x, mpc.solve(S[0]).x, atol=1e-3)  # the forecast matters

    layer = MPCLayer(mpc)
    theta = torch.tensor(mpc.theta, requires_grad=True)
    layer(torch.as_tensor(S), theta=theta, p_stage=per_sample).sum().backward()
    expected = sum(mpc.policy_vjp(sol, np.ones(1)) for sol in batch)
    np.testing.assert_allclose(theta.grad.numpy(), expected, rtol=1e-6, atol=1e-10)


def test_bad_stage_values_raise_clear_errors():
    mpc = forecast_mpc(jit=False)
    s = np.zeros(2)
    with pytest.raises(ValueError, match=r"p_stage\['r'\] has shape \(3,\)"):
        mpc.solve(s, p_stage={"r": np.zeros(3)})
    with pytest.raises(ValueError, match="unknown p_stage names"):
        mpc.solve(s, p_stage={"price": np.zeros(N + 1)})
    with pytest.raises(ValueError, match=r"p_stage has shape \(9, 2\), expected \(N\+1, n_p_stage\)"):
        mpc.solve(s, p_stage=np.zeros((N + 1, 2)))
    with pytest.raises(ValueError, match="p_stage contains NaN"):
        mpc.solve(s, p_stage={"c": np.full(N + 1, np.nan)})
    with pytest.raises(ValueError, match="p_stage0 misses values"):
        MPC(mpc.ocp, mpc.unflatten(mpc.theta), p_stage0={"r": [0.0]})
    with pytest.raises(ValueError, match="must be a column vector symbol"):
        ParametricOCP(x=ca.SX.sym("x"), u=ca.SX.sym("u"), theta={}, dynamics=ca.SX.sym("x"),
                      stage_cost=0, terminal_cost=0, u_lb=[-1], u_ub=[1], p_stage={"M": ca.SX.sym("M", 2, 2)})


def test_shift_stage_values_moves_the_forecast_one_stage():
    values = np.arange(12.0).reshape(6, 2)
    shifted = MPC.shift_stage_values(values)
    np.testing.assert_array_equal(shifted[:-1], values[1:])
    np.testing.assert_array_equal(shifted[-1], values[-1])
