"""benchmarks/training_speed.py: without the mpcrl venv it says so, measures ours only and writes its CSV."""

import csv
import math
import os

import pytest

from benchmarks import training_speed


def test_missing_peer_is_skipped_with_the_install_message(tmp_path, capsys):
    out = tmp_path / "training_speed.csv"
    rows = training_speed.main(training_speed.Args(horizons=(5,), episodes=1, rounds=1, out=str(out),
                                                   peer_python=str(tmp_path / "no_venv/bin/python")))
    text = capsys.readouterr().out
    assert "mpcrl peer not found" in text and "pip install mpcrl==1.4.1 csnlp==1.6.8" in text
    assert "| 5 |" in text and "skipped" in text
    (row,) = rows
    assert row["ours_solver"] == "sqp_hpipm" and row["ours_ms"] > 0 and row["ours_q_reused"] == 1
    assert row["peer"] == "" and math.isnan(row["ratio"])
    with open(out) as f:
        (saved,) = list(csv.DictReader(f))
    assert saved["N"] == "5" and float(saved["ours_ms"]) > 0 and saved["peer_ms"] == "nan"


def test_an_interpreter_without_mpcrl_is_skipped(capsys):
    import sys

    assert training_speed.find_peer(sys.executable) is None  # the project's venv has no mpcrl
    assert "import mpcrl, csnlp" in capsys.readouterr().out


PEER = training_speed.find_peer(os.path.expanduser(os.environ.get("MPCRL_PYTHON", training_speed.DEFAULT_PEER_PYTHON)))


@pytest.mark.skipif(PEER is None, reason="no mpcrl venv (see benchmarks/training_speed.py)")
def test_the_peer_solves_our_problem():
    """The mpcrl worker's MPC is ours: the same V(s0) and u0 at the initial θ (IPOPT's bound
    relaxation of the slacks: ~1e-5 in V), and its episodes have our length."""
    import numpy as np

    import envs

    out = training_speed.run_peer(PEER, 5, "ipopt", 1, seed=1)
    env = envs.make_env("linear_system", **envs.rl_defaults("linear_system").q_learning.env_options)
    obs, _ = env.reset(seed=1)
    ours = envs.make_mpc("linear_system", N=5, solver="sqp_hpipm").solve(obs)
    assert out["V_s0"] == pytest.approx(ours.value, abs=1e-4)
    assert out["u0_s0"] == pytest.approx(float(ours.u0[0]), abs=1e-6)
    assert len(out["episode_times"]) == 2 and out["episode_length"] == 100 and out["failed_steps"] == 0
    assert not np.allclose(out["theta"]["b"], 0.0)  # one update per episode happened
