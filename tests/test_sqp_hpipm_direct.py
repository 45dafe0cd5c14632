"""The direct SQP (solver "sqp_hpipm_direct": our SQP loop, HPIPM called through ctypes) and its
HPIPM binding (hpipm_qp), checked against solvers independent of them: CasADi's sqpmethod with its
own HPIPM plugin ("sqp_hpipm"), IPOPT, and a QP solved as a linear KKT system / by qpOASES."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as ca
import numpy as np
import pytest

import envs
import hpipm_qp
from hpipm_qp import OcpQp, OcpQpDims
from test_mpc_core import central_fd  # central differences, step FD_STEP = 1e-5

TASKS = ("linear_system", "chain_mass", "hvac")  # cstr has terminal constraints; cartpole: see below
AVX2_DIR = hpipm_qp.fetched_dir()
HAVE_AVX2 = all(os.path.exists(os.path.join(AVX2_DIR, f)) for f in hpipm_qp.FETCH_FILES) and hpipm_qp.cpu_has_avx2_fma()
LIBRARIES = ["casadi", pytest.param(AVX2_DIR, marks=pytest.mark.skipif(
    not HAVE_AVX2, reason="AVX2 HPIPM not fetched (python hpipm_qp.py --fetch)"))]


def two_stage_qp(library: str, upper_mask: float) -> OcpQp:
    """x1 = x0 + u0, x2 = x1 + u1, x0 = 1 (box), min ½ Σ (x² + u²), u_k ∈ [-0.2, 0.1] with the
    upper bound masked by `upper_mask`."""
    qp = OcpQp(OcpQpDims(nx=(1, 1, 1), nu=(1, 1, 0), idxbx=((0,), (), ()), idxbu=((0,), (0,), ()),
                         ng=(0, 0, 0)), library_dir=library)
    d = qp.data
    d["A"][:2], d["B"][:2], d["Q"][:3], d["R"][:2] = 1.0, 1.0, 1.0, 1.0
    d["lbx"][0] = d["ubx"][0] = 1.0
    d["lbu"][:2], d["ubu"][:2] = -0.2, 0.1
    qp.set_masks(ubu_mask=np.full(2, upper_mask))
    return qp


@pytest.mark.parametrize("library", LIBRARIES)
def test_hpipm_binding_solves_a_known_qp(library):
    # with the lower input bounds active (u = -0.2) the rest is a linear system: x1 = 0.8, x2 = 0.6
    qp = two_stage_qp(library, upper_mask=0.0)
    status, iterations = qp.solve()
    assert status == 0 and iterations > 0
    np.testing.assert_allclose(qp.sol["x"][:3], [1.0, 0.8, 0.6], atol=1e-8)
    np.testing.assert_allclose(qp.sol["u"][:2], [-0.2, -0.2], atol=1e-8)
    # the same QP by qpOASES on w = [x0, u0, x1, u1, x2]
    w = ca.SX.sym("w", 5)
    solver = ca.qpsol("ref", "qpoases", {"x": w, "f": 0.5 * ca.sumsqr(w),
                                          "g": ca.vertcat(w[2] - w[0] - w[1], w[4] - w[2] - w[3])},
                      {"printLevel": "none"})
    ref = solver(lbx=[1, -0.2, -ca.inf, -0.2, -ca.inf], ubx=[1, ca.inf, ca.inf, ca.inf, ca.inf], lbg=0, ubg=0)
    lam_x = np.array(ref["lam_x"]).ravel()
    # HPIPM's multipliers are ≥ 0 per side, per stage [boxed u; boxed x]: [u0, x0 | u1];
    # CasADi's lam_x = λ_ub - λ_lb
    lam = qp.sol["lam_ub"][:3] - qp.sol["lam_lb"][:3]
    np.testing.assert_allclose(lam, lam_x[[1, 0, 3]], atol=1e-7)
    assert lam[0] < -0.1 and lam[2] < -0.1  # both lower input bounds active
    np.testing.assert_allclose(-qp.sol["pi"][:2], np.array(ref["lam_g"]).ravel(), atol=1e-7)


@pytest.mark.parametrize("library", LIBRARIES)
def test_hpipm_binding_honours_bound_masks(library):
    # u ≤ -0.25 masked: ignored (the lower bounds -0.2 bind); unmasked (lower bounds -1): it binds
    free = two_stage_qp(library, upper_mask=0.0)
    free.data["ubu"][:2] = -0.25
    free.solve()
    np.testing.assert_allclose(free.sol["u"][:2], [-0.2, -0.2], atol=1e-8)  # masked: ignored
    bound = two_stage_qp(library, upper_mask=1.0)
    bound.data["lbu"][:2], bound.data["ubu"][:2] = -1.0, -0.25
    bound.solve()
    # u_1 = -0.25 binds; then min ½(x1² + (x1 - 0.25)² + u0²), x1 = 1 + u0, gives u0 = -1.75/3
    np.testing.assert_allclose(bound.sol["u"][:2], [-1.75 / 3, -0.25], atol=1e-8)


def states_of(task: str, mpc, n: int, seed: int) -> list:
    """n closed-loop (state, p_stage) pairs of the true env under the MPC."""
    env = envs.make_env(task)
    obs, _ = env.reset(seed=seed)
    out, warm = [], None
    for _ in range(n):
        s, ps = envs.mpc_inputs(task, obs, mpc.N)
        sol = mpc.solve(s, p_stage=ps, warm_start=warm)
        out.append((s, ps))
        warm = mpc.shift(sol)
        obs, *_ = env.step(sol.u0)
    return out


@pytest.mark.parametrize("task", TASKS)
def test_direct_sqp_equals_casadi_sqpmethod_and_ipopt(task):
    """V- and Q-solves at closed-loop states, cold and warm: the same u0 as CasADi's sqpmethod (same
    algorithm, other code) to 1e-6 and as IPOPT (other algorithm) to 1e-4; KKT stationarity."""
    direct = envs.make_mpc(task, solver="sqp_hpipm_direct", fallback=False)
    casadi_sqp = envs.make_mpc(task, solver="sqp_hpipm", fallback=False)
    ipopt = envs.make_mpc(task, solver="ipopt", tol=1e-10)
    prob = direct._problems["V"]
    for s, ps in states_of(task, ipopt, 4, seed=2):
        a = ipopt.solve(s, p_stage=ps).u0 * 0.5  # an action away from the optimum for the Q-problem
        for action in (None, a):
            ours = direct.solve(s, action=action, p_stage=ps)
            theirs = casadi_sqp.solve(s, action=action, p_stage=ps)
            ref = ipopt.solve(s, action=action, p_stage=ps)
            assert ours.success and ours.solver == "sqp_hpipm_direct", ours.status
            if theirs.success:
                np.testing.assert_allclose(ours.u0, theirs.u0, rtol=1e-6, atol=1e-6, err_msg=task)
                np.testing.assert_allclose(ours.value, theirs.value, rtol=1e-6, err_msg=task)
                # (not all of w: the horizon's tail is weakly determined; on linear_system the two
                # SQPs at the 1e-8 KKT tolerance differ there by up to 2e-4, IPOPT at 1e-12 by 2e-5)
            np.testing.assert_allclose(ours.u0, ref.u0, atol=1e-4, err_msg=task)
            np.testing.assert_allclose(ours.value, ref.value, rtol=1e-4, atol=1e-4)
            # first-order optimality of what we return, in CasADi's multiplier convention
            grad = prob.stationarity(ours.w, ours.lam_g, ours.P).full().ravel() if ours.kind == "V" else \
                direct._problems["Q"].stationarity(ours.w, ours.lam_g, ours.P).full().ravel()
            assert np.max(np.abs(grad + ours.lam_x)) < 1e-6
            warm = direct.solve(s, action=action, p_stage=ps, warm_start=ours)  # a solution stays one
            assert warm.success
            np.testing.assert_allclose(warm.u0, ours.u0, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(warm.value, ours.value, rtol=1e-7)


@pytest.mark.parametrize("task", ["linear_system", "chain_mass"])
def test_eliminated_initial_state_has_the_right_multiplier(task):
    """x_0 = s is not an HPIPM variable (its step is known); the multiplier of x_0 = s, recovered
    from the QP's stationarity in x_0, is -∂V/∂s. Checked against central differences of V by
    IPOPT at tol 1e-12 (step 1e-5), cold and warm, on closed-loop states."""
    direct = envs.make_mpc(task, solver="sqp_hpipm_direct", fallback=False)
    ipopt = envs.make_mpc(task, solver="ipopt", tol=1e-12)
    for s, ps in states_of(task, ipopt, 3, seed=4):
        cold = direct.solve(s, p_stage=ps)
        warm = direct.solve(s, p_stage=ps, warm_start=direct.shift(cold))
        fd = central_fd(lambda v: ipopt.solve(v, p_stage=ps).value, s).ravel()
        for sol in (cold, warm):
            assert sol.success and sol.solver == "sqp_hpipm_direct"
            np.testing.assert_allclose(direct.value_state_gradient(sol), fd, rtol=1e-5, atol=1e-6, err_msg=task)


@pytest.mark.parametrize("task", ["linear_system", "chain_mass"])
def test_eliminated_action_has_the_right_multiplier(task):
    """In the Q-problem u_0 = a is not an HPIPM variable either: the multipliers of u_0 = a and
    x_0 = s give ∂Q/∂a and ∂Q/∂s, checked against central differences of Q by IPOPT at tol 1e-12
    (step 1e-5), for an action away from the policy's, on closed-loop states."""
    direct = envs.make_mpc(task, solver="sqp_hpipm_direct", fallback=False)
    ipopt = envs.make_mpc(task, solver="ipopt", tol=1e-12)
    lo, hi = direct.ocp.u_lb, direct.ocp.u_ub
    for s, ps in states_of(task, ipopt, 3, seed=6):
        a = np.clip(ipopt.solve(s, p_stage=ps).u0 + 0.2 * (hi - lo), lo + 1e-3, hi - 1e-3)
        sol = direct.solve(s, action=a, p_stage=ps)
        assert sol.success and sol.solver == "sqp_hpipm_direct"

        def q(s_, a_):
            return ipopt.solve(s_, action=a_, p_stage=ps).value

        for grad, x, fun in ((direct.value_state_gradient(sol), s, lambda v: q(v, a)),
                             (direct.value_action_gradient(sol), a, lambda v: q(s, v))):
            np.testing.assert_allclose(grad, central_fd(fun, x).ravel(), rtol=1e-5, atol=1e-6, err_msg=task)


def test_q_solves_take_as_few_hpipm_iterations_as_v_solves():
    """With u_0 = a as a box of equal bounds, HPIPM stopped at its limit of 100 iterations in most
    cold linear_system Q-solves (mu0 1e2; 35.7 per Q-solve at mu0 1, the SQP still converged);
    without it they take about as many as V-solves, to the value of IPOPT at tol 1e-10 without
    bound relaxation (with it, IPOPT's value is 2e-5 lower: the slacks go to -1e-8)."""
    from envs import linear_system

    mpc = envs.make_mpc("linear_system", N=40, solver="sqp_hpipm_direct")
    ipopt = envs.make_mpc("linear_system", N=40, solver="ipopt", tol=1e-10,
                          solver_options={"ipopt.bound_relax_factor": 0.0})
    iterations = {"V": 0, "Q": 0}
    for s in np.random.default_rng(8).uniform(linear_system.S_LB, linear_system.S_UB, size=(8, 2)):
        a = np.clip(mpc.solve(s).u0 + 0.3, -1.0, 1.0)
        iterations["V"] += mpc._get_solver("V", "sqp_hpipm_direct", False).stats()["qp_iterations"]
        sol = mpc.solve(s, action=a)
        iterations["Q"] += mpc._get_solver("Q", "sqp_hpipm_direct", False).stats()["qp_iterations"]
        assert sol.success
        np.testing.assert_allclose(sol.value, ipopt.solve(s, action=a).value, rtol=1e-7, atol=1e-8)
    assert iterations["Q"] < 1.2 * iterations["V"] < 1.2 * 20 * 8


def test_nonconvex_cartpole_falls_back_where_the_qp_fails():
    """cartpole's swing-up has indefinite Hessians of the Lagrangian: HPIPM's Riccati factorization
    then fails (there is no Hessian regularization). Each such solve is reported and re-solved by
    IPOPT; where the SQP succeeds, IPOPT started from its solution stays there (a local minimum)."""
    direct = envs.make_mpc("cartpole", solver="sqp_hpipm_direct")
    ipopt = envs.make_mpc("cartpole", solver="ipopt", tol=1e-10)
    solvers = []
    for s, ps in states_of("cartpole", ipopt, 4, seed=2):
        ours = direct.solve(s, p_stage=ps)
        assert ours.success
        solvers.append(ours.solver)
        if ours.solver == "sqp_hpipm_direct":
            ref = ipopt.solve(s, p_stage=ps, warm_start=ours)
            np.testing.assert_allclose(ours.u0, ref.u0, atol=1e-4)
    assert "sqp_hpipm_direct" in solvers


def test_direct_sqp_at_and_near_a_relaxed_state_bound():
    """linear_system states on its bound x_0 = 0 and within 1e-4 of it (the soft bound's slacks
    are HPIPM inputs with a masked upper bound)."""
    direct = envs.make_mpc("linear_system", solver="sqp_hpipm_direct", fallback=False)
    casadi_sqp = envs.make_mpc("linear_system", solver="sqp_hpipm", fallback=False)
    for x0 in (0.0, 1e-5, 1e-4, -1e-4):
        s = np.array([x0, -0.1])
        ours, theirs = direct.solve(s), casadi_sqp.solve(s)
        assert ours.success and theirs.success
        np.testing.assert_allclose(ours.u0, theirs.u0, atol=1e-7)
        np.testing.assert_allclose(ours.value, theirs.value, rtol=1e-6)


@pytest.mark.parametrize("library", LIBRARIES)
def test_both_hpipm_builds_give_the_same_solve(library):
    mpc = envs.make_mpc("chain_mass", n_mass=3, N=20, solver="sqp_hpipm_direct", fallback=False,
                        solver_options={"sqp_hpipm_direct.library_dir": library})
    ref = envs.make_mpc("chain_mass", n_mass=3, N=20, solver="sqp_hpipm_direct", fallback=False,
                        solver_options={"sqp_hpipm_direct.library_dir": "casadi"})
    for s, _ in states_of("chain_mass", ref, 3, seed=5):
        a, b = mpc.solve(s), ref.solve(s)
        assert a.success and a.iterations == b.iterations
        np.testing.assert_allclose(a.w, b.w, atol=1e-10)


def test_a_failed_direct_solve_is_reported_and_falls_back_to_ipopt():
    s = np.array([0.9, 0.9, 0.0, 0.5, -0.5, 0.3, 0.0, 0.0, 0.0])  # far from rest: needs several iterations
    strict = envs.make_mpc("chain_mass", n_mass=3, N=10, solver="sqp_hpipm_direct", max_iter=1, fallback=False)
    sol = strict.solve(s)
    assert not sol.success and sol.status == "Maximum_Iterations_Exceeded" and sol.iterations == 1
    assert np.all(sol.u0 >= strict.ocp.u_lb) and np.all(sol.u0 <= strict.ocp.u_ub)
    rescued = envs.make_mpc("chain_mass", n_mass=3, N=10, solver="sqp_hpipm_direct")
    rescued._get_solver("V", "sqp_hpipm_direct", False).max_iter = 1  # the SQP fails, IPOPT keeps 200
    sol = rescued.solve(s)
    assert sol.success and sol.solver == "ipopt"


def test_threaded_direct_solves_equal_sequential():
    mpc = envs.make_mpc("chain_mass", n_mass=3, N=10, solver="sqp_hpipm_direct")
    env = envs.make_env("chain_mass", n_mass=3)
    S = np.array([env.reset(seed=k)[0] for k in range(6)])
    sequential = mpc.solve_batch(S, workers=1)
    threaded = mpc.solve_batch(S, workers=2)
    for a, b in zip(sequential, threaded):
        np.testing.assert_array_equal(a.w, b.w)


def test_bad_direct_options_are_named():
    with pytest.raises(ValueError, match="unknown sqp_hpipm_direct options"):
        envs.make_mpc("chain_mass", n_mass=3, N=5, solver="sqp_hpipm_direct",
                      solver_options={"sqp_hpipm_direct.mu_init": 1.0})
    for bad in (0.0, -1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="sqp_hpipm_direct.mu0 must be a positive number"):
            envs.make_mpc("chain_mass", n_mass=3, N=5, solver="sqp_hpipm_direct",
                          solver_options={"sqp_hpipm_direct.mu0": bad})
    for bad in (2, -1, 0.5, True, "0"):
        with pytest.raises(ValueError, match="sqp_hpipm_direct.ric_alg must be 0 or 1"):
            envs.make_mpc("chain_mass", n_mass=3, N=5, solver="sqp_hpipm_direct",
                          solver_options={"sqp_hpipm_direct.ric_alg": bad})
    with pytest.raises(ValueError, match="libhpipm.so"):
        envs.make_mpc("chain_mass", n_mass=3, N=5, solver="sqp_hpipm_direct",
                      solver_options={"sqp_hpipm_direct.library_dir": "/nonexistent"})


def test_mu0_option_same_solutions_other_hpipm_iterations():
    """sqp_hpipm_direct.mu0 reaches HPIPM: on linear_system's cold QPs (states spread over its
    state bounds) mu0 = 1e2 gives the same u0 as the default 1 and as IPOPT at tol 1e-10, in more
    HPIPM iterations (measured: 234 against 198 here; the default was 1e2 until x_0 = s left the QP)."""
    from envs import linear_system

    S = np.random.default_rng(5).uniform(linear_system.S_LB, linear_system.S_UB, size=(12, 2))
    default = envs.make_mpc("linear_system", N=40, solver="sqp_hpipm_direct")
    large = envs.make_mpc("linear_system", N=40, solver="sqp_hpipm_direct", solver_options={"sqp_hpipm_direct.mu0": 1e2})
    ipopt = envs.make_mpc("linear_system", N=40, solver="ipopt", tol=1e-10)
    iterations = {}
    for name, mpc in (("default", default), ("large", large)):
        iterations[name] = 0
        for s in S:
            sol = mpc.solve(s)
            assert sol.success
            iterations[name] += mpc._get_solver("V", "sqp_hpipm_direct", False).stats()["qp_iterations"]
            np.testing.assert_allclose(sol.u0, ipopt.solve(s).u0, atol=1e-6)
    assert iterations["default"] < 0.9 * iterations["large"]


@pytest.mark.parametrize("task", ["linear_system", "hvac"])
def test_classical_riccati_option_reaches_hpipm(task):
    """sqp_hpipm_direct.ric_alg = 0 (classical Riccati recursion): on linear_system's cold QPs
    the same u0 as the default square-root recursion and as IPOPT at tol 1e-12, though not
    bitwise (so the flag reaches HPIPM); on hvac's closed-loop V- and Q-solves too (while x_0 = s
    was an HPIPM box, one u0 in eight came out 1e-5 off with it, 3e-8 without)."""
    ipopt = envs.make_mpc(task, solver="ipopt", tol=1e-12)
    if task == "linear_system":
        from envs import linear_system
        S = np.random.default_rng(5).uniform(linear_system.S_LB, linear_system.S_UB, size=(12, 2))
        states = [(s, None) for s in S]
    else:
        states = list(states_of(task, ipopt, 4, seed=2))
    default = envs.make_mpc(task, solver="sqp_hpipm_direct", fallback=False)
    classical = envs.make_mpc(task, solver="sqp_hpipm_direct", fallback=False,
                              solver_options={"sqp_hpipm_direct.ric_alg": 0})
    u0, errors = {}, {}
    for name, mpc in (("default", default), ("classical", classical)):
        u0[name], errors[name] = [], []
        for s, ps in states:
            for action in (None,) if task == "linear_system" else (None, 0.5 * ipopt.solve(s, p_stage=ps).u0):
                sol = mpc.solve(s, action=action, p_stage=ps)
                assert sol.success
                u0[name].append(sol.u0)
                errors[name].append(float(np.abs(sol.u0 - ipopt.solve(s, action=action, p_stage=ps).u0).max()))
    assert max(errors["default"]) < 1e-6 and max(errors["classical"]) < 1e-6
    assert not np.array_equal(u0["default"], u0["classical"])
