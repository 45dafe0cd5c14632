"""The two SQP + HPIPM solvers and the two HPIPM builds, measured in one process.

1. One QP, two HPIPM builds: the last QP of a chain_mass solve (N = 40) by sqp_hpipm_direct, solved
   REPEATS times by CasADi's HPIPM build and by the AVX2/FMA build (`python hpipm_qp.py --fetch`):
   ms per QP, HPIPM iterations, ms per iteration, max difference of the solutions.
2. Small stages in batches, as in training: chain_mass n_mass 3, N = 10, B warm-started solves
   (each from the solver's own solution at the same state, shifted) by `solve_batch` on 1 and 2
   threads, for sqp_hpipm (CasADi's sqpmethod + HPIPM plugin), sqp_hpipm_direct with CasADi's
   build and with the AVX2 build; median ms per solve over REPEATS interleaved rounds.

    python benchmarks/sqp_hpipm_builds.py      # ~1 min; without the AVX2 build its rows are skipped
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import write_csv  # noqa: E402
import envs  # noqa: E402
import hpipm_qp  # noqa: E402
import mpc_core  # noqa: E402


@dataclasses.dataclass
class Args:
    qp_n_masses: tuple[int, ...] = (3, 5, 6)
    """chain_mass sizes of part 1 (N = 40)"""
    batch: int = 64
    """states of part 2"""
    repeats: int = 5
    """timing repetitions (part 1: QP solves; part 2: interleaved rounds)"""
    out: str = "benchmarks/results/sqp_hpipm_builds.csv"
    """CSV output ("" for none)"""


def one_qp(n_mass: int, avx2_dir: str, repeats: int) -> dict:
    mpc = envs.make_mpc("chain_mass", n_mass=n_mass, N=40, solver="sqp_hpipm_direct", fallback=False,
                        solver_options={"sqp_hpipm_direct.library_dir": "casadi"})
    s, _ = envs.make_env("chain_mass", n_mass=n_mass).reset(seed=0)
    assert mpc.solve(s).success
    source = mpc._get_solver("V", "sqp_hpipm_direct", False).qp  # holds the solve's last QP
    row = {"part": "one_qp", "n_mass": n_mass}
    solutions = {}
    for build, folder in (("casadi", None), ("avx2", avx2_dir)):
        if build == "avx2" and folder is None:
            continue
        qp = hpipm_qp.OcpQp(source.dims, mode="speed", tol=1e-8, mu0=mpc_core.HPIPM_MU0, library_dir=folder)
        for name, values in source.data.items():
            qp.data[name][:] = values
        qp.set_masks(**{f"{k}_mask": v for k, v in source.masks.items()})
        status, iterations = qp.solve()
        t0 = time.perf_counter()
        for _ in range(repeats):
            qp.solve()
        ms = 1e3 * (time.perf_counter() - t0) / repeats
        row.update({f"{build}_status": status, f"{build}_iterations": iterations, f"{build}_ms": ms,
                    f"{build}_ms_per_iteration": ms / max(iterations, 1)})
        solutions[build] = np.concatenate([qp.sol["u"], qp.sol["x"], qp.sol["pi"]])
    if "avx2" in solutions:
        row["max_difference"] = float(np.max(np.abs(solutions["avx2"] - solutions["casadi"])))
        row["per_iteration_ratio"] = row["casadi_ms_per_iteration"] / row["avx2_ms_per_iteration"]
    mpc.close()
    return row


def batches(args: Args, avx2_dir: str | None) -> list[dict]:
    env = envs.make_env("chain_mass", n_mass=3)
    S = np.array([env.reset(seed=k)[0] for k in range(args.batch)])
    configs = {"sqp_hpipm": {}, "sqp_hpipm_direct (casadi build)": {
        "solver": "sqp_hpipm_direct", "solver_options": {"sqp_hpipm_direct.library_dir": "casadi"}}}
    if avx2_dir is not None:
        configs["sqp_hpipm_direct (avx2 build)"] = {"solver": "sqp_hpipm_direct",
                                                    "solver_options": {"sqp_hpipm_direct.library_dir": avx2_dir}}
    mpcs = {label: envs.make_mpc("chain_mass", n_mass=3, N=10, **opts) for label, opts in configs.items()}
    warm = {label: [m.shift(s) for s in m.solve_batch(S)] for label, m in mpcs.items()}
    times: dict = {}
    for _ in range(args.repeats):
        for label, m in mpcs.items():
            for workers in (1, 2):
                t0 = time.perf_counter()
                sols = m.solve_batch(S, warm_starts=warm[label], workers=workers)
                times.setdefault((label, workers), []).append(1e3 * (time.perf_counter() - t0) / len(S))
                assert all(s.success for s in sols)
    rows = [{"part": "batch", "solver": label, "workers": w, "ms_per_solve": float(np.median(v))}
            for (label, w), v in times.items()]
    for m in mpcs.values():
        m.close()
    return rows


def main(args: Args) -> list[dict]:
    avx2_dir = hpipm_qp.default_library_dir()
    if avx2_dir is None:
        print("no AVX2 HPIPM build (python hpipm_qp.py --fetch, on a CPU with AVX2 and FMA): its rows are skipped")
    rows = [one_qp(n, avx2_dir, args.repeats * 20) for n in args.qp_n_masses]
    print("| n_mass | HPIPM iterations (casadi / avx2) | ms per QP (casadi / avx2) | ms per iteration (casadi / avx2) |"
          " ratio | max \\|Δ solution\\| |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        if "avx2_ms" in r:
            print(f"| {r['n_mass']} | {r['casadi_iterations']} / {r['avx2_iterations']} | {r['casadi_ms']:.3f} / "
                  f"{r['avx2_ms']:.3f} | {r['casadi_ms_per_iteration']:.3f} / {r['avx2_ms_per_iteration']:.3f} | "
                  f"{r['per_iteration_ratio']:.2f} | {r['max_difference']:.1e} |")
        else:
            print(f"| {r['n_mass']} | {r['casadi_iterations']} / – | {r['casadi_ms']:.3f} / – | "
                  f"{r['casadi_ms_per_iteration']:.3f} / – | – | – |")
    batch_rows = batches(args, avx2_dir)
    print()
    print(f"| solver (chain_mass n_mass 3, N 10, {args.batch} warm solves) | ms per solve, 1 thread | 2 threads |")
    print("|---|---|---|")
    for label in dict.fromkeys(r["solver"] for r in batch_rows):
        one, two = (next(r["ms_per_solve"] for r in batch_rows if r["solver"] == label and r["workers"] == w)
                    for w in (1, 2))
        print(f"| {label} | {one:.2f} | {two:.2f} |")
    rows += batch_rows
    if args.out:
        write_csv(args.out, list(dict.fromkeys(k for r in rows for k in r)), rows)
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
