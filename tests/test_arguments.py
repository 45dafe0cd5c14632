"""Bad arguments exit non-zero with one line naming the argument and its allowed range, before
anything (run folder, solvers, writer) is created; choices are checked by tyro; a too short budget
warns; --help names no task, and the defaults come from the task (envs.rl_defaults)."""

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import pytest
import tyro

import envs
import mpc_ddpg
import mpc_q_learning
import mpc_sac
import mpc_td3
import rl_common

ROOT = Path(__file__).resolve().parents[1]

TD3_DDPG_BAD = [
    (["--batch-size", "0"], "--batch-size must be ≥ 1, got 0"),
    (["--total-timesteps", "-5"], "--total-timesteps must be ≥ 0, got -5"),
    (["--learning-rate", "-0.001"], "--learning-rate must be > 0"),
    (["--theta-lr", "-1"], "--theta-lr must be > 0"),
    (["--horizon", "0"], "--horizon must be ≥ 1"),
    (["--gamma", "1.5"], "--gamma must be in [0, 1]"),
    (["--tau", "0"], "--tau must be in (0, 1]"),
    (["--buffer-size", "0"], "--buffer-size must be ≥ 1"),
    (["--policy-frequency", "0"], "--policy-frequency must be ≥ 1"),
    (["--validation-episodes", "-1"], "--validation-episodes must be ≥ 0, got -1"),
    (["--validation-seed", "-1"], "--validation-seed must be ≥ 0"),
    (["--eval-frequency", "0"], "--eval-frequency must be ≥ 1"),
    (["--eval-episodes", "0"], "--eval-episodes must be ≥ 1"),
    (["--learning-starts", "-1"], "--learning-starts must be ≥ 0"),
    (["--exploration-noise", "-0.1"], "--exploration-noise must be ≥ 0"),
    (["--num-envs", "0"], "--num-envs must be ≥ 1, got 0"),
    (["--theta-bounds", "l=0.06,0.02"], "--theta-bounds 'l=0.06,0.02' must read name=lo,hi with lo ≤ hi"),
]
Q_LEARNING_BAD = [
    (["--horizon", "0"], "--horizon must be ≥ 1, got 0"),
    (["--learning-rate", "-1e-4"], "--learning-rate must be > 0"),
    (["--total-episodes", "-1"], "--total-episodes must be ≥ 0"),
    (["--episode-length", "0"], "--episode-length must be ≥ 1"),
    (["--gamma", "0"], "--gamma must be in (0, 1]"),
    (["--batch-size", "0"], "--batch-size must be ≥ 1"),
    (["--buffer-size", "-1"], "--buffer-size must be ≥ 0"),
    (["--max-grad-norm", "-1"], "--max-grad-norm must be ≥ 0"),
    (["--exploration-fraction", "2"], "--exploration-fraction must be in [0, 1]"),
]
NAMES_BAD = [  # names that only the MPC knows: checked when it is built, still before the run folder
    (["--env", "linear_system", "--learn", "foo"], "error: --learn: unknown learnable parameters ['foo']"),
]
TD3_DDPG_BAD += NAMES_BAD + [
    (["--env", "linear_system", "--theta-bounds", "nonsense=0,1"], "--theta-bounds 'nonsense=0,1': no θ entry or group"),
]
# task options: checked against the task's env and make_mpc before anything is created
OPTIONS_BAD = [
    (["--env", "chain_mass", "--env-kwargs", "n_mass=2"], "error: --env-kwargs: n_mass must be an integer >= 3, got 2"),
    (["--env", "chain_mass", "--env-kwargs", "masses=4"], "--env-kwargs 'masses=4': chain_mass has no option 'masses'"),
    (["--env-kwargs", "n_mass"], "--env-kwargs 'n_mass' must read key=value"),
]
TD3_DDPG_BAD += OPTIONS_BAD
Q_LEARNING_BAD += NAMES_BAD + OPTIONS_BAD
# mpc_sac.py shares the checks (rl_common.validate_args); it has --policy-lr/--q-lr, no exploration noise, no θ guard
SAC_BAD = [(argv, msg) for argv, msg in TD3_DDPG_BAD if argv[0] not in ("--learning-rate", "--exploration-noise", "--validation-episodes", "--validation-seed")]
CASES = ([(mpc_td3, argv, msg) for argv, msg in TD3_DDPG_BAD + [(["--target-policy-noise", "-1"], "--target-policy-noise")]]
         + [(mpc_ddpg, argv, msg) for argv, msg in TD3_DDPG_BAD]
         + [(mpc_sac, argv, msg) for argv, msg in SAC_BAD]
         + [(mpc_q_learning, argv, msg) for argv, msg in Q_LEARNING_BAD])


def run_entry_point(script, argv):
    """What `python script.py argv` does: tyro.cli, then main."""
    return script.main(tyro.cli(script.Args, args=argv))


@pytest.mark.parametrize("script,argv,message", CASES, ids=[f"{s.SCRIPT}:{' '.join(a)}" for s, a, _ in CASES])
def test_bad_argument_exits_with_one_line_and_creates_nothing(script, argv, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as excinfo:
        run_entry_point(script, argv)
    assert excinfo.value.code not in (0, None)
    text = str(excinfo.value)
    assert "\n" not in text and text.startswith("error: ") and message in text, text
    assert list(tmp_path.iterdir()) == []  # no runs/ folder


CHOICES = [(script, flag, value) for script in (mpc_td3, mpc_ddpg, mpc_q_learning)
           for flag, value in (("--solver", "foo"), ("--env", "Pendulum-v1"))]


@pytest.mark.parametrize("script,flag,value", CHOICES, ids=[f"{s.SCRIPT}:{f}={v}" for s, f, v in CHOICES])
def test_choices_are_checked_before_anything_is_created(script, flag, value, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as excinfo:
        run_entry_point(script, [flag, value])
    assert excinfo.value.code not in (0, None)
    err = capsys.readouterr().err
    assert f"invalid choice '{value}' for argument '{flag}'" in " ".join(re.sub(r"[│╭╮╰╯─]", " ", err).split()), err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg, mpc_q_learning], ids=lambda s: s.SCRIPT)
def test_command_line_prints_one_line_and_exits_non_zero(script, tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / f"{script.SCRIPT}.py"), "--batch-size", "0"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr == "error: --batch-size must be ≥ 1, got 0\n", proc.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg], ids=lambda s: s.SCRIPT)
def test_budget_too_short_for_the_actor_warns(script, capsys):
    script.validate(script.Args(env="linear_system", total_timesteps=1000))  # actor_starts 1500
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("warning: --total-timesteps 1000 ≤ --actor-starts 1500"), err
    script.validate(script.Args(env="linear_system", total_timesteps=1000, actor="mlp"))  # learning_starts 300
    assert capsys.readouterr().err == ""
    script.validate(script.Args(env="linear_system", total_timesteps=0))  # the untrained MPC's evaluation
    script.validate(script.Args(env="linear_system"))
    assert capsys.readouterr().err == ""


def help_text(script) -> str:
    with pytest.raises(SystemExit) as excinfo:
        tyro.cli(script.Args, args=["--help"])
    assert excinfo.value.code == 0
    return excinfo


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg, mpc_q_learning], ids=lambda s: s.SCRIPT)
def test_help_offers_every_task_and_the_code_names_none(script, capsys):
    help_text(script)
    out = " ".join(re.sub(r"[│╭╮╰╯─]", " ", capsys.readouterr().out).split())
    # --env's choices: every registered task (mpc_q_learning.py: those whose RL_DEFAULTS.q_learning offer it)
    offered = [t for t in envs.TASKS if script.__name__ != "mpc_q_learning" or envs.rl_defaults(t).q_learning is not None]
    assert "{" + ",".join(offered) + "}" in out, out
    code = re.sub(r'""".*?"""', "", Path(script.__file__).read_text(), flags=re.S)  # docstrings out
    lines = [line.split("#")[0] for line in code.splitlines()]  # comments out
    in_code = [line.strip() for line in lines if re.search("|".join(envs.TASKS), line)]
    # no task name in the code but --env's default: no per-task constant or branch
    assert len(in_code) == 1 and re.fullmatch(r'env: TaskName = "\w+"', in_code[0]), in_code


@pytest.mark.parametrize("task", list(envs.TASKS))
def test_td3_ddpg_defaults_are_the_tasks(task):
    defaults = envs.rl_defaults(task)
    for script in (mpc_td3, mpc_ddpg):
        args = script.with_task_defaults(script.Args(env=task))
        assert (args.horizon, args.learn, args.theta_lr, args.total_timesteps, args.solver, args.theta_bounds,
                args.gamma) == (defaults.horizon, defaults.learn, defaults.theta_lr, defaults.total_timesteps,
                                defaults.solver, defaults.theta_bounds, defaults.gamma)
        given = script.with_task_defaults(script.Args(env=task, horizon=3, learn=("x",), theta_lr=0.5))
        assert (given.horizon, given.learn, given.theta_lr) == (3, ("x",), 0.5)  # given options are kept


def test_task_defaults_need_every_option():
    """A script's Args without a field for a task default is an error naming it, not a skipped default."""
    kept = [(field.name, field.type, field.default) for field in dataclasses.fields(mpc_td3.Args)
            if field.name == "env" or field.name in rl_common.TASK_DEFAULT_OPTIONS and field.name != "validation_episodes"]
    NoValidation = dataclasses.make_dataclass("NoValidation", kept)
    assert len(kept) == len(rl_common.TASK_DEFAULT_OPTIONS)  # env and all but one of the options

    with pytest.raises(TypeError, match=r"NoValidation has no option for the task defaults \['validation_episodes'\]"):
        rl_common.with_task_defaults(NoValidation())
    for script in (mpc_td3, mpc_ddpg, mpc_sac):  # the scripts have them all
        assert rl_common.with_task_defaults(script.Args(env="hvac")).validation_episodes == envs.rl_defaults("hvac").validation_episodes
