"""Scheduling for the real-time loops (``fly``'s ground station, ``sitl``'s lab).

Both loops sleep most of the time and must wake on time: a mocap frame every 5 ms, a
command every 20 ms. On a machine that also runs other work (a lab PC, or a test suite that
runs several simulated labs beside compute-bound jobs) they should be scheduled first, so
each raises its own priority once its start-up (imports, loading the compiled code) is
done and its loop begins. Raising it needs root or CAP_SYS_NICE; without them the loop runs
at the priority it was started with, and nothing else changes.
"""

from __future__ import annotations

import contextlib
import os

REALTIME_NICE = -10  # the niceness the loops ask for (the default is 0; -20 is the highest)


def raise_priority(nice: int = REALTIME_NICE) -> int:
    """Lower this process's niceness to ``nice`` if it is higher and the system allows it;
    returns the niceness in force afterwards. Child processes started later inherit it.
    ``FORMFLIGHT_REALTIME=0`` in the environment leaves the priority as it was started (a
    benchmark that runs the lab at a lower priority on purpose)."""
    now = os.nice(0)
    if os.environ.get("FORMFLIGHT_REALTIME", "1") == "0":
        return now
    if now > nice:
        with contextlib.suppress(OSError):  # not permitted: keep the one we have
            now = os.nice(nice - now)
    return now
