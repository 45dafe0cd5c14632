"""The fast paths of the forward solve and the batch layer, checked against independent references:

- the compiled stage-wise objective gradient and constraint Jacobian (`jac_fg` of sqpmethod,
  `grad_f`/`jac_g` of IPOPT) against CasADi's own AD of the whole transcription, on every task;
- parallel `solve_batch` and `MPCLayer` (workers=2, threads and worker processes) against the
  sequential results, at closed-loop chain_mass states with input bounds active; the worker
  processes' active sets, a dead worker, new workers for new solver settings;
- the buffered nlpsol call: per-call statistics (not summed over calls) and failure handling.
"""

import casadi as ca
import numpy as np
import pytest
import scipy.sparse.linalg as spla
import torch

import envs
import mpc_core

TASK_SIZES = {"chain_mass": dict(n_mass=3, N=8), "linear_system": dict(N=12), "hvac": dict(N=8),
              "cartpole": dict(N=6), "cstr": dict(N=6)}


def reset_state(task: str, mpc, seed: int = 0):
    env_kwargs = {"n_mass": 3} if task == "chain_mass" else {}
    obs = envs.make_env(task, **env_kwargs).reset(seed=seed)[0]
    return envs.mpc_inputs(task, obs, mpc.N)


def solved_with_action(task: str):
    """(mpc, its V-solution at the env's first state, that solution's P with the action u0 + 0.01):
    the Q-problem's action enters g (u0 - a), so P is a point of both problems."""
    mpc = envs.make_mpc(task, **TASK_SIZES[task])
    state, p_stage = reset_state(task, mpc)
    sol = mpc.solve(state, p_stage=p_stage)
    P = sol.P.copy()
    P[mpc.nx:mpc.nx + mpc.nu] = sol.u0 + 0.01
    return mpc, sol, P


@pytest.mark.parametrize("task", envs.TASKS)
def test_stagewise_jac_fg_equals_casadi_ad_of_the_transcription(task):
    mpc, sol, P = solved_with_action(task)
    rng = np.random.default_rng(1)
    for kind in ("V", "Q"):
        prob = mpc.transcription(kind)
        reference = ca.Function("reference", [prob.w, prob.P],
                                [prob.f, ca.gradient(prob.f, prob.w), prob.g, ca.jacobian(prob.g, prob.w)])
        stagewise = prob.stage_kkt(True).jac_fg_function()
        for _ in range(3):
            w = sol.w + 1e-2 * rng.standard_normal(prob.nw)
            ours, theirs = stagewise(w, P), reference(w, P)
            for name, a, b in zip(("f", "grad_f", "g", "jac_g"), ours, theirs):
                np.testing.assert_allclose(np.array(ca.densify(a)), np.array(ca.densify(b)), rtol=1e-12, atol=1e-12,
                                           err_msg=f"{task} {kind}: {name}")
            assert stagewise.sparsity_out(3) == reference.sparsity_out(3)


@pytest.mark.parametrize("task", envs.TASKS)
def test_buffered_backward_functions_equal_casadi_calls(task):
    """The numpy-buffer evaluations the sensitivities use (constraints, Lagrangian gradients, KKT
    stage blocks) give bitwise the numbers of plain CasADi calls, on both problems, at points off
    the solution; the θ-adjoint (stage-wise, buffered) equals AD of the whole transcription."""
    mpc, sol, P = solved_with_action(task)
    rng = np.random.default_rng(2)
    for kind in ("V", "Q"):
        prob = mpc.transcription(kind)
        stages = prob.stage_kkt(mpc.jit)
        w, lam_g = sol.w[:prob.nw] + 1e-2 * rng.standard_normal(prob.nw), rng.standard_normal(prob.ng)
        for buffered, fn, args in ((prob.constraint_values, prob.constraints, (w, P)),
                                   (prob.stationarity_values, prob.stationarity, (w, lam_g, P)),
                                   (prob.lagrangian_gradient_values, prob.lagrangian_gradient, (w, lam_g, P))):
            plain = fn(*args)
            for ours, theirs in zip(buffered(*args), plain if isinstance(plain, (tuple, list)) else [plain]):
                np.testing.assert_array_equal(ours, np.array(theirs), err_msg=f"{task} {kind}: {fn.name()}")
        th, PL = stages._split_P(P)
        N = stages.var_idx.shape[1]
        Hv, Jv = stages.stage_map(w[stages.var_idx], lam_g[stages.con_idx], th, PL[:, :N], stages.discount)
        HNv, JNv = stages.terminal(w[stages.varN_idx], lam_g[stages.conN_idx], th, PL[:, N], stages.discountN)
        for ours, theirs in zip(stages.blocks(w, lam_g, P), (Hv, Jv, HNv, JNv)):
            np.testing.assert_array_equal(ours, np.array(theirs).reshape(ours.shape), err_msg=f"{task} {kind}: blocks")
        # the θ-adjoint of the sparse-LU path, Yᵀ∂(KKT residual)/∂θ, against AD of the whole transcription
        P_sym = ca.MX.sym("P", P.size)
        residual = ca.vertcat(prob.stationarity(w, lam_g, P_sym), prob.constraints(w, P_sym)[0])
        jac_theta = ca.Function("residual_jacobian", [P_sym], [ca.jacobian(residual, P_sym)])(P).full()[:, prob.theta_in_P]
        Y = rng.standard_normal((prob.nw + prob.ng, 2))
        np.testing.assert_allclose(stages.theta_adjoint(w, lam_g, P, Y), jac_theta.T @ Y, rtol=1e-10, atol=1e-10,
                                   err_msg=f"{task} {kind}: theta_adjoint")


@pytest.mark.parametrize("solver", ["sqp_hpipm", "ipopt"])
def test_compiled_derivatives_give_the_same_solutions_as_casadi_ad(solver):
    fast = envs.make_mpc("chain_mass", n_mass=3, N=8, solver=solver)
    plain = envs.make_mpc("chain_mass", n_mass=3, N=8, solver=solver, jit=False)
    env = envs.make_env("chain_mass", n_mass=3)
    s, _ = env.reset(seed=3)
    for _ in range(5):
        a, b = fast.solve(s), plain.solve(s)
        assert a.success and b.success
        assert a.iterations == b.iterations
        np.testing.assert_allclose(a.u0, b.u0, atol=1e-9)
        s, *_ = env.step(a.u0)


def closed_loop_batch(mpc, env, n: int, seed: int):
    """n closed-loop states of the true env under π + noise, with their shifted warm starts."""
    rng = np.random.default_rng(seed)
    s, _ = env.reset(seed=seed)
    S, warm, ws = [], [], None
    for _ in range(n):
        sol = mpc.solve(s, warm_start=ws)
        S.append(s), warm.append(ws)
        noise = 0.5 * rng.standard_normal(mpc.nu) * (mpc.ocp.u_ub - mpc.ocp.u_lb) / 2
        s, *_ = env.step(np.clip(sol.u0 + noise, mpc.ocp.u_lb, mpc.ocp.u_ub))
        ws = mpc.shift(sol)
    return np.array(S), warm


@pytest.mark.parametrize("backend", mpc_core.PARALLEL_BACKENDS)
def test_parallel_batch_and_backward_equal_sequential(backend):
    mpc = envs.make_mpc("chain_mass", n_mass=3, N=8)
    env = envs.make_env("chain_mass", n_mass=3)
    S, warm = closed_loop_batch(mpc, env, 24, seed=5)
    seq = mpc.solve_batch(S, warm_starts=warm, workers=1)
    assert any(np.any(np.isclose(sol.u0, mpc.ocp.u_lb) | np.isclose(sol.u0, mpc.ocp.u_ub)) for sol in seq), \
        "no sampled state has an input at its bound"
    for _ in range(3):  # repeated: a race between the threads' solvers would show as a mismatch
        par = mpc.solve_batch(S, warm_starts=warm, workers=2, backend=backend)
        for a, b in zip(seq, par):
            assert (a.success, a.iterations) == (b.success, b.iterations)
            np.testing.assert_array_equal(a.w, b.w)
            np.testing.assert_array_equal(a.lam_g, b.lam_g)
    assert (mpc._processes is not None) == (backend == "processes")
    if backend == "processes":  # the worker took part of each batch (dynamically scheduled)
        assert 0 < mpc._processes[0].items_sent < 3 * len(S)
    outputs = []
    for workers in (1, 2):
        layer = mpc_core.MPCLayer(mpc, workers=workers, backend=backend)
        obs = torch.as_tensor(S).requires_grad_()
        theta = torch.as_tensor(mpc.theta).requires_grad_()
        v = torch.as_tensor(np.random.default_rng(0).standard_normal((len(S), mpc.nu)))
        (layer(obs, theta=theta, warm_starts=warm) * v).sum().backward()
        grad_policy = (theta.grad.clone(), obs.grad.clone())
        theta.grad, obs.grad = None, None
        layer.value(obs, theta=theta, warm_starts=warm).sum().backward()
        outputs.append((*grad_policy, theta.grad.clone(), obs.grad.clone()))
    mpc.close()
    for a, b in zip(*outputs):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert outputs[0][0].abs().max() > 0


@pytest.fixture(scope="module")
def cold_linear_batch():
    """linear_system (N = 40, sqp_hpipm_direct) and 32 cold states uniform in its state bounds: most
    of their adjoints take the full-matrix LU (a kept state row whose slack sits at 0), some are polished."""
    from envs import linear_system
    mpc = envs.make_mpc("linear_system", N=40, solver="sqp_hpipm_direct")
    S = np.random.default_rng(3).uniform(linear_system.S_LB, linear_system.S_UB, size=(32, 2))
    yield mpc, S
    mpc.close()


def test_process_vjps_bring_back_their_active_sets(cold_linear_batch):
    mpc, S = cold_linear_batch
    V = np.random.default_rng(4).standard_normal((len(S), mpc.nu))
    seq = mpc.solve_batch(S)
    G_seq = np.array([mpc.policy_vjps(sol, v)[0] for sol, v in zip(seq, V)])
    par = mpc.solve_batch(S, workers=2, backend="processes")
    sent = mpc._processes[0].items_sent
    G_par, Gs_par = mpc.policy_vjps_batch(par, V, workers=2, backend="processes")
    assert mpc._processes[0].items_sent > sent  # some VJPs ran in the worker
    np.testing.assert_array_equal(G_par, G_seq)
    np.testing.assert_array_equal(Gs_par, np.array([mpc.policy_vjps(sol, v)[1] for sol, v in zip(seq, V)]))
    flags = [(a._kkt.polished, a._kkt.riccati_singular, a._kkt.degenerate) for a in seq]
    assert [(b._kkt.polished, b._kkt.riccati_singular, b._kkt.degenerate) for b in par] == flags
    assert sum(f[1] for f in flags) >= len(S) // 4 and any(f[0] for f in flags), "no sparse-LU or polished sample"
    # a second VJP of the same solutions (here, in this process) starts from the returned active set
    np.testing.assert_array_equal(mpc.policy_vjps_batch(par, V)[0], G_seq)


@pytest.mark.parametrize("task", ["linear_system", "chain_mass", "cstr"])
def test_banded_lu_solves_the_kkt_system_as_superlu(task, cold_linear_batch):
    """The full-matrix fallback (banded LU in the stage order) against SuperLU of the assembled
    matrix, at solutions whose Riccati recursion met a singular stage block (linear_system, cstr)."""
    if task == "linear_system":
        mpc, S = cold_linear_batch
        sols = mpc.solve_batch(S[:12])
    else:
        mpc = envs.make_mpc(task, **TASK_SIZES[task])
        sols = []
        for seed in range(4):
            s, p_stage = reset_state(task, mpc, seed)
            sols.append(mpc.solve(s, p_stage=p_stage))
    stages = mpc.transcription("V").stage_kkt(mpc.jit)
    assert stages.banded
    rng = np.random.default_rng(5)
    for sol in sols:
        mpc.policy_vjps(sol, np.ones(mpc.nu))
        kkt = sol._kkt
        blocks = stages.blocks(kkt.w, kkt.lam_g, sol.P)
        K, lu, regularized = stages.factorization(blocks, kkt.mask)
        assert K is None and not regularized  # the banded path
        rhs = rng.standard_normal((stages.n, 2))
        reference = spla.splu(stages.matrix(blocks, kkt.mask)).solve(rhs)
        np.testing.assert_allclose(lu.solve(rhs), reference, rtol=1e-9, atol=1e-9 * np.abs(reference).max())
    if task != "chain_mass":
        assert any(sol._kkt.riccati_singular for sol in sols)


@pytest.mark.parametrize("task", envs.TASKS)
def test_constant_kkt_blocks_are_detected_and_cached_by_theta(task):
    """`blocks_constant` holds exactly for the tasks whose MPC is a QP at fixed θ (linear_system,
    hvac); their cached blocks equal the blocks evaluated at another point, other multipliers and
    another state, and a new θ gets its own."""
    mpc, sol, _ = solved_with_action(task)
    stages = mpc.transcription("V").stage_kkt(mpc.jit)
    assert stages.blocks_constant == (task in ("linear_system", "hvac"))
    rng = np.random.default_rng(6)
    w, lam = sol.w + 0.1 * rng.standard_normal(sol.w.size), sol.lam_g + rng.standard_normal(sol.lam_g.size)
    P = sol.P.copy()
    P[:mpc.nx] += 0.05  # another state
    at_point = stages._point_blocks(w, lam, P)
    if not stages.blocks_constant:
        assert any(not np.allclose(a, b) for a, b in zip(at_point, stages._point_blocks(sol.w, sol.lam_g, sol.P)))
        return
    for cached, fresh in zip(stages.blocks(sol.w, sol.lam_g, sol.P), at_point):
        np.testing.assert_allclose(cached, fresh, rtol=1e-12, atol=1e-12)
    theta_in_P = mpc.transcription("V").theta_in_P
    P[theta_in_P] += 0.01 * rng.standard_normal(mpc.n_theta)
    new_theta = stages.blocks(sol.w, sol.lam_g, P)
    for cached, fresh in zip(new_theta, stages._point_blocks(sol.w, sol.lam_g, P)):
        np.testing.assert_array_equal(cached, fresh)


def test_factorizations_are_shared_by_theta_and_active_set_with_the_same_gradient(cold_linear_batch):
    """A QP's KKT factorization depends on θ and the active set only: samples of a batch with
    the same active set (polished or not) share one, and each gradient equals the one from a
    factorization of its own point; another θ gets its own factorization."""
    mpc, S = cold_linear_batch
    stages = mpc.transcription("V").stage_kkt(mpc.jit)
    V = np.random.default_rng(7).standard_normal((len(S), mpc.nu))
    sols = mpc.solve_batch(S)
    grads = [mpc.policy_vjps(sol, v) for sol, v in zip(sols, V)]
    lus = [id(sol._kkt.full_lu) for sol in sols if sol._kkt.full_lu is not None]  # None: the Riccati recursion
    assert len(lus) - len(set(lus)) >= 4  # shared
    for sol, v, (g_theta, g_s) in zip(sols, V, grads):
        kkt = sol._kkt
        if kkt.full_lu is None:
            continue
        kkt.matrix, kkt.full_lu, kkt.regularized = stages.factorization(stages._point_blocks(kkt.w, kkt.lam_g, sol.P),
                                                                        kkt.mask)
        g_theta_own, g_s_own = mpc.policy_vjps(sol, v)
        np.testing.assert_allclose(g_theta, g_theta_own, rtol=1e-10, atol=1e-12 * np.abs(g_theta_own).max())
        np.testing.assert_allclose(g_s, g_s_own, rtol=1e-10, atol=1e-12 * np.abs(g_s_own).max())
    kkt = next(sol._kkt for sol in sols if sol._kkt.full_lu is not None)
    P = sols[0].P.copy()
    P[mpc.transcription("V").theta_in_P] += 0.01
    assert stages.point_factorization(kkt.w, kkt.lam_g, P, kkt.mask)[1] is not \
        stages.point_factorization(kkt.w, kkt.lam_g, sols[0].P, kkt.mask)[1]


def test_predicted_singular_stage_blocks_are_singular(cold_linear_batch):
    """The a-priori test for a singular Riccati stage block (a kept state-only h row with its
    slack at 0) only flags active sets on which the compiled recursion indeed fails, and it
    flags all of linear_system's: the path is skipped without changing a gradient."""
    mpc, S = cold_linear_batch
    stages = mpc.transcription("V").stage_kkt(mpc.jit)
    recursion = stages.compiled_sensitivity(1)
    predicted = 0
    for sol in mpc.solve_batch(S):
        kkt = mpc.active_set(sol)
        g_theta, g_s = recursion(kkt.w, kkt.lam_g, sol.P, kkt.mask[stages.maskable], np.ones((1, 1)))
        failed = not (np.all(np.isfinite(g_theta)) and np.all(np.isfinite(g_s)))
        flagged = stages.singular_stage_block(kkt.keep_rows, kkt.free)
        assert flagged == failed
        predicted += flagged
    assert predicted >= len(S) // 4


def test_dead_worker_process_hands_its_items_back(cold_linear_batch):
    mpc, S = cold_linear_batch
    seq = mpc.solve_batch(S)
    mpc.solve_batch(S, workers=2, backend="processes")
    mpc._processes[0].process.kill()  # the worker dies
    with pytest.warns(RuntimeWarning, match="MPC worker process failed"):
        par = mpc.solve_batch(S, workers=2, backend="processes")
    for a, b in zip(seq, par):
        np.testing.assert_array_equal(a.w, b.w)
    assert mpc._processes is None and mpc._processes_failed
    again = mpc.solve_batch(S, workers=2, backend="processes")  # threads from now on
    np.testing.assert_array_equal(again[-1].w, seq[-1].w)
    mpc._processes_failed = False


def test_worker_processes_follow_solver_settings(cold_linear_batch):
    mpc, S = cold_linear_batch
    mpc.solve_batch(S, workers=2, backend="processes")
    first = mpc._processes
    mpc.solve_batch(S, workers=2, backend="processes")
    assert mpc._processes is first  # kept between calls
    tol = mpc.tol
    mpc.tol = 1e-3
    loose = mpc.solve_batch(S, workers=2, backend="processes")
    assert mpc._processes is not first  # new workers, forked with the new tolerance
    np.testing.assert_array_equal(loose[-1].w, mpc.solve(S[-1]).w)
    mpc.tol = tol
    with pytest.raises(ValueError, match="unknown parallel backend 'ray'"):
        mpc.solve_batch(S, workers=2, backend="ray")
    with pytest.raises(ValueError, match="unknown parallel backend"):
        mpc_core.MPCLayer(mpc, backend="process")


def test_buffered_solver_reports_each_calls_own_statistics():
    mpc = envs.make_mpc("linear_system", N=10, solver="ipopt")
    s = np.array([0.5, 0.5])
    cold = mpc.solve(s)
    warm = mpc.solve(s, warm_start=cold)
    again = mpc.solve(s)
    assert cold.iterations == again.iterations > warm.iterations
    stats = mpc._get_solver("V", "ipopt", False).stats()
    assert stats["iter_count"] == cold.iterations
    assert 0 < stats["n_call_nlp_jac_g"] <= 2 * cold.iterations + 2  # this call's count, not a running sum


def test_a_solve_that_fails_inside_the_plugin_is_reported_not_raised():
    mpc = envs.make_mpc("chain_mass", n_mass=3, N=8)
    sol = mpc.solve(np.zeros(mpc.nx))  # all masses at one point: the spring force is 0/0
    assert not sol.success
    assert np.all(np.isfinite(sol.u0))
    assert np.all(sol.u0 >= mpc.ocp.u_lb) and np.all(sol.u0 <= mpc.ocp.u_ub)
