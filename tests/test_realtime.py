"""The real-time loops raise their own priority when allowed, and only lower niceness."""

import os
import subprocess
import sys

from formflight.realtime import REALTIME_NICE

SCRIPT = "import os; from formflight.realtime import raise_priority; print(raise_priority(), os.nice(0))"


def run(preexec=None) -> tuple[int, int]:
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120, preexec_fn=preexec
    )
    assert r.returncode == 0, r.stderr
    got, now = (int(x) for x in r.stdout.split())
    assert got == now  # what it returns is what is in force
    return got, now


def test_raise_priority_as_far_as_allowed():
    got, _ = run()
    if os.geteuid() == 0:  # root (CI here): raised to the real-time niceness
        assert got == REALTIME_NICE
    else:  # not permitted: unchanged, and no error
        assert got == os.nice(0)


def test_a_process_already_higher_is_left_alone():
    # started at niceness 5 and asked for 10 (a lower priority): nothing changes, as root or not
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT.replace("raise_priority()", "raise_priority(10)")],
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=lambda: os.nice(5),
    )
    assert r.returncode == 0, r.stderr
    assert [int(x) for x in r.stdout.split()] == [5, 5]


def test_the_environment_can_keep_the_priority():
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, FORMFLIGHT_REALTIME="0"),
        preexec_fn=lambda: os.nice(5),
    )
    assert r.returncode == 0, r.stderr
    assert [int(x) for x in r.stdout.split()] == [5, 5]
