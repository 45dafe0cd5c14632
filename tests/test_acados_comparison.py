"""benchmarks/acados_comparison.py without acados: it exits cleanly with the install instructions."""

import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import acados_comparison

ROOT = Path(__file__).resolve().parents[1]


def test_missing_acados_venv_exits_with_the_install_message(tmp_path):
    out = tmp_path / "acados.csv"
    with pytest.raises(SystemExit) as info:
        acados_comparison.main(acados_comparison.Args(acados_python=str(tmp_path / "no_venv/bin/python"),
                                                      out=str(out)))
    assert "pip install comma-deps-acados==0.2.2.post92" in str(info.value.code)
    assert not out.exists()


def test_cli_exit_code_and_message_when_acados_cannot_be_imported(tmp_path):
    # an interpreter without acados (the project's own)
    proc = subprocess.run([sys.executable, "benchmarks/acados_comparison.py", "--acados-python", sys.executable,
                           "--out", str(tmp_path / "x.csv")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "acados not found" in proc.stderr and "python3 -m venv" in proc.stderr
    assert "Traceback" not in proc.stderr
