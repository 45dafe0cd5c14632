"""The task contract (envs/__init__.py, envs/README.md): every registered task declares the RL
defaults the scripts read, its observation becomes the MPC's inputs through mpc_inputs, and
all three scripts run on every task with nothing task-specific in them."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest
import torch

import envs
import mpc_ddpg
import mpc_q_learning
import mpc_td3
from mpc_core import MPCLayer

TASKS = list(envs.TASKS)
# tiny TD3/DDPG runs on the tasks' own defaults (horizon, θ, solver), but the budget
TINY = dict(total_timesteps=120, learning_starts=40, actor_starts=60, batch_size=4, eval_episodes=1,
            eval_frequency=1000)


@pytest.mark.parametrize("task", TASKS)
def test_task_declares_consistent_defaults(task):
    defaults = envs.rl_defaults(task)
    assert isinstance(defaults, envs.TaskDefaults)
    mpc = envs.make_mpc(task, N=3, learn=defaults.learn)
    groups = set(mpc.unflatten(mpc.theta))
    assert groups == set(defaults.learn)  # each default θ group exists in the task's MPC
    # θ groups kept positive start positive (exp/square transforms need θ0 > 0)
    for name, value in mpc.unflatten(mpc.theta).items():
        if name in defaults.positive:
            assert np.all(np.asarray(value) > 0), (name, value)
    # the declared episode-length option sets the episode length
    env = envs.make_env(task, **{defaults.episode_length_option: 7})
    env.reset(seed=0)
    steps = 0
    while True:
        steps += 1
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            break
    assert steps == 7
    q = defaults.q_learning
    if q is not None:
        assert envs.make_mpc(task, N=2, learn=q.learn).n_theta >= len(q.learn)  # make_mpc accepts them


@pytest.mark.parametrize("task", TASKS)
def test_mpc_inputs_shapes(task):
    env = envs.make_env(task)
    obs, _ = env.reset(seed=1)
    mpc = envs.make_mpc(task, N=6)
    state, p_stage = envs.mpc_inputs(task, obs, mpc.N)
    assert state.shape == (mpc.nx,)
    if mpc.n_p_stage == 0:
        assert p_stage is None
    else:
        assert p_stage.shape == (mpc.N + 1, mpc.n_p_stage)


def test_hvac_actor_acts_on_the_forecast_it_is_given():
    """MPCActor on hvac observations = the MPC solved at the observation's state and the first
    N + 1 stages of its forecast (N = 8 < the observation's 32), and the forecast matters."""
    from envs import hvac

    env = envs.make_env("hvac")
    obs, _ = env.reset(seed=3)
    mpc = envs.make_mpc("hvac", N=8, tol=1e-9)
    actor = mpc_td3.MPCActor(MPCLayer(mpc), "hvac", "exp", ())
    for _ in range(200):  # the closed loop until the heat pump runs between its bounds
        action = actor(torch.as_tensor(obs[None])).detach().double().numpy()[0]
        if 0.1 < action[0] < hvac.P_MAX_KW - 0.5:
            break
        obs, *_ = env.step(action)
    x = obs[: hvac.NX]
    stages = obs[hvac.NX + 1:].reshape(-1, hvac.N_STAGE_VALUES)
    direct = mpc.solve(x, p_stage=stages[:9])
    assert 0.1 < direct.u0[0] < hvac.P_MAX_KW - 0.5
    np.testing.assert_allclose(action, direct.u0, atol=1e-5)  # float32 actions
    warmer = stages[:9].copy()
    warmer[:, 3] += 1.5  # a comfort band 1.5 K higher over the horizon: heat more
    assert mpc.solve(x, p_stage=warmer).u0[0] > direct.u0[0] + 0.1
    with pytest.raises(ValueError, match="longer than the observation's forecast"):
        hvac.mpc_inputs(obs, 40)


def test_parse_options_routes_keys_and_names_the_bad_ones():
    assert envs.parse_options("chain_mass", ["n_mass=4", "z_min=-0.2", "disturbance_max=0.0"]) == (
        {"n_mass": 4, "z_min": -0.2, "disturbance_max": 0.0}, {"n_mass": 4, "z_min": -0.2})
    assert envs.parse_options("linear_system", ["violation_cost=indicator"]) == ({"violation_cost": "indicator"}, {})
    with pytest.raises(ValueError, match="hvac has no option 'n_mass'"):
        envs.parse_options("hvac", ["n_mass=3"])
    with pytest.raises(ValueError, match="must read key=value"):
        envs.parse_options("hvac", ["=3"])
    with pytest.raises(ValueError, match="has no option 'N'"):  # set by the scripts' --horizon
        envs.parse_options("cartpole", ["N=3"])


@pytest.mark.parametrize("script,task", [(mpc_td3, "hvac"), (mpc_ddpg, "cartpole")], ids=["td3-hvac", "ddpg-cartpole"])
def test_td3_ddpg_train_the_mpc_actor_on_the_new_tasks(script, task, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    defaults = envs.rl_defaults(task)
    short_episodes = (f"{defaults.episode_length_option}=50",)
    result = script.main(script.Args(env=task, seed=2, save_model=True, env_kwargs=short_episodes, **TINY))
    mpc = envs.make_mpc(task, N=defaults.horizon, learn=defaults.learn)
    assert list(result.theta) == mpc.theta_names  # the task's default θ
    theta = np.array(list(result.theta.values()))
    theta0 = np.array([result.theta_initial[n] for n in result.theta])
    assert np.all(np.isfinite(theta)) and np.max(np.abs(theta - theta0)) > 1e-5  # the actor updates moved θ
    assert result.failures == 0 and result.policy_gradients == 29 * 4  # steps 62, 64, ..., 118
    assert np.isfinite(result.eval_return)
    evaluation = script.main(script.Args(eval_model=result.outputs["model"], eval_episodes=1))
    assert evaluation.eval_return == pytest.approx(result.eval_return, rel=1e-6)


def test_q_learning_refuses_a_task_that_does_not_offer_it(tmp_path):
    """cstr's RL_DEFAULTS.q_learning is None (measured: it does not learn there): a clear one-line error."""
    assert envs.rl_defaults("cstr").q_learning is None
    with pytest.raises(SystemExit, match="--env cstr: Q-learning is not offered"):
        mpc_q_learning.main(mpc_q_learning.Args(env="cstr", total_episodes=1, runs_dir=str(tmp_path)))


@pytest.mark.parametrize("task", [t for t in TASKS if envs.rl_defaults(t).q_learning is not None])
def test_q_learning_runs_on_every_task(task, tmp_path):
    q = envs.rl_defaults(task).q_learning
    # hvac's first 6 steps cost nothing (no heating needed), so their TD errors and θ's update are 0
    length = 12 if task == "hvac" else 6
    out = mpc_q_learning.main(mpc_q_learning.Args(env=task, total_episodes=2, episode_length=length, horizon=6,
                                                  runs_dir=str(tmp_path), progress_bar=False))
    assert out.failures == 0 and out.n_steps == 3 * length
    assert list(out.theta) == envs.make_mpc(task, N=2, learn=q.learn).theta_names
    first = np.array(out.training_rows[0][1:-2])
    assert np.all(np.isfinite(list(out.theta.values())))
    assert not np.array_equal(first, np.array(out.training_rows[1][1:-2]))  # episode 0's update moved θ
    header = open(os.path.join(out.run_dir, "episodes", "episode_0.csv")).readline().strip().split(",")
    assert sum(column.startswith("x_") for column in header) == envs.make_mpc(task, N=2).nx  # the MPC's state


def test_hvac_actor_gradient_matches_finite_differences():
    """vᵀ∂π/∂θ through MPCActor (obs -> state and forecast -> MPC, θ = exp(raw)) on closed-loop
    hvac states, some with the heat pump at a bound, against central differences in raw θ."""
    env = envs.make_env("hvac")
    obs, _ = env.reset(seed=10000)
    actor = mpc_td3.MPCActor(MPCLayer(envs.make_mpc("hvac", tol=1e-10)), "hvac", "exp", ())
    rng = np.random.default_rng(0)
    states = []
    for k in range(60):
        with torch.no_grad():
            action = actor(torch.as_tensor(obs[None])).double().numpy()[0]
        if k % 6 == 0:
            states.append(obs.copy())
        obs, *_ = env.step(action + rng.normal(0.0, 0.3))
    obs_batch, v = torch.as_tensor(np.array(states)), torch.as_tensor(rng.normal(size=len(states)))
    actor.theta_raw.grad = None
    (v * actor(obs_batch).double().view(-1)).sum().backward()
    grad = actor.theta_raw.grad.clone()
    raw0, fd, step = actor.theta_raw.detach().clone(), torch.zeros_like(grad), 1e-5
    with torch.no_grad():
        for i in range(len(raw0)):
            values = []
            for h in (step, -step):
                actor.theta_raw.copy_(raw0)
                actor.theta_raw[i] += h
                values.append(float((v * actor(obs_batch).double().view(-1)).sum()))
            fd[i] = (values[0] - values[1]) / (2 * step)
    assert float((grad - fd).abs().max() / fd.abs().max()) < 1e-3, (grad, fd)
