"""SAC (Haarnoja et al. 2018) with a parametric MPC in the actor and twin MLP critics.

CleanRL's sac_continuous_action.py (twin soft critics, automatic entropy coefficient α with the
target entropy −dim, delayed actor updates) with three actors (`--actor`, docs/sac.md):

- `mpc` (default): the MPC's first action u0*(s; θ) is the mean of a tanh-squashed Gaussian in
  the action box, a = bias + scale·tanh(z), z ~ N(atanh((u0 − bias)/scale), σ²), with a learned,
  state-independent log σ; θ is global as in mpc_td3.py. Deterministic evaluation acts with u0.
- `mpc-param`: a small network maps the observation to a tanh-squashed Gaussian over θ inside a
  θ box (the task's --theta-bounds, else a box around θ0 set by --param-box-scale); the MPC maps a
  sample θ ~ π(·|s) to the action. The entropy is that of the parameter distribution, and the
  actor loss reaches the network's weights through the MPC's ∂π/∂θ (one θ per sample,
  MPCLayer(states, theta=(B, n_θ))). `--param-net-hidden` with no sizes: the mean is a global θ.
  Deterministic evaluation solves at the θ of the distribution's mean.
- `mlp`: CleanRL's MLP SAC actor, the baseline.

Two departures from SAC as written, for the MPC actors, each measured on hvac (docs/sac.md): the
entropy regularized is the Gaussian noise's before the squash (`--entropy noise`; SAC's own is
`--entropy squashed`), and mpc_td3.py's θ guard (`--validation-episodes`; mpc-param: on its mean network).

What this file shares with mpc_td3.py and mpc_ddpg.py (evaluation, saving and loading, --resume,
the MPC statistics, the argument checks) is in rl_common.py and training_support.py.

    python mpc_sac.py --env linear_system
    python mpc_sac.py --env linear_system --actor mpc-param
    python mpc_sac.py --env linear_system --actor mpc-param --param-net-hidden   # a global θ distribution
    python mpc_sac.py --env linear_system --actor mlp
    python mpc_sac.py --eval-model runs/<run>/checkpoint.cleanrl_model
    python mpc_sac.py --resume runs/<run>     # continue an interrupted run (Ctrl-C, SIGTERM)
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import math
import random
import sys
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

import envs
from checkpointing import release_signals, stop_on_signals
from mpc_core import DEFAULT_TIME_LIMIT, MPCLayer
from rl_common import (BoundedTheta, Episodes, EvalResult, MPCLayerPolicy, MPCStats, RunFolder, TrainResult, ValidationGuard,
                       envs_state, evaluate, evaluate_saved_model, load_checkpoint, masked_mean, restore_envs, saved_args,
                       theta_entry_groups, THETA_OPTIMIZERS, theta_learning_rate, validate_args, with_task_defaults, with_theta_bounds)
from training_support import PhaseProgress, ReplayBuffer, any_multiple, make_training_envs, store_pending, training_phases

LOG_EVERY = 100  # env steps between TensorBoard scalars
INPUT_STD_MIN = 1e-3  # floor of the input standardization (critics, parameter network)
LOG_STD_MAX, LOG_STD_MIN = 2, -5  # CleanRL's range of the Gaussian's log σ (pre-tanh units)
MEAN_EDGE = 1e-3  # an MPC action (or θ0) on its box's bound is a mean this far inside it (atanh(±1) is infinite)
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
    """evaluate this saved model (runs/<run>/checkpoint.cleanrl_model, best_model.cleanrl_model, ...) instead of training"""
    resume: str | None = None
    """continue the interrupted run in this folder (runs/<run>) with its saved arguments (the other options are ignored)"""

    # Environment and MPC
    env: TaskName = "chain_mass"
    """the task (envs/); the options left at None take the task's defaults, envs/<task>.py RL_DEFAULTS"""
    env_kwargs: tuple[str, ...] = ()
    """task options key=value, given to the task's env and/or make_mpc, whichever takes them (e.g. n_mass=5 on chain_mass)"""
    num_envs: int = 1
    """training envs K, stepped together; step counts sum over the envs, one update per transition (docs/defaults.md#num-envs)"""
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
    """parallel workers of the MPC batch solves (threads or processes, mpc_core.choose_backend; None: one per usable CPU)"""
    actor: Literal["mpc", "mpc-param", "mlp"] = "mpc"
    """the actor: a squashed Gaussian around the MPC's action (θ learned), the MPC at θ drawn from a network's
    distribution, or CleanRL's MLP (baseline)"""
    entropy: Literal["noise", "squashed"] = "noise"
    """(MPC actors) whose entropy SAC regularizes: the Gaussian noise's before the squash (z ~ N(mean, σ²): Σ log σ + const,
    whatever the mean) or, SAC as written, the squashed variable's (the action; mpc-param: θ in its box), whose
    log(1 − tanh²z) pulls the mean to the box's centre. Measured on hvac (docs/sac.md): with "squashed", where u0 sits on
    an action bound (55 % of the states) the target entropy cannot be reached, so α and σ grow without end (α 0.2 → 1.06,
    log σ −1.5 → 0.06 in 1500 updates; critic loss ×30), and the entropy's pull on θ, through d atanh(y)/dy =
    1/(1 − y²), does not follow the return (benchmarks/sac_gradient_split.py: cosine 0.29 with finite differences of
    the return, the critic's part 0.96)"""
    theta_transform: Literal["exp", "square"] = "exp"
    """(--actor mpc) keeps the positive θ entries positive: θ = exp(raw) or θ = raw²"""
    theta_bounds: tuple[str, ...] | None = None
    """box bounds 'name=lo,hi' per θ group or entry, e.g. l=0.02,0.06 k_0_2=0.5,2 (None: the task's RL_DEFAULTS.theta_bounds);
    with --actor mpc-param also the box of the parameter distribution"""
    param_net_hidden: tuple[int, ...] = (64, 64)
    """(--actor mpc-param) hidden layer sizes of the network obs -> mean of the θ distribution; none (the flag
    alone): the mean is a global θ"""
    param_box_scale: float = 2.0
    """(--actor mpc-param) the θ box of the entries without --theta-bounds: θ0·[1/scale, scale] for the task's
    positive groups, θ0 ± (scale − 1)/2·max(|θ0|, 1) for the others"""

    # Algorithm specific arguments
    total_timesteps: int | None = None
    """total timesteps of the experiments (None: the task's RL_DEFAULTS.total_timesteps)"""
    policy_lr: float = 3e-4
    """the learning rate of the policy's networks and log σ (the MLP actor, the parameter network)"""
    q_lr: float = 1e-3
    """the learning rate of the critics' optimizer (and of α)"""
    theta_lr: float | None = None
    """(--actor mpc) the learning rate of the MPC's raw θ (None: the task's RL_DEFAULTS.theta_lr)"""
    theta_lr_decay: bool | None = None
    """decay the MPC actors' θ learning rate (mpc-param: the network's) linearly to 0 (None: the task's)"""
    theta_optimizer: Literal["adam", "shared-scale-adam"] | None = None
    """--actor mpc: the optimizer of the MPC actor's raw θ: Adam, or Adam with one scale per θ tensor, which steps
    along the averaged gradient (None: the task's RL_DEFAULTS.theta_optimizer; docs/defaults.md#theta-optimizer;
    the networks of mlp and mpc-param keep Adam)"""
    buffer_size: int | None = None
    """the replay memory buffer size (None: the task's RL_DEFAULTS.buffer_size)"""
    gamma: float | None = None
    """the discount factor gamma per env step (None: the task's RL_DEFAULTS.gamma)"""
    tau: float = 0.005
    """target smoothing coefficient"""
    batch_size: int = 32
    """the batch size of sample from the replay memory"""
    learning_starts: int = 300
    """timestep to start learning (before: the MPC actors' initial stochastic policy, or random actions for the MLP)"""
    actor_starts: int = 1500
    """timestep to start the MPC actors' updates (and α's), the initial policy until then"""
    policy_frequency: int = 2
    """the frequency of training policy (delayed; CleanRL: that many actor updates every that many steps)"""
    target_network_frequency: int = 1
    """the frequency of updates for the target networks"""
    alpha: float = 0.2
    """entropy regularization coefficient (with --autotune its initial value)"""
    autotune: bool = True
    """automatic tuning of the entropy coefficient"""
    target_entropy: float | None = None
    """the target entropy of --autotune (None: −dim, the action's or with --actor mpc-param the θ distribution's)"""
    reward_scale: float = 1.0
    """rewards are multiplied by this before they are stored"""

    # Evaluation
    eval_frequency: int = 500
    """deterministic evaluation every this many timesteps and at the start and the end (own env, draws no random numbers)"""
    eval_episodes: int = 5
    """episodes per evaluation"""
    eval_seed: int = 10_000
    """evaluation episodes use env seeds eval_seed, eval_seed + 1, ... (the same for every run)"""
    validation_episodes: int | None = None
    """(MPC actors) validation episodes at each evaluation once the actor learns; a θ (mpc-param: a mean network) that
    validates worse than the best so far is put back to it and its step halves, as in mpc_td3.py (0: none; None: the
    task's default; measured: docs/sac.md)"""
    validation_seed: int = 30_000
    """validation episodes use env seeds validation_seed, validation_seed + 1, ... (not the evaluation's)"""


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


def noise_log_prob(noise, log_std):
    """log N(z; mean, σ²) at z = mean + σ·noise, summed over the last dimension: the density of the
    Gaussian before the squash (--entropy noise), which depends on σ but not on the mean."""
    return (-0.5 * noise**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def squashed_gaussian(mean, log_std, noise=None, entropy: str = "squashed", scale=1.0, bias=0.0):
    """a = bias + scale·tanh(z), z = mean + σ·noise (noise ~ N(0, 1) drawn if None): (a, log p(a)),
    the log-density summed over the last dimension, in a's units (p(a) = p(tanh z) / Π scale).
    log(1 − tanh²z) = 2(log 2 − z − softplus(−2z)) (exact, finite for every z; CleanRL's
    log(1 − y² + 1e-6) instead). entropy "noise": log p is instead the density of z
    (noise_log_prob), which depends neither on the mean nor on the box."""
    std = log_std.exp()
    if noise is None:
        noise = torch.randn_like(mean)
    z = mean + std * noise
    a = bias + scale * torch.tanh(z)
    log_prob = noise_log_prob(noise, log_std)
    if entropy == "noise":
        return a, log_prob
    log_det = 2.0 * (math.log(2.0) - z - F.softplus(-2.0 * z))
    log_scale = torch.log(torch.as_tensor(scale, dtype=mean.dtype)).expand(mean.shape[-1:])
    return a, log_prob - log_det.sum(-1) - log_scale.sum()


def log_std_of(raw):
    """CleanRL's log σ in [LOG_STD_MIN, LOG_STD_MAX] (raw 0: log σ = −1.5)."""
    return LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1)


def atanh_inside(y):
    """atanh of y clamped to MEAN_EDGE inside [−1, 1]."""
    return torch.atanh(y.clamp(-1 + MEAN_EDGE, 1 - MEAN_EDGE))


# ALGO LOGIC: initialize agent here:
class SoftQNetwork(nn.Module):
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


class ActionBox(nn.Module):
    """The action box's scale and bias (a = bias + scale·y, y ∈ [−1, 1])."""

    def __init__(self, env):
        super().__init__()
        self.register_buffer("action_scale", torch.tensor((env.action_space.high - env.action_space.low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((env.action_space.high + env.action_space.low) / 2.0, dtype=torch.float32))


class Actor(ActionBox):
    """CleanRL's MLP SAC actor (mean and log σ heads), squashed into the action bounds. It answers
    the MPC actors' interface (rl_common.Policy) trivially: no MPC, no Solutions, no θ."""

    mpc, n_degenerate = None, 0

    def __init__(self, env):
        super().__init__(env)
        self.fc1 = nn.Linear(np.prod(env.observation_space.shape), 256)
        self.fc2 = nn.Linear(256, 256)
        self.fc_mean = nn.Linear(256, np.prod(env.action_space.shape))
        self.fc_logstd = nn.Linear(256, np.prod(env.action_space.shape))
        self.last_success, self.last_solutions = None, []

    def distribution(self, x):
        x = F.relu(self.fc1(x.float()))
        x = F.relu(self.fc2(x))
        self.last_success, self.last_solutions = torch.ones(x.shape[0], dtype=torch.bool), [None] * x.shape[0]
        return self.fc_mean(x), log_std_of(self.fc_logstd(x))

    def get_action(self, x, warm_starts=None, noise=None):
        """(a, log π(a|s)) with a sampled (reparameterized)."""
        mean, log_std = self.distribution(x)
        return squashed_gaussian(mean, log_std, noise, scale=self.action_scale, bias=self.action_bias)

    def forward(self, x, warm_starts=None):
        """The deterministic action, the squashed mean."""
        mean, _ = self.distribution(x)
        return torch.tanh(mean) * self.action_scale + self.action_bias

    def project(self):
        pass

    def theta_by_name(self):
        return {}


class MPCInputs(MPCLayerPolicy):
    """The MPC part shared by the two MPC actors (rl_common.MPCLayerPolicy) and their solve."""

    def solve(self, obs, theta, warm_starts):
        """u0*(s; θ) (B, n_u), float64; θ (n_θ,) or (B, n_θ). Sets last_success."""
        states, p_stage = self.mpc_inputs(obs)
        actions = self.layer(states, theta=theta, warm_starts=warm_starts, p_stage=p_stage)
        self.last_success = torch.tensor([sol.success for sol in self.layer.last_solutions])
        return actions


class MPCActor(MPCInputs, BoundedTheta):
    """a = bias + scale·tanh(z), z ~ N(atanh((u0 − bias)/scale), σ²): a squashed Gaussian whose
    location is the MPC's action u0 = u0*(s; θ) (the mean of z maps to u0 exactly), σ learned and
    state-independent (one per action entry). θ = transform(theta_raw) as in mpc_td3.py
    (rl_common.BoundedTheta). Deterministic: u0. log π: of z's Gaussian (--entropy noise; it does
    not depend on θ or on u0) or of the squashed action a (--entropy squashed, SAC as written)."""

    load_by_state_dict = True  # --eval-model loads θ and log σ as saved

    def __init__(self, layer: MPCLayer, task: str, transform: str, bounds: tuple[str, ...], env,
                 entropy: str = "noise"):
        super().__init__(layer.mpc, envs.rl_defaults(task).positive, transform, bounds)
        self.layer, self.task, self.last_success, self.entropy = layer, task, None, entropy
        self.box = ActionBox(env)
        self.log_std_raw = nn.Parameter(torch.zeros(int(np.prod(env.action_space.shape))))

    def forward(self, obs, warm_starts=None):
        return self.solve(obs, self.theta(), warm_starts).float()

    def get_action(self, obs, warm_starts=None, noise=None, u0=None):
        """(a, log π(a|s)) with a sampled (reparameterized); u0: the MPC's actions if known (no solve)."""
        if u0 is None:
            u0 = self.solve(obs, self.theta(), warm_starts).to(self.log_std_raw.dtype)
        scale, bias = self.box.action_scale.to(u0.dtype), self.box.action_bias.to(u0.dtype)
        mean = atanh_inside((u0 - bias) / scale)
        log_std = log_std_of(self.log_std_raw).expand_as(mean)
        return squashed_gaussian(mean, log_std, noise, self.entropy, scale=scale, bias=bias)

    def policy_groups(self, theta_lr: float, policy_lr: float) -> list[dict]:
        """The optimizer's parameter groups, the decayed one (θ) first."""
        return [{"params": [self.theta_raw], "lr": theta_lr},  # (σ: per-entry scales with either --theta-optimizer)
                {"params": [self.log_std_raw], "lr": policy_lr, "shared_scale": False}]


def theta_box(mpc, positive: tuple[str, ...], bounds: tuple[str, ...], scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The θ box of --actor mpc-param: the bounds 'name=lo,hi' where given, else around θ0 (see --param-box-scale)."""
    theta0 = np.asarray(mpc.theta, dtype=float)
    is_positive = np.isin(theta_entry_groups(mpc), positive)
    half = (scale - 1.0) / 2.0 * np.maximum(np.abs(theta0), 1.0)
    return with_theta_bounds(mpc, bounds, np.where(is_positive, theta0 / scale, theta0 - half),
                             np.where(is_positive, theta0 * scale, theta0 + half))


class ParamActor(MPCInputs, nn.Module):
    """θ = lo + (hi − lo)·(tanh(z) + 1)/2, z ~ N(μ(s), σ²): a squashed Gaussian over θ in the box
    [lo, hi]; μ(s) a small MLP of the standardized observation (no hidden layers: μ a global
    vector), σ learned and state-independent. The action is u0*(s; θ) at the sampled θ (one θ per
    sample), and log π is the log-density of θ in the box's normalized units y = tanh(z) ∈ (−1, 1)
    (so that the target entropy −n_θ does not depend on θ's units). μ starts at θ0 for every s (the
    last layer's weights are zero). Deterministic: the MPC at θ(tanh(μ(s)))."""

    load_by_state_dict = True  # --eval-model loads the network as saved

    def __init__(self, layer: MPCLayer, task: str, hidden: tuple[int, ...], bounds: tuple[str, ...], box_scale: float, env,
                 reference_obs, entropy: str = "noise"):
        super().__init__()
        self.layer, self.task, self.last_success, self.names = layer, task, None, layer.mpc.theta_names
        self.entropy = entropy
        lo, hi = theta_box(layer.mpc, envs.rl_defaults(task).positive, bounds, box_scale)
        self.register_buffer("theta_lo", torch.as_tensor(lo, dtype=torch.float64))
        self.register_buffer("theta_hi", torch.as_tensor(hi, dtype=torch.float64))
        n_obs, n_theta = int(np.prod(env.observation_space.shape)), layer.mpc.n_theta
        self.register_buffer("input_mean", torch.zeros(n_obs))
        self.register_buffer("input_std", torch.ones(n_obs))
        self.register_buffer("reference_obs", torch.as_tensor(reference_obs, dtype=torch.float32))  # theta_by_name's s
        width = hi - lo
        y0 = np.divide(2.0 * (np.asarray(layer.mpc.theta) - lo), width, out=np.ones_like(width), where=width > 0) - 1.0
        mean0 = atanh_inside(torch.as_tensor(y0, dtype=torch.float32))
        sizes = [n_obs, *hidden]
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.fc_mean = nn.Linear(sizes[-1], n_theta) if hidden else None
        if hidden:
            with torch.no_grad():
                self.fc_mean.weight.zero_()
                self.fc_mean.bias.copy_(mean0)
        else:
            self.global_mean = nn.Parameter(mean0)
        self.log_std_raw = nn.Parameter(torch.zeros(n_theta))

    def mean(self, obs):
        """μ(s) (B, n_θ) in pre-tanh units."""
        if self.fc_mean is None:
            return self.global_mean.expand(obs.shape[0], -1)
        x = (obs.to(self.log_std_raw.dtype) - self.input_mean) / self.input_std
        for layer in self.hidden:
            x = F.relu(layer(x))
        return self.fc_mean(x)

    def to_theta(self, y):
        """y ∈ [−1, 1] (B, n_θ) -> θ in the box, float64."""
        return self.theta_lo + (self.theta_hi - self.theta_lo) * (y.double() + 1.0) / 2.0

    def forward(self, obs, warm_starts=None):
        return self.solve(obs, self.to_theta(torch.tanh(self.mean(obs))), warm_starts).float()

    def get_action(self, obs, warm_starts=None, noise=None):
        """(a, log π(θ|s)): θ sampled (reparameterized), a = u0*(s; θ)."""
        mean = self.mean(obs)
        y, log_prob = squashed_gaussian(mean, log_std_of(self.log_std_raw).expand_as(mean), noise, self.entropy)
        return self.solve(obs, self.to_theta(y), warm_starts).to(mean.dtype), log_prob

    def theta_by_name(self) -> dict[str, float]:
        """θ of the distribution's mean at the reference observation (the first evaluation episode's
        first; any observation if the mean is global)."""
        with torch.no_grad():
            theta = self.to_theta(torch.tanh(self.mean(self.reference_obs[None])))[0]
        return dict(zip(self.names, theta.numpy().tolist()))

    def project(self):
        pass

    def guarded_parameters(self) -> list[nn.Parameter]:
        """The parameters of the mean μ(s) (what the θ guard puts back)."""
        return [p for name, p in self.named_parameters() if name != "log_std_raw" and not name.startswith("layer.")]

    def policy_groups(self, theta_lr: float, policy_lr: float) -> list[dict]:
        """The optimizer's parameter groups, the decayed one (the mean's) first."""
        return [{"params": self.guarded_parameters(), "lr": policy_lr}, {"params": [self.log_std_raw], "lr": policy_lr}]


def build_actor(args: Args, env):
    """(actor, None): SAC has no target actor."""
    if args.actor == "mlp":
        return Actor(env), None
    layer = MPCLayer(make_mpc(args), workers=args.workers or len(os.sched_getaffinity(0)))
    if args.actor == "mpc":
        return MPCActor(layer, args.env, args.theta_transform, args.theta_bounds, env, args.entropy), None
    reference_obs, _ = env.reset(seed=args.eval_seed)
    return ParamActor(layer, args.env, args.param_net_hidden, args.theta_bounds, args.param_box_scale, env,
                      reference_obs, args.entropy), None


def validate(args: Args):
    """Exits with one line naming the first bad argument (rl_common.validate_args; SAC's own checks last)."""
    validate_args(args, [("--policy-lr", args.policy_lr > 0, "> 0"),
                         ("--q-lr", args.q_lr > 0, "> 0"),
                         ("--target-network-frequency", args.target_network_frequency >= 1, "≥ 1"),
                         ("--alpha", args.alpha > 0, "> 0"),
                         ("--param-box-scale", args.param_box_scale > 1, "> 1"),
                         ("--param-net-hidden", all(n >= 1 for n in args.param_net_hidden), "sizes ≥ 1")])


def main(args: Args, stop_after: int | None = None) -> TrainResult | EvalResult:
    """Trains (or --eval-model evaluates, --resume continues a run). stop_after: a test hook, the
    run stops after this many env steps (or the vector step that reaches them) as on SIGINT."""
    validate(args)  # before anything is created
    if args.eval_model is not None:
        return evaluate_saved_model(args.eval_model, args.eval_episodes, args.eval_seed, SCRIPT, Args, make_env, build_actor)
    checkpoint = None
    if args.resume is not None:  # the run's own arguments, and its state at the checkpoint's step
        checkpoint = load_checkpoint(args.resume.rstrip("/"), SCRIPT, Args)
        args = saved_args(checkpoint, Args, resume=args.resume.rstrip("/"))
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

    try:
        actor, _ = build_actor(args, eval_env)
    except ValueError as e:  # --learn or --theta-bounds names that the MPC does not have
        raise SystemExit(f"error: {e}" if str(e).startswith("--") else f"error: --learn: {e}") from None
    mpc = actor.mpc  # None: the MLP actor
    # the MPC actors act (sampling) from the first step and learn from actor_starts; the MLP actor
    # acts at random until learning_starts and learns from there (CleanRL)
    random_until, actor_starts = (0, max(args.actor_starts, args.learning_starts)) if mpc is not None \
        else (args.learning_starts, args.learning_starts)
    theta_lr_decay = args.theta_lr_decay and mpc is not None
    qf1 = SoftQNetwork(eval_env)
    qf2 = SoftQNetwork(eval_env)
    qf1_target = SoftQNetwork(eval_env)
    qf2_target = SoftQNetwork(eval_env)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_optimizer = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr)
    groups = actor.parameters() if mpc is None else actor.policy_groups(args.theta_lr, args.policy_lr)
    actor_optimizer = (THETA_OPTIMIZERS[args.theta_optimizer] if args.actor == "mpc" else torch.optim.Adam)(groups, lr=args.policy_lr)
    decayed_lr = actor_optimizer.param_groups[0]["lr"]

    # Automatic entropy tuning (α starts at --alpha; CleanRL starts at 1)
    n_dist = mpc.n_theta if args.actor == "mpc-param" else int(np.prod(eval_env.action_space.shape))
    target_entropy = -float(n_dist) if args.target_entropy is None else args.target_entropy
    log_alpha = torch.tensor([math.log(args.alpha)], requires_grad=True)
    alpha = log_alpha.exp().item()
    a_optimizer = torch.optim.Adam([log_alpha], lr=args.q_lr)
    networks = {"actor": actor, "qf1": qf1, "qf2": qf2, "qf1_target": qf1_target, "qf2_target": qf2_target}
    optimizers = {"q_optimizer": q_optimizer, "actor_optimizer": actor_optimizer, "a_optimizer": a_optimizer}
    # the θ guard (mpc_td3.py's): validates θ (mpc-param: μ(s)) and puts back the best validated one
    guard = ValidationGuard(actor, None, actor_optimizer, make_env(args), args.validation_episodes,
                            args.validation_seed) if args.validation_episodes and mpc is not None else None

    # the run folder: TensorBoard events, evaluations, checkpoints with the networks saved here
    run = RunFolder(SCRIPT, args, checkpoint, actor, critics={"qf1": qf1, "qf2": qf2})
    writer = run.writer
    stats = MPCStats(mpc, writer)  # MPC solves, failures, degenerate gradients; seconds per phase
    stats.report_solver(new_run=checkpoint is None)
    timers = stats.timers
    episodes = Episodes(K)  # the training episodes' returns and lengths
    rb = ReplayBuffer(min(args.buffer_size, max(args.total_timesteps, 1)), eval_env.observation_space.shape[0],
                      eval_env.action_space.shape[0], mpc)

    def training_state() -> dict:
        """Everything the next step reads (the checkpoints are written at the end of a vector step)."""
        return {
            "networks": {name: net.state_dict() for name, net in networks.items()},
            "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()},
            "log_alpha": log_alpha.detach().clone(),
            "replay_buffer": rb.state_dict(), **envs_state(rng, train_envs, obs, autoreset, warm_starts, pending),
            **stats.state_dict(), **run.state_dict(), **episodes.state_dict(),
            **({"guard": guard.state_dict()} if guard is not None else {}),
            "actor_loss": actor_loss.item(), "alpha_loss": alpha_loss.item(), "wall_time": time.time() - start_time,
        }

    if checkpoint is None:
        run.add_evaluation(0, *evaluate(actor, eval_env, args.eval_episodes, args.eval_seed))  # the untrained actor
        if guard is not None:
            guard.check_and_log(writer, 0)  # θ0: the best validated θ so far
        start_time = time.time()

        # TRY NOT TO MODIFY: start the game
        obs, _ = train_envs.reset(seed=args.seed)
        warm_starts, pending = [None] * K, [None] * K  # per env: the MPC's, the transition waiting for it
        autoreset = np.zeros(K, dtype=bool)  # these envs reset at the next step (their episode ended)
        actor_loss, alpha_loss = torch.zeros(()), torch.zeros(())
    else:  # --resume: the state at the end of step start_step - 1
        state = checkpoint["resume"]
        for name, net in networks.items():
            net.load_state_dict(state["networks"][name])
        with torch.no_grad():
            log_alpha.copy_(state["log_alpha"])
        for name, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        alpha = log_alpha.exp().item()
        rb.load_state_dict(state["replay_buffer"])
        obs, autoreset, warm_starts, pending = restore_envs(state, rng, train_envs, args.seed, run.dir)
        stats.load_state_dict(state)
        run.load_state_dict(state)
        episodes.load_state_dict(state)
        if guard is not None:
            guard.load_state_dict(state["guard"])
        actor_loss, alpha_loss = torch.tensor(state["actor_loss"]), torch.tensor(state["alpha_loss"])
        start_time = time.time() - state["wall_time"]
        print(f"{run.name}: resumed at step {run.start_step} of {args.total_timesteps}")
    _, eval_return, _ = run.evaluations[-1]
    # SIGINT/SIGTERM: a step still running INTERRUPT_AFTER_S later has its solves interrupted (a hung solve)
    stop, global_step = stop_on_signals(stats.interrupt), run.start_step
    progress = PhaseProgress(run.name, training_phases(args.total_timesteps, args.learning_starts, actor_starts, mpc is not None))
    progress.set_postfix(eval=f"{eval_return:.4g}")
    midpoint = (action_low + action_high) / 2.0  # the action of the envs that reset (ignored)
    while global_step < args.total_timesteps:
        # ALGO LOGIC: put action logic here. The envs that reset at this step take no action; the
        # others' actions are one batch solve (at the last step only as many as total_timesteps needs)
        t0 = time.perf_counter()
        acting = np.flatnonzero(~autoreset)[: args.total_timesteps - global_step]
        actions, sols = np.tile(midpoint, (K, 1)), [None] * K
        if acting.size and global_step < random_until:
            actions[acting] = train_envs.action_space.sample()[acting]
        elif acting.size:
            with torch.no_grad():
                batch, _ = actor.get_action(torch.as_tensor(obs[acting]), warm_starts=[warm_starts[i] for i in acting])
                actions[acting] = batch.double().numpy().clip(action_low, action_high)
            store_pending(rb, pending, sols, acting, actor.last_solutions)  # the transitions waiting for s'
            stats.count_solves(actor.last_solutions)
            if any_multiple(global_step, acting.size, LOG_EVERY):
                stats.log_solve(global_step, sols[acting[0]])
        t1 = time.perf_counter()
        timers["action_solve"] += t1 - t0

        # TRY NOT TO MODIFY: execute the game and log data.
        next_obs, rewards, terminations, truncations, infos = train_envs.step(actions)
        timers["env_step"] += time.perf_counter() - t1

        # TRY NOT TO MODIFY: save data to replay buffer; the MPC's Solution at s warm-starts the
        # actor update on s, the one at s' the critic target's solve. The MPC solves at s' in the
        # next step (so the transition waits as `pending`), or here if the episode ends (one batch
        # solve). The envs that reset at this step made no transition: nothing is stored for them.
        ended = [i for i in acting if terminations[i] or truncations[i]]
        for i in acting:
            warm_starts[i] = mpc.shift(sols[i]) if sols[i] is not None else None
        final_sols = {}
        if mpc is not None and ended:
            t0 = time.perf_counter()
            with torch.no_grad():
                actor.get_action(torch.as_tensor(next_obs[ended]), warm_starts=[warm_starts[i] for i in ended])
            final_sols = dict(zip(ended, actor.last_solutions))
            stats.count_solves(actor.last_solutions)
            timers["action_solve"] += time.perf_counter() - t0
        for j, i in enumerate(acting):
            transition = (obs[i], next_obs[i], actions[i], args.reward_scale * rewards[i], float(terminations[i]), sols[i])
            if sols[i] is None:
                rb.add(*transition, None)
            elif i in final_sols:
                rb.add(*transition, final_sols[i])
            else:
                pending[i] = transition
            episodes.add(i, rewards[i])
            if terminations[i] or truncations[i]:
                episodic_return = episodes.end(i, writer, global_step + j)
                progress.set_postfix(ret=f"{episodic_return:.4g}", eval=f"{eval_return:.4g}")
                warm_starts[i] = None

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
                if isinstance(actor, ParamActor):  # (its mean is θ0 for every s until the actor starts)
                    n_obs = rb.obs.shape[1]
                    actor.input_mean.copy_(torch.as_tensor(inputs[:, :n_obs].mean(axis=0)))
                    actor.input_std.copy_(torch.as_tensor(inputs[:, :n_obs].std(axis=0)).clamp(min=INPUT_STD_MIN))
            if global_step > args.learning_starts:
                t0 = time.perf_counter()
                data_obs, data_actions, data_next_obs, data_rewards, data_dones, rows = rb.sample(args.batch_size, rng)
                with torch.no_grad():
                    if isinstance(actor, MPCActor) and global_step <= actor_starts:
                        # until the actor starts θ = θ0, so u0 at s' is the action already solved there
                        next_u0 = torch.as_tensor(rb.warm["next_sol"]["u0"][rows], dtype=torch.float32)
                        next_state_actions, next_state_log_pi = actor.get_action(data_next_obs, u0=next_u0)
                        valid_targets = torch.as_tensor(rb.warm["next_sol"]["success"][rows])
                    else:
                        next_state_actions, next_state_log_pi = actor.get_action(
                            data_next_obs, warm_starts=rb.warm_starts("next_sol", rows))
                        valid_targets = actor.last_success
                        # the newest solutions start these rows' next solves
                        rb.refresh_warm_starts("next_sol", rows, actor.last_solutions)
                        stats.count_solves(actor.last_solutions)
                    qf1_next_target = qf1_target(data_next_obs, next_state_actions)
                    qf2_next_target = qf2_target(data_next_obs, next_state_actions)
                    min_qf_next_target = torch.min(qf1_next_target, qf2_next_target).view(-1) - alpha * next_state_log_pi
                    next_q_value = data_rewards.flatten() + (1 - data_dones.flatten()) * args.gamma * min_qf_next_target
                t1 = time.perf_counter()
                timers["critic_target_solve"] += t1 - t0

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

                if global_step % args.policy_frequency == 0 and global_step > actor_starts:  # TD3's delayed update
                    for _ in range(args.policy_frequency):  # compensate for the delay (CleanRL)
                        t0 = time.perf_counter()
                        pi, log_pi = actor.get_action(data_obs, warm_starts=rb.warm_starts("sol", rows))
                        rb.refresh_warm_starts("sol", rows, actor.last_solutions)
                        success = actor.last_success
                        t1 = time.perf_counter()
                        min_qf_pi = torch.min(qf1(data_obs, pi), qf2(data_obs, pi)).view(-1)
                        # samples whose MPC solve failed are masked out of the actor (and α) loss
                        actor_loss = masked_mean(alpha * log_pi - min_qf_pi, success)
                        actor_optimizer.zero_grad()
                        actor_loss.backward()
                        if mpc is not None:  # θ's step (mpc-param: the network's): decaying to 0, halved at each put-back
                            actor_optimizer.param_groups[0]["lr"] = theta_learning_rate(
                                decayed_lr, global_step, actor_starts, args.total_timesteps, theta_lr_decay, guard)
                        actor_optimizer.step()
                        actor.project()  # θ back into its bounds
                        if mpc is not None:
                            stats.count_policy_gradients(actor.last_solutions, actor.n_degenerate)
                            timers["actor_solve"] += t1 - t0
                            timers["actor_backward"] += time.perf_counter() - t1
                            timers["actor_updates"] += 1

                        if args.autotune:  # with the log π of this update's sample (no second solve)
                            alpha_loss = masked_mean(-log_alpha.exp() * (log_pi.detach() + target_entropy), success)
                            a_optimizer.zero_grad()
                            alpha_loss.backward()
                            a_optimizer.step()
                            alpha = log_alpha.exp().item()

                # update the target networks
                if global_step % args.target_network_frequency == 0:
                    for param, target_param in zip(qf1.parameters(), qf1_target.parameters()):
                        target_param.data.copy_(args.tau * param.data + (1 - args.tau) * target_param.data)
                    for param, target_param in zip(qf2.parameters(), qf2_target.parameters()):
                        target_param.data.copy_(args.tau * param.data + (1 - args.tau) * target_param.data)

                if global_step % LOG_EVERY == 0:
                    writer.add_scalar("losses/qf1_values", qf1_a_values.mean().item(), global_step)
                    writer.add_scalar("losses/qf2_values", qf2_a_values.mean().item(), global_step)
                    writer.add_scalar("losses/qf1_loss", qf1_loss.item(), global_step)
                    writer.add_scalar("losses/qf2_loss", qf2_loss.item(), global_step)
                    writer.add_scalar("losses/qf_loss", qf_loss.item() / 2.0, global_step)
                    writer.add_scalar("losses/actor_loss", actor_loss.item(), global_step)
                    writer.add_scalar("losses/alpha", alpha, global_step)
                    writer.add_scalar("charts/SPS", int(global_step / (time.time() - start_time)), global_step)
                    if args.autotune:
                        writer.add_scalar("losses/alpha_loss", alpha_loss.item(), global_step)
                    if mpc is not None:
                        for k, value in enumerate(log_std_of(actor.log_std_raw.detach()).tolist()):
                            writer.add_scalar(f"losses/log_std_{k}", value, global_step)
                    stats.log(global_step, actor)  # mpc/ and theta/ scalars (none for the MLP actor)
            evaluate_now |= (global_step + 1) % args.eval_frequency == 0 or global_step + 1 == args.total_timesteps
            global_step += 1
            progress.update(global_step - 1)

        if evaluate_now and not stats.interrupted:  # (an interrupted MPC fails every solve)
            t0 = time.perf_counter()
            if guard is not None and global_step > actor_starts:
                guard.check_and_log(writer, global_step)
            eval_return, eval_violation = evaluate(actor, eval_env, args.eval_episodes, args.eval_seed)
            timers["evaluation"] += time.perf_counter() - t0
            run.add_evaluation(global_step, eval_return, eval_violation, training_state)  # checkpoint, CSV, best model
            progress.set_postfix(eval=f"{eval_return:.4g}")
        if stop.is_set() or (stop_after is not None and global_step >= stop_after):  # SIGINT/SIGTERM (or the test hook)
            break
    progress.close()
    release_signals(stop)
    result = run.finish(global_step, start_time, training_state, stats, episodes, progress, rb)  # final checkpoint, summary
    train_envs.close()
    return result


if __name__ == "__main__":
    result = main(tyro.cli(Args))
    if isinstance(result, TrainResult) and result.interrupted:
        sys.exit(130)  # stopped by SIGINT/SIGTERM; the results so far are written
