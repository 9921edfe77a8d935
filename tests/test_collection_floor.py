"""The collection floor of tests/conftest.py, on a tree of its own in a subprocess.

A whole-tree run that collects fewer than ``COLLECTION_FLOOR`` tests fails, with
or without ``-m``; a run of named files is not guarded; a whole-tree ``-m timing``
with nothing marked exits 5 ("no tests ran"), which ``make test`` lets pass.
"""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

CONFTEST = Path(__file__).with_name("conftest.py")
_spec = importlib.util.spec_from_file_location("tests_root_conftest", CONFTEST)
conftest = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(conftest)


def _tree(root: Path, tests: int) -> Path:
    """A project at ``root``: this conftest and one file of ``tests`` trivial tests under tests/."""
    (root / "tests").mkdir()
    (root / "pyproject.toml").write_text('[tool.pytest.ini_options]\ntestpaths = ["tests"]\n'
                                         'markers = ["timing: wall-clock"]\n')
    shutil.copy(CONFTEST, root / "tests" / "conftest.py")
    (root / "tests" / "test_many.py").write_text(
        "import pytest\n\n"
        f"@pytest.mark.parametrize('i', range({tests}))\n"
        "def test_one(i):\n    pass\n")
    return root


def _pytest(root: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--collect-only",
                           *args], cwd=root, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("args", [(), ("tests",), ("-m", "not timing"), ("-k", "test_one")])
def test_a_whole_tree_below_the_floor_fails(tmp_path, args):
    run = _pytest(_tree(tmp_path, 3), *args)
    assert run.returncode == pytest.ExitCode.TESTS_FAILED, run.stdout + run.stderr
    assert "fewer than COLLECTION_FLOOR" in run.stdout + run.stderr


def test_a_whole_tree_at_the_floor_passes_and_an_empty_subset_exits_5(tmp_path):
    root = _tree(tmp_path, conftest.COLLECTION_FLOOR)
    run = _pytest(root)
    assert run.returncode == pytest.ExitCode.OK, run.stdout + run.stderr
    assert f"{conftest.COLLECTION_FLOOR} tests collected" in run.stdout
    subset = _pytest(root, "-m", "timing")
    assert subset.returncode == pytest.ExitCode.NO_TESTS_COLLECTED, subset.stdout + subset.stderr


def test_named_files_are_not_guarded(tmp_path):
    run = _pytest(_tree(tmp_path, 3), "tests/test_many.py")
    assert run.returncode == pytest.ExitCode.OK, run.stdout + run.stderr


def test_rerunning_the_last_failures_is_not_guarded(tmp_path):
    root = _tree(tmp_path, conftest.COLLECTION_FLOOR)
    (root / "tests" / "test_fails.py").write_text("def test_fails():\n    assert False\n")
    first = subprocess.run([sys.executable, "-m", "pytest", "-q", "tests/test_fails.py"], cwd=root,
                           capture_output=True, text=True, timeout=120)
    assert first.returncode == pytest.ExitCode.TESTS_FAILED, first.stdout + first.stderr
    again = subprocess.run([sys.executable, "-m", "pytest", "-q", "--lf"], cwd=root,
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == pytest.ExitCode.TESTS_FAILED, again.stdout + again.stderr
    assert "1 failed" in again.stdout and "COLLECTION_FLOOR" not in again.stdout + again.stderr


def _grouped_tree(root: Path) -> Path:
    """Two shared-server directories and three plain ones, each with two modules of three tests."""
    (root / "tests").mkdir()
    (root / "pyproject.toml").write_text('[tool.pytest.ini_options]\ntestpaths = ["tests"]\n')
    shutil.copy(CONFTEST, root / "tests" / "conftest.py")
    for folder in ("alpha", "browser", "gamma", "remote", "zeta"):
        (root / "tests" / folder).mkdir()
        uses = "server" if folder == "browser" else ""
        for module in ("one", "two"):
            (root / "tests" / folder / f"test_{folder}_{module}.py").write_text(
                "".join(f"def test_{k}({uses}):\n    pass\n\n" for k in range(3)))
    (root / "tests" / "browser" / "conftest.py").write_text(
        "import pytest\n\n\n@pytest.fixture(scope='session')\ndef server():\n    return None\n")
    return root


def test_shared_server_directories_run_first_and_whole_and_the_rest_in_a_random_order(tmp_path):
    root = _grouped_tree(tmp_path)
    orders = []
    for seed in (1, 2, 3):
        run = _pytest(root, "-p", "randomly", f"--randomly-seed={seed}", "tests/alpha", "tests/browser",
                      "tests/gamma", "tests/remote", "tests/zeta")
        assert run.returncode == pytest.ExitCode.OK, run.stdout + run.stderr
        ids = [line for line in run.stdout.splitlines() if "::" in line]
        folders = [line.split("/")[1] for line in ids]
        assert len(ids) == 30
        assert set(folders[:12]) == {"browser", "remote"}                # first,
        for shared in ("browser", "remote"):                             # each whole
            at = [k for k, folder in enumerate(folders) if folder == shared]
            assert at == list(range(at[0], at[0] + 6)), folders
        orders.append(ids)
    assert len({tuple(order) for order in orders}) > 1                    # and the order is random


def test_a_module_is_its_own_xdist_group_and_a_shared_server_directory_one():
    class Item:
        def __init__(self, path, fixturenames=("server",)):
            self.path = conftest.TESTS_DIR / path
            self.fixturenames = fixturenames

    assert conftest._run_group(Item("backend/test_api_routes.py")) == "backend/test_api_routes.py"
    assert conftest._run_group(Item("browser/test_control.py")) == conftest._run_group(Item("browser/test_shell.py"))
    # a browser module with a server of its own is a group of its own
    assert conftest._run_group(Item("browser/test_restart.py", ())) == "browser/test_restart.py"
    assert conftest._run_group(Item("remote/test_tls.py")) == "remote"
