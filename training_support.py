"""The training parts of mpc_td3.py and mpc_ddpg.py (their other shared code is in rl_common.py):
the replay buffer with the MPC actor's warm starts, the training envs that --resume can rebuild
(ReplayableEnv, replay_env, make_training_envs), and the progress bars, one per training phase
(training_phases)."""

import functools
import signal
import time
from collections import defaultdict
from typing import Callable

import gymnasium as gym
import numpy as np
import torch
import tqdm

from mpc_core import Solution

ESTIMATE_AFTER = 20  # env steps of a training phase timed before its expected duration is printed


class ReplayableEnv(gym.Wrapper):
    """A training env that keeps what --resume needs to rebuild it (replay_env): the env's
    np_random state before the current episode's reset (None: the first episode, reset with the
    seed) and the episode's actions. `replay` rebuilds it in a new run, also inside the worker
    processes of --async-envs (vector envs give no access to their sub-envs otherwise)."""

    def __init__(self, env, index: int, seed: int):
        super().__init__(env)
        self.index, self.seed = index, seed + index  # the vector env's reset(seed) seeds env i with seed + i
        self.episode_rng, self.episode_actions, self.reset_at_next_step = None, [], False

    def reset(self, *, seed=None, options=None):
        self.episode_rng = None if seed is not None else self.env.unwrapped.np_random.bit_generator.state
        self.episode_actions = []
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        if self.reset_at_next_step:  # replayed at an episode's end: the vector env's autoreset step
            self.reset_at_next_step = False
            obs, info = self.reset()
            return obs, 0.0, False, False, info
        self.episode_actions.append(np.array(action))
        return self.env.step(action)

    def replay(self, plans: list) -> np.ndarray:
        """plans[i] = (episode_rng, episode actions, ended) of env i at the checkpoint; returns the obs."""
        episode_rng, actions, ended = plans[self.index]
        obs = replay_env(self.env, self.seed, episode_rng, actions)
        self.episode_rng, self.episode_actions, self.reset_at_next_step = episode_rng, [np.array(a) for a in actions], ended
        return obs


def _training_env(make_env: Callable[[], gym.Env], index: int, seed: int, in_worker: bool) -> ReplayableEnv:
    if in_worker:  # Ctrl-C reaches the whole process group: the main process stops the run (stop_on_signals)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return ReplayableEnv(make_env(), index, seed)


def make_training_envs(make_env: Callable[[], gym.Env], num_envs: int, seed: int,
                       async_envs: bool) -> gym.vector.VectorEnv:
    """The num_envs training envs (each `make_env()` in a ReplayableEnv) as one gymnasium vector env
    with next-step autoreset (the step after an episode's end resets that env, its action is
    ignored); async_envs: each env in a process of its own (AsyncVectorEnv), else in turn."""
    fns = [functools.partial(_training_env, make_env, i, seed, async_envs) for i in range(num_envs)]
    vector_env = gym.vector.AsyncVectorEnv if async_envs else gym.vector.SyncVectorEnv
    return vector_env(fns, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)


def training_phases(total_timesteps: int, learning_starts: int, actor_starts: int,
                    is_mpc: bool) -> list[tuple[str, int, int]]:
    """(name, first step, last step + 1): the updates start at steps > learning_starts, the actor's
    at steps > actor_starts (the MLP actor's at learning_starts)."""
    end = total_timesteps
    learning, acting = min(learning_starts + 1, end), min(actor_starts + 1, end)
    return [("collecting" if is_mpc else "random actions", 0, learning), ("critic warm-up", learning, acting),
            ("MPC actor updates" if is_mpc else "actor updates", acting, end)]


def any_multiple(step: int, n: int, every: int) -> bool:
    """True if one of the steps step, ..., step + n - 1 is a multiple of `every`."""
    return (step + n - 1) // every * every >= step


class ReplayBuffer:
    """Transitions (s, a, r, s', done) and the MPC actor's warm starts at s (for the actor update)
    and at s' (target actor), in preallocated arrays.

    A warm start keeps what MPC.solve reads of a Solution: the problem kind and the primal-dual
    point w, lam_g, lam_x (float32: a starting point needs no more), plus u0 (float64, exact) and
    success: until the actor starts, u0 at s' is the target action. warm_starts(side, rows)
    rebuilds Solutions of sampled rows only; they are warm starts, not solutions to differentiate
    (no P). refresh_warm_starts stores the newer solutions of sampled rows: θ moves between two
    samples of a row, and the last solution there starts the next solve closer than the one
    from when the transition was collected (measured on chain_mass: 2.0 -> 1.6 SQP iterations
    per actor-phase solve)."""

    ARRAYS = ("obs", "next_obs", "actions", "rewards", "dones")
    SIDES = ("sol", "next_sol")  # the warm starts at s and at s'
    KINDS = ("V", "Q")  # the MPC problems; kind -1: no Solution (the MLP actor)

    def __init__(self, buffer_size, obs_dim, action_dim, mpc=None):
        self.obs = np.zeros((buffer_size, obs_dim))
        self.next_obs = np.zeros((buffer_size, obs_dim))
        self.actions = np.zeros((buffer_size, action_dim))
        self.rewards = np.zeros(buffer_size)
        self.dones = np.zeros(buffer_size)
        self.mpc = mpc
        problems = [] if mpc is None else [mpc.transcription(kind) for kind in self.KINDS]
        nw, ng = max((p.nw for p in problems), default=0), max((p.ng for p in problems), default=0)
        self.warm = {side: {"kind": np.full(buffer_size, -1, dtype=np.int8), "success": np.zeros(buffer_size, dtype=bool),
                            "u0": np.zeros((buffer_size, action_dim)), "w": np.zeros((buffer_size, nw), dtype=np.float32),
                            "lam_g": np.zeros((buffer_size, ng), dtype=np.float32),
                            "lam_x": np.zeros((buffer_size, nw), dtype=np.float32)} for side in self.SIDES}
        self.buffer_size, self.pos, self.full = buffer_size, 0, False

    def nbytes_per_transition(self) -> int:
        arrays = [getattr(self, name) for name in self.ARRAYS] + [a for w in self.warm.values() for a in w.values()]
        return sum(a.nbytes for a in arrays) // self.buffer_size

    def add(self, obs, next_obs, action, reward, done, sol, next_sol):
        i = self.pos
        self.obs[i], self.next_obs[i], self.actions[i], self.rewards[i], self.dones[i] = obs, next_obs, action, reward, done
        for side, s in zip(self.SIDES, (sol, next_sol)):
            self.set_warm_starts(side, [i], [s])
        self.pos = (self.pos + 1) % self.buffer_size
        self.full = self.full or self.pos == 0

    def set_warm_starts(self, side: str, idx, sols: list[Solution | None]) -> None:
        """Store sols as the warm starts of rows idx (side "sol": at s, "next_sol": at s')."""
        warm = self.warm[side]
        for i, s in zip(idx, sols):
            warm["kind"][i] = -1 if s is None else self.KINDS.index(s.kind)
            if s is not None:
                warm["success"][i], warm["u0"][i] = s.success, s.u0
                for name in ("w", "lam_g", "lam_x"):
                    value = getattr(s, name)
                    warm[name][i, : value.size], warm[name][i, value.size :] = value, 0.0

    def refresh_warm_starts(self, side: str, idx, sols: list[Solution | None]) -> None:
        """The successful ones of sols, solved at rows idx, become those rows' warm starts (a
        failed solve keeps the old one; None, the MLP actor's, stores nothing)."""
        ok = [j for j, s in enumerate(sols) if s is not None and s.success]
        self.set_warm_starts(side, np.asarray(idx)[ok], [sols[j] for j in ok])

    def warm_starts(self, side: str, idx) -> list[Solution | None]:
        """The warm starts of rows idx (side "sol": at s, "next_sol": at s') as Solutions (None: a row
        without one); the rows of a problem kind are converted to float64 at once."""
        warm, sols = self.warm[side], [None] * len(idx)
        kinds = warm["kind"][idx]
        for k in np.unique(kinds[kinds >= 0]):
            rows = np.flatnonzero(kinds == k)
            kind = self.KINDS[k]
            prob = self.mpc.transcription(kind)
            w = warm["w"][idx[rows], : prob.nw].astype(np.float64)
            lam_g = warm["lam_g"][idx[rows], : prob.ng].astype(np.float64)
            lam_x = warm["lam_x"][idx[rows], : prob.nw].astype(np.float64)
            x, u = w[:, prob.idx_x], w[:, prob.idx_u]
            u0, success = warm["u0"][idx[rows]], warm["success"][idx[rows]]
            for j, row in enumerate(rows):
                sols[row] = Solution(success=bool(success[j]), status="warm start (replay buffer)", iterations=0,
                                     solve_time=0.0, u0=u0[j], value=float("nan"), x=x[j], u=u[j], kind=kind, w=w[j],
                                     lam_g=lam_g[j], lam_x=lam_x[j], P=np.zeros(0), solver=self.mpc.solver)
        return sols

    def state_dict(self) -> dict:
        """The filled rows as tensors (torch.load(weights_only=True) reads them back)."""
        n = self.buffer_size if self.full else self.pos
        arrays = {name: torch.as_tensor(getattr(self, name)[:n]) for name in self.ARRAYS}
        warm = {side: {name: torch.as_tensor(a[:n]) for name, a in w.items()} for side, w in self.warm.items()}
        return {**arrays, "warm_starts": warm, "pos": self.pos, "full": self.full}

    def load_state_dict(self, state: dict):
        n = state["obs"].shape[0]
        for name in self.ARRAYS:
            getattr(self, name)[:n] = state[name].numpy()
        for side, w in self.warm.items():
            for name, a in w.items():
                a[:n] = state["warm_starts"][side][name].numpy()
        self.pos, self.full = state["pos"], state["full"]

    def sample(self, batch_size, rng):
        idx = rng.integers(0, self.buffer_size if self.full else self.pos, size=batch_size)
        tensors = (torch.as_tensor(x[idx], dtype=torch.float32) for x in (self.obs, self.actions, self.next_obs, self.rewards, self.dones))
        return (*tensors, idx)  # the rows: their warm starts are rebuilt when needed (warm_starts)


def store_pending(rb: ReplayBuffer, pending: list, sols: list, acting, solutions: list) -> None:
    """After the action solve at the acting envs' obs: sols[i] = env i's Solution, and the transition
    env i left pending (its s' is this obs; MPC actor only) is stored with it, pending[i] = None."""
    for i, sol in zip(acting, solutions):
        sols[i] = sol
        if pending[i] is not None:
            rb.add(*pending[i], sol)
            pending[i] = None


def replay_env(env, seed: int, episode_rng: dict | None, episode_actions: list) -> np.ndarray:
    """Brings a new training env to the checkpoint's state: the reset of the current episode (with
    the seed if it is the first, else from the env's np_random state saved before that reset) and
    the episode's actions so far; the envs are deterministic given np_random. Returns the obs."""
    obs, _ = env.reset(seed=seed)
    if episode_rng is not None:
        env.unwrapped.np_random.bit_generator.state = episode_rng
        obs, _ = env.reset()
    for action in episode_actions:
        obs, *_ = env.step(np.asarray(action))
    return obs


class PhaseProgress:
    """The training's progress, one tqdm bar per phase: their costs per step differ 10-100x (up to
    learning_starts the action solve; then a critic update too; after actor_starts also the batch
    solves and policy gradients of the actor updates), so that one bar's rate and ETA would
    mislead. The first ESTIMATE_AFTER steps of a phase give its expected duration, printed (the
    next phase's cost is not known before: its batch solves are warm-started from the buffer)."""

    def __init__(self, run_name: str, phases: list[tuple[str, int, int]]):
        self.run_name, self.phases = run_name, [p for p in phases if p[2] > p[1]]
        self.bar, self.phase, self.last = None, None, time.perf_counter()
        self.seconds, self.steps = defaultdict(float), defaultdict(int)  # per phase, in this process
        if self.phases:
            tqdm.tqdm.write(f"{run_name}: phases " + ", ".join(f"{name} (steps {lo}-{hi - 1})" for name, lo, hi in self.phases))

    def update(self, step: int):
        """Env step `step` (0-based) is done."""
        now, phase = time.perf_counter(), next(p for p in self.phases if p[1] <= step < p[2])
        name, lo, hi = phase
        if phase != self.phase:
            if self.bar is not None:
                self.bar.close()
            self.phase = phase
            self.bar = tqdm.tqdm(total=hi - lo, initial=step - lo, desc=f"{self.run_name} {name}", unit="step",
                                 mininterval=2.0, miniters=1, postfix=getattr(self, "postfix", None))
        self.seconds[name] += now - self.last
        self.steps[name] += 1
        self.last = now
        self.bar.update(1)
        if self.steps[name] == ESTIMATE_AFTER and step + 1 < hi:
            per_step = self.seconds[name] / self.steps[name]
            tqdm.tqdm.write(f"{self.run_name}: {name}: {1e3 * per_step:.1f} ms per step over its first {ESTIMATE_AFTER}, "
                            f"about {tqdm.tqdm.format_interval((hi - step - 1) * per_step)} for its {hi - step - 1} more steps")

    def set_postfix(self, **values):
        self.postfix = values
        if self.bar is not None:
            self.bar.set_postfix(**values)

    def close(self):
        if self.bar is not None:
            self.bar.close()
