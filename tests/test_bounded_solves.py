"""Every solver call ends in bounded time (MPC's time_limit), a NaN/inf starting point fails at
once, and MPC.interrupt() ends a solve that would not end (issue: no solve may hang a run).

The NaN problem: x+ = x + 0.5 u + c·sqrt(x + 1) is NaN for x < -1. Started at s = -2 it is NaN at
the starting point; with the cost (x + 2)² the optimum pulls the iterates into the NaN region
(fatrop then loops forever whatever its max_iter: the guard process ends it)."""

import os
import threading
import time

import casadi as ca
import numpy as np
import pytest

import envs
from mpc_core import (INTERRUPTED_STATUS, NONFINITE_STATUSES, SOLVERS, TIMEOUT_STATUSES, MPC, ParametricOCP)

LIMIT_S = 2.0  # time limit of the NaN problems [s]


def nan_ocp(target: float) -> ParametricOCP:
    x, u, c = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("c")
    return ParametricOCP(x=x, u=u, theta={"c": c}, dynamics=x + 0.5 * u + c * ca.sqrt(x + 1),
                         stage_cost=(x - target) ** 2 + u ** 2, terminal_cost=(x - target) ** 2,
                         u_lb=[-1.0], u_ub=[1.0], N=10, gamma=1.0)


@pytest.mark.parametrize("solver", SOLVERS)
def test_nonfinite_starting_point_fails_at_once_with_the_last_good_action(solver):
    mpc = MPC(nan_ocp(target=0.5), {"c": [0.1]}, solver=solver, time_limit=LIMIT_S)
    try:
        good = mpc.solve([1.0])
        assert good.success and not good.nonfinite, good.status
        warm = mpc.shift(good)
        for start, expected_u0 in ((None, None), (warm, warm.u0)):
            t0 = time.perf_counter()
            bad = mpc.solve([-2.0], warm_start=start)
            elapsed = time.perf_counter() - t0
            assert not bad.success and bad.nonfinite and not bad.timed_out
            assert bad.status in NONFINITE_STATUSES, bad.status
            assert elapsed < 0.5, elapsed  # at once: no iterations on NaN values
            assert -1.0 <= bad.u0[0] <= 1.0
            if expected_u0 is not None:  # the warm start's first input: the last good plan's
                np.testing.assert_array_equal(bad.u0, expected_u0)
        assert mpc.solve_nonfinite == 2 and mpc.solve_timeouts == 0
    finally:
        mpc.close()


@pytest.mark.parametrize("solver", SOLVERS)
def test_iterates_that_turn_nan_end_within_the_limit(solver):
    mpc = MPC(nan_ocp(target=-2.0), {"c": [0.1]}, solver=solver, time_limit=LIMIT_S, fallback=False)
    try:
        t0 = time.perf_counter()
        sol = mpc.solve([1.0])
        elapsed = time.perf_counter() - t0
        assert not sol.success, sol.status
        assert elapsed <= 1.2 * LIMIT_S, (elapsed, sol.status)
        assert np.isfinite(sol.u0).all() and -1.0 <= sol.u0[0] <= 1.0
        if solver == "fatrop":  # it does not stop by itself: the guard process is killed
            assert sol.timed_out and sol.status in TIMEOUT_STATUSES and mpc.solve_timeouts == 1
    finally:
        mpc.close()


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_solve_slower_than_the_limit_ends_within_twice_the_limit(solver):
    """cartpole's cold swing-up solve (N 40) takes 0.1-2 s without a limit (59 IPOPT iterations,
    22 SQP, 61 fatrop, 2000 sqp_hpipm_direct: measured); with a 0.05 s limit it ends within 0.1 s
    and is not retried with IPOPT."""
    limit = 0.05
    mpc = envs.make_mpc("cartpole", N=40, solver=solver, time_limit=limit, max_iter=2000)
    unlimited = envs.make_mpc("cartpole", N=40, solver="ipopt", time_limit=None)
    try:
        obs, _ = envs.make_env("cartpole").reset(seed=3)
        mpc.solve(obs, theta=mpc.theta * 1.01)  # builds the solvers (and the guard process)
        elapsed = []
        for _ in range(3):  # the fastest of three (a loaded machine can stretch one iteration past the limit)
            t0 = time.perf_counter()
            sol = mpc.solve(obs)
            elapsed.append(time.perf_counter() - t0)
            assert sol.timed_out and sol.status in TIMEOUT_STATUSES and not sol.success, sol.status
            assert sol.solver == solver  # no IPOPT retry after a timeout
        assert min(elapsed) <= 2 * limit, elapsed
        assert mpc.solve_timeouts >= 2
        # the next solves work (fatrop: in a new guard process), warm-started at the optimum (the
        # first call of a new fatrop instance pays its set-up, tens of ms)
        optimum = unlimited.solve(obs)
        mpc.solve(obs, warm_start=optimum)
        again = mpc.solve(obs, warm_start=optimum)
        assert optimum.success and again.success and not again.timed_out, again.status
        np.testing.assert_allclose(again.u0, optimum.u0, atol=1e-5)
    finally:
        mpc.close()
        unlimited.close()


def test_guarded_fatrop_solves_equal_unguarded_ones_in_closed_loop():
    """The guard process runs the same solver on the same inputs: closed-loop cstr solves agree
    bitwise with and without it (time_limit None is the code path without the mechanism)."""
    guarded, plain = envs.make_mpc("cstr"), envs.make_mpc("cstr", time_limit=None)
    try:
        env = envs.make_env("cstr")
        obs, _ = env.reset(seed=7)
        warm_g = warm_p = None
        for _ in range(15):
            a, b = guarded.solve(obs, warm_start=warm_g), plain.solve(obs, warm_start=warm_p)
            assert a.success and b.success and a.solver == b.solver == "fatrop"
            np.testing.assert_array_equal(a.w, b.w)
            np.testing.assert_array_equal(a.lam_g, b.lam_g)
            warm_g, warm_p = guarded.shift(a), plain.shift(b)
            obs, *_ = env.step(a.u0)
    finally:
        guarded.close()
        plain.close()


def test_interrupt_ends_a_hung_solve_and_fails_the_next_ones():
    mpc = MPC(nan_ocp(target=-2.0), {"c": [0.1]}, solver="fatrop", time_limit=60.0, fallback=False)
    try:
        result = {}
        thread = threading.Thread(target=lambda: result.update(sol=mpc.solve([1.0])))  # never ends by itself
        t0 = time.perf_counter()
        thread.start()
        time.sleep(1.0)  # the solve is running (in the thread's guard process)
        mpc.interrupt()
        thread.join(timeout=5.0)
        assert not thread.is_alive() and time.perf_counter() - t0 < 2.5
        assert result["sol"].status == INTERRUPTED_STATUS and not result["sol"].success
        assert result["sol"].solve_time > 0.5  # it was running, not refused at the start
        t0 = time.perf_counter()
        later = mpc.solve([0.2])
        assert later.status == INTERRUPTED_STATUS and time.perf_counter() - t0 < 0.1
    finally:
        mpc.close()


def test_interrupt_ends_a_batch_over_worker_processes():
    mpc = envs.make_mpc("cstr")
    try:
        env = envs.make_env("cstr")
        S = np.stack([env.reset(seed=i)[0] for i in range(32)])
        sols = mpc.solve_batch(S, workers=2, backend="processes")
        assert all(s.success for s in sols)
        mpc.interrupt()
        t0 = time.perf_counter()
        sols = mpc.solve_batch(S, workers=2, backend="processes")
        assert time.perf_counter() - t0 < 1.0
        assert all(s.status == INTERRUPTED_STATUS for s in sols)
    finally:
        mpc.close()


def test_time_limit_is_checked():
    with pytest.raises(ValueError, match="time_limit"):
        MPC(nan_ocp(0.5), {"c": [0.1]}, time_limit=0.0)
    with pytest.raises(ValueError, match="time_limit"):
        MPC(nan_ocp(0.5), {"c": [0.1]}, time_limit=float("inf"))


HUNG_RUN = '''
import glob, os, sys, time
sys.path.insert(0, {repo!r})
import tyro
import mpc_core.parallel, mpc_td3
real_loop = mpc_core.parallel._guard_loop

def hanging_loop(conn, mpc):
    """A guard process whose solver calls never return once the run has written a checkpoint."""
    solvers = mpc._thread_local.solvers
    for key, solver in list(solvers.items()):
        def hung(_solver=solver, **inputs):
            if glob.glob("runs/*/checkpoint.cleanrl_model"):
                open({hang_file!r}, "w").close()
                time.sleep(3600)
            return _solver(**inputs)
        solvers[key] = hung
    real_loop(conn, mpc)

mpc_core.parallel._guard_loop = hanging_loop  # _GuardProcess looks it up there
sys.exit(130 if mpc_td3.main(tyro.cli(mpc_td3.Args)).interrupted else 0)
'''


def test_sigterm_during_a_hung_solve_ends_the_run_with_its_checkpoint(tmp_path):
    """mpc_td3.py on cstr (fatrop, guarded) whose solves hang from the first checkpoint on: SIGTERM
    ends the run within seconds, far below the 120 s solve limit, with exit code 130 and a
    checkpoint that loads safely."""
    import glob
    import signal
    import subprocess
    import sys
    from pathlib import Path

    import torch

    repo = str(Path(__file__).resolve().parents[1])
    hang_file = str(tmp_path / "hung")
    (tmp_path / "run.py").write_text(HUNG_RUN.format(repo=repo, hang_file=hang_file))
    options = dict(env="cstr", total_timesteps=600, learning_starts=50, actor_starts=150, batch_size=4,
                   eval_episodes=1, eval_frequency=100, mpc_time_limit=120)
    argv = [sys.executable, "run.py"] + [f"--{key.replace('_', '-')}={value}" for key, value in options.items()]
    proc = subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        while not os.path.exists(hang_file) and time.time() < deadline and proc.poll() is None:
            time.sleep(0.1)
        assert os.path.exists(hang_file), proc.communicate(timeout=5)
        time.sleep(0.5)  # the solve is hung now
        t0 = time.time()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
        elapsed = time.time() - t0
    finally:
        proc.kill()
    assert proc.returncode == 130, (out[-3000:], err[-2000:])
    assert elapsed < 20, elapsed  # the solve limit is 120 s
    (path,) = glob.glob(str(tmp_path / "runs/*/checkpoint.cleanrl_model"))
    saved = torch.load(path, weights_only=True)
    assert 100 <= saved["step"] < 600
    assert "interrupted after" in out and "timed out 0" in out, out
