"""Which part of MPC-SAC's actor loss moves θ the right way? Its θ gradient split into the critic's
part and the entropy's part, each against finite differences of the evaluation return.

A run of `mpc_sac.py --env <task>` (`--actor mpc`, the task's defaults) is trained to `--step`
(default: actor_starts, where θ has not moved yet and the critics have trained for
actor_starts − learning_starts steps). At its checkpoint, over BATCHES replay batches of
BATCH_SIZE rows, the actor loss of SAC as written, α·log π(a|s) − min Q(s, a), a = bias +
scale·tanh(atanh((u0(s; θ) − bias)/scale) + σ·ε), is differentiated in raw θ part by part:

- g_critic = ∇θ −min Q(s, a) (the critic's part; the same ε);
- g_entropy = ∇θ α·log π(a|s), where log π depends on θ through the mean of z (the tanh
  correction log(1 − tanh²z)); mpc_sac.py's default `--entropy noise` (the entropy of z's
  Gaussian) has no such part;
- g_fd = ∇ J(θ) by central differences of the mean return of deterministic episodes (the
  function of benchmarks/policy_gradient_check.py: env seeds 20000+, not the runs' evaluation
  seeds).

Each part is printed with its norm and its cosine with g_fd, and the sign agreement per entry
(what Adam follows: it moves every entry by about its learning rate in the sign of its averaged
gradient). Also the fraction of the batch states whose u0 is within 1 % of an action bound.
Writes benchmarks/results/sac_gradient_split.csv (one row per task, seed, step and the run's
--entropy; a rerun replaces its own rows).

    python benchmarks/sac_gradient_split.py --tasks hvac linear_system chain_mass cartpole cstr  # ~1-3 min per task
    python benchmarks/sac_gradient_split.py --tasks hvac --entropy noise --step 2000      # later, mpc_sac's default
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import csv
import dataclasses
import shutil
import sys
import tempfile
from typing import Literal
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import write_csv  # noqa: E402
from benchmarks.policy_gradient_check import cos, fd_gradient  # noqa: E402
import mpc_sac  # noqa: E402
from rl_common import load_checkpoint, saved_args, with_task_defaults  # noqa: E402
from training_support import ReplayBuffer  # noqa: E402

COLUMNS = ("task", "seed", "step", "run_entropy", "alpha", "eval_return", "frac_u0_at_bound", "norm_g_fd", "norm_g_critic",
           "norm_g_entropy", "cos_total_fd", "cos_critic_fd", "cos_entropy_fd", "signs_total_fd", "signs_critic_fd")
BATCHES, BATCH_SIZE = 8, 64  # replay batches averaged into each part
AT_BOUND = 0.99  # |u0 − bias| / scale above this: "on a bound"


@dataclasses.dataclass
class Args:
    tasks: tuple[str, ...] = ("hvac", "linear_system", "chain_mass")
    """tasks to measure"""
    seed: int = 1
    """seed of the training run"""
    step: int | None = None
    """env step of the checkpoint (None: the script's actor_starts)"""
    entropy: Literal["noise", "squashed"] = "squashed"
    """mpc_sac.py's --entropy of the run until --step (matters only after actor_starts; "squashed": SAC as written)"""
    out: str = "benchmarks/results/sac_gradient_split.csv"
    """the CSV (rows of other tasks and seeds in it are kept)"""


def train_to(task: str, args: Args, workdir: str) -> tuple[str, int]:
    """(run folder, step) of a run of mpc_sac.py stopped at args.step."""
    run_args = mpc_sac.Args(env=task, seed=args.seed, entropy=args.entropy,
                            exp_name="gradient_split")
    step = args.step or run_args.actor_starts
    cwd = os.getcwd()
    os.chdir(workdir)
    try:
        result = mpc_sac.main(run_args, stop_after=step)
    finally:
        os.chdir(cwd)
    return os.path.join(workdir, "runs", result.run_name), step


def split(task: str, run_dir: str, step: int, run_entropy: str) -> dict:
    checkpoint = load_checkpoint(run_dir, mpc_sac.SCRIPT, mpc_sac.Args)
    run_args = with_task_defaults(saved_args(checkpoint, mpc_sac.Args, resume=None, eval_model=None))
    env = mpc_sac.make_env(run_args)
    actor, _ = mpc_sac.build_actor(run_args, env)
    actor.load_state_dict(checkpoint["actor"])
    actor.entropy = "squashed"  # SAC as written: log π of the squashed action, through the mean on θ
    qf1, qf2 = mpc_sac.SoftQNetwork(env), mpc_sac.SoftQNetwork(env)
    qf1.load_state_dict(checkpoint["qf1"])
    qf2.load_state_dict(checkpoint["qf2"])
    state = checkpoint["resume"]
    rb = ReplayBuffer(state["replay_buffer"]["obs"].shape[0], env.observation_space.shape[0],
                      env.action_space.shape[0], actor.layer.mpc)
    rb.load_state_dict(state["replay_buffer"])
    alpha = float(state["log_alpha"].exp())

    rng = np.random.default_rng(step)
    torch.manual_seed(step)
    g_critic, g_entropy, at_bound = torch.zeros_like(actor.theta_raw), torch.zeros_like(actor.theta_raw), []
    for _ in range(BATCHES):
        obs, _, _, _, _, rows = rb.sample(BATCH_SIZE, rng)
        u0 = actor.solve(obs, actor.theta(), rb.warm_starts("sol", rows)).to(actor.log_std_raw.dtype)
        at_bound.append(float((((u0 - actor.box.action_bias) / actor.box.action_scale).abs() > AT_BOUND).double().mean()))
        pi, log_pi = actor.get_action(obs, u0=u0)
        min_q = torch.min(qf1(obs, pi), qf2(obs, pi)).view(-1)
        success = actor.last_success
        g_critic += torch.autograd.grad(mpc_sac.masked_mean(-min_q, success), actor.theta_raw, retain_graph=True)[0] / BATCHES
        g_entropy += torch.autograd.grad(mpc_sac.masked_mean(alpha * log_pi, success), actor.theta_raw)[0] / BATCHES
    g_fd, j = fd_gradient(actor, env, run_args)

    # the loss's gradients point downhill: the step is along −g, compared with the ascent direction g_fd
    step_critic, step_entropy = -g_critic.numpy(), -g_entropy.numpy()
    step_total = step_critic + step_entropy
    moving = np.abs(g_fd) > 0
    signs = lambda d: float(np.mean(np.sign(d[moving]) == np.sign(g_fd[moving])))  # noqa: E731
    return {"task": task, "seed": run_args.seed, "step": step, "run_entropy": run_entropy, "alpha": alpha, "eval_return": j,
            "frac_u0_at_bound": float(np.mean(at_bound)), "norm_g_fd": float(np.linalg.norm(g_fd)),
            "norm_g_critic": float(np.linalg.norm(step_critic)), "norm_g_entropy": float(np.linalg.norm(step_entropy)),
            "cos_total_fd": cos(step_total, g_fd), "cos_critic_fd": cos(step_critic, g_fd),
            "cos_entropy_fd": cos(step_entropy, g_fd), "signs_total_fd": signs(step_total),
            "signs_critic_fd": signs(step_critic)}


def main(args: Args) -> list[dict]:
    torch.set_num_threads(1)
    out = Path(args.out)
    rows = []
    if out.exists():
        with out.open() as f:
            rows = [{k: (v if k in ("task", "run_entropy") else float(v)) for k, v in r.items()} for r in csv.DictReader(f)]
    for task in args.tasks:
        workdir = tempfile.mkdtemp(prefix=f"sac_split_{task}_")
        run_dir, step = train_to(task, args, workdir)
        row = split(task, run_dir, step, args.entropy)
        rows = [r for r in rows if (r["task"], int(r["seed"]), int(r["step"]), r["run_entropy"]) != (task, args.seed, step, args.entropy)]
        print(" | ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True)
        rows.append(row)
        write_csv(out, COLUMNS, rows, ".6g")
        shutil.rmtree(workdir, ignore_errors=True)
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
