"""The end of a flight on real autopilots (worlds/landing.py): hand-over, landed test,
touchdown meter and ceiling, on closed-form inputs."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from formflight.worlds import landing
from formflight.worlds.landing import Landing, ceiling_m


def test_one_low_sample_does_not_hand_over():
    ln = Landing(ground_z=0.08)  # a body whose origin stands 8 cm above the floor
    assert not ln.low_enough(0.0, 0.10)  # within 5 cm of its pad height...
    assert not ln.low_enough(0.05, 0.20)  # ...then back up: the timer restarts
    assert not ln.low_enough(0.10, 0.10)
    assert not ln.low_enough(0.15, 0.11)
    assert ln.low_enough(0.10 + landing.HANDOVER_S, 0.10)


def test_landed_needs_the_autopilot_and_mocap_together_for_a_while():
    ln = Landing(ground_z=0.0)
    # the autopilot says on the ground, mocap has it 40 cm up: an estimate's word alone
    assert not ln.on_ground(0.0, 0.40, 0.0, True)
    # mocap has it on the floor, the land detector does not agree yet
    assert not ln.on_ground(0.1, 0.01, 0.0, False)
    # both agree, but it is still moving
    assert not ln.on_ground(0.2, 0.01, 0.5, True)
    assert not ln.on_ground(0.3, 0.01, 0.0, True)
    assert not ln.on_ground(0.3 + landing.GROUND_CONFIRM_S / 2, 0.01, 0.0, True)
    assert ln.on_ground(0.3 + landing.GROUND_CONFIRM_S, 0.01, 0.0, True)


@given(st.floats(0.05, 3.0), st.floats(-0.1, 0.2))
def test_the_touchdown_meter_reads_a_constant_descent(speed, ground):
    ln = Landing(ground_z=ground)
    z, t, got = ground + 1.0, 0.0, None
    while got is None and t < 100.0:
        got = ln.touchdown(t, z)
        t += 0.005
        z -= speed * 0.005
    assert got == pytest.approx(speed, rel=1e-6)
    assert ln.touchdown(t, ground) is None  # once: bounces after it are not new landings


def test_no_touchdown_without_a_flight():
    ln = Landing(ground_z=0.0)
    assert all(ln.touchdown(0.005 * k, 0.0) is None for k in range(100))


def test_the_ceiling_is_the_higher_plan_plus_the_margin():
    assert ceiling_m(1.0, 0.5) == pytest.approx(1.0 + landing.CEILING_MARGIN_M)
    assert ceiling_m(1.0, 1.8) == pytest.approx(1.8 + landing.CEILING_MARGIN_M)
    assert ceiling_m(1.0, 1.0) < 1.5  # the safety issue's bound on real firmware
