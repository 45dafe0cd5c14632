"""The disk cache of compiled per-stage Functions (mpc_core.cache_dir): compiled once, loaded by
later processes, keyed by the problem, equal to CasADi's VM, and a VM fallback without compiler."""

import json
import os
import subprocess
import sys
import warnings

import casadi as ca
import numpy as np
import pytest

import mpc_core
from mpc_core import MPC, ParametricOCP, compile_cache

HAVE_COMPILER = mpc_core.c_compiler() is not None
STATE = np.array([0.9, -0.3])
THETA0 = {"A": np.array([[1.0, 0.1], [0.0, 1.0]]), "q": [1.0, 2.0]}


def tiny_ocp(b: float = 0.1) -> ParametricOCP:
    """A 2-state OCP with an active input bound and a relaxed state constraint at STATE."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    A, q = ca.SX.sym("A", 2, 2), ca.SX.sym("q", 2)
    return ParametricOCP(
        x=x, u=u, theta={"A": A, "q": q},
        dynamics=A @ x + ca.vertcat(0.5 * b, b) * u + 0.01 * ca.sin(x),
        stage_cost=ca.dot(q, x**2) + 0.1 * u**2, terminal_cost=ca.dot(q, x**2),
        u_lb=[-1], u_ub=[1], h=x[0] - 1.0, h_weight=[10.0], N=6, gamma=0.95)


def results(mpc: MPC, sol=None) -> dict:
    sol = mpc.solve(STATE) if sol is None else sol
    return {"u0": np.asarray(sol.u0), "dpi": mpc.policy_jacobian(sol), "dV": mpc.value_gradient(sol),
            "vjp": mpc.policy_vjp(sol, np.array([0.7]))}


def child() -> None:
    """Run in a fresh process: the same problem, default MPC; print compile_stats and results."""
    out = results(MPC(tiny_ocp(), THETA0, solver="ipopt", tol=1e-10))
    print(json.dumps({"stats": mpc_core.compile_stats(), **{k: v.tolist() for k, v in out.items()}}))


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv(mpc_core.CACHE_DIR_ENV, str(folder))
    return folder


def test_cache_dir_default_and_override(monkeypatch, tmp_path):
    monkeypatch.delenv(mpc_core.CACHE_DIR_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert mpc_core.cache_dir() == str(tmp_path / "xdg" / "mpc-rl")
    monkeypatch.delenv("XDG_CACHE_HOME")
    default = mpc_core.cache_dir()
    assert default == os.path.join(os.path.expanduser("~"), ".cache", "mpc-rl")
    repo = os.path.dirname(os.path.dirname(os.path.abspath(mpc_core.__file__)))  # mpc_core/__init__.py
    assert not os.path.abspath(default).startswith(repo + os.sep)  # never inside the repo
    monkeypatch.setenv(mpc_core.CACHE_DIR_ENV, str(tmp_path / "mine"))
    assert mpc_core.cache_dir() == str(tmp_path / "mine")


@pytest.mark.skipif(not HAVE_COMPILER, reason="needs a C compiler")
def test_second_process_loads_from_cache_and_matches_vm(cache):
    before = mpc_core.compile_stats()
    mpc = MPC(tiny_ocp(), THETA0, solver="ipopt", tol=1e-10)  # default jit: compile
    assert mpc.jit
    first = results(mpc)
    stats = mpc_core.compile_stats()
    n_compiled = stats["compiled"] - before["compiled"]
    assert n_compiled > 0 and stats["loaded"] == before["loaded"]
    files = sorted(os.listdir(cache))
    assert files and all(f.endswith(".so") and not f.startswith(".") for f in files)  # no temporary leftovers

    # The same problem in a fresh process: nothing compiled, everything from the cache, same numbers.
    tests_dir = os.path.dirname(os.path.abspath(__file__))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([tests_dir, os.path.dirname(tests_dir)])}
    proc = subprocess.run([sys.executable, "-c", "import test_compile_cache as t; t.child()"], env=env,
                          capture_output=True, text=True, timeout=120, check=True)
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["stats"]["compiled"] == 0 and out["stats"]["loaded"] == n_compiled, out["stats"]
    for key, value in first.items():
        np.testing.assert_allclose(out[key], value, rtol=1e-12, atol=1e-12)
    assert sorted(os.listdir(cache)) == files

    # Compiled and VM Functions agree at the same solution.
    vm = MPC(tiny_ocp(), THETA0, solver="ipopt", tol=1e-10, jit=False)
    sol = vm.solve(STATE)
    assert np.any(mpc.policy_jacobian(sol) != 0)
    for key, value in results(mpc, sol).items():
        np.testing.assert_allclose(value, results(vm, sol)[key], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(first["u0"], sol.u0, atol=1e-8)

    # A different problem gets different keys (new entries); the same one reuses them.
    n_before = mpc_core.compile_stats()["compiled"]
    other = MPC(tiny_ocp(b=0.2), THETA0, solver="ipopt", tol=1e-10)
    results(other)
    assert mpc_core.compile_stats()["compiled"] > n_before
    stage_files = [f for f in os.listdir(cache) if f.startswith("stage_kkt_")]
    assert len(stage_files) == 2, stage_files
    n_before = mpc_core.compile_stats()["compiled"]
    results(MPC(tiny_ocp(b=0.2), THETA0, solver="ipopt", tol=1e-10))
    assert mpc_core.compile_stats()["compiled"] == n_before


def test_compiled_function_equals_vm_and_recovers_damaged_entry(cache):
    if not HAVE_COMPILER:
        pytest.skip("needs a C compiler")
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 2)
    expr = [ca.sin(x) * p[0] + ca.exp(-x**2) * p[1], ca.jacobian(ca.sumsqr(x) * ca.cos(p[0]), x)]
    vm = compile_cache._stage_function("cache_probe", [x, p], expr, False)
    compiled = compile_cache._stage_function("cache_probe", [x, p], expr, True)
    rng = np.random.default_rng(0)
    for _ in range(5):
        args = [rng.standard_normal(3), rng.standard_normal(2)]
        for a, b in zip(compiled(*args), vm(*args)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-14)
    # A damaged entry (never loaded in this process: dlopen would reuse a loaded one) is recompiled.
    damaged = ca.Function("cache_probe_2", [x, p], expr)
    path, _ = compile_cache._cache_entry(damaged, compile_cache.c_compiler())
    with open(path, "wb") as f:
        f.write(b"not a shared library")
    n = mpc_core.compile_stats()["compiled"]
    again = compile_cache._stage_function("cache_probe_2", [x, p], expr, True)
    assert mpc_core.compile_stats()["compiled"] == n + 1
    np.testing.assert_allclose(np.asarray(again(*args)[0]), np.asarray(vm(*args)[0]), rtol=1e-12)


def test_no_compiler_one_warning_and_vm_results(cache, monkeypatch):
    monkeypatch.setattr(compile_cache, "c_compiler", lambda: None)  # the module whose functions call it
    monkeypatch.setattr(compile_cache, "_NO_COMPILER_WARNED", False)
    reference = MPC(tiny_ocp(), THETA0, solver="ipopt", tol=1e-10, jit=False)
    sol = reference.solve(STATE)
    expected = results(reference, sol)
    before = mpc_core.compile_stats()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        default = MPC(tiny_ocp(), THETA0, solver="ipopt", tol=1e-10)  # jit=None: no compiler -> VM
        forced = MPC(tiny_ocp(b=0.2), THETA0, solver="sqp_hpipm", tol=1e-10, jit=True)
        got = results(default, sol)
        results(forced)
        results(MPC(tiny_ocp(), THETA0, solver="ipopt", tol=1e-10))
    messages = [str(w.message) for w in caught]
    assert sum("no C compiler" in m for m in messages) == 1, messages
    assert not default.jit
    assert mpc_core.compile_stats() == before
    assert not cache.exists() or not os.listdir(cache)
    for key, value in expected.items():
        np.testing.assert_allclose(got[key], value, rtol=1e-12, atol=1e-12)
