"""Shared test configuration.

A test that needs a system package (Chromium, libblas3) skips with a clear
reason on a machine without it. CI sets ``LBCB_OM_REQUIRE_ALL=1``, which turns
every such skip into a failure, so nothing is silently left untested there.

A run of the whole ``tests/`` tree that collects fewer than
``COLLECTION_FLOOR`` tests fails: ``make test`` lets pytest's exit 5 ("no
tests ran") pass for a step that selects a subset (``-m timing``), and without
this floor a tree that collected nothing (a broken conftest import, a renamed
directory) would pass with it.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# The suite holds ~1290 tests (December 2026); a whole-tree run collecting fewer than
# this many has lost files. Raise it as the suite grows, never lower it to pass.
COLLECTION_FLOOR = 1000

TESTS_DIR = Path(__file__).resolve().parent
_DESELECTED = pytest.StashKey[int]()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if (os.environ.get("LBCB_OM_REQUIRE_ALL") == "1" and report.skipped
            and not hasattr(report, "wasxfail")):
        report.outcome = "failed"
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.longrepr = f"skipped, but LBCB_OM_REQUIRE_ALL=1 requires it: {reason}"


def _whole_tree(config: pytest.Config) -> bool:
    """Whether the run collects this whole ``tests/`` directory (``pytest`` alone, or
    ``pytest tests``); ``--lf`` does not: it skips the files without a failure."""
    paths = {Path(config.invocation_params.dir, arg).resolve() for arg in config.args}
    return paths == {TESTS_DIR} and not config.getoption("lf", False)


#: Directories whose tests share session-wide servers (a served box, TLS and nginx):
#: their tests run one after another, on one xdist worker.
SHARED_SERVER_DIRS = ("browser", "remote")


def _run_group(item: pytest.Item) -> str:
    """The xdist group ``--dist loadgroup`` sends to one worker whole: a shared-server
    directory, else the test's module (its module-scoped servers and workers start once)."""
    relative = item.path.relative_to(TESTS_DIR)
    if relative.parts[0] in SHARED_SERVER_DIRS and _uses_shared_server(item):
        return relative.parts[0]
    return relative.as_posix()


def _uses_shared_server(item: pytest.Item) -> bool:
    """Whether a test in a shared-server directory asks for that server: ``browser/``
    modules that start a server of their own (a restart, a fresh database) run as their
    own group, in parallel with the rest."""
    if item.path.relative_to(TESTS_DIR).parts[0] != "browser":
        return True
    return "server" in getattr(item, "fixturenames", ())


def pytest_deselected(items):
    """Count what ``-k``/``-m``/``--deselect`` took out, for the collection floor."""
    config = items[0].config if items else None
    if config is not None:
        config.stash[_DESELECTED] = config.stash.get(_DESELECTED, 0) + len(items)


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(session, config, items):
    """Group every test for xdist and keep each shared-server directory's tests together.

    Last, after pytest-randomly has shuffled the modules (and the tests within
    them) and pytest has grouped the tests of a parametrized session fixture: the
    stable sort moves the shared-server directories to the front, each whole, and
    keeps every other order, so a random order stays random and reproducible from
    the seed.
    """
    first: dict[str, int] = {}
    for index, item in enumerate(items):
        group = _run_group(item)
        first.setdefault(group, index)
        item.add_marker(pytest.mark.xdist_group(group))
    # The shared-server directories first: they are the longest groups (minutes), and
    # one started last would be the run's tail on one worker while the others idle.
    items.sort(key=lambda item: (_run_group(item) not in SHARED_SERVER_DIRS, first[_run_group(item)]))


def pytest_collection_finish(session):
    """Fail a whole-tree run that collected fewer than ``COLLECTION_FLOOR`` tests.

    The count is taken before ``-k``/``-m`` deselection, so that ``-m timing`` on
    the whole tree is guarded too while its own selection may be empty (exit 5).
    """
    config = session.config
    collected = len(session.items) + config.stash.get(_DESELECTED, 0)
    if _whole_tree(config) and collected < COLLECTION_FLOOR:
        pytest.exit(f"the tests/ tree collected {collected} tests, fewer than COLLECTION_FLOOR = "
                    f"{COLLECTION_FLOOR} (tests/conftest.py): files were lost or failed to import",
                    returncode=pytest.ExitCode.TESTS_FAILED)
