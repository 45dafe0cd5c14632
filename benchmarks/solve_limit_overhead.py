"""What bounded solves cost: the same solves with MPC(time_limit=DEFAULT_TIME_LIMIT) and with
time_limit=None, the code path without the mechanism (no IPOPT max_wall_time, no sqp_hpipm
deadline callback, no guard process, no starting-point check), in one process.

Per task (its RL_DEFAULTS: learnable θ, horizon, solver): a closed loop of the true env is run
once to record its states and warm starts; then both MPCs solve those same states from those
same warm starts, each state by both MPCs in turn (in alternating order, so that the machine's
slow and fast phases fall on both), and the median solve times are compared. The tasks: chain_mass (the main
job, sqp_hpipm: the deadline callback), cstr (fatrop: the guard process and the check), hvac
(sqp_hpipm) and linear_system (IPOPT: its max_wall_time).

    python benchmarks/solve_limit_overhead.py          # ~1 min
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
import mpc_core  # noqa: E402

COLUMNS = ("task", "solver", "solves", "limited_ms", "unlimited_ms", "ratio", "max_abs_du0")
TARGET_RATIO = 1.03  # issue 23: the mechanism costs ≤ 3 % per solve


@dataclasses.dataclass
class Args:
    tasks: tuple[str, ...] = ("chain_mass", "cstr", "hvac", "linear_system")
    """tasks to measure"""
    steps: int = 100
    """closed-loop steps recorded per task (one episode of each)"""
    rounds: int = 10
    """times each recorded solve is repeated by each MPC"""
    seed: int = 0
    """seed of the closed loop's env"""
    out: str = "benchmarks/results/solve_limit_overhead.csv"
    """CSV output ("" for none)"""


def record(task: str, mpc, steps: int, seed: int) -> list[tuple]:
    """(s, p_stage, warm start) of each step of a closed loop of the MPC on the true env."""
    horizon = envs.rl_defaults(task).horizon
    env = envs.make_env(task)
    obs, _ = env.reset(seed=seed)
    items, warm = [], None
    for _ in range(steps):
        s, p_stage = envs.mpc_inputs(task, obs, horizon)
        items.append((s, p_stage, warm))
        sol = mpc.solve(s, warm_start=warm, p_stage=p_stage)
        warm = mpc.shift(sol)
        obs, _, terminated, truncated, _ = env.step(sol.u0)
        if terminated or truncated:
            break
    return items


def measure(task: str, args: Args) -> dict:
    defaults = envs.rl_defaults(task)
    options = dict(N=defaults.horizon, learn=defaults.learn)
    if defaults.solver is not None:
        options["solver"] = defaults.solver
    limited = envs.make_mpc(task, **options)
    unlimited = envs.make_mpc(task, **options, time_limit=None)
    items = record(task, unlimited, args.steps, args.seed)
    for mpc in (limited, unlimited):  # builds every solver (and the guard process) before timing
        for s, p_stage, warm in items[:3]:
            mpc.solve(s, warm_start=warm, p_stage=p_stage)
    times = {"limited": [], "unlimited": []}
    du0 = 0.0
    for round_ in range(args.rounds):
        for i, (s, p_stage, warm) in enumerate(items):  # each state by both, in alternating order
            order = (("limited", limited), ("unlimited", unlimited))[:: 1 if (i + round_) % 2 == 0 else -1]
            u0 = {}
            for name, mpc in order:
                t0 = time.perf_counter()
                sol = mpc.solve(s, warm_start=warm, p_stage=p_stage)
                times[name].append(time.perf_counter() - t0)
                u0[name] = sol.u0
            du0 = max(du0, float(np.max(np.abs(u0["limited"] - u0["unlimited"]))))
    limited.close()
    unlimited.close()
    limited_ms, unlimited_ms = (1e3 * float(np.median(times[k])) for k in ("limited", "unlimited"))
    return {"task": task, "solver": limited.solver, "solves": len(times["limited"]), "limited_ms": limited_ms,
            "unlimited_ms": unlimited_ms, "ratio": limited_ms / unlimited_ms, "max_abs_du0": du0}


def main(args: Args) -> list[dict]:
    print(f"time limit {mpc_core.DEFAULT_TIME_LIMIT} s, C compiler {mpc_core.c_compiler()}, "
          f"load average at start {os.getloadavg()[0]:.2f}", flush=True)
    rows = [measure(task, args) for task in args.tasks]
    print("| task | solver | solves | with the limit, ms | without, ms | ratio | max abs Δu0 |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['solver']} | {r['solves']} | {r['limited_ms']:.3f} | {r['unlimited_ms']:.3f} | "
              f"{r['ratio']:.3f} | {r['max_abs_du0']:.1e} |")
    print(f"(medians of closed-loop warm solves, each state by both in turn; target ratio ≤ {TARGET_RATIO}; "
          f"load average {os.getloadavg()[0]:.2f})")
    if args.out:
        print(f"wrote {write_csv(args.out, COLUMNS, rows, '.6g')}")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
