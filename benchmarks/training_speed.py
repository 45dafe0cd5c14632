"""Q-learning wall time per env step: ours (mpc_q_learning.py) vs the mpcrl peer, on the paper's LTI problem.

Both train linear_system (envs/linear_system.py: the true system, the Q-learning defaults' cost, the
MPC with θ = (V0, b, f, A, B)) in the same episode layout: 100 steps per episode, at each step the
V-solve at s (the action), the Q-solve at (s, a), V at s+ and ∇θQ; one update per episode with the
mean of δ ∇θQ (α = 1e-4, γ = 0.9, no exploration).

    ours   mpc_q_learning.main with the task's defaults (solver: RL_DEFAULTS.q_learning.solver,
           sqp_hpipm), in this process; its per-episode wall time (everything the loop does:
           solves, env, updates, CSV/TensorBoard/checkpoint writes), and its split into V-solves,
           Q (taken from the V-solution: no solve), ∇θQ and the rest (the mean over the timed episodes)
    peer   mpcrl 1.4.1 + csnlp 1.6.8, LstdQLearningAgent with a first-order GradientDescent, the same
           MPC written with csnlp (benchmarks/_mpcrl_worker.py, a subprocess in the mpcrl venv); its
           per-episode wall time of agent.train. Solver: ipopt (csnlp's default; default here) and/or
           fatrop with the options of mpcrl's own Q-learning example (--peer-solvers ipopt fatrop;
           it fails on ~15% of the steps of this problem, which makes it slower than ipopt)

Each (N, round) runs the peer then ours, alternating, so that load drift hits both; the first episode
of every run (solver construction, first solves) is left out. ms/step: median over the timed episodes
of all rounds of (episode wall time / steps). The ratio is peer / ours (> 1: ours is faster). V(s0)
at the initial θ is printed for both: the same problem gives the same value.

mpcrl is not a project dependency. Install it in its own venv (found by --peer-python, else
$MPCRL_PYTHON, else ~/.venvs/mpcrl/bin/python):

    python3 -m venv ~/.venvs/mpcrl
    ~/.venvs/mpcrl/bin/pip install mpcrl==1.4.1 csnlp==1.6.8

Without it the peer is skipped with that message and only ours is measured.

    python benchmarks/training_speed.py                    # N = 10 and 40, writes benchmarks/results/training_speed.csv
    python benchmarks/training_speed.py --horizons 10 --episodes 2 --rounds 1 --out ""
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import contextlib
import dataclasses
import io
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Literal

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks import write_csv  # noqa: E402
WORKER = Path(__file__).resolve().with_name("_mpcrl_worker.py")
DEFAULT_PEER_PYTHON = "~/.venvs/mpcrl/bin/python"
INSTALL_MESSAGE = """mpcrl peer not found (interpreter: {python}): skipping the peer, measuring ours only.
mpcrl is not a dependency of this project; to compare with it, install it in a separate venv:

    python3 -m venv ~/.venvs/mpcrl
    ~/.venvs/mpcrl/bin/pip install mpcrl==1.4.1 csnlp==1.6.8

and point the benchmark at it with --peer-python or $MPCRL_PYTHON (default {default})."""
COLUMNS = ("N", "episode_length", "timed_episodes", "rounds", "ours_solver", "ours_ms", "ours_v_ms", "ours_q_ms",
           "ours_gradient_ms", "ours_rest_ms", "ours_q_reused", "ours_failures", "peer", "peer_solver", "peer_ms",
           "ratio", "peer_failed_steps", "V_s0_ours", "V_s0_peer")


@dataclasses.dataclass
class Args:
    horizons: tuple[int, ...] = (10, 40)
    """MPC horizons N"""
    episodes: int = 3
    """timed episodes per run (one more, untimed, runs first)"""
    rounds: int = 2
    """alternating runs per side and N"""
    peer_solvers: tuple[Literal["ipopt", "fatrop"], ...] = ("ipopt",)
    """the peer's NLP solver(s): ipopt (csnlp's default) and/or fatrop (mpcrl's Q-learning example's)"""
    peer_python: str = ""
    """python of the mpcrl venv ("": $MPCRL_PYTHON, else ~/.venvs/mpcrl/bin/python)"""
    seed: int = 1
    out: str = "benchmarks/results/training_speed.csv"
    """CSV output ("" for none)"""


def find_peer(python: str) -> str | None:
    """The peer's interpreter if it imports mpcrl and csnlp, else None (after printing why and how to install)."""
    message = INSTALL_MESSAGE.format(python=python, default=DEFAULT_PEER_PYTHON)
    if not Path(python).exists():
        print(message, flush=True)
        return None
    probe = subprocess.run([python, "-c", "import mpcrl, csnlp; print(mpcrl.__version__, csnlp.__version__)"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        last = (probe.stderr.strip().splitlines() or ["(no error output)"])[-1]
        print(f"{message}\n\n{python} -c 'import mpcrl, csnlp': {last}", flush=True)
        return None
    return python


def run_peer(python: str, N: int, solver: str, episodes: int, seed: int) -> dict:
    proc = subprocess.run([python, str(WORKER), "--horizon", str(N), "--episodes", str(episodes + 1),
                           "--solver", solver, "--seed", str(seed)], capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"the mpcrl worker failed (N={N}, {solver}):\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run_ours(N: int, episodes: int, seed: int) -> dict:
    import mpc_q_learning

    with tempfile.TemporaryDirectory(prefix="training_speed_") as runs, contextlib.redirect_stdout(io.StringIO()):
        summary = mpc_q_learning.main(mpc_q_learning.Args(horizon=N, total_episodes=episodes + 1, final_eval=False,
                                                          seed=seed, runs_dir=runs, progress_bar=False))
    return summary


def our_value_at_start(N: int, seed: int) -> float:
    import envs

    defaults = envs.rl_defaults("linear_system").q_learning
    env = envs.make_env("linear_system", **defaults.env_options)
    obs, _ = env.reset(seed=seed)
    mpc = envs.make_mpc("linear_system", N=N, solver=defaults.solver or "ipopt")
    return float(mpc.solve(obs).value)


def benchmark(N: int, args: Args, peer_python: str | None) -> list[dict]:
    peer_times: dict[str, list[float]] = {s: [] for s in args.peer_solvers} if peer_python else {}
    peer_info: dict[str, dict] = {}
    ours_times, parts, summaries = [], [], []
    for _ in range(args.rounds):
        for solver in peer_times:
            out = run_peer(peer_python, N, solver, args.episodes, args.seed)
            steps = out["episode_length"]
            peer_times[solver] += [t / steps for t in out["episode_times"][1:]]
            info = peer_info.setdefault(solver, {"failed_steps": 0, "V_s0": out["V_s0"], "peer": out["peer"]})
            info["failed_steps"] += out["failed_steps"]
        s = run_ours(N, args.episodes, args.seed)
        steps = s.episode_splits[0]["steps"]
        ours_times += [t / steps for t in s.episode_times[1:]]
        parts += s.episode_splits[1:]
        summaries.append(s)
    ours_ms = 1e3 * float(np.median(ours_times))
    # the parts: mean over the timed episodes (they add up to the mean, which the median may differ from)
    split = {k: 1e3 * float(np.mean([p[k] / p["steps"] for p in parts])) for k in ("v_solve", "q_solve", "gradient", "rest")}
    base = {"N": N, "episode_length": int(round(steps)), "timed_episodes": args.episodes, "rounds": args.rounds,
            "ours_solver": summaries[0].solver, "ours_ms": ours_ms, "ours_v_ms": split["v_solve"],
            "ours_q_ms": split["q_solve"], "ours_gradient_ms": split["gradient"], "ours_rest_ms": split["rest"],
            "ours_q_reused": sum(s.q_reused for s in summaries) / sum(s.n_steps for s in summaries),
            "ours_failures": sum(s.failures for s in summaries), "V_s0_ours": our_value_at_start(N, args.seed)}
    if not peer_times:
        return [{**base, "peer": "", "peer_solver": "", "peer_ms": float("nan"), "ratio": float("nan"),
                 "peer_failed_steps": "", "V_s0_peer": float("nan")}]
    rows = []
    for solver, times in peer_times.items():
        peer_ms = 1e3 * float(np.median(times))
        rows.append({**base, "peer": peer_info[solver]["peer"], "peer_solver": solver, "peer_ms": peer_ms,
                     "ratio": peer_ms / ours_ms, "peer_failed_steps": peer_info[solver]["failed_steps"],
                     "V_s0_peer": peer_info[solver]["V_s0"]})
    return rows


def print_table(rows: list[dict]) -> None:
    print("\n| N | ours [ms/step] (V, Q, ∇θQ, rest) | peer [ms/step] | peer / ours | peer failed steps | V(s0) ours − peer |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        ours = (f"{r['ours_ms']:.2f} ({r['ours_v_ms']:.2f}, {r['ours_q_ms']:.2f}, {r['ours_gradient_ms']:.2f}, "
                f"{r['ours_rest_ms']:.2f}) {r['ours_solver']}")
        if r["peer"]:
            peer = f"{r['peer_ms']:.2f} ({r['peer']}, {r['peer_solver']})"
            print(f"| {r['N']} | {ours} | {peer} | {r['ratio']:.2f}x | {r['peer_failed_steps']} | "
                  f"{r['V_s0_ours'] - r['V_s0_peer']:.1e} |")
        else:
            print(f"| {r['N']} | {ours} | skipped | – | – | – |")


def main(args: Args) -> list[dict]:
    python = os.path.expanduser(args.peer_python or os.environ.get("MPCRL_PYTHON", DEFAULT_PEER_PYTHON))
    peer_python = find_peer(python)
    sys.path.insert(0, str(ROOT))
    print(f"load average at start: {os.getloadavg()}", flush=True)
    rows = []
    for N in args.horizons:
        rows += benchmark(N, args, peer_python)
        print(f"N={N} done", flush=True)
    print_table(rows)
    if args.out:
        write_csv(args.out, COLUMNS, rows, ".6g")
    print(f"load average at end: {os.getloadavg()}", flush=True)
    return rows


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
