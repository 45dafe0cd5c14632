"""Is the actor's step an ascent direction of the closed-loop return? The critic's policy gradient
against finite differences of the evaluation return, along a training run of mpc_td3.py.

A run of `mpc_td3.py --env <task>` with the task's defaults is trained in segments (`main(...,
stop_after=step)`, then `--resume`, which continues exactly), and its checkpoint is kept at each
step of `checkpoints`. At each kept checkpoint, with its θ, critic and replay buffer:

- g_dpg: the deterministic policy gradient of the critic, ∇θ mean Q1(s, π_θ(s)) over BATCHES
  replay batches of BATCH_SIZE rows (the actor's loss, the direction of its gradient step),
  in the actor's raw coordinates (θ = exp(raw) for the task's positive groups);
- d_adam: the direction the θ optimizer actually moves raw θ at that point, −m̂ / (√v̂ + ε), from the
  optimizer state of the checkpoint (Adam's; with --theta-optimizer shared-scale-adam v̂ is one number);
- g_fd: ∇ J(θ) by central differences of J, the mean return of EVAL_EPISODES deterministic
  episodes on env seeds FD_SEED, FD_SEED + 1, ... (not the training run's evaluation seeds),
  one raw entry at a time (step FD_STEP, relative for signed entries);
- the cosines cos(g_dpg, g_fd) and cos(d_adam, g_fd): ≈ 1 the step improves J, ≈ 0 it is
  noise, < 0 it makes J worse;
- the critic's error on the unperturbed episodes: Q1(s_t, π(s_t)) against the discounted return
  G_t = Σ_k γ^k r_{t+k} actually obtained from s_t (states of the first half of each episode,
  the tail beyond the episode's end left out), as bias mean(Q − G) / mean|G| and correlation.

Writes benchmarks/results/policy_gradient_check.csv and .png (one panel per quantity, one line per
task). Evaluations of J run on PROCESSES forked processes.

    python benchmarks/policy_gradient_check.py --tasks hvac          # ~20 min per task on 2 cores
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import concurrent.futures
import dataclasses
import multiprocessing
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import write_csv  # noqa: E402
import mpc_td3  # noqa: E402
from training_support import ReplayBuffer  # noqa: E402

COLUMNS = ("task", "seed", "step", "theta_lr", "eval_return", "cos_dpg_fd", "cos_adam_fd", "norm_g_fd",
           "slope_along_adam", "critic_bias", "critic_corr")
BATCHES, BATCH_SIZE = 8, 64  # replay batches averaged into g_dpg
EVAL_EPISODES = 3  # deterministic episodes per evaluation of J
FD_SEED = 20_000  # env seeds of J's episodes (the runs evaluate on 10_000, ...)
FD_STEP = 0.02  # central-difference step in raw θ: absolute for log-parameterized entries (2 %), else relative
FD_STEP_MIN = 0.01  # smallest step of a signed entry (θ near 0)
PROCESSES = 2  # J evaluations in parallel

_ACTOR = {}  # the actor of the forked J evaluations (set before the pool forks)


@dataclasses.dataclass
class Args:
    tasks: tuple[str, ...] = ("linear_system", "hvac", "cartpole", "cstr", "chain_mass")
    """tasks to check (each: one training run with its defaults)"""
    seed: int = 1
    """seed of the training runs"""
    checkpoints: tuple[float, ...] = (0.5, 0.67, 0.83, 1.0)
    """steps at which the gradients are checked, as fractions of the task's budget (≥ actor_starts)"""
    theta_lr: float | None = None
    """--theta-lr of the runs (None: the task's default)"""
    extra: tuple[str, ...] = ()
    """more mpc_td3.py options key=value for the runs (e.g. theta_trust_region=0.01)"""
    from_run: str | None = None
    """a run folder whose kept checkpoints (checkpoint_<step>.cleanrl_model, from an earlier run of
    this script) are checked instead of training anew (one task)"""
    out: str = "benchmarks/results/policy_gradient_check.csv"
    """CSV output (and the PNG beside it)"""


def train_with_checkpoints(task: str, args: Args, workdir: str) -> list[tuple[int, str]]:
    """(step, checkpoint path) of one run with the task's defaults, kept at each checkpoint step."""
    import ast
    options = {key: ast.literal_eval(value) for key, value in (kv.split("=", 1) for kv in args.extra)}
    run_args = mpc_td3.with_task_defaults(mpc_td3.Args(env=task, seed=args.seed, theta_lr=args.theta_lr, **options))
    steps = sorted({int(round(f * run_args.total_timesteps)) for f in args.checkpoints})
    kept, run_dir, cwd = [], None, os.getcwd()
    os.chdir(workdir)
    try:
        for step in steps:
            if run_dir is None:
                result = mpc_td3.main(run_args, stop_after=step)
                run_dir = result.outputs["run folder (TensorBoard events)"]
            else:
                mpc_td3.main(mpc_td3.Args(resume=run_dir), stop_after=step)
            path = os.path.join(workdir, run_dir, f"checkpoint_{step}.cleanrl_model")
            shutil.copy(os.path.join(workdir, run_dir, "checkpoint.cleanrl_model"), path)
            kept.append((step, path))
    finally:
        os.chdir(cwd)
    return kept


def episodes(actor, env, seeds, gamma: float, reward_scale: float):
    """Deterministic episodes at the actor's θ: (mean return, [(obs, discounted return-to-go) per
    step of each episode's first half])."""
    mpc, returns, samples = actor.layer.mpc, [], []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        warm, done, observed, rewards = None, False, [], []
        while not done:
            with torch.no_grad():
                action = actor(torch.as_tensor(obs[None]), warm_starts=[warm]).double().numpy()[0]
            warm = mpc.shift(actor.layer.last_solutions[0])
            observed.append(obs)
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(reward)
            done = terminated or truncated
        returns.append(sum(rewards))
        to_go = np.zeros(len(rewards))
        running = 0.0
        for t in range(len(rewards) - 1, -1, -1):
            running = reward_scale * rewards[t] + gamma * running
            to_go[t] = running
        samples += [(observed[t], to_go[t]) for t in range(len(rewards) // 2)]
    return float(np.mean(returns)), samples


def _evaluate_at(raw: np.ndarray) -> float:
    actor, env, run_args = _ACTOR["actor"], _ACTOR["env"], _ACTOR["args"]
    actor.theta_raw.data.copy_(torch.as_tensor(raw))
    return episodes(actor, env, range(FD_SEED, FD_SEED + EVAL_EPISODES), run_args.gamma, run_args.reward_scale)[0]


def cos(a, b) -> float:
    """Cosine of the angle between two vectors (0 if one is 0)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-300))


def load_checkpoint(path: str):
    """(actor, qf1, replay buffer, run args, env, training state) of a kept checkpoint of mpc_td3.py."""
    checkpoint = torch.load(path, weights_only=True)
    run_args = mpc_td3.with_task_defaults(mpc_td3.saved_args(checkpoint, mpc_td3.Args, resume=None, eval_model=None))
    env = mpc_td3.make_env(run_args)
    actor, _ = mpc_td3.build_actor(run_args, env)
    actor.load_state_dict(checkpoint["actor"])
    qf1 = mpc_td3.QNetwork(env)
    qf1.load_state_dict(checkpoint["qf1"])
    state = checkpoint["resume"]
    rb = ReplayBuffer(state["replay_buffer"]["obs"].shape[0], env.observation_space.shape[0],
                      env.action_space.shape[0], actor.layer.mpc)
    rb.load_state_dict(state["replay_buffer"])
    return actor, qf1, rb, run_args, env, state


def fd_gradient(actor, env, run_args) -> tuple[np.ndarray, float]:
    """(∇J in raw θ by central differences, J) of the mean return of EVAL_EPISODES deterministic
    episodes on env seeds FD_SEED, ..., evaluated on PROCESSES forked processes."""
    raw = actor.theta_raw.detach().numpy().copy()
    positive = actor.positive.numpy()
    h = np.where(positive, FD_STEP, np.maximum(FD_STEP * np.abs(raw), FD_STEP_MIN))
    points = [raw] + [raw + sign * h[i] * np.eye(raw.size)[i] for i in range(raw.size) for sign in (1, -1)]
    _ACTOR.update(actor=actor, env=env, args=run_args)
    context = multiprocessing.get_context("fork")
    with concurrent.futures.ProcessPoolExecutor(PROCESSES, mp_context=context) as pool:
        values = list(pool.map(_evaluate_at, points))
    actor.theta_raw.data.copy_(torch.as_tensor(raw))
    return np.array([(values[1 + 2 * i] - values[2 + 2 * i]) / (2 * h[i]) for i in range(raw.size)]), values[0]


def check(task: str, step: int, path: str, theta_lr: float) -> dict:
    actor, qf1, rb, run_args, env, state = load_checkpoint(path)
    rng = np.random.default_rng(step)

    g_dpg = torch.zeros_like(actor.theta_raw)
    for _ in range(BATCHES):
        obs, _, _, _, _, rows = rb.sample(BATCH_SIZE, rng)
        actions = actor(obs, warm_starts=rb.warm_starts("sol", rows))
        value = mpc_td3.masked_mean(qf1(obs, actions).view(-1), actor.last_success)
        g_dpg += torch.autograd.grad(value, actor.theta_raw)[0] / BATCHES
    adam = state["optimizers"]["actor_optimizer"]
    group, moments = adam["param_groups"][0], adam["state"].get(0)
    if moments is None:  # the actor has not moved yet
        d_adam = torch.full_like(actor.theta_raw, np.nan)
    else:
        (beta1, beta2), t = group["betas"], float(moments["step"])
        m_hat, v_hat = moments["exp_avg"] / (1 - beta1 ** t), moments["exp_avg_sq"] / (1 - beta2 ** t)
        d_adam = -m_hat / (v_hat.sqrt() + group["eps"])  # the step / lr (m: the averaged gradients of −Q1)

    g_fd, _ = fd_gradient(actor, env, run_args)

    j0, samples = episodes(actor, env, range(FD_SEED, FD_SEED + EVAL_EPISODES), run_args.gamma, run_args.reward_scale)
    obs = torch.as_tensor(np.stack([o for o, _ in samples]), dtype=torch.float32)
    to_go = np.array([g for _, g in samples])
    with torch.no_grad():
        q = qf1(obs, actor(obs)).view(-1).double().numpy()

    d = d_adam.detach().numpy()
    return {"task": task, "seed": run_args.seed, "step": step, "theta_lr": theta_lr, "eval_return": j0,
            "cos_dpg_fd": cos(g_dpg.detach().numpy(), g_fd), "cos_adam_fd": cos(d, g_fd),
            "norm_g_fd": float(np.linalg.norm(g_fd)), "slope_along_adam": float(g_fd @ d / (np.linalg.norm(d) + 1e-300)),
            "critic_bias": float(np.mean(q - to_go) / np.mean(np.abs(to_go))),
            "critic_corr": float(np.corrcoef(q, to_go)[0, 1])}


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("cos_dpg_fd", "cos(critic's DPG, FD ∇J)"), ("cos_adam_fd", "cos(Adam's step, FD ∇J)"),
              ("eval_return", "J (FD episodes)"), ("critic_bias", "critic bias (Q − G) / |G|"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.4))
    for ax, (key, title) in zip(axes, panels):
        for task in dict.fromkeys(r["task"] for r in rows):
            mine = [r for r in rows if r["task"] == task]
            ax.plot([r["step"] for r in mine], [r[key] for r in mine], "o-", label=task)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("env steps")
        ax.grid(True)
        if key.startswith("cos"):
            ax.set_ylim(-1.05, 1.05)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: Args) -> list[dict]:
    torch.set_num_threads(1)
    out = Path(args.out)
    rows = []
    if out.exists():  # a rerun adds its tasks to those already measured
        import csv
        with out.open() as f:
            rows = [{k: (v if k == "task" else float(v)) for k, v in r.items()} for r in csv.DictReader(f)]
        rows = [r for r in rows if r["task"] not in args.tasks or r["seed"] != args.seed]
    for task in args.tasks:
        workdir = tempfile.mkdtemp(prefix=f"pgcheck_{task}_")
        theta_lr = args.theta_lr or mpc_td3.with_task_defaults(mpc_td3.Args(env=task)).theta_lr
        if args.from_run:
            kept = sorted((int(Path(p).stem.split("_")[1]), str(p)) for p in Path(args.from_run).glob("checkpoint_*.cleanrl_model"))
        else:
            kept = train_with_checkpoints(task, args, workdir)
        for step, path in kept:
            row = check(task, step, path, theta_lr)
            print(" | ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True)
            rows.append(row)
            write_csv(out, COLUMNS, rows, ".6g")
        shutil.rmtree(workdir, ignore_errors=True)
    plot(rows, str(out.with_suffix(".png")))
    print(f"wrote {out} and {out.with_suffix('.png')}")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
