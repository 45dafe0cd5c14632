"""TD3 (Fujimoto et al. 2018) with a parametric MPC as the actor and MLP critics.

CleanRL's td3_continuous_action.py, with the actor π_θ(s) = u0*(s; θ) of an MPC
(mpc_core.MPCLayer): θ is the actor's parameter and the actor loss −Q1(s, π_θ(s)) is
backpropagated through the MPC by its policy sensitivity (one adjoint solve per sample).
The target actor is the same MPC at the Polyak average θ' of θ. `--actor mlp` runs the same
algorithm with CleanRL's MLP actor as a baseline. What this file shares with mpc_ddpg.py besides
the algorithm (evaluation, saving and loading, --resume, the MPC statistics) is in rl_common.py.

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
from rl_common import (BoundedTheta, Episodes, EvalResult, MLPPolicy, MPCLayerPolicy, MPCStats, RunFolder, TargetMPCActor,
                       TrainResult, ValidationGuard, envs_state, evaluate, evaluate_saved_model, load_checkpoint, masked_mean,
                       restore_envs, saved_args, THETA_OPTIMIZERS, theta_learning_rate, validate_args, with_task_defaults)
from training_support import PhaseProgress, ReplayBuffer, any_multiple, make_training_envs, store_pending, training_phases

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
    """decay the MPC actor's learning rate linearly to 0 (None: the task's; measured: docs/defaults.md#theta-lr-decay)"""
    theta_optimizer: Literal["adam", "shared-scale-adam"] | None = None
    """the optimizer of the MPC actor's raw θ: Adam, or Adam with one scale per θ tensor, which steps along the
    averaged gradient (None: the task's RL_DEFAULTS.theta_optimizer; measured: docs/defaults.md#theta-optimizer)"""
    buffer_size: int | None = None
    """the replay memory buffer size (None: the task's RL_DEFAULTS.buffer_size; measured: docs/defaults.md#buffer-size)"""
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
    """timestep to start the MPC actor's updates, θ = θ0 until then (measured: docs/defaults.md#actor-starts)"""
    policy_frequency: int = 2
    """the frequency of training policy (delayed)"""
    target_policy_noise: float | None = None
    """the scale of the target policy smoothing noise (None: the task's RL_DEFAULTS.target_policy_noise, CleanRL's
    0.2 but on linear_system 0; measured: docs/defaults.md#target-policy-noise)"""
    noise_clip: float = 0.5
    """noise clip parameter of the Target Policy Smoothing Regularization"""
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
    """MPC actor: validation episodes at each evaluation once the actor learns; a θ that validates worse
    than the best so far is put back to it and the θ step halves (0: none; None: the task's default;
    measured: docs/defaults.md#validation-episodes)"""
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


class Actor(MLPPolicy):
    """CleanRL's deterministic MLP actor, tanh-scaled to the action bounds. It answers the MPC
    actor's interface (rl_common.Policy) trivially: no MPC, no Solutions, no θ."""

    def __init__(self, env):
        super().__init__()
        self.fc1 = nn.Linear(np.prod(env.observation_space.shape), 256)
        self.fc2 = nn.Linear(256, 256)
        self.fc_mu = nn.Linear(256, np.prod(env.action_space.shape))
        self.register_buffer("action_scale", torch.tensor((env.action_space.high - env.action_space.low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((env.action_space.high + env.action_space.low) / 2.0, dtype=torch.float32))

    def forward(self, x, warm_starts=None):
        x = F.relu(self.fc1(x.float()))
        x = F.relu(self.fc2(x))
        x = torch.tanh(self.fc_mu(x))
        self.record_batch(x.shape[0])
        return x * self.action_scale + self.action_bias


class MPCActor(MPCLayerPolicy, BoundedTheta):
    """π_θ(s) = u0*(s; θ), the first action of the MPC at the observation's state.

    θ = transform(theta_raw), the optimizer acts on theta_raw (rl_common.BoundedTheta: the task's
    positive groups, RL_DEFAULTS.positive, through exp or square; --theta-bounds by projection).
    The task's mpc_inputs turns each observation into the MPC's state and stage parameters.
    warm_starts: one Solution per row.
    """

    def __init__(self, layer: MPCLayer, task: str, transform: str, bounds: tuple[str, ...]):
        super().__init__(layer.mpc, envs.rl_defaults(task).positive, transform, bounds)
        self.layer, self.task = layer, task
        self.last_success = None

    def forward(self, obs, warm_starts=None, theta=None):
        states, p_stage = self.mpc_inputs(obs)
        actions = self.layer(states, theta=self.theta() if theta is None else theta, warm_starts=warm_starts,
                             p_stage=p_stage)
        self.last_success = torch.tensor([sol.success for sol in self.layer.last_solutions])
        return actions.float()


def build_actor(args: Args, env):
    """(actor, target actor): the MLP and a copy, or the MPC actor and its Polyak-averaged θ'."""
    if args.actor == "mlp":
        actor = Actor(env)
        target_actor = Actor(env)
        target_actor.load_state_dict(actor.state_dict())
        return actor, target_actor
    actor = MPCActor(MPCLayer(make_mpc(args), workers=args.workers or len(os.sched_getaffinity(0))), args.env, args.theta_transform, args.theta_bounds)
    return actor, TargetMPCActor(actor)


def validate(args: Args):
    """Exits with one line naming the first bad argument (rl_common.validate_args; TD3's own checks last)."""
    validate_args(args, [("--target-policy-noise", args.target_policy_noise is None or args.target_policy_noise >= 0, "≥ 0"),
                         ("--noise-clip", args.noise_clip >= 0, "≥ 0")])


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
    action_scale = torch.as_tensor((action_high - action_low) / 2.0, dtype=torch.float32)

    try:
        actor, target_actor = build_actor(args, eval_env)
    except ValueError as e:  # --learn or --theta-bounds names that the MPC does not have
        raise SystemExit(f"error: {e}" if str(e).startswith("--") else f"error: --learn: {e}") from None
    mpc = actor.mpc  # None: the MLP actor
    # the MPC acts (with noise) from the first step and learns from actor_starts; the MLP actor acts
    # at random until learning_starts and learns from there (CleanRL)
    random_until, actor_starts = (0, max(args.actor_starts, args.learning_starts)) if mpc is not None \
        else (args.learning_starts, args.learning_starts)
    theta_lr_decay = args.theta_lr_decay and mpc is not None
    qf1 = QNetwork(eval_env)
    qf2 = QNetwork(eval_env)
    qf1_target = QNetwork(eval_env)
    qf2_target = QNetwork(eval_env)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_optimizer = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.learning_rate)
    theta_optimizer = torch.optim.Adam if mpc is None else THETA_OPTIMIZERS[args.theta_optimizer]
    actor_optimizer = theta_optimizer(list(actor.parameters()), lr=args.learning_rate if mpc is None else args.theta_lr)
    networks = {"actor": actor, "target_actor": target_actor, "qf1": qf1, "qf2": qf2, "qf1_target": qf1_target, "qf2_target": qf2_target}
    optimizers = {"q_optimizer": q_optimizer, "actor_optimizer": actor_optimizer}
    # the θ guard: validates θ (own env, draws no random numbers) and puts back the best validated one
    guard = ValidationGuard(actor, target_actor, actor_optimizer, make_env(args), args.validation_episodes,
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
            "replay_buffer": rb.state_dict(), **envs_state(rng, train_envs, obs, autoreset, warm_starts, pending),
            **stats.state_dict(), **run.state_dict(), **episodes.state_dict(),
            **({"guard": guard.state_dict()} if guard is not None else {}),
            "actor_loss": actor_loss.item(), "wall_time": time.time() - start_time,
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
        actor_loss = torch.zeros(())
    else:  # --resume: the state at the end of step start_step - 1
        state = checkpoint["resume"]
        for name, net in networks.items():
            net.load_state_dict(state["networks"][name])
        for name, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        rb.load_state_dict(state["replay_buffer"])
        obs, autoreset, warm_starts, pending = restore_envs(state, rng, train_envs, args.seed, run.dir)
        stats.load_state_dict(state)
        run.load_state_dict(state)
        episodes.load_state_dict(state)
        if guard is not None:
            guard.load_state_dict(state["guard"])
        actor_loss, start_time = torch.tensor(state["actor_loss"]), time.time() - state["wall_time"]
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
                batch = actor(torch.as_tensor(obs[acting]), warm_starts=[warm_starts[i] for i in acting])
                batch += torch.normal(0, (action_scale * args.exploration_noise).expand(acting.size, -1))
                actions[acting] = batch.numpy().clip(action_low, action_high)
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
        # actor update on s, the one at s' the target actor. The MPC solves at s' in the next step
        # (so the transition waits as `pending`), or here if the episode ends (one batch solve). The
        # envs that reset at this step made no transition (obs: an episode's last, next_obs: the
        # next episode's first): nothing is stored for them.
        ended = [i for i in acting if terminations[i] or truncations[i]]
        for i in acting:
            warm_starts[i] = mpc.shift(sols[i]) if sols[i] is not None else None
        final_sols = {}
        if mpc is not None and ended:
            t0 = time.perf_counter()
            with torch.no_grad():
                actor(torch.as_tensor(next_obs[ended]), warm_starts=[warm_starts[i] for i in ended])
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
            if global_step > args.learning_starts:
                t0 = time.perf_counter()
                data_obs, data_actions, data_next_obs, data_rewards, data_dones, rows = rb.sample(args.batch_size, rng)
                with torch.no_grad():
                    clipped_noise = (torch.randn_like(data_actions) * args.target_policy_noise).clamp(
                        -args.noise_clip, args.noise_clip
                    ) * action_scale
                    if global_step <= actor_starts:  # (the MPC actor's warm-up; the MLP's actor_starts is learning_starts)
                        # until the actor starts θ' = θ = θ0, so π_θ'(s') is the action already solved at s'
                        next_actions = torch.as_tensor(rb.warm["next_sol"]["u0"][rows], dtype=torch.float32)
                        valid_targets = torch.as_tensor(rb.warm["next_sol"]["success"][rows])
                    else:
                        next_actions = target_actor(data_next_obs, warm_starts=rb.warm_starts("next_sol", rows))
                        valid_targets = target_actor.last_success
                        # the newest solutions start these rows' next solves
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
                if global_step > actor_starts:
                    stats.count_solves(target_actor.last_solutions)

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
                        rb.refresh_warm_starts("sol", rows, actor.last_solutions)
                        t1 = time.perf_counter()
                        # samples whose MPC solve failed are masked out of the actor loss
                        actor_loss = -masked_mean(qf1(data_obs, actor_actions).view(-1), actor.last_success)
                        actor_optimizer.zero_grad()
                        actor_loss.backward()
                        if mpc is not None:  # the θ step: decaying to 0 at the budget, halved at each θ put back
                            actor_optimizer.param_groups[0]["lr"] = theta_learning_rate(
                                args.theta_lr, global_step, actor_starts, args.total_timesteps, theta_lr_decay, guard)
                        actor_optimizer.step()
                        actor.project()  # θ back into its bounds
                        stats.count_policy_gradients(actor.last_solutions, actor.n_degenerate)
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
                        target_actor.polyak_update(actor, args.tau)

                if global_step % LOG_EVERY == 0:
                    writer.add_scalar("losses/qf1_values", qf1_a_values.mean().item(), global_step)
                    writer.add_scalar("losses/qf2_values", qf2_a_values.mean().item(), global_step)
                    writer.add_scalar("losses/qf1_loss", qf1_loss.item(), global_step)
                    writer.add_scalar("losses/qf2_loss", qf2_loss.item(), global_step)
                    writer.add_scalar("losses/qf_loss", qf_loss.item() / 2.0, global_step)
                    writer.add_scalar("losses/actor_loss", actor_loss.item(), global_step)
                    writer.add_scalar("charts/SPS", int(global_step / (time.time() - start_time)), global_step)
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
