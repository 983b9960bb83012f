"""The station's clock (formflight.clock): the wall clock, and lockstep with a simulated lab
(``SitlLab(..., lockstep=True)``, ``formflight sitl --lockstep``). Nothing here waits on the
wall clock for the lab: every lockstep wait is for the lab's reply."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from formflight.clock import REPLY, REQUEST, LockstepClock, RealClock, make_clock
from formflight.errors import UserError
from formflight.interfaces.link.protocol import mavutil as _mavutil
from formflight.scenario import load_scenario
from formflight.worlds.sitl import SitlLab

mavutil = _mavutil()  # MAVLink 2, as every formflight link (pymavlink picks it at its first import)

MAV_CMD_ARM, MAV_CMD_SET_MODE, PX4_OFFBOARD = 400, 176, 6


@pytest.mark.parametrize("url", [None, "", "real", " real "])
def test_no_clock_or_real_is_the_wall_clock(url):
    c = make_clock(url)
    assert isinstance(c, RealClock) and not c.lockstep


def test_a_lockstep_url_names_the_lab():
    c = make_clock("lockstep://127.0.0.1:5599")
    try:
        assert isinstance(c, LockstepClock) and c.lockstep
        assert c.address == ("127.0.0.1", 5599) and c.url == "lockstep://127.0.0.1:5599"
        assert c.now() == 0.0 and c.frames_sent == 0
    finally:
        c.close()


@pytest.mark.parametrize(
    "url",
    [
        "lockstep://127.0.0.1",  # no port
        "lockstep://:5599",  # no host
        "lockstep://127.0.0.1:99999",  # not a port
        "lockstep://127.0.0.1:port",
        "lockstep://127.0.0.1:5599/lab",
        "lockstep://127.0.0.1:5599?x=1",
        "udp://127.0.0.1:5599",
        "127.0.0.1:5599",
        "lockstep://10.0.0.5:5599",  # lockstep relies on loopback delivery
    ],
)
def test_bad_clock_urls_name_the_option_the_value_and_the_form(url):
    with pytest.raises(UserError, match=r"--clock = .*" + re.escape(repr(url)[1:-1])) as exc:
        make_clock(url)
    assert "lockstep://" in str(exc.value)


def test_the_real_clock_sleeps_until_a_time_and_not_before():
    c = RealClock()
    t0 = c.now()
    assert abs(t0 - time.monotonic()) < 0.1
    c.sleep_until(t0 + 0.02)
    assert c.now() >= t0 + 0.02
    t1 = c.now()
    c.sleep_until(t1 - 1.0)  # in the past: at once
    assert c.now() - t1 < 0.5


def test_a_lab_that_does_not_answer_is_named():
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))  # a socket that reads nothing and answers nothing
    port = silent.getsockname()[1]
    c = LockstepClock("127.0.0.1", port, timeout_s=0.3)
    try:
        with pytest.raises(UserError, match=rf"the lab at lockstep://127.0.0.1:{port} stopped answering"):
            c.sleep_until(1.0)
    finally:
        c.close()
        silent.close()
    gone = LockstepClock("127.0.0.1", port, timeout_s=30.0)  # nobody on the port now: refused
    try:
        t0 = time.monotonic()
        with pytest.raises(UserError, match="stopped answering"):
            gone.sleep_until(1.0)
        assert time.monotonic() - t0 < 10.0
    finally:
        gone.close()


class LockstepLab:
    """A lockstep lab serving in a thread of this process, and a station's clock for it."""

    def __init__(self, seed: int = 0, **kw: object) -> None:
        self.lab = SitlLab(
            load_scenario("paper"),
            base_port=0,
            mocap_port=0,
            seed=seed,
            lockstep=True,
            **{"estimator": "onboard", **kw},
        )
        self.thread = threading.Thread(target=self.lab.run, daemon=True)
        self.thread.start()
        assert self.lab.clock_url is not None
        self.clock = make_clock(self.lab.clock_url)
        assert isinstance(self.clock, LockstepClock)

    def gcs(self, i: int = 0):
        """A raw MAVLink ground station (system 255) on vehicle ``i``'s endpoint."""
        port = self.lab.vehicles[i].port
        return mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)

    def close(self) -> None:
        self.clock.stop()
        self.thread.join(10)
        assert not self.thread.is_alive()
        self.clock.close()
        self.lab.close()

    def __enter__(self) -> LockstepLab:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def test_an_advance_returns_with_the_lab_there_and_the_mocap_frames_sent():
    with LockstepLab() as ls:
        lab, clock = ls.lab, ls.clock
        rate, latency = lab.mocap.rate_hz, lab.sc.mocap.latency_s
        for t in (0.5, 0.5, 1.0, 3.25):  # (the same time twice: nothing moves)
            clock.sleep_until(t)
            assert clock.now() == t == lab.t_lab
            assert clock.frames_sent == lab.mocap.frames_sent
            # a frame every 1/rate from lab time 0, each sent `latency` after its capture
            assert clock.frames_sent == int(np.floor((t - latency) * rate + 1e-6)) + 1
        clock.sleep_until(1.0)  # in the past: the lab stays where it is
        assert clock.now() == 3.25 == lab.t_lab


def test_a_command_sent_before_an_advance_is_handled_in_it_and_answered_before_the_reply():
    with LockstepLab() as ls:
        lab, clock = ls.lab, ls.clock
        clock.sleep_until(0.5)
        gcs = ls.gcs()
        gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        gcs.mav.command_long_send(1, 1, MAV_CMD_ARM, 0, 1.0, 0, 0, 0, 0, 0, 0)
        assert not lab.vehicles[0].armed
        clock.sleep_until(0.505)
        v = lab.vehicles[0]
        assert v.armed and v.last_gcs == 0.5  # handled at the lab's time when it was sent
        # loopback delivers synchronously: the answer is already in the station's socket
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=False)
        assert ack is not None and ack.command == MAV_CMD_ARM and ack.result == 0


def scripted_flight(seed: int) -> tuple[list[tuple], np.ndarray, int]:
    """A station in lockstep: heartbeat, arm, a second of attitude setpoints (50 Hz),
    OFFBOARD, then 56 % thrust for a second, in 5 ms steps. Returns the vehicle's LOCAL_POSITION_NED
    telemetry (time_boot_ms, x, y, z, vx, vy, vz; NED), its true state at the end and the
    mocap frames the lab sent."""
    with LockstepLab(seed=seed) as ls:
        gcs = ls.gcs()
        ml = mavutil.mavlink
        tel = []
        for k in range(400):
            if k % 200 == 0:
                gcs.mav.heartbeat_send(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            if k == 0:
                gcs.mav.command_long_send(1, 1, MAV_CMD_ARM, 0, 1.0, 0, 0, 0, 0, 0, 0)
            if k == 200:
                gcs.mav.command_long_send(1, 1, MAV_CMD_SET_MODE, 0, 1.0, PX4_OFFBOARD, 0, 0, 0, 0, 0)
            if k % 4 == 0:  # setpoints at 50 Hz, as the station sends them
                thrust = 0.56 if k > 200 else 0.0
                gcs.mav.set_attitude_target_send(k * 5, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, thrust)
            ls.clock.sleep_until((k + 1) * 0.005)
            while (m := gcs.recv_match(blocking=False)) is not None:
                if m.get_type() == "LOCAL_POSITION_NED":
                    tel.append((m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz))
        return tel, ls.lab.x.copy(), ls.lab.mocap.frames_sent


def test_two_identical_lockstep_runs_fly_the_same_bit_for_bit():
    tel1, x1, f1 = scripted_flight(seed=3)
    tel2, x2, f2 = scripted_flight(seed=3)
    assert len(tel1) > 50  # telemetry streamed throughout
    assert tel1[-1][3] < -0.1  # it climbed (NED z is down)
    assert tel1 == tel2 and f1 == f2
    assert np.array_equal(x1, x2)


def test_the_lab_ends_when_no_request_comes():
    lab = SitlLab(load_scenario("paper"), base_port=0, mocap_port=0, lockstep=True)
    try:
        th = threading.Thread(target=lab.run_lockstep, kwargs={"idle_timeout_s": 0.3}, daemon=True)
        th.start()
        th.join(30)
        assert not th.is_alive() and lab.ended == "idle"
    finally:
        lab.close()


def test_lockstep_refuses_links_that_do_not_deliver_synchronously():
    with pytest.raises(UserError, match="--lockstep and --serial"):
        SitlLab(load_scenario("paper"), base_port=0, mocap_port=0, lockstep=True, serial=True)


def test_a_malformed_request_gets_a_bad_status():
    lab = SitlLab(load_scenario("paper"), base_port=0, mocap_port=0, lockstep=True)
    try:
        th = threading.Thread(target=lab.run_lockstep, kwargs={"idle_timeout_s": 30.0}, daemon=True)
        th.start()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.settimeout(30.0)
        s.sendto(b"hello", ("127.0.0.1", lab.lockstep.port))
        status = REPLY.unpack(s.recv(256))[2]
        assert status == 2  # ST_BAD
        s.sendto(REQUEST.pack(b"FFLS", 1, 2, 0, 7, 0.0), ("127.0.0.1", lab.lockstep.port))  # stop
        reply = REPLY.unpack(s.recv(256))
        assert reply[2] == 1 and reply[4] == 7  # ST_ENDED, the request's number
        th.join(10)
        assert lab.ended == "stop request"
        s.close()
    finally:
        lab.stop()
        lab.close()


def test_sitl_lockstep_prints_its_clock_and_a_station_drives_it():
    """``formflight sitl --lockstep`` as a user runs it: the printed ``--clock`` line is what
    ``fly --clock`` takes; the lab steps only when asked, and a stop request ends it."""
    cmd = [sys.executable, "-m", "formflight.cli", "sitl", "paper", "--mavlink-base-port", "0"]
    cmd += ["--mocap-port", "0", "--lockstep", "--duration", "600"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if "ready" in line:
                break
        url = next(ln.split()[1] for ln in lines if ln.strip().startswith("--clock "))
        assert url.startswith("lockstep://127.0.0.1:"), "".join(lines)
        clock = make_clock(url)
        clock.sleep_until(2.0)
        assert clock.now() == 2.0 and clock.frames_sent == 400
        clock.stop()
        clock.close()
        out = proc.communicate(timeout=60)[0]
        assert proc.returncode == 0
        assert "sitl stopped at lab time 2.000 s (lockstep: 2 steps; stop request; 400 mocap frames" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
