"""Speed of mpc_td3.py with K vector envs (--num-envs, --async-envs), and the replay buffer's memory.

1. The replay buffer on chain_mass (the task's defaults: n_mass 3, N 10): bytes per transition of
   training_support.ReplayBuffer (preallocated arrays, float32 warm starts) and of the previous design
   (ListBuffer below: two Solution objects per transition, the one at s' shared with the next
   transition's s), and the memory of 1e6 transitions. Then, in this process and on the same
   real transitions (a closed loop of the MPC with exploration noise), the time of `add`, of
   `sample` (batch_size; new: with the rebuilding of the s' warm starts) and of the batch solve
   warm-started from the sampled Solutions (what the target actor does), old vs new, with the
   solver's iterations.
2. SPS (env transitions per second) of short mpc_td3.py runs for each K, per training phase, from
   the script's own phase timers (PhaseProgress): collecting (action solves), critic warm-up
   (+ a critic update per transition) and MPC actor updates (+ target and actor batch solves and
   policy gradients per transition). Every K makes one update per transition (Args.num_envs), so
   the phases with updates cost about the same per transition for every K.

    python benchmarks/vector_env_speed.py     # ~3 min on 2 shared cores
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import dataclasses
import sys
import tempfile
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import write_csv  # noqa: E402
import mpc_td3  # noqa: E402
import training_support  # noqa: E402

torch.set_num_threads(1)

COLUMNS = ("section", "quantity", "num_envs", "async_envs", "value", "unit")
PHASES = ("collecting", "critic warm-up", "MPC actor updates")
TARGET_GB = 4.0  # issue 11: a 1e6-transition buffer of chain_mass fits in 4 GB


@dataclasses.dataclass
class Args:
    env: str = "chain_mass"
    """the task (its defaults: learnable θ, ...)"""
    horizon: int | None = None
    """MPC horizon (None: the task's default)"""
    num_envs: tuple[int, ...] = (1, 2, 4)
    """K of the timed runs (SyncVectorEnv)"""
    async_num_envs: tuple[int, ...] = (2, 4)
    """K of the timed runs with --async-envs (() for none)"""
    total_timesteps: int = 600
    """env transitions per timed run"""
    learning_starts: int = 200
    actor_starts: int = 450
    """the MPC actor's updates run from here to total_timesteps"""
    run_repeats: int = 2
    """timed runs per K (interleaved); each phase's SPS is the best of them (the least disturbed by other load)"""
    buffer_transitions: int = 200
    """real transitions of the closed loop that fill both buffers (part 1)"""
    batch_size: int = 32
    repeats: int = 20
    """samples (and warm-started batch solves) timed per buffer"""
    seed: int = 1
    out: str = "benchmarks/results/vector_env_speed.csv"
    """CSV output ("" for none)"""


class ListBuffer:
    """The ReplayBuffer that mpc_td3.py had before: float64 arrays and two lists of Solution objects."""

    def __init__(self, buffer_size, obs_dim, action_dim):
        self.obs, self.next_obs = np.zeros((buffer_size, obs_dim)), np.zeros((buffer_size, obs_dim))
        self.actions, self.rewards, self.dones = np.zeros((buffer_size, action_dim)), np.zeros(buffer_size), np.zeros(buffer_size)
        self.sols, self.next_sols = [None] * buffer_size, [None] * buffer_size
        self.buffer_size, self.pos, self.full = buffer_size, 0, False

    def add(self, obs, next_obs, action, reward, done, sol, next_sol):
        i = self.pos
        self.obs[i], self.next_obs[i], self.actions[i], self.rewards[i], self.dones[i] = obs, next_obs, action, reward, done
        self.sols[i], self.next_sols[i] = sol, next_sol
        self.pos = (self.pos + 1) % self.buffer_size
        self.full = self.full or self.pos == 0

    def sample(self, batch_size, rng):
        idx = rng.integers(0, self.buffer_size if self.full else self.pos, size=batch_size)
        tensors = (torch.as_tensor(x[idx], dtype=torch.float32) for x in (self.obs, self.actions, self.next_obs, self.rewards, self.dones))
        return (*tensors, [self.sols[i] for i in idx], [self.next_sols[i] for i in idx])


def solution_bytes(sol) -> int:
    """Memory of one Solution: the object, its __dict__, its scalars and arrays (with the data of
    the arrays they view: w, lam_g, lam_x are views of the solver's outputs), malloc's overhead aside."""
    def size(v):
        return sys.getsizeof(v) + (v.base.nbytes if isinstance(v, np.ndarray) and isinstance(v.base, np.ndarray) else 0)

    return sys.getsizeof(sol) + sys.getsizeof(sol.__dict__) + sum(size(v) for v in sol.__dict__.values() if v is not None)


def closed_loop(args: Args, mpc, env, n: int) -> list[tuple]:
    """n real transitions (s, s', a, r, sol at s, sol at s'), MPC policy + 10 % noise, warm starts by shift."""
    rng = np.random.default_rng(args.seed)
    obs, _ = env.reset(seed=args.seed)
    sol, transitions = mpc.solve(obs), []
    while len(transitions) < n:
        action = np.clip(sol.u0 + 0.1 * (env.action_space.high - env.action_space.low) / 2 * rng.standard_normal(mpc.nu),
                         env.action_space.low, env.action_space.high)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        next_sol = mpc.solve(next_obs, warm_start=mpc.shift(sol))
        transitions.append((obs, next_obs, action, reward, float(terminated), sol, next_sol))
        obs, sol = next_obs, next_sol
        if terminated or truncated:
            obs, _ = env.reset()
            sol = mpc.solve(obs)
    return transitions


def buffer_rows(args: Args) -> list[dict]:
    task = mpc_td3.with_task_defaults(mpc_td3.Args(env=args.env, seed=args.seed, horizon=args.horizon))
    mpc, env = mpc_td3.make_mpc(task), mpc_td3.make_env(task)
    n_obs, n_act = env.observation_space.shape[0], env.action_space.shape[0]
    transitions = closed_loop(args, mpc, env, args.buffer_transitions)
    new, old = training_support.ReplayBuffer(len(transitions), n_obs, n_act, mpc), ListBuffer(len(transitions), n_obs, n_act)
    # old: the arrays, two list slots and one Solution per transition (the one at s' is the next one's at s)
    old_bytes = 8 * (2 * n_obs + n_act + 2) + 2 * 8 + solution_bytes(transitions[0][5])
    new_bytes = new.nbytes_per_transition()
    # the target actor solves at θ' of later steps: at θ0 (the warm start is the solution) and at θ0 moved by 1 %
    thetas = {"θ0": mpc.theta, "θ0 + 1 %": mpc.theta * (1 + 0.01 * np.random.default_rng(args.seed).standard_normal(mpc.n_theta))}
    times = {name: {"add": 0.0, "sample": 0.0, **{f"solve {t}": 0.0 for t in thetas}, **{f"iterations {t}": 0 for t in thetas}}
             for name in ("old", "new")}
    for t in transitions:  # interleaved, so that both see the same load
        for name, rb in (("old", old), ("new", new)):
            t0 = time.perf_counter()
            rb.add(*t)
            times[name]["add"] += time.perf_counter() - t0
    for rb in (old, new):  # first calls (torch's lazy initialization) untimed
        rb.sample(args.batch_size, np.random.default_rng(0))
    for r in range(args.repeats):
        for name, rb in (("old", old), ("new", new)):
            rng = np.random.default_rng(r)  # the same rows for both
            t0 = time.perf_counter()
            if rb is old:
                _, _, next_obs, _, _, _, next_sols = rb.sample(args.batch_size, rng)
            else:
                _, _, next_obs, _, _, rows = rb.sample(args.batch_size, rng)
                next_sols = rb.warm_starts("next_sol", rows)
            times[name]["sample"] += time.perf_counter() - t0
            for t, theta in thetas.items():
                t1 = time.perf_counter()
                sols = mpc.solve_batch(next_obs.double().numpy(), theta=theta, warm_starts=next_sols)
                times[name][f"solve {t}"] += time.perf_counter() - t1
                times[name][f"iterations {t}"] += sum(s.iterations for s in sols)
    mpc.close()
    n_add, n_solves = len(transitions), args.repeats * args.batch_size
    rows = [("bytes per transition, ReplayBuffer (arrays, float32 warm starts)", new_bytes, "B"),
            ("bytes per transition, previous buffer (Solution objects)", old_bytes, "B"),
            ("1e6 transitions, ReplayBuffer", new_bytes * 1e6 / 1e9, "GB"),
            ("1e6 transitions, previous buffer", old_bytes * 1e6 / 1e9, "GB")]
    for name in ("old", "new"):
        rows += [(f"add, {name}", 1e6 * times[name]["add"] / n_add, "us per transition"),
                 (f"sample {args.batch_size}, {name}", 1e3 * times[name]["sample"] / args.repeats, "ms per batch")]
        for t in thetas:
            rows += [(f"warm-started solve at {t}, {name}", 1e3 * times[name][f"solve {t}"] / n_solves, "ms per solve"),
                     (f"warm-started solve iterations at {t}, {name}", times[name][f"iterations {t}"] / n_solves, "per solve")]
    for t in thetas:  # one update's buffer work: batch_size adds, a sample and a warm-started batch solve
        total = {name: times[name]["add"] / n_add * args.batch_size + (times[name]["sample"] + times[name][f"solve {t}"]) / args.repeats
                 for name in times}
        rows.append((f"(add + sample + warm-started batch solve at {t}) new / old", total["new"] / total["old"], "ratio"))
    return [{"section": "buffer", "quantity": q, "num_envs": "", "async_envs": "", "value": v, "unit": u} for q, v, u in rows]


def speed_rows(args: Args) -> list[dict]:
    runs = [(k, False) for k in args.num_envs] + [(k, True) for k in args.async_num_envs]
    best = {}  # (K, async, phase) -> the best SPS over the repeats
    with tempfile.TemporaryDirectory() as folder:
        cwd = os.getcwd()
        os.chdir(folder)
        try:
            for _ in range(args.run_repeats):
                for k, asynchronous in runs:
                    run_args = mpc_td3.Args(env=args.env, horizon=args.horizon, seed=args.seed, num_envs=k,
                                            async_envs=asynchronous, total_timesteps=args.total_timesteps,
                                            learning_starts=args.learning_starts, actor_starts=args.actor_starts,
                                            eval_frequency=10**9, eval_episodes=1)
                    with open(os.devnull, "w") as null, redirect_stdout(null), redirect_stderr(null):
                        result = mpc_td3.main(run_args)
                    seconds, steps = result.phase_seconds, result.phase_steps
                    for phase in PHASES + ("all",):
                        n = sum(steps.values()) if phase == "all" else steps.get(phase, 0)
                        t = sum(seconds.values()) if phase == "all" else seconds.get(phase, 0.0)
                        sps = n / t if t > 0 else float("nan")
                        best[k, asynchronous, phase] = max(best.get((k, asynchronous, phase), 0.0), sps)
        finally:
            os.chdir(cwd)
    rows = []
    for (k, asynchronous, phase), sps in best.items():
        base = best.get((1, False, phase), float("nan"))
        rows.append({"section": "SPS", "quantity": phase, "num_envs": k, "async_envs": asynchronous, "value": sps,
                     "unit": "env steps/s"})
        rows.append({"section": "SPS ratio", "quantity": phase, "num_envs": k, "async_envs": asynchronous,
                     "value": sps / base, "unit": "vs K=1 sync"})
    return rows


def print_table(rows: list[dict]) -> None:
    print("| quantity | value | unit |\n|---|---|---|")
    for r in rows:
        if r["section"] == "buffer":
            print(f"| {r['quantity']} | {r['value']:.4g} | {r['unit']} |")
    print("\n| K | async | " + " | ".join(f"{p} SPS (ratio)" for p in PHASES + ("all",)) + " |")
    print("|---|---|" + "---|" * (len(PHASES) + 1))
    keys = sorted({(r["num_envs"], r["async_envs"]) for r in rows if r["section"] == "SPS"}, key=lambda x: (x[1], x[0]))
    for k, asynchronous in keys:
        sps = {r["quantity"]: r["value"] for r in rows if r["section"] == "SPS" and (r["num_envs"], r["async_envs"]) == (k, asynchronous)}
        ratio = {r["quantity"]: r["value"] for r in rows if r["section"] == "SPS ratio" and (r["num_envs"], r["async_envs"]) == (k, asynchronous)}
        print(f"| {k} | {asynchronous} | " + " | ".join(f"{sps[p]:.1f} ({ratio[p]:.2f})" for p in PHASES + ("all",)) + " |")


def main(args: Args) -> list[dict]:
    rows = buffer_rows(args) + speed_rows(args)
    print_table(rows)
    gb = next(r["value"] for r in rows if r["quantity"] == "1e6 transitions, ReplayBuffer")
    print(f"\n1e6 transitions of {args.env}: {gb:.2f} GB (target ≤ {TARGET_GB} GB); runs of {args.total_timesteps} "
          f"transitions, updates from {args.learning_starts}, the MPC actor's from {args.actor_starts}")
    if args.out:
        print(f"wrote {write_csv(args.out, COLUMNS, rows)}")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
