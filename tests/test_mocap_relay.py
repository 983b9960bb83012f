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
