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
