"""The README's ```python blocks run verbatim from the repository root, and the defaults it quotes
are the scripts' defaults (--help)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

import mpc_ddpg
import mpc_q_learning
import mpc_td3

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"^```python\n(.*?)^```", README, re.S | re.M)


def test_readme_has_python_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_python_block_runs_from_the_repository_root(index):
    proc = subprocess.run([sys.executable, "-c", BLOCKS[index]], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"README block {index}:\n{BLOCKS[index]}\nstderr:\n{proc.stderr[-3000:]}"


def test_readme_quotes_the_scripts_defaults():
    text = " ".join(README.split())
    import envs

    rows = re.findall(r"^\| (\w+) \| (\d+) \| (\w+) \| (\d+) \| ([\d.]+) \| ([\w ]+) \| ([\de.-]+) \| (yes|no) \| ([\w –]+) \|$",
                      README, re.M)
    assert sorted(row[0] for row in rows) == sorted(envs.TASKS), "the README's table of the tasks' RL defaults"
    for task, horizon, solver, steps, gamma, learn, theta_lr, decay, positive in rows:
        defaults = envs.rl_defaults(task)
        assert (defaults.horizon, defaults.total_timesteps, defaults.gamma, defaults.theta_lr, defaults.theta_lr_decay) == \
            (int(horizon), int(steps), float(gamma), float(theta_lr), decay == "yes")
        assert defaults.learn == tuple(learn.split())
        mpc = envs.make_mpc(task, N=int(horizon))  # the solver "auto" picks at the scripts' horizon
        assert mpc.solver.lower() == (defaults.solver or mpc.solver).lower() == solver.lower()
        assert sorted(defaults.positive or ("–",)) == sorted(positive.split()), task
    for script in (mpc_td3, mpc_ddpg):
        assert script.Args().batch_size == 32 and "(batch 32, τ, noise, ...)" in text
    m = re.search(r"`learning_starts` = (\d+) on.*?`policy_frequency` = (\d+).*?`actor_starts` = (\d+)", text)
    for script in (mpc_td3, mpc_ddpg):
        args = script.Args()
        assert (args.learning_starts, args.policy_frequency, args.actor_starts) == tuple(map(int, m.groups()))
        assert f"(τ = {args.tau:g})" in text
        assert f"on {args.eval_episodes} fixed deterministic episodes (`--eval-episodes`)" in text
        assert f"every {args.eval_frequency} steps (`--eval-frequency`)" in text
    m = re.search(r"The defaults are the paper's stated settings: N = (\d+), γ = ([\d.]+), α = ([\de.-]+)", text)
    args = mpc_q_learning.Args()
    q = envs.rl_defaults("linear_system").q_learning
    assert q.horizon == int(m.group(1))
    assert args.gamma == float(m.group(2)) and q.learning_rate == float(m.group(3))
    assert f"{args.total_episodes} episodes × {q.episode_length} steps" in text
