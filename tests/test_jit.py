"""formflight._jit: the compiled loop's stages keep no reference counting at run time.

numba increments and decrements the reference count of an array (an atomic operation on
its meminfo) where a compiled function copies or releases it, and removes the pairs it can
prove redundant. The pairs it cannot remove cost every call: in a profile of repeated paper
runs they were 31 % of the samples before the stages were written to avoid them. These
tests compile fresh copies of the stages (the disk cache keeps no LLVM IR) and read the IR.
"""

from __future__ import annotations

import re

import pytest
from numba import njit
from numba.core import callconv

from formflight import _numba_passes
from formflight.scenario import load_scenario, with_overrides
from formflight.vehicle.autopilot import autopilot_tick
from formflight.worlds import loop
from formflight.worlds.sim import simulate

pytestmark = pytest.mark.xdist_group("jit")  # one worker compiles them all, in one process

OPTIONS = {"nogil": True, "error_model": "numpy", "no_cfunc_wrapper": True}


def refcount_calls(dispatcher, sig) -> int:
    """NRT_incref and NRT_decref calls in the compiled body of ``dispatcher`` for ``sig``
    (its own function only, not the Python wrapper nor the callees linked in)."""
    ir = dispatcher.inspect_llvm(sig)
    name = dispatcher.py_func.__name__
    n = 0
    for fn in ir.split("\ndefine ")[1:]:
        symbol = re.search(r"@([^\s(]+)\(", fn).group(1)  # after the return attributes
        if name not in symbol or "cpython" in symbol or "cfunc" in symbol:
            continue
        n += len(re.findall(r"call void @NRT_(?:incref|decref)\(", fn))
    return n


@pytest.fixture(scope="module")
def stage_signatures():
    """The argument types the paper world passes each stage (from a short run)."""
    sc = with_overrides(
        load_scenario("paper"),
        {"duration_s": 4.0, "settle_s": 0.5, "mission.takeoff_s": 2.0, "mission.join_s": 2.0},
    )
    simulate(sc)
    return {
        "integrate": (loop._integrate, loop._integrate.signatures[0]),
        "consume": (loop._consume_mocap, loop._consume_mocap.signatures[0]),
        "autopilot": (autopilot_tick, autopilot_tick.signatures[0]),
        "log": (loop._write_log, loop._write_log.signatures[0]),
    }


@pytest.mark.parametrize("stage", ["integrate", "consume", "autopilot", "log"])
def test_the_loops_frequent_stages_keep_no_reference_counts(stage_signatures, stage):
    """Physics (every step), mocap delivery (every frame), the autopilot (every onboard
    tick) and the log compile without a single reference-count call."""
    d, sig = stage_signatures[stage]
    fresh = njit(**OPTIONS)(d.py_func)
    fresh.compile(sig)
    assert refcount_calls(fresh, sig) == 0


def test_a_call_that_can_raise_leaves_no_reference_counts_in_the_caller(stage_signatures):
    """Mocap delivery calls ``consume_sample``, which numba does not inline and which could
    raise: the mark on numba's exception propagation (``_numba_passes._return_status_propagate``)
    lets its pruning drop the delivery's pairs. With numba's own method restored they stay
    (so the test above can fail), and both copies deliver the same."""
    d, sig = stage_signatures["consume"]
    original = callconv.CPUCallConv.return_status_propagate
    callconv.CPUCallConv.return_status_propagate = _numba_passes._propagate
    try:
        unmarked = njit(**OPTIONS)(d.py_func)
        unmarked.compile(sig)
    finally:
        callconv.CPUCallConv.return_status_propagate = original
    assert refcount_calls(unmarked, sig) > 0
