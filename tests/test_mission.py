"""The ground station's per-tick work (mission.py), shared by the simulator and the real
station: schedule, sample consumption (eq 14' references), phase changes and commands."""

import math

import numpy as np
import pytest

from formflight.command import CMD
from formflight.events import EV_PHASE, EVR, log_event
from formflight.ground.control import CP
from formflight.ground.estimation import CH
from formflight.ground.formation import follower_reference
from formflight.ground.mission import (
    CS,
    LANDED_Z_M,
    MP,
    PH_ARMED,
    PH_FORMATION,
    PH_JOIN,
    PH_LAND,
    PH_LANDED,
    PH_PREFLIGHT,
    PH_TAKEOFF,
    avoids,
    consume_sample,
    control_tick,
    control_tick_avoiding,
    control_tick_for,
    phase_at,
)
from formflight.worlds.packing import setup
from formflight.worlds.state import new_state

PHASES_IN_ORDER = [PH_PREFLIGHT, PH_ARMED, PH_TAKEOFF, PH_JOIN, PH_FORMATION, PH_LAND]


@pytest.fixture(scope="module")
def st(paper):
    return setup(paper)


def fresh(st, events=16):
    s = new_state(st, events=events)
    return s.cs, s.ev, s.evn


def test_schedule_phases_in_order_at_their_boundaries(st):
    mp = st.mp
    starts = [mp[MP.T_ARM], mp[MP.T_TAKEOFF], mp[MP.T_JOIN], mp[MP.T_FORM], mp[MP.T_LAND]]
    assert starts == sorted(starts) and starts[0] > 0.0
    assert phase_at(mp, 0.0) == PH_PREFLIGHT
    for k, t0 in enumerate(starts):
        assert phase_at(mp, t0 - 1e-9) == PHASES_IN_ORDER[k]
        assert phase_at(mp, t0) == PHASES_IN_ORDER[k + 1]
    assert phase_at(mp, 1e9) == PH_LAND  # LANDED comes from touchdown, never from the clock


def test_a_leader_sample_sets_every_follower_reference_by_eq14(st):
    cs, ev, evn = fresh(st)
    cp = st.cp
    xl, yl = 0.6, -0.8
    consume_sample(cs, cp, 0, 1.0, xl, yl, 1.0, 1.0, 0.0, 0.0, 0.0, ev, evn)
    assert cs[0, CS.OWN + CH.P] == xl and cs[0, CS.OWN + CH.P + 1] == yl
    assert cs[0, CS.MTIME] == 1.0 and cs[0, CS.NSAMP] == 1.0
    xf, yf, bearing, _ = follower_reference(
        xl, yl, cp[1, CP.ALPHA], cp[1, CP.DLF], int(cp[1, CP.GEOM]), cp[1, CP.RHOMIN], cp[1, CP.RHOMAX], 0.0
    )
    assert (cs[1, CS.REF + CH.P], cs[1, CS.REF + CH.P + 1], cs[1, CS.BEARING]) == (xf, yf, bearing)
    # closed form of eq 14' for the paper's geometry: opposite side, radius D_LF - r_L
    r = math.hypot(xl, yl)
    assert math.hypot(xf, yf) == pytest.approx(cp[1, CP.DLF] - r, abs=1e-12)
    angle = math.atan2(yl, xl) - math.atan2(yf, xf)
    assert math.remainder(angle - cp[1, CP.ALPHA], 2 * math.pi) == pytest.approx(0.0, abs=1e-12)


def test_a_follower_sample_updates_only_itself(st):
    cs, ev, evn = fresh(st)
    before = cs.copy()
    consume_sample(cs, st.cp, 1, 2.0, 0.1, 0.2, 0.3, 0.0, 1.0, 0.0, 0.0, ev, evn)
    assert np.array_equal(cs[0], before[0])
    assert cs[1, CS.QMEAS : CS.QMEAS + 4].tolist() == [0.0, 1.0, 0.0, 0.0]
    assert cs[1, CS.REF + CH.P] == before[1, CS.REF + CH.P]


def test_on_the_pad_commands_are_disarmed_then_idle(st):
    cs, ev, evn = fresh(st)
    mp, cp = st.mp, st.cp
    control_tick(cs, cp, st.tp, mp, 0.5 * mp[MP.T_ARM], 0.005, ev, evn)
    assert np.all(cs[:, CS.CMD + CMD.THRUST] == 0.0) and np.all(cs[:, CS.CMD + CMD.ARMED] == 0.0)
    assert evn[0] == 0
    control_tick(cs, cp, st.tp, mp, mp[MP.T_ARM], 0.005, ev, evn)
    assert np.all(cs[:, CS.PHASE] == PH_ARMED)
    idle = mp[MP.IDLE_FRAC] * cp[:, CP.MASS] * cp[:, CP.G]
    assert np.array_equal(cs[:, CS.CMD + CMD.THRUST], idle) and np.all(cs[:, CS.CMD + CMD.ARMED] == 1.0)
    assert np.array_equal(cs[:, CS.CMD + CMD.Q : CS.CMD + CMD.THRUST], np.tile([1.0, 0.0, 0.0, 0.0], (2, 1)))
    # one phase event per vehicle: (t, vehicle, EV_PHASE, new phase)
    assert evn[0] == 2 and ev[:2, EVR.CODE].tolist() == [EV_PHASE] * 2
    assert ev[:2, EVR.VALUE].tolist() == [PH_ARMED] * 2


def test_landing_ends_disarmed_once_on_the_floor(st):
    cs, ev, evn = fresh(st)
    mp = st.mp
    t = mp[MP.T_LAND] + 0.5
    cs[:, CS.PHASE] = PH_LAND
    cs[:, CS.OWN + CH.P + 2] = 0.5  # still in the air: keeps landing, armed
    control_tick(cs, st.cp, st.tp, mp, t, 0.005, ev, evn)
    assert np.all(cs[:, CS.PHASE] == PH_LAND) and np.all(cs[:, CS.CMD + CMD.ARMED] == 1.0)
    cs[:, CS.OWN + CH.P + 2] = 0.5 * LANDED_Z_M
    control_tick(cs, st.cp, st.tp, mp, t + 30.0, 0.005, ev, evn)  # reference below the floor
    assert np.all(cs[:, CS.PHASE] == PH_LANDED)
    assert np.all(cs[:, CS.CMD + CMD.THRUST] == 0.0) and np.all(cs[:, CS.CMD + CMD.ARMED] == 0.0)
    n = int(evn[0])
    control_tick(cs, st.cp, st.tp, mp, t + 31.0, 0.005, ev, evn)  # landed stays landed
    assert np.all(cs[:, CS.PHASE] == PH_LANDED) and evn[0] == n


def test_a_forced_land_from_the_pad_stays_on_the_ground(st):
    cs, ev, evn = fresh(st)
    mp = st.mp
    cs[:, CS.FORCE] = PH_LAND  # the supervisor lands everyone before take-off
    control_tick(cs, st.cp, st.tp, mp, mp[MP.T_ARM] + 0.1, 0.005, ev, evn)
    assert np.all(cs[:, CS.PHASE] == PH_LANDED) and np.all(cs[:, CS.CMD + CMD.ARMED] == 0.0)
    control_tick(cs, st.cp, st.tp, mp, mp[MP.T_FORM] + 1.0, 0.005, ev, evn)
    assert np.all(cs[:, CS.PHASE] == PH_LANDED)


def test_event_table_counts_overflow_without_failing():
    ev, evn = np.zeros((2, EVR.SIZE)), np.zeros(1, dtype=np.int64)
    for k in range(5):
        log_event(ev, evn, float(k), 1, EV_PHASE, 3.0)
    assert evn[0] == 5
    assert ev.tolist() == [[0.0, 1.0, EV_PHASE, 3.0], [1.0, 1.0, EV_PHASE, 3.0]]


def test_one_log_row_for_the_controllers_fields():
    """controller_log_row fills the fields both worlds' logs share from the controller state
    (the simulator's row adds its truth, the station's its measured attitude): the same
    values as the simulator's log of a run, and nothing else of the row."""
    from formflight.ground.mission import controller_log_row
    from formflight.log import LF, LOG
    from formflight.scenario import load_scenario, with_overrides
    from formflight.worlds.loop import CLK
    from formflight.worlds.sim import build_world

    sc = with_overrides(load_scenario("paper"), {"duration_s": 10.0, "settle_s": 1.0})
    world, info = build_world(sc, 3)
    world.advance(8.0)  # in formation
    k = int(world.clock[CLK.NLOG]) - 1  # the last row written
    t = float(world.log_t[k])
    shared = ("phase", "x_meas", "vx_est", "x_ref", "vx_ref", "ax_ff", "ax_cmd", "roll_cmd", "pitch_cmd")
    shared += ("thrust_cmd", "mocap_age", "sigma_x", "sigma_y")
    for i in range(len(info.names)):
        row = np.full(LOG.SIZE, np.nan)
        controller_log_row(world.cs, i, t, row)
        written = {f for f in LF if not np.isnan(row[LF[f]])}
        assert set(shared) <= written and not written & {"x", "vx", "roll", "armed", "ground"}
        for f in written:
            assert row[LF[f]] == world.log[k, i, LF[f]], f


def test_the_control_tick_with_the_filters_code_flies_the_same_where_nobody_filters(paper):
    # the two forms of the tick differ only by the filter's branch (pruned from the one
    # without it before compiling): chosen by whether any vehicle filters, and, with no
    # vehicle filtering, the same flight bit for bit
    from formflight.ground.avoidance import AVOID_CBF
    from formflight.scenario import with_overrides
    from formflight.worlds import loop
    from formflight.worlds.sim import build_world

    sc = with_overrides(paper, {"duration_s": 6.0, "settle_s": 1.0})
    plain, _ = build_world(sc, seed=3)
    assert control_tick_for(avoids(plain.cp)) is control_tick
    assert loop.stages(None, loop.avoids(plain.cp))[3] is control_tick
    cp = plain.cp.copy()
    cp[1, CP.AVOID] = AVOID_CBF
    assert control_tick_for(avoids(cp)) is control_tick_avoiding
    assert loop.stages(None, True)[3] is control_tick_avoiding
    other, _ = build_world(sc, seed=3)
    t_end = float(plain.mp[MP.T_LAND]) + 2.0
    plain.advance(t_end)
    arrays = (getattr(other, f) for f in loop.WORLD_FIELDS)
    loop.compiled_advance(other)(t_end, *loop.stages(None, True), *arrays)
    assert np.array_equal(plain.log, other.log) and np.array_equal(plain.cs, other.cs)
    assert plain.cs[1, CS.PHASE] >= PH_LAND  # the flight went through formation to the landing
