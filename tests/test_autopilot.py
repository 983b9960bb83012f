"""The simulated autopilot (autopilot.py): setpoints in, motor thrusts out; the link-loss
failsafe; disarming."""

import math

import numpy as np
import pytest

from formflight.events import EV_FAILSAFE, EV_VEHICLE_DISARMED
from formflight.vehicle.airframe import VP
from formflight.vehicle.autopilot import OP, SP, autopilot_events, autopilot_tick
from formflight.vehicle.dynamics import X, euler_to_quat
from formflight.worlds.loop import push_setpoint
from formflight.worlds.packing import setup
from formflight.worlds.state import new_state

DT = 0.002
LEVEL = (1.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def st(paper):
    return setup(paper)


def rig(st, on_ground=False, yaw=0.0):
    """Every vehicle at rest, level with heading ``yaw`` [rad], and empty link rings."""
    s = new_state(st, events=16)
    s.x[:, X.Q : X.Q + 4] = euler_to_quat(0.0, 0.0, yaw)
    s.x[:, X.GROUND] = 1.0 if on_ground else 0.0
    return dict(x=s.x, sp=s.sp, fcmd=s.fcmd, lring=s.lring, lcount=s.lcount, ev=s.ev, evn=s.evn)


def tick(st, r, t):
    """One onboard tick, then its events logged, as the loop does."""
    if autopilot_tick(r["x"], st.vp, st.op, r["sp"], r["fcmd"], r["lring"], r["lcount"], t, DT):
        autopilot_events(r["sp"], t, r["ev"], r["evn"])


def events(r):
    return [tuple(e) for e in r["ev"][: int(r["evn"][0])]]


def test_level_setpoint_at_rest_splits_the_thrust_evenly(st):
    r = rig(st)
    for i in range(len(st.names)):
        push_setpoint(r["lring"], r["lcount"], i, 0.0, LEVEL, 6.0, True)
    tick(st, r, 0.0)
    assert np.allclose(r["fcmd"], 1.5, atol=1e-12)  # no attitude error: no torque, T/4 each
    assert np.all(r["sp"][:, SP.ARMED] == 1.0) and events(r) == []


def test_disarmed_means_motors_off(st):
    r = rig(st)
    push_setpoint(r["lring"], r["lcount"], 0, 0.0, LEVEL, 6.0, False)
    tick(st, r, 0.0)
    assert np.all(r["fcmd"] == 0.0)


def test_link_silence_in_the_air_holds_level_at_failsafe_thrust_then_disarms_on_the_floor(st):
    yaw = 0.7
    r = rig(st, yaw=yaw)
    push_setpoint(r["lring"], r["lcount"], 0, 0.0, euler_to_quat(0.2, 0.0, 0.0), 6.0, True)
    tick(st, r, 0.0)
    limit = st.op[0, OP.FAILSAFE_S]
    tick(st, r, limit - 0.01)  # still within the limit: no failsafe yet
    assert r["sp"][0, SP.FAILSAFE] == 0.0
    t = limit + 0.01
    tick(st, r, t)
    assert events(r) == [(t, 0.0, EV_FAILSAFE, 1.0)]
    # it flies level at the present heading at the failsafe thrust: the same motor commands
    # as a twin with the same history that is sent exactly that setpoint
    hover = st.op[0, OP.FAILSAFE_THRUST] * st.vp[0, VP.MASS] * st.vp[0, VP.G]
    assert r["fcmd"][0].sum() == pytest.approx(hover, rel=1e-12)
    twin = rig(st, yaw=yaw)
    push_setpoint(twin["lring"], twin["lcount"], 0, 0.0, euler_to_quat(0.2, 0.0, 0.0), 6.0, True)
    tick(st, twin, 0.0)
    tick(st, twin, limit - 0.01)
    push_setpoint(twin["lring"], twin["lcount"], 0, t, euler_to_quat(0.0, 0.0, yaw), hover, True)
    tick(st, twin, t)
    assert twin["sp"][0, SP.FAILSAFE] == 0.0
    assert np.allclose(r["fcmd"][0], twin["fcmd"][0], rtol=0.0, atol=1e-12)
    # a late setpoint does not clear the failsafe while armed
    push_setpoint(r["lring"], r["lcount"], 0, t, euler_to_quat(0.2, 0.0, 0.0), 6.0, True)
    tick(st, r, t + DT)
    assert r["sp"][0, SP.FAILSAFE] == 1.0 and r["fcmd"][0].sum() == pytest.approx(hover, rel=1e-12)
    # touchdown: the autopilot disarms itself
    r["x"][0, X.GROUND] = 1.0
    tick(st, r, t + 2 * DT)
    assert r["sp"][0, SP.ARMED] == 0.0 and np.all(r["fcmd"][0] == 0.0)
    assert events(r)[-1] == (t + 2 * DT, 0.0, EV_VEHICLE_DISARMED, 1.0)
    assert not math.isnan(r["fcmd"].sum())


def test_ground_station_disarm_is_logged(st):
    r = rig(st, on_ground=True)
    push_setpoint(r["lring"], r["lcount"], 1, 0.0, LEVEL, 0.5, True)
    push_setpoint(r["lring"], r["lcount"], 1, 0.5, LEVEL, 0.0, False)
    tick(st, r, 0.0)
    assert r["sp"][1, SP.ARMED] == 1.0
    tick(st, r, 0.5)
    assert r["sp"][1, SP.ARMED] == 0.0
    assert events(r) == [(0.5, 1.0, EV_VEHICLE_DISARMED, 0.0)]


def test_the_attitude_setpoint_reaches_the_loop_att_delay_s_late(paper):
    """A transport delay (autopilot.att_delay_s): a tilted setpoint moves the motors only
    once it is that old; the default 0 acts at once and leaves the ring untouched."""
    from formflight.scenario import with_overrides

    delay = 0.1
    late = setup(with_overrides(paper, {"autopilot.att_delay_s": delay}))
    now = setup(paper)
    assert late.op[0, OP.ATT_DELAY] == delay and now.op[0, OP.ATT_DELAY] == 0.0
    tilt = euler_to_quat(0.2, 0.0, 0.0)
    spread = {}
    for name, st in (("late", late), ("now", now)):
        r = rig(st)
        push_setpoint(r["lring"], r["lcount"], 0, 0.0, LEVEL, 6.0, True)
        tick(st, r, 0.0)
        push_setpoint(r["lring"], r["lcount"], 0, DT, tilt, 6.0, True)
        rows = []
        for k in range(1, 60):
            tick(st, r, k * DT)
            rows.append(np.ptp(r["fcmd"][0]))  # a roll torque splits the motors
        spread[name] = np.array(rows)
        if name == "now":
            assert np.all(r["sp"][:, SP.QHEAD] == 0.0)  # no delay: the ring is not used
        else:
            assert r["sp"][0, SP.QHEAD] == 60.0
    n = round(delay / DT)  # 50 ticks
    assert spread["now"][0] > 0.01
    assert np.all(spread["late"][:n] < 1e-12) and spread["late"][n] > 0.01
    assert np.allclose(spread["late"][n : n + 6], spread["now"][:6], rtol=0, atol=1e-12)


def test_the_simulated_lab_flies_the_delay_too(paper):
    """The simulated lab steps the vehicles alone (worlds.loop.advance_vehicles, its
    setpoints pushed from MAVLink): with att_delay_s its vehicle rolls as the undelayed one
    does, that much later."""
    from formflight.scenario import with_overrides
    from formflight.vehicle.dynamics import quat_to_euler
    from formflight.worlds.loop import advance_vehicles
    from formflight.worlds.state import world_params

    rolls = {}
    for delay in (0.0, 0.1):
        sc = with_overrides(paper, {"autopilot.att_delay_s": delay})
        st = setup(sc)
        s = new_state(st, events=16, link_ring=64)
        s.x[:, X.GROUND] = 0.0  # in the air, level, hovering
        s.x[:, X.P + 2] = 1.0
        s.x[:, X.Q : X.Q + 4] = LEVEL
        hover = st.vp[0, VP.MASS] * st.vp[0, VP.G]
        gp = world_params(sc, st)
        args = (s.x, st.vp, st.op, s.sp, s.fcmd, s.lring, s.lcount, s.gusts, s.ev, s.evn, s.clock, s.tnow, gp)
        push_setpoint(s.lring, s.lcount, 0, 0.0, LEVEL, hover, True)
        advance_vehicles(0.2, *args)
        push_setpoint(s.lring, s.lcount, 0, 0.2, euler_to_quat(0.1, 0.0, 0.0), hover, True)
        out = []
        for k in range(1, 201):
            advance_vehicles(0.2 + k * 0.002, *args)
            out.append(quat_to_euler(*s.x[0, X.Q : X.Q + 4])[0])
        rolls[delay] = np.array(out)
    assert np.all(np.abs(rolls[0.1][:49]) < 1e-9) and rolls[0.0][49] > 0.01
    assert np.allclose(rolls[0.1][50:], rolls[0.0][:150], rtol=0, atol=1e-6)
