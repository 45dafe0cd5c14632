"""hvac, `mpc_sac.py --actor mpc-param`: the learned θ(s) against the hour of the day.

For each saved model (a final checkpoint of `python mpc_sac.py --env hvac --actor mpc-param`),
the deterministic policy (the MPC at the θ of the distribution's mean, θ(tanh μ(s))) plays
--episodes evaluation episodes (env seeds 10000, ...: those of the runs' own evaluation); at every
step the θ it solves at is recorded with the hour of the day (the observation's entry 3 is
hour/24). Per θ entry and model: the mean over the episodes' days of θ / θ0 in each HOUR_BIN_H-hour
bin. Writes benchmarks/results/hvac_param_theta.csv (model, seed, hour, name, theta, theta0) and
.png (one panel per θ entry, one line per model; the comfort band's day hours shaded).

    python benchmarks/hvac_param_theta.py --models 'runs/learning_curves/hvac__MPC-SAC_param__*/runs/*/checkpoint.cleanrl_model'
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import dataclasses
import glob
import sys
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import write_csv  # noqa: E402
import mpc_sac  # noqa: E402
from envs import hvac  # noqa: E402
from rl_common import load_model, saved_args, with_task_defaults  # noqa: E402

EVAL_SEED = 10_000
HOUR_BIN_H = 1.0  # width of the hour-of-day bins [h]
COLUMNS = ("model", "seed", "hour", "name", "theta", "theta0")


@dataclasses.dataclass
class Args:
    models: tuple[str, ...] = ()
    """saved models of mpc_sac.py --actor mpc-param on hvac (glob patterns)"""
    episodes: int = 5
    """evaluation episodes per model"""
    out: str = "benchmarks/results/hvac_param_theta.csv"
    """the CSV (the PNG beside it)"""


def theta_along_episodes(path: str, episodes: int) -> tuple[int, list[str], np.ndarray, np.ndarray, np.ndarray]:
    """(seed of the run, θ names, θ0 (n_θ,), hours (T,), θ (T, n_θ)) of the model's deterministic
    policy over `episodes` evaluation episodes."""
    checkpoint = load_model(path, mpc_sac.SCRIPT, mpc_sac.Args)
    args = with_task_defaults(saved_args(checkpoint, mpc_sac.Args, eval_model=None, resume=None))
    if args.env != "hvac" or args.actor != "mpc-param":
        raise SystemExit(f"error: {path}: a model of --env {args.env} --actor {args.actor}, not hvac mpc-param")
    env = mpc_sac.make_env(args)
    actor, _ = mpc_sac.build_actor(args, env)
    actor.load_state_dict(checkpoint["actor"])
    mpc = actor.layer.mpc
    hours, thetas = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + episode)
        warm, done = None, False
        while not done:
            obs_t = torch.as_tensor(obs[None], dtype=torch.float32)
            with torch.no_grad():
                theta = actor.to_theta(torch.tanh(actor.mean(obs_t)))
                action = actor(obs_t, warm_starts=[warm]).double().numpy()[0]
            warm = mpc.shift(actor.layer.last_solutions[0])
            hours.append(24.0 * obs[3])
            thetas.append(theta[0].numpy())
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    return args.seed, list(mpc.theta_names), np.asarray(mpc.theta, float), np.array(hours), np.array(thetas)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["name"] for r in rows))
    models = list(dict.fromkeys(r["model"] for r in rows))
    cols = 4
    fig, axes = plt.subplots(int(np.ceil(len(names) / cols)), cols, figsize=(3.4 * cols, 2.6 * np.ceil(len(names) / cols)),
                             sharex=True, squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        for model in models:
            mine = [r for r in rows if r["name"] == name and r["model"] == model]
            ax.plot([r["hour"] for r in mine], [r["theta"] / r["theta0"] if r["theta0"] else r["theta"] for r in mine],
                    label=f"seed {mine[0]['seed']}")
        ax.axvspan(hvac.DAY_START_H, hvac.DAY_END_H, color="0.9", zorder=0)
        ax.set_title(f"{name}" + (" / θ0" if mine[0]["theta0"] else ""), fontsize=9)
        ax.grid(True)
    for ax in axes[-1]:
        ax.set_xlabel("hour of the day")
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("hvac, mpc_sac.py --actor mpc-param: θ(s) of the final model vs hour (day comfort band shaded)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: Args) -> list[dict]:
    torch.set_num_threads(1)
    paths = sorted(p for pattern in args.models for p in glob.glob(pattern))
    if not paths:
        raise SystemExit("error: --models: no saved model matches")
    rows = []
    edges = np.arange(0.0, 24.0 + HOUR_BIN_H, HOUR_BIN_H)
    for path in paths:
        seed, names, theta0, hours, thetas = theta_along_episodes(path, args.episodes)
        bins = np.digitize(hours % 24, edges) - 1
        for b in np.unique(bins):
            for i, name in enumerate(names):
                rows.append({"model": path, "seed": seed, "hour": float(edges[b] + HOUR_BIN_H / 2), "name": name,
                             "theta": float(thetas[bins == b, i].mean()), "theta0": float(theta0[i])})
        spread = (thetas.max(0) - thetas.min(0)) / np.where(theta0 != 0, np.abs(theta0), 1.0)
        print(f"{path}: seed {seed}; max − min over the episodes (relative to |θ0|, absolute where θ0 = 0): "
              + ", ".join(f"{n} {s:.3g}" for n, s in zip(names, spread)), flush=True)
    out = write_csv(args.out, COLUMNS, rows, ".6g")
    plot(rows, out.with_suffix(".png"))
    print(f"wrote {out} and {out.with_suffix('.png')}")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
