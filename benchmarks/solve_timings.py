"""Per-solve time of every solver option of mpc_core, cold and warm-started.

Problems: chain_mass (n_mass = 3..6, N = 40, diagonal Q, R as θ) and linear_system (N = 40).
For each problem a closed-loop trajectory of the true env is recorded once with IPOPT; every
solver then solves the MPC at the same states

    cold        no initial guess (states held, inputs zero)
    warm_shift  warm start from the solver's own solution at the previous state, shifted
                one stage (closed-loop MPC)
    warm_theta  θ perturbed by a relative THETA_NOISE; warm start from the stored IPOPT
                solution at the nominal θ (replay-buffer training re-solves old states with
                a slightly changed θ)

and is compared with a cold IPOPT solve of the same problem (max |u0 - u0_ipopt|).
A solve that the structured solver fails and IPOPT then solves (fallback) counts as a
failure of that solver; its time includes the fallback.

    python benchmarks/solve_timings.py --n-masses 3 4 5 6 --steps 30
    python benchmarks/solve_timings.py --robustness-steps 200   # + fatrop/sqp_hpipm closed loops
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
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import write_csv  # noqa: E402
import envs  # noqa: E402
import mpc_core  # noqa: E402

torch.set_num_threads(1)

STARTS = ("cold", "warm_shift", "warm_theta")
COLUMNS = ("env", "n_mass", "solver", "start", "median_ms", "mean_ms", "iterations", "failures", "solves",
           "max_u0_diff", "speedup_vs_ipopt_cold")
THETA_NOISE = 0.01  # relative perturbation of θ for warm_theta (1 %)


@dataclasses.dataclass
class Args:
    n_masses: tuple[int, ...] = (3, 4, 5, 6)
    """chain_mass sizes (number of balls); empty to skip chain_mass"""
    linear_system: bool = True
    """also time linear_system"""
    N: int = 40
    """MPC horizon"""
    solvers: tuple[str, ...] = mpc_core.SOLVERS
    """solver options of mpc_core to time"""
    jit: bool = True
    """also time ipopt and sqp_hpipm with MPC(jit=True): Hessian of the Lagrangian from compiled per-stage
    functions (needs a C compiler)"""
    steps: int = 30
    """closed-loop states per problem (each start type solves at all of them)"""
    robustness_steps: int = 0
    """if > 0: closed loops of this many steps with each non-IPOPT solver, counting failures (then IPOPT)"""
    seed: int = 0
    """seed of the env reset and the θ perturbations"""
    out: str = "benchmarks/results/solve_timings.csv"
    """CSV output ("" for none)"""


def problems(args: Args) -> list[tuple[str, dict]]:
    out = [("chain_mass", {"n_mass": n}) for n in args.n_masses]
    if args.linear_system:
        out.append(("linear_system", {}))
    return out


def record_states(env, mpc, steps: int, seed: int) -> list[np.ndarray]:
    """States of a closed loop of the true env under the (IPOPT) MPC, warm-started."""
    s, _ = env.reset(seed=seed)
    states, warm = [], None
    for _ in range(steps):
        states.append(s)
        sol = mpc.solve(s, warm_start=warm)
        warm = mpc.shift(sol)
        s, _, terminated, truncated, _ = env.step(sol.u0)
        if terminated or truncated:
            s, _ = env.reset()
            warm = None
    return states


def timed_solve(mpc, s, theta=None, warm_start=None):
    t0 = time.perf_counter()
    sol = mpc.solve(s, theta=theta, warm_start=warm_start)
    return sol, time.perf_counter() - t0


def benchmark_problem(name: str, kwargs: dict, args: Args, rng: np.random.Generator) -> list[dict]:
    env = envs.make_env(name, **kwargs)
    mpc = envs.make_mpc(name, N=args.N, jit=False, **kwargs)  # one MPC per jit setting; mpc.solver selects the solver
    mpc_jit = envs.make_mpc(name, N=args.N, jit=True, **kwargs) if args.jit else None
    variants = [(s, mpc) for s in args.solvers]
    variants += [(s, mpc_jit) for s in args.solvers if args.jit and s in ("ipopt", "sqp_hpipm", "sqp_hpipm_direct")]
    mpc.solver = "ipopt"
    states = record_states(env, mpc, args.steps, args.seed)
    theta0 = mpc.theta
    thetas = [theta0 * (1.0 + THETA_NOISE * rng.standard_normal(theta0.size)) for _ in states]
    ref_cold = [mpc.solve(s) for s in states]  # IPOPT cold at θ0: reference and stored solutions
    ref_theta = [mpc.solve(s, theta=th) for s, th in zip(states, thetas)]
    for sol in ref_cold + ref_theta:
        if not sol.success:
            raise RuntimeError(f"{name} {kwargs}: reference IPOPT solve failed ({sol.status})")

    rows = []
    for solver, mpc in variants:
        mpc.solver = solver
        label = solver + ("+jit" if mpc.jit else "")
        mpc.solve(states[0]), mpc.solve(states[0], warm_start=ref_cold[0])  # build (not timed)
        results = {start: [] for start in STARTS}
        previous = None
        for t, s in enumerate(states):
            results["cold"].append((*timed_solve(mpc, s), ref_cold[t]))
            sol, dt = timed_solve(mpc, s, warm_start=None if previous is None else mpc.shift(previous))
            results["warm_shift"].append((sol, dt, ref_cold[t]))
            previous = sol
            results["warm_theta"].append((*timed_solve(mpc, s, thetas[t], ref_cold[t]), ref_theta[t]))
        for start in STARTS:
            sols = [r[0] for r in results[start]]
            times = np.array([r[1] for r in results[start]]) * 1e3
            rows.append({
                "env": name, "n_mass": kwargs.get("n_mass", ""), "solver": label, "start": start,
                "median_ms": float(np.median(times)), "mean_ms": float(np.mean(times)),
                "iterations": float(np.mean([sol.iterations for sol in sols])),
                "failures": sum((not sol.success) or sol.solver != solver for sol in sols), "solves": len(sols),
                "max_u0_diff": max(float(np.max(np.abs(sol.u0 - ref.u0))) for sol, _, ref in results[start]),
            })
    cold_ipopt = next(r["median_ms"] for r in rows if r["solver"] == "ipopt" and r["start"] == "cold")
    for r in rows:
        r["speedup_vs_ipopt_cold"] = cold_ipopt / r["median_ms"]
    for m in {id(m): m for _, m in variants}.values():
        m.solver = "ipopt"
        m.close()
    return rows


def robustness(name: str, kwargs: dict, args: Args) -> list[str]:
    """Closed loops with each structured solver (warm-started, fallback on): failures and status."""
    lines = []
    for solver in args.solvers:
        if solver == "ipopt":
            continue
        env = envs.make_env(name, **kwargs)
        mpc = envs.make_mpc(name, N=args.N, solver=solver, fallback=False, **kwargs)
        s, _ = env.reset(seed=args.seed)
        warm, failures, statuses, times = None, 0, {}, []
        for _ in range(args.robustness_steps):
            sol, dt = timed_solve(mpc, s, warm_start=warm)
            times.append(dt)
            if not sol.success:  # record the structured solver's status, then fall back by hand
                failures += 1
                statuses[sol.status] = statuses.get(sol.status, 0) + 1
                mpc.solver = "ipopt"
                sol = mpc.solve(s, warm_start=warm)
                mpc.solver = solver
            warm = mpc.shift(sol)
            s, _, terminated, truncated, _ = env.step(sol.u0)
            if terminated or truncated:
                s, _ = env.reset()
                warm = None
        lines.append(f"{name} {kwargs} {solver}: {failures}/{args.robustness_steps} closed-loop solves fell back "
                     f"to IPOPT {statuses or ''}; median {1e3 * np.median(times):.1f} ms")
        mpc.close()
    return lines


def print_table(rows: list[dict]) -> None:
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for r in rows:
        cells = [f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in COLUMNS]
        print("| " + " | ".join(cells) + " |")


def main(args: Args) -> list[dict]:
    rng = np.random.default_rng(args.seed)
    t_start = time.time()
    print(f"load average at start: {os.getloadavg()}")
    rows = []
    for name, kwargs in problems(args):
        rows += benchmark_problem(name, kwargs, args, rng)
        print(f"{name} {kwargs} done ({time.time() - t_start:.0f} s)", flush=True)
    print_table(rows)
    for name, kwargs in problems(args):
        best = min((r for r in rows if r["env"] == name and r["n_mass"] == kwargs.get("n_mass", "")
                    and r["start"] != "cold" and r["failures"] == 0), key=lambda r: r["median_ms"], default=None)
        if best is not None:
            print(f"{name} {kwargs}: fastest warm-started option {best['solver']} ({best['start']}) "
                  f"{best['speedup_vs_ipopt_cold']:.1f}x faster than cold IPOPT, max |Δu0| {best['max_u0_diff']:.1e}")
    if args.robustness_steps > 0:
        for name, kwargs in problems(args):
            for line in robustness(name, kwargs, args):
                print(line, flush=True)
    if args.out:
        print(f"wrote {write_csv(args.out, COLUMNS, rows, '.6g')}")
    print(f"load average at end: {os.getloadavg()}; total wall time {time.time() - t_start:.0f} s")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
