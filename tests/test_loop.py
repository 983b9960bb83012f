"""formflight.worlds.loop: the world's log is written whole, and the scratch log a sweep's
runs share."""

import threading

import numpy as np
import pytest

from formflight.scenario import load_scenario, with_overrides
from formflight.worlds.loop import CLK, scratch_log
from formflight.worlds.sim import build_world


@pytest.mark.parametrize("name", ["paper", "wedge_switch", "external_leader"])
def test_the_loop_writes_every_field_of_each_row_it_logs(name):
    """What the scratch log relies on: a row the loop logs holds nothing of what was in the
    array before (the same run on a log full of zeros and on one full of 7.75)."""
    sc = load_scenario(name)
    if name != "wedge_switch":  # its schedule of shapes needs the whole formation phase
        sc = with_overrides(sc, {"duration_s": 14.0, "settle_s": 3.0})
    logs = []
    for before in (0.0, 7.75):
        world, info = build_world(sc, 5, reuse_log=True)
        world.log[...] = before
        world.advance(info.t_end)
        n = int(world.clock[CLK.NLOG])
        assert n > 0.9 * len(world.log)
        logs.append(world.log[:n].copy())
    assert np.array_equal(logs[0], logs[1], equal_nan=True)


def test_a_thread_reuses_its_scratch_log_and_another_thread_has_its_own():
    a = scratch_log((10, 2, 4))
    b = scratch_log((5, 3, 2))  # smaller: the same memory
    assert np.shares_memory(a, b) and b.flags.c_contiguous and b.shape == (5, 3, 2)
    c = scratch_log((100, 2, 4))  # larger: the buffer grows
    assert c.shape == (100, 2, 4) and c.flags.c_contiguous
    assert np.shares_memory(scratch_log((10, 2, 4)), c)
    other = []
    t = threading.Thread(target=lambda: other.append(scratch_log((10, 2, 4))))
    t.start()
    t.join()
    assert not np.shares_memory(other[0], c)
