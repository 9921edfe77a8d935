"""The layers are import-linter contracts (``pyproject.toml``), run by CI.

The contracts hold on the tree as it is, and a copy of the tree with one stray
import in the controller and one in the backend breaks exactly the contracts
that forbid them.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` on the packages under ``root`` with the contracts in ``root/pyproject.toml``."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=root, env=env, capture_output=True,
                          text=True, timeout=120)


def test_the_contracts_hold():
    result = _lint(REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_a_stray_import_breaks_its_contract(tmp_path):
    for package in ("control_worker", "backend"):
        shutil.copytree(REPO / package, tmp_path / package,
                        ignore=shutil.ignore_patterns("__pycache__", "*.so", "*.pyc"))
    shutil.copy(REPO / "pyproject.toml", tmp_path)
    (tmp_path / "control_worker" / "control" / "stray.py").write_text(
        "from control_worker.simulation.specimens import make_specimen\n")
    (tmp_path / "backend" / "api" / "stray.py").write_text("from control_worker.worker.service import Worker\n")
    result = _lint(tmp_path)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "2 broken" in result.stdout
    assert "control_worker.control.stray -> control_worker.simulation.specimens" in result.stdout
    assert "backend.api.stray -> control_worker.worker.service" in result.stdout
