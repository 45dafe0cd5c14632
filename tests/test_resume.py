"""--resume (mpc_td3.py, mpc_ddpg.py; mpc_q_learning.py below): a run stopped at a step (the `stop_after` hook, as on SIGINT)
and resumed from its run folder ends with the same θ, evaluations, episode returns and counters as
the uninterrupted run with the same seed; resuming a run of the other script, or a folder without
a (valid) checkpoint, exits with one line."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import glob
import time

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import mpc_ddpg
import mpc_td3
import training_support
from test_td3_ddpg import TINY

# TINY with evaluations at 80 and 160. linear_system's episodes have 100 steps: a stop at 130 is in the
# second episode (the env is replayed from its np_random state before that reset), after the actor
# started (100), with a transition pending; one at 80 is at an evaluation in the first episode,
# between learning_starts (50) and actor_starts; one at 40 (MLP actor) before learning_starts,
# where the actions are env.action_space.sample()
RESUME = {**TINY, "eval_frequency": 80, "validation_episodes": 2}  # with the θ guard: its state is resumed too


def same_run(resumed, full):
    np.testing.assert_allclose(list(resumed.theta.values()), list(full.theta.values()), rtol=1e-9, atol=0)
    # θ moved (the MLP actor has none; linear_system's θ guard may have put θ back to θ0 at the last
    # evaluation, which then tests that its state survived the resume)
    assert resumed.theta != resumed.theta_initial or resumed.policy_gradients > 0 or not resumed.theta
    assert resumed.evaluations == full.evaluations
    assert resumed.episode_returns == full.episode_returns
    # the networks of the final checkpoints (MLP or MPC actor, critics) are equal too
    final = [torch.load(r.outputs["checkpoint (θ, networks)"], weights_only=True) for r in (resumed, full)]
    for name in ("actor", "qf1"):
        for key, value in final[1][name].items():
            torch.testing.assert_close(final[0][name][key], value, rtol=0, atol=0)
    for key in ("eval_return", "eval_violation", "solves", "failures", "policy_gradients", "degenerate_gradients", "steps"):
        assert getattr(resumed, key) == getattr(full, key), key


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg], ids=["td3", "ddpg"])
def test_resume_equals_the_uninterrupted_run(script, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    full = script.main(script.Args(env="linear_system", seed=3, **RESUME))
    stopped = script.main(script.Args(env="linear_system", seed=3, **RESUME), stop_after=130)
    assert stopped.interrupted and stopped.steps == 130
    run_dir = f"runs/{stopped.run_name}"
    # TensorBoard reads a folder's event files in the order of their names: the second of their
    # creation, then a per-process counter compared as text (…9 after …10); a new second for each
    time.sleep(1.1)
    again = script.main(script.Args(resume=run_dir, total_timesteps=5, seed=9), stop_after=150)  # other options are ignored
    assert again.interrupted and again.steps == 150
    time.sleep(1.1)
    resumed = script.main(script.Args(resume=run_dir + "/"))
    assert not resumed.interrupted and resumed.run_name == stopped.run_name
    same_run(resumed, full)
    # the learning curve and the TensorBoard scalars of the resumed run folder are the full run's
    np.testing.assert_array_equal(np.loadtxt(f"{run_dir}/evaluations.csv", delimiter=",", skiprows=1),
                                  np.array(full.evaluations))
    runs = {}
    for name in (full.run_name, stopped.run_name):
        acc = EventAccumulator(f"runs/{name}", size_guidance={"scalars": 0})
        acc.Reload()
        runs[name] = {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]
                      if not tag.startswith(("time/", "charts/SPS", "mpc/solve_time", "mpc/sensitivity_time", "mpc/batch_solve"))}
    assert runs[full.run_name] == runs[stopped.run_name]


@pytest.mark.parametrize("script, actor, stop_after", [(mpc_td3, "mpc", 80), (mpc_ddpg, "mpc", 80), (mpc_td3, "mlp", 40)],
                         ids=["td3", "ddpg", "td3-mlp"])
def test_resume_before_the_actor_starts(script, actor, stop_after, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    full = script.main(script.Args(env="linear_system", seed=4, actor=actor, **RESUME))
    stopped = script.main(script.Args(env="linear_system", seed=4, actor=actor, **RESUME), stop_after=stop_after)
    same_run(script.main(script.Args(resume=f"runs/{stopped.run_name}")), full)


def test_resume_refuses_foreign_or_missing_checkpoints(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    tiny = {**TINY, "total_timesteps": 60, "actor_starts": 0}
    ddpg_run = f"runs/{mpc_ddpg.main(mpc_ddpg.Args(env='linear_system', **tiny), stop_after=55).run_name}"
    for args, message in [
        ((ddpg_run,), "not a model of mpc_td3.py, written by mpc_ddpg.py"),
        (("runs/nothing",), "no such run folder"),
    ]:
        with pytest.raises(SystemExit) as e:
            mpc_td3.main(mpc_td3.Args(resume=args[0]))
        assert message in str(e.value) and "\n" not in str(e.value), str(e.value)
    os.makedirs("runs/empty")
    with pytest.raises(SystemExit, match="no such file"):
        mpc_td3.main(mpc_td3.Args(resume="runs/empty"))
    with open(f"{ddpg_run}/checkpoint.cleanrl_model", "wb") as f:
        f.write(b"not a checkpoint")
    with pytest.raises(SystemExit, match="not loaded") as e:
        mpc_ddpg.main(mpc_ddpg.Args(resume=ddpg_run))
    assert "\n" not in str(e.value)


def test_resume_from_the_command_line_after_sigterm(tmp_path, monkeypatch):
    """`python mpc_td3.py --resume runs/<run>` after a real SIGTERM (at whatever step it lands)
    finishes the run as the uninterrupted one."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    options = dict(env="linear_system", total_timesteps=400, learning_starts=50, actor_starts=100, batch_size=4,
                   horizon=5, eval_episodes=1, eval_frequency=50)
    script = str(Path(mpc_td3.__file__))
    argv = [sys.executable, script] + [f"--{key.replace('_', '-')}={value}" for key, value in options.items()]
    proc = subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not glob.glob(str(tmp_path / "runs/*/checkpoint.cleanrl_model")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (out, err)
    (run_dir,) = glob.glob("runs/*", root_dir=tmp_path)
    step = torch.load(tmp_path / run_dir / "checkpoint.cleanrl_model", weights_only=True)["step"]
    resumed = subprocess.run([sys.executable, script, "--resume", run_dir], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0 and f"resumed at step {step} of 400" in resumed.stdout, (resumed.stdout, resumed.stderr)
    monkeypatch.chdir(tmp_path)
    full = mpc_td3.main(mpc_td3.Args(**options))
    checkpoint = torch.load(f"{run_dir}/checkpoint.cleanrl_model", weights_only=True)
    assert checkpoint["step"] == 400
    np.testing.assert_allclose(list(checkpoint["theta"].values()), list(full.theta.values()), rtol=1e-9, atol=0)
    np.testing.assert_array_equal(np.loadtxt(f"{run_dir}/evaluations.csv", delimiter=",", skiprows=1),
                                  np.array(full.evaluations))


@pytest.mark.parametrize("task", ["linear_system", "chain_mass", "hvac", "cartpole"])
def test_replay_restores_every_task_env(task):
    """replay_env (the env part of --resume) gives a new env the state and the np_random state of
    the old one: the same observation, and the same future under the same actions."""
    import envs

    args = mpc_td3.Args(seed=5)
    env = envs.make_env(task)
    actions_rng = np.random.default_rng(0)
    env.reset(seed=args.seed)
    for _ in range(5):
        env.step(env.action_space.low + (env.action_space.high - env.action_space.low) * actions_rng.random(env.action_space.shape))
    episode_rng, episode_actions = env.unwrapped.np_random.bit_generator.state, []
    env.reset()  # a second episode, as after an episode's end
    for _ in range(7):
        action = env.action_space.low + (env.action_space.high - env.action_space.low) * actions_rng.random(env.action_space.shape)
        obs, *_ = env.step(action)
        episode_actions.append(torch.as_tensor(action))
    replayed = envs.make_env(task)
    np.testing.assert_array_equal(training_support.replay_env(replayed, args.seed, episode_rng, episode_actions), obs)
    for _ in range(3):
        action = env.action_space.sample()
        np.testing.assert_array_equal(replayed.step(action)[0], env.step(action)[0])
    np.testing.assert_array_equal(replayed.reset()[0], env.reset()[0])


# mpc_q_learning.py: the checkpoint is the end of an episode. Tiny runs (horizon 10, 15-step
# episodes) with replay and exploration noise, so that the buffer with its MPC solutions, the
# script's rng and the env's np_random all matter; per-episode and per-step updates.
import mpc_q_learning as ql

QL_TINY = dict(horizon=10, total_episodes=3, episode_length=15, buffer_size=30, batch_size=4, learning_starts=10,
               exploration_noise=0.3, progress_bar=False)


@pytest.mark.parametrize("options", [dict(update="episode", anneal_lr=True, max_grad_norm=50.0),
                                     dict(update="step", learning_rate=1e-5)], ids=["episode", "step"])
def test_q_learning_resume_equals_the_uninterrupted_run(options, tmp_path):
    args = dict(QL_TINY, seed=2, **options)
    full = ql.main(ql.Args(runs_dir=str(tmp_path / "full"), **args))
    stopped = ql.main(ql.Args(runs_dir=str(tmp_path / "stopped"), **args), stop_after=1)
    assert stopped.interrupted and stopped.episodes == 1 and len(stopped.training_rows) == 1
    run_dir = stopped.run_dir
    again = ql.main(ql.Args(resume=run_dir, total_episodes=9, seed=7), stop_after=3)  # other options are ignored
    assert again.interrupted and again.episodes == 3
    resumed = ql.main(ql.Args(resume=run_dir + "/"))
    assert not resumed.interrupted and resumed.run_dir == run_dir and resumed.episodes == 4
    np.testing.assert_allclose(list(resumed.theta.values()), list(full.theta.values()), rtol=1e-9, atol=0)
    assert resumed.training_rows[-1][1:-2] != resumed.training_rows[0][1:-2]  # θ moved
    for key in ("training_rows", "episode_costs", "episode_violations", "failures", "skipped_updates", "n_steps"):
        assert getattr(resumed, key) == getattr(full, key), key
    with open(f"{run_dir}/training.csv") as a, open(f"{full.run_dir}/training.csv") as b:
        assert a.read() == b.read()
    for i in range(4):
        with open(f"{run_dir}/episodes/episode_{i}.csv") as a, open(f"{full.run_dir}/episodes/episode_{i}.csv") as b:
            assert a.read() == b.read()
    runs = []
    for path in (full.run_dir, run_dir):
        acc = EventAccumulator(path, size_guidance={"scalars": 0})
        acc.Reload()
        runs.append({tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]
                     if tag.startswith(("theta/", "charts/episodic", "eval/", "losses/"))})
    assert runs[0] == runs[1]


def test_q_learning_resume_from_the_command_line_after_sigterm(tmp_path):
    """`python mpc_q_learning.py --resume runs/<run>` after a real SIGTERM (sent once the first
    checkpoint exists; the run stops after the episode it is in) finishes the run as the
    uninterrupted one."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    options = dict(horizon=10, total_episodes=8, episode_length=15, buffer_size=30, batch_size=4, learning_starts=10,
                   exploration_noise=0.3)
    script = str(Path(ql.__file__))
    argv = [sys.executable, script, "--no-progress-bar"] + [f"--{key.replace('_', '-')}={value}" for key, value in options.items()]
    proc = subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not glob.glob(str(tmp_path / "runs/*/checkpoint.cleanrl_model")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (out, err)
    (run_dir,) = glob.glob("runs/*", root_dir=tmp_path)
    episode = torch.load(tmp_path / run_dir / "checkpoint.cleanrl_model", weights_only=True)["resume"]["episode"]
    assert 1 <= episode < 9 and "interrupted after" in out
    resumed = subprocess.run([sys.executable, script, "--resume", run_dir, "--no-progress-bar"], cwd=tmp_path,
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0 and f"resumed at episode {episode} of 9" in resumed.stdout, (resumed.stdout, resumed.stderr)
    full = ql.main(ql.Args(runs_dir=str(tmp_path / "full"), progress_bar=False, **options))
    checkpoint = torch.load(tmp_path / run_dir / "checkpoint.cleanrl_model", weights_only=True)
    assert checkpoint["resume"]["episode"] == 9
    np.testing.assert_allclose(list(checkpoint["theta"].values()), list(full.theta.values()), rtol=1e-9, atol=0)
    with open(tmp_path / run_dir / "training.csv") as a, open(f"{full.run_dir}/training.csv") as b:
        assert a.read() == b.read()


def test_q_learning_resume_refuses_foreign_missing_or_corrupt_checkpoints(tmp_path):
    def refused(run_dir, message):
        with pytest.raises(SystemExit) as e:
            ql.main(ql.Args(resume=str(run_dir)))
        assert message in str(e.value) and "\n" not in str(e.value), str(e.value)

    refused(tmp_path / "nothing", "no such run folder")
    os.makedirs(tmp_path / "empty")
    refused(tmp_path / "empty", "no such file")
    for name, content, message in [
        ("td3", {"script": "mpc_td3", "theta": {}, "args": {}}, "not a model of mpc_q_learning.py, written by mpc_td3.py"),
        ("model", {"script": "mpc_q_learning", "theta": {"V0_0": 0.0}, "args": {"seed": 1}}, "of another version"),
        ("foreign", {"weights": torch.zeros(2)}, "it has no 'script' field"),
    ]:
        os.makedirs(tmp_path / name)
        torch.save(content, tmp_path / name / "checkpoint.cleanrl_model")
        refused(tmp_path / name, message)
    os.makedirs(tmp_path / "corrupt")
    (tmp_path / "corrupt" / "checkpoint.cleanrl_model").write_bytes(b"not a checkpoint")
    refused(tmp_path / "corrupt", "not loaded")
