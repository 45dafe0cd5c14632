"""Saved models are read with torch.load(weights_only=True) and only when this script wrote them:
a pickle that would run code is rejected without running it, a model of another script, a file
without the script field and a missing path each exit with one line, no traceback."""

import os
import pickle
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import mpc_ddpg
import mpc_q_learning
import mpc_sac
import mpc_td3
import rl_common

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {"td3": mpc_td3, "ddpg": mpc_ddpg, "sac": mpc_sac, "q_learning": mpc_q_learning}


def load(script, path):
    """The script's entry point on the model file (--eval-model; Q-learning evaluates it with --total-episodes 0)."""
    if script is mpc_q_learning:
        return script.main(script.Args(eval_model=str(path), total_episodes=0, progress_bar=False))
    return script.main(script.Args(eval_model=str(path)))


def assert_exits_with_one_line(script, path, pattern, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as excinfo:
        load(script, path)
    message = str(excinfo.value)
    assert excinfo.value.code not in (0, None)
    assert "\n" not in message and re.search(pattern, message), message
    assert not (tmp_path / "runs").exists()


class Hostile:
    """Unpickling calls os.system, which would create the marker file."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.mark.parametrize("writer", ["pickle", "torch.save"])
@pytest.mark.parametrize("name", list(SCRIPTS))
def test_hostile_pickle_is_rejected_and_not_executed(name, writer, tmp_path, monkeypatch):
    marker = tmp_path / "pwned"
    path = tmp_path / "hostile.cleanrl_model"
    payload = {"script": SCRIPTS[name].SCRIPT, "args": {}, "theta": {}, "actor": Hostile(marker)}
    if writer == "pickle":
        path.write_bytes(pickle.dumps(payload))
    else:
        torch.save(payload, path)
    assert not marker.exists()
    assert_exits_with_one_line(SCRIPTS[name], path, r"not loaded.*tensors and plain values", tmp_path, monkeypatch)
    assert not marker.exists(), "unpickling ran os.system"


def mlp_model(script, path):
    """A model file as the script saves it (an MLP actor: nothing to solve)."""
    args = script.with_task_defaults(script.Args(env="linear_system", actor="mlp"))
    env = script.make_env(args)
    actor, _ = script.build_actor(args, env)
    rl_common.save_model(str(path), script.SCRIPT, args, actor, qf1=script.QNetwork(env))
    return path


@pytest.mark.parametrize("name,other", [("td3", mpc_ddpg), ("ddpg", mpc_td3), ("sac", mpc_td3), ("q_learning", mpc_td3)])
def test_model_of_another_script_is_rejected(name, other, tmp_path, monkeypatch):
    path = mlp_model(other, tmp_path / "other.cleanrl_model")
    assert_exits_with_one_line(SCRIPTS[name], path, rf"not a model of {SCRIPTS[name].SCRIPT}\.py, written by {other.SCRIPT}\.py",
                               tmp_path, monkeypatch)


@pytest.mark.parametrize("name", list(SCRIPTS))
def test_model_without_script_field_and_missing_path_are_rejected(name, tmp_path, monkeypatch):
    path = tmp_path / "old.cleanrl_model"
    torch.save({"args": {}, "theta": {"b_0": 0.0}}, path)  # a model saved before the script field
    assert_exits_with_one_line(SCRIPTS[name], path, r"no 'script' field", tmp_path, monkeypatch)
    assert_exits_with_one_line(SCRIPTS[name], tmp_path / "missing.cleanrl_model", r"missing\.cleanrl_model: no such file",
                               tmp_path, monkeypatch)


def test_saved_mlp_model_holds_only_plain_values_and_evaluates(tmp_path, monkeypatch):
    path = mlp_model(mpc_td3, tmp_path / "mlp.cleanrl_model")
    checkpoint = torch.load(path, weights_only=True)
    assert checkpoint["script"] == "mpc_td3" and isinstance(checkpoint["args"]["theta_bounds"], list)
    monkeypatch.chdir(tmp_path)
    out = mpc_td3.main(mpc_td3.Args(eval_model=str(path), eval_episodes=1))
    assert out.theta == {} and out.eval_return < 0.0


def test_every_torch_load_uses_weights_only():
    # the scripts read saved files through checkpointing.load_saved, which loads with weights_only=True
    # (mpc_td3.py and mpc_ddpg.py through rl_common.load_model)
    shared = re.findall(r"torch\.load\(([^)]*)\)", (ROOT / "checkpointing.py").read_text())
    assert shared and all("weights_only=True" in call for call in shared), shared
    for name, call in (("mpc_td3.py", "load_checkpoint("), ("mpc_ddpg.py", "load_checkpoint("), ("mpc_sac.py", "load_checkpoint("),
                       ("mpc_q_learning.py", "load_saved(path, flag, SCRIPT)"), ("rl_common.py", "load_saved(path, flag, script)")):
        text = (ROOT / name).read_text()
        calls = re.findall(r"torch\.load\(([^)]*)\)", text)
        assert all("weights_only=True" in call for call in calls), (name, calls)
        assert call in text, name


def test_missing_model_from_the_command_line_exits_without_traceback(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "mpc_td3.py"), "--eval-model", "nowhere.cleanrl_model"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert proc.stderr.strip() == "error: --eval-model nowhere.cleanrl_model: no such file", proc.stderr
    assert not (tmp_path / "runs").exists()
