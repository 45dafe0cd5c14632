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
    m = re.search(r"Defaults, the same in both scripts: batch (\d+), MPC horizon (\d+), (\d+) steps on chain_mass "
                  r"\(solver (\w+)\) and (\d+) on linear_system \((\w+)\)", text)
    assert m, "the README's TD3/DDPG defaults sentence"
    batch, horizon, steps_chain, solver_chain, steps_linear, solver_linear = m.groups()
    for script in (mpc_td3, mpc_ddpg):
        args = script.Args()
        assert (args.batch_size, args.horizon) == (int(batch), int(horizon))
        assert script.TOTAL_TIMESTEPS == {"chain_mass": int(steps_chain), "linear_system": int(steps_linear)}
    import envs

    assert envs.make_mpc("chain_mass", N=2).solver == solver_chain
    assert envs.make_mpc("linear_system", N=2).solver.lower() == solver_linear.lower()
    m = re.search(r"`learning_starts` = (\d+) on.*?`policy_frequency` = (\d+).*?`actor_starts` = (\d+)", text)
    for script in (mpc_td3, mpc_ddpg):
        args = script.Args()
        assert (args.learning_starts, args.policy_frequency, args.actor_starts) == tuple(map(int, m.groups()))
        assert f"(τ = {args.tau:g})" in text
        assert f"on {args.eval_episodes} fixed deterministic episodes (`--eval-episodes`)" in text
        assert f"every {args.eval_frequency} steps (`--eval-frequency`)" in text
    m = re.search(r"The defaults are the paper's stated settings: N = (\d+), γ = ([\d.]+), α = ([\de.-]+)", text)
    args = mpc_q_learning.Args()
    assert mpc_q_learning.ENV_DEFAULTS["linear_system"]["horizon"] == int(m.group(1))
    assert args.gamma == float(m.group(2)) and mpc_q_learning.ENV_DEFAULTS["linear_system"]["learning_rate"] == float(m.group(3))
    assert f"{args.total_episodes} episodes × {args.episode_length} steps" in text
