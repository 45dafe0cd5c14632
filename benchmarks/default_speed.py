"""Speed of the default MPC: policy_vjp relative to a solve, and what a second process start costs.

The MPC is `envs.make_mpc("chain_mass", n_mass=5, N=40)` with every option at its default,
so jit=None: the per-stage Functions are compiled to C when a C compiler exists and kept in
the disk cache `mpc_core.cache_dir()`. A short closed loop of the true env (policy u0 plus
EXPLORATION_NOISE, warm starts by `mpc.shift`) is timed per step: the solve, then
`policy_vjp(sol, v)` with a random cotangent v (active-set detection included, as in
training). The same states are then solved by the same MPC built with jit=False (CasADi's
virtual machine) in the same process: the baseline ratio.

"start" is the time from `make_mpc` to the end of the first policy_vjp (cold solve at the
first state): it includes the compilation when the cache misses. The script then runs
itself in a fresh subprocess (`--child`) with the same cache folder, which must compile
nothing (`mpc_core.compile_stats()`); by default both use a fresh temporary cache folder, so
the first start always compiles (`--no-fresh-cache`: the user cache as is).

    python benchmarks/default_speed.py          # ~45 s on 2 shared cores (it compiles once)
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import dataclasses
import json
import shutil
import subprocess
import sys
import tempfile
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

COLUMNS = ("process", "jit", "compiled", "loaded", "compile_s", "start_s", "solve_ms", "vjp_ms", "vjp_over_solve")
EXPLORATION_NOISE = 0.1  # std of the Gaussian noise on the applied input, as a fraction of the input bound
TARGET_RATIO = 0.1  # issue 8: policy_vjp ≤ 0.1 of a solve with the default MPC


@dataclasses.dataclass
class Args:
    n_mass: int = 5
    """balls of the chain"""
    N: int = 40
    """MPC horizon"""
    steps: int = 25
    """closed-loop steps timed"""
    seed: int = 0
    """seed of the env, the exploration noise and the cotangents"""
    fresh_cache: bool = True
    """use an empty temporary cache folder (removed at the end) so that the first start compiles;
    False: mpc_core.cache_dir() as it is"""
    out: str = "benchmarks/results/default_speed.csv"
    """CSV output ("" for none)"""
    child: bool = False
    """internal: run as the second process (default MPC only), print one JSON line"""


def start(args: Args, **mpc_options) -> tuple[object, dict]:
    """Build the MPC and compute the first solve + policy_vjp; the time and compilations it took."""
    env = envs.make_env("chain_mass", n_mass=args.n_mass)
    s0, _ = env.reset(seed=args.seed)
    before = mpc_core.compile_stats()
    t0 = time.perf_counter()
    mpc = envs.make_mpc("chain_mass", n_mass=args.n_mass, N=args.N, **mpc_options)
    sol = mpc.solve(s0)
    mpc.policy_vjp(sol, np.ones(mpc.nu))
    elapsed = time.perf_counter() - t0
    after = mpc_core.compile_stats()
    stats = {k: after[k] - before[k] for k in ("compiled", "loaded", "compile_seconds")}
    return mpc, {"start_s": elapsed, "compiled": stats["compiled"], "loaded": stats["loaded"],
                 "compile_s": stats["compile_seconds"], "jit": mpc.jit}


def closed_loop(mpc, args: Args, states: list | None = None) -> tuple[list, np.ndarray, np.ndarray]:
    """Warm-started solves along a closed loop of the true env (or along `states`):
    (states, solve seconds, policy_vjp seconds)."""
    rng = np.random.default_rng(args.seed)
    env = envs.make_env("chain_mass", n_mass=args.n_mass)
    s, _ = env.reset(seed=args.seed)
    u_max = env.action_space.high
    visited, t_solve, t_vjp, previous = [], [], [], None
    for k in range(args.steps):
        if states is not None:
            s = states[k]
        guess = None if previous is None else mpc.shift(previous)
        t0 = time.perf_counter()
        sol = mpc.solve(s, warm_start=guess)
        t1 = time.perf_counter()
        mpc.policy_vjp(sol, rng.standard_normal(mpc.nu))
        t2 = time.perf_counter()
        visited.append(s), t_solve.append(t1 - t0), t_vjp.append(t2 - t1)
        previous = sol
        if states is None:
            a = np.clip(sol.u0 + EXPLORATION_NOISE * u_max * rng.standard_normal(mpc.nu), -u_max, u_max)
            s, *_ = env.step(a)
    return visited, np.array(t_solve), np.array(t_vjp)


def summary(process: str, start_info: dict, t_solve: np.ndarray, t_vjp: np.ndarray) -> dict:
    solve_ms, vjp_ms = 1e3 * float(np.median(t_solve)), 1e3 * float(np.median(t_vjp))
    return {"process": process, **start_info, "solve_ms": solve_ms, "vjp_ms": vjp_ms,
            "vjp_over_solve": vjp_ms / solve_ms}


def run_child(args: Args) -> None:
    mpc, info = start(args)
    _, t_solve, t_vjp = closed_loop(mpc, args)
    print(json.dumps(summary("second", info, t_solve, t_vjp)))


def print_table(rows: list[dict]) -> None:
    print("| process | jit | compiled | loaded | compile s | start s | solve ms | policy_vjp ms | vjp / solve |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['process']} | {r['jit']} | {r['compiled']} | {r['loaded']} | {r['compile_s']:.1f} | "
              f"{r['start_s']:.2f} | {r['solve_ms']:.1f} | {r['vjp_ms']:.2f} | {r['vjp_over_solve']:.3f} |")


def main(args: Args) -> list[dict]:
    if args.child:
        run_child(args)
        return []
    tmp = tempfile.mkdtemp(prefix="mpc_rl_cache_") if args.fresh_cache else None
    if tmp:
        os.environ[mpc_core.CACHE_DIR_ENV] = tmp
    print(f"cache folder {mpc_core.cache_dir()}, C compiler {mpc_core.c_compiler()}, "
          f"load average at start {os.getloadavg()[0]:.2f}", flush=True)
    try:
        mpc, info = start(args)  # default options: jit=None
        states, t_solve, t_vjp = closed_loop(mpc, args)
        rows = [summary("first", {**info, "jit": f"default ({info['jit']})"}, t_solve, t_vjp)]
        mpc.close()
        vm, info_vm = start(args, jit=False)
        _, t_solve, t_vjp = closed_loop(vm, args, states)
        rows.append(summary("first", info_vm, t_solve, t_vjp))
        vm.close()
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--n-mass", str(args.n_mass),
               "--N", str(args.N), "--steps", str(args.steps), "--seed", str(args.seed)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=True, env=os.environ.copy())
        child_wall = time.perf_counter() - t0
        second = json.loads(proc.stdout.strip().splitlines()[-1])
        rows.append({**second, "jit": f"default ({second['jit']})"})
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    print_table(rows)
    first, baseline, second = rows
    print(f"\npolicy_vjp / solve: default {first['vjp_over_solve']:.3f} (second process "
          f"{second['vjp_over_solve']:.3f}), jit=False {baseline['vjp_over_solve']:.3f}; target ≤ {TARGET_RATIO}")
    print(f"second process: {second['compiled']} compilations, {second['loaded']} Functions loaded from the cache, "
          f"start {second['start_s']:.2f} s vs {first['start_s']:.2f} s in the first "
          f"(whole subprocess incl. Python imports: {child_wall:.1f} s)")
    print(f"(n_mass={args.n_mass}, N={args.N}, {args.steps} closed-loop steps, medians; solver {mpc.solver}; "
          f"load average {os.getloadavg()[0]:.2f})")
    if args.out:
        print(f"wrote {write_csv(args.out, COLUMNS, rows, '.6g')}")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
