"""Time to compute the policy gradient ∂π/∂θ on chain_mass (paper section 5.1, Fig. "timings").

The MPC of the chain with n_mass = 3..6 balls, horizon N = 40 and dense learnable cost weights
Q (nx × nx) and R (3 × 3), n_θ = nx² + 9, is solved along a sweep in which the mass of the
third ball (counting the fixed one; for n_mass = 3 the only free ball) is increased step by
step by up to MASS_INCREASE (each solve warm-started from the previous one). At each solution
∂π/∂θ is computed by

    finitedifferences  forward differences, n_θ re-solves warm-started from the solution
    numpy              the reduced KKT system K X = -R (benchmarks/kkt_baselines.py), dense LAPACK solve
    splinalg           the same K and R, scipy.sparse.linalg.spsolve with all n_θ right-hand sides
    mpc_core           mpc.policy_jacobian: Riccati recursion over the stages, nu directions,
                       Jacobian-times-vector products for the θ-derivative of the KKT residual
    mpc_core_vjp       mpc.policy_vjp with one random cotangent v (one adjoint direction)

Every timing includes the active-set detection and the evaluation of the KKT blocks at the
solution (nothing is cached between methods); numpy and splinalg include building the reduced
KKT matrix and R with kkt_baselines.reduced_kkt (whole-NLP CasADi Functions, as a rebuilt NLP would).
`solve` is the IPOPT solve of the same MPC along the sweep (warm-started from the previous
sweep point). With --jit (default) the MPC is built with jit=True: compiled per-stage
functions for mpc_core's sensitivities and for IPOPT's Hessian of the Lagrangian. Results are
milliseconds per policy gradient, averaged over the sweep (per point: the fastest of
--repeats runs, since other jobs share the CPU).

    python benchmarks/sensitivity_timings.py --n-masses 3 4 5 6 --n-sweep 100
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch
import scipy.sparse.linalg as spla
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import write_csv  # noqa: E402
import envs  # noqa: E402
from benchmarks.kkt_baselines import reduced_kkt as textbook_kkt  # noqa: E402

torch.set_num_threads(1)
from envs import chain_mass  # noqa: E402

METHODS = ("finitedifferences", "numpy", "splinalg", "mpc_core", "mpc_core_vjp")
COLUMNS = ("n",) + METHODS + ("solve",)
MASS_INCREASE = 0.5  # the swept mass grows from MASS_KG to (1 + MASS_INCREASE) * MASS_KG
FD_STEP = 1e-4  # forward-difference step on each θ entry (θ entries are O(0.01 .. 10); IPOPT stops 1e-6 inside bounds)
END_OFFSET_M = np.array([0.02, -0.02, 0.02])  # initial end-ball position relative to the reference [m] (u0 interior)


@dataclasses.dataclass
class Args:
    n_masses: tuple[int, ...] = (3, 4, 5, 6)
    """numbers of balls of the chain (n_θ = (6 n_mass - 9)² + 9)"""
    N: int = 40
    """MPC horizon"""
    n_sweep: int = 100
    """number of solves along the mass sweep (every method but the slow ones runs at each)"""
    fd_points: int = 3
    """sweep points (evenly spread) at which the finite differences are computed"""
    numpy_points: int = 10
    """sweep points (evenly spread) at which the dense numpy solve is computed"""
    repeats: int = 3
    """each method runs this many times per sweep point and counts its fastest run (other jobs share
    the CPU); finite differences run once"""
    jit: bool = True
    """MPC(jit=True): compiled per-stage functions for the sensitivities and IPOPT's Hessian (needs a C compiler)"""
    seed: int = 0
    """seed of the random cotangent v of the VJP"""
    out: str = "benchmarks/results/sensitivity_timings.csv"
    """CSV output; the plot goes next to it with suffix .png ("" for no files)"""
    plot: bool = True
    """draw the log-scale figure"""


def swept_ball(n_mass: int) -> int:
    """Index into p["m"] of the swept ball: the third ball (ball 2, counting the fixed ball 0)
    when it is free (n_mass ≥ 4); for n_mass = 3 the only free ball (ball 1)."""
    return min(1, n_mass - 3)


def finite_differences(mpc, sol, s, p):
    """Forward differences of u0 w.r.t. every θ entry, warm-started from sol. (nu, n_θ)."""
    theta = mpc.theta
    jac = np.zeros((mpc.nu, mpc.n_theta))
    ok = True
    for j in range(mpc.n_theta):
        theta_j = theta.copy()
        theta_j[j] += FD_STEP
        sol_j = mpc.solve(s, theta=theta_j, p=p, warm_start=sol)
        ok &= sol_j.success
        jac[:, j] = (sol_j.u0 - sol.u0) / FD_STEP
    return jac, ok


def reduced_kkt(mpc, sol):
    """K, R and the u0 rows of the reduced KKT system, built afresh (active set included)."""
    sol._kkt = None
    return textbook_kkt(mpc, sol)


def jacobian_from_rows(X, rows, n_theta):
    jac = np.zeros((rows.size, n_theta))
    sel = rows >= 0
    jac[sel] = X[rows[sel]]
    return jac


def numpy_jacobian(mpc, sol):
    K, R, rows = reduced_kkt(mpc, sol)
    X = np.linalg.solve(K.toarray(), -R.toarray())
    return jacobian_from_rows(X, rows, mpc.n_theta)


def splinalg_jacobian(mpc, sol):
    K, R, rows = reduced_kkt(mpc, sol)
    X = spla.spsolve(K, -R.toarray())
    return jacobian_from_rows(np.asarray(X).reshape(K.shape[0], -1), rows, mpc.n_theta)


def mpc_core_jacobian(mpc, sol):
    sol._kkt = None
    return mpc.policy_jacobian(sol)


def mpc_core_vjp(mpc, sol, v):
    sol._kkt = None
    return mpc.policy_vjp(sol, v)


def timed(fn, *args, repeats: int = 1):
    """(fn(*args), fastest wall time of `repeats` runs [s])."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn(*args)
        best = min(best, time.perf_counter() - t0)
    return out, best


def relative_difference(a, b):
    scale = max(np.max(np.abs(b)), 1e-12)
    return float(np.max(np.abs(a - b)) / scale)


def benchmark(n_mass: int, args: Args, rng: np.random.Generator) -> tuple[dict, dict]:
    """ms per policy gradient for each method, and the max relative difference to splinalg."""
    mpc = envs.make_mpc("chain_mass", n_mass=n_mass, N=args.N, dense_cost=True, learn=("Q", "R"), jit=args.jit)
    s = chain_mass.resting_state(chain_mass.reference_end_position(n_mass) + END_OFFSET_M, n_mass)
    ball = swept_ball(n_mass)
    masses = chain_mass.MASS_KG * (1.0 + MASS_INCREASE * np.linspace(0.0, 1.0, args.n_sweep))
    fd_at = set(np.linspace(0, args.n_sweep - 1, min(args.fd_points, args.n_sweep)).round().astype(int))
    numpy_at = set(np.linspace(0, args.n_sweep - 1, min(args.numpy_points, args.n_sweep)).round().astype(int))

    times = {m: [] for m in METHODS + ("solve",)}
    diffs = {m: 0.0 for m in METHODS}
    sol = mpc.solve(s)  # builds the solver and the sensitivity functions (not timed)
    mpc.policy_jacobian(sol), textbook_kkt(mpc, sol)
    warm, n_interior, n_saturated = None, 0, 0
    for i, mass in enumerate(masses):
        m_vec = np.full(n_mass - 2, chain_mass.MASS_KG)
        m_vec[ball] = mass
        p = {"m": m_vec}
        sol, dt = timed(mpc.solve, s, None, None, p, warm)
        if not sol.success:
            raise RuntimeError(f"n_mass={n_mass}: solve {i} failed ({sol.status})")
        warm = sol
        times["solve"].append(dt)
        n_interior += int(np.all(np.abs(sol.u0) < chain_mass.U_MAX_M_PER_S - 1e-6))
        n_saturated += int(np.all(np.abs(sol.u0) > chain_mass.U_MAX_M_PER_S - 1e-6))

        r = args.repeats
        jac_sparse, dt = timed(splinalg_jacobian, mpc, sol, repeats=r)
        times["splinalg"].append(dt)
        jac, dt = timed(mpc_core_jacobian, mpc, sol, repeats=r)
        times["mpc_core"].append(dt)
        diffs["mpc_core"] = max(diffs["mpc_core"], relative_difference(jac, jac_sparse))
        v = rng.standard_normal(mpc.nu)
        vjp, dt = timed(mpc_core_vjp, mpc, sol, v, repeats=r)
        times["mpc_core_vjp"].append(dt)
        diffs["mpc_core_vjp"] = max(diffs["mpc_core_vjp"], relative_difference(vjp, v @ jac_sparse))
        if i in numpy_at:
            jac, dt = timed(numpy_jacobian, mpc, sol, repeats=min(r, 2))
            times["numpy"].append(dt)
            diffs["numpy"] = max(diffs["numpy"], relative_difference(jac, jac_sparse))
        if i in fd_at:
            (jac, ok), dt = timed(finite_differences, mpc, sol, s, p)
            if not ok:
                raise RuntimeError(f"n_mass={n_mass}: a finite-difference re-solve failed")
            times["finitedifferences"].append(dt)
            diffs["finitedifferences"] = max(diffs["finitedifferences"], relative_difference(jac, jac_sparse))
    row = {"n": n_mass, **{m: 1e3 * float(np.mean(t)) for m, t in times.items()}}
    diffs["splinalg"] = 0.0
    print(f"n_mass={n_mass}: n_theta={mpc.n_theta}, u0 strictly inside its bounds at "
          f"{n_interior}/{args.n_sweep} sweep points, all at a bound (zero gradient) at {n_saturated}")
    mpc.close()
    return row, diffs


def print_table(rows: list[dict], diffs: list[dict], args: Args) -> None:
    header = "| " + " | ".join(COLUMNS) + " |"
    print(header)
    print("|" + "---|" * len(COLUMNS))
    for row in rows:
        print("| " + " | ".join(f"{row[c]:.3g}" if c != "n" else str(row[c]) for c in COLUMNS) + " |")
    print("\nmax relative difference to splinalg (∂π/∂θ):")
    for row, d in zip(rows, diffs):
        print(f"  n={row['n']}: " + ", ".join(f"{m} {d[m]:.1e}" for m in METHODS if m != "splinalg"))
    print("\nratios (same run):")
    for row in rows:
        print(f"  n={row['n']}: numpy/mpc_core {row['numpy'] / row['mpc_core']:.1f}x, "
              f"splinalg/mpc_core {row['splinalg'] / row['mpc_core']:.1f}x, "
              f"mpc_core_vjp/solve {row['mpc_core_vjp'] / row['solve']:.3f}")
    print(f"(finitedifferences at {args.fd_points}, numpy at {args.numpy_points} of {args.n_sweep} sweep points; "
          f"fastest of {args.repeats} runs per point; jit={args.jit}; load average {os.getloadavg()[0]:.2f})")


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"finitedifferences": "forward differences", "numpy": "numpy (dense KKT)",
              "splinalg": "scipy.sparse (KKT)", "mpc_core": "mpc_core policy_jacobian",
              "mpc_core_vjp": "mpc_core policy_vjp", "solve": "OCP solve (IPOPT, warm start)"}
    fig, ax = plt.subplots(figsize=(6, 4))
    n = [r["n"] for r in rows]
    for m in COLUMNS[1:]:
        ax.plot(n, [r[m] for r in rows], "o-" if m != "solve" else "k--", label=labels[m])
    ax.set_yscale("log")
    ax.set_xticks(n)
    ax.set_xlabel("Number of masses")
    ax.set_ylabel("Total comp. time [ms]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(args: Args) -> tuple[list[dict], list[dict]]:
    rng = np.random.default_rng(args.seed)
    rows, diffs = [], []
    t_start = time.time()
    print(f"load average at start: {os.getloadavg()}")
    for n_mass in args.n_masses:
        row, diff = benchmark(n_mass, args, rng)
        rows.append(row), diffs.append(diff)
        print(f"n_mass={n_mass} done ({time.time() - t_start:.0f} s)", flush=True)
    print_table(rows, diffs, args)
    if args.out:
        out = write_csv(args.out, COLUMNS, rows, ".6g")
        if args.plot:
            plot(rows, out.with_suffix(".png"))
        print(f"wrote {out}")
    print(f"total wall time {time.time() - t_start:.0f} s")
    return rows, diffs


if __name__ == "__main__":
    main(tyro.cli(Args))
