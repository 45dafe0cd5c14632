"""--num-envs K (mpc_td3.py, mpc_ddpg.py on gymnasium vector envs) and the compact replay buffer:
the step after an episode's end (next-step autoreset) stores and counts nothing, K = 2 trains end
to end (sync and async envs give the same run) and resumes as the uninterrupted run, also from a
checkpoint written when the episodes had just ended; the buffer's warm starts, rebuilt from its
arrays, start the MPC as the Solutions did, and survive a weights_only checkpoint."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import dataclasses
import io

import numpy as np
import pytest
import torch

import mpc_ddpg
import mpc_td3
import training_support
from test_resume import same_run
from test_td3_ddpg import TINY

# 7-step episodes of linear_system (s0 = [0.5, 0.5] always): many episode ends in a short run
SHORT = dict(env="linear_system", env_kwargs=("max_steps=7",), seed=3, total_timesteps=60, learning_starts=20,
             actor_starts=40, batch_size=4, horizon=5, eval_episodes=1, eval_frequency=30)
S0 = np.array([0.5, 0.5])


def recording_buffers(script, monkeypatch) -> list:
    """The ReplayBuffers that script.main creates, appended to the returned list."""
    buffers = []

    class Recording(script.ReplayBuffer):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            buffers.append(self)

    monkeypatch.setattr(script, "ReplayBuffer", Recording)
    return buffers


@pytest.mark.parametrize("num_envs, stored, episodes_started", [(1, 59, 9), (2, 58, 10)])
def test_the_autoreset_step_is_not_stored(num_envs, stored, episodes_started, tmp_path, monkeypatch):
    """Every stored (s, a, s') follows the true dynamics s'_2 = 1.1 s_2 + 0.2 a (the (last obs,
    reset obs) pair of an autoreset step would not); 60 transitions in 7-step episodes: K = 1 makes
    8 episodes and 4 steps of a 9th, its last transition still pending; K = 2 makes 4 episodes and 2
    steps per env (30 transitions each), one pending per env."""
    monkeypatch.chdir(tmp_path)
    buffers = recording_buffers(mpc_td3, monkeypatch)
    # no actor phase (actor_starts = total_timesteps): the warm starts stay the collection's (the
    # actor phase refreshes the sampled rows', see test_replay_buffer_refresh_keeps_newer_solutions)
    result = mpc_td3.main(mpc_td3.Args(num_envs=num_envs, **{**SHORT, "actor_starts": 60}))
    (rb,) = buffers
    assert not rb.full and rb.pos == stored and result.steps == 60
    obs, next_obs, actions = rb.obs[: rb.pos], rb.next_obs[: rb.pos], rb.actions[: rb.pos, 0]
    np.testing.assert_allclose(next_obs[:, 1], 1.1 * obs[:, 1] + 0.2 * actions, rtol=0, atol=1e-12)
    noise = next_obs[:, 0] - (0.9 * obs[:, 0] + 0.35 * obs[:, 1] + 0.0813 * actions)
    assert np.all((noise >= -0.1 - 1e-12) & (noise <= 1e-12))
    assert not np.any(np.all(next_obs == S0, axis=1))  # no transition into a reset state
    assert np.all(obs == S0, axis=1).sum() == episodes_started
    assert len(result.episode_returns) == 8
    assert np.all(rb.warm["sol"]["kind"][: rb.pos] == 0) and np.all(rb.warm["next_sol"]["kind"][: rb.pos] == 0)  # V
    # a transition's s' is the next stored transition's s in its env: the warm start at s' is that solve's
    same = np.flatnonzero(np.all(next_obs[:-num_envs] == obs[num_envs:], axis=1))
    assert same.size > 40
    np.testing.assert_array_equal(rb.warm["next_sol"]["u0"][same], rb.warm["sol"]["u0"][same + num_envs])


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg], ids=["td3", "ddpg"])
def test_two_envs_train_end_to_end(script, tmp_path, monkeypatch, capsys):
    """K = 2: the same number of updates per transition as K = 1 (29 actor updates of 4 samples in
    160 transitions), evaluations at the step counts, θ moves; the async envs give the same run."""
    monkeypatch.chdir(tmp_path)
    result = script.main(script.Args(env="linear_system", seed=3, num_envs=2, **TINY))
    printed = capsys.readouterr().out
    assert result.steps == 160 and [e[0] for e in result.evaluations] == [0, 100, 160]
    assert result.policy_gradients == 29 * 4
    theta, theta0 = np.array(list(result.theta.values())), np.array(list(result.theta_initial.values()))
    assert np.all(np.isfinite(theta)) and np.max(np.abs(theta - theta0)) > 1e-4
    assert np.isfinite(result.eval_return) and result.solves >= 160
    # the progress: the phases, and each phase's expected duration after ESTIMATE_AFTER of its steps
    assert "phases collecting (steps 0-50), critic warm-up (steps 51-100), MPC actor updates (steps 101-159)" in printed
    assert "collecting: " in printed and f"over its first {training_support.ESTIMATE_AFTER}" in printed, printed
    assert "critic warm-up: " in printed and "MPC actor updates: " in printed and "more steps" in printed
    assert set(result.phase_steps) == {"collecting", "critic warm-up", "MPC actor updates"}
    assert sum(result.phase_steps.values()) == 160
    if script is mpc_td3:
        asynchronous = script.main(script.Args(env="linear_system", seed=3, num_envs=2, async_envs=True, **TINY))
        assert asynchronous.theta == result.theta and asynchronous.evaluations == result.evaluations
        assert asynchronous.episode_returns == result.episode_returns


@pytest.mark.parametrize("script, stop_after", [(mpc_td3, 14), (mpc_ddpg, 46)], ids=["td3-at-episode-end", "ddpg"])
def test_two_envs_resume_equals_the_uninterrupted_run(script, stop_after, tmp_path, monkeypatch):
    """A stop at 14 transitions is at the end of both envs' first episodes (7 steps each): the
    checkpoint's envs reset at the next step, as the uninterrupted run's do (ReplayableEnv). The
    TD3 run is stopped and resumed with --async-envs (the envs replay in their worker processes)."""
    monkeypatch.chdir(tmp_path)
    args = dict(SHORT, num_envs=2)
    full = script.main(script.Args(**args))
    stopped = script.main(script.Args(**args, async_envs=script is mpc_td3), stop_after=stop_after)
    assert stopped.interrupted and stopped.steps == stop_after
    state = torch.load(stopped.outputs["checkpoint (θ, networks)"], weights_only=True)["resume"]
    assert state["autoreset"].tolist() == ([True, True] if stop_after == 14 else [False, False])
    same_run(script.main(script.Args(resume=f"runs/{stopped.run_name}")), full)


def filled_buffer(seed: int):
    """(mpc, env, buffer of 8 rows, sols): chain_mass's MPC (the scripts' defaults, N = 10), 4
    closed-loop transitions from env seed `seed` stored with their Solutions at s and s'."""
    args = mpc_td3.with_task_defaults(mpc_td3.Args(env="chain_mass", horizon=10))
    mpc, env = mpc_td3.make_mpc(args), mpc_td3.make_env(args)
    rb = training_support.ReplayBuffer(8, env.observation_space.shape[0], env.action_space.shape[0], mpc)
    obs, _ = env.reset(seed=seed)
    sols = [mpc.solve(obs)]
    for _ in range(4):
        obs, *_ = env.step(sols[-1].u0)
        sols.append(mpc.solve(obs, warm_start=mpc.shift(sols[-1])))
    for i in range(4):
        rb.add(sols[i].P[: mpc.nx], sols[i + 1].P[: mpc.nx], sols[i].u0, -1.0, 0.0, sols[i], sols[i + 1])
    return mpc, env, rb, sols


def test_replay_buffer_warm_starts_from_arrays():
    """The rebuilt warm start: u0 and success exact, w and the multipliers to float32 precision;
    it starts the solver as the Solution does (same solution, as few iterations); the filled rows
    round-trip through torch.save / torch.load(weights_only=True)."""
    mpc, env, rb, sols = filled_buffer(seed=0)
    nw, ng = (max(mpc.transcription(kind).nw for kind in "VQ"), max(mpc.transcription(kind).ng for kind in "VQ"))
    assert rb.nbytes_per_transition() == 8 * (2 * 9 + 3 + 2) + 2 * (1 + 1 + 8 * 3 + 4 * (2 * nw + ng))
    buffer = io.BytesIO()
    torch.save(rb.state_dict(), buffer)
    buffer.seek(0)
    loaded = training_support.ReplayBuffer(8, env.observation_space.shape[0], env.action_space.shape[0], mpc)
    loaded.load_state_dict(torch.load(buffer, weights_only=True))
    assert (loaded.pos, loaded.full) == (4, False)
    for i in range(4):
        for side, original in (("sol", sols[i]), ("next_sol", sols[i + 1])):
            (warm,) = loaded.warm_starts(side, np.array([i]))
            assert warm.kind == "V" and warm.success == original.success
            np.testing.assert_array_equal(warm.u0, original.u0)
            for name in ("w", "lam_g", "lam_x"):
                np.testing.assert_allclose(getattr(warm, name), getattr(original, name), rtol=1e-6, atol=1e-6 * np.abs(getattr(original, name)).max())
        s = sols[i + 1].P[: mpc.nx]
        from_solution, from_arrays = mpc.solve(s, warm_start=sols[i]), mpc.solve(s, warm_start=loaded.warm_starts("sol", np.array([i]))[0])
        assert from_arrays.success and from_arrays.iterations <= from_solution.iterations + 1
        np.testing.assert_allclose(from_arrays.u0, from_solution.u0, atol=1e-6)
    assert loaded.warm_starts("sol", np.array([5, 0]))[0] is None  # a row without a Solution (the MLP actor's)
    rng = np.random.default_rng(0)
    *_, rows = loaded.sample(3, rng)
    warm, next_warm = loaded.warm_starts("sol", rows), loaded.warm_starts("next_sol", rows)
    assert np.all(rows < 4) and all(w.kind == "V" for w in warm + next_warm)
    np.testing.assert_array_equal(np.stack([w.u0 for w in next_warm]), np.stack([sols[i + 1].u0 for i in rows]))


def test_replay_buffer_refresh_keeps_newer_solutions():
    """refresh_warm_starts stores the successful solutions of sampled rows (a failed one keeps the
    old warm start): re-solving at the moved θ from the refreshed rows takes no SQP iteration, from
    the collection's warm starts at least one."""
    mpc, _, rb, sols = filled_buffer(seed=1)
    theta = mpc.theta * 1.05  # the actor moved
    rows = np.array([0, 2, 3])
    states = rb.obs[rows]
    old = mpc.solve_batch(states, theta=theta, warm_starts=rb.warm_starts("sol", rows))
    assert all(s.success for s in old) and min(s.iterations for s in old) >= 1
    newer = [dataclasses.replace(s) for s in old]
    newer[2] = dataclasses.replace(newer[2], success=False, w=np.full_like(newer[2].w, np.nan))  # row 3 failed
    rb.refresh_warm_starts("sol", rows, newer)
    again = mpc.solve_batch(states, theta=theta, warm_starts=rb.warm_starts("sol", rows))
    assert [s.iterations for s in again[:2]] == [0, 0]
    np.testing.assert_allclose(again[0].u0, old[0].u0, atol=1e-5)
    np.testing.assert_array_equal(rb.warm["sol"]["w"][3], rb.warm["next_sol"]["w"][2])  # row 3 kept its own
    np.testing.assert_allclose(rb.warm["sol"]["w"][1], sols[1].w.astype(np.float32))  # rows not solved: unchanged


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg], ids=["td3", "ddpg"])
def test_actor_phase_refreshes_the_solved_rows(script, tmp_path, monkeypatch):
    """In the actor phase every target-actor batch refreshes its rows' warm starts at s' and every
    actor update its rows' at s, with the rows sampled."""
    monkeypatch.chdir(tmp_path)
    calls = []

    class Recording(script.ReplayBuffer):
        def sample(self, batch_size, rng):
            batch = super().sample(batch_size, rng)
            calls.append(("sample", batch[-1].copy()))
            return batch

        def refresh_warm_starts(self, side, idx, sols):
            calls.append((side, np.asarray(idx).copy()))
            super().refresh_warm_starts(side, idx, sols)

    monkeypatch.setattr(script, "ReplayBuffer", Recording)
    result = script.main(script.Args(**SHORT))
    sides = [side for side, _ in calls]
    actor_phase = result.steps - SHORT["actor_starts"] - 1  # steps > actor_starts that update
    assert sides.count("next_sol") == actor_phase
    assert sides.count("sol") * SHORT["batch_size"] == result.policy_gradients > 0
    sampled = None
    for side, rows in calls:
        if side == "sample":
            sampled = rows
        else:
            np.testing.assert_array_equal(rows, sampled)
