"""The simulated autopilot's MAVLink behaviour, in process (no flight needed)."""

import os
import threading
import time

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from formflight.link.mavlink import MavlinkVehicle, load_signing_key
from formflight.scenario import load_scenario
from formflight.sitl import SitlLab

_port = [41000 + (os.getpid() % 400) * 20]  # distinct per test process


def lab(**kw):
    _port[0] += 10
    lab = SitlLab(load_scenario("paper"), base_port=_port[0], mocap_port=_port[0] + 5, **kw)
    th = threading.Thread(target=lab.run, kwargs={"duration_s": 30.0}, daemon=True)
    th.start()
    return lab, th


def wait(cond, timeout=5.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return True
        time.sleep(0.02)
    return False


def gs(lab_, i=0, key=None):
    v = MavlinkVehicle(lab_.vehicles[i].name, f"udp:127.0.0.1:{lab_.vehicles[i].port}", signing_key=key)
    v.heartbeat()
    assert wait(lambda: (v.poll(), v.tm.t_heartbeat > 0)[1])
    return v


def test_arm_offboard_refusal_and_takeoff_by_attitude():
    lb, th = lab()
    try:
        v = gs(lb)
        v.arm(True)
        assert wait(lambda: (v.poll(), v.tm.armed)[1])
        v.set_offboard()  # no setpoint stream yet: PX4 refuses OFFBOARD (MAV_RESULT_DENIED = 2)
        assert wait(lambda: (v.poll(), any(a == (176, 2) for a in v.tm.acks))[1])
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.2:  # stream, then ask again
            v.send_attitude((1.0, 0.0, 0.0, 0.0), 0.0)
            time.sleep(0.02)
        v.set_offboard()
        assert wait(lambda: (v.poll(), any(a == (176, 0) for a in v.tm.acks))[1])
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:  # 56 % of max thrust (1.12 m g) for 1 s: it climbs
            v.send_attitude((1.0, 0.0, 0.0, 0.0), 0.56)
            v.poll()
            time.sleep(0.02)
        assert v.tm.position[2] > 0.2
        # the setpoints stop: after the failsafe time the vehicle lands itself and disarms
        assert wait(lambda: (v.poll(), not v.tm.armed)[1], timeout=20.0)
        assert v.tm.position[2] < 0.05
    finally:
        lb.stop()
        th.join(5)
        lb.close()


def test_position_target_is_tracked_by_the_onboard_loop():
    lb, th = lab()
    try:
        v = gs(lb)
        v.arm(True)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 6.0:
            v.send_position((1.0, 0.0, 1.0))
            if time.monotonic() - t0 > 1.1 and not any(a == (176, 0) for a in v.tm.acks):
                v.set_offboard()
            v.poll()
            time.sleep(0.02)
        assert np.allclose(v.tm.position, (1.0, 0.0, 1.0), atol=0.1)
    finally:
        lb.stop()
        th.join(5)
        lb.close()


def test_unsigned_commands_are_ignored_by_a_signing_vehicle(tmp_path):
    keyfile = tmp_path / "key"
    keyfile.write_text("a shared secret\n")
    key = load_signing_key(keyfile)
    lb, th = lab(signing_key=key)
    try:
        plain = gs(lb, key=None)  # signed heartbeats are still readable
        plain.arm(True)
        time.sleep(0.5)
        plain.poll()
        assert not plain.tm.armed and lb.vehicles[0].bad_data > 0
        signed = gs(lb, key=key)
        signed.arm(True)
        assert wait(lambda: (signed.poll(), signed.tm.armed)[1])
    finally:
        lb.stop()
        th.join(5)
        lb.close()
