"""Tests of mpc_q_learning.py: a short real training run, its outputs, and the TD update."""

import os
import sys
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import csv  # noqa: E402
import glob  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import tyro  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

import envs  # noqa: E402
import mpc_q_learning as ql  # noqa: E402

N_SHORT = 10  # MPC horizon of the short runs
GAMMA = 0.9


def read_csv(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], dtype=float)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    args = ql.Args(horizon=N_SHORT, total_episodes=3, episode_length=20, runs_dir=str(runs), plot=True,
                   save_model=True, progress_bar=False)
    return args, ql.main(args)


def test_short_run_writes_figure_data(short_run):
    args, out = short_run
    run_dir = out["run_dir"]
    names = list(out["theta"])
    assert names == envs.make_mpc("linear_system", N=N_SHORT).theta_names

    header, training = read_csv(os.path.join(run_dir, "training.csv"))
    assert header == ["episode", *names, "cost", "violations"]
    assert training.shape == (4, len(header))  # 3 training episodes + the final evaluation
    np.testing.assert_array_equal(training[:, 0], [0, 1, 2, 3])
    # Row 0 holds the initial θ (the paper's initial model), later rows the learned one.
    theta0 = training[0, 1:-2]
    np.testing.assert_allclose(theta0, envs.make_mpc("linear_system", N=N_SHORT).theta)
    assert not np.allclose(training[-1, 1:-2], theta0)
    np.testing.assert_allclose(training[-1, 1:-2], list(out["theta"].values()))
    np.testing.assert_allclose(training[:, -2], out["episode_costs"])
    np.testing.assert_array_equal(training[:, -1], out["episode_violations"])

    for i in range(4):
        header_i, episode = read_csv(os.path.join(run_dir, "episodes", f"episode_{i}.csv"))
        assert header_i == ["k", "x_0", "x_1", "u", "cost"]
        assert episode.shape == (20, 5)
        np.testing.assert_array_equal(episode[:, 0], np.arange(20))
        np.testing.assert_allclose(episode[0, 1:3], [0.5, 0.5])  # the env's s0
        assert np.all(np.abs(episode[:, 3]) <= 1.0 + 1e-9)
        # the stage cost column is the env's L(s, a), recomputed here from s and a
        costs = [envs.linear_system.stage_cost(row[1:3], row[3:4])[0] for row in episode]
        np.testing.assert_allclose(episode[:, 4], costs, rtol=1e-12)
        assert episode[:, 4].sum() == pytest.approx(training[i, -2])
    for png in out["figures"]:
        assert os.path.getsize(png) > 10_000


def test_short_run_writes_tensorboard_scalars(short_run):
    _, out = short_run
    events = glob.glob(os.path.join(out["run_dir"], "events.out.tfevents.*"))
    assert len(events) == 1
    acc = EventAccumulator(events[0])
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    expected = {"losses/td_error", "charts/episodic_cost", "charts/episodic_return", "charts/constraint_violations",
                "charts/SPS", "mpc/solve_time", "mpc/iterations", "mpc/failures", "mpc/sensitivity_time",
                *[f"theta/{n}" for n in out["theta"]]}
    assert expected <= tags, expected - tags
    costs = [e.value for e in acc.Scalars("charts/episodic_cost")]
    np.testing.assert_allclose(costs, out["episode_costs"][:3], rtol=1e-6)
    assert [e.step for e in acc.Scalars("charts/episodic_cost")] == [20, 40, 60]
    # default schedules: α annealed linearly, noise 0.3 → 0 over the first 2/3 of the episodes
    alpha = ql.ENV_DEFAULTS["linear_system"]["learning_rate"]
    np.testing.assert_allclose([e.value for e in acc.Scalars("charts/learning_rate")],
                               [alpha, alpha * 2 / 3, alpha / 3], rtol=1e-6)
    np.testing.assert_allclose([e.value for e in acc.Scalars("charts/exploration_noise")], [0.3, 0.15, 0.0],
                               rtol=1e-6, atol=1e-12)
    assert len(acc.Scalars("losses/update_norm")) == 3
    b0 = acc.Scalars("theta/b_0")[-1].value
    assert b0 == pytest.approx(out["theta"]["b_0"], rel=1e-6, abs=1e-9)
    assert all(e.value > 0 for e in acc.Scalars("mpc/iterations"))
    assert "hyperparameters/text_summary" in acc.Tags()["tensors"]


def test_saved_model_loads_for_evaluation(short_run, tmp_path):
    args, out = short_run
    model = os.path.join(out["run_dir"], f"{args.exp_name}.cleanrl_model")
    evaluation = ql.main(ql.Args(horizon=N_SHORT, total_episodes=0, episode_length=20, load_model=model,
                                 runs_dir=str(tmp_path), progress_bar=False))
    assert evaluation["theta"] == out["theta"]  # no learning during the evaluation
    assert evaluation["episode_costs"][0] == pytest.approx(out["episode_costs"][-1], rel=1e-6)


def collect_transitions(mpc, n_steps, seed=0):
    """Transitions of the greedy MPC policy on the true system, θ fixed."""
    env = envs.make_env("linear_system")
    obs, _ = env.reset(seed=seed)
    timer = ql.Timer()
    sol_v = mpc.solve(obs)
    batch = []
    for _ in range(n_steps):
        sol_q = mpc.solve(obs, action=sol_v.u0, warm_start=sol_v)
        next_obs, _, terminated, _, info = env.step(sol_v.u0)
        sol_v_next = mpc.solve(next_obs, warm_start=mpc.shift(sol_v))
        batch.append(ql.Transition(obs, sol_v.u0, info["stage_cost"], next_obs, terminated, sol_q, sol_v_next))
        obs, sol_v = next_obs, sol_v_next
    return batch, timer


def td_loss(mpc, batch, timer):
    deltas = []
    for tr in batch:
        ql.resolve(mpc, tr, timer)
        deltas.append(ql.td_error(mpc, tr, GAMMA, timer)[0])
    return 0.5 * float(np.mean(np.square(deltas)))


def test_td_error_matches_independent_cold_solves():
    mpc = envs.make_mpc("linear_system", N=N_SHORT)
    batch, timer = collect_transitions(mpc, 5)
    for tr in batch:
        delta, grad_q = ql.td_error(mpc, tr, GAMMA, timer)
        q = mpc.solve(tr.obs, action=tr.action)  # cold solves, no warm start
        v_next = mpc.solve(tr.next_obs)
        assert delta == pytest.approx(tr.cost + GAMMA * v_next.value - q.value, abs=1e-6)
        np.testing.assert_allclose(grad_q, mpc.value_gradient(q), atol=1e-5)
        assert grad_q[mpc.theta_names.index("V0_0")] == pytest.approx(1.0)


def test_td_error_on_fixed_batch_decreases():
    mpc = envs.make_mpc("linear_system", N=N_SHORT)
    batch, timer = collect_transitions(mpc, 20)
    theta0 = mpc.theta
    loss0 = td_loss(mpc, batch, timer)
    assert loss0 > 1e-3
    for _ in range(10):
        for tr in batch:
            ql.resolve(mpc, tr, timer)
        deltas, skipped, _ = ql.batch_update(mpc, batch, GAMMA, 1e-3, timer)
        assert skipped == 0 and len(deltas) == len(batch)
    loss = td_loss(mpc, batch, timer)
    assert not np.allclose(mpc.theta, theta0)
    assert loss < 0.8 * loss0, (loss0, loss)


def test_update_direction_is_clipped_to_max_grad_norm():
    mpc = envs.make_mpc("linear_system", N=N_SHORT)
    batch, timer = collect_transitions(mpc, 5)
    theta0 = mpc.theta
    expected = np.mean([d * g for d, g in (ql.td_error(mpc, tr, GAMMA, timer) for tr in batch)], axis=0)
    _, _, norm = ql.batch_update(mpc, batch, GAMMA, 1e-3, timer)  # no clipping
    assert norm == pytest.approx(np.linalg.norm(expected))
    np.testing.assert_allclose(mpc.theta - theta0, 1e-3 * expected, rtol=1e-9, atol=1e-15)
    mpc.theta = theta0
    max_norm = 0.5 * norm
    _, _, norm_clipped = ql.batch_update(mpc, batch, GAMMA, 1e-3, timer, max_grad_norm=max_norm)
    assert norm_clipped == pytest.approx(norm)  # the norm before clipping is reported
    np.testing.assert_allclose(mpc.theta - theta0, 1e-3 * 0.5 * expected, rtol=1e-9, atol=1e-15)


def test_paper_settings_parse_from_the_command_line():
    args = tyro.cli(ql.Args, args=["--learning-rate", "1e-4", "--exploration-noise", "0", "--no-anneal-lr",
                                   "--max-grad-norm", "0"])
    assert (args.learning_rate, args.exploration_noise, args.anneal_lr, args.max_grad_norm) == (1e-4, 0.0, False, 0.0)
    defaults = ql.Args()
    assert defaults.anneal_lr and defaults.max_grad_norm == 1.0 and defaults.exploration_noise_final == 0.0
    assert defaults.exploration_fraction * defaults.total_episodes == 20  # greedy in the last 10 episodes


def test_failed_solves_skip_the_update():
    mpc = envs.make_mpc("linear_system", N=N_SHORT)
    batch, timer = collect_transitions(mpc, 3)
    starved = envs.make_mpc("linear_system", N=N_SHORT, max_iter=1)
    failed = starved.solve(batch[0].obs, action=np.array([0.9]))
    assert not failed.success
    batch[1].sol_q = failed
    assert ql.td_error(mpc, batch[1], GAMMA, timer) is None
    theta0 = mpc.theta
    deltas, skipped, _ = ql.batch_update(mpc, batch, GAMMA, 1e-4, timer)
    assert skipped == 1 and len(deltas) == 2
    assert np.all(np.isfinite(mpc.theta)) and not np.allclose(mpc.theta, theta0)


def test_per_step_replay_run_with_decaying_exploration(tmp_path):
    args = ql.Args(horizon=N_SHORT, total_episodes=2, episode_length=15, update="step", buffer_size=50, batch_size=4,
                   learning_starts=5, learning_rate=1e-5, exploration_noise=0.2, exploration_noise_final=0.0,
                   exploration_fraction=1.0,
                   final_eval=False, runs_dir=str(tmp_path), progress_bar=False)
    out = ql.main(args)
    assert out["failures"] == 0 and out["skipped_updates"] == 0
    theta0 = envs.make_mpc("linear_system", N=N_SHORT).theta
    assert not np.allclose(list(out["theta"].values()), theta0)
    acc = EventAccumulator(glob.glob(os.path.join(out["run_dir"], "events.out.tfevents.*"))[0])
    acc.Reload()
    np.testing.assert_allclose([e.value for e in acc.Scalars("charts/exploration_noise")], [0.2, 0.1])
    # 25 updates from step 5 on, each re-solving 4 replayed Q- and V-problems: solve time
    # dominates everything else in a step
    assert out["time_per_step"]["q_solve"] > 2 * out["time_per_step"]["gradient"]
    _, episode = read_csv(os.path.join(out["run_dir"], "episodes", "episode_0.csv"))
    assert episode.shape == (15, 5)


def test_linear_schedule():
    assert [ql.linear_schedule(0.2, 0.0, 4, t) for t in range(6)] == pytest.approx([0.2, 0.15, 0.1, 0.05, 0.0, 0.0])
    assert ql.linear_schedule(0.1, 0.1, 30, 7) == pytest.approx(0.1)
    assert ql.linear_schedule(0.3, 0.0, 0, 0) == 0.0
