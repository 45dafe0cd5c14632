"""Learning curves over seeds: {task} × {method} × seeds as Ray tasks, one CSV, one PNG per task.

Methods (METHODS): the MPC actor trained by TD3, DDPG and SAC (mpc_td3.py, mpc_ddpg.py, mpc_sac.py; SAC
also with an observation-dependent θ, `--actor mpc-param`: "MPC-SAC param"), CleanRL's
MLP actor trained by TD3 at the same budget and at MLP_BUDGET_FACTOR × the budget
(mpc_td3.py --actor mlp), and, on linear_system, Q-learning with the MPC as Q-function
(mpc_q_learning.py, N = 40) on the env that TD3/DDPG see (continuous penalty violation cost
charged at L(s, a)): with the paper's settings ("Q-learning"), and with the README's annealed,
clipped variant with exploration that learns with that cost (Q_TUNED). The untrained MPC is
the step-0 evaluation of the MPC-TD3 runs (deterministic, so the same on every seed).
Budgets (BUDGETS): 3000 env steps per task (linear_system: the scripts' default; chain_mass: half
the default, to fit the grid in ~90 min on 2 cores), MLP-TD3 10x: 30000; the main job, MPC-TD3 on
chain_mass, runs its default 6000 steps (LONGER_RUNS) and enters the table at 3000 and 6000.
Each trial calls the script's `main(Args(...))` with its defaults but the budget, in its own run
directory (RUNS_DIR/<trial>/runs/...), as one Ray task with one CPU. Its evaluation returns and
constraint violations over env steps are read back from its TensorBoard events:
eval/episodic_return and eval/constraint_violation (TD3/DDPG: EVAL_EPISODES deterministic
episodes on the fixed env seeds 10000, ... every 1000 steps, at step 0 and at the end); for
Q-learning the return of each training episode (with the variant's exploration noise) and
of the final, noise-free evaluation episode, and the violation from the episode CSVs.

Each finished trial is written at once to OUT_DIR/trials/<trial>.json (rows, wall time); a
rerun skips the trials whose JSON exists with the same options, so an interrupted grid resumes. A failed or crashed
trial is reported (OUT_DIR/failed.json) and the others still complete. At the end the trial
JSONs are collected into OUT_DIR/learning_curves.csv (long format: task, method, seed, step,
eval_return, violation, wall_time = s since the step-0 evaluation), OUT_DIR/<task>.png (mean ± std
over seeds; left: the return up to the budget; right: the cost −return up to 10× the budget, log-log)
and a markdown table of the final evaluation at the budget (printed).

    python benchmarks/learning_curves.py                    # every method: local Ray, 2 CPUs (~80 min without SAC's)
    python benchmarks/learning_curves.py --seeds 1 2 3 4 5 --tasks linear_system
    python benchmarks/learning_curves.py --report-only      # CSV, PNGs, table from the trial JSONs
    python benchmarks/learning_curves.py --address auto     # on a running Ray cluster (ray start --head)
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import contextlib
import csv
import dataclasses
import glob
import importlib
import json
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import write_csv as write_rows  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT_DIR = ROOT / "benchmarks" / "results" / "learning_curves"
RUNS_DIR = ROOT / "runs" / "learning_curves"  # TensorBoard logs of the trials (not committed)
WORKER_NICENESS = 0
THREAD_VARS = {var: "1" for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}

TASKS = ("chain_mass", "linear_system")
# env steps of the table per task: linear_system the scripts' default (TOTAL_TIMESTEPS); chain_mass
# half its default 6000, so that the grid fits in ~90 min on 2 cores
BUDGETS = {"chain_mass": 3000, "linear_system": 3000, "hvac": 3000, "cartpole": 3000, "cstr": 3000}
# trials that run longer than the budget: the main job `python mpc_td3.py --env chain_mass` runs its
# default 6000 steps; the table reads its evaluation at the budget and adds a row at 6000
LONGER_RUNS = {("chain_mass", "MPC-TD3"): 6000}
MLP_BUDGET_FACTOR = 10
EPISODE_LENGTH = 100  # linear_system steps per episode (Q-learning counts episodes)
UNTRAINED = "untrained MPC"
MLP_LONG = f"MLP-TD3 {MLP_BUDGET_FACTOR}x"
MPC_SAC_PARAM = "MPC-SAC param"  # mpc_sac.py --actor mpc-param: θ from a network of the observation
MPC_SAC_SQUASHED = "MPC-SAC squashed entropy"  # mpc_sac.py --entropy squashed: SAC as written (docs/sac.md)
MPC_SAC_PARAM_SQUASHED = "MPC-SAC param squashed entropy"
Q_TUNED = "Q-learning annealed"  # the variant of the README that learns with the continuous penalty
# the env TD3/DDPG see (a list: trial options round-trip through JSON)
Q_LEARNING_ENV = {"env_kwargs": ["violation_cost=penalty", "cost_at_successor=False"]}
# method -> (script, options of its Args; "total_timesteps" is set from the budget)
METHODS: dict[str, tuple[str, dict]] = {
    "MPC-TD3": ("mpc_td3", {}),
    "MPC-DDPG": ("mpc_ddpg", {}),
    "MPC-SAC": ("mpc_sac", {}),
    MPC_SAC_PARAM: ("mpc_sac", {"actor": "mpc-param"}),
    MPC_SAC_SQUASHED: ("mpc_sac", {"entropy": "squashed"}),
    MPC_SAC_PARAM_SQUASHED: ("mpc_sac", {"actor": "mpc-param", "entropy": "squashed"}),
    "MLP-TD3": ("mpc_td3", {"actor": "mlp"}),
    MLP_LONG: ("mpc_td3", {"actor": "mlp"}),
    "Q-learning": ("mpc_q_learning", {**Q_LEARNING_ENV, "progress_bar": False}),
    Q_TUNED: ("mpc_q_learning", {**Q_LEARNING_ENV, "progress_bar": False, "learning_rate": 2e-2, "anneal_lr": True,
                                 "max_grad_norm": 1.0, "exploration_noise": 0.3}),
}
SAC_AS_WRITTEN = (MPC_SAC_SQUASHED, MPC_SAC_PARAM_SQUASHED)  # run on request (--methods), not by default
ONLY_ON = {"Q-learning": ("linear_system",), Q_TUNED: ("linear_system",)}  # methods that apply to some tasks only
# cheap runs' options for the smoke test (`--smoke`): short horizon, tiny batches, 1 eval episode
SMOKE_TD3 = dict(learning_starts=50, actor_starts=100, batch_size=4, horizon=5, eval_episodes=1, eval_frequency=100)
SMOKE_OPTIONS = {"mpc_td3": SMOKE_TD3, "mpc_ddpg": SMOKE_TD3, "mpc_sac": SMOKE_TD3, "mpc_q_learning": dict(horizon=10)}
SMOKE_BUDGET = 200
# rough CPU seconds per env step, to start the longest trials first
COST_PER_STEP = {("chain_mass", "mpc"): 0.075, ("chain_mass", "mlp"): 0.006, ("linear_system", "mpc"): 0.03,
                 ("linear_system", "mlp"): 0.005, ("linear_system", "q"): 0.01, ("hvac", "mpc"): 0.3,
                 ("hvac", "mlp"): 0.006, ("cartpole", "mpc"): 0.15, ("cartpole", "mlp"): 0.006,
                 ("cstr", "mpc"): 0.3, ("cstr", "mlp"): 0.006}
COST_FLOOR = 0.5  # the log-scale cost band's lower edge is at least this fraction of the mean cost
COLUMNS = ("task", "method", "seed", "step", "eval_return", "violation", "wall_time")
METHOD_ORDER = (UNTRAINED, "MPC-TD3", "MPC-DDPG", "MPC-SAC", MPC_SAC_PARAM, MPC_SAC_SQUASHED, MPC_SAC_PARAM_SQUASHED,
                "Q-learning", Q_TUNED, "MLP-TD3", MLP_LONG)
COLORS = {"MPC-TD3": "C0", "MPC-DDPG": "C1", "MPC-SAC": "C6", MPC_SAC_PARAM: "C7", MPC_SAC_SQUASHED: "C8",
          MPC_SAC_PARAM_SQUASHED: "C9", "Q-learning": "C2", Q_TUNED: "C5", "MLP-TD3": "C3", MLP_LONG: "C4", UNTRAINED: "k"}


@dataclasses.dataclass
class Args:
    tasks: tuple[str, ...] = TASKS
    """tasks of the grid"""
    methods: tuple[str, ...] = tuple(m for m in METHODS if m not in SAC_AS_WRITTEN)
    """methods of the grid (METHODS; the SAC-as-written variants only when named); the untrained MPC comes with MPC-TD3"""
    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    """seeds per curve"""
    budgets: dict[str, int] = dataclasses.field(default_factory=lambda: dict(BUDGETS))
    """env steps per task (MLP-TD3 10x: MLP_BUDGET_FACTOR times as many)"""
    smoke: bool = False
    """tiny runs (SMOKE_OPTIONS, SMOKE_BUDGET steps): the test suite's configuration"""
    out_dir: str = str(OUT_DIR)
    """trial JSONs, the CSV and the PNGs"""
    runs_dir: str = str(RUNS_DIR)
    """run directories of the trials (TensorBoard logs)"""
    address: str | None = None
    """Ray cluster address (e.g. auto); None: a local Ray with num_cpus CPUs"""
    num_cpus: int = 2
    """local Ray: trials in parallel"""
    report_only: bool = False
    """run nothing: collect the existing trial JSONs into the CSV, PNGs and table"""


@dataclasses.dataclass(frozen=True)
class Trial:
    task: str
    method: str
    seed: int
    script: str
    options: dict
    steps: int  # env steps the trial runs
    budget: int  # the task's budget: the table reads the evaluation at table_step

    @property
    def table_step(self) -> int:
        return self.budget * (MLP_BUDGET_FACTOR if self.method == MLP_LONG else 1)

    @property
    def name(self) -> str:
        return f"{self.task}__{self.method.replace(' ', '_')}__{self.seed}"


# ---------------------------------------------------------------- the grid


def make_trials(args: Args) -> list[Trial]:
    """The grid's trials, the longest first."""
    trials = []
    for task in args.tasks:
        budget = SMOKE_BUDGET if args.smoke else args.budgets[task]
        for method in args.methods:
            if task not in ONLY_ON.get(method, (task,)):
                continue
            script, options = METHODS[method]
            steps = budget * (MLP_BUDGET_FACTOR if method == MLP_LONG else 1)
            steps = steps if args.smoke else LONGER_RUNS.get((task, method), steps)
            options = {**options, **(SMOKE_OPTIONS.get(script, {}) if args.smoke else {}), "env": task}
            if script == "mpc_q_learning":
                options["total_episodes"] = steps // EPISODE_LENGTH
            else:
                options["total_timesteps"] = steps
            for seed in args.seeds:
                trials.append(Trial(task, method, seed, script, {**options, "seed": seed}, steps, budget))
    return sorted(trials, key=estimated_seconds, reverse=True)


def estimated_seconds(trial: Trial) -> float:
    kind = "q" if trial.script == "mpc_q_learning" else trial.options.get("actor", "mpc").removesuffix("-param")
    return COST_PER_STEP.get((trial.task, kind), 0.01) * trial.steps


# ---------------------------------------------------------------- one trial (a Ray task)


def run_trial(trial: Trial, run_dir: str, root: str) -> dict:
    """Run the trial's script in run_dir (its stdout/stderr to run_dir/log.txt) and read back
    its curve. Raises what the script raises."""
    os.environ.update(THREAD_VARS)
    if root not in sys.path:
        sys.path.insert(0, root)
    os.makedirs(run_dir, exist_ok=True)
    module = importlib.import_module(trial.script)
    cwd = os.getcwd()
    start = time.time()
    try:
        os.chdir(run_dir)
        with open("log.txt", "w") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            result = module.main(module.Args(**trial.options))
    finally:
        os.chdir(cwd)
    wall_time = time.time() - start
    if trial.script == "mpc_q_learning":
        rows = q_learning_curve(os.path.join(run_dir, result.run_dir))
    else:
        rows = tensorboard_curve(os.path.join(run_dir, "runs", result.run_name))
    return {"trial": dataclasses.asdict(trial), "wall_time": wall_time, "rows": rows}


def scalars(run_dir: str, tag: str) -> list:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (event_file,) = glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))
    accumulator = EventAccumulator(event_file, size_guidance={"scalars": 0})
    accumulator.Reload()
    return accumulator.Scalars(tag)


def tensorboard_curve(run_dir: str) -> list[dict]:
    """TD3/DDPG/SAC: the deterministic evaluations (step 0, every eval_frequency, the end)."""
    returns, violations = scalars(run_dir, "eval/episodic_return"), scalars(run_dir, "eval/constraint_violation")
    start = returns[0].wall_time
    return [{"step": r.step, "eval_return": r.value, "violation": v.value, "wall_time": r.wall_time - start}
            for r, v in zip(returns, violations)]


def q_learning_curve(run_dir: str) -> list[dict]:
    """Q-learning: the return of each training episode (θ fixed during it) at the
    step it starts (the steps θ has learned from), the final evaluation episode at the last step; the violation
    Σ(max(0, lb − s) + max(0, s − ub)) over the episode's states, as the TD3 evaluation sums it."""
    import envs.linear_system as linear_system

    episodes = sorted(glob.glob(os.path.join(run_dir, "episodes", "episode_*.csv")),
                      key=lambda p: int(Path(p).stem.split("_")[1]))
    training, evaluation = scalars(run_dir, "charts/episodic_return"), scalars(run_dir, "eval/episodic_return")
    events = training + evaluation
    start = events[0].wall_time
    rows = []
    for i, (event, path) in enumerate(zip(events, episodes)):
        with open(path) as f:
            states = np.array([[float(r["x_0"]), float(r["x_1"])] for r in csv.DictReader(f)])
        violation = np.maximum(0.0, linear_system.S_LB - states) + np.maximum(0.0, states - linear_system.S_UB)
        step = event.step - len(states) if i < len(training) else event.step  # the steps learned from before it
        rows.append({"step": step, "eval_return": event.value, "violation": float(violation.sum()),
                     "wall_time": event.wall_time - start})
    return rows


# ---------------------------------------------------------------- running the grid on Ray


def trial_path(out_dir: str, trial: Trial) -> Path:
    return Path(out_dir) / "trials" / f"{trial.name}.json"


def is_done(out_dir: str, trial: Trial) -> bool:
    """The trial has a result JSON, from a run with the same options (budget, seed, ...)."""
    path = trial_path(out_dir, trial)
    return path.exists() and json.loads(path.read_text())["trial"]["options"] == trial.options


def start_ray(args: Args) -> None:
    import ray

    if args.address is None:
        # Ray starts its workers at nice 15; a trial should get the CPU share of a script run (and
        # comparable wall times) on a machine shared with other jobs
        os.environ.setdefault("RAY_worker_niceness", str(WORKER_NICENESS))
        # address="local": a new local instance even when `ray start` runs a cluster on this machine
        # (ray.init would join that cluster and refuse num_cpus)
        ray.init(address="local", num_cpus=args.num_cpus, include_dashboard=False, runtime_env={"env_vars": THREAD_VARS},
                 log_to_driver=False)
    else:  # the code travels to the cluster; the curves come back as the tasks' results
        ray.init(address=args.address, runtime_env={
            "env_vars": THREAD_VARS, "working_dir": str(ROOT), "excludes": ["runs/", ".git/", ".venv", "benchmarks/results/"]})


def run_grid(args: Args, trials: list[Trial]) -> list[dict]:
    """Run the trials without a JSON; returns the failures ({trial, error})."""
    import ray

    todo = [t for t in trials if not is_done(args.out_dir, t)]
    print(f"{len(trials)} trials, {len(trials) - len(todo)} done before, {len(todo)} to run")
    if not todo:
        return []
    start_ray(args)
    remote = ray.remote(num_cpus=1, max_retries=0)(run_trial)
    root = str(ROOT) if args.address is None else "."
    runs_dir = args.runs_dir if args.address is None else "runs/learning_curves"
    futures = {remote.remote(t, os.path.join(runs_dir, t.name), root): t for t in todo}
    failures, start = [], time.time()
    while futures:
        (done,), _ = ray.wait(list(futures), num_returns=1)
        trial = futures.pop(done)
        try:
            result = ray.get(done)
        except Exception as error:  # the script raised, or its worker died
            failures.append({"trial": trial.name, "error": f"{type(error).__name__}: {error}"})
            print(f"[{time.time() - start:6.0f} s] FAILED {trial.name}: {type(error).__name__}: "
                  f"{str(error).strip().splitlines()[-1]}", flush=True)
            continue
        save_json(trial_path(args.out_dir, trial), result)
        final = result["rows"][-1]
        print(f"[{time.time() - start:6.0f} s] {trial.name}: final eval return {final['eval_return']:.4g}, "
              f"violation {final['violation']:.3g}, wall time {result['wall_time']:.0f} s; {len(futures)} left",
              flush=True)
    ray.shutdown()
    save_json(Path(args.out_dir) / "failed.json", failures)
    return failures


def save_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


# ---------------------------------------------------------------- CSV, PNGs, table


def load_rows(out_dir: str, trials: list[Trial]) -> list[dict]:
    """Long-format rows of the finished trials; MPC-TD3's step 0 gives the untrained MPC."""
    rows = []
    for trial in trials:
        if not is_done(out_dir, trial):
            continue
        result = json.loads(trial_path(out_dir, trial).read_text())
        for row in result["rows"]:
            rows.append({"task": trial.task, "method": trial.method, "seed": trial.seed, **row})
        if trial.method == "MPC-TD3":
            rows.append({"task": trial.task, "method": UNTRAINED, "seed": trial.seed, **result["rows"][0]})
    return rows


def wall_times(out_dir: str, trials: list[Trial]) -> dict[tuple[str, str], list[float]]:
    times: dict[tuple[str, str], list[float]] = {}
    for trial in trials:
        if is_done(out_dir, trial):
            result = json.loads(trial_path(out_dir, trial).read_text())
            times.setdefault((trial.task, trial.method), []).append(result["wall_time"])
    return times


def write_csv(path: Path, rows: list[dict]) -> None:
    write_rows(path, COLUMNS, rows)


def curves(rows: list[dict], task: str, method: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Steps, mean and std over seeds of the return at the steps every seed has; number of seeds."""
    by_seed: dict[int, dict[int, float]] = {}
    for row in rows:
        if row["task"] == task and row["method"] == method:
            by_seed.setdefault(row["seed"], {})[row["step"]] = row["eval_return"]
    if not by_seed:
        return np.array([]), np.array([]), np.array([]), 0
    steps = sorted(set.intersection(*(set(curve) for curve in by_seed.values())))
    values = np.array([[curve[s] for s in steps] for curve in by_seed.values()])
    return np.array(steps), values.mean(axis=0), values.std(axis=0), len(by_seed)


def plot_task(path: Path, rows: list[dict], task: str, budget: int) -> None:
    """Left: returns up to the budget, linear axes, zoomed on the MPC methods (the MLP curves may
    leave the axes). Right: the cost −return up to 10× the budget, log-log (all methods)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (near, far) = plt.subplots(1, 2, figsize=(12, 4.5))
    _, untrained, _, n_untrained = curves(rows, task, UNTRAINED)
    zoom = []  # the returns that set the left panel's y range
    for method in METHOD_ORDER[1:]:
        steps, mean, std, n = curves(rows, task, method)
        if n == 0:
            continue
        color, label = COLORS[method], f"{method} ({n} seed{'s' if n > 1 else ''})"
        keep = steps <= budget
        near.plot(steps[keep], mean[keep], color=color, label=label)
        near.fill_between(steps[keep], (mean - std)[keep], (mean + std)[keep], color=color, alpha=0.2)
        cost, keep = -mean, steps > 0
        far.plot(steps[keep], cost[keep], color=color, label=label)
        far.fill_between(steps[keep], np.maximum(cost - std, COST_FLOOR * cost)[keep], (cost + std)[keep],
                         color=color, alpha=0.2)
        if not method.startswith("MLP"):
            zoom += list((mean - std)[steps <= budget]) + list((mean + std)[steps <= budget])
    if n_untrained:
        near.axhline(untrained[0], color="k", ls="--", label=f"{UNTRAINED} ({untrained[0]:.4g})")
        far.axhline(-untrained[0], color="k", ls="--", label=f"{UNTRAINED} ({-untrained[0]:.4g})")
        zoom.append(untrained[0])
    if zoom:
        low, high = min(zoom), max(zoom)
        margin = 0.15 * (high - low + 1e-9)
        near.set_ylim(low - margin, high + margin)
    far.axvline(budget, color="gray", lw=0.8)
    near.set(xlim=(0, budget), xlabel="env steps", ylabel="evaluation return",
             title=f"{task}: return, budget {budget}")
    far.set(xscale="log", yscale="log", xlabel="env steps", ylabel="evaluation cost = −return",
            title=f"{task}: cost up to {MLP_BUDGET_FACTOR}× the budget (gray line)")
    for ax in (near, far):
        ax.legend(fontsize=8, loc="best")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def final_values(rows: list[dict], task: str, method: str, step: int) -> list[dict]:
    """Per seed (sorted): the row of the evaluation at `step`."""
    picked = [r for r in rows if r["task"] == task and r["method"] == method and r["step"] == step]
    return sorted(picked, key=lambda r: r["seed"])


def table_entries(trials: list[Trial]) -> list[tuple[str, str, int]]:
    """(task, method, step) of the table: each method at the task's budget (MLP-TD3 10x at 10× it,
    the untrained MPC at 0), and the longer runs (the main job) at their end."""
    entries = []
    for task in dict.fromkeys(t.task for t in trials):
        ran = {t.method: t for t in trials if t.task == task}
        if "MPC-TD3" in ran:
            entries.append((task, UNTRAINED, 0))
        for method in METHOD_ORDER[1:]:
            if method in ran:
                entries.append((task, method, ran[method].table_step))
                if ran[method].steps != ran[method].table_step:
                    entries.append((task, method, ran[method].steps))
    return entries


def markdown_table(rows: list[dict], trials: list[Trial], out_dir: str) -> str:
    """One line per table entry: mean ± std over seeds of the evaluation return at the step, the
    seeds' values, the mean violation, the wall time until that evaluation and per trial."""
    times = wall_times(out_dir, trials)
    budgets = {t.task: t.budget for t in trials}
    lines = ["| task (budget) | method | env steps | seeds | eval return, mean ± std | per seed | violation, mean | "
             "wall time to this evaluation [s] | wall time per trial [s] |", "|---|---|---|---|---|---|---|---|---|"]
    for task, method, step in table_entries(trials):
        picked = final_values(rows, task, method, step)
        if not picked:
            continue
        returns = [r["eval_return"] for r in picked]
        to_eval = [r["wall_time"] for r in picked]
        seconds = times.get((task, method), [])
        per_trial = f"{np.mean(seconds):.0f} ± {np.std(seconds):.0f}" if method != UNTRAINED else "–"
        lines.append(f"| {task} ({budgets[task]}) | {method} | {step} | {len(returns)} | "
                     f"{np.mean(returns):.4g} ± {np.std(returns):.2g} | {', '.join(f'{r:.4g}' for r in returns)} | "
                     f"{np.mean([r['violation'] for r in picked]):.3g} | "
                     f"{np.mean(to_eval):.0f} ± {np.std(to_eval):.0f} | {per_trial} |")
    return "\n".join(lines)


def verdicts(rows: list[dict], trials: list[Trial]) -> list[str]:
    """Per task and MPC-TD3 table step: does it beat the untrained MPC on every seed, by how many
    standard deviations of the seed spread?"""
    lines = []
    for task, method, step in table_entries(trials):
        untrained = [r["eval_return"] for r in final_values(rows, task, UNTRAINED, 0)]
        returns = [r["eval_return"] for r in final_values(rows, task, method, step)]
        if method != "MPC-TD3" or not returns or not untrained:
            continue
        gain = np.mean(returns) - np.mean(untrained)
        better = sum(r > np.mean(untrained) for r in returns)
        spread = f"{gain / np.std(returns):.1f}" if np.std(returns) > 0 else "n/a"
        lines.append(f"{task}: MPC-TD3 after {step} steps beats the untrained MPC ({np.mean(untrained):.4g}) on "
                     f"{better}/{len(returns)} seeds; mean gain {gain:.4g} = {spread} std of the seed spread "
                     f"(smallest gain {min(returns) - np.mean(untrained):.4g})")
    return lines


KEEP_FRACTION = 0.8  # issue 24: the final evaluation keeps at least this fraction of the run's best gain


def gain_kept(untrained: float, best: float, final: float) -> float:
    """(final − untrained) / (best − untrained): the fraction of a run's best gain over the untrained
    MPC that its final evaluation keeps (1 if the run never beat the untrained MPC and ends equal)."""
    if best <= untrained:
        return 1.0 if final >= untrained else -np.inf
    return (final - untrained) / (best - untrained)


def gain_kept_table(rows: list[dict], trials: list[Trial]) -> str:
    """Per MPC method, task and seed: untrained, best and final evaluation up to the table step,
    the gain kept, and whether the final beats the untrained MPC and keeps KEEP_FRACTION of the gain."""
    lines = ["| task | method | seed | untrained | best (step) | final (step) | gain kept | holds |",
             "|---|---|---|---|---|---|---|---|"]
    for task, method, step in table_entries(trials):
        if not method.startswith("MPC-") or step != next(t.table_step for t in trials if t.task == task
                                                          and t.method == method):
            continue
        untrained = {r["seed"]: r["eval_return"] for r in final_values(rows, task, UNTRAINED, 0)}
        for final in final_values(rows, task, method, step):
            seed = final["seed"]
            curve = [r for r in rows if r["task"] == task and r["method"] == method and r["seed"] == seed
                     and r["step"] <= step]
            best = max(curve, key=lambda r: r["eval_return"])
            base = untrained.get(seed, curve[0]["eval_return"])
            kept = gain_kept(base, best["eval_return"], final["eval_return"])
            holds = final["eval_return"] > base and kept >= KEEP_FRACTION
            lines.append(f"| {task} | {method} | {seed} | {base:.4g} | {best['eval_return']:.4g} ({best['step']}) | "
                         f"{final['eval_return']:.4g} ({step}) | {kept:.0%} | {'yes' if holds else 'NO'} |")
    return "\n".join(lines)


def report(args: Args, trials: list[Trial]) -> str:
    rows = load_rows(args.out_dir, trials)
    out = Path(args.out_dir)
    write_csv(out / "learning_curves.csv", rows)
    for task in dict.fromkeys(t.task for t in trials):
        plot_task(out / f"{task}.png", rows, task, next(t.budget for t in trials if t.task == task))
    table = markdown_table(rows, trials, args.out_dir)
    print(table)
    print("\n".join(verdicts(rows, trials)))
    kept = gain_kept_table(rows, trials)
    (out / "gain_kept.md").write_text(kept + "\n")
    print(kept)
    return table


def main(args: Args) -> dict:
    trials = make_trials(args)
    failures = [] if args.report_only else run_grid(args, trials)
    for failure in failures:
        print(f"failed: {failure['trial']}: {failure['error'].strip().splitlines()[-1]}")
    table = report(args, trials)
    return {"trials": trials, "failures": failures, "table": table}


if __name__ == "__main__":
    main(tyro.cli(Args))
