"""Wall time of the main job, old code against new: `python mpc_td3.py --env chain_mass`.

Runs the main job at an earlier revision of this repository (checked out into a temporary git
worktree) and in the current tree, one after the other on the same machine, with the same
seed and the same Python, and prints for each: the process wall time, the script's own
loop time, its final evaluation return and its per-phase ms per env step (the summary line
mpc_td3.py prints). Writes benchmarks/results/main_job_speed.csv.

The default baseline is 27d04a7, the code issue 11 measured ("8 minutes on an idle machine").
Each run compiles what its compile cache lacks; pass --warmup to run each version once for
2 steps first, so that no timed run includes a compilation.

    python benchmarks/main_job_speed.py                  # ~12 min on 2 idle cores
    python benchmarks/main_job_speed.py --revisions 27d04a7 HEAD --seeds 1 2
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import dataclasses
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import tyro

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from benchmarks import write_csv  # noqa: E402
COLUMNS = ("revision", "seed", "process_s", "loop_s", "eval_return", "untrained_return", "failures", "ms_per_step")
SUMMARY = re.compile(r"eval return (?P<ret>-?[\d.]+) \(untrained (?P<untrained>-?[\d.]+)\).*?MPC failures (?P<fail>\d+/\d+)"
                     r".*?wall time (?P<wall>\d+) s; ms per step: (?P<split>.*)$", re.MULTILINE)


@dataclasses.dataclass
class Args:
    revisions: tuple[str, ...] = ("27d04a7", "working-tree")
    """git revisions to time, in order ("working-tree": the current files, uncommitted changes included)"""
    seeds: tuple[int, ...] = (1,)
    """seeds of the runs (each revision runs every seed)"""
    script_args: tuple[str, ...] = ("--env", "chain_mass")
    """arguments of mpc_td3.py (besides --seed and --exp-name)"""
    warmup: bool = True
    """run each revision for 2 steps first (fills its compile cache), untimed"""
    out: str = "benchmarks/results/main_job_speed.csv"
    """CSV output ("" for none)"""


def checkout(revision: str, scratch: Path) -> Path:
    """A directory with the repository's files at `revision` (the repository itself for working-tree)."""
    if revision == "working-tree":
        return REPO
    target = scratch / revision.replace("/", "_")
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(target), revision], check=True,
                   capture_output=True)
    return target


def run(tree: Path, seed: int, args: Args, exp_name: str, extra: tuple[str, ...] = ()) -> tuple[float, str]:
    """(process wall time s, stdout) of one mpc_td3.py run in `tree`."""
    cmd = [sys.executable, "mpc_td3.py", *args.script_args, "--seed", str(seed), "--exp-name", exp_name, *extra]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=tree, capture_output=True, text=True)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} in {tree} failed:\n{proc.stderr[-2000:]}")
    return elapsed, proc.stdout


def main(args: Args) -> list[dict]:
    scratch = Path(tempfile.mkdtemp(prefix="main_job_speed_"))
    trees = {}
    rows = []
    try:
        for revision in args.revisions:
            trees[revision] = checkout(revision, scratch)
            if args.warmup:
                run(trees[revision], args.seeds[0], args, "main_job_speed_warmup", ("--total-timesteps", "2"))
        for seed in args.seeds:
            for revision in args.revisions:
                elapsed, stdout = run(trees[revision], seed, args, f"main_job_speed_{seed}")
                match = SUMMARY.search(stdout)
                if match is None:
                    raise RuntimeError(f"no summary line in the output of {revision}:\n{stdout[-2000:]}")
                row = {"revision": revision, "seed": seed, "process_s": round(elapsed, 1),
                       "loop_s": int(match["wall"]), "eval_return": float(match["ret"]),
                       "untrained_return": float(match["untrained"]), "failures": match["fail"],
                       "ms_per_step": match["split"].strip()}
                rows.append(row)
                print(f"{revision} seed {seed}: {row['process_s']:.0f} s (loop {row['loop_s']} s), eval return "
                      f"{row['eval_return']:.4f}, failures {row['failures']}; ms per step: {row['ms_per_step']}",
                      flush=True)
    finally:
        for revision, tree in trees.items():
            if tree != REPO:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], capture_output=True)
        shutil.rmtree(scratch, ignore_errors=True)
    base = args.revisions[0]
    for revision in args.revisions[1:]:
        for seed in args.seeds:
            old = next(r for r in rows if r["revision"] == base and r["seed"] == seed)
            new = next(r for r in rows if r["revision"] == revision and r["seed"] == seed)
            print(f"seed {seed}: {revision} is {old['process_s'] / new['process_s']:.2f}x faster than {base} "
                  f"({old['process_s']:.0f} s -> {new['process_s']:.0f} s); eval return {old['eval_return']:.4f} -> "
                  f"{new['eval_return']:.4f}")
    if args.out:
        write_csv(REPO / args.out, COLUMNS, rows)
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
