"""The vision relay of the mocap reader process (mocap/relay.py) and its control lines."""

import os
import socket
import sys

import pytest

from formflight.interfaces.mocap import lab
from formflight.interfaces.mocap.relay import relay_from_spec

LEVEL = (1.0, 0.0, 0.0, 0.0)


@pytest.fixture
def relay_to_a_socket():
    """A relay sending on a UDP socket of its own to a receiving socket (the "vehicle")."""
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    spec = {"rate_hz": 30.0, "links": [{"fd": tx.fileno(), "kind": "udp", "dest": None}, None]}
    relay = relay_from_spec({**spec, "max_speed_m_s": 12.0, "frame_dt": 0.005}, None)
    yield relay, rx
    rx.close()


def test_nothing_is_sent_before_the_vehicles_address_is_known(relay_to_a_socket):
    relay, rx = relay_to_a_socket
    for k in range(20):
        relay.frame(0.005 * k, 0, (0.0, 0.0, 0.0), LEVEL)
    assert relay.counts() == [0, 0]
    relay.set_dest(0, *rx.getsockname())
    for k in range(20, 220):  # one second at 200 Hz: 30 estimates
        relay.frame(0.005 * k, 0, (0.0, 0.0, 0.0), LEVEL)
    assert 29 <= relay.counts()[0] <= 31  # 30 Hz, on its own schedule
    rx.settimeout(5.0)
    assert len(rx.recv(1000)) == 48  # one VISION_POSITION_ESTIMATE per datagram (MAVLink 2)


def test_poses_read_in_a_burst_do_not_blind_the_jump_check(relay_to_a_socket):
    relay, rx = relay_to_a_socket
    relay.set_dest(0, *rx.getsockname())
    t = 0.0
    for k in range(100):  # 1 m/s along x
        t = 0.005 * k
        relay.frame(t, 0, (t, 0.0, 0.0), LEVEL)
    relay.frame(t + 1e-6, 0, (t + 0.005, 0.0, 0.0), LEVEL)  # stamped a microsecond apart
    n = relay.counts()[0]
    for k in range(1, 40):  # then a body that jumped 2 m and stays there: never relayed
        relay.frame(t + 0.005 * k, 0, (t + 2.0, 0.0, 0.0), LEVEL)
    assert relay.counts()[0] == n


def test_control_lines_that_arrive_together_are_all_read(monkeypatch):
    r, w = os.pipe()
    os.write(w, b'{"key": null}\n{"dest": [0, "127.0.0.1", 1]}\n{"dest": [1, "127.0.0.1", 2]}\n{"st')
    with os.fdopen(r, "r") as fake_stdin:
        monkeypatch.setattr(sys, "stdin", fake_stdin)
        monkeypatch.setattr(lab, "_control_buf", bytearray())
        got = lab._read_control(blocking_s=5.0)
        assert got == [{"key": None}, {"dest": [0, "127.0.0.1", 1]}, {"dest": [1, "127.0.0.1", 2]}]
        os.write(w, b'op": true}\n')  # the rest of a line split across writes
        assert lab._read_control(blocking_s=5.0) == [{"stop": True}]
        assert lab._read_control() == []
    os.close(w)


def _relay_pair(dialect: str):
    """A relay with one link of ``dialect`` whose autopilot (system 7) is a plain socket."""
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    link = {
        "fd": tx.fileno(),
        "kind": "udp",
        "dest": list(rx.getsockname()),
        "dialect": dialect,
        "target": [7, 1],
    }
    relay = relay_from_spec(
        {"rate_hz": 30.0, "links": [link], "max_speed_m_s": 12.0, "frame_dt": 0.005}, None
    )
    return relay, tx, rx


def _received(rx) -> list:
    """Every MAVLink message waiting on ``rx``."""
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None)
    out = []
    rx.settimeout(0.2)
    while True:
        try:
            data = rx.recv(4096)
        except TimeoutError:
            return out
        out += mav.parse_buffer(data) or []


def _heartbeat(armed: bool, custom_mode: int) -> bytes:
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None, srcSystem=7, srcComponent=1)
    return mav.heartbeat_encode(2, 12, 128 if armed else 0, custom_mode, 4).pack(mav)


def _fly_down(relay, rx, t: float, z: float, x: float = 0.05) -> float:
    """Poses of a vehicle coming down at 0.2 m/s to 2 cm, then 0.2 s on the floor; the reader
    polls the links after every frame. Returns the time reached [s]."""
    while z > 0.02 or t < 6.0:
        t += 0.005
        z = max(0.02, z - 0.001)
        relay.frame(t, 0, (x, 0.0, z), LEVEL)
        relay.poll_links()
    return t


def test_an_orphaned_relay_lands_an_ardupilot_vehicle_at_once():
    relay, tx, rx = _relay_pair("ardupilot")
    for k in range(10):  # flying at 1 m, 0.5 m/s along x
        relay.frame(0.005 * k, 0, (0.0025 * k, 0.0, 1.0), LEVEL)
    _received(rx)  # the vision so far
    relay.orphan()  # the station is gone
    cmds = [(m.command, m.param2) for m in _received(rx) if m.get_type() == "COMMAND_LONG"]
    assert cmds[:2] == [(176, 9.0), (21, 0.0)]  # DO_SET_MODE LAND (ArduCopter 9), then NAV_LAND
    # its heartbeat shows LAND: no more requests; vision goes on until it is disarmed
    rx.sendto(_heartbeat(True, 9), tx.getsockname())
    relay.poll_links()
    assert relay.links[0].landing and not relay.finished()
    for k in range(10, 60):
        relay.frame(0.005 * k, 0, (0.05, 0.0, 1.0 - 0.001 * k), LEVEL)
    got = _received(rx)
    assert any(m.get_type() == "VISION_POSITION_ESTIMATE" for m in got)
    assert not [m for m in got if m.get_type() == "COMMAND_LONG"]
    rx.sendto(_heartbeat(False, 9), tx.getsockname())
    relay.poll_links()
    assert relay.finished()


@pytest.fixture
def guided_descent(monkeypatch):
    """ArduCopter flown down in GUIDED first (the variant measured on its SITL build)."""
    from dataclasses import replace

    from formflight.interfaces.link import ardupilot, registry

    guided = replace(ardupilot.DIALECT, descends_by_position=True, relay_position_mode=ardupilot.GUIDED)
    assert (guided.relay_position_mode.main, guided.relay_position_mode.shows) == (4, 4)
    monkeypatch.setitem(registry.DIALECTS, "ardupilot", guided)


def test_an_orphaned_relay_flies_an_ardupilot_vehicle_down_in_guided(guided_descent):
    relay, tx, rx = _relay_pair("ardupilot")
    relay.frame(0.0, 0, (0.0, 0.0, 0.0), LEVEL)  # on its pad
    for k in range(1, 21):  # flying at 1 m
        relay.frame(0.005 * k, 0, (0.0025 * k, 0.0, min(1.0, 0.05 * k)), LEVEL)
    _received(rx)  # the vision so far
    relay.orphan()  # the station is gone: GUIDED (GUIDED_NOGPS ignores position targets)
    cmds = [(m.command, m.param2) for m in _received(rx) if m.get_type() == "COMMAND_LONG"]
    assert cmds == [(176, 4.0)]
    rx.sendto(_heartbeat(True, 4), tx.getsockname())  # its heartbeat shows GUIDED
    relay.poll_links()
    t = 0.1
    for _ in range(40):
        t += 0.005
        relay.frame(t, 0, (0.05, 0.0, 1.0), LEVEL)
        relay.poll_links()
    got = _received(rx)
    assert [m for m in got if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert any(m.get_type() == "VISION_POSITION_ESTIMATE" for m in got)  # vision goes on
    _fly_down(relay, rx, t, 1.0)
    cmds = [(m.command, m.param2) for m in _received(rx) if m.get_type() == "COMMAND_LONG"]
    assert cmds[:2] == [(176, 9.0), (21, 0.0)]  # on the floor: its LAND (ArduCopter 9), NAV_LAND
    rx.sendto(_heartbeat(True, 9), tx.getsockname())
    relay.poll_links()
    assert relay.links[0].landing and not relay.finished()
    rx.sendto(_heartbeat(False, 9), tx.getsockname())  # disarmed: nothing more
    relay.poll_links()
    assert relay.finished()


def test_an_orphaned_relay_lands_at_once_when_guided_never_shows(monkeypatch, guided_descent):
    from formflight.interfaces.mocap import relay as relay_mod

    monkeypatch.setattr(relay_mod, "POSITION_MODE_WAIT_S", -1.0)  # over as soon as it is asked
    relay, tx, rx = _relay_pair("ardupilot")
    for k in range(20):
        relay.frame(0.005 * k, 0, (0.0, 0.0, 1.0), LEVEL)
    relay.orphan()
    rx.sendto(_heartbeat(True, 20), tx.getsockname())  # still GUIDED_NOGPS: refused
    for k in range(20, 40):
        relay.frame(0.005 * k, 0, (0.0, 0.0, 1.0), LEVEL)
        relay.poll_links()
    cmds = [(m.command, m.param2) for m in _received(rx) if m.get_type() == "COMMAND_LONG"]
    assert (176, 9.0) in cmds and (21, 0.0) in cmds  # its own LAND, there and then


def test_an_orphaned_relay_flies_a_px4_vehicle_down_slowly_then_asks_for_land():
    from formflight.interfaces.mocap import relay as relay_mod

    relay, tx, rx = _relay_pair("px4")
    relay.frame(0.0, 0, (0.3, -0.2, 0.0), LEVEL)  # seen on its pad first
    for k in range(1, 20):
        relay.frame(0.005 * k, 0, (0.3, -0.2, min(1.0, 0.05 * k)), LEVEL)
    _received(rx)
    relay.orphan()
    assert not [m for m in _received(rx) if m.get_type() == "COMMAND_LONG"]  # no AUTO.LAND in the air
    t = 0.1
    for _ in range(40):  # 0.2 s of poses at 1 m: position targets where it was, coming down
        t += 0.005
        relay.frame(t, 0, (0.3, -0.2, 1.0), LEVEL)
    targets = [m for m in _received(rx) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert targets and all(m.type_mask == relay_mod.MASK_POSITION_YAW for m in targets)
    assert all(m.x == pytest.approx(-0.2, abs=1e-6) and m.y == pytest.approx(0.3, abs=1e-6) for m in targets)
    assert all(-1.0 - 1e-6 <= m.z <= 0.0 for m in targets)  # NED: at or below 1 m up, descending
    assert [m.z for m in targets] == sorted(m.z for m in targets)
    # down it comes (0.2 m/s), and on the floor for 0.1 s: AUTO.LAND for the last
    # centimetres (PX4: main 4, sub 6); the reader polls the links after every frame
    z = 1.0
    while z > 0.02 or t < 6.0:
        t += 0.005
        z = max(0.02, z - 0.001)
        relay.frame(t, 0, (0.3, -0.2, z), LEVEL)
        relay.poll_links()
    cmds = [(m.command, m.param2, m.param3) for m in _received(rx) if m.get_type() == "COMMAND_LONG"]
    assert cmds[:1] == [(176, 4.0, 6.0)]
