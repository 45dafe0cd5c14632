"""TD3 (Fujimoto et al. 2018) with a parametric MPC as the actor and MLP critics.

CleanRL's td3_continuous_action.py, with the actor π_θ(s) = u0*(s; θ) of an MPC
(mpc_core.MPCLayer): θ is the actor's parameter and the actor loss −Q1(s, π_θ(s)) is
backpropagated through the MPC by its policy sensitivity (one adjoint solve per sample).
The target actor is the same MPC at the Polyak average θ' of θ. `--actor mlp` runs the same
algorithm with CleanRL's MLP actor as a baseline.

    python mpc_td3.py --env chain_mass
    python mpc_td3.py --env linear_system --actor mlp
    python mpc_td3.py --eval-model runs/<run>/mpc_td3.cleanrl_model
    python mpc_td3.py --resume runs/<run>     # continue an interrupted run (Ctrl-C, SIGTERM)

Results table (3 seeds, same budget; the untrained MPC is the evaluation at step 0, or
`--total-timesteps 0`; every run evaluates on the same episodes, env seeds eval_seed + i):

    for env in chain_mass linear_system hvac cartpole; do for seed in 1 2 3; do
        python mpc_td3.py --env $env --seed $seed
        python mpc_ddpg.py --env $env --seed $seed
        python mpc_td3.py --env $env --seed $seed --actor mlp
    done; done
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import random
import sys
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, fields, replace
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

import envs
from checkpointing import (load_saved, pack_solutions, release_signals, rng_states, set_rng_states, stop_on_signals,
                           unpack_solutions)
from mpc_core import DEFAULT_TIME_LIMIT, MPCLayer
from training_support import PhaseProgress, ReplayBuffer, any_multiple, make_training_envs, training_phases

LOG_EVERY = 100  # env steps between TensorBoard scalars
INPUT_STD_MIN = 1e-3  # floor of the critics' input standardization (obs and action units)
SCRIPT = os.path.basename(__file__)[: -len(".py")]  # saved in each model; --eval-model accepts only this script's
TaskName = Literal[tuple(envs.TASKS)]  # any registered task (envs/__init__.py)


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    save_model: bool = False
    """whether to save θ (by name) and the network weights into `runs/{run_name}`"""
    eval_model: str | None = None
    """path of a saved model: evaluate it (deterministic episodes) instead of training; a run writes
    runs/<run>/checkpoint.cleanrl_model (its final θ) and best_model.cleanrl_model (its best evaluated θ)"""
    resume: str | None = None
    """folder of an interrupted run (runs/<run>): continue it from its checkpoint to its
    total_timesteps with its saved arguments (the other options are ignored)"""

    # Environment and MPC
    env: TaskName = "chain_mass"
    """the task (envs/); the options left at None take the task's defaults, envs/<task>.py RL_DEFAULTS"""
    env_kwargs: tuple[str, ...] = ()
    """task options key=value, given to the task's env and/or make_mpc, whichever takes them (e.g. n_mass=5 on chain_mass)"""
    num_envs: int = 1
    """training envs K, stepped together (gymnasium's vector API, next-step autoreset); their K
    action solves are one batch call (MPCLayer; in parallel with --workers > 1). total_timesteps
    and the other step counts (learning_starts, actor_starts, eval_frequency) count env
    transitions summed over the envs, and the training makes one update (critics; the actor every
    policy_frequency-th) per env transition, so K per vector step: the same updates per
    transition as K = 1, so that K = 2 learns as K = 1 does from the same number of transitions
    (CleanRL's one update per vector step would halve the updates). K > 1 saves time in
    collecting only (batched solves, --async-envs); once the MPC actor learns, the updates cost
    the same per transition. The step after an episode's end resets that env (its
    (obs, next_obs) is no transition: nothing is stored or counted). Evaluations and
    checkpoints come after the vector step that reaches their step count: with K > 1 their step
    may exceed a multiple of eval_frequency by up to K - 1"""
    async_envs: bool = False
    """step the K training envs in parallel processes (gymnasium's AsyncVectorEnv) instead of in turn (SyncVectorEnv)"""
    horizon: int | None = None
    """MPC horizon N (None: the task's RL_DEFAULTS.horizon)"""
    learn: tuple[str, ...] | None = None
    """learnable θ groups passed to envs.make_mpc (None: the task's RL_DEFAULTS.learn)"""
    solver: Literal["auto", "ipopt", "fatrop", "sqp_hpipm", "sqp_hpipm_direct"] | None = None
    """NLP solver of the MPC (None: the task's RL_DEFAULTS.solver, else its make_mpc's; "auto": mpc_core.choose_solver)"""
    mpc_tol: float = 1e-6
    """NLP tolerance of the MPC"""
    mpc_max_iter: int = 100
    """NLP iteration limit of the MPC"""
    mpc_time_limit: float = DEFAULT_TIME_LIMIT
    """wall-time limit of each MPC solver call [s]; a solve that reaches it fails (logged as mpc/timeouts)"""
    workers: int | None = None
    """parallel workers of the MPC batch solves (MPCLayer workers, threads or worker processes as
    mpc_core.choose_backend picks per batch; None: one per CPU this process may use)"""
    actor: Literal["mpc", "mlp"] = "mpc"
    """the actor: the MPC (θ learned) or CleanRL's MLP (baseline)"""
    theta_transform: Literal["exp", "square"] = "exp"
    """keeps the positive θ entries positive: θ = exp(raw) or θ = raw²"""
    theta_bounds: tuple[str, ...] | None = None
    """box bounds 'name=lo,hi' per θ group or entry, e.g. l=0.02,0.06 k_0_2=0.5,2 (None: the task's RL_DEFAULTS.theta_bounds)"""

    # Algorithm specific arguments
    total_timesteps: int | None = None
    """total timesteps of the experiments (None: the task's RL_DEFAULTS.total_timesteps)"""
    learning_rate: float = 1e-3
    """the learning rate of the critics' optimizer (and of the MLP actor)"""
    theta_lr: float | None = None
    """the learning rate of the MPC actor's raw θ (None: the task's RL_DEFAULTS.theta_lr)"""
    theta_lr_decay: bool | None = None
    """decay the MPC actor's learning rate linearly from --theta-lr at actor_starts to 0 at total_timesteps
    (None: the task's RL_DEFAULTS.theta_lr_decay). The critic's policy gradient turns against the
    evaluation return after the first few hundred actor updates (benchmarks/policy_gradient_check.py);
    measured on linear_system, seeds 1-3: final evaluation -8.7, -9.0, -8.0 with it, -21.6, -15.0, -13.1 without"""
    buffer_size: int | None = None
    """the replay memory buffer size (None: the task's RL_DEFAULTS.buffer_size, 1e6 except linear_system's 400)"""
    gamma: float | None = None
    """the discount factor gamma per env step (None: the task's RL_DEFAULTS.gamma)"""
    tau: float = 0.005
    """target smoothing coefficient"""
    batch_size: int = 32
    """the batch size of sample from the replay memory"""
    exploration_noise: float = 0.1
    """the scale of exploration noise (fraction of the action range's half width)"""
    learning_starts: int = 300
    """timestep to start learning (before: MPC actor with noise, or random actions for the MLP)"""
    actor_starts: int = 1500
    """timestep to start the MPC actor's updates (the MLP actor starts at learning_starts, as in
    CleanRL; the critics and their targets learn from learning_starts in both cases). Until then
    θ stays at θ0, so that the gradient of a young critic does not pull the (already good) MPC
    away. Measured (mpc_td3.py --env chain_mass, seeds 1, 2; untrained MPC -0.246): with
    actor_starts = learning_starts the evaluation return drops to -0.308, -0.373 after 1000
    steps and is back at the untrained level only after 2000-3000 steps; with 1500 no
    evaluation is below the untrained MPC, and the final returns are the same or better
    (-0.1886 vs -0.1880, -0.1900 vs -0.1931)"""
    policy_frequency: int = 2
    """the frequency of training policy (delayed)"""
    target_policy_noise: float = 0.2
    """the scale of the target policy smoothing noise"""
    noise_clip: float = 0.5
    """noise clip parameter of the Target Policy Smoothing Regularization"""
    reward_scale: float = 1.0
    """rewards are multiplied by this before they are stored"""

    # Evaluation
    eval_frequency: int = 500
    """deterministic evaluation every this many timesteps (and at the start and the end); the
    evaluation has its own env and draws no random numbers, so it does not change the training"""
    eval_episodes: int = 5
    """episodes per evaluation"""
    eval_seed: int = 10_000
    """evaluation episodes use env seeds eval_seed, eval_seed + 1, ... (the same for every run)"""


def with_task_defaults(args: Args) -> Args:
    """args with each option left at None set to the task's default (envs.rl_defaults)."""
    task = envs.rl_defaults(args.env)
    defaults = {"horizon": task.horizon, "learn": task.learn, "solver": task.solver, "theta_bounds": task.theta_bounds,
                "total_timesteps": task.total_timesteps, "theta_lr": task.theta_lr, "gamma": task.gamma,
                "theta_lr_decay": task.theta_lr_decay, "buffer_size": task.buffer_size}
    return replace(args, **{key: value for key, value in defaults.items() if getattr(args, key) is None})


def make_env(args: Args):
    env_kwargs, _ = envs.parse_options(args.env, args.env_kwargs)
    return envs.make_env(args.env, **env_kwargs)


def make_mpc(args: Args):
    _, mpc_kwargs = envs.parse_options(args.env, args.env_kwargs)
    if args.solver is not None:
        mpc_kwargs["solver"] = args.solver
    return envs.make_mpc(args.env, N=args.horizon, learn=args.learn,
                         tol=args.mpc_tol, max_iter=args.mpc_max_iter,
                         time_limit=args.mpc_time_limit, **mpc_kwargs)


# ALGO LOGIC: initialize agent here:
class QNetwork(nn.Module):
    """CleanRL's critic; (s, a) are standardized with statistics fixed at learning_starts."""

    def __init__(self, env):
        super().__init__()
        n_inputs = np.prod(env.observation_space.shape) + np.prod(env.action_space.shape)
        self.fc1 = nn.Linear(n_inputs, 256)
        self.fc2 = nn.Linear(256, 256)
        self.fc3 = nn.Linear(256, 1)
        self.register_buffer("input_mean", torch.zeros(n_inputs))
        self.register_buffer("input_std", torch.ones(n_inputs))

    def forward(self, x, a):
        x = (torch.cat([x, a], 1) - self.input_mean) / self.input_std
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        return self.fc3(x)


class Actor(nn.Module):
    """CleanRL's deterministic MLP actor, tanh-scaled to the action bounds."""

    def __init__(self, env):
        super().__init__()
        self.fc1 = nn.Linear(np.prod(env.observation_space.shape), 256)
        self.fc2 = nn.Linear(256, 256)
        self.fc_mu = nn.Linear(256, np.prod(env.action_space.shape))
        self.register_buffer("action_scale", torch.tensor((env.action_space.high - env.action_space.low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((env.action_space.high + env.action_space.low) / 2.0, dtype=torch.float32))
        self.last_success = None

    def forward(self, x, warm_starts=None):
        x = F.relu(self.fc1(x.float()))
        x = F.relu(self.fc2(x))
        x = torch.tanh(self.fc_mu(x))
        self.last_success = torch.ones(x.shape[0], dtype=torch.bool)
        return x * self.action_scale + self.action_bias


class MPCActor(nn.Module):
    """π_θ(s) = u0*(s; θ), θ = transform(theta_raw); the optimizer acts on theta_raw.

    The task's positive groups (RL_DEFAULTS.positive) use θ = exp(raw) or raw², the others θ = raw.
    Box bounds are kept by projecting raw after each optimizer step. The task's mpc_inputs turns
    each observation into the MPC's state and stage parameters. warm_starts: one Solution per row.
    """

    def __init__(self, layer: MPCLayer, task: str, transform: str, bounds: tuple[str, ...]):
        super().__init__()
        mpc = layer.mpc
        self.layer, self.task, self.transform, self.names = layer, task, transform, mpc.theta_names
        sizes = {name: np.size(value) for name, value in mpc.unflatten(mpc.theta).items()}
        group = np.repeat(list(sizes), list(sizes.values()))  # θ group of each entry
        self.register_buffer("positive", torch.tensor(np.isin(group, envs.rl_defaults(task).positive)))
        lb, ub = np.full(mpc.n_theta, -np.inf), np.full(mpc.n_theta, np.inf)
        for bound in bounds:
            name, values = bound.split("=")
            entries = np.flatnonzero((group == name) | (np.array(self.names) == name))
            if entries.size == 0:
                raise ValueError(f"--theta-bounds {bound!r}: no θ entry or group named {name!r} in {self.names}")
            lb[entries], ub[entries] = (float(v) for v in values.split(","))
        theta0 = torch.as_tensor(mpc.theta, dtype=torch.float64)
        self.register_buffer("raw_lb", self._raw(torch.as_tensor(lb)))
        self.register_buffer("raw_ub", self._raw(torch.as_tensor(ub)))
        self.theta_raw = nn.Parameter(torch.clamp(self._raw(theta0), self.raw_lb, self.raw_ub))
        self.last_success = None

    def _raw(self, theta):
        if self.transform == "exp":
            positive_raw = torch.log(theta.clamp(min=0.0))
        else:
            positive_raw = torch.sqrt(theta.clamp(min=0.0))
        return torch.where(self.positive, positive_raw, theta)

    def theta(self):
        raw = self.theta_raw
        return torch.where(self.positive, torch.exp(raw) if self.transform == "exp" else raw**2, raw)

    def project(self):
        with torch.no_grad():
            self.theta_raw.copy_(torch.clamp(self.theta_raw, self.raw_lb, self.raw_ub))

    def mpc_inputs(self, obs):
        """Observations (B, n_obs) -> the MPC's states (B, nx) and stage parameters (B, N + 1, n) or None."""
        inputs = [envs.mpc_inputs(self.task, row, self.layer.mpc.N) for row in obs.double().numpy()]
        p_stage = None if inputs[0][1] is None else np.stack([p for _, p in inputs])
        return torch.as_tensor(np.stack([state for state, _ in inputs])), p_stage

    def forward(self, obs, warm_starts=None, theta=None):
        states, p_stage = self.mpc_inputs(obs)
        actions = self.layer(states, theta=self.theta() if theta is None else theta, warm_starts=warm_starts,
                             p_stage=p_stage)
        self.last_success = torch.tensor([sol.success for sol in self.layer.last_solutions])
        return actions.float()


class TargetMPCActor(nn.Module):
    """The target actor: the same MPC at the Polyak average θ' of the actor's θ."""

    def __init__(self, actor: MPCActor):
        super().__init__()
        self.actor = [actor]  # a list, so that the actor's parameters are not registered here
        self.register_buffer("theta", actor.theta().detach().clone())

    def forward(self, obs, warm_starts=None):
        return self.actor[0](obs, warm_starts=warm_starts, theta=self.theta)

    @property
    def last_success(self):
        return self.actor[0].last_success

    @property
    def last_solutions(self):
        return self.actor[0].layer.last_solutions

    def polyak_update(self, actor: MPCActor, tau: float):
        self.theta.mul_(1.0 - tau).add_(tau * actor.theta().detach())


def masked_mean(values, mask):
    """Mean of values over the samples where mask is True (0 if there is none)."""
    return (values * mask).sum() / mask.sum().clamp(min=1)


def evaluate(actor, env, args: Args):
    """Deterministic episodes (no noise) on env seeds eval_seed + i: mean return and violation."""
    mpc = actor.layer.mpc if isinstance(actor, MPCActor) else None
    returns, violations = [], []
    for i in range(args.eval_episodes):
        obs, _ = env.reset(seed=args.eval_seed + i)
        warm_start, episodic_return, violation, done = None, 0.0, 0.0, False
        while not done:
            with torch.no_grad():
                action = actor(torch.as_tensor(obs[None]), warm_starts=[warm_start]).double().numpy()[0]
            if mpc is not None:
                warm_start = mpc.shift(actor.layer.last_solutions[0])
            obs, reward, termination, truncation, info = env.step(action)
            episodic_return += reward
            violation += info["constraint_violation"]
            done = termination or truncation
        returns.append(episodic_return)
        violations.append(violation)
    return float(np.mean(returns)), float(np.mean(violations))


def theta_by_name(actor):
    return dict(zip(actor.names, actor.theta().detach().numpy().tolist())) if isinstance(actor, MPCActor) else {}


def build_actor(args: Args, env):
    if args.actor == "mlp":
        actor = Actor(env)
        target_actor = Actor(env)
        target_actor.load_state_dict(actor.state_dict())
        return actor, target_actor
    actor = MPCActor(MPCLayer(make_mpc(args), workers=args.workers or len(os.sched_getaffinity(0))), args.env, args.theta_transform, args.theta_bounds)
    return actor, TargetMPCActor(actor)


def write_evaluations(path: str, evaluations: list[tuple[int, float, float]]):
    np.savetxt(path, np.array(evaluations), delimiter=",", header="step,eval_return,eval_violation", comments="")


def plot_learning_curve(path: str, evaluations: list[tuple[int, float, float]], untrained: str):
    """Evaluation return and constraint violation vs env steps; the step-0 evaluation (the untrained
    policy) as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, returns, violations = (np.array(column) for column in zip(*evaluations))
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    for ax, values, label in ((axes[0], returns, "eval return"), (axes[1], violations, "constraint violation")):
        ax.plot(steps, values, "o-", color="C0", label=SCRIPT)
        ax.axhline(values[0], color="k", linestyle="--", linewidth=0.8, label=untrained)
        ax.set_ylabel(label)
        ax.grid(True)
    axes[0].legend()
    axes[1].set_xlabel("env steps")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def save_model(path: str, args: Args, actor, step: int | None = None, resume: dict | None = None, **critics):
    """θ (by name), the args, the env steps done and the state dicts, and for a checkpoint the
    training state that --resume reads; only tensors and plain values (dict, list, str, float,
    int, bool, None), so that load_model can read it with weights_only=True."""
    plain_args = {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(args).items()}
    extra = {} if resume is None else {"resume": resume}
    torch.save({"script": SCRIPT, "args": plain_args, "step": step, "theta": theta_by_name(actor),
                "actor": actor.state_dict(), **{name: critic.state_dict() for name, critic in critics.items()}, **extra},
               path + ".tmp")
    os.replace(path + ".tmp", path)  # a kill while writing leaves the previous file whole


def load_model(path: str, flag: str = "--eval-model") -> dict:
    """A model saved by this script's save_model, read with weights_only=True (a pickle that would
    run code is rejected, not executed). Any other file exits with one line naming the problem."""
    checkpoint = load_saved(path, flag, SCRIPT)
    unknown = set(checkpoint.get("args", {})) - {f.name for f in fields(Args)}
    if unknown or not {"args", "theta", "actor"} <= set(checkpoint):
        raise SystemExit(f"error: {flag} {path}: a {SCRIPT}.py model of another version (unknown args {sorted(unknown)})")
    return checkpoint


def saved_args(checkpoint: dict, **changes) -> Args:
    return Args(**{**{key: tuple(value) if isinstance(value, list) else value for key, value in checkpoint["args"].items()},
                   **changes})


def load_checkpoint(run_dir: str) -> dict:
    """The checkpoint of an interrupted run of this script, with its training state."""
    if not os.path.isdir(run_dir):
        raise SystemExit(f"error: --resume {run_dir}: no such run folder")
    checkpoint = load_model(os.path.join(run_dir, "checkpoint.cleanrl_model"), "--resume")
    if not isinstance(checkpoint.get("resume"), dict) or "autoreset" not in checkpoint["resume"]:
        raise SystemExit(f"error: --resume {run_dir}: its checkpoint has no training state (written by an older version)")
    return checkpoint


def evaluate_saved_model(args: Args):
    checkpoint = load_model(args.eval_model)
    saved = with_task_defaults(saved_args(checkpoint, eval_model=None, resume=None, eval_episodes=args.eval_episodes,
                                          eval_seed=args.eval_seed))
    env = make_env(saved)
    actor, _ = build_actor(saved, env)
    if isinstance(actor, MPCActor):
        theta = torch.as_tensor([checkpoint["theta"][name] for name in actor.names], dtype=torch.float64)
        actor.theta_raw.data.copy_(actor._raw(theta))
    else:
        actor.load_state_dict(checkpoint["actor"])
    eval_return, eval_violation = evaluate(actor, env, saved)
    print(f"{args.eval_model}: eval return {eval_return:.4f} over {saved.eval_episodes} episodes, constraint violation {eval_violation:.4g}")
    return {"eval_return": eval_return, "eval_violation": eval_violation, "theta": theta_by_name(actor)}


def validate(args: Args):
    """Checks the arguments before anything is created: exits with one line naming the first bad
    argument and its allowed range. Warns (one line) when the run is too short for the actor to learn."""
    checks = [
        ("--seed", args.seed >= 0, "≥ 0"),
        ("--horizon", args.horizon is None or args.horizon >= 1, "≥ 1"),
        ("--mpc-tol", args.mpc_tol > 0, "> 0"),
        ("--mpc-max-iter", args.mpc_max_iter >= 1, "≥ 1"),
        ("--mpc-time-limit", 0 < args.mpc_time_limit < float("inf"), "> 0 and finite"),
        ("--workers", args.workers is None or args.workers >= 1, "≥ 1"),
        ("--num-envs", args.num_envs >= 1, "≥ 1"),
        ("--total-timesteps", args.total_timesteps is None or args.total_timesteps >= 0, "≥ 0"),
        ("--learning-rate", args.learning_rate > 0, "> 0"),
        ("--theta-lr", args.theta_lr is None or args.theta_lr > 0, "> 0"),
        ("--buffer-size", args.buffer_size is None or args.buffer_size >= 1, "≥ 1"),
        ("--gamma", args.gamma is None or 0 <= args.gamma <= 1, "in [0, 1]"),
        ("--tau", 0 < args.tau <= 1, "in (0, 1]"),
        ("--batch-size", args.batch_size >= 1, "≥ 1"),
        ("--exploration-noise", args.exploration_noise >= 0, "≥ 0"),
        ("--learning-starts", args.learning_starts >= 0, "≥ 0"),
        ("--actor-starts", args.actor_starts >= 0, "≥ 0"),
        ("--policy-frequency", args.policy_frequency >= 1, "≥ 1"),
        ("--target-policy-noise", args.target_policy_noise >= 0, "≥ 0"),
        ("--noise-clip", args.noise_clip >= 0, "≥ 0"),
        ("--reward-scale", args.reward_scale > 0, "> 0"),
        ("--eval-frequency", args.eval_frequency >= 1, "≥ 1"),
        ("--eval-episodes", args.eval_episodes >= 1, "≥ 1"),
    ]
    for flag, ok, allowed in checks:
        if not ok:
            raise SystemExit(f"error: {flag} must be {allowed}, got {getattr(args, flag[2:].replace('-', '_'))!r}")
    for bound in args.theta_bounds or ():
        name, _, values = bound.partition("=")
        try:
            lo, hi = (float(v) for v in values.split(","))
        except ValueError:
            lo = hi = float("nan")
        if not name or not lo <= hi:
            raise SystemExit(f"error: --theta-bounds {bound!r} must read name=lo,hi with lo ≤ hi (e.g. l=0.02,0.06)")
    try:
        envs.parse_options(args.env, args.env_kwargs)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    total = with_task_defaults(args).total_timesteps
    starts, flag = (max(args.actor_starts, args.learning_starts), "--actor-starts") if args.actor == "mpc" \
        else (args.learning_starts, "--learning-starts")
    if args.eval_model is None and 0 < total <= starts + 1:  # the actor updates at steps > starts
        print(f"warning: --total-timesteps {total} ≤ {flag} {starts} + 1: the {args.actor.upper()} actor is never "
              f"updated, the run evaluates its initial policy", file=sys.stderr)


def main(args: Args, stop_after: int | None = None):
    """Trains (or --eval-model evaluates, --resume continues a run). stop_after: a test hook, the
    run stops after this many env steps (or the vector step that reaches them) as on SIGINT."""
    validate(args)  # before anything is created
    if args.eval_model is not None:
        return evaluate_saved_model(args)
    checkpoint = None
    if args.resume is not None:  # the run's own arguments, and its state at the checkpoint's step
        checkpoint = load_checkpoint(args.resume.rstrip("/"))
        args = saved_args(checkpoint, resume=args.resume.rstrip("/"))
    args = with_task_defaults(args)

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)

    # env setup
    try:
        train_envs = make_training_envs(lambda: make_env(args), args.num_envs, args.seed, args.async_envs)
        eval_env = make_env(args)
    except ValueError as e:  # a task option that the env rejects
        raise SystemExit(f"error: --env-kwargs: {e}") from None
    K = args.num_envs
    train_envs.action_space.seed(args.seed)
    action_low, action_high = eval_env.action_space.low, eval_env.action_space.high
    action_scale = torch.as_tensor((action_high - action_low) / 2.0, dtype=torch.float32)

    try:
        actor, target_actor = build_actor(args, eval_env)
    except ValueError as e:  # --learn or --theta-bounds names that the MPC does not have
        raise SystemExit(f"error: {e}" if str(e).startswith("--") else f"error: --learn: {e}") from None
    run_name = f"{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = f"runs/{run_name}" if checkpoint is None else args.resume
    run_name, start_step = os.path.basename(run_dir), 0 if checkpoint is None else checkpoint["step"]
    best_model_path = f"{run_dir}/best_model.cleanrl_model"  # θ and networks of the best evaluation (--eval-model reads it)
    # a resumed run appends to the run's TensorBoard events; those of steps ≥ start_step are dropped
    writer = SummaryWriter(run_dir, purge_step=start_step if checkpoint is not None else None)
    if checkpoint is None:
        writer.add_text(
            "hyperparameters",
            "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{key}|{value}|" for key, value in vars(args).items()])),
        )
    is_mpc = isinstance(actor, MPCActor)
    mpc = actor.layer.mpc if is_mpc else None
    if is_mpc:
        print(f"MPC solver: {mpc.solver} ({mpc.solver_reason})")
        if checkpoint is None:
            writer.add_text("mpc/solver", f"{mpc.solver}: {mpc.solver_reason}")
    # the MLP actor starts with the critics at learning_starts (CleanRL); the MPC actor at actor_starts
    actor_starts = max(args.actor_starts, args.learning_starts) if is_mpc else args.learning_starts
    qf1 = QNetwork(eval_env)
    qf2 = QNetwork(eval_env)
    qf1_target = QNetwork(eval_env)
    qf2_target = QNetwork(eval_env)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_optimizer = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.learning_rate)
    actor_optimizer = torch.optim.Adam(list(actor.parameters()), lr=args.theta_lr if is_mpc else args.learning_rate)

    rb = ReplayBuffer(min(args.buffer_size, max(args.total_timesteps, 1)), eval_env.observation_space.shape[0],
                      eval_env.action_space.shape[0], mpc)
    timers = defaultdict(float)  # seconds per phase, summed over the run
    solves = failures = 0
    degenerate = degenerate_interval = policy_gradients = 0  # degenerate policy gradients (MPCLayer.n_degenerate)
    networks = {"actor": actor, "target_actor": target_actor, "qf1": qf1, "qf2": qf2, "qf1_target": qf1_target, "qf2_target": qf2_target}
    optimizers = {"q_optimizer": q_optimizer, "actor_optimizer": actor_optimizer}

    def training_state() -> dict:
        """Everything the next step reads (the checkpoints are written at the end of a vector step)."""
        return {
            "networks": {name: net.state_dict() for name, net in networks.items()},
            "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()},
            "rng": rng_states(rng, train_envs), "replay_buffer": rb.state_dict(), "obs": torch.as_tensor(obs),
            "autoreset": torch.as_tensor(autoreset), "episode_rng": list(train_envs.get_attr("episode_rng")),
            "episode_actions": [[torch.as_tensor(a) for a in actions] for actions in train_envs.get_attr("episode_actions")],
            "warm_starts": pack_solutions(warm_starts), "pending": [None if p is None else
            {"transition": [torch.as_tensor(np.asarray(x)) for x in p[:5]], "sol": pack_solutions([p[5]])} for p in pending],
            "timers": dict(timers), "solves": solves, "failures": failures, "degenerate": degenerate,
            "solve_timeouts": mpc.solve_timeouts if is_mpc else 0, "solve_nonfinite": mpc.solve_nonfinite if is_mpc else 0,
            "degenerate_interval": degenerate_interval, "policy_gradients": policy_gradients,
            "evaluations": evaluations, "episode_returns": episode_returns, "episodic_return": episodic_return.tolist(),
            "episodic_length": episodic_length.tolist(), "actor_loss": actor_loss.item(), "wall_time": time.time() - start_time,
        }

    if checkpoint is None:
        eval_return, eval_violation = evaluate(actor, eval_env, args)
        evaluations = [(0, eval_return, eval_violation)]  # (env steps, return, violation): the learning curve
        save_model(best_model_path, args, actor, step=0, qf1=qf1, qf2=qf2)  # the best so far
        writer.add_scalar("eval/episodic_return", eval_return, 0)
        writer.add_scalar("eval/constraint_violation", eval_violation, 0)
        start_time = time.time()

        # TRY NOT TO MODIFY: start the game
        obs, _ = train_envs.reset(seed=args.seed)
        warm_starts, pending, episode_returns = [None] * K, [None] * K, []  # per env: the MPC's, the transition waiting for it
        autoreset = np.zeros(K, dtype=bool)  # these envs reset at the next step (their episode ended)
        episodic_return, episodic_length = np.zeros(K), np.zeros(K, dtype=int)
        actor_loss = torch.zeros(())
    else:  # --resume: the state at the end of step start_step - 1
        state = checkpoint["resume"]
        for name, net in networks.items():
            net.load_state_dict(state["networks"][name])
        for name, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        rb.load_state_dict(state["replay_buffer"])
        train_envs.reset(seed=args.seed)
        autoreset = state["autoreset"].numpy().copy()
        plans = [(episode_rng, [a.numpy() for a in actions], bool(ended))
                 for episode_rng, actions, ended in zip(state["episode_rng"], state["episode_actions"], autoreset)]
        obs = np.stack(train_envs.call("replay", plans))
        if not np.array_equal(obs, state["obs"].numpy()):
            raise SystemExit(f"error: --resume {run_dir}: the envs did not replay to the checkpoint's state")
        set_rng_states(state["rng"], rng, train_envs)
        warm_starts = unpack_solutions(state["warm_starts"])
        pending = [None if p is None else (*(x.numpy() for x in p["transition"]), *unpack_solutions(p["sol"]))
                   for p in state["pending"]]
        timers.update(state["timers"])
        solves, failures, degenerate = state["solves"], state["failures"], state["degenerate"]
        if is_mpc:  # (checkpoints from before the time limit have no counts)
            mpc.solve_timeouts, mpc.solve_nonfinite = state.get("solve_timeouts", 0), state.get("solve_nonfinite", 0)
        degenerate_interval, policy_gradients = state["degenerate_interval"], state["policy_gradients"]
        evaluations = [tuple(e) for e in state["evaluations"]]
        episode_returns = state["episode_returns"]
        episodic_return, episodic_length = np.array(state["episodic_return"]), np.array(state["episodic_length"])
        actor_loss, start_time = torch.tensor(state["actor_loss"]), time.time() - state["wall_time"]
        _, eval_return, eval_violation = evaluations[-1]
        if evaluations[-1][0] == start_step:  # logged before the checkpoint, purged with the events ≥ start_step
            writer.add_scalar("eval/episodic_return", eval_return, start_step)
            writer.add_scalar("eval/constraint_violation", eval_violation, start_step)
        print(f"{run_name}: resumed at step {start_step} of {args.total_timesteps}")
    _, untrained_eval_return, untrained_eval_violation = evaluations[0]
    # the checkpoint (θ, networks; --eval-model reads it) and evaluations.csv are rewritten at every
    # evaluation, and on SIGINT/SIGTERM the loop stops: an interrupted run keeps its results so far
    checkpoint_path, evaluations_path = f"{run_dir}/checkpoint.cleanrl_model", f"{run_dir}/evaluations.csv"
    # SIGINT/SIGTERM: a step still running INTERRUPT_AFTER_S later has its solves interrupted (a hung solve)
    stop, global_step = stop_on_signals(mpc.interrupt if is_mpc else None), start_step
    progress = PhaseProgress(run_name, training_phases(args.total_timesteps, args.learning_starts, actor_starts, is_mpc))
    progress.set_postfix(eval=f"{eval_return:.4g}")
    midpoint = (action_low + action_high) / 2.0  # the action of the envs that reset (ignored)
    while global_step < args.total_timesteps:
        # ALGO LOGIC: put action logic here. The envs that reset at this step take no action; the
        # others' actions are one batch solve (at the last step only as many as total_timesteps needs)
        t0 = time.perf_counter()
        acting = np.flatnonzero(~autoreset)[: args.total_timesteps - global_step]
        actions, sols = np.tile(midpoint, (K, 1)), [None] * K
        if acting.size and global_step < args.learning_starts and not is_mpc:
            actions[acting] = train_envs.action_space.sample()[acting]
        elif acting.size:
            with torch.no_grad():
                batch = actor(torch.as_tensor(obs[acting]), warm_starts=[warm_starts[i] for i in acting])
                batch += torch.normal(0, (action_scale * args.exploration_noise).expand(acting.size, -1))
                actions[acting] = batch.numpy().clip(action_low, action_high)
            if is_mpc:
                for i, sol in zip(acting, actor.layer.last_solutions):
                    sols[i] = sol
                    solves, failures = solves + 1, failures + (not sol.success)
                    if pending[i] is not None:  # obs[i] is the pending transition's s'
                        rb.add(*pending[i], sol)
                        pending[i] = None
                if any_multiple(global_step, acting.size, LOG_EVERY):
                    writer.add_scalar("mpc/solve_time", sols[acting[0]].solve_time, global_step)
                    writer.add_scalar("mpc/iterations", sols[acting[0]].iterations, global_step)
        t1 = time.perf_counter()
        timers["action_solve"] += t1 - t0

        # TRY NOT TO MODIFY: execute the game and log data.
        next_obs, rewards, terminations, truncations, infos = train_envs.step(actions)
        timers["env_step"] += time.perf_counter() - t1

        # TRY NOT TO MODIFY: save data to replay buffer; the Solution at s warm-starts the actor
        # update on s, the one at s' the target actor. The MPC solves at s' in the next step (so
        # the transition waits as `pending`), or here if the episode ends (one batch solve). The
        # envs that reset at this step made no transition (obs: an episode's last, next_obs: the
        # next episode's first): nothing is stored for them.
        ended = [i for i in acting if terminations[i] or truncations[i]]
        for i in acting:
            warm_starts[i] = mpc.shift(sols[i]) if sols[i] is not None else None
        final_sols = {}
        if is_mpc and ended:
            t0 = time.perf_counter()
            with torch.no_grad():
                actor(torch.as_tensor(next_obs[ended]), warm_starts=[warm_starts[i] for i in ended])
            final_sols = dict(zip(ended, actor.layer.last_solutions))
            solves, failures = solves + len(ended), failures + sum(not sol.success for sol in final_sols.values())
            timers["action_solve"] += time.perf_counter() - t0
        for j, i in enumerate(acting):
            transition = (obs[i], next_obs[i], actions[i], args.reward_scale * rewards[i], float(terminations[i]), sols[i])
            if sols[i] is None:
                rb.add(*transition, None)
            elif i in final_sols:
                rb.add(*transition, final_sols[i])
            else:
                pending[i] = transition
            episodic_return[i] += rewards[i]
            episodic_length[i] += 1
            if terminations[i] or truncations[i]:
                writer.add_scalar("charts/episodic_return", episodic_return[i], global_step + j)
                writer.add_scalar("charts/episodic_length", episodic_length[i], global_step + j)
                episode_returns.append(float(episodic_return[i]))
                progress.set_postfix(ret=f"{episodic_return[i]:.4g}", eval=f"{eval_return:.4g}")
                warm_starts[i], episodic_return[i], episodic_length[i] = None, 0.0, 0

        # TRY NOT TO MODIFY: CRUCIAL step easy to overlook (the ended envs reset at the next step)
        obs, autoreset = next_obs, terminations | truncations

        # ALGO LOGIC: training, one update per env transition (see Args.num_envs)
        evaluate_now = False
        for _ in acting:
            if global_step == args.learning_starts and rb.pos > 0:
                inputs = np.concatenate([rb.obs[: rb.pos], rb.actions[: rb.pos]], axis=1)
                for qf in (qf1, qf2, qf1_target, qf2_target):
                    qf.input_mean.copy_(torch.as_tensor(inputs.mean(axis=0)))
                    qf.input_std.copy_(torch.as_tensor(inputs.std(axis=0)).clamp(min=INPUT_STD_MIN))
            if global_step > args.learning_starts:
                t0 = time.perf_counter()
                data_obs, data_actions, data_next_obs, data_rewards, data_dones, rows = rb.sample(args.batch_size, rng)
                with torch.no_grad():
                    clipped_noise = (torch.randn_like(data_actions) * args.target_policy_noise).clamp(
                        -args.noise_clip, args.noise_clip
                    ) * action_scale
                    if is_mpc and global_step <= actor_starts:
                        # until the actor starts θ' = θ = θ0, so π_θ'(s') is the action already solved at s'
                        next_actions = torch.as_tensor(rb.warm["next_sol"]["u0"][rows], dtype=torch.float32)
                        valid_targets = torch.as_tensor(rb.warm["next_sol"]["success"][rows])
                    else:
                        next_actions = target_actor(data_next_obs, warm_starts=rb.warm_starts("next_sol", rows))
                        valid_targets = target_actor.last_success
                        if is_mpc:  # the newest solutions start these rows' next solves
                            rb.refresh_warm_starts("next_sol", rows, target_actor.last_solutions)
                    next_state_actions = (next_actions + clipped_noise).clamp(
                        torch.as_tensor(action_low, dtype=torch.float32), torch.as_tensor(action_high, dtype=torch.float32)
                    )
                    qf1_next_target = qf1_target(data_next_obs, next_state_actions)
                    qf2_next_target = qf2_target(data_next_obs, next_state_actions)
                    min_qf_next_target = torch.min(qf1_next_target, qf2_next_target)
                    next_q_value = data_rewards.flatten() + (1 - data_dones.flatten()) * args.gamma * (min_qf_next_target).view(-1)
                t1 = time.perf_counter()
                timers["critic_target_solve"] += t1 - t0
                if is_mpc and global_step > actor_starts:
                    solves, failures = solves + args.batch_size, failures + int((~valid_targets).sum())

                # targets whose MPC solve failed are masked out of the critic loss
                qf1_a_values = qf1(data_obs, data_actions).view(-1)
                qf2_a_values = qf2(data_obs, data_actions).view(-1)
                qf1_loss = masked_mean((qf1_a_values - next_q_value) ** 2, valid_targets)
                qf2_loss = masked_mean((qf2_a_values - next_q_value) ** 2, valid_targets)
                qf_loss = qf1_loss + qf2_loss

                # optimize the model
                q_optimizer.zero_grad()
                qf_loss.backward()
                q_optimizer.step()
                timers["critic_update"] += time.perf_counter() - t1

                if global_step % args.policy_frequency == 0:
                    if global_step > actor_starts:
                        t0 = time.perf_counter()
                        actor_actions = actor(data_obs, warm_starts=rb.warm_starts("sol", rows))
                        valid = actor.last_success
                        if is_mpc:
                            rb.refresh_warm_starts("sol", rows, actor.layer.last_solutions)
                        t1 = time.perf_counter()
                        # samples whose MPC solve failed are masked out of the actor loss
                        actor_loss = -masked_mean(qf1(data_obs, actor_actions).view(-1), valid)
                        actor_optimizer.zero_grad()
                        actor_loss.backward()
                        if is_mpc and args.theta_lr_decay:
                            remaining = 1.0 - (global_step - actor_starts) / max(args.total_timesteps - actor_starts, 1)
                            actor_optimizer.param_groups[0]["lr"] = args.theta_lr * max(remaining, 0.0)
                        actor_optimizer.step()
                        if is_mpc:
                            actor.project()
                            solves, failures = solves + args.batch_size, failures + int((~valid).sum())
                            degenerate_interval += actor.layer.n_degenerate
                            degenerate += actor.layer.n_degenerate
                            policy_gradients += args.batch_size
                        t2 = time.perf_counter()
                        timers["actor_solve"] += t1 - t0
                        timers["actor_backward"] += t2 - t1
                        timers["actor_updates"] += 1

                    # update the target networks at CleanRL's cadence from learning_starts: the critic
                    # targets also during the MPC actor's warm-up, the target actor once the actor moves
                    for param, target_param in zip(qf1.parameters(), qf1_target.parameters()):
                        target_param.data.copy_(args.tau * param.data + (1 - args.tau) * target_param.data)
                    for param, target_param in zip(qf2.parameters(), qf2_target.parameters()):
                        target_param.data.copy_(args.tau * param.data + (1 - args.tau) * target_param.data)
                    if global_step > actor_starts:
                        if is_mpc:
                            target_actor.polyak_update(actor, args.tau)
                        else:
                            for param, target_param in zip(actor.parameters(), target_actor.parameters()):
                                target_param.data.copy_(args.tau * param.data + (1 - args.tau) * target_param.data)

                if global_step % LOG_EVERY == 0:
                    writer.add_scalar("losses/qf1_values", qf1_a_values.mean().item(), global_step)
                    writer.add_scalar("losses/qf2_values", qf2_a_values.mean().item(), global_step)
                    writer.add_scalar("losses/qf1_loss", qf1_loss.item(), global_step)
                    writer.add_scalar("losses/qf2_loss", qf2_loss.item(), global_step)
                    writer.add_scalar("losses/qf_loss", qf_loss.item() / 2.0, global_step)
                    writer.add_scalar("losses/actor_loss", actor_loss.item(), global_step)
                    writer.add_scalar("charts/SPS", int(global_step / (time.time() - start_time)), global_step)
                    if is_mpc:
                        writer.add_scalar("mpc/failures", failures, global_step)
                        writer.add_scalar("mpc/timeouts", mpc.solve_timeouts, global_step)  # (within the failures)
                        writer.add_scalar("mpc/nonfinite", mpc.solve_nonfinite, global_step)
                        # degenerate policy gradients (singular/ill-conditioned KKT) since the last log
                        writer.add_scalar("mpc/degenerate_gradients", degenerate_interval, global_step)
                        degenerate_interval = 0
                        writer.add_scalar("mpc/failure_rate", failures / max(solves, 1), global_step)
                        writer.add_scalar("mpc/sensitivity_time", actor.layer.last_sensitivity_time, global_step)
                        writer.add_scalar("mpc/batch_solve_time", timers["actor_solve"] / max(timers["actor_updates"], 1), global_step)
                        for name, value in theta_by_name(actor).items():
                            writer.add_scalar(f"theta/{name}", value, global_step)
            evaluate_now |= (global_step + 1) % args.eval_frequency == 0 or global_step + 1 == args.total_timesteps
            global_step += 1
            progress.update(global_step - 1)

        if evaluate_now and not (is_mpc and mpc.interrupted):  # (an interrupted MPC fails every solve)
            t0 = time.perf_counter()
            eval_return, eval_violation = evaluate(actor, eval_env, args)
            timers["evaluation"] += time.perf_counter() - t0
            writer.add_scalar("eval/episodic_return", eval_return, global_step)
            writer.add_scalar("eval/constraint_violation", eval_violation, global_step)
            evaluations.append((global_step, eval_return, eval_violation))
            save_model(checkpoint_path, args, actor, step=global_step, resume=training_state(), qf1=qf1, qf2=qf2)
            if eval_return > max(e[1] for e in evaluations[:-1]):  # the best evaluated θ so far (SB3's EvalCallback)
                save_model(best_model_path, args, actor, step=global_step, qf1=qf1, qf2=qf2)
            write_evaluations(evaluations_path, evaluations)
            progress.set_postfix(eval=f"{eval_return:.4g}")
        if stop.is_set() or (stop_after is not None and global_step >= stop_after):  # SIGINT/SIGTERM (or the test hook)
            break
    steps_done = global_step
    progress.close()
    release_signals(stop)
    interrupted = steps_done < args.total_timesteps

    wall_time = time.time() - start_time
    outputs = {"run folder (TensorBoard events)": run_dir}  # everything this run wrote
    outputs["checkpoint (θ, networks)"] = checkpoint_path
    if os.path.exists(best_model_path):
        outputs[f"best model (step {max(evaluations, key=lambda e: e[1])[0]})"] = best_model_path
    save_model(checkpoint_path, args, actor, step=steps_done, resume=training_state(), qf1=qf1, qf2=qf2)
    train_envs.close()
    if args.save_model:
        outputs["model"] = f"{run_dir}/{args.exp_name}.cleanrl_model"
        save_model(outputs["model"], args, actor, qf1=qf1, qf2=qf2)
    outputs["evaluations CSV"] = evaluations_path
    write_evaluations(evaluations_path, evaluations)
    outputs["learning curve"] = f"{run_dir}/learning_curve.png"
    plot_learning_curve(outputs["learning curve"], evaluations, "untrained MPC" if is_mpc else "untrained MLP actor")
    steps = max(steps_done, 1)
    per_step_ms = {key: 1e3 * value / steps for key, value in timers.items() if key != "actor_updates"}
    for key, value in per_step_ms.items():
        writer.add_scalar(f"time/{key}_ms_per_step", value, steps_done)
    writer.close()
    if mpc is not None:
        mpc.close()
    split = ", ".join(f"{key} {value:.2f}" for key, value in per_step_ms.items())
    if interrupted:
        print(f"{run_name}: interrupted after {steps_done} of {args.total_timesteps} steps; the last evaluation "
              f"was at step {evaluations[-1][0]}")
    print(
        f"{run_name}: eval return {eval_return:.4f} (untrained {untrained_eval_return:.4f}), "
        f"constraint violation {eval_violation:.4g} (untrained {untrained_eval_violation:.4g}), "
        f"MPC failures {failures}/{solves} ({100 * failures / max(solves, 1):.2f} %; "
        f"timed out {mpc.solve_timeouts if is_mpc else 0}, non-finite {mpc.solve_nonfinite if is_mpc else 0}), "
        f"degenerate policy gradients {degenerate}/{policy_gradients}, wall time {wall_time:.0f} s; "
        f"ms per step: {split}"
    )
    print("wrote:\n" + "\n".join(f"  {path}  ({what})" for what, path in outputs.items()))
    return {
        "outputs": outputs, "evaluations": evaluations, "interrupted": interrupted, "steps": steps_done,
        "run_name": run_name, "eval_return": eval_return, "eval_violation": eval_violation,
        "untrained_eval_return": untrained_eval_return, "untrained_eval_violation": untrained_eval_violation,
        "episode_returns": episode_returns, "failures": failures, "solves": solves, "wall_time": wall_time,
        "timeouts": mpc.solve_timeouts if is_mpc else 0, "nonfinite": mpc.solve_nonfinite if is_mpc else 0,
        "degenerate_gradients": degenerate, "policy_gradients": policy_gradients,
        "ms_per_step": per_step_ms, "phase_seconds": dict(progress.seconds), "phase_steps": dict(progress.steps),
        "buffer_bytes_per_transition": rb.nbytes_per_transition(), "theta": theta_by_name(actor),
        "theta_initial": dict(zip(mpc.theta_names, mpc.theta.tolist())) if mpc is not None else {},
    }


if __name__ == "__main__":
    if main(tyro.cli(Args)).get("interrupted"):
        sys.exit(130)  # stopped by SIGINT/SIGTERM; the results so far are written
