import socket
import time

import pytest

from formflight.errors import UserError
from formflight.interfaces.link.radio import RadioRelay, parse_radio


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
    vehicle.settimeout(60.0)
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
        assert took >= 0.5  # never faster than the air allows (a busy machine is only slower)
        # what the relay scheduled: each datagram leaves 48 B / 960 B/s after the one before
        # (they queue behind each other), plus 20 ms of latency after its air time
        sched = [s for s in relay.schedule if s[0] == "up"]
        assert len(sched) == 10
        due = [d for _, _, d in sched]
        assert due[0] == pytest.approx(sched[0][1] + 0.05 + 0.02, abs=1e-9)
        for a, b, (_, arrival, _) in zip(due, due[1:], sched[1:], strict=False):
            assert b == pytest.approx(max(a - 0.02, arrival) + 0.05 + 0.02, abs=1e-9)
        assert due[-1] - sched[0][1] >= 0.5 + 0.02 - 1e-9
        # the reply goes back to the ground station's address through the relay
        vehicle.sendto(b"ack", got[0][1])
        gcs.settimeout(60.0)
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

        def counted() -> int:
            return relay.dropped["up"] + relay.delivered["up"]

        # wait until the relay has handled everything that reached it (its count stops rising)
        last, t0 = -1, time.monotonic()
        while counted() != last and time.monotonic() - t0 < 60.0:
            last = counted()
            time.sleep(0.2)
        seen = counted()
        assert seen > 1000 and 0.25 < relay.dropped["up"] / seen < 0.35
    finally:
        relay.close()
