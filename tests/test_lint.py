"""The code base is ruff clean and src/ type-checks (part of the test command, so CI and the
README agree; both tools are pinned in the [test] extra and run as modules, never skipped)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_clean():
    r = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "src", "tests", "benchmarks", "examples"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_mypy_clean():
    # its cache outside the checkout, per Python: a fresh clone of a source checked before
    # reuses what is unchanged (mypy compares each file's hash when its mtime differs)
    cache = Path.home() / ".cache" / "formflight" / f"mypy-{sys.version_info[0]}.{sys.version_info[1]}"
    r = subprocess.run(
        [sys.executable, "-m", "mypy", "--cache-dir", str(cache)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert r.returncode == 0, r.stdout + r.stderr
