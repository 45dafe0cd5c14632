"""The README's ```python blocks run verbatim from the repository root, the defaults it quotes are
the scripts' defaults (--help), its results table is the committed CSV's, and every relative link of
the README and the docs resolves."""

import csv
import re
import statistics
import unicodedata
import subprocess
import sys
from pathlib import Path

import pytest

import mpc_ddpg
import mpc_q_learning
import mpc_td3

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
DOCS = ["README.md", "envs/README.md", "benchmarks/README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md"))]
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

    rows = re.findall(r"^\| (\w+) \| (\d+) \| (\w+) \| (\d+) \| ([\d.]+) \| ([\w ]+) \| ([\de.-]+) \| (yes|no) \| ([\w-]+) \| (\d+) \| ([\w –]+) \|$",
                      README, re.M)
    assert sorted(row[0] for row in rows) == sorted(envs.TASKS), "the README's table of the tasks' RL defaults"
    for task, horizon, solver, steps, gamma, learn, theta_lr, decay, optimizer, guard, positive in rows:
        defaults = envs.rl_defaults(task)
        assert (defaults.horizon, defaults.total_timesteps, defaults.gamma, defaults.theta_lr, defaults.theta_lr_decay,
                defaults.theta_optimizer, defaults.validation_episodes) == \
            (int(horizon), int(steps), float(gamma), float(theta_lr), decay == "yes", optimizer, int(guard))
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


# ---------------------------------------------------------------- the results table

GRID_CSV = ROOT / "benchmarks/results/learning_curves_defaults/learning_curves.csv"
# the MPC-SAC grid ran at the task defaults of commit 60e201c (before the longer budgets), next to MPC-TD3's rows of then
SAC_GRID_CSV = ROOT / "benchmarks/results/learning_curves_60e201c/learning_curves.csv"
RESULT_ROW = re.compile(r"^\| (linear_system|hvac|cartpole|chain_mass|cstr)\b[^|]* \| (.*?) \| (.*?) \| (.*?) \| (.*?) \|$", re.M)
NUMBER = r"[−-]\d+(?:\.\d+)?"


def table_blocks(text: str) -> list[str]:
    """The markdown tables of a page, each as its consecutive '|' lines."""
    return [m.group() for m in re.finditer(r"(?:^\|.*\|\n)+", text, re.M)]


def results_rows(text: str, header: str = "| task | untrained | MPC-TD3 final |") -> dict[str, tuple[str, str, str, str]]:
    """The task rows of the page's table whose first line starts with header (default: the results table)."""
    for block in table_blocks(text):
        if block.startswith(header):
            return {m.group(1): m.groups()[1:] for m in RESULT_ROW.finditer(block)}
    return {}


def num(text: str) -> float:
    return float(text.replace("−", "-"))


def close(quoted: str, value: float) -> bool:
    """quoted (as printed) equals value to its printed digits, within one unit of its last digit."""
    decimals = len(quoted.split(".")[1]) if "." in quoted else 0
    return abs(num(quoted) - value) <= 1.0001 * 10.0**-decimals


def grid(path: Path = GRID_CSV) -> tuple[dict, dict]:
    """From a committed grid: the untrained MPC's return per task and the final returns per (task, method) by seed."""
    last, untrained = {}, {}
    for row in csv.DictReader(path.open()):
        key = (row["task"], row["method"], int(row["seed"]))
        if row["step"] == "0":
            untrained[row["task"]] = float(row["eval_return"])
        if key not in last or int(row["step"]) > last[key][0]:
            last[key] = (int(row["step"]), float(row["eval_return"]))
    finals: dict = {}
    for (task, method, seed), (_, value) in sorted(last.items()):
        finals.setdefault((task, method), []).append(value)
    return untrained, finals


def check_final(cell: str, values: list[float], where: str, single: str = "every seed"):
    """A cell is 'mean ± std', a list of per-seed values, or one value: the one every seed rounds to, or
    (single="mean") the mean."""
    numbers = re.findall(NUMBER, cell.split("(")[0])
    if "±" in cell:
        mean, std = re.search(rf"({NUMBER}) ± (\d+(?:\.\d+)?)", cell).groups()
        assert close(mean, statistics.mean(values)), (where, cell, statistics.mean(values))
        # the grid's tables give the population std; chain_mass's MPC-DDPG cell the sample std
        assert close(std, statistics.pstdev(values)) or close(std, statistics.stdev(values)), (where, cell)
    elif len(numbers) > 1:
        assert len(numbers) == len(values) and all(close(q, v) for q, v in zip(numbers, values)), (where, cell, values)
    elif single == "mean":
        assert close(numbers[0], statistics.mean(values)), (where, cell, values)
    else:
        assert all(close(numbers[0], v) for v in values), (where, cell, values)


@pytest.mark.parametrize("page", ["README.md", "docs/results.md"])
def test_results_table_is_the_committed_grid(page):
    rows = results_rows((ROOT / page).read_text())
    assert sorted(rows) == sorted(["linear_system", "hvac", "cartpole", "chain_mass", "cstr"]), page
    untrained, finals = grid()
    for task, (cell_untrained, cell_td3, cell_ddpg, _) in rows.items():
        assert close(re.match(NUMBER, cell_untrained).group(), untrained[task]), (page, task, cell_untrained)
        check_final(cell_td3, finals[(task, "MPC-TD3")], f"{page} {task} MPC-TD3")
        if cell_ddpg.strip() != "–":
            check_final(cell_ddpg, finals[(task, "MPC-DDPG")], f"{page} {task} MPC-DDPG")
        else:
            assert (task, "MPC-DDPG") not in finals
    assert results_rows(README) == rows, "the README's results table and docs/results.md's differ"


def test_sac_table_is_the_committed_grid():
    """The README's MPC-SAC table: untrained, MPC-TD3 and MPC-SAC finals (mean ± std) from the grid's CSV."""
    rows = results_rows(README, "| final θ, seeds 1–5 | untrained | MPC-TD3 | MPC-SAC |")
    assert sorted(rows) == sorted(["linear_system", "hvac", "cartpole", "chain_mass", "cstr"])
    untrained, finals = grid(SAC_GRID_CSV)
    for task, (cell_untrained, cell_td3, cell_sac, cell_beats) in rows.items():
        assert close(re.match(NUMBER, cell_untrained).group(), untrained[task]), (task, cell_untrained)
        check_final(cell_td3, finals[(task, "MPC-TD3")], f"SAC table {task} MPC-TD3")
        check_final(cell_sac, finals[(task, "MPC-SAC")], f"SAC table {task} MPC-SAC")
        beats = sum(v > untrained[task] for v in finals[(task, "MPC-SAC")])
        assert cell_beats == f"{beats}/{len(finals[(task, 'MPC-SAC')])}", (task, cell_beats)


def test_results_table_check_catches_a_wrong_number():
    wrong = README.replace("−17.50 ± 0.00", "−17.70 ± 0.00")
    untrained, finals = grid()
    with pytest.raises(AssertionError):
        check_final(results_rows(wrong)["cartpole"][1], finals[("cartpole", "MPC-TD3")], "cartpole")


# ---------------------------------------------------------------- the docs' links and lists


def anchor(heading: str) -> str:
    """GitHub's anchor of a markdown heading."""
    text = re.sub(r"[`*_]", lambda m: "_" if m.group() == "_" else "", heading.strip().lower())
    text = "".join(c for c in text if c in " -_" or unicodedata.category(c)[0] in "LN")
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.S | re.M)
    return {anchor(h) for h in re.findall(r"^#+ (.*)$", text, re.M)}


@pytest.mark.parametrize("page", DOCS)
def test_relative_links_resolve(page):
    path = ROOT / page
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.S | re.M)
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links or page not in ("README.md", "docs/results.md"), page
    for link in links:
        if re.match(r"[a-z]+://", link):
            continue
        target, _, fragment = link.partition("#")
        resolved = (path.parent / target).resolve() if target else path
        assert resolved.exists(), f"{page}: {link}"
        if fragment and resolved.suffix == ".md":
            assert fragment in anchors(resolved), f"{page}: {link} (no such heading)"


def test_benchmarks_readme_lists_every_benchmark_and_its_outputs_exist():
    text = (ROOT / "benchmarks/README.md").read_text()
    for script in sorted((ROOT / "benchmarks").glob("*.py")):
        if script.name != "__init__.py":
            assert f"`{script.name}`" in text, script.name
    for name in set(re.findall(r"`([\w.]+\.(?:csv|png))`", text)) - {"critic_refit_check.csv", "policy_gradient_check_<task>.csv"}:
        assert (ROOT / "benchmarks/results" / name).exists() or list((ROOT / "benchmarks/results").glob(f"*/{name}")), name


def test_envs_readme_table_names_every_task():
    import envs

    text = (ROOT / "envs/README.md").read_text()
    assert sorted(re.findall(r"^\| `(\w+)` \|", text, re.M)) == sorted(envs.TASKS)
    for task in envs.TASKS:
        assert re.search(rf"^### {task}: ", text, re.M), task
