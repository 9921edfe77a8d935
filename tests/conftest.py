"""Shared test configuration.

A test that needs a system package (Chromium, libblas3) skips with a clear
reason on a machine without it. CI sets ``LBCB_OM_REQUIRE_ALL=1``, which turns
every such skip into a failure, so nothing is silently left untested there.
"""

from __future__ import annotations

import os

import pytest


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if (os.environ.get("LBCB_OM_REQUIRE_ALL") == "1" and report.skipped
            and not hasattr(report, "wasxfail")):
        report.outcome = "failed"
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.longrepr = f"skipped, but LBCB_OM_REQUIRE_ALL=1 requires it: {reason}"
