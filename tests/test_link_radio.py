import socket
import time

import pytest

from formflight.errors import UserError
from formflight.link.radio import RadioRelay, parse_radio


def test_parse_radio():
    r = parse_radio("57600,10,0.01")
    assert (r.baud, r.latency_s, r.loss, r.bytes_per_s) == (57600, 0.01, 0.01, 5760.0)
    assert parse_radio("115200").latency_s == 0.0
    for bad in ("fast", "57600,-1", "57600,10,1.5", "1,2,3,4"):
        with pytest.raises(UserError, match="--radio"):
            parse_radio(bad)


def test_relay_limits_bytes_and_adds_latency():
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(3.0)
    relay = RadioRelay(parse_radio("9600,20"), 0, vehicle.getsockname()[1])  # 960 B/s
    try:
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        target = ("127.0.0.1", relay.outer.getsockname()[1])
        t0 = time.monotonic()
        for _ in range(10):
            gcs.sendto(b"x" * 48, target)  # 480 B: 0.5 s of air time
        got = [vehicle.recvfrom(100) for _ in range(10)]
        took = time.monotonic() - t0
        assert all(len(d) == 48 for d, _ in got)
        assert 0.45 < took < 1.2  # 480 B at 960 B/s + 20 ms, on a busy machine
        # the reply goes back to the ground station's address through the relay
        vehicle.sendto(b"ack", got[0][1])
        gcs.settimeout(3.0)
        assert gcs.recvfrom(10)[0] == b"ack"
    finally:
        relay.close()


def test_relay_drops_with_the_given_probability():
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    relay = RadioRelay(parse_radio("1000000,0,0.3"), 0, vehicle.getsockname()[1], seed=3)
    try:
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for k in range(2000):
            gcs.sendto(b"y", ("127.0.0.1", relay.outer.getsockname()[1]))
            if k % 50 == 0:
                time.sleep(0.002)  # do not overflow the socket buffer: count what the radio saw
        time.sleep(0.5)
        seen = relay.dropped["up"] + relay.delivered["up"]
        assert seen > 1000 and 0.25 < relay.dropped["up"] / seen < 0.35
    finally:
        relay.close()
