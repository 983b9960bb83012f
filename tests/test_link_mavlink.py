"""The ground station's MAVLink link: URLs, byte budget, robust parsing, which system it follows."""

import socket
import time

import pytest

from formflight.errors import UserError
from formflight.interfaces.link.mavlink import MSG_BYTES, MavlinkVehicle, link_budget, mavutil, parse_link


def test_parse_link_forms_and_errors():
    assert parse_link("udp:127.0.0.1:14541") == ("udpout:127.0.0.1:14541", None, "udp")
    assert parse_link("udpout:127.0.0.1:14581") == ("udpout:127.0.0.1:14581", None, "udp")
    assert parse_link("udpin:0.0.0.0:14540") == ("udpin:0.0.0.0:14540", None, "udp")
    assert parse_link("udp:10.0.0.2:14550?baud=57600") == ("udpout:10.0.0.2:14550", 57600, "udp")
    assert parse_link("tcp:localhost:5760") == ("tcp:localhost:5760", None, "tcp")
    assert parse_link("serial:/dev/ttyUSB0:57600") == ("/dev/ttyUSB0", 57600, "serial")
    for bad in ("udp:host", "serial:/dev/ttyUSB0", "udp:h:port", "xbee:/dev/x:1", "udp:h:1?rate=5"):
        with pytest.raises(UserError, match="link"):
            parse_link(bad)


def test_link_budget_counts_bytes_per_second():
    need, cap = link_budget(50.0, 30.0, 57600)
    assert cap == 5760.0
    assert need == 50 * MSG_BYTES["SET_ATTITUDE_TARGET"] + 30 * MSG_BYTES["VISION_POSITION_ESTIMATE"] + 21
    assert link_budget(50.0, 30.0, None)[1] == float("inf")


class FakeAutopilot:
    """A UDP socket that answers the station like a vehicle's endpoint."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))  # a free port, read back
        self.sock.settimeout(60.0)
        self.url = f"udp:127.0.0.1:{self.sock.getsockname()[1]}"
        self.peer = None

    def learn_peer(self) -> None:
        _, self.peer = self.sock.recvfrom(4096)

    def frame(self, msg, sysid: int = 1) -> bytes:
        mav = mavutil().mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        return bytes(msg.pack(mav))

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.peer)


def heartbeat(armed: bool = False):
    mu = mavutil().mavlink
    return mu.MAVLink_heartbeat_message(
        mu.MAV_TYPE_QUADROTOR, mu.MAV_AUTOPILOT_PX4, 128 if armed else 0, 0, mu.MAV_STATE_STANDBY, 3
    )


def poll_until(v: MavlinkVehicle, cond, timeout: float = 60.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v.poll()
        if cond():
            return True
        time.sleep(0.01)
    return False


def linked() -> tuple[FakeAutopilot, MavlinkVehicle]:
    """A fake autopilot and a station link to it that has spoken first (UDP: the autopilot
    learns where to answer)."""
    ap = FakeAutopilot()
    v = MavlinkVehicle("leader", ap.url)
    v.heartbeat()
    ap.learn_peer()
    return ap, v


def test_a_truncated_datagram_does_not_swallow_the_next_one():
    ap, v = linked()
    good = ap.frame(heartbeat())
    ap.send(good[:5])  # a frame header promising bytes that never come in this datagram
    ap.send(bytes([0xFE, 200, 0, 1, 1, 0]) + b"\0" * 9)  # a MAVLink 1 frame whose length lies
    ap.send(good)
    assert poll_until(v, lambda: v.tm.t_heartbeat > 0)
    assert v.autopilot == (1, 1)


def test_the_link_follows_the_first_autopilot_and_ignores_other_systems():
    ap, v = linked()
    mu = mavutil().mavlink
    gcs = mu.MAVLink_heartbeat_message(mu.MAV_TYPE_GCS, mu.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    ap.send(ap.frame(gcs, sysid=250))  # another ground station: never taken for the vehicle
    ap.send(ap.frame(heartbeat(armed=False), sysid=1))
    assert poll_until(v, lambda: v.autopilot is not None)
    assert v.autopilot == (1, 1) and v.target == 1
    assert v.tm.foreign == 0  # what came before the autopilot's heartbeat is not counted
    ap.send(ap.frame(heartbeat(armed=True), sysid=7))  # a stray vehicle claims to be armed
    ap.send(ap.frame(gcs, sysid=250))
    assert poll_until(v, lambda: v.tm.foreign >= 2)
    assert v.target == 1 and not v.tm.armed


def test_tcp_link_reads_telemetry_and_sends_commands():
    """``tcp:HOST:PORT`` (e.g. ArduPilot's SITL serial port 0 on 5760): the station connects,
    follows the autopilot's heartbeat through the stream parser and its commands arrive."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(60.0)
    port = server.getsockname()[1]
    v = MavlinkVehicle("leader", f"tcp:127.0.0.1:{port}", dialect="ardupilot")
    conn, _ = server.accept()
    conn.settimeout(60.0)
    try:
        mav = mavutil().mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        hb = heartbeat(armed=True).pack(mav)
        conn.sendall(hb[:7])  # a frame split across TCP segments still parses
        conn.sendall(hb[7:] + b"\x00garbage\xfd" + heartbeat(armed=True).pack(mav))
        assert poll_until(v, lambda: v.tm.t_heartbeat > 0 and v.tm.armed)
        assert v.autopilot == (1, 1) and v.kind == "tcp"
        v.arm(False)
        parser = mavutil().mavlink.MAVLink(None)
        got = []
        t0 = time.monotonic()
        while not got and time.monotonic() - t0 < 60.0:
            got = [m for m in (parser.parse_buffer(conn.recv(4096)) or []) if m.get_type() == "COMMAND_LONG"]
        assert got and int(got[0].command) == 400 and got[0].param1 == 0.0 and got[0].target_system == 1
    finally:
        v.close()
        conn.close()
        server.close()


def test_udpin_link_listens_and_answers_the_vehicle():
    """``udpin:`` (PX4's SITL sends its offboard stream to 14540 + N): the station binds the
    port, the vehicle speaks first, and the station's commands go back to its address."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # a free port for the station to listen on
    v = MavlinkVehicle("leader", f"udpin:127.0.0.1:{port}")
    ap = FakeAutopilot()
    try:
        ap.peer = ("127.0.0.1", port)
        ap.send(ap.frame(heartbeat(armed=False)))
        assert poll_until(v, lambda: v.tm.t_heartbeat > 0)
        v.arm(True)
        data, addr = ap.sock.recvfrom(4096)
        assert addr == ("127.0.0.1", port)
        msgs = mavutil().mavlink.MAVLink(None).parse_buffer(data) or []
        assert [int(m.command) for m in msgs if m.get_type() == "COMMAND_LONG"] == [400]
    finally:
        v.close()


def test_a_refused_command_is_recorded_with_the_autopilots_reason():
    ap, v = linked()
    mu = mavutil().mavlink
    ap.send(ap.frame(heartbeat()))
    assert poll_until(v, lambda: v.autopilot is not None)
    v.arm(False)
    ap.send(
        ap.frame(mu.MAVLink_statustext_message(mu.MAV_SEVERITY_CRITICAL, b"Disarming denied: not landed"))
    )
    ap.send(ap.frame(mu.MAVLink_command_ack_message(400, mu.MAV_RESULT_TEMPORARILY_REJECTED)))
    assert poll_until(v, lambda: v.tm.refusals)
    assert v.tm.refusals[0][1:] == ("disarm", "TEMPORARILY_REJECTED", "Disarming denied: not landed")
    v.set_offboard()
    ap.send(ap.frame(mu.MAVLink_statustext_message(mu.MAV_SEVERITY_INFO, b"just chatting")))
    ap.send(ap.frame(mu.MAVLink_command_ack_message(176, mu.MAV_RESULT_DENIED)))
    assert poll_until(v, lambda: len(v.tm.refusals) == 2)
    # an informational text is not a reason: the newest warning-or-worse text of the last
    # 2 s is (here still the critical one)
    assert v.tm.refusals[1][1:] == ("mode OFFBOARD", "DENIED", "Disarming denied: not landed")
    ap.send(ap.frame(mu.MAVLink_command_ack_message(176, mu.MAV_RESULT_ACCEPTED)))
    assert poll_until(v, lambda: (176, 0) in v.tm.acks) and len(v.tm.refusals) == 2
