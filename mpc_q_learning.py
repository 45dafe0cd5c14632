"""Q-learning with a parametric MPC as the action-value function (paper sections 2.3 and 5.2).

The MPC scheme is the function approximator (Gros & Zanon 2020):
    π_θ(s)    = u0* of the V-problem,         V_θ(s) its optimal cost,
    Q_θ(s, a) = optimal cost with u0 fixed to a.
L is a COST and the MPC minimizes it, so the TD error and the semi-gradient step on ½δ²
(the target treated as fixed) read
    δ = L + γ V_θ(s+) − Q_θ(s, a),      θ ← θ + α δ ∇θQ_θ(s, a),
with L the env's cost of the step (L(s, a), or L(s+, a) with the env option cost_at_successor=True).
∇θQ is the gradient of the Lagrangian at the Q-solution (no extra solve, no finite differences).

The defaults are the paper's case study with its stated settings (env linear_system, N = 40,
γ = 0.9, θ = (V0, b, f, A, B), 30 episodes × 100 steps, α = 1e-4, no exploration, one update per
episode with the mean of δ ∇θQ) and the true-system cost of the authors' code (the task's
RL_DEFAULTS.q_learning.env_options, overridden by --env-kwargs). Any task whose RL_DEFAULTS.q_learning
is set runs with --env. Without exploration Q(s, a) is read off the V-solution at s, so a step costs
one V-solve and one ∇θQ.

Outputs: runs/{run_name}/episodes/episode_{i}.csv, runs/{run_name}/training.csv (row i: the θ
episode i started with, its cost and violating steps; the last row: the final evaluation of the
learned θ), episodes/initial_evaluation.csv (the initial θ on that evaluation episode) and, with
--plot, the paper's two figures as PNG. Each episode's end rewrites the checkpoint; SIGINT/SIGTERM
stop after the current episode (exit 130) and --resume continues to the uninterrupted run's result.

    python mpc_q_learning.py --plot                         # the paper's case study
    python mpc_q_learning.py --plot --plot-dir docs/q_learning   # the figures of docs/q_learning.md (seed 1)
    python mpc_q_learning.py --env-kwargs cost_at_successor=False      # L(s, a), as the paper's MDP reads
    python mpc_q_learning.py --env-kwargs violation_cost=penalty cost_at_successor=False --learning-rate 2e-2 \
        --anneal-lr --max-grad-norm 1 --exploration-noise 0.3   # continuous penalty, tuned
    python mpc_q_learning.py --update step --learning-rate 1e-6   # one update per step
    python mpc_q_learning.py --env chain_mass --env-kwargs n_mass=4     # any task with RL_DEFAULTS.q_learning
    python mpc_q_learning.py --eval-model runs/<run>/mpc_q_learning.cleanrl_model --total-episodes 0
    python mpc_q_learning.py --resume runs/<run>      # continue an interrupted run (Ctrl-C, SIGTERM)

Results (seeds 1-5, the deviations from the paper, the variants, the other tasks) and the figures:
docs/q_learning.md.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import csv
import random
import re
import shutil
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import envs
from checkpointing import (load_saved, pack_solutions, release_signals, rng_states, set_rng_states, stop_on_signals,
                           unpack_solutions)
from mpc_core import DEFAULT_TIME_LIMIT, MPC, Q_FROM_V, SOLVERS, Solution

EVAL_SEED_OFFSET = 10_000  # the final evaluation episode resets the env with seed + this
SCRIPT = os.path.basename(__file__)[: -len(".py")]  # saved in each model; --eval-model accepts only this script's

# the tasks that declare Q-learning defaults (envs/<task>.py RL_DEFAULTS.q_learning)
TaskName = Literal[tuple(name for name in envs.TASKS if envs.rl_defaults(name).q_learning is not None)]


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment (env disturbances, exploration noise, replay sampling)"""
    env: TaskName = "linear_system"
    """the task (envs/; linear_system is the paper's case study); the options left at None take the
    task's defaults, envs/<task>.py RL_DEFAULTS.q_learning"""
    env_kwargs: tuple[str, ...] = ()
    """task options key=value for the task's env and/or make_mpc, over RL_DEFAULTS.q_learning.env_options
    (e.g. violation_cost=penalty cost_at_successor=False on linear_system: the paper's MDP as written)"""
    horizon: int | None = None
    """MPC horizon N (None: the task's RL_DEFAULTS.q_learning.horizon)"""
    solver: Literal[("auto", *SOLVERS)] | None = None
    """NLP solver of the MPC (None: the task's RL_DEFAULTS.q_learning.solver, else its make_mpc's;
    linear_system: sqp_hpipm, its MPC being a QP)"""
    mpc_time_limit: float = DEFAULT_TIME_LIMIT
    """wall-time limit of each MPC solver call [s]; a solve that reaches it fails (logged as mpc/timeouts)"""
    learn: tuple[str, ...] | None = None
    """learnable θ blocks passed to the env's make_mpc (None: the task's RL_DEFAULTS.q_learning.learn)"""
    gamma: float = 0.9
    """discount factor (of the TD target and of the MPC cost)"""
    total_episodes: int = 30
    """number of training episodes"""
    episode_length: int | None = None
    """environment steps per episode (None: the task's RL_DEFAULTS.q_learning.episode_length)"""
    learning_rate: float | None = None
    """initial step size α of θ ← θ + α δ ∇θQ (None: the task's RL_DEFAULTS.q_learning.learning_rate)"""
    anneal_lr: bool = False
    """anneal α linearly per episode: α_e = α (1 − e / total_episodes)"""
    max_grad_norm: float = 0.0
    """clip the Euclidean norm of each update direction mean(δ ∇θQ) to this value (0: no clipping)"""
    update: Literal["step", "episode"] = "episode"
    """'step': one update after every environment step; 'episode': one update at the end of
    each episode with the mean of δ ∇θQ over the episode (or over a replay batch)"""
    buffer_size: int = 0
    """replay buffer size; 0 disables replay (updates use the latest transition(s))"""
    batch_size: int = 16
    """transitions per update when replaying; each is re-solved under the current θ"""
    learning_starts: int = 100
    """with replay: environment steps before the first update"""
    exploration_noise: float = 0.0
    """std of Gaussian noise added to π(s) (in units of the action bounds' half width; the paper
    uses none)"""
    exploration_noise_final: float | None = 0.0
    """if set, the noise std decays linearly to this value (None: constant noise)"""
    exploration_fraction: float = 2 / 3
    """fraction of the training episodes over which the noise decays"""
    final_eval: bool = True
    """run one more episode with the learned θ and no learning (row total_episodes)"""
    save_model: bool = False
    """save θ (by name) to runs/{run_name}/{exp_name}.cleanrl_model"""
    eval_model: str | None = None
    """start from the θ saved in this model file (with --total-episodes 0: only evaluate it)"""
    resume: str | None = None
    """continue the interrupted run in this folder (runs/<run>) from the end of its last episode, with
    its saved arguments (the other options are ignored)"""
    plot: bool = False
    """draw the paper's two figures from the CSVs (PNG files in runs/{run_name}/)"""
    plot_dir: str | None = None
    """with --plot: also copy the two PNGs and training.csv here (e.g. docs/q_learning)"""
    runs_dir: str = "runs"
    """directory that receives runs/{run_name}/"""
    progress_bar: bool = True
    """show a tqdm progress bar over episodes"""


@dataclass
class Transition:
    """One environment step, with the solutions that warm-start its re-solves."""

    obs: np.ndarray
    action: np.ndarray
    cost: float
    next_obs: np.ndarray
    terminated: bool
    sol_q: Solution
    sol_v_next: Solution


@dataclass
class Timer:
    """Accumulated wall time [s] of the pieces of a step."""

    task: str  # whose mpc_inputs turn observations into the MPC's inputs
    v_solve: float = 0.0
    q_solve: float = 0.0
    gradient: float = 0.0
    total: float = 0.0
    n_gradients: int = 0
    q_reused: int = 0  # Q-solutions taken from the V-solution at the same s (MPC.solve: Q_FROM_V), no solve
    solve_times: list = field(default_factory=list)
    iterations: list = field(default_factory=list)

    def solve(self, mpc: MPC, kind: str, obs: np.ndarray, **kwargs) -> Solution:
        t0 = time.perf_counter()
        sol = solve_at(mpc, self.task, obs, **kwargs)
        elapsed = time.perf_counter() - t0
        if kind == "V":
            self.v_solve += elapsed
        else:
            self.q_solve += elapsed
        self.solve_times.append(sol.solve_time)
        self.iterations.append(sol.iterations)
        return sol

    def q_solve_at(self, mpc: MPC, obs: np.ndarray, action: np.ndarray, sol_v: Solution) -> Solution:
        """Q(s, a) warm-started from the V-solution at s; when a is its u0 that is the Q-solution
        itself and MPC.solve returns it without a solver call (status Q_FROM_V)."""
        sol = self.solve(mpc, "Q", obs, action=action, warm_start=sol_v)
        self.q_reused += sol.status == Q_FROM_V
        return sol


def solve_at(mpc: MPC, task: str, obs: np.ndarray, **kwargs) -> Solution:
    """The MPC's solve at an observation, whose task's mpc_inputs give the state and stage parameters."""
    state, p_stage = envs.mpc_inputs(task, obs, mpc.N)
    return mpc.solve(state, p_stage=p_stage, **kwargs)


def td_error(mpc: MPC, tr: Transition, gamma: float, timer: Timer) -> tuple[float, np.ndarray] | None:
    """δ and ∇θQ(s, a) from the transition's solutions; None if a solve failed (skip it)."""
    if not tr.sol_q.success or not (tr.terminated or tr.sol_v_next.success):
        return None
    v_next = 0.0 if tr.terminated else tr.sol_v_next.value
    delta = tr.cost + gamma * v_next - tr.sol_q.value
    t0 = time.perf_counter()
    grad_q = mpc.value_gradient(tr.sol_q)
    timer.gradient += time.perf_counter() - t0
    timer.n_gradients += 1
    return delta, grad_q


def resolve(mpc: MPC, tr: Transition, timer: Timer) -> Transition:
    """Q(s, a) and V(s+) under the current θ, warm-started from the stored solutions."""
    tr.sol_q = timer.solve(mpc, "Q", tr.obs, action=tr.action, warm_start=tr.sol_q)
    if not tr.terminated:
        tr.sol_v_next = timer.solve(mpc, "V", tr.next_obs, warm_start=tr.sol_v_next)
    return tr


def batch_update(mpc: MPC, batch: list[Transition], gamma: float, learning_rate: float,
                 timer: Timer, max_grad_norm: float = 0.0) -> tuple[list[float], int, float]:
    """θ ← θ + α g with g = mean_i(δ_i ∇θQ_i) over the batch, ‖g‖ clipped to max_grad_norm
    (if > 0). Returns the δ_i used, the skipped count and ‖g‖ before clipping."""
    deltas, step, skipped = [], np.zeros(mpc.n_theta), 0
    for tr in batch:
        result = td_error(mpc, tr, gamma, timer)
        if result is None:
            skipped += 1
            continue
        deltas.append(result[0])
        step += result[0] * result[1]
    if not deltas:
        return deltas, skipped, 0.0
    step /= len(deltas)
    norm = float(np.linalg.norm(step))
    if 0.0 < max_grad_norm < norm:
        step *= max_grad_norm / norm
    mpc.theta = mpc.theta + learning_rate * step
    return deltas, skipped, norm


def linear_schedule(start: float, end: float, duration: float, t: int) -> float:
    """start at t = 0, linearly to end at t = duration, end afterwards."""
    if duration <= 0:
        return end
    slope = (end - start) / duration
    return max(slope * t + start, min(start, end)) if slope < 0 else min(slope * t + start, max(start, end))


def write_csv(path: str, header: list[str], rows: list[list]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)


def greedy_episode(mpc: MPC, env, seed: int, task: str) -> list[list]:
    """One episode of the greedy policy π_θ (no learning, no noise) from env.reset(seed=seed):
    rows [k, *s, *a, L, violated] (s: the MPC's state); a separate env, so that it changes nothing in the training."""
    obs, _ = env.reset(seed=seed)
    sol, rows, done = solve_at(mpc, task, obs), [], False
    while not done:
        next_obs, _, terminated, truncated, info = env.step(sol.u0)
        rows.append([len(rows), *envs.mpc_inputs(task, obs, mpc.N)[0], *sol.u0, info["stage_cost"],
                     info["constraint_violation"] > 0.0])
        done = terminated or truncated
        if not done:
            obs, sol = next_obs, solve_at(mpc, task, next_obs, warm_start=mpc.shift(sol))
    return rows


def plot_run(run_dir: str, hlines: dict[str, float] | None = None,
             bounds: dict[str, tuple[float, float]] | None = None) -> list[str]:
    """The paper's two figures from the run's CSVs.

    Episodes: the initial θ and the learned θ on the same episode (the final evaluation's initial
    state and disturbances, no exploration; episodes/initial_evaluation.csv and the last episode),
    else the first and the last episode. Training: each θ group (as the change from its initial
    value where that is small against the values), the violating steps and the cost per episode.
    hlines: dashed reference lines by panel (a state column such as x_0, or a θ group such as b);
    bounds: (lower, upper) state constraints by state column, drawn in red."""
    hlines, bounds = hlines or {}, bounds or {}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def read(path: str) -> dict[str, np.ndarray]:
        data = np.genfromtxt(path, delimiter=",", names=True)
        return {name: np.atleast_1d(data[name]) for name in data.dtype.names}

    training = read(os.path.join(run_dir, "training.csv"))
    episodes = training["episode"].astype(int)
    initial_path = os.path.join(run_dir, "episodes", "initial_evaluation.csv")
    last = read(os.path.join(run_dir, "episodes", f"episode_{episodes[-1]}.csv"))
    if os.path.exists(initial_path):
        first = read(initial_path)
        labels = ("initial θ", f"learned θ (after {episodes[-1]} episodes)")
    else:
        first = read(os.path.join(run_dir, "episodes", f"episode_{episodes[0]}.csv"))
        labels = (f"episode {episodes[0]}", f"episode {episodes[-1]}")
    states = [c for c in first if re.fullmatch(r"x_\d+", c)]
    inputs = [c for c in first if re.fullmatch(r"u(_\d+)?", c)]
    state_panels = [[c] for c in states] if len(states) <= 4 else [states]
    panels = state_panels + [inputs, ["cost"]]
    fig, axes = plt.subplots(len(panels), 1, sharex=True, figsize=(7, 1.8 * len(panels)))
    for ax, cols in zip(axes, panels):
        for data, color, label in ((first, "C0", labels[0]), (last, "C1", labels[1])):
            for j, c in enumerate(cols):
                ax.plot(data["k"], data[c], color=color, alpha=1.0 if j == 0 else 0.6,
                        label=label if j == 0 else None)
        ax.set_ylabel(cols[0] if len(cols) == 1 else ("states" if cols is states else "inputs"))
        if len(cols) == 1 and cols[0] in bounds:
            for b, name in zip(bounds[cols[0]], ("lower", "upper")):
                ax.axhline(b, color="C3", linestyle="-", linewidth=1.0, label="state constraint" if name == "lower" else None)
        if len(cols) == 1 and cols[0] in hlines and cols[0] not in bounds:
            ax.axhline(hlines[cols[0]], color="k", linestyle="--", linewidth=0.8)
        ax.grid(True)
    axes[-1].set_yscale("log")
    axes[-1].set_ylabel("L")
    axes[-1].set_xlabel("k")
    axes[0].legend(fontsize="small")
    fig.tight_layout()
    episodes_png = os.path.join(run_dir, "episodes_before_after.png")
    fig.savefig(episodes_png, dpi=120)
    plt.close(fig)

    theta_cols = [c for c in training if c not in ("episode", "cost", "violations")]
    groups: dict[str, list[str]] = {}
    for c in theta_cols:
        groups.setdefault(re.sub(r"(_\d+)+$", "", c), []).append(c)
    extra = ["violations"] if "violations" in training else []
    fig, axes = plt.subplots(len(groups) + len(extra) + 1, 1, sharex=True,
                             figsize=(7, 1.8 * (len(groups) + len(extra) + 1)))
    for ax, (base, cols) in zip(axes, groups.items()):
        initial = np.array([training[c][0] for c in cols])
        change = max(float(np.max(np.abs(training[c] - training[c][0]))) for c in cols)
        relative = np.ptp(initial) > 3 * change  # the change would be hard to see at the values' scale
        for c in cols:
            ax.plot(episodes, training[c] - training[c][0] if relative else training[c], label=c)
        ax.set_ylabel(f"{base} − {base}(0)" if relative else base)
        if base in hlines and not relative:
            ax.axhline(hlines[base], color="k", linestyle="--", linewidth=0.8,
                       label="mean disturbance" if base == "b" else None)
        ax.grid(True)
        if len(cols) <= 6:
            ax.legend(fontsize="small", loc="center left", bbox_to_anchor=(1.0, 0.5))
    if extra:
        axes[-2].bar(episodes, training["violations"], color="C3")
        axes[-2].set_ylabel("violating steps")
        axes[-2].grid(True)
    axes[-1].plot(episodes, training["cost"])
    axes[-1].set_yscale("log")
    axes[-1].yaxis.set_major_locator(matplotlib.ticker.LogLocator(numticks=5))
    axes[-1].yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    axes[-1].set_ylabel("J (episode cost)")
    axes[-1].set_xlabel("episode")
    axes[-1].grid(True)
    fig.tight_layout()
    training_png = os.path.join(run_dir, "training.png")
    fig.savefig(training_png, dpi=120)
    plt.close(fig)
    return [episodes_png, training_png]


def load_model(path: str, flag: str = "--eval-model") -> dict:
    """A model saved by this script, read with torch.load(weights_only=True) (a pickle that would
    run code is rejected, not executed). Any other file exits with one line naming the problem."""
    saved = load_saved(path, flag, SCRIPT)
    if not isinstance(saved.get("theta"), dict):
        raise SystemExit(f"error: {flag} {path}: a {SCRIPT}.py model without θ")
    return saved


def load_checkpoint(run_dir: str) -> tuple[dict, "Args"]:
    """The checkpoint of an interrupted run of this script and the run's arguments."""
    if not os.path.isdir(run_dir):
        raise SystemExit(f"error: --resume {run_dir}: no such run folder")
    checkpoint = load_model(os.path.join(run_dir, "checkpoint.cleanrl_model"), "--resume")
    saved = checkpoint.get("args") if isinstance(checkpoint.get("resume"), dict) else None
    if isinstance(saved, dict) and "load_model" in saved:  # --eval-model's name before issue 26
        saved = {("eval_model" if key == "load_model" else key): value for key, value in saved.items()}
    unknown = sorted(set(saved) - set(Args.__dataclass_fields__)) if isinstance(saved, dict) else None
    if unknown != []:
        raise SystemExit(f"error: --resume {run_dir}: a {SCRIPT}.py checkpoint of another version "
                         f"({'no training state' if unknown is None else f'unknown args {unknown}'})")
    args = Args(**{**{key: tuple(value) if isinstance(value, list) else value for key, value in saved.items()},
                   "resume": run_dir, "eval_model": None})
    return checkpoint, args


def pack_buffer(buffer: deque) -> dict:
    """The replay buffer as tensors and plain values (unpack_buffer rebuilds it)."""
    return {"obs": [torch.as_tensor(tr.obs) for tr in buffer], "action": [torch.as_tensor(tr.action) for tr in buffer],
            "next_obs": [torch.as_tensor(tr.next_obs) for tr in buffer], "cost": [float(tr.cost) for tr in buffer],
            "terminated": [bool(tr.terminated) for tr in buffer],
            "solutions": pack_solutions([tr.sol_q for tr in buffer] + [tr.sol_v_next for tr in buffer])}


def unpack_buffer(packed: dict, buffer: deque) -> None:
    sols, n = unpack_solutions(packed["solutions"]), len(packed["cost"])
    for i in range(n):
        buffer.append(Transition(packed["obs"][i].numpy(), packed["action"][i].numpy(), packed["cost"][i],
                                 packed["next_obs"][i].numpy(), packed["terminated"][i], sols[i], sols[n + i]))


def validate(args: Args) -> None:
    """Checks the arguments before anything is created: exits with one line naming the first bad
    argument and its allowed range. Warns (one line) when replay never reaches learning_starts."""
    if args.env in envs.TASKS and envs.rl_defaults(args.env).q_learning is None:
        raise SystemExit(f"error: --env {args.env}: Q-learning is not offered for this task (envs/{args.env}.py, "
                         f"RL_DEFAULTS.q_learning says why); offered: {', '.join(TaskName.__args__)}")
    checks = [
        ("--seed", args.seed >= 0, "≥ 0"),
        ("--horizon", args.horizon is None or args.horizon >= 1, "≥ 1"),
        ("--mpc-time-limit", 0 < args.mpc_time_limit < float("inf"), "> 0 and finite"),
        ("--gamma", 0 < args.gamma <= 1, "in (0, 1]"),
        ("--total-episodes", args.total_episodes >= 0, "≥ 0"),
        ("--episode-length", args.episode_length is None or args.episode_length >= 1, "≥ 1"),
        ("--learning-rate", args.learning_rate is None or args.learning_rate > 0, "> 0"),
        ("--max-grad-norm", args.max_grad_norm >= 0, "≥ 0 (0: no clipping)"),
        ("--buffer-size", args.buffer_size >= 0, "≥ 0 (0: no replay)"),
        ("--batch-size", args.batch_size >= 1, "≥ 1"),
        ("--learning-starts", args.learning_starts >= 0, "≥ 0"),
        ("--exploration-noise", args.exploration_noise >= 0, "≥ 0"),
        ("--exploration-noise-final", args.exploration_noise_final is None or args.exploration_noise_final >= 0, "≥ 0"),
        ("--exploration-fraction", 0 <= args.exploration_fraction <= 1, "in [0, 1]"),
    ]
    for flag, ok, allowed in checks:
        if not ok:
            raise SystemExit(f"error: {flag} must be {allowed}, got {getattr(args, flag[2:].replace('-', '_'))!r}")
    if args.total_episodes == 0 and not args.final_eval:
        raise SystemExit("error: --total-episodes 0 with --no-final-eval runs nothing (give episodes or keep the final evaluation)")
    try:
        envs.parse_options(args.env, args.env_kwargs)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    episode_length = args.episode_length or envs.rl_defaults(args.env).q_learning.episode_length
    if args.buffer_size > 0 and args.total_episodes * episode_length <= args.learning_starts:
        print(f"warning: --total-episodes {args.total_episodes} × --episode-length {episode_length} ≤ "
              f"--learning-starts {args.learning_starts}: with replay θ is never updated", file=sys.stderr)


@dataclass
class QLearningResult:
    """What main() returns: the run's outcome, counts and timings (also of an interrupted run)."""

    run_dir: str
    """the run folder, {runs_dir}/{run_name}"""
    outputs: dict[str, str]
    """every file and folder the run wrote: what it is -> path (printed at the end)"""
    interrupted: bool
    """the run stopped (SIGINT/SIGTERM, or main's stop_after) before its last episode; --resume continues it"""
    episodes: int
    """episodes done (training episodes and the final evaluation)"""
    training_rows: list[list]
    """the rows of training.csv: [episode, *θ at its start, cost, violating steps] per episode"""
    episode_costs: list[float]
    """cost per episode (the summed stage costs L), the final evaluation's last"""
    episode_violations: list[int]
    """steps with a constraint violation per episode"""
    theta: dict[str, float]
    """the final θ by entry name"""
    failures: int
    """failed MPC solves"""
    timeouts: int
    """solves that reached --mpc-time-limit (within the failures)"""
    nonfinite: int
    """solves with a non-finite evaluation (within the failures)"""
    degenerate_gradients: int
    """∇θQ through a singular or ill-conditioned KKT system"""
    skipped_updates: int
    """transitions left out of an update because one of their solves failed"""
    clipped_updates: int
    """update directions clipped to --max-grad-norm"""
    wall_time: float
    """seconds since the run started, including the parts before a --resume"""
    n_steps: int
    """env steps (training and the final evaluation)"""
    time_per_step: dict[str, float]
    """seconds per env step: v_solve, q_solve, gradient (∇θQ) and the rest"""
    overhead_ratio: float
    """(gradient + rest) / (V- and Q-solves), of the wall time (nan without solves)"""
    episode_times: list[float]
    """seconds per episode of this process"""
    episode_splits: list[dict]
    """per episode of this process: its seconds of v_solve, q_solve, gradient and rest, and its steps"""
    q_reused: int
    """Q-solutions read off the V-solution at the same state (no solver call)"""
    solver: str
    """the MPC's solver"""
    figures: list[str]
    """the PNGs of --plot (and their copies in --plot-dir)"""


def main(args: Args, stop_after: int | None = None) -> QLearningResult:
    """Trains (--resume: continues a run). stop_after: a test hook, the run stops after this many
    episodes of the run as on SIGINT."""
    validate(args)
    checkpoint = None
    if args.resume is not None:  # the run's own arguments, and its state at the checkpoint's episode
        checkpoint, args = load_checkpoint(args.resume.rstrip("/"))
    saved = load_model(args.eval_model) if args.eval_model else None  # before anything is created
    torch.set_num_threads(1)
    task = envs.rl_defaults(args.env)
    defaults = task.q_learning
    horizon = args.horizon if args.horizon is not None else defaults.horizon
    learning_rate = args.learning_rate if args.learning_rate is not None else defaults.learning_rate
    learn = args.learn or defaults.learn
    solver = args.solver or defaults.solver  # None: the task's make_mpc default
    episode_length = args.episode_length or defaults.episode_length
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    env_kwargs, mpc_kwargs = envs.parse_options(args.env, args.env_kwargs)
    env_kwargs = {task.episode_length_option: episode_length, **defaults.env_options, **env_kwargs}
    try:
        env = envs.make_env(args.env, **env_kwargs)
    except ValueError as e:  # a task option that the env rejects
        raise SystemExit(f"error: --env-kwargs: {e}") from None
    try:
        mpc = envs.make_mpc(args.env, N=horizon, learn=learn, gamma=args.gamma, time_limit=args.mpc_time_limit,
                            **({} if solver is None else {"solver": solver}), **mpc_kwargs)
    except ValueError as e:  # --learn names that the env's MPC does not have
        raise SystemExit(f"error: --learn: {e}") from None
    if checkpoint is not None:
        saved = checkpoint
    if saved is not None:
        if list(saved["theta"]) != mpc.theta_names:
            raise SystemExit(f"error: --eval-model {args.eval_model}: its θ entries {list(saved['theta'])} are not the MPC's {mpc.theta_names}")
        mpc.theta = np.array(list(saved["theta"].values()))

    solver = mpc.solver
    print(f"MPC solver: {mpc.solver} ({mpc.solver_reason})")
    run_name = f"{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join(args.runs_dir, run_name) if checkpoint is None else args.resume
    state = None if checkpoint is None else checkpoint["resume"]
    os.makedirs(os.path.join(run_dir, "episodes"), exist_ok=True)
    # a resumed run appends to the run's TensorBoard events; those after the checkpoint are dropped
    writer = SummaryWriter(run_dir, purge_step=None if state is None else state["global_step"] + 1)
    hyperparameters = {**vars(args), "horizon": horizon, "learning_rate": learning_rate, "learn": learn, "solver": solver,
                       "episode_length": episode_length}
    plain_args = {key: list(value) if isinstance(value, tuple) else value for key, value in hyperparameters.items()}
    if state is None:
        writer.add_text(
            "hyperparameters",
            "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{key}|{value}|" for key, value in hyperparameters.items()])),
        )
    a_low, a_high = env.action_space.low, env.action_space.high
    nx, nu = mpc.nx, env.action_space.shape[0]
    header = ["k", *[f"x_{i}" for i in range(nx)], *(["u"] if nu == 1 else [f"u_{i}" for i in range(nu)]), "cost"]
    if args.final_eval and state is None:  # the initial θ on the final evaluation's episode: the "before" of the figure
        rows = greedy_episode(mpc, envs.make_env(args.env, **env_kwargs), args.seed + EVAL_SEED_OFFSET, args.env)
        write_csv(os.path.join(run_dir, "episodes", "initial_evaluation.csv"), header, [r[:-1] for r in rows])
        writer.add_scalar("eval/episodic_cost", float(sum(r[-2] for r in rows)), 0)
        writer.add_scalar("eval/constraint_violations", int(sum(r[-1] for r in rows)), 0)

    # TRY NOT TO MODIFY: start the game
    start_time = time.time()
    timer = Timer(task=args.env)
    buffer: deque[Transition] = deque(maxlen=max(args.buffer_size, 1))
    training_rows, global_step, total_failures, total_skipped, total_clipped = [], 0, 0, 0, 0
    episode_costs, episode_violations = [], []
    episode_times = []  # wall time [s] of each episode of this process (the whole loop: solves, env, updates, outputs)
    episode_splits = []  # its parts [s]: V-solves, Q-solves (or Q taken from V), ∇θQ, the rest; and its steps
    sol_v_start = None  # V-solution at the first state of the previous episode (warm start)
    n_episodes = args.total_episodes + (1 if args.final_eval else 0)
    start_episode, rows = 0, []
    if state is not None:  # --resume: the state at the end of episode start_episode - 1
        start_episode, global_step = state["episode"], state["global_step"]
        training_rows, episode_costs, episode_violations = state["training_rows"], state["episode_costs"], state["episode_violations"]
        total_failures, total_skipped, total_clipped = state["totals"]
        mpc.degenerate_gradients = state["degenerate_gradients"]
        mpc.solve_timeouts, mpc.solve_nonfinite = state.get("solve_timeouts", 0), state.get("solve_nonfinite", 0)
        for key, value in state["timer"].items():
            setattr(timer, key, value)
        unpack_buffer(state["buffer"], buffer)
        (sol_v_start,) = unpack_solutions(state["sol_v_start"])
        env.reset(seed=args.seed)  # (the next reset draws from the saved np_random)
        env.unwrapped.np_random.bit_generator.state = state["env_rng"]
        set_rng_states(state["rng"], rng, env)
        start_time = time.time() - state["wall_time"]
        print(f"{os.path.basename(run_dir)}: resumed at episode {start_episode} of {n_episodes}")

    def save_checkpoint(episodes_done: int) -> None:
        """θ and everything the rest of the run reads, written atomically (a kill while writing
        leaves the previous checkpoint whole); only tensors and plain values."""
        timer_totals = {key: getattr(timer, key) for key in ("v_solve", "q_solve", "gradient", "total", "n_gradients",
                                                             "q_reused")}
        training_state = {
            "episode": episodes_done, "global_step": global_step, "training_rows": training_rows,
            "episode_costs": episode_costs, "episode_violations": episode_violations,
            "totals": [total_failures, total_skipped, total_clipped], "degenerate_gradients": mpc.degenerate_gradients,
            "solve_timeouts": mpc.solve_timeouts, "solve_nonfinite": mpc.solve_nonfinite, "timer": timer_totals, "buffer": pack_buffer(buffer),
            "sol_v_start": pack_solutions([sol_v_start]), "env_rng": env.unwrapped.np_random.bit_generator.state,
            "rng": rng_states(rng, env), "wall_time": time.time() - start_time,
        }
        torch.save({"script": SCRIPT, "theta": dict(zip(mpc.theta_names, mpc.theta.tolist())), "args": plain_args,
                    "resume": training_state}, checkpoint_path + ".tmp")
        os.replace(checkpoint_path + ".tmp", checkpoint_path)

    checkpoint_path = os.path.join(run_dir, "checkpoint.cleanrl_model")
    # SIGINT/SIGTERM: a step still running INTERRUPT_AFTER_S later has its solves interrupted (a hung solve)
    stop, episodes_done = stop_on_signals(mpc.interrupt), start_episode
    for episode in tqdm(range(start_episode, n_episodes), desc="episodes", disable=not args.progress_bar,
                        initial=start_episode, total=n_episodes):
        episode_start = time.perf_counter()
        learning = episode < args.total_episodes
        theta_at_start = mpc.theta
        if learning:
            obs, _ = env.reset(seed=args.seed if episode == 0 else None)
        else:  # the same disturbances for every evaluation of the same seed
            obs, _ = env.reset(seed=args.seed + EVAL_SEED_OFFSET)
        sol_v = timer.solve(mpc, "V", obs, warm_start=sol_v_start)
        sol_v_start = sol_v
        rows, deltas, episode_batch = [], [], []
        final_noise = args.exploration_noise if args.exploration_noise_final is None else args.exploration_noise_final
        noise_std = linear_schedule(args.exploration_noise, final_noise,
                                    args.exploration_fraction * args.total_episodes, episode) if learning else 0.0
        alpha = learning_rate * (1.0 - episode / args.total_episodes) if args.anneal_lr and learning else learning_rate
        n_failures = int(not sol_v.success)
        n_skipped, update_norms = 0, []

        def update(batch: list[Transition]) -> None:
            nonlocal n_skipped
            d, skipped, norm = batch_update(mpc, batch, args.gamma, alpha, timer, args.max_grad_norm)
            deltas.extend(d)
            n_skipped += skipped
            if d:
                update_norms.append(norm)

        solves_before, gradients_before = len(timer.solve_times), timer.gradient
        split_before = (timer.v_solve, timer.q_solve, timer.gradient)
        done = False
        while not done:
            action = sol_v.u0
            if noise_std > 0.0:
                noise = rng.normal(0.0, noise_std, action.shape) * (a_high - a_low) / 2
                action = np.clip(action + noise, a_low, a_high)
            sol_q = timer.q_solve_at(mpc, obs, action, sol_v)
            next_obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            # V(s+) is also the policy solve of the next step. With per-step updates θ changes
            # after it, so the next action lags θ by one update (an O(α) difference).
            sol_v_next = timer.solve(mpc, "V", next_obs, warm_start=mpc.shift(sol_v))
            n_failures += int(not sol_q.success) + int(not sol_v_next.success)
            tr = Transition(obs, action, info["stage_cost"], next_obs, terminated, sol_q, sol_v_next)
            state = envs.mpc_inputs(args.env, obs, horizon)[0]
            rows.append([len(rows), *state, *action, info["stage_cost"], info["constraint_violation"] > 0.0])

            if learning and args.buffer_size > 0:
                buffer.append(tr)
                if args.update == "step" and global_step >= args.learning_starts:
                    idx = rng.choice(len(buffer), size=min(args.batch_size, len(buffer)), replace=False)
                    update([resolve(mpc, buffer[i], timer) for i in idx])
            elif learning and args.update == "step":
                update([tr])
            elif learning:
                episode_batch.append(tr)
            else:  # evaluation: TD error of the learned θ, no update
                result = td_error(mpc, tr, args.gamma, timer)
                deltas += [] if result is None else [result[0]]

            obs, sol_v = next_obs, sol_v_next
            global_step += int(learning)

        if learning and args.update == "episode":
            if args.buffer_size > 0 and global_step >= args.learning_starts:
                idx = rng.choice(len(buffer), size=min(args.batch_size, len(buffer)), replace=False)
                episode_batch = [resolve(mpc, buffer[i], timer) for i in idx]
            update(episode_batch)

        episode_cost = float(sum(r[-2] for r in rows))
        violations = int(sum(r[-1] for r in rows))
        episode_costs.append(episode_cost)
        episode_violations.append(violations)
        total_failures += n_failures
        total_skipped += n_skipped
        n_clipped = sum(norm > args.max_grad_norm for norm in update_norms) if args.max_grad_norm > 0 else 0
        total_clipped += n_clipped
        write_csv(os.path.join(run_dir, "episodes", f"episode_{episode}.csv"), header, [r[:-1] for r in rows])
        training_rows.append([episode, *theta_at_start.tolist(), episode_cost, violations])

        prefix = "charts" if learning else "eval"
        writer.add_scalar(f"{prefix}/episodic_return", -episode_cost, global_step)
        writer.add_scalar(f"{prefix}/episodic_cost", episode_cost, global_step)
        writer.add_scalar(f"{prefix}/episodic_length", len(rows), global_step)
        writer.add_scalar(f"{prefix}/constraint_violations", violations, global_step)
        if learning:
            writer.add_scalar("charts/exploration_noise", noise_std, global_step)
            writer.add_scalar("charts/learning_rate", alpha, global_step)
        if update_norms:
            writer.add_scalar("losses/update_norm", float(np.mean(update_norms)), global_step)
            writer.add_scalar("losses/clipped_updates", n_clipped, global_step)
        if deltas:
            writer.add_scalar(f"losses/td_error{'' if learning else '_eval'}", float(np.mean(deltas)), global_step)
            writer.add_scalar(f"losses/td_loss{'' if learning else '_eval'}", float(np.mean(np.square(deltas)) / 2),
                              global_step)
        episode_solves = slice(solves_before, None)
        writer.add_scalar("mpc/solve_time", float(np.mean(timer.solve_times[episode_solves])), global_step)
        writer.add_scalar("mpc/iterations", float(np.mean(timer.iterations[episode_solves])), global_step)
        writer.add_scalar("mpc/failures", n_failures, global_step)
        writer.add_scalar("mpc/timeouts", mpc.solve_timeouts, global_step)  # (within the failures, since the start)
        writer.add_scalar("mpc/nonfinite", mpc.solve_nonfinite, global_step)
        writer.add_scalar("mpc/degenerate_gradients", mpc.degenerate_gradients, global_step)
        writer.add_scalar("mpc/skipped_updates", n_skipped, global_step)
        writer.add_scalar("mpc/sensitivity_time", (timer.gradient - gradients_before) / max(len(rows), 1), global_step)
        for name, value in zip(mpc.theta_names, mpc.theta):
            writer.add_scalar(f"theta/{name}", value, global_step)
        writer.add_scalar("charts/SPS", int(global_step / (time.time() - start_time)), global_step)
        episode_times.append(time.perf_counter() - episode_start)
        v, q, g = (now - before for now, before in zip((timer.v_solve, timer.q_solve, timer.gradient), split_before))
        episode_splits.append({"v_solve": v, "q_solve": q, "gradient": g, "rest": episode_times[-1] - v - q - g,
                               "steps": len(rows)})
        timer.total += episode_times[-1]
        episodes_done = episode + 1
        save_checkpoint(episodes_done)
        if stop.is_set() or episodes_done == stop_after:  # SIGINT/SIGTERM (or the test hook)
            break
    release_signals(stop)
    interrupted = episodes_done < n_episodes

    write_csv(os.path.join(run_dir, "training.csv"), ["episode", *mpc.theta_names, "cost", "violations"], training_rows)
    outputs = {  # everything this run wrote
        "run folder (TensorBoard events)": run_dir,
        f"episode CSVs, episode_0.csv ... episode_{n_episodes - 1}.csv": os.path.join(run_dir, "episodes"),
        "training CSV": os.path.join(run_dir, "training.csv"),
        "checkpoint (θ, training state; --resume)": checkpoint_path,
    }
    if args.final_eval:
        outputs["the initial θ on the final evaluation's episode"] = os.path.join(run_dir, "episodes", "initial_evaluation.csv")
    if args.save_model:
        model_path = os.path.join(run_dir, f"{args.exp_name}.cleanrl_model")
        torch.save({"script": SCRIPT, "theta": dict(zip(mpc.theta_names, mpc.theta.tolist())), "args": plain_args}, model_path)
        outputs["model"] = model_path
    figures = []
    if args.plot:  # the task's reference lines (linear_system: the mean disturbance, which b_0 should learn) and bounds
        figures = plot_run(run_dir, defaults.plot_lines, defaults.plot_bounds)
        if args.plot_dir:
            os.makedirs(args.plot_dir, exist_ok=True)
            for path in figures + [os.path.join(run_dir, "training.csv")]:
                shutil.copy(path, args.plot_dir)
            figures += [os.path.join(args.plot_dir, os.path.basename(path)) for path in figures]
            outputs["copy of the training CSV"] = os.path.join(args.plot_dir, "training.csv")
        outputs.update({f"figure {i + 1}": path for i, path in enumerate(figures)})
    writer.close()
    env.close()

    n_steps = global_step + (len(rows) if args.final_eval and not interrupted else 0)
    solves = timer.v_solve + timer.q_solve
    rest = timer.total - solves - timer.gradient
    summary = QLearningResult(
        run_dir=run_dir, episode_costs=episode_costs, episode_violations=episode_violations,
        theta=dict(zip(mpc.theta_names, mpc.theta.tolist())), failures=total_failures,
        timeouts=mpc.solve_timeouts, nonfinite=mpc.solve_nonfinite, degenerate_gradients=mpc.degenerate_gradients,
        skipped_updates=total_skipped, clipped_updates=total_clipped,
        wall_time=time.time() - start_time, n_steps=n_steps,
        time_per_step={"v_solve": timer.v_solve / max(n_steps, 1), "q_solve": timer.q_solve / max(n_steps, 1),
                       "gradient": timer.gradient / max(n_steps, 1), "rest": rest / max(n_steps, 1)},
        overhead_ratio=(timer.gradient + rest) / solves if solves > 0 else float("nan"),
        episode_times=episode_times, episode_splits=episode_splits, q_reused=timer.q_reused, solver=solver,
        figures=figures, outputs=outputs, interrupted=interrupted, episodes=episodes_done,
        training_rows=training_rows,
    )
    tps = {k: 1e3 * v for k, v in summary.time_per_step.items()}
    print("final θ: " + ", ".join(f"{n}={v:.4g}" for n, v in summary.theta.items()))
    n_train = min(args.total_episodes, episodes_done)
    costs_note = (f"episode cost first {episode_costs[0]:.3f}, last training {episode_costs[n_train - 1]:.3f}"
                  if n_train > 0 else "no training")
    if interrupted:
        costs_note = f"interrupted after {episodes_done} of {n_episodes} episodes (--resume {run_dir} continues); " + costs_note
    elif args.final_eval:
        costs_note += f", final evaluation {episode_costs[-1]:.3f}"
    print(f"{costs_note} | violations per episode "
          f"{episode_violations} | failed solves {total_failures} (timed out {mpc.solve_timeouts}, "
          f"non-finite {mpc.solve_nonfinite}), degenerate gradients {mpc.degenerate_gradients}, "
          f"skipped updates {total_skipped}, "
          f"clipped updates {total_clipped} | "
          f"per step [ms]: V {tps['v_solve']:.2f}, Q {tps['q_solve']:.2f}, gradient {tps['gradient']:.3f}, "
          f"rest {tps['rest']:.3f} (non-solve {100 * summary.overhead_ratio:.1f}% of solves) | "
          f"wall time {summary.wall_time:.1f} s")
    print("wrote:\n" + "\n".join(f"  {path}  ({what})" for what, path in outputs.items()))
    return summary


if __name__ == "__main__":
    if main(tyro.cli(Args)).interrupted:
        sys.exit(130)  # stopped by SIGINT/SIGTERM; the results so far are written
