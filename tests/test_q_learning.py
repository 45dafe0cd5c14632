"""Tests of mpc_q_learning.py: a short real training run, its outputs, the TD update, the
linear_system violation costs, and (slow) the paper's case study with the paper's settings."""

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
from mpc_core import Q_FROM_V  # noqa: E402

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
    run_dir = out.run_dir
    names = list(out.theta)
    assert names == envs.make_mpc("linear_system", N=N_SHORT).theta_names

    header, training = read_csv(os.path.join(run_dir, "training.csv"))
    assert header == ["episode", *names, "cost", "violations"]
    assert training.shape == (4, len(header))  # 3 training episodes + the final evaluation
    np.testing.assert_array_equal(training[:, 0], [0, 1, 2, 3])
    # Row 0 holds the initial θ (the paper's initial model), later rows the learned one.
    theta0 = training[0, 1:-2]
    np.testing.assert_allclose(theta0, envs.make_mpc("linear_system", N=N_SHORT).theta)
    assert not np.allclose(training[-1, 1:-2], theta0)
    np.testing.assert_allclose(training[-1, 1:-2], list(out.theta.values()))
    np.testing.assert_allclose(training[:, -2], out.episode_costs)
    np.testing.assert_array_equal(training[:, -1], out.episode_violations)

    for i in range(4):
        header_i, episode = read_csv(os.path.join(run_dir, "episodes", f"episode_{i}.csv"))
        assert header_i == ["k", "x_0", "x_1", "u", "cost"]
        assert episode.shape == (20, 5)
        np.testing.assert_array_equal(episode[:, 0], np.arange(20))
        np.testing.assert_allclose(episode[0, 1:3], [0.5, 0.5])  # the env's s0
        assert np.all(np.abs(episode[:, 3]) <= 1.0 + 1e-9)
        # the cost column is the env's cost of the step, by default L(s+, a) with the indicator
        # violation cost (the authors' code), recomputed here from the next row's s and this row's a
        costs = [envs.linear_system.stage_cost(nxt[1:3], row[3:4], "indicator")[0] for row, nxt in zip(episode, episode[1:])]
        np.testing.assert_allclose(episode[:-1, 4], costs, rtol=1e-12)
        assert episode[:, 4].sum() == pytest.approx(training[i, -2])
    for png in out.figures:
        assert os.path.getsize(png) > 10_000


def test_short_run_lists_what_it_wrote(short_run):
    _, out = short_run
    assert {"training CSV", "model", "figure 1", "figure 2"} <= set(out.outputs)
    assert all(os.path.exists(path) for path in out.outputs.values()), out.outputs
    episode_csvs = sorted(os.listdir(out.outputs["episode CSVs, episode_0.csv ... episode_3.csv"]))
    assert episode_csvs == [*[f"episode_{i}.csv" for i in range(4)], "initial_evaluation.csv"]
    # the figure's "before": the initial θ on the final evaluation's episode (same initial state, no noise)
    header, initial = read_csv(os.path.join(out.run_dir, "episodes", "initial_evaluation.csv"))
    _, final = read_csv(os.path.join(out.run_dir, "episodes", "episode_3.csv"))
    assert initial.shape == final.shape and np.array_equal(initial[0, 1:3], final[0, 1:3])
    assert not np.allclose(initial[:, -1], final[:, -1])  # another θ, another episode cost


def test_short_run_writes_tensorboard_scalars(short_run):
    _, out = short_run
    events = glob.glob(os.path.join(out.run_dir, "events.out.tfevents.*"))
    assert len(events) == 1
    acc = EventAccumulator(events[0])
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    expected = {"losses/td_error", "charts/episodic_cost", "charts/episodic_return", "charts/constraint_violations",
                "charts/SPS", "mpc/solve_time", "mpc/iterations", "mpc/failures", "mpc/degenerate_gradients",
                "mpc/sensitivity_time",
                *[f"theta/{n}" for n in out.theta]}
    assert expected <= tags, expected - tags
    costs = [e.value for e in acc.Scalars("charts/episodic_cost")]
    np.testing.assert_allclose(costs, out.episode_costs[:3], rtol=1e-6)
    assert [e.step for e in acc.Scalars("charts/episodic_cost")] == [20, 40, 60]
    # the paper's settings: constant α = 1e-4, no exploration
    np.testing.assert_allclose([e.value for e in acc.Scalars("charts/learning_rate")], [1e-4] * 3, rtol=1e-6)
    np.testing.assert_allclose([e.value for e in acc.Scalars("charts/exploration_noise")], [0.0] * 3)
    degenerate = [e.value for e in acc.Scalars("mpc/degenerate_gradients")]  # the MPC's cumulative counter
    assert len(degenerate) == 4 and degenerate == sorted(degenerate) and degenerate[-1] == out.degenerate_gradients
    assert len(acc.Scalars("losses/update_norm")) == 3
    b0 = acc.Scalars("theta/b_0")[-1].value
    assert b0 == pytest.approx(out.theta["b_0"], rel=1e-6, abs=1e-9)
    assert all(e.value > 0 for e in acc.Scalars("mpc/iterations"))
    assert "hyperparameters/text_summary" in acc.Tags()["tensors"]


def test_saved_model_loads_for_evaluation(short_run, tmp_path):
    args, out = short_run
    model = os.path.join(out.run_dir, f"{args.exp_name}.cleanrl_model")
    evaluation = ql.main(ql.Args(horizon=N_SHORT, total_episodes=0, episode_length=20, eval_model=model,
                                 runs_dir=str(tmp_path), progress_bar=False))
    assert evaluation.theta == out.theta  # no learning during the evaluation
    assert evaluation.episode_costs[0] == pytest.approx(out.episode_costs[-1], rel=1e-6)


def test_same_seed_twice_gives_the_same_run(short_run, tmp_path):
    args, out = short_run
    again = ql.main(ql.Args(**{**vars(args), "runs_dir": str(tmp_path), "plot": False, "save_model": False}))
    assert again.theta == out.theta
    assert again.episode_costs == out.episode_costs and again.episode_violations == out.episode_violations


def collect_transitions(mpc, n_steps, seed=0):
    """Transitions of the greedy MPC policy on the true system, θ fixed."""
    env = envs.make_env("linear_system")
    obs, _ = env.reset(seed=seed)
    timer = ql.Timer(task="linear_system")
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


def test_defaults_are_the_papers_settings():
    defaults = ql.Args()
    task = envs.rl_defaults("linear_system").q_learning
    assert (defaults.env, defaults.total_episodes, defaults.gamma) == ("linear_system", 30, 0.9)
    assert (task.horizon, task.learning_rate, task.episode_length) == (40, 1e-4, 100)
    assert defaults.horizon is None and defaults.learning_rate is None and defaults.episode_length is None
    assert defaults.exploration_noise == 0.0 and not defaults.anneal_lr and defaults.max_grad_norm == 0.0
    assert defaults.update == "episode" and defaults.buffer_size == 0  # one mean TD update per episode
    # the authors' code's cost (see envs/linear_system.py), unless --env-kwargs says otherwise
    assert task.env_options == {"violation_cost": "indicator", "cost_at_successor": True} and defaults.env_kwargs == ()
    # the annealed, clipped variant with exploration stays reachable by flags
    args = tyro.cli(ql.Args, args=["--env-kwargs", "violation_cost=penalty", "cost_at_successor=False", "--learning-rate",
                                   "2e-2", "--anneal-lr", "--max-grad-norm", "1", "--exploration-noise", "0.3"])
    assert (args.env_kwargs, args.learning_rate, args.anneal_lr, args.max_grad_norm, args.exploration_noise) == \
        (("violation_cost=penalty", "cost_at_successor=False"), 2e-2, True, 1.0, 0.3)
    env_kwargs, _ = envs.parse_options("linear_system", args.env_kwargs)
    assert env_kwargs == {"violation_cost": "penalty", "cost_at_successor": False}
    assert args.exploration_noise_final == 0.0 and args.exploration_fraction * args.total_episodes == 20


def test_linear_system_violation_costs():
    from envs import linear_system as ls
    a = np.array([0.2])
    for s, lower, upper in (([0.5, 0.5], 0.0, 0.0), ([-0.01, 0.5], 0.01, 0.0), ([-0.01, -1.5], 0.51, 0.0),
                            ([1.2, -1.5], 0.5, 0.2), ([-0.3, 1.1], 0.3, 0.1)):
        s = np.array(s)
        base = 0.5 * (s @ s + a @ a)
        penalty, violation = ls.stage_cost(s, a, "penalty")
        indicator, violation_i = ls.stage_cost(s, a, "indicator")
        assert violation == violation_i == pytest.approx(lower + upper)
        assert penalty == pytest.approx(base + 0.5 * 100 * (lower + upper))  # ½ wᵀ violation, w = 100
        assert indicator == pytest.approx(base + 100 * (lower > 0) + 100 * (upper > 0))  # 100 per violated side
    assert ls.stage_cost(np.array([-1e-9, 0.0]), a, "indicator")[0] == pytest.approx(100.02)  # any violation costs 100
    assert ls.stage_cost(np.array([0.5, 0.5]), a) == ls.stage_cost(np.array([0.5, 0.5]), a, "penalty")  # the default

    for violation_cost in ("penalty", "indicator"):
        for at_successor in (False, True):  # L(s, a) (the paper's MDP) or L(s+, a) (the authors' code)
            env = envs.make_env("linear_system", violation_cost=violation_cost, cost_at_successor=at_successor)
            obs, _ = env.reset(seed=0)
            violations = []
            for _ in range(8):  # full braking drives s_0 below 0 after 5 steps, and s_1 below -1
                next_obs, reward, _, _, info = env.step(np.array([-1.0]))
                charged = next_obs if at_successor else obs
                cost, violation = ls.stage_cost(charged, np.array([-1.0]), violation_cost)
                assert reward == -info["stage_cost"] == -cost and info["constraint_violation"] == violation
                violations.append(violation > 0)
                obs = next_obs
            # the first violated state s_5 is charged at step 4 (s+) or at step 5 (s)
            assert violations.index(True) == (4 if at_successor else 5)
    with pytest.raises(ValueError, match="violation_cost"):
        envs.make_env("linear_system", violation_cost="quadratic")


def test_failed_solves_skip_the_update():
    mpc = envs.make_mpc("linear_system", N=N_SHORT)
    batch, timer = collect_transitions(mpc, 3)
    starved = envs.make_mpc("linear_system", N=N_SHORT, max_iter=1, solver="ipopt")  # an SQP solves the QP in 1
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
    assert out.failures == 0 and out.skipped_updates == 0
    theta0 = envs.make_mpc("linear_system", N=N_SHORT).theta
    assert not np.allclose(list(out.theta.values()), theta0)
    acc = EventAccumulator(glob.glob(os.path.join(out.run_dir, "events.out.tfevents.*"))[0])
    acc.Reload()
    np.testing.assert_allclose([e.value for e in acc.Scalars("charts/exploration_noise")], [0.2, 0.1])
    # 25 updates from step 5 on, each re-solving 4 replayed Q- and V-problems: solve time
    # dominates the gradients (measured with sqp_hpipm: Q 2.6, V 2.6, ∇θQ 0.27 ms per step; a
    # loaded machine has made a gradient pass take 3.7 ms, hence the margin)
    tps = out.time_per_step
    assert tps["q_solve"] + tps["v_solve"] > tps["gradient"]
    _, episode = read_csv(os.path.join(out.run_dir, "episodes", "episode_0.csv"))
    assert episode.shape == (15, 5)


def test_linear_schedule():
    assert [ql.linear_schedule(0.2, 0.0, 4, t) for t in range(6)] == pytest.approx([0.2, 0.15, 0.1, 0.05, 0.0, 0.0])
    assert ql.linear_schedule(0.1, 0.1, 30, 7) == pytest.approx(0.1)
    assert ql.linear_schedule(0.3, 0.0, 0, 0) == 0.0


def test_paper_settings_remove_the_violations_quickly(tmp_path):
    """The defaults (the paper's settings: α = 1e-4, no exploration, one mean TD update per
    episode; the authors' env cost) on a short horizon, seed 1: the violations of the first two
    episodes are gone after two updates (measured: 39, 45, 0, 0, then 0 in the evaluation), and
    b_0 backs off beyond the mean disturbance -0.05 (measured: -0.073)."""
    out = ql.main(ql.Args(horizon=N_SHORT, total_episodes=4, runs_dir=str(tmp_path), progress_bar=False))
    violations, costs = out.episode_violations, out.episode_costs  # 4 training episodes + evaluation
    assert violations[0] >= 20  # the initial model drives s_0 below its bound
    assert max(violations[-3:]) < violations[0] / 10, violations
    assert costs[-1] < 0.01 * costs[0], costs  # the indicator cost dominates the first episode
    assert -0.12 < out.theta["b_0"] < -0.05, out.theta
    assert out.failures == 0


@pytest.mark.slow
def test_paper_case_study_with_the_papers_settings(tmp_path):
    """`python mpc_q_learning.py` (N = 40, 30 × 100 steps, the paper's settings), seed 1: the
    violations are gone within 20 episodes (measured: 45, 48, then 0), b_0 settles beyond the
    mean disturbance -0.05 (measured: -0.092), f stays of order 1e-3, and the episode cost falls
    by more than two orders of magnitude (4509 → 7.7)."""
    out = ql.main(ql.Args(runs_dir=str(tmp_path), progress_bar=False, plot=True))
    violations, costs = out.episode_violations, out.episode_costs
    assert len(violations) == 31 and violations[0] >= 20
    assert sum(violations[20:]) == 0 and sum(violations[5:]) <= 2, violations
    assert max(costs[20:]) < 0.01 * costs[0], costs
    _, training = read_csv(os.path.join(out.run_dir, "training.csv"))
    names = list(out.theta)
    b0 = training[:, 1 + names.index("b_0")]
    assert -0.12 < b0[-1] < -0.05 and np.ptp(b0[-10:]) < 0.005, b0  # settled, beyond the mean disturbance
    assert max(abs(out.theta[f"f_{i}"]) for i in range(3)) < 0.01
    assert out.failures == 0 and len(out.figures) == 2


def test_solver_is_the_tasks_q_learning_default():
    """--solver None takes RL_DEFAULTS.q_learning.solver (linear_system: sqp_hpipm, its MPC being a
    QP), else ipopt; an explicit --solver wins; the run records the solver it used."""
    assert ql.Args().solver is None
    assert envs.rl_defaults("linear_system").q_learning.solver == "sqp_hpipm"
    for task in ql.TaskName.__args__:
        assert envs.rl_defaults(task).q_learning.solver in (None, "ipopt", "fatrop", "sqp_hpipm")
    assert tyro.cli(ql.Args, args=["--solver", "sqp_hpipm"]).solver == "sqp_hpipm"


def test_short_run_uses_the_tasks_solver_and_takes_q_from_v(short_run):
    """Without exploration the action is the V-solution's u0: every Q(s, a) comes from the V-solution
    at s (q_from_v), no Q-solve."""
    args, out = short_run
    assert out.solver == "sqp_hpipm"
    assert out.q_reused == out.n_steps


@pytest.mark.parametrize("solver", ["sqp_hpipm", "ipopt"])
def test_q_solve_at_the_v_solutions_u0_is_the_v_solution(solver):
    """MPC.solve(s, action=u0*(s), warm_start=V-solution) returns the V-solution as the Q-solution
    without a solver call; it equals a cold Q-solve: value, ∇θQ, the multipliers (the bound multiplier
    of u0 becomes that of u0 = a), also with u0 at its bound; it is a valid warm start."""
    mpc = envs.make_mpc("linear_system", N=N_SHORT, solver=solver)
    tol = 1e-7 if solver == "ipopt" else 1e-8
    for s in ([0.5, 0.5], [0.02, 0.9], [-0.05, 0.3], [0.9, -0.8]):  # u0 = -1 (at its bound) at [0.02, 0.9]
        s = np.array(s)
        sol_v = mpc.solve(s)
        sol_q = mpc.solve(s, action=sol_v.u0, warm_start=sol_v)
        cold = mpc.solve(s, action=sol_v.u0)
        assert sol_q.kind == "Q" and sol_q.success and sol_q.iterations == 0 and sol_q.status == Q_FROM_V
        assert cold.status != Q_FROM_V
        assert sol_q.value == pytest.approx(cold.value, abs=tol)
        np.testing.assert_allclose(mpc.value_gradient(sol_q), mpc.value_gradient(cold), atol=10 * tol)
        np.testing.assert_allclose(sol_q.lam_g, cold.lam_g, atol=10 * tol)
        np.testing.assert_allclose(sol_q.g, cold.g, atol=10 * tol)
        np.testing.assert_allclose(sol_q.P, cold.P)
        warm = mpc.solve(s, action=sol_v.u0 + 1e-3, warm_start=sol_q)
        assert warm.success and warm.status != Q_FROM_V
    sol_v = mpc.solve(np.array([0.02, 0.9]))
    assert sol_v.u0 == pytest.approx(-1.0)
    zeta = mpc.solve(sol_v.P[:2], action=sol_v.u0, warm_start=sol_v).lam_g[mpc.transcription("Q").idx_a]
    assert zeta == pytest.approx(sol_v.lam_x[mpc.transcription("V").idx_u[0]]) and abs(zeta[0]) > 0.01


def test_q_from_v_needs_the_same_point():
    mpc = envs.make_mpc("linear_system", N=N_SHORT, solver="sqp_hpipm")
    s = np.array([0.5, 0.5])
    sol_v = mpc.solve(s)
    assert mpc.solve(s, action=sol_v.u0 + 0.1, warm_start=sol_v).status != Q_FROM_V  # another action
    assert mpc.solve(s + 1e-6, action=sol_v.u0, warm_start=sol_v).status != Q_FROM_V  # another state
    failed = envs.make_mpc("linear_system", N=N_SHORT, max_iter=1, solver="ipopt").solve(s)
    assert not failed.success and mpc.solve(s, action=failed.u0, warm_start=failed).status != Q_FROM_V
    sol_q = mpc.solve(s, action=sol_v.u0, warm_start=sol_v)
    assert mpc.solve(s, action=sol_v.u0, warm_start=sol_q).status != Q_FROM_V  # a Q-solution is not a V-solution
    mpc.theta = mpc.theta + 1e-3  # θ updated since the V-solve
    assert mpc.solve(s, action=sol_v.u0, warm_start=sol_v).status != Q_FROM_V
