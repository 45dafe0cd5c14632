"""MPC(..., solver="auto") and MPCLayer(..., backend="auto"): what they choose on each task, and that
every choice solves the task's MPC as IPOPT does (u0, V and ∇θV at closed-loop states and at and
near a bound) and gives the same layer outputs and gradients on either backend."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as ca
import numpy as np
import pytest
import torch

import envs
import mpc_core
from mpc_core import MPC, MPCLayer, ParametricOCP, choose_backend, choose_solver, is_qp
from test_sqp_hpipm_direct import states_of

# the task's make_mpc with no solver argument -> the solver it runs, and a word of the reason
EXPECTED = {
    "linear_system": ("sqp_hpipm_direct", "a QP, N·nx = 80 ≥ 40"),
    "hvac": ("sqp_hpipm_direct", "a QP, N·nx = 96 ≥ 40"),
    "chain_mass": ("sqp_hpipm", "N·nx = 180 < 200"),  # n_mass 3, N 20
    "cstr": ("fatrop", "terminal constraints"),
    "cartpole": ("ipopt", "chosen by the caller"),  # the task's measured exception (envs/cartpole.py)
}


@pytest.mark.parametrize("task", sorted(EXPECTED))
def test_the_default_solver_of_each_task(task):
    mpc = envs.make_mpc(task)
    solver, reason = EXPECTED[task]
    assert mpc.solver == solver and reason in mpc.solver_reason, (mpc.solver, mpc.solver_reason)


def test_auto_on_larger_and_nonconvex_problems():
    # chain_mass at the acados comparison's size: the QPs dominate, HPIPM called directly
    assert envs.make_mpc("chain_mass", N=40).solver == "sqp_hpipm_direct"
    assert envs.make_mpc("chain_mass", N=10).solver == "sqp_hpipm"  # the main job's size: N·nx = 90
    assert envs.make_mpc("linear_system", N=10).solver == "sqp_hpipm"  # mpc_td3.py's horizon: N·nx = 20
    # cartpole's OCP by itself would get sqp_hpipm, which fails its swing-up: the task overrides it
    assert choose_solver(envs.make_mpc("cartpole").ocp)[0] == "sqp_hpipm"
    # a floor on chain_mass is a terminal constraint too: the task keeps IPOPT there
    assert envs.make_mpc("chain_mass", z_min=-1.0).solver == "ipopt"


def small_ocp(dynamics=None, stage_cost=None, h=None, h_terminal=None, N=5) -> ParametricOCP:
    x, u, th = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("th")
    return ParametricOCP(
        x=x, u=u, theta={"th": th}, N=N,
        dynamics=ca.vertcat(x[1], th * x[0] + u) if dynamics is None else dynamics(x, u, th),
        stage_cost=(th * ca.sumsqr(x) + u ** 2) if stage_cost is None else stage_cost(x, u, th),
        terminal_cost=ca.sumsqr(x), u_lb=-1, u_ub=1,
        **({} if h is None else {"h": h(x, u), "h_weight": 10.0}),
        **({} if h_terminal is None else {"h_terminal": h_terminal(x), "h_terminal_weight": 10.0}))


def test_is_qp_tells_affine_quadratic_from_nonlinear():
    # θ may enter nonlinearly (th * x): for fixed θ it is still a QP
    assert is_qp(small_ocp())
    assert is_qp(small_ocp(h=lambda x, u: x[0] - 2 * u - 1))
    assert not is_qp(small_ocp(dynamics=lambda x, u, th: ca.vertcat(x[1], ca.sin(x[0]) + u)))
    assert not is_qp(small_ocp(stage_cost=lambda x, u, th: x[0] ** 4 + u ** 2))
    assert not is_qp(small_ocp(h=lambda x, u: x[0] * u))
    assert choose_solver(small_ocp())[0] == "sqp_hpipm"  # N·nx = 10
    assert choose_solver(small_ocp(N=20))[0] == "sqp_hpipm_direct"  # a QP with N·nx = 40
    assert choose_solver(small_ocp(h_terminal=lambda x: x[0] - 1))[0] == "fatrop"
    nonlinear = lambda x, u, th: ca.vertcat(x[1], ca.sin(x[0]) + u)  # noqa: E731
    assert choose_solver(small_ocp(dynamics=nonlinear, N=99))[0] == "sqp_hpipm"  # N·nx = 198
    assert choose_solver(small_ocp(dynamics=nonlinear, N=100))[0] == "sqp_hpipm_direct"


@pytest.mark.parametrize("task", sorted(EXPECTED))
def test_is_qp_agrees_with_the_kkt_systems_constant_blocks(task):
    """Two views of "a QP at fixed θ": is_qp on the OCP (choose_solver) and the transcription's
    constant Hessian and Jacobian blocks (_StageKKT.blocks_constant, which the KKT caches use)."""
    mpc = envs.make_mpc(task)
    for kind in ("V", "Q"):
        assert mpc._problems[kind].stage_kkt(False).blocks_constant == is_qp(mpc.ocp), (task, kind)


def test_auto_is_mpcs_default_and_bad_names_list_it():
    assert MPC(small_ocp(), {"th": 0.5}).solver == "sqp_hpipm"
    with pytest.raises(ValueError, match="known solvers: auto, ipopt"):
        MPC(small_ocp(), {"th": 0.5}, solver="sqp")


def near_bound_states(task: str) -> list:
    """States on and within 1e-4 of a state bound of the task's MPC (linear_system: x_0 ≥ 0)."""
    if task != "linear_system":
        return []
    return [(np.array([0.0, -0.1]), None), (np.array([1e-5, -0.1]), None), (np.array([-1e-4, 0.2]), None)]


@pytest.mark.parametrize("task", ["linear_system", "hvac", "chain_mass", "cstr"])
def test_the_auto_choice_solves_as_ipopt_does(task):
    """u0, V and ∇θV of the default solver against IPOPT at tol 1e-10, at closed-loop states of the
    default MPC (and, on linear_system, at and near its state bound), V- and Q-solves."""
    auto = envs.make_mpc(task, fallback=False)
    ipopt = envs.make_mpc(task, solver="ipopt", tol=1e-10)
    assert auto.solver != "ipopt"
    states = states_of(task, auto, 5, seed=3) + near_bound_states(task)
    for s, ps in states:
        middle = 0.5 * (auto.ocp.u_lb + auto.ocp.u_ub)  # an action away from the optimum, inside the bounds
        for action in (None, 0.5 * (ipopt.solve(s, p_stage=ps).u0 + middle)):
            ours, ref = auto.solve(s, action=action, p_stage=ps), ipopt.solve(s, action=action, p_stage=ps)
            assert ours.success and ours.solver == auto.solver, (task, ours.status)
            np.testing.assert_allclose(ours.u0, ref.u0, atol=1e-4, err_msg=task)
            np.testing.assert_allclose(ours.value, ref.value, rtol=1e-4, atol=1e-5, err_msg=task)
            np.testing.assert_allclose(auto.value_gradient(ours), ipopt.value_gradient(ref), rtol=1e-4, atol=1e-5,
                                       err_msg=task)


def test_backend_choice():
    big = mpc_core.PROCESS_AUTO_MIN_BATCH
    assert choose_backend("sqp_hpipm_direct", 1, big) == "threads"
    assert choose_backend("sqp_hpipm", 2, big) == "threads"
    assert choose_backend("ipopt", 2, big) == "threads"
    assert choose_backend("sqp_hpipm_direct", 2, big - 1) == "threads"
    assert choose_backend("sqp_hpipm_direct", 2, big) == ("processes" if mpc_core.FORK_AVAILABLE else "threads")


@pytest.mark.skipif(not mpc_core.FORK_AVAILABLE, reason="worker processes need fork")
def test_auto_backend_gives_what_threads_give():
    """linear_system's default layer on 2 workers runs a batch of PROCESS_AUTO_MIN_BATCH on worker
    processes; its actions and its policy gradients in θ and in the observations equal those of
    the threads backend."""
    mpcs = [envs.make_mpc("linear_system"), envs.make_mpc("linear_system")]
    auto, threads = MPCLayer(mpcs[0], workers=2), MPCLayer(mpcs[1], workers=2, backend="threads")
    B = mpc_core.PROCESS_AUTO_MIN_BATCH
    rng = np.random.default_rng(5)
    S = rng.uniform([0.0, -1.0], [1.0, 1.0], size=(B, 2))
    v = torch.as_tensor(rng.standard_normal((B, 1)))
    outputs = []
    try:
        for layer in (auto, threads):
            obs = torch.as_tensor(S).requires_grad_()
            theta = torch.as_tensor(layer.mpc.theta).requires_grad_()
            a = layer(obs, theta=theta)
            (a * v).sum().backward()
            outputs.append((a.detach().numpy(), theta.grad.numpy(), obs.grad.numpy()))
        assert mpcs[0]._processes is not None and mpcs[1]._processes is None  # auto took worker processes
    finally:
        for mpc in mpcs:
            mpc.close()
    for got, want in zip(outputs[0], outputs[1]):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-10)
