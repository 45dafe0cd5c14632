"""benchmarks/training_speed.py: without the mpcrl venv it says so, measures ours only and writes its CSV."""

import csv
import math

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
