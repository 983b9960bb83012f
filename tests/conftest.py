"""Shared fixtures, the suite's own compile cache, and no skips in CI.

The compile cache: the suite compiles into a base folder of its own
(``~/.cache/formflight/numba-tests``, one folder per source hash below it, like the
user's), so a test run never touches, or waits for, the cache of the formflight a user has
installed. Checkouts of the same source share the compiled code (it is keyed by the whole
source), and nothing deletes a folder that another run may be using (only versions unused
for two weeks are pruned). It is set before formflight is imported, and child processes
(the CLI, ``sitl``, ``fly``) inherit it, as they inherit ``FORMFLIGHT_AOT=0``.
"""

from __future__ import annotations

import os
from pathlib import Path

_home_cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
os.environ["FORMFLIGHT_CACHE_DIR"] = str(_home_cache / "formflight" / "numba-tests")
os.environ.pop("NUMBA_CACHE_DIR", None)  # a user's own cache folder is not the suite's
# the suite runs the JIT (and starts no background build of the ahead-of-time module):
# tests/test_aot.py builds that module once and turns it on for its own runs
os.environ["FORMFLIGHT_AOT"] = "0"

import pytest  # noqa: E402

from formflight.scenario import load_scenario  # noqa: E402
from formflight.studies.metrics import compute_metrics  # noqa: E402
from formflight.worlds.sim import simulate  # noqa: E402

_skipped: list[str] = []


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.skipped:
        _skipped.append(report.nodeid)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """In CI (``CI`` set) a skipped test fails the run: a missing dependency or tool must
    not pass silently."""
    if os.environ.get("CI") and _skipped and not hasattr(session.config, "workerinput"):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if os.environ.get("CI") and _skipped:
        terminalreporter.write_line(
            f"CI: {len(_skipped)} test(s) skipped, which fails the run in CI: {', '.join(_skipped)}",
            red=True,
        )


@pytest.fixture(scope="session")
def paper():
    return load_scenario("paper")


@pytest.fixture(scope="session")
def paper_run(paper):
    res = simulate(paper)
    return res, compute_metrics(res.log, res.wall_s, res.sim_s)
