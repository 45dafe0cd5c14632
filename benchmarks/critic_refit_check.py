"""Why does the critic's policy gradient turn against the return? Critics refitted at a fixed θ.

`benchmarks/policy_gradient_check.py` measured that the critic's deterministic policy gradient
(DPG) points up the true gradient ∇J for the first few hundred actor updates and then against it.
Three causes would look the same there, and this script tells them apart. At kept checkpoints of
one training run (θ, critics, replay buffer), with θ held fixed:

- cos_ckpt: the DPG of the run's own critic (as the actor used it);
- cos_continue_short, cos_continue: the run's own twin critics (weights, input standardization,
  targets) trained on, θ fixed, for CONTINUE_SHORT and REFIT_STEPS more updates at the run's batch
  size: right after a few hundred updates means the critic only lagged behind the moving θ;
- cos_refit_all: the DPG of fresh twin critics trained to convergence (REFIT_STEPS TD3 critic
  updates, targets from π_θ at s', θ fixed) on the whole replay buffer: if it is right where
  cos_ckpt is wrong, the run's critic lagged behind θ (tracking);
- cos_refit_recent: the same on the RECENT_ROWS newest transitions only: right where refit_all is
  wrong means that the old transitions, from policies before the turn, bend the action gradient
  (stale data);
- cos_refit_fresh: the same on FRESH_EPISODES new episodes collected at θ with the run's
  exploration noise: data of the current policy only;

each against ∇J by central differences of the mean return of deterministic episodes on env seeds
FD_SEED, ... (policy_gradient_check.fd_gradient). Every DPG is averaged over the same states (the
RECENT_ROWS newest states of the buffer). If none of the refits is right, the critic class does not
identify ∂Q/∂a from this data at all (exploration, features). Writes a CSV and prints each row.

    python benchmarks/critic_refit_check.py --task linear_system --extra theta_lr_decay=False  # ~10 min
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import write_csv  # noqa: E402
from benchmarks.policy_gradient_check import Args as CheckArgs, cos, fd_gradient, load_checkpoint, train_with_checkpoints  # noqa: E402
import mpc_td3  # noqa: E402

COLUMNS = ("task", "seed", "step", "eval_return", "norm_g_fd", "cos_ckpt", "cos_continue_short", "cos_continue",
           "cos_refit_all", "cos_refit_recent", "cos_refit_fresh", "refit_loss_all", "refit_loss_recent", "refit_loss_fresh")
REFIT_STEPS = 4000  # TD3 critic updates of a refit (the run makes one per env step: 1500-3000 before a checkpoint)
REFIT_BATCH = 128
CONTINUE_SHORT = 500  # updates of the short continuation (the run makes 250 actor updates per 500 env steps)
RECENT_ROWS = 500  # newest buffer transitions (5 episodes of linear_system); the DPGs' states
FRESH_EPISODES = 5
CHUNK = 256  # batch solves of π_θ over the buffer


@dataclasses.dataclass
class Args:
    task: str = "linear_system"
    seed: int = 1
    checkpoints: tuple[float, ...] = (0.67, 0.83, 1.0)
    """steps of the kept checkpoints, as fractions of the budget"""
    extra: tuple[str, ...] = ()
    """more mpc_td3.py options key=value for the run (e.g. theta_lr_decay=False: the run that turns)"""
    from_dir: str | None = None
    """check the checkpoints kept in this folder by an earlier run of this script instead of training anew"""
    out: str = "benchmarks/results/critic_refit_check.csv"


def policy_actions(actor, obs: np.ndarray, warm_starts=None) -> torch.Tensor:
    """π_θ(obs) (B, nu) in chunks, without gradients."""
    out = []
    with torch.no_grad():
        for lo in range(0, len(obs), CHUNK):
            warm = None if warm_starts is None else warm_starts[lo: lo + CHUNK]
            out.append(actor(torch.as_tensor(obs[lo: lo + CHUNK], dtype=torch.float32), warm_starts=warm))
    return torch.cat(out)


def dpg(actor, qf, obs: np.ndarray) -> np.ndarray:
    """∇θ_raw mean Q(s, π_θ(s)) over obs (the actor's gradient, before its minus sign)."""
    g = torch.zeros_like(actor.theta_raw)
    for lo in range(0, len(obs), CHUNK):
        o = torch.as_tensor(obs[lo: lo + CHUNK], dtype=torch.float32)
        value = qf(o, actor(o)).view(-1).sum() / len(obs)
        g += torch.autograd.grad(value, actor.theta_raw)[0]
    return g.detach().numpy()


def refit_critic(env, run_args, data: dict, rng: np.random.Generator, start: dict | None = None,
                 steps: int = REFIT_STEPS, batch: int = REFIT_BATCH):
    """Twin critics trained by TD3's critic update on `data` (obs, actions, rewards, next_obs, dones,
    next_actions = π_θ(s')), θ fixed: from scratch (input standardization from `data`), or from the
    state dicts `start` (qf1, qf2, qf1_target, qf2_target of a checkpoint). Returns (qf1, mean loss
    of the last 10 % of the updates)."""
    torch.manual_seed(int(rng.integers(1 << 31)))
    qf1, qf2 = mpc_td3.QNetwork(env), mpc_td3.QNetwork(env)
    qf1_t, qf2_t = mpc_td3.QNetwork(env), mpc_td3.QNetwork(env)
    if start is None:
        inputs = np.concatenate([data["obs"], data["actions"]], axis=1)
        for qf in (qf1, qf2, qf1_t, qf2_t):
            qf.input_mean.copy_(torch.as_tensor(inputs.mean(axis=0)))
            qf.input_std.copy_(torch.as_tensor(inputs.std(axis=0)).clamp(min=mpc_td3.INPUT_STD_MIN))
        qf1_t.load_state_dict(qf1.state_dict())
        qf2_t.load_state_dict(qf2.state_dict())
    else:
        for net, name in ((qf1, "qf1"), (qf2, "qf2"), (qf1_t, "qf1_target"), (qf2_t, "qf2_target")):
            net.load_state_dict(start[name])
    opt = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=run_args.learning_rate)
    t = {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in data.items()}
    scale = torch.as_tensor((env.action_space.high - env.action_space.low) / 2.0, dtype=torch.float32)
    low, high = (torch.as_tensor(b, dtype=torch.float32) for b in (env.action_space.low, env.action_space.high))
    losses = []
    for step in range(steps):
        idx = rng.integers(0, len(data["obs"]), size=batch)
        with torch.no_grad():
            noise = (torch.randn(batch, scale.numel()) * run_args.target_policy_noise).clamp(
                -run_args.noise_clip, run_args.noise_clip) * scale
            a_next = (t["next_actions"][idx] + noise).clamp(low, high)
            q_next = torch.min(qf1_t(t["next_obs"][idx], a_next), qf2_t(t["next_obs"][idx], a_next)).view(-1)
            target = t["rewards"][idx] + (1 - t["dones"][idx]) * run_args.gamma * q_next
        loss = ((qf1(t["obs"][idx], t["actions"][idx]).view(-1) - target) ** 2).mean() + \
               ((qf2(t["obs"][idx], t["actions"][idx]).view(-1) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % run_args.policy_frequency == 0:
            for net, net_t in ((qf1, qf1_t), (qf2, qf2_t)):
                for p, p_t in zip(net.parameters(), net_t.parameters()):
                    p_t.data.copy_(run_args.tau * p.data + (1 - run_args.tau) * p_t.data)
        losses.append(loss.item() / 2)
    return qf1, float(np.mean(losses[-max(steps // 10, 1):]))


def fresh_data(actor, env, run_args, rng: np.random.Generator) -> dict:
    """FRESH_EPISODES training-like episodes at θ (exploration noise as in the run)."""
    mpc, scale = actor.layer.mpc, (env.action_space.high - env.action_space.low) / 2.0
    rows = {k: [] for k in ("obs", "actions", "rewards", "next_obs", "dones")}
    for e in range(FRESH_EPISODES):
        obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
        warm, done = None, False
        while not done:
            with torch.no_grad():
                action = actor(torch.as_tensor(obs[None]), warm_starts=[warm]).double().numpy()[0]
            warm = mpc.shift(actor.layer.last_solutions[0])
            action = np.clip(action + rng.normal(0.0, scale * run_args.exploration_noise), env.action_space.low,
                             env.action_space.high)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            for k, v in zip(rows, (obs, action, run_args.reward_scale * reward, next_obs, float(terminated))):
                rows[k].append(v)
            obs, done = next_obs, terminated or truncated
    return {k: np.asarray(v) for k, v in rows.items()}


def check(task: str, step: int, path: str) -> dict:
    actor, qf1, rb, run_args, env, state = load_checkpoint(path)
    rng = np.random.default_rng(step)
    n = rb.buffer_size if rb.full else rb.pos
    order = (rb.pos - 1 - np.arange(n)) % rb.buffer_size  # newest first
    recent = order[:RECENT_ROWS]
    states = rb.obs[recent]

    g_fd, j0 = fd_gradient(actor, env, run_args)

    rows = np.sort(order)
    next_actions = policy_actions(actor, rb.next_obs[rows], rb.warm_starts("next_sol", rows)).numpy()
    buffer = {"obs": rb.obs[rows], "actions": rb.actions[rows], "rewards": rb.rewards[rows],
              "next_obs": rb.next_obs[rows], "dones": rb.dones[rows], "next_actions": next_actions}
    newest = np.isin(rows, recent)
    recent_data = {k: v[newest] for k, v in buffer.items()}
    fresh = fresh_data(actor, env, run_args, rng)
    fresh["next_actions"] = policy_actions(actor, fresh["next_obs"]).numpy()

    result = {"task": task, "seed": run_args.seed, "step": step, "eval_return": j0, "norm_g_fd": float(np.linalg.norm(g_fd)),
              "cos_ckpt": cos(dpg(actor, qf1, states), g_fd)}
    networks = state["networks"]
    for name, steps in (("continue_short", CONTINUE_SHORT), ("continue", REFIT_STEPS)):
        qf, _ = refit_critic(env, run_args, buffer, rng, start=networks, steps=steps, batch=run_args.batch_size)
        result[f"cos_{name}"] = cos(dpg(actor, qf, states), g_fd)
    for name, data in (("all", buffer), ("recent", recent_data), ("fresh", fresh)):
        qf, loss = refit_critic(env, run_args, data, rng)
        result[f"cos_refit_{name}"] = cos(dpg(actor, qf, states), g_fd)
        result[f"refit_loss_{name}"] = loss
    return result


def main(args: Args) -> list[dict]:
    torch.set_num_threads(1)
    if args.from_dir is not None:
        workdir = args.from_dir
        kept = sorted((int(p.stem.split("_")[1]), str(p)) for p in Path(workdir).glob("runs/*/checkpoint_*.cleanrl_model"))
    else:
        workdir = tempfile.mkdtemp(prefix=f"critic_refit_{args.task}_")
        kept = train_with_checkpoints(args.task, CheckArgs(seed=args.seed, checkpoints=args.checkpoints,
                                                           extra=args.extra), workdir)
    rows = []
    for step, path in kept:
        row = check(args.task, step, path)
        print(" | ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True)
        rows.append(row)
        write_csv(args.out, COLUMNS, rows, ".6g")
    print(f"wrote {args.out} (checkpoints kept in {workdir})")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
