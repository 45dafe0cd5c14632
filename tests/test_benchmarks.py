"""The benchmark scripts run on their smallest size, write their CSVs, and their methods agree."""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import csv
import shutil

import numpy as np

from benchmarks import sensitivity_timings, solve_timings

HAVE_COMPILER = shutil.which("gcc") is not None or shutil.which("cc") is not None


def read_csv(path):
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return reader.fieldnames, list(reader)


def test_sensitivity_timings_smallest(tmp_path):
    out = tmp_path / "sens.csv"
    args = sensitivity_timings.Args(n_masses=(3,), N=10, n_sweep=3, fd_points=1, numpy_points=1, repeats=1,
                                    jit=HAVE_COMPILER, out=str(out))
    rows, diffs = sensitivity_timings.main(args)
    header, table = read_csv(out)
    assert header == ["n", "finitedifferences", "numpy", "splinalg", "mpc_core", "mpc_core_vjp", "solve"]
    assert len(table) == 1 and table[0]["n"] == "3"
    assert all(float(table[0][c]) > 0 for c in header[1:])
    assert out.with_suffix(".png").stat().st_size > 0
    d = diffs[0]
    assert d["numpy"] < 1e-9 and d["mpc_core"] < 1e-7 and d["mpc_core_vjp"] < 1e-7, d
    assert d["finitedifferences"] < 1e-2, d  # forward differences: O(step) and solver-tolerance errors
    assert np.isfinite(rows[0]["mpc_core"])


def test_solve_timings_smallest(tmp_path):
    out = tmp_path / "solve.csv"
    args = solve_timings.Args(n_masses=(3,), N=10, steps=3, jit=False, out=str(out))
    rows = solve_timings.main(args)
    header, table = read_csv(out)
    assert header == list(solve_timings.COLUMNS)
    expected = {(env, solver, start) for env in ("chain_mass", "linear_system")
                for solver in args.solvers for start in solve_timings.STARTS}
    assert {(r["env"], r["solver"], r["start"]) for r in table} == expected
    for r in rows:
        assert r["median_ms"] > 0 and r["speedup_vs_ipopt_cold"] > 0
        if r["failures"] == 0:  # every solver finds IPOPT's solution (to IPOPT's accuracy: on linear_system
            # IPOPT's own warm and cold solves differ by ~1e-6, its relaxed bounds and tol 1e-8)
            assert r["max_u0_diff"] < (1e-6 if r["env"] == "chain_mass" else 1e-4), r
    assert all(r["failures"] == 0 for r in rows if r["solver"] == "ipopt")


def test_vector_env_speed_smallest(tmp_path):
    from benchmarks import vector_env_speed

    out = tmp_path / "vector.csv"
    args = vector_env_speed.Args(env="linear_system", horizon=5, num_envs=(1, 2), async_num_envs=(), total_timesteps=50,
                                 learning_starts=10, actor_starts=30, buffer_transitions=20, batch_size=4, repeats=2, run_repeats=1,
                                 out=str(out))
    rows = vector_env_speed.main(args)
    header, table = read_csv(out)
    assert header == list(vector_env_speed.COLUMNS) and len(table) == len(rows)
    values = {r["quantity"]: r["value"] for r in rows if r["section"] == "buffer"}
    n_obs, n_act = 2, 1
    # the arrays (float64) and per side: kind, success, u0 (float64), w, lam_x, lam_g (float32)
    import envs

    mpc = envs.make_mpc("linear_system", N=5)
    nw, ng = (max(mpc.transcription(k).nw for k in "VQ"), max(mpc.transcription(k).ng for k in "VQ"))
    assert values["bytes per transition, ReplayBuffer (arrays, float32 warm starts)"] == \
        8 * (2 * n_obs + n_act + 2) + 2 * (2 + 8 * n_act + 4 * (2 * nw + ng))
    assert values["1e6 transitions, ReplayBuffer"] < values["1e6 transitions, previous buffer"]
    sps = {(r["quantity"], r["num_envs"]): r["value"] for r in rows if r["section"] == "SPS"}
    assert {q for q, _ in sps} == {"collecting", "critic warm-up", "MPC actor updates", "all"}
    assert all(v > 0 for v in sps.values())


def test_sqp_hpipm_builds_smallest(tmp_path):
    from benchmarks import sqp_hpipm_builds
    out = tmp_path / "builds.csv"
    rows = sqp_hpipm_builds.main(sqp_hpipm_builds.Args(qp_n_masses=(3,), batch=4, repeats=1, out=str(out)))
    qp = next(r for r in rows if r["part"] == "one_qp")
    assert qp["casadi_status"] == 0 and qp["casadi_iterations"] > 0 and qp["casadi_ms"] > 0
    if "avx2_ms" in qp:  # the same QP, the same iterations and solution on the AVX2 build
        assert qp["avx2_iterations"] == qp["casadi_iterations"] and qp["max_difference"] < 1e-10
    batch = [r for r in rows if r["part"] == "batch"]
    assert {(r["solver"].split(" ")[0], r["workers"]) for r in batch} >= {
        ("sqp_hpipm", 1), ("sqp_hpipm", 2), ("sqp_hpipm_direct", 1), ("sqp_hpipm_direct", 2)}
    assert all(r["ms_per_solve"] > 0 for r in batch)
    header, table = read_csv(out)
    assert len(table) == len(rows) and "ms_per_solve" in header
