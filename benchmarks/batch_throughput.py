"""Batch throughput of the torch layer: samples per second of MPCLayer forward + policy backward.

One batch of B cold states (no warm starts), a = layer(obs), then (a·v).sum().backward() with a
random cotangent v, which gives vᵀ∂π/∂θ and vᵀ∂π/∂s per sample. States: linear_system uniform
in its state bounds; chain_mass from the env's resets (seeds 0..B-1). Each configuration is
timed REPEATS times in one process, interleaved; the median is reported. Rows:

    default (both tasks): make_mpc and MPCLayer with no solver and no backend argument (MPC's
                        solver "auto" and MPCLayer's backend "auto"; column chosen), on 1 and on
                        `workers` workers; the targets of issue 25 compare it with the ipopt row
    linear_system N=40: ipopt (the task's default solver before issue 25), sqp_hpipm, sqp_hpipm_direct (each also
                        on threads), and "sqp_hpipm_direct qp": sqp_hpipm_direct with
                        HPIPM's classical Riccati recursion (option ric_alg 0, see MPC),
                        also on threads and
                        on worker processes (solves and backward, MPCLayer backend "processes")
    chain_mass n_mass=3 N=10: sqp_hpipm (the default), sqp_hpipm + threads, + processes

and, as the baseline in the same process, each task's sqp_hpipm with jit=False (CasADi's
virtual machine for every derivative) on one thread. Per row also: the fraction of the samples
whose active set had to be polished (MPC.active_set) and the fraction whose adjoint solve took
the LU of the whole KKT matrix (full_lu) because a stage block of the Riccati recursion was
singular. Targets (issue 11): ≥ 1000 samples/s on linear_system and ≥ 600 on chain_mass on this
2-core machine.

Column "theta": every row above passes one θ (n_theta,) for the batch ("global", the gradient
summed over the batch); each default row is also timed with that θ repeated per sample, θ of
shape (B, n_theta) ("per_sample", issue 27: the path of an actor whose θ a network outputs per
observation, one gradient row per sample). The script prints the ratio of the two throughputs
(global / per-sample) per default row: the per-sample path solves the same problems, so it should
be ~1 (a global row clearly slower than its twin would point to lost speed in the one-θ path).

    python benchmarks/batch_throughput.py            # ~1 min on 2 idle cores
    python benchmarks/batch_throughput.py --theta-comparison-only --repeats 6 --out /tmp/theta.csv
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
from envs import linear_system  # noqa: E402
import hpipm_qp  # noqa: E402
import mpc_core  # noqa: E402
from mpc_core import MPCLayer  # noqa: E402

torch.set_num_threads(1)

COLUMNS = ("task", "solver", "chosen", "jit", "workers", "backend", "theta", "batch", "forward_ms", "backward_ms",
           "samples_per_s", "failed", "polished", "full_lu", "target")
TARGETS = {"linear_system": 1000.0, "chain_mass": 600.0}  # samples/s (issue 11)
DIRECT_QP = "sqp_hpipm_direct qp"
SOLVER_VARIANTS = {DIRECT_QP: ("sqp_hpipm_direct", {"sqp_hpipm_direct.ric_alg": 0})}  # row label -> (solver, options)
DEFAULT = "default"  # row label: no solver argument to make_mpc, no backend argument to MPCLayer
DEFAULT_SPEEDUP_TARGET = 6.0  # issue 25: linear_system's default row ≥ 6x the ipopt row (the former default)
GLOBAL_THETA, PER_SAMPLE_THETA = "global", "per_sample"  # column "theta": θ (n_theta,), or θ repeated (B, n_theta)


@dataclasses.dataclass
class Args:
    batch: int = 256
    """states per batch"""
    repeats: int = 3
    """timed batches per configuration (the median is reported)"""
    workers: int = 2
    """threads or processes of the parallel rows"""
    out: str = "benchmarks/results/batch_throughput.csv"
    """CSV output ("" for none)"""
    theta_comparison_only: bool = False
    """time only the default rows, each with one θ and with θ per sample (issue 27's comparison)"""


def cold_states(task: str, batch: int) -> tuple[np.ndarray, dict]:
    if task == "linear_system":
        rng = np.random.default_rng(0)
        return rng.uniform(linear_system.S_LB, linear_system.S_UB, size=(batch, 2)), {"N": 40}
    env = envs.make_env("chain_mass", n_mass=3)
    return np.array([env.reset(seed=i)[0] for i in range(batch)]), {"N": 10, "n_mass": 3}


def time_batch(layer: MPCLayer, S: np.ndarray, v: torch.Tensor,
               theta_kind: str = GLOBAL_THETA) -> tuple[float, float, int, float, float]:
    """(forward s, backward s, failed solves, fraction of the samples whose active set was polished,
    fraction whose adjoint took the LU of the whole KKT matrix instead of the Riccati recursion) of one batch,
    with the MPC's θ as one θ (n_theta,) for the batch (GLOBAL_THETA) or repeated per sample (B, n_theta)."""
    theta = torch.as_tensor(layer.mpc.theta)
    if theta_kind == PER_SAMPLE_THETA:
        theta = theta.repeat(len(S), 1)
    theta.requires_grad_()
    obs = torch.as_tensor(S).requires_grad_()
    t0 = time.perf_counter()
    a = layer(obs, theta=theta)
    t1 = time.perf_counter()
    (a * v).sum().backward()
    t2 = time.perf_counter()
    kkts = [sol._kkt for sol in layer.last_solutions if sol._kkt is not None]
    polished = sum(kkt.polished for kkt in kkts) / len(S)
    full_lu = sum(kkt.riccati_singular for kkt in kkts) / len(S)
    return t1 - t0, t2 - t1, layer.n_failed, polished, full_lu


def main(args: Args) -> list[dict]:
    k = args.workers
    configs = [("linear_system", DEFAULT, None, 1, None), ("linear_system", DEFAULT, None, k, None),
               ("chain_mass", DEFAULT, None, 1, None), ("chain_mass", DEFAULT, None, k, None),
               ("linear_system", "ipopt", None, 1, "threads"), ("linear_system", "sqp_hpipm", None, 1, "threads"),
               ("linear_system", "sqp_hpipm", None, k, "threads"),
               ("linear_system", "sqp_hpipm_direct", None, 1, "threads"),
               ("linear_system", "sqp_hpipm_direct", None, k, "threads"),
               ("linear_system", DIRECT_QP, None, 1, "threads"), ("linear_system", DIRECT_QP, None, k, "threads"),
               ("linear_system", DIRECT_QP, None, k, "processes"),
               ("linear_system", "sqp_hpipm", False, 1, "threads"),
               ("chain_mass", "sqp_hpipm", None, 1, "threads"), ("chain_mass", "sqp_hpipm", None, k, "threads"),
               ("chain_mass", "sqp_hpipm", None, k, "processes"),
               ("chain_mass", "sqp_hpipm", False, 1, "threads")]
    if args.theta_comparison_only:
        configs = [c for c in configs if c[1] == DEFAULT]
    # each default row's per-sample twin right after it; the order is reversed every other repeat (below), so an
    # even number of repeats puts each twin first equally often
    configs = [(*c, kind) for c in configs for kind in (GLOBAL_THETA, PER_SAMPLE_THETA)
               if kind == GLOBAL_THETA or c[1] == DEFAULT]
    batches, layers = {}, {}
    for task, solver, jit, workers, backend, _ in configs:
        if task not in batches:
            batches[task] = cold_states(task, args.batch)
        S, size = batches[task]
        key = (task, solver, jit)
        if key not in layers:
            name, options = SOLVER_VARIANTS.get(solver, (solver, {}))
            chosen = {} if solver == DEFAULT else {"solver": name, "solver_options": options}
            layers[key] = envs.make_mpc(task, jit=jit, **chosen, **size)
            layers[key].solve(S[0])  # builds the solver (and loads or compiles its Functions)
    nu = {task: mpc.nu for (task, _, _), mpc in layers.items()}
    v = {task: torch.as_tensor(np.random.default_rng(1).standard_normal((args.batch, nu[task]))) for task in batches}
    for (task, _, _), mpc in layers.items():  # untimed: builds the backward's Functions, so no timed row pays for it
        time_batch(MPCLayer(mpc), batches[task][0][:8], v[task][:8])
    times = {c: [] for c in configs}
    chosen_backend = {}
    for repeat in range(args.repeats):  # interleaved, so that a load change hits every configuration
        for task, solver, jit, workers, backend, theta_kind in (configs if repeat % 2 == 0 else configs[::-1]):
            layer = MPCLayer(layers[(task, solver, jit)], workers=workers, **({} if backend is None else {"backend": backend}))
            times[(task, solver, jit, workers, backend, theta_kind)].append(
                time_batch(layer, batches[task][0], v[task], theta_kind))
            chosen_backend[(task, solver, jit, workers, backend)] = backend or mpc_core.choose_backend(
                layer.mpc.solver, workers, args.batch)
    rows = []
    for (task, solver, jit, workers, backend, theta_kind), ts in times.items():
        fwd, bwd, failed, polished, full_lu = (float(np.median([t[i] for t in ts])) for i in range(5))
        rows.append({"task": task, "solver": solver, "chosen": layers[(task, solver, jit)].solver,
                     "jit": "default" if jit is None else jit, "workers": workers,
                     "backend": chosen_backend[(task, solver, jit, workers, backend)], "theta": theta_kind,
                     "batch": args.batch, "forward_ms": 1e3 * fwd / args.batch, "backward_ms": 1e3 * bwd / args.batch,
                     "samples_per_s": args.batch / (fwd + bwd), "failed": int(failed), "polished": polished,
                     "full_lu": full_lu, "target": TARGETS[task]})
    print(f"{'task':14s} {'solver':23s} {'chosen':17s} {'jit':8s} {'workers':>7s} {'backend':>9s} {'theta':>10s} {'fwd ms':>8s} "
          f"{'bwd ms':>8s} {'samples/s':>10s} {'failed':>6s} {'polished':>8s} {'full LU':>9s}   (per sample; batch {args.batch}, cold states)")
    for r in rows:
        print(f"{r['task']:14s} {r['solver']:23s} {r['chosen']:17s} {str(r['jit']):8s} {r['workers']:7d} {r['backend']:>9s} {r['theta']:>10s} "
              f"{r['forward_ms']:8.3f} {r['backward_ms']:8.3f} {r['samples_per_s']:10.0f} {r['failed']:6d} {r['polished']:8.0%} "
              f"{r['full_lu']:9.0%}")
    for r in rows:  # issue 27: one θ for the batch against the same θ repeated per sample, same process, interleaved
        if r["solver"] == DEFAULT and r["theta"] == GLOBAL_THETA:
            twin = next(t for t in rows if t["theta"] == PER_SAMPLE_THETA and t["task"] == r["task"]
                        and t["solver"] == r["solver"] and t["workers"] == r["workers"])
            print(f"{r['task']} default ({r['chosen']}, {r['workers']} worker(s), {r['backend']}): global θ "
                  f"{r['samples_per_s']:.0f} samples/s, per-sample θ {twin['samples_per_s']:.0f}: "
                  f"ratio global / per-sample {r['samples_per_s'] / twin['samples_per_s']:.3f}")
    for (task, solver, jit), mpc in layers.items():  # one untimed pass: HPIPM's iterations per cold solve
        if mpc.solver == "sqp_hpipm_direct":
            qp_iterations = 0
            for s in batches[task][0]:
                mpc.solve(s)
                qp_iterations += mpc._get_solver("V", mpc.solver, False).stats()["qp_iterations"]
            print(f"{task} {solver}: {qp_iterations / args.batch:.2f} HPIPM iterations per solve")
    ipopt = next((r["samples_per_s"] for r in rows if r["task"] == "linear_system" and r["solver"] == "ipopt"), np.nan)
    for r in rows if np.isfinite(ipopt) else []:
        if r["task"] == "linear_system" and r["solver"] == DEFAULT and r["theta"] == GLOBAL_THETA:
            print(f"linear_system default ({r['chosen']}, {r['workers']} worker(s), {r['backend']}): "
                  f"{r['samples_per_s'] / ipopt:.1f}x the ipopt row (target ≥ {DEFAULT_SPEEDUP_TARGET:g}x)")
    library = hpipm_qp.default_library_dir() or "CasADi's build"
    print(f"HPIPM of sqp_hpipm_direct: {library} (python hpipm_qp.py --fetch gets the AVX2 build)")
    for task, target in TARGETS.items():
        best = max(r["samples_per_s"] for r in rows if r["task"] == task and r["theta"] == GLOBAL_THETA)
        base = next((r["samples_per_s"] for r in rows if r["task"] == task and r["jit"] is False), None)
        if base is None:  # --theta-comparison-only: no baseline row
            continue
        print(f"{task}: best {best:.0f} samples/s ({best / base:.1f}x the jit=False baseline), target {target:.0f}: "
              f"{'met' if best >= target else 'NOT met'}")
    for mpc in layers.values():
        mpc.close()
    if args.out:
        write_csv(args.out, COLUMNS, rows)
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
