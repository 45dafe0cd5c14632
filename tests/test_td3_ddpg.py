"""mpc_td3.py and mpc_ddpg.py: short real training runs (TensorBoard scalars, θ moves, saved
models evaluate to the same return), CleanRL's target-update cadence (the critic targets move
from learning_starts, before the MPC actor starts), and the masking of failed MPC solves in the
actor loss."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import dataclasses
import glob

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import envs
import mpc_ddpg
import mpc_sac
import mpc_td3
import rl_common
from mpc_core import MPCLayer

# tiny runs: ~150 steps, one evaluation episode, short horizon, without linear_system's θ guard (its
# own tests: test_validation_guard_*, and the resume tests)
TINY = dict(total_timesteps=160, learning_starts=50, actor_starts=100, batch_size=4, horizon=5, eval_episodes=1,
            eval_frequency=100, policy_frequency=2, validation_episodes=0)
MPC_KEYS = ("mpc/solve_time", "mpc/iterations", "mpc/failures", "mpc/degenerate_gradients", "mpc/sensitivity_time",
            "mpc/timeouts", "mpc/nonfinite")
CLEANRL_KEYS = ("charts/episodic_return", "charts/SPS", "losses/qf1_loss", "losses/actor_loss", "eval/episodic_return")


def scalars(run_name: str) -> set[str]:
    (event_file,) = glob.glob(f"runs/{run_name}/events.out.tfevents.*")
    acc = EventAccumulator(event_file)
    acc.Reload()
    return set(acc.Tags()["scalars"])


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg], ids=["td3", "ddpg"])
def test_mpc_actor_linear_system_trains_and_logs(script, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    args = script.Args(env="linear_system", seed=3, save_model=True, **TINY)
    result = script.main(args)
    printed = capsys.readouterr().out
    assert "MPC solver: sqp_hpipm (a QP, N·nx = 10 < 40" in printed  # what "auto" chose at horizon 5, and why
    assert set(result.outputs) >= {"run folder (TensorBoard events)", "model"}
    for path in result.outputs.values():  # every output exists and its path is printed at the end
        assert os.path.exists(path) and f"  {path}  (" in printed.split("wrote:")[-1], (path, printed)
    tags = scalars(result.run_name)
    assert set(CLEANRL_KEYS + MPC_KEYS) <= tags
    names = list(result.theta)
    assert {f"theta/{name}" for name in names} <= tags
    if script is mpc_td3:
        assert {"losses/qf2_loss", "losses/qf2_values"} <= tags
    theta, theta0 = np.array(list(result.theta.values())), np.array([result.theta_initial[n] for n in names])
    assert np.all(np.isfinite(theta))
    assert np.max(np.abs(theta - theta0)) > 1e-4  # the actor updates moved θ
    assert result.solves > 150 and result.failures <= result.solves
    # 29 actor updates (global_step 102, 104, ..., 158) of 4 policy gradients each
    assert result.policy_gradients == 29 * 4 and 0 <= result.degenerate_gradients <= result.policy_gradients
    assert np.isfinite(result.eval_return) and result.eval_return < 0.0

    # the saved model evaluates (same deterministic episodes) to the same return
    # (and so does the checkpoint that every run writes; it holds the same θ and networks)
    (best_key,) = [key for key in result.outputs if key.startswith("best model")]
    assert sorted(glob.glob(f"runs/{result.run_name}/*.cleanrl_model")) == sorted(
        [result.outputs["model"], result.outputs["checkpoint (θ, networks)"], result.outputs[best_key]])
    for path in (result.outputs["model"], result.outputs["checkpoint (θ, networks)"]):
        loaded = script.main(script.Args(eval_model=path, eval_episodes=1))
        assert loaded.eval_return == pytest.approx(result.eval_return, rel=1e-6)
        assert loaded.theta == pytest.approx(result.theta)
    # best_model holds the θ of the best evaluation (steps 0, 100, 160 here), which it evaluates to again
    best_step, best_return, _ = max(result.evaluations, key=lambda e: e[1])
    assert best_key == f"best model (step {best_step})"
    best = script.main(script.Args(eval_model=result.outputs[best_key], eval_episodes=1))
    assert best.eval_return == pytest.approx(best_return, rel=1e-6)
    assert torch.load(result.outputs[best_key], weights_only=True)["step"] == best_step


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg], ids=["td3", "ddpg"])
def test_evaluation_frequency_does_not_change_the_training(script, tmp_path, monkeypatch):
    """The evaluation has its own env and draws no random numbers: the same seed learns the same θ
    whether it evaluates every 40 steps or only at the start and the end; the learning curve
    (PNG, CSV) has every evaluation."""
    monkeypatch.chdir(tmp_path)
    often = script.main(script.Args(env="linear_system", seed=3, **{**TINY, "eval_frequency": 40}))
    rare = script.main(script.Args(env="linear_system", seed=3, **{**TINY, "eval_frequency": 1000}))
    assert often.theta == rare.theta != often.theta_initial
    assert often.episode_returns == rare.episode_returns and often.solves - rare.solves == 0
    assert often.eval_return == rare.eval_return
    assert [e[0] for e in often.evaluations] == [0, 40, 80, 120, 160]
    assert [e[0] for e in rare.evaluations] == [0, 160]
    assert os.path.getsize(often.outputs["learning curve"]) > 10_000
    curve = np.loadtxt(often.outputs["evaluations CSV"], delimiter=",", skiprows=1)
    np.testing.assert_allclose(curve, np.array(often.evaluations))


# the MPC actor waits for actor_starts; the run ends before it
WARM_UP = dict(total_timesteps=90, learning_starts=50, actor_starts=1000, batch_size=4, horizon=5, eval_episodes=1,
               eval_frequency=1000, policy_frequency=2)


def record_initial_parameters(module_class, created):
    """A subclass of module_class that appends (module, its parameters right after __init__ and
    after each load_state_dict, loaded?) to `created`."""

    def snapshot(module):
        return {name: p.detach().clone() for name, p in module.named_parameters()}

    class Recording(module_class):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            created.append({"module": self, "initial": snapshot(self), "loaded": False})

        def load_state_dict(self, *args, **kwargs):  # the scripts load the targets from the online networks
            result = super().load_state_dict(*args, **kwargs)
            entry = next(e for e in created if e["module"] is self)
            entry.update(initial=snapshot(self), loaded=True)
            return result

    return Recording


def max_change(entry) -> float:
    return max((p.detach() - entry["initial"][name]).abs().max().item() for name, p in entry["module"].named_parameters())


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg], ids=["td3", "ddpg"])
def test_critic_targets_move_before_the_mpc_actor_starts(script, tmp_path, monkeypatch):
    """CleanRL's cadence: from learning_starts the critic targets are Polyak-averaged every
    policy_frequency steps, also while the MPC actor (θ) waits for actor_starts."""
    monkeypatch.chdir(tmp_path)
    critics = []
    monkeypatch.setattr(script, "QNetwork", record_initial_parameters(script.QNetwork, critics))
    result = script.main(script.Args(env="linear_system", seed=3, **WARM_UP))
    targets = [e for e in critics if e["loaded"]]
    online = [e for e in critics if not e["loaded"]]
    assert len(targets) == len(online) == (2 if script is mpc_td3 else 1)
    for entry in online + targets:
        assert max_change(entry) > 1e-6, "the critics and their targets learn from learning_starts"
    for target, critic in zip(targets, online):  # the targets lag the critics (τ = 0.005, 19 updates)
        lag = max((t - c).abs().max().item() for t, c in zip(target["module"].parameters(), critic["module"].parameters()))
        assert 0.0 < max_change(target) < lag
    assert result.theta == result.theta_initial  # the MPC actor has not moved yet
    assert result.policy_gradients == 0


def test_mlp_actor_starts_at_learning_starts(tmp_path, monkeypatch):
    """CleanRL's MLP actor learns from learning_starts on; actor_starts is for the MPC actor only."""
    monkeypatch.chdir(tmp_path)
    actors = []
    monkeypatch.setattr(mpc_td3, "Actor", record_initial_parameters(mpc_td3.Actor, actors))
    mpc_td3.main(mpc_td3.Args(env="linear_system", actor="mlp", seed=2, **WARM_UP))
    (actor,), (target,) = [e for e in actors if not e["loaded"]], [e for e in actors if e["loaded"]]
    assert max_change(actor) > 1e-4 and max_change(target) > 0.0


def test_mlp_actor_baseline_linear_system(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = mpc_td3.main(mpc_td3.Args(env="linear_system", actor="mlp", seed=2, **TINY))
    tags = scalars(result.run_name)
    assert set(CLEANRL_KEYS) <= tags
    assert not any(tag.startswith(("mpc/", "theta/")) for tag in tags)
    assert result.solves == 0 and np.isfinite(result.eval_return)


def test_mpc_td3_chain_mass_positive_theta(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = mpc_td3.Args(env="chain_mass", seed=1, learn=("Q", "k", "l"), theta_bounds=("l=0.03,0.04",), **TINY)
    result = mpc_td3.main(args)
    tags = scalars(result.run_name)
    assert set(CLEANRL_KEYS + MPC_KEYS) <= tags
    theta = result.theta
    assert {"theta/q_diag_0", "theta/k_1_2", "theta/l_0_0"} <= tags
    values = np.array(list(theta.values()))
    assert np.all(values > 0.0)  # exp-parameterized cost weights and model parameters
    assert all(0.03 - 1e-12 <= theta[n] <= 0.04 + 1e-12 for n in theta if n.startswith("l_"))
    assert max(abs(theta[n] - result.theta_initial[n]) for n in theta) > 1e-5


def make_actor(transform="exp", **mpc_args):
    args = mpc_td3.with_task_defaults(mpc_td3.Args(env="linear_system", horizon=5, **mpc_args))
    env = mpc_td3.make_env(args)
    layer = MPCLayer(mpc_td3.make_mpc(args))
    return mpc_td3.MPCActor(layer, args.env, transform, ()), mpc_td3.QNetwork(env)


def actor_loss_grad(actor, qf1, obs, warm_starts=None):
    actor.theta_raw.grad = None
    actions = actor(obs, warm_starts=warm_starts)
    loss = -mpc_td3.masked_mean(qf1(obs, actions).view(-1), actor.last_success)
    loss.backward()
    return actor.theta_raw.grad.clone(), actor.last_success.clone()


OBS = torch.tensor([[0.5, 0.5], [0.2, -0.3], [0.9, 0.8]], dtype=torch.float32)


def test_failed_sample_is_masked_out_of_the_actor_loss(monkeypatch):
    torch.manual_seed(0)
    actor, qf1 = make_actor()
    mpc = actor.layer.mpc
    solve_batch = mpc.solve_batch

    def second_fails(S, **kwargs):  # a failed Solution for the second sample
        sols = solve_batch(S, **kwargs)
        if len(sols) == 3:
            sols[1] = dataclasses.replace(sols[1], success=False, status="Maximum_Iterations_Exceeded")
        return sols

    monkeypatch.setattr(mpc, "solve_batch", second_fails)
    grad, success = actor_loss_grad(actor, qf1, OBS)
    assert success.tolist() == [True, False, True]
    assert torch.all(torch.isfinite(grad)) and grad.abs().max() > 0
    grad_ok, _ = actor_loss_grad(actor, qf1, OBS[[0, 2]])  # the two good samples alone
    torch.testing.assert_close(grad, grad_ok, rtol=1e-6, atol=1e-12)


def test_real_solver_failures_give_a_finite_zero_gradient():
    torch.manual_seed(0)
    actor, qf1 = make_actor(mpc_max_iter=1, mpc_tol=1e-12, solver="ipopt")  # IPOPT cannot converge in one iteration
    grad, success = actor_loss_grad(actor, qf1, OBS)
    assert not success.any()
    assert torch.all(torch.isfinite(grad)) and torch.all(grad == 0)


def test_square_transform_and_bounds_keep_theta_valid():
    args = mpc_td3.Args(env="chain_mass", horizon=3, learn=("Q", "k"))
    actor = mpc_td3.MPCActor(MPCLayer(mpc_td3.make_mpc(args)), args.env, "square", ("k=0.5,2.0", "q_diag_0=1,20"))
    torch.testing.assert_close(actor.theta(), torch.as_tensor(actor.layer.mpc.theta))
    with torch.no_grad():
        actor.theta_raw.sub_(10.0)  # a huge step: raw² would leave the bounds
    actor.project()
    theta = dict(zip(actor.names, actor.theta().detach().numpy()))
    assert all(0.5 - 1e-12 <= theta[n] <= 2.0 + 1e-12 for n in theta if n.startswith("k_"))  # sqrt(lb)² rounds
    assert 1.0 - 1e-12 <= theta["q_diag_0"] <= 20.0 + 1e-12
    assert all(v >= 0.0 for v in theta.values())
    with pytest.raises(ValueError, match="no θ entry or group"):
        mpc_td3.MPCActor(actor.layer, args.env, "exp", ("nonsense=0,1",))


@pytest.mark.parametrize("script,sig", [(mpc_td3, "SIGTERM"), (mpc_ddpg, "SIGINT")], ids=["td3-SIGTERM", "ddpg-SIGINT"])
def test_interrupted_run_keeps_its_checkpoint_and_results(script, sig, tmp_path):
    """SIGTERM/SIGINT stop the loop after the current step; the run writes its checkpoint (θ and
    networks, evaluable with --eval-model), evaluations.csv and learning curve, lists them, exits 130."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    argv = [sys.executable, str(Path(script.__file__)), "--env", "linear_system", "--total-timesteps", "5000",
            "--learning-starts", "50", "--actor-starts", "100", "--batch-size", "4", "--horizon", "5",
            "--eval-episodes", "1", "--eval-frequency", "50"]
    proc = subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not glob.glob(str(tmp_path / "runs/*/checkpoint.cleanrl_model")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
    time.sleep(1.0)  # a few more steps
    proc.send_signal(getattr(signal, sig))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (out, err)
    assert "interrupted after" in out and "of 5000 steps" in out, out
    (run_dir,) = glob.glob(str(tmp_path / "runs/*"))
    for name in ("checkpoint.cleanrl_model", "evaluations.csv", "learning_curve.png"):
        assert os.path.exists(os.path.join(run_dir, name)) and os.path.join(os.path.basename(run_dir), name) in out, name
    checkpoint = torch.load(os.path.join(run_dir, "checkpoint.cleanrl_model"), weights_only=True)
    assert 50 <= checkpoint["step"] < 5000 and checkpoint["script"] == script.SCRIPT
    curve = np.loadtxt(os.path.join(run_dir, "evaluations.csv"), delimiter=",", skiprows=1, ndmin=2)
    assert curve[0, 0] == 0 and curve.shape[0] >= 2 and curve[-1, 0] <= checkpoint["step"]
    evaluated = script.main(script.Args(eval_model=os.path.join(run_dir, "checkpoint.cleanrl_model"), eval_episodes=1))
    assert evaluated.theta == pytest.approx(checkpoint["theta"]) and np.isfinite(evaluated.eval_return)


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg], ids=["td3", "ddpg"])
def test_theta_lr_decay_reaches_zero_at_the_budget(script, tmp_path, monkeypatch):
    """--theta-lr-decay: the MPC actor's learning rate falls linearly from --theta-lr at actor_starts
    to 0 at total_timesteps (last update at step 158 of 160, actor_starts 100: 1/30 of it is left)."""
    monkeypatch.chdir(tmp_path)
    decayed = script.main(script.Args(env="linear_system", seed=3, theta_lr=1e-3, theta_lr_decay=True, **TINY))
    saved = torch.load(decayed.outputs["checkpoint (θ, networks)"], weights_only=True)
    lr = saved["resume"]["optimizers"]["actor_optimizer"]["param_groups"][0]["lr"]
    assert lr == pytest.approx(1e-3 * (1 - 58 / 60), rel=1e-12)
    assert max(abs(decayed.theta[n] - decayed.theta_initial[n]) for n in decayed.theta) > 0  # θ moved


def test_the_replay_buffer_size_is_a_task_default():
    """linear_system and cstr keep the 400 newest transitions (RL_DEFAULTS.buffer_size, measured:
    docs/defaults.md#buffer-size); the other tasks 1e6; --buffer-size overrides; the run's buffer has that size."""
    for script in (mpc_td3, mpc_ddpg):
        assert script.with_task_defaults(script.Args(env="linear_system")).buffer_size == 400
        assert script.with_task_defaults(script.Args(env="cstr")).buffer_size == 400
        assert script.with_task_defaults(script.Args(env="chain_mass")).buffer_size == 1_000_000
        assert script.with_task_defaults(script.Args(env="linear_system", buffer_size=50)).buffer_size == 50
    assert envs.rl_defaults("linear_system").buffer_size == 400


VALIDATION = dict(validation_episodes=2, validation_seed=30_000)


def validation_return(script, args, theta: dict) -> float:
    """J_val(θ): the mean return of the guard's validation episodes, by an MPC actor built here at θ."""
    args = script.with_task_defaults(args)
    env = script.make_env(args)
    actor, _ = script.build_actor(args, env)
    actor.set_theta_by_name(theta)
    return rl_common.evaluate(actor, env, VALIDATION["validation_episodes"], VALIDATION["validation_seed"])[0]


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg, mpc_sac], ids=["td3", "ddpg", "sac"])
def test_validation_guard_never_ends_worse_than_theta0(script, tmp_path, monkeypatch):
    """--validation-episodes: an Adam θ step (1e-2 on linear_system's signed θ) that ruins the MPC within
    200 steps. Without the guard the final θ validates worse than θ0; with it, θ is put back at
    every check where it validates worse than the best so far, so the final θ validates at least as
    well as θ0 (J_val recomputed here by an actor of our own at the runs' final θ)."""
    monkeypatch.chdir(tmp_path)
    # (Adam moves every θ entry by about the learning rate: a step that ruins the MPC in 200 steps)
    options = dict(env="linear_system", seed=1, theta_lr=1e-2, theta_optimizer="adam",
                   **{**TINY, "total_timesteps": 300, "validation_episodes": None})
    guarded = script.main(script.Args(**{**options, **VALIDATION}))
    unguarded = script.main(script.Args(**{**options, "validation_episodes": 0}))
    base = script.Args(**options)
    j0 = validation_return(script, base, guarded.theta_initial)
    assert validation_return(script, base, unguarded.theta) < j0 - 1.0  # the step ruins the MPC without the guard
    assert validation_return(script, base, guarded.theta) >= j0 - 1e-9
    acc = EventAccumulator(glob.glob(f"runs/{guarded.run_name}/events.out.tfevents.*")[0])
    acc.Reload()
    put_back = [e.value for e in acc.Scalars("eval/theta_put_back")]
    assert [e.step for e in acc.Scalars("eval/validation_return")] == [0, 200, 300] and 1.0 in put_back
    # the guard state is in the checkpoint: the θ step halved at each put-back
    saved = torch.load(guarded.outputs["checkpoint (θ, networks)"], weights_only=True)["resume"]["guard"]
    assert saved["step_scale"] == 0.5 ** sum(put_back) and saved["reverts"] == sum(put_back)
    # a guard state of the earlier layout (θ raw as best_theta_raw) loads the same
    actor, _ = script.build_actor(script.with_task_defaults(base), script.make_env(script.with_task_defaults(base)))
    guard = rl_common.ValidationGuard(actor, None, None, None, 2, 30_000)
    guard.load_state_dict({"best_return": saved["best_return"], "best_theta_raw": saved["best_parameters"][0],
                           "reverts": saved["reverts"]})
    assert guard.best_return == saved["best_return"] and guard.reverts == saved["reverts"]
    torch.testing.assert_close(guard.best_parameters[0], saved["best_parameters"][0], rtol=0, atol=0)


def test_target_policy_noise_is_a_task_default_of_td3_only():
    """TD3's target policy smoothing: CleanRL's 0.2, but 0 on linear_system (RL_DEFAULTS; measured:
    docs/defaults.md#target-policy-noise); --target-policy-noise overrides; DDPG has no such option."""
    assert mpc_td3.with_task_defaults(mpc_td3.Args(env="linear_system")).target_policy_noise == 0.0
    assert mpc_td3.with_task_defaults(mpc_td3.Args(env="chain_mass")).target_policy_noise == 0.2
    assert mpc_td3.with_task_defaults(mpc_td3.Args(env="linear_system", target_policy_noise=0.1)).target_policy_noise == 0.1
    assert not hasattr(mpc_ddpg.with_task_defaults(mpc_ddpg.Args(env="linear_system")), "target_policy_noise")
    with pytest.raises(SystemExit, match="--target-policy-noise must be ≥ 0, got -0.1"):
        mpc_td3.main(mpc_td3.Args(env="linear_system", target_policy_noise=-0.1))
