"""The tasks. Each task is one module of this package plus one line in TASKS.

    env = envs.make_env("chain_mass", n_mass=3)
    mpc = envs.make_mpc("chain_mass", N=20, learn=("Q", "R"))
    defaults = envs.rl_defaults("chain_mass")          # what the RL scripts use by default
    state, p_stage = envs.mpc_inputs("hvac", obs, N)   # observation -> the MPC's inputs

Gymnasium ids are registered under the same short names (gymnasium.make("linear_system")).

The task contract (envs/README.md walks through adding a task): a module `envs/<name>.py` with
    - a gymnasium.Env class, the true system; info["constraint_violation"] in every step;
    - make_mpc(N, solver, learn, **options) -> mpc_core.MPC, its deliberately imperfect MPC;
    - RL_DEFAULTS = envs.TaskDefaults(...), the defaults of mpc_td3.py, mpc_ddpg.py and
      mpc_q_learning.py (learnable θ, positive θ, θ learning rate, budget, horizon, solver);
    - optionally mpc_inputs(obs, horizon) -> (state, p_stage): how an observation becomes the
      MPC's initial state and stage parameters (without it, obs is the state).
and the line `"<name>": ("envs.<name>", "<EnvClass>")` in TASKS. The scripts contain no task
names: `--env <name>` works for every registered task.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
from types import ModuleType
from typing import Any, Callable

import gymnasium
import numpy as np

# short name -> (module, env class)
TASKS = {
    "linear_system": ("envs.linear_system", "LinearSystemEnv"),
    "chain_mass": ("envs.chain_mass", "ChainMassEnv"),
    "hvac": ("envs.hvac", "HvacEnv"),
    "cartpole": ("envs.cartpole", "CartpoleEnv"),
    "cstr": ("envs.cstr", "CstrEnv"),
}


@dataclasses.dataclass(frozen=True)
class QLearningDefaults:
    """mpc_q_learning.py's defaults for a task (its action-value form: the Q-problem fixes u0)."""

    horizon: int  # MPC horizon N
    learning_rate: float  # step size α of θ ← θ + α δ ∇θQ
    learn: tuple[str, ...]  # learnable θ groups
    episode_length: int = 100  # env steps per episode
    env_options: dict = dataclasses.field(default_factory=dict)  # make_env options (e.g. the paper's cost)
    plot_lines: dict = dataclasses.field(default_factory=dict)  # --plot: reference value per θ group
    plot_bounds: dict = dataclasses.field(default_factory=dict)  # --plot: (lower, upper) per state column x_i
    # NLP solver of mpc_q_learning.py (--solver; None: make_mpc's default), e.g. "sqp_hpipm" for a task whose
    # MPC is a QP (one SQP iteration, HPIPM's Riccati recursion)
    solver: str | None = None


@dataclasses.dataclass(frozen=True)
class TaskDefaults:
    """A task's RL defaults, read by the scripts when the corresponding option is not given.

    The scripts' own options (batch size, noise, γ, ...) are the same for every task."""

    learn: tuple[str, ...]  # θ groups TD3/DDPG learn (--learn)
    theta_lr: float  # learning rate of the MPC actor's raw θ (--theta-lr)
    total_timesteps: int  # TD3/DDPG budget [env steps] (--total-timesteps)
    horizon: int  # MPC horizon N of TD3/DDPG (--horizon)
    # discount per env step of the TD3/DDPG critic targets: the critic sees about 1/(1 − γ) steps
    # ahead, which must cover the time the task's consequences take to show (--gamma)
    gamma: float = 0.9
    theta_lr_decay: bool = False  # decay the θ learning rate linearly to 0 at the budget (--theta-lr-decay)
    theta_optimizer: str = "adam"  # optimizer of the MPC actor's raw θ, a key of rl_common.THETA_OPTIMIZERS (--theta-optimizer)
    buffer_size: int = 1_000_000  # TD3/DDPG replay buffer [transitions] (--buffer-size)
    target_policy_noise: float = 0.2  # TD3's target policy smoothing noise, CleanRL's 0.2 (mpc_td3.py --target-policy-noise)
    validation_episodes: int = 0  # TD3/DDPG: validation episodes of the θ guard, 0: none (--validation-episodes)
    positive: tuple[str, ...] = ()  # θ groups kept positive, θ = exp(raw) or raw² (the rest: θ = raw)
    theta_bounds: tuple[str, ...] = ()  # box bounds 'name=lo,hi' on θ (--theta-bounds)
    solver: str | None = None  # NLP solver (None: make_mpc's default)
    episode_length_option: str = "max_steps"  # the env option that sets the episode length [steps]
    q_learning: QLearningDefaults | None = None  # None: mpc_q_learning.py does not offer the task


def _module(name: str) -> ModuleType:
    if name not in TASKS:
        raise ValueError(f"unknown env {name!r}; known envs: {', '.join(TASKS)}")
    return importlib.import_module(TASKS[name][0])


def make_env(name: str, **kwargs: Any) -> gymnasium.Env:
    """The true system of task `name` as a gymnasium env (kwargs go to its constructor)."""
    _module(name)
    return gymnasium.make(name, **kwargs)


def make_mpc(name: str, **kwargs: Any):
    """The task's parametric, deliberately imperfect MPC (kwargs go to its make_mpc)."""
    return _module(name).make_mpc(**kwargs)


def rl_defaults(name: str) -> TaskDefaults:
    """The task's RL_DEFAULTS."""
    return _module(name).RL_DEFAULTS


def mpc_inputs(name: str, obs: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray | None]:
    """One observation -> (the MPC's initial state (nx,), stage parameters (horizon + 1, n) or
    None), by the task's mpc_inputs; without one, the observation is the state."""
    split: Callable | None = getattr(_module(name), "mpc_inputs", None)
    if split is None:
        return np.asarray(obs, dtype=np.float64), None
    return split(obs, horizon)


# options that the scripts set themselves, with their own flags
SCRIPT_OPTIONS = ("N", "solver", "learn", "tol", "max_iter", "gamma", "theta0", "time_limit")


def _named_parameters(function: Callable) -> set[str]:
    return {p.name for p in inspect.signature(function).parameters.values()
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def parse_options(name: str, pairs: tuple[str, ...] | list[str]) -> tuple[dict, dict]:
    """'key=value' strings (--env-kwargs) -> (make_env kwargs, make_mpc kwargs). A key goes to
    each of the two that takes it (n_mass=5 on chain_mass goes to both). Values are Python
    literals (5, 0.1, False, None) or else strings (penalty). Unknown keys raise ValueError
    naming the task's options."""
    module = _module(name)
    env_names = _named_parameters(getattr(module, TASKS[name][1]).__init__) - {"self"}
    mpc_names = _named_parameters(module.make_mpc) - set(SCRIPT_OPTIONS)
    env_kwargs, mpc_kwargs = {}, {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--env-kwargs {pair!r} must read key=value (e.g. n_mass=5)")
        if key not in env_names | mpc_names:
            raise ValueError(f"--env-kwargs {pair!r}: {name} has no option {key!r}; its options: "
                             f"env {sorted(env_names)}, MPC {sorted(mpc_names)}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        if key in env_names:
            env_kwargs[key] = value
        if key in mpc_names:
            mpc_kwargs[key] = value
    return env_kwargs, mpc_kwargs


for _name, (_module_name, _cls) in TASKS.items():
    if _name not in gymnasium.registry:
        gymnasium.register(id=_name, entry_point=f"{_module_name}:{_cls}")
