"""What mpc_td3.py and mpc_ddpg.py share besides the algorithm, written once.

The scripts keep what a user copies and changes: Args, make_env/make_mpc, the networks, the MLP
and MPC actors and the whole training loop. This module holds the rest:

- the actors' common interface (`Policy`; the MLP actor answers it trivially, so the loop has few
  MLP/MPC branches), the MPC actor's learnable θ with its transform and bounds (`BoundedTheta`,
  the script's MPCActor builds on it) and the target MPC actor at the Polyak average θ'
  (`TargetMPCActor`);
- the argument checks and the task defaults (`validate_args`, `with_task_defaults`);
- the deterministic evaluation and the learning curve (`evaluate`, `write_evaluations`,
  `plot_learning_curve`), and the MPC actor's validation guard (`ValidationGuard`);
- saved models: `save_model` (tensors and plain values only), `load_model` (weights_only=True),
  `saved_args`, `load_checkpoint` (--resume), `evaluate_saved_model` (--eval-model);
- the --resume state of the training envs (`envs_state`, `restore_envs`);
- the MPC statistics and timers with their TensorBoard scalars (`MPCStats`), the training
  episodes' returns (`Episodes`), the run folder with its checkpoints and final summary
  (`RunFolder`), and what main() returns (`TrainResult`, `EvalResult`).

The replay buffer, the vector envs and the progress bars are in training_support.py; the
packing of MPC Solutions, the RNG states, safe loading and the signal handling in checkpointing.py.
"""

import os
import sys
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, fields, replace
from typing import Callable, Protocol

import numpy as np
import torch
import torch.nn as nn
from torch.utils.tensorboard import SummaryWriter

import envs
from checkpointing import load_saved, pack_solutions, rng_states, set_rng_states, unpack_solutions
from mpc_core import MPC, Solution


class Policy(Protocol):
    """What the training loop, the evaluation and the saving read of an actor (MLP or MPC)."""

    mpc: MPC | None
    """the actor's MPC (None: the MLP actor)"""
    last_success: torch.Tensor
    """(B,) bool, of the last call: the rows whose MPC solve succeeded (all True for the MLP)"""
    last_solutions: list[Solution | None]
    """(B,) of the last call: the MPC's Solutions (None for the MLP)"""
    n_degenerate: int
    """degenerate policy gradients (singular/ill-conditioned KKT) of the last backward (0 for the MLP)"""

    def __call__(self, obs: torch.Tensor, warm_starts: list | None = None) -> torch.Tensor:
        """Observations (B, n_obs) -> actions (B, n_act), float32; warm_starts: one Solution or None per row."""

    def project(self) -> None:
        """Puts θ back into its bounds after an optimizer step (nothing for the MLP)."""

    def theta_by_name(self) -> dict[str, float]:
        """θ by entry name ({} for the MLP)."""


def theta_entry_groups(mpc: MPC) -> np.ndarray:
    """The θ group of each entry of the flat θ, (n_θ,) of str (e.g. "A" for the entry A_0_1)."""
    sizes = {name: np.size(value) for name, value in mpc.unflatten(mpc.theta).items()}
    return np.repeat(list(sizes), list(sizes.values()))


def with_theta_bounds(mpc: MPC, bounds: tuple[str, ...], lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Copies of lo, hi (n_θ,) with each 'name=lo,hi' of --theta-bounds set on its θ group or entry;
    ValueError naming a name the MPC does not have."""
    group, lo, hi = theta_entry_groups(mpc), np.array(lo, dtype=float), np.array(hi, dtype=float)
    for bound in bounds:
        name, values = bound.split("=")
        entries = np.flatnonzero((group == name) | (np.array(mpc.theta_names) == name))
        if entries.size == 0:
            raise ValueError(f"--theta-bounds {bound!r}: no θ entry or group named {name!r} in {mpc.theta_names}")
        lo[entries], hi[entries] = (float(v) for v in values.split(","))
    return lo, hi


class MLPPolicy(nn.Module):
    """Base of an MLP actor: it answers the Policy interface trivially (no MPC, no Solutions, no θ)."""

    mpc, n_degenerate = None, 0

    def __init__(self):
        super().__init__()
        self.last_success, self.last_solutions = None, []

    def record_batch(self, batch_size: int) -> None:
        """After a forward: every sample "succeeded" and has no Solution."""
        self.last_success, self.last_solutions = torch.ones(batch_size, dtype=torch.bool), [None] * batch_size

    def project(self) -> None:
        pass

    def theta_by_name(self) -> dict[str, float]:
        return {}

    def polyak_update(self, actor: "MLPPolicy", tau: float) -> None:
        """target ← τ·actor + (1 − τ)·target, parameter by parameter (self is the target)."""
        for param, target_param in zip(actor.parameters(), self.parameters()):
            target_param.data.copy_(tau * param.data + (1 - tau) * target_param.data)


class MPCLayerPolicy:
    """Mixin of an MPC actor that holds `layer` (an MPCLayer) and `task`: the Policy's MPC attributes
    and the task's observation → MPC inputs."""

    @property
    def mpc(self):
        return self.layer.mpc

    @property
    def last_solutions(self):
        return self.layer.last_solutions

    @property
    def n_degenerate(self):
        return self.layer.n_degenerate

    def mpc_inputs(self, obs: torch.Tensor):
        """Observations (B, n_obs) -> the MPC's states (B, nx) and stage parameters (B, N + 1, n) or None."""
        inputs = [envs.mpc_inputs(self.task, row, self.layer.mpc.N) for row in obs.double().numpy()]
        p_stage = None if inputs[0][1] is None else np.stack([p for _, p in inputs])
        return torch.as_tensor(np.stack([state for state, _ in inputs])), p_stage


class SharedScaleAdam(torch.optim.Optimizer):
    """Adam with one second-moment scale per parameter tensor (the mean of g² over its entries)
    instead of one per entry: the step lr·m̂ / (√v̂ + eps) has the direction of the averaged gradient
    m̂, and an RMS length per entry of at most lr, as Adam's. Per-entry Adam divides each entry of θ's
    gradient by its own scale, which turns the step away from the gradient: benchmarks/
    policy_gradient_check.py measured the cosine of Adam's θ step with ∇J at 0.30-0.59 on cartpole
    where the critic's policy gradient had 0.99 (docs/defaults.md#theta-optimizer). A param group
    with shared_scale=False is plain per-entry Adam. State per tensor: step, exp_avg (its shape),
    exp_avg_sq (0-d if shared)."""

    def __init__(self, params, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        if not (lr > 0 and 0 <= betas[0] < 1 and 0 <= betas[1] < 1 and eps >= 0):
            raise ValueError(f"SharedScaleAdam needs lr > 0, betas in [0, 1) and eps >= 0, got {lr}, {betas}, {eps}")
        super().__init__(params, {"lr": lr, "betas": tuple(betas), "eps": eps, "shared_scale": True})

    @torch.no_grad()
    def step(self, closure=None):
        loss = None if closure is None else closure()
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            for p in (p for p in group["params"] if p.grad is not None):
                state = self.state[p]
                square = p.grad.square().mean() if group["shared_scale"] else p.grad.square()
                if not state:
                    state.update(step=torch.zeros((), dtype=torch.float64), exp_avg=torch.zeros_like(p),
                                 exp_avg_sq=torch.zeros_like(square))
                state["step"] += 1
                t = float(state["step"])
                state["exp_avg"].mul_(beta1).add_(p.grad, alpha=1 - beta1)
                state["exp_avg_sq"].mul_(beta2).add_(square, alpha=1 - beta2)
                m_hat = state["exp_avg"] / (1 - beta1**t)
                v_hat = state["exp_avg_sq"] / (1 - beta2**t)
                p.add_(m_hat / (v_hat.sqrt() + group["eps"]), alpha=-group["lr"])
        return loss


# --theta-optimizer: the optimizer of the MPC actor's raw θ (docs/defaults.md#theta-optimizer)
THETA_OPTIMIZERS = {"adam": torch.optim.Adam, "shared-scale-adam": SharedScaleAdam}


class BoundedTheta(nn.Module):
    """The learnable θ of an MPC actor: θ = transform(theta_raw), and the optimizer acts on theta_raw.

    The groups named in `positive` use θ = exp(raw) or θ = raw² (transform "exp" or "square"), the
    others θ = raw. Box bounds 'name=lo,hi' per θ group or entry are kept by projecting raw after
    each optimizer step (project)."""

    def __init__(self, mpc: MPC, positive: tuple[str, ...], transform: str, bounds: tuple[str, ...]):
        super().__init__()
        self.transform, self.names = transform, mpc.theta_names
        self.register_buffer("positive", torch.tensor(np.isin(theta_entry_groups(mpc), positive)))
        lb, ub = with_theta_bounds(mpc, bounds, np.full(mpc.n_theta, -np.inf), np.full(mpc.n_theta, np.inf))
        theta0 = torch.as_tensor(mpc.theta, dtype=torch.float64)
        self.register_buffer("raw_lb", self._raw(torch.as_tensor(lb)))
        self.register_buffer("raw_ub", self._raw(torch.as_tensor(ub)))
        self.theta_raw = nn.Parameter(torch.clamp(self._raw(theta0), self.raw_lb, self.raw_ub))

    def _raw(self, theta):
        if self.transform == "exp":
            positive_raw = torch.log(theta.clamp(min=0.0))
        else:
            positive_raw = torch.sqrt(theta.clamp(min=0.0))
        return torch.where(self.positive, positive_raw, theta)

    def theta(self):
        raw = self.theta_raw
        return torch.where(self.positive, torch.exp(raw) if self.transform == "exp" else raw**2, raw)

    def theta_by_name(self) -> dict[str, float]:
        return dict(zip(self.names, self.theta().detach().numpy().tolist()))

    def guarded_parameters(self) -> list[nn.Parameter]:
        """What the θ guard (ValidationGuard) puts back: the raw θ."""
        return [self.theta_raw]

    def set_theta_by_name(self, theta: dict[str, float]) -> None:
        """θ from a dict entry name -> value (as theta_by_name gives it)."""
        with torch.no_grad():
            self.theta_raw.copy_(self._raw(torch.as_tensor([theta[name] for name in self.names], dtype=torch.float64)))

    def project(self):
        with torch.no_grad():
            self.theta_raw.copy_(torch.clamp(self.theta_raw, self.raw_lb, self.raw_ub))


class TargetMPCActor(nn.Module):
    """The target actor: the same MPC at the Polyak average θ' of the actor's θ."""

    def __init__(self, actor):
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
        return self.actor[0].last_solutions

    def polyak_update(self, actor, tau: float):
        self.theta.mul_(1.0 - tau).add_(tau * actor.theta().detach())


def masked_mean(values, mask):
    """Mean of values over the samples where mask is True (0 if there is none)."""
    return (values * mask).sum() / mask.sum().clamp(min=1)


# the options of mpc_td3.py / mpc_ddpg.py / mpc_sac.py that default (at None) to the task's (envs.TaskDefaults)
TASK_DEFAULT_OPTIONS = ("horizon", "learn", "solver", "theta_bounds", "total_timesteps", "theta_lr", "gamma",
                        "theta_lr_decay", "theta_optimizer", "buffer_size", "validation_episodes")
# task defaults of options only some of the scripts have (mpc_td3.py's target policy smoothing)
SCRIPT_TASK_DEFAULT_OPTIONS = ("target_policy_noise",)
# what a run saved before an option existed trained with (saved_args: --resume and --eval-model read it so)
OPTIONS_BEFORE_THEY_EXISTED = {"theta_optimizer": "adam", "entropy": "squashed"}  # (entropy: mpc_sac.py's)


def with_task_defaults(args):
    """args (of mpc_td3.py, mpc_ddpg.py or mpc_sac.py) with each option of TASK_DEFAULT_OPTIONS, and of
    SCRIPT_TASK_DEFAULT_OPTIONS that the script has, left at None set to the task's default (envs.rl_defaults)."""
    task = envs.rl_defaults(args.env)
    missing = [key for key in TASK_DEFAULT_OPTIONS if not hasattr(args, key)]
    if missing:  # a script's Args must offer every task default (a misspelt field would be skipped silently)
        raise TypeError(f"{type(args).__name__} has no option for the task defaults {missing}")
    options = TASK_DEFAULT_OPTIONS + tuple(key for key in SCRIPT_TASK_DEFAULT_OPTIONS if hasattr(args, key))
    return replace(args, **{key: getattr(task, key) for key in options if getattr(args, key) is None})


def validate_args(args, extra_checks: list[tuple[str, bool, str]] = ()):
    """Checks the arguments of mpc_td3.py / mpc_ddpg.py / mpc_sac.py before anything is created: exits
    with one line naming the first bad argument and its allowed range (extra_checks: the script's own
    (flag, ok, allowed), checked after the shared ones; --learning-rate and --exploration-noise only
    if the script has them). Warns (one line) when the run is too short for the actor to learn."""
    checks = [
        ("--seed", args.seed >= 0, "≥ 0"),
        ("--horizon", args.horizon is None or args.horizon >= 1, "≥ 1"),
        ("--mpc-tol", args.mpc_tol > 0, "> 0"),
        ("--mpc-max-iter", args.mpc_max_iter >= 1, "≥ 1"),
        ("--mpc-time-limit", 0 < args.mpc_time_limit < float("inf"), "> 0 and finite"),
        ("--workers", args.workers is None or args.workers >= 1, "≥ 1"),
        ("--num-envs", args.num_envs >= 1, "≥ 1"),
        ("--total-timesteps", args.total_timesteps is None or args.total_timesteps >= 0, "≥ 0"),
        *([("--learning-rate", args.learning_rate > 0, "> 0")] if hasattr(args, "learning_rate") else []),
        ("--theta-lr", args.theta_lr is None or args.theta_lr > 0, "> 0"),
        ("--theta-optimizer", args.theta_optimizer in (None, *THETA_OPTIMIZERS), f"one of {', '.join(THETA_OPTIMIZERS)}"),
        ("--buffer-size", args.buffer_size is None or args.buffer_size >= 1, "≥ 1"),
        ("--gamma", args.gamma is None or 0 <= args.gamma <= 1, "in [0, 1]"),
        ("--tau", 0 < args.tau <= 1, "in (0, 1]"),
        ("--batch-size", args.batch_size >= 1, "≥ 1"),
        *([("--exploration-noise", args.exploration_noise >= 0, "≥ 0")] if hasattr(args, "exploration_noise") else []),
        ("--learning-starts", args.learning_starts >= 0, "≥ 0"),
        ("--actor-starts", args.actor_starts >= 0, "≥ 0"),
        ("--policy-frequency", args.policy_frequency >= 1, "≥ 1"),
        *([("--validation-episodes", args.validation_episodes is None or args.validation_episodes >= 0, "≥ 0"),
           ("--validation-seed", args.validation_seed >= 0, "≥ 0")] if hasattr(args, "validation_episodes") else []),
        ("--reward-scale", args.reward_scale > 0, "> 0"),
        ("--eval-frequency", args.eval_frequency >= 1, "≥ 1"),
        ("--eval-episodes", args.eval_episodes >= 1, "≥ 1"),
        *extra_checks,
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
    starts, flag = (max(args.actor_starts, args.learning_starts), "--actor-starts") if args.actor != "mlp" \
        else (args.learning_starts, "--learning-starts")
    if args.eval_model is None and 0 < total <= starts + 1:  # the actor updates at steps > starts
        print(f"warning: --total-timesteps {total} ≤ {flag} {starts} + 1: the {args.actor.upper()} actor is never "
              f"updated, the run evaluates its initial policy", file=sys.stderr)


def evaluate(actor: Policy, env, episodes: int, seed: int) -> tuple[float, float]:
    """Deterministic episodes (no noise) on env seeds seed, seed + 1, ...: the mean return and the mean
    summed constraint violation. The MPC is warm-started from its shifted last solution."""
    returns, violations = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        warm_start, episodic_return, violation, done = None, 0.0, 0.0, False
        while not done:
            with torch.no_grad():
                action = actor(torch.as_tensor(obs[None]), warm_starts=[warm_start]).double().numpy()[0]
            (sol,) = actor.last_solutions
            warm_start = None if sol is None else actor.mpc.shift(sol)
            obs, reward, termination, truncation, info = env.step(action)
            episodic_return += reward
            violation += info["constraint_violation"]
            done = termination or truncation
        returns.append(episodic_return)
        violations.append(violation)
    return float(np.mean(returns)), float(np.mean(violations))


class ValidationGuard:
    """Keeps the MPC actor's θ at least as good, on validation episodes, as the best θ it has validated.

    At each check (the run's evaluations once the actor learns) the actor is run on `episodes`
    deterministic validation episodes, env seeds seed, seed + 1, ... (other than the evaluation's,
    which stay unseen by the run). A θ that validates worse than the best so far is put back to that
    θ (the target actor's θ' too, the optimizer's moments cleared) and the θ step size halves
    (`step_scale`, which the training loop multiplies into the θ learning rate). The first check,
    before the actor moves, validates θ0: the run never ends on a θ that validates worse than the
    MPC it was given. Why: the critic's policy gradient turns against the return once the MPC has
    improved, also with a critic refitted at fixed θ (docs/defaults.md#validation-episodes).
    target_actor: the actor whose θ' follows θ (TD3, DDPG), None without one (SAC)."""

    def __init__(self, actor, target_actor, optimizer, env, episodes: int, seed: int):
        self.actor, self.target_actor, self.optimizer = actor, target_actor, optimizer
        self.env, self.episodes, self.seed = env, episodes, seed
        self.guarded = actor.guarded_parameters()  # raw θ (BoundedTheta); mpc_sac.py's mpc-param: the mean network
        self.best_return, self.best_parameters = -float("inf"), [p.detach().clone() for p in self.guarded]
        self.reverts = 0  # θ put back so often

    @property
    def step_scale(self) -> float:
        """The factor on the θ learning rate: halved at each put-back."""
        return 0.5**self.reverts

    def check(self) -> tuple[float, bool]:
        """Validates the actor's θ: (its mean validation return, whether θ was put back)."""
        value, _ = evaluate(self.actor, self.env, self.episodes, self.seed)
        if value >= self.best_return:
            self.best_return, self.best_parameters = value, [p.detach().clone() for p in self.guarded]
            return value, False
        with torch.no_grad():
            for p, best in zip(self.guarded, self.best_parameters):
                p.copy_(best)
            if self.target_actor is not None:
                self.target_actor.theta.copy_(self.actor.theta().detach())
        self.optimizer.state.clear()
        self.reverts += 1
        return value, True

    def check_and_log(self, writer, step: int) -> bool:
        """check(), its validation return and whether θ was put back written to TensorBoard at `step`
        (eval/validation_return, eval/theta_put_back); returns whether θ was put back."""
        validation_return, put_back = self.check()
        writer.add_scalar("eval/validation_return", validation_return, step)
        writer.add_scalar("eval/theta_put_back", float(put_back), step)
        return put_back

    def state_dict(self) -> dict:
        """(step_scale follows from reverts; it is written for a reader of the checkpoint)"""
        return {"best_return": self.best_return, "best_parameters": [p.clone() for p in self.best_parameters],
                "reverts": self.reverts, "step_scale": self.step_scale}

    def load_state_dict(self, state: dict):
        # (checkpoints written before the guard covered mpc-param's network hold θ raw as best_theta_raw)
        best = state["best_parameters"] if "best_parameters" in state else [state["best_theta_raw"]]
        self.best_return, self.best_parameters = state["best_return"], [p.clone() for p in best]
        self.reverts = state["reverts"]


def theta_learning_rate(theta_lr: float, step: int, actor_starts: int, total_timesteps: int, decay: bool,
                        guard: ValidationGuard | None) -> float:
    """The θ step's learning rate at env step `step`: theta_lr, decaying linearly to 0 at the budget if
    `decay` (from actor_starts), times the guard's step_scale (halved at each θ put back)."""
    remaining = 1.0 - (step - actor_starts) / max(total_timesteps - actor_starts, 1)
    return theta_lr * (max(remaining, 0.0) if decay else 1.0) * (guard.step_scale if guard is not None else 1.0)


def write_evaluations(path: str, evaluations: list[tuple[int, float, float]]):
    np.savetxt(path, np.array(evaluations), delimiter=",", header="step,eval_return,eval_violation", comments="")


def plot_learning_curve(path: str, evaluations: list[tuple[int, float, float]], label: str, untrained: str):
    """Evaluation return and constraint violation vs env steps; the step-0 evaluation (the untrained
    policy) as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, returns, violations = (np.array(column) for column in zip(*evaluations))
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    for ax, values, ylabel in ((axes[0], returns, "eval return"), (axes[1], violations, "constraint violation")):
        ax.plot(steps, values, "o-", color="C0", label=label)
        ax.axhline(values[0], color="k", linestyle="--", linewidth=0.8, label=untrained)
        ax.set_ylabel(ylabel)
        ax.grid(True)
    axes[0].legend()
    axes[1].set_xlabel("env steps")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def save_model(path: str, script: str, args, actor: Policy, step: int | None = None, resume: dict | None = None,
               **critics):
    """θ (by name), the args, the env steps done and the state dicts, and for a checkpoint the
    training state that --resume reads; only tensors and plain values (dict, list, str, float,
    int, bool, None), so that load_model can read it with weights_only=True."""
    plain_args = {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(args).items()}
    extra = {} if resume is None else {"resume": resume}
    torch.save({"script": script, "args": plain_args, "step": step, "theta": actor.theta_by_name(),
                "actor": actor.state_dict(), **{name: critic.state_dict() for name, critic in critics.items()}, **extra},
               path + ".tmp")
    os.replace(path + ".tmp", path)  # a kill while writing leaves the previous file whole


def load_model(path: str, script: str, args_class: type, flag: str = "--eval-model") -> dict:
    """A model saved by `script`.py's save_model, read with weights_only=True (a pickle that would
    run code is rejected, not executed). Any other file exits with one line naming the problem."""
    checkpoint = load_saved(path, flag, script)
    unknown = set(checkpoint.get("args", {})) - {f.name for f in fields(args_class)}
    if unknown or not {"args", "theta", "actor"} <= set(checkpoint):
        raise SystemExit(f"error: {flag} {path}: a {script}.py model of another version (unknown args {sorted(unknown)})")
    return checkpoint


def saved_args(checkpoint: dict, args_class: type, **changes):
    """The saved model's arguments as an args_class (lists back to tuples), with changes; an option
    the model was saved without takes OPTIONS_BEFORE_THEY_EXISTED's value (what it trained with)."""
    known = {f.name for f in fields(args_class)}
    before = {key: value for key, value in OPTIONS_BEFORE_THEY_EXISTED.items() if key in known}
    return args_class(**{**before, **{key: tuple(value) if isinstance(value, list) else value
                                      for key, value in checkpoint["args"].items()}, **changes})


def load_checkpoint(run_dir: str, script: str, args_class: type) -> dict:
    """The checkpoint of an interrupted run of `script`.py, with its training state."""
    if not os.path.isdir(run_dir):
        raise SystemExit(f"error: --resume {run_dir}: no such run folder")
    checkpoint = load_model(os.path.join(run_dir, "checkpoint.cleanrl_model"), script, args_class, "--resume")
    if not isinstance(checkpoint.get("resume"), dict) or "autoreset" not in checkpoint["resume"]:
        raise SystemExit(f"error: --resume {run_dir}: its checkpoint has no training state (written by an older version)")
    return checkpoint


@dataclass
class EvalResult:
    """What main() returns with --eval-model."""

    eval_return: float
    """mean return of the deterministic evaluation episodes"""
    eval_violation: float
    """mean summed constraint violation per episode"""
    theta: dict[str, float]
    """the model's θ by entry name ({} for an MLP actor)"""


def evaluate_saved_model(path: str, episodes: int, seed: int, script: str, args_class: type,
                         make_env: Callable, build_actor: Callable) -> EvalResult:
    """--eval-model: the saved model's actor, built by the script's make_env and build_actor from
    the model's own arguments, on `episodes` deterministic episodes from env seed `seed`."""
    checkpoint = load_model(path, script, args_class)
    saved = with_task_defaults(saved_args(checkpoint, args_class, eval_model=None, resume=None, eval_episodes=episodes,
                                          eval_seed=seed))
    env = make_env(saved)
    actor, _ = build_actor(saved, env)
    if actor.mpc is not None and not getattr(actor, "load_by_state_dict", False):  # θ by name (the MPC's layer holds no weights)
        actor.set_theta_by_name(checkpoint["theta"])
    else:
        actor.load_state_dict(checkpoint["actor"])
    eval_return, eval_violation = evaluate(actor, env, saved.eval_episodes, saved.eval_seed)
    print(f"{path}: eval return {eval_return:.4f} over {saved.eval_episodes} episodes, constraint violation {eval_violation:.4g}")
    return EvalResult(eval_return, eval_violation, actor.theta_by_name())


def envs_state(rng: np.random.Generator, train_envs, obs, autoreset, warm_starts: list, pending: list) -> dict:
    """The training envs' part of the --resume state: the RNG states, the observations, which envs
    reset next, each env's episode so far (replayed by restore_envs), the MPC's warm starts and the
    transitions waiting for their s' solve (tensors and plain values)."""
    return {
        "rng": rng_states(rng, train_envs), "obs": torch.as_tensor(obs), "autoreset": torch.as_tensor(autoreset),
        "episode_rng": list(train_envs.get_attr("episode_rng")),
        "episode_actions": [[torch.as_tensor(a) for a in actions] for actions in train_envs.get_attr("episode_actions")],
        "warm_starts": pack_solutions(warm_starts),
        "pending": [None if p is None else {"transition": [torch.as_tensor(np.asarray(x)) for x in p[:5]],
                                            "sol": pack_solutions([p[5]])} for p in pending],
    }


def restore_envs(state: dict, rng: np.random.Generator, train_envs, seed: int, run_dir: str):
    """Brings new training envs and the RNGs to the state of envs_state: returns (obs, autoreset,
    warm_starts, pending)."""
    train_envs.reset(seed=seed)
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
    return obs, autoreset, warm_starts, pending


class MPCStats:
    """The MPC actor's counts over a run (solves, failures, time-outs and non-finite evaluations,
    degenerate policy gradients) and the seconds per phase of the loop (timers, for either actor),
    their TensorBoard scalars and their --resume state. With the MLP actor (mpc None) the counts
    stay 0 and no mpc/ or theta/ scalar is written."""

    def __init__(self, mpc: MPC | None, writer: SummaryWriter):
        self.mpc, self.writer = mpc, writer
        self.timers = defaultdict(float)  # seconds per phase, summed over the run ("actor_updates": a count)
        self.solves = self.failures = 0
        self.degenerate = self.degenerate_interval = self.policy_gradients = 0  # (MPCLayer.n_degenerate)

    def report_solver(self, new_run: bool):
        """Prints the MPC's solver and why it was chosen (and logs it as text in a new run)."""
        if self.mpc is not None:
            print(f"MPC solver: {self.mpc.solver} ({self.mpc.solver_reason})")
            if new_run:
                self.writer.add_text("mpc/solver", f"{self.mpc.solver}: {self.mpc.solver_reason}")

    def count_solves(self, sols: list[Solution | None]):
        """Counts the solves and failures among sols (None: no solve)."""
        done = [sol for sol in sols if sol is not None]
        self.solves, self.failures = self.solves + len(done), self.failures + sum(not sol.success for sol in done)

    def count_policy_gradients(self, sols: list[Solution | None], n_degenerate: int):
        """An actor update's solves, its policy gradients (one per MPC solve) and the degenerate ones among them."""
        self.count_solves(sols)
        self.policy_gradients += sum(sol is not None for sol in sols)
        self.degenerate_interval += n_degenerate
        self.degenerate += n_degenerate

    def log_solve(self, step: int, sol: Solution | None):
        """One action solve's time and iterations (mpc/solve_time, mpc/iterations)."""
        if sol is not None:
            self.writer.add_scalar("mpc/solve_time", sol.solve_time, step)
            self.writer.add_scalar("mpc/iterations", sol.iterations, step)

    def log(self, step: int, actor: Policy):
        """The counts so far, the degenerate gradients since the last call and θ (mpc/, theta/)."""
        if self.mpc is None:
            return
        writer, timers = self.writer, self.timers
        writer.add_scalar("mpc/failures", self.failures, step)
        writer.add_scalar("mpc/timeouts", self.mpc.solve_timeouts, step)  # (within the failures)
        writer.add_scalar("mpc/nonfinite", self.mpc.solve_nonfinite, step)
        # degenerate policy gradients (singular/ill-conditioned KKT) since the last log
        writer.add_scalar("mpc/degenerate_gradients", self.degenerate_interval, step)
        self.degenerate_interval = 0
        writer.add_scalar("mpc/failure_rate", self.failures / max(self.solves, 1), step)
        writer.add_scalar("mpc/sensitivity_time", actor.layer.last_sensitivity_time, step)
        writer.add_scalar("mpc/batch_solve_time", timers["actor_solve"] / max(timers["actor_updates"], 1), step)
        for name, value in actor.theta_by_name().items():
            writer.add_scalar(f"theta/{name}", value, step)

    @property
    def timeouts(self) -> int:
        return 0 if self.mpc is None else self.mpc.solve_timeouts

    @property
    def nonfinite(self) -> int:
        return 0 if self.mpc is None else self.mpc.solve_nonfinite

    @property
    def interrupted(self) -> bool:
        """The MPC was interrupted (after SIGINT/SIGTERM): its solves fail from then on."""
        return self.mpc is not None and self.mpc.interrupted

    @property
    def interrupt(self) -> Callable[[], None] | None:
        """What stop_on_signals calls on a step that hangs after a signal (None: nothing to interrupt)."""
        return None if self.mpc is None else self.mpc.interrupt

    def ms_per_step(self, steps: int) -> dict[str, float]:
        return {key: 1e3 * value / max(steps, 1) for key, value in self.timers.items() if key != "actor_updates"}

    def state_dict(self) -> dict:
        return {"timers": dict(self.timers), "solves": self.solves, "failures": self.failures,
                "degenerate": self.degenerate, "solve_timeouts": self.timeouts, "solve_nonfinite": self.nonfinite,
                "degenerate_interval": self.degenerate_interval, "policy_gradients": self.policy_gradients}

    def load_state_dict(self, state: dict):
        self.timers.update(state["timers"])
        self.solves, self.failures, self.degenerate = state["solves"], state["failures"], state["degenerate"]
        if self.mpc is not None:  # (checkpoints from before the time limit have no counts)
            self.mpc.solve_timeouts = state.get("solve_timeouts", 0)
            self.mpc.solve_nonfinite = state.get("solve_nonfinite", 0)
        self.degenerate_interval, self.policy_gradients = state["degenerate_interval"], state["policy_gradients"]


class Episodes:
    """The return and length of each training env's current episode, and the returns of the
    finished episodes in the order they ended."""

    def __init__(self, num_envs: int):
        self.returns, self.lengths, self.finished = np.zeros(num_envs), np.zeros(num_envs, dtype=int), []

    def add(self, i: int, reward: float):
        self.returns[i] += reward
        self.lengths[i] += 1

    def end(self, i: int, writer: SummaryWriter, step: int) -> float:
        """Env i's episode ended at `step`: logs its return and length, returns the return."""
        episodic_return = self.returns[i]
        writer.add_scalar("charts/episodic_return", episodic_return, step)
        writer.add_scalar("charts/episodic_length", self.lengths[i], step)
        self.finished.append(float(episodic_return))
        self.returns[i], self.lengths[i] = 0.0, 0
        return episodic_return

    def state_dict(self) -> dict:
        return {"episode_returns": self.finished, "episodic_return": self.returns.tolist(),
                "episodic_length": self.lengths.tolist()}

    def load_state_dict(self, state: dict):
        self.finished = state["episode_returns"]
        self.returns, self.lengths = np.array(state["episodic_return"]), np.array(state["episodic_length"])


@dataclass
class TrainResult:
    """What main() of mpc_td3.py and mpc_ddpg.py returns after a training run (also an interrupted one)."""

    run_name: str
    """the run folder's name: runs/<run_name>"""
    outputs: dict[str, str]
    """every file and folder the run wrote: what it is -> path (printed at the end)"""
    interrupted: bool
    """the run stopped (SIGINT/SIGTERM, or main's stop_after) before total_timesteps; --resume continues it"""
    steps: int
    """env transitions done (summed over the training envs)"""
    evaluations: list[tuple[int, float, float]]
    """the learning curve: (env steps, mean return, mean constraint violation) per evaluation, from step 0"""
    eval_return: float
    """the last evaluation's mean return"""
    eval_violation: float
    """the last evaluation's mean summed constraint violation per episode"""
    untrained_eval_return: float
    """the step-0 evaluation's mean return (the untrained actor)"""
    untrained_eval_violation: float
    """the step-0 evaluation's mean constraint violation"""
    episode_returns: list[float]
    """the return of each finished training episode (with exploration noise), in the order they ended"""
    solves: int
    """MPC solves of the run: actions, target actions and actor updates (0 for the MLP actor)"""
    failures: int
    """failed MPC solves among them (their samples are masked out of the losses)"""
    timeouts: int
    """solves that reached --mpc-time-limit (within the failures)"""
    nonfinite: int
    """solves with a non-finite evaluation (within the failures)"""
    degenerate_gradients: int
    """policy gradients through a singular or ill-conditioned KKT system"""
    policy_gradients: int
    """policy gradients of the actor updates (one per sample, MPC actor only)"""
    wall_time: float
    """seconds since the run started, including the parts before a --resume"""
    ms_per_step: dict[str, float]
    """milliseconds per env step by phase of the loop (action_solve, env_step, critic_target_solve, critic_update, ...)"""
    phase_seconds: dict[str, float]
    """seconds per training phase (collecting, critic warm-up, actor updates) in this process"""
    phase_steps: dict[str, int]
    """env steps per training phase in this process"""
    buffer_bytes_per_transition: int
    """the replay buffer's memory per transition [bytes], warm starts included"""
    theta: dict[str, float]
    """the final θ by entry name ({} for the MLP actor)"""
    theta_initial: dict[str, float]
    """θ0, the MPC's initial θ by entry name ({} for the MLP actor)"""


class RunFolder:
    """runs/<run>: the TensorBoard events, the learning curve (evaluations.csv, learning_curve.png;
    the eval/ scalars), the checkpoint (θ, networks and the --resume state, rewritten at every
    evaluation) and the best evaluated model; at the end the model (--save-model) and the summary.
    A resumed run (checkpoint given) continues in its own folder."""

    def __init__(self, script: str, args, checkpoint: dict | None, actor: Policy, critics: dict[str, nn.Module]):
        self.script, self.args, self.actor, self.critics = script, args, actor, critics
        name = f"{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}"
        self.dir = f"runs/{name}" if checkpoint is None else args.resume
        self.name, self.start_step = os.path.basename(self.dir), 0 if checkpoint is None else checkpoint["step"]
        self.checkpoint_path = f"{self.dir}/checkpoint.cleanrl_model"  # --eval-model and --resume read it
        self.best_model_path = f"{self.dir}/best_model.cleanrl_model"  # θ and networks of the best evaluation
        self.evaluations_path = f"{self.dir}/evaluations.csv"
        self.evaluations = []  # (env steps, return, violation): the learning curve
        # a resumed run appends to the run's TensorBoard events; those of steps ≥ start_step are dropped
        self.writer = SummaryWriter(self.dir, purge_step=self.start_step if checkpoint is not None else None)
        if checkpoint is None:
            self.writer.add_text(
                "hyperparameters",
                "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{key}|{value}|" for key, value in vars(args).items()])),
            )

    def save(self, path: str, step: int | None = None, resume: dict | None = None):
        save_model(path, self.script, self.args, self.actor, step=step, resume=resume, **self.critics)

    def add_evaluation(self, step: int, eval_return: float, eval_violation: float,
                       training_state: Callable[[], dict] | None = None):
        """Logs an evaluation; writes the best model if it is the best so far (SB3's EvalCallback),
        and, given the training state (every evaluation but the one at step 0), the checkpoint and
        evaluations.csv, so that an interrupted run keeps its results so far."""
        self.writer.add_scalar("eval/episodic_return", eval_return, step)
        self.writer.add_scalar("eval/constraint_violation", eval_violation, step)
        self.evaluations.append((step, eval_return, eval_violation))
        if training_state is not None:
            self.save(self.checkpoint_path, step=step, resume=training_state())
        if len(self.evaluations) == 1 or eval_return > max(e[1] for e in self.evaluations[:-1]):
            self.save(self.best_model_path, step=step)
        if training_state is not None:
            write_evaluations(self.evaluations_path, self.evaluations)

    def state_dict(self) -> dict:
        return {"evaluations": self.evaluations}

    def load_state_dict(self, state: dict):
        self.evaluations = [tuple(e) for e in state["evaluations"]]
        step, eval_return, eval_violation = self.evaluations[-1]
        if step == self.start_step:  # logged before the checkpoint, purged with the events ≥ start_step
            self.writer.add_scalar("eval/episodic_return", eval_return, step)
            self.writer.add_scalar("eval/constraint_violation", eval_violation, step)

    def finish(self, steps: int, start_time: float, training_state: Callable[[], dict], stats: MPCStats,
               episodes: Episodes, progress, rb) -> TrainResult:
        """Writes the final checkpoint, the model (--save-model), evaluations.csv, the learning curve
        and the time/ scalars, closes the writer and the MPC, prints the summary and what was written."""
        args, actor, mpc, writer = self.args, self.actor, stats.mpc, self.writer
        interrupted = steps < args.total_timesteps
        wall_time = time.time() - start_time
        outputs = {"run folder (TensorBoard events)": self.dir}  # everything this run wrote
        outputs["checkpoint (θ, networks)"] = self.checkpoint_path
        if os.path.exists(self.best_model_path):
            outputs[f"best model (step {max(self.evaluations, key=lambda e: e[1])[0]})"] = self.best_model_path
        self.save(self.checkpoint_path, step=steps, resume=training_state())
        if args.save_model:
            outputs["model"] = f"{self.dir}/{args.exp_name}.cleanrl_model"
            self.save(outputs["model"])
        outputs["evaluations CSV"] = self.evaluations_path
        write_evaluations(self.evaluations_path, self.evaluations)
        outputs["learning curve"] = f"{self.dir}/learning_curve.png"
        plot_learning_curve(outputs["learning curve"], self.evaluations, self.script,
                            "untrained MPC" if mpc is not None else "untrained MLP actor")
        per_step_ms = stats.ms_per_step(steps)
        for key, value in per_step_ms.items():
            writer.add_scalar(f"time/{key}_ms_per_step", value, steps)
        writer.close()
        if mpc is not None:
            mpc.close()
        (_, untrained_return, untrained_violation), (_, eval_return, eval_violation) = self.evaluations[0], self.evaluations[-1]
        split = ", ".join(f"{key} {value:.2f}" for key, value in per_step_ms.items())
        if interrupted:
            print(f"{self.name}: interrupted after {steps} of {args.total_timesteps} steps; the last evaluation "
                  f"was at step {self.evaluations[-1][0]}")
        print(
            f"{self.name}: eval return {eval_return:.4f} (untrained {untrained_return:.4f}), "
            f"constraint violation {eval_violation:.4g} (untrained {untrained_violation:.4g}), "
            f"MPC failures {stats.failures}/{stats.solves} ({100 * stats.failures / max(stats.solves, 1):.2f} %; "
            f"timed out {stats.timeouts}, non-finite {stats.nonfinite}), "
            f"degenerate policy gradients {stats.degenerate}/{stats.policy_gradients}, wall time {wall_time:.0f} s; "
            f"ms per step: {split}"
        )
        print("wrote:\n" + "\n".join(f"  {path}  ({what})" for what, path in outputs.items()))
        return TrainResult(
            run_name=self.name, outputs=outputs, interrupted=interrupted, steps=steps, evaluations=self.evaluations,
            eval_return=eval_return, eval_violation=eval_violation, untrained_eval_return=untrained_return,
            untrained_eval_violation=untrained_violation, episode_returns=episodes.finished, solves=stats.solves,
            failures=stats.failures, timeouts=stats.timeouts, nonfinite=stats.nonfinite,
            degenerate_gradients=stats.degenerate, policy_gradients=stats.policy_gradients, wall_time=wall_time,
            ms_per_step=per_step_ms, phase_seconds=dict(progress.seconds), phase_steps=dict(progress.steps),
            buffer_bytes_per_transition=rb.nbytes_per_transition(), theta=actor.theta_by_name(),
            theta_initial=dict(zip(mpc.theta_names, mpc.theta.tolist())) if mpc is not None else {},
        )
