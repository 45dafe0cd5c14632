"""The tasks: each module has a gymnasium env (the true system) and make_mpc (its imperfect MPC).

    env = envs.make_env("chain_mass", n_mass=3)
    mpc = envs.make_mpc("chain_mass", N=20, learn=("Q", "R"))

Gymnasium ids are registered under the same short names (gymnasium.make("linear_system")).
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium

# short name -> (module, env class)
TASKS = {
    "linear_system": ("envs.linear_system", "LinearSystemEnv"),
    "chain_mass": ("envs.chain_mass", "ChainMassEnv"),
    "hvac": ("envs.hvac", "HvacEnv"),
    "cartpole": ("envs.cartpole", "CartpoleEnv"),
}


def _module(name: str):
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


for _name, (_module_name, _cls) in TASKS.items():
    if _name not in gymnasium.registry:
        gymnasium.register(id=_name, entry_point=f"{_module_name}:{_cls}")
