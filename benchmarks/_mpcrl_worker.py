"""The mpcrl side of benchmarks/training_speed.py: runs in the mpcrl venv (mpcrl, csnlp), not ours.

    <mpcrl venv>/bin/python benchmarks/_mpcrl_worker.py --horizon 10 --episodes 4 [--solver fatrop]

Builds our linear_system Q-learning problem (envs/linear_system.py: its env, with the
Q-learning defaults' cost, and the same MPC: V0, b, f, A, B learned, 4 slacks per stage on
x_0..x_{N-1} with weight ½·w, γ^k-discounted stage cost, γ^N ½ x_Nᵀ S_N x_N) with csnlp, solved
by IPOPT (csnlp's default) or by fatrop with the options of mpcrl's own Q-learning example
(examples/gradient-based-onpolicy/q_learning.py; it fails on ~15% of the steps here), and trains
it with mpcrl's LstdQLearningAgent in our episode layout: 100 steps per episode, one
first-order update per episode with the mean of δ ∇θQ over the episode's transitions,
α = 1e-4, γ = 0.9, no exploration. Prints one JSON line: per-episode wall times [s], steps per
episode, V(s0) and u0 at the initial θ (to check that the problem is ours), final θ.

Only imports mpcrl/csnlp and calls them; the env and the constants come from our envs package
(which needs only casadi, gymnasium, numpy and scipy, all mpcrl dependencies).
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
import warnings

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root: envs

import casadi as cs
import gymnasium
import numpy as np
import scipy.linalg
from csnlp import Nlp
from csnlp.wrappers import Mpc

import mpcrl
from mpcrl import LearnableParameter, LearnableParametersDict, LstdQLearningAgent
from mpcrl.optim import GradientDescent

from envs import linear_system as ls

NX, NU = ls.NX, ls.NU


class CostEnv(gymnasium.Wrapper):
    """Our env with the step's cost L (info["stage_cost"]) as the second return: mpcrl minimizes it."""

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(np.asarray(action, dtype=float).reshape(NU))
        return obs, info["stage_cost"], terminated, truncated, info


def build_mpc(N: int, gamma: float, solver: str = "ipopt") -> Mpc:
    """envs/linear_system.make_mpc's problem, written with csnlp; solver "fatrop" with the options of
    mpcrl's Q-learning example, or "ipopt" (csnlp's default NLP solver) with the same csnlp options."""
    nlp = Nlp[cs.SX]()
    mpc = Mpc(nlp, N)
    V0 = mpc.parameter("V0")
    b = mpc.parameter("b", (NX, 1))
    f = mpc.parameter("f", (NX + NU, 1))
    A = mpc.parameter("A", (NX, NX))
    B = mpc.parameter("B", (NX, NU))
    x, _ = mpc.state("x", NX, bound_initial=False)
    u, _ = mpc.action("u", NU, lb=ls.A_LB, ub=ls.A_UB)
    s_lo, _, _ = mpc.variable("s_lo", (NX, N), lb=0)
    s_up, _, _ = mpc.variable("s_up", (NX, N), lb=0)
    mpc.set_affine_dynamics(A, B, c=b)
    lb, ub = ls.S_LB.reshape(NX, 1), ls.S_UB.reshape(NX, 1)
    mpc.constraint("x_lb", lb - s_lo, "<=", x[:, :-1])
    mpc.constraint("x_ub", x[:, :-1], "<=", ub + s_up)
    S_N = scipy.linalg.solve_discrete_are(ls.A_NOMINAL, ls.B_NOMINAL.reshape(NX, NU), np.eye(NX), np.eye(NU))
    w = 0.5 * ls.VIOLATION_WEIGHT.reshape(NX, 1)
    discounts = cs.DM(gamma ** np.arange(N)).T
    stage = (cs.sum1(f[:NX] * x[:, :-1]) + f[NX:].T @ u + 0.5 * (cs.sum1(x[:, :-1] ** 2) + cs.sum1(u**2))
             + w.T @ s_lo + w.T @ s_up)
    mpc.minimize(V0 + gamma**N * 0.5 * cs.bilin(cs.DM(S_N), x[:, -1]) + cs.sum2(discounts * stage))
    opts = {"expand": True, "print_time": False, "bound_consistency": True, "calc_lam_x": True,
            "calc_lam_p": False}
    if solver == "fatrop":  # as mpcrl's Q-learning example
        opts["fatrop"] = {"max_iter": 500, "print_level": 0}
    else:
        opts["ipopt"] = {"max_iter": 500, "print_level": 0, "sb": "yes"}
    mpc.init_solver(opts, solver=solver, type="nlp")
    return mpc


class TimedAgent(LstdQLearningAgent):
    """mpcrl's agent; only records the wall time of each training episode."""

    episode_times: list

    def train_one_episode(self, env, episode, init_state, raises=True):
        t0 = time.perf_counter()
        result = super().train_one_episode(env, episode, init_state, raises)
        self.episode_times.append(time.perf_counter() - t0)
        return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--episode-length", type=int, default=ls.N_STEPS)
    parser.add_argument("--gamma", type=float, default=0.9)
    parser.add_argument("--learning-rate", type=float, default=1e-4)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--solver", choices=("ipopt", "fatrop"), default="ipopt")
    args = parser.parse_args()

    env_options = ls.RL_DEFAULTS.q_learning.env_options
    env = CostEnv(ls.LinearSystemEnv(max_steps=args.episode_length, **env_options))
    t0 = time.perf_counter()
    mpc = build_mpc(args.horizon, args.gamma, args.solver)
    init = {"V0": np.zeros(1), "b": np.zeros(NX), "f": np.zeros(NX + NU), "A": ls.A_NOMINAL,
            "B": ls.B_NOMINAL.reshape(NX, NU)}
    learnable = LearnableParametersDict(LearnableParameter(n, np.shape(v), v) for n, v in init.items())
    agent = TimedAgent(
        mpc=mpc, learnable_parameters=learnable, discount_factor=args.gamma,
        update_strategy=args.episode_length,  # one update per episode
        optimizer=GradientDescent(learning_rate=args.learning_rate),  # first order: θ ← θ − α mean(−δ ∇θQ)
        experience=args.episode_length,  # the mean over the episode's transitions
        remove_bounds_on_initial_action=True,  # as our Q-problem (u0 = a replaces its bounds)
    )
    agent.episode_times = []
    build_time = time.perf_counter() - t0
    state0, _ = env.reset(seed=args.seed)
    u0, sol_v = agent.state_value(state0, False)  # V(s0) at the initial θ (the first solve, untimed)
    v_s0, u_s0 = float(sol_v.f), float(np.asarray(u0).ravel()[0])
    with warnings.catch_warnings(record=True) as caught:  # a failed solve: mpcrl skips the transition, warns
        warnings.simplefilter("always")
        agent.train(env=env, episodes=args.episodes, seed=args.seed, raises=False)
    failures = sum("Mpc failure" in str(w.message) for w in caught)
    theta = {n: np.asarray(p.value).tolist() for n, p in agent.learnable_parameters.items()}
    print(json.dumps({"peer": f"mpcrl {mpcrl.__version__}", "solver": args.solver, "horizon": args.horizon,
                      "episode_length": args.episode_length, "episode_times": agent.episode_times,
                      "build_time": build_time, "failed_steps": failures, "V_s0": v_s0, "u0_s0": u_s0, "theta": theta}))


if __name__ == "__main__":
    main()
