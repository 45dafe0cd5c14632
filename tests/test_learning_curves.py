"""benchmarks/learning_curves.py on its smoke configuration: 1 seed, 200 steps, tiny budgets, on a
local Ray with 2 CPUs. A deliberately broken trial is reported while the others complete, the
CSV/PNG/table hold the expected rows, and a rerun skips the finished trials."""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import csv

from benchmarks import learning_curves as lc

BROKEN = "broken"  # a method whose Args has an invalid option: its trial raises TypeError
METHODS = ("MPC-TD3", "MPC-DDPG", "MLP-TD3", lc.MLP_LONG, "Q-learning", lc.Q_TUNED, BROKEN)
EVAL_STEPS = [0, 100, 200]  # smoke: eval_frequency 100, SMOKE_BUDGET 200


def read_rows(path):
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return reader.fieldnames, list(reader)


def steps_of(rows, method):
    return sorted(int(r["step"]) for r in rows if r["method"] == method)


def test_smoke_grid_reports_failures_and_resumes(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(lc.METHODS, BROKEN, ("mpc_td3", {"no_such_option": 1}))
    args = lc.Args(tasks=("linear_system",), methods=METHODS, seeds=(1,), smoke=True,
                   out_dir=str(tmp_path / "out"), runs_dir=str(tmp_path / "runs"))
    out = lc.main(args)

    # the broken trial is reported, the other six complete
    assert [f["trial"] for f in out["failures"]] == ["linear_system__broken__1"]
    assert "no_such_option" in out["failures"][0]["error"]
    assert "FAILED linear_system__broken__1" in capsys.readouterr().out
    trials = sorted(p.name for p in (tmp_path / "out" / "trials").iterdir())
    assert trials == sorted(f"linear_system__{m.replace(' ', '_')}__1.json" for m in METHODS if m != BROKEN)

    header, rows = read_rows(tmp_path / "out" / "learning_curves.csv")
    assert header == list(lc.COLUMNS)
    assert {r["task"] for r in rows} == {"linear_system"} and {r["seed"] for r in rows} == {"1"}
    assert steps_of(rows, "MPC-TD3") == steps_of(rows, "MPC-DDPG") == steps_of(rows, "MLP-TD3") == EVAL_STEPS
    assert steps_of(rows, lc.MLP_LONG) == list(range(0, 10 * lc.SMOKE_BUDGET + 1, 100))
    # 2 training episodes (at the steps learned before them), the final evaluation
    assert steps_of(rows, "Q-learning") == steps_of(rows, lc.Q_TUNED) == [0, 100, 200]
    assert steps_of(rows, lc.UNTRAINED) == [0]
    untrained = next(r for r in rows if r["method"] == lc.UNTRAINED)
    td3_start = next(r for r in rows if r["method"] == "MPC-TD3" and r["step"] == "0")
    assert untrained["eval_return"] == td3_start["eval_return"]
    assert all(float(r["eval_return"]) < 0 and float(r["violation"]) >= 0 and float(r["wall_time"]) >= 0
               for r in rows)
    assert (tmp_path / "out" / "linear_system.png").stat().st_size > 10_000
    table = out["table"].splitlines()
    assert len(table) == 2 + 7  # header, rule, untrained MPC + six methods
    assert "| linear_system (200) | MLP-TD3 10x | 2000 | 1 |" in out["table"]

    # a rerun skips the finished trials (Ray is not even started) and rewrites the same CSV
    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "out" / "trials").iterdir()}
    rerun = lc.main(lc.Args(**{**vars(args), "methods": METHODS[:-1]}))
    assert "6 trials, 6 done before, 0 to run" in capsys.readouterr().out
    assert rerun["failures"] == [] and rerun["table"] == out["table"]
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    assert read_rows(tmp_path / "out" / "learning_curves.csv")[1] == rows

    # the gain-kept table: one row per MPC method and seed, read back from the same trials
    kept = (tmp_path / "out" / "gain_kept.md").read_text().splitlines()
    assert len(kept) == 2 + 2 and all("| linear_system | MPC-" in line for line in kept[2:])


def test_gain_kept():
    # untrained −10, best −4 (gain 6), final −5.2: 80 % of the gain kept
    assert abs(lc.gain_kept(-10.0, -4.0, -5.2) - 0.8) < 1e-12
    assert lc.gain_kept(-10.0, -4.0, -11.0) < 0  # worse than untrained
    assert lc.gain_kept(-10.0, -10.0, -10.0) == 1.0  # never improved, ends equal
    assert lc.gain_kept(-10.0, -12.0, -12.0) == -float("inf")  # never improved, ends worse
