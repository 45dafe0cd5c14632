"""benchmarks/gradient_accuracy.py: its finite differences are right, and it runs on a tiny config."""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import csv

import numpy as np
import pytest

from benchmarks import gradient_accuracy as ga

ISSUE_DPI_DB0 = -32.05  # issue 8: FD ∂π/∂b_0 at s = [1e-5, -0.1] on linear_system, N = 20
UNCONSTRAINED_STATE = np.array([0.3, 0.0])  # linear_system, N = 20: no input or state bound active


@pytest.fixture(scope="module")
def linear_references():
    """The benchmark's reference MPCs of linear_system at N = 20, tightest tolerance first."""
    task = ga.make_task("linear_system")
    return [ga.make_mpc(task, horizon=20, tol=tol, reference=True) for tol in sorted(ga.REF_TOLS)]


def test_finite_differences_known_answer_at_the_bound(linear_references):
    fd = ga.reference_differences(linear_references, ga.ISSUE_STATE)
    assert fd.ok
    b0 = linear_references[0].theta_names.index("b_0")
    assert fd.central[0, b0] == pytest.approx(ISSUE_DPI_DB0, rel=1e-3)
    gap = np.max(np.abs(fd.right - fd.left)) / np.max(np.abs(fd.central))
    assert gap < ga.KINK_REL_GAP  # the derivative exists there: not a kink


def test_finite_differences_match_analytic_where_nothing_is_active(linear_references):
    mpc = linear_references[-1]  # loosest reference (1e-12): still far tighter than 1e-4
    sol = mpc.solve(UNCONSTRAINED_STATE)
    assert sol.success and np.all(np.abs(sol.u0) < 0.9)
    assert np.all(sol.x[:, 0] > 1e-3) and np.all(np.abs(sol.x) < 0.99)  # no state bound touched
    fd = ga.reference_differences(linear_references, UNCONSTRAINED_STATE)
    analytic = mpc.policy_jacobian(sol)
    assert fd.ok
    assert np.max(np.abs(fd.central - analytic)) <= 1e-4 * np.max(np.abs(analytic))


def test_compare_flags_silent_zeros_and_kinks():
    central = np.array([[2.0, -1.0]])
    fd = ga.FiniteDifferences(ok=True, tol=1e-14, u0=np.zeros(1), central=central, left=central, right=central + [[0.0, 0.1]],
                              solution=None)
    zero = ga.compare(np.zeros((1, 2)), fd)
    assert zero["silent_zero"] and zero["rel_err"] == pytest.approx(1.0)
    assert zero["kink_gap"] == pytest.approx(0.05)
    close = ga.compare(central + 1e-6, fd)
    assert not close["silent_zero"] and close["rel_err"] == pytest.approx(5e-7)


def test_main_tiny_linear_system(tmp_path):
    out = tmp_path / "gradient_accuracy.csv"
    rows, summary = ga.main(ga.Args(tasks=("linear_system",), n_states=5, tols=(1e-8,), out=str(out)))
    assert len(rows) == 5 and {r["source"] for r in rows} >= {"issue_state", "closed_loop"}
    assert any(r["source"].startswith("probe_") for r in rows)
    for r in rows:
        assert r["status"] in ("ok", "kink", "solve_failed", "ref_failed", "mismatch")
        if r["status"] != "ref_failed":
            assert np.isfinite(r["fd_norm"]) and np.isfinite(r["rel_err"]) and np.isfinite(r["kink_gap"])
    issue = next(r for r in rows if r["source"] == "issue_state")
    assert issue["status"] == "ok" and issue["fd_norm"] > 1.0
    assert len(summary) == 1
    row = summary[0]
    assert (row["task"], row["tol"], row["states"]) == ("linear_system", 1e-8, 5)
    assert row["kinks"] + row["failed"] + row["evaluated"] == 5 and row["evaluated"] >= 1
    assert all(np.isfinite(row[k]) for k in ("median_rel_err", "p99_rel_err", "max_rel_err"))
    with out.open(newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == ga.COLUMNS and len(list(reader)) == 5
