"""The NatNet server drives the real motioncapture OptiTrack client on loopback."""

import itertools
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from formflight.interfaces.mocap.lab import MotionCaptureSource, parse_mocap_url, to_z_up

SERVER = r"""
import math, sys, time
from formflight.interfaces.mocap.natnet import NatNetServer
srv = NatNetServer(["leader", "follower1"], command_port=0, data_port=None)  # free ports
print("ready", srv.command_port, flush=True)
t0 = time.monotonic()
k = 0
while time.monotonic() - t0 < 120.0:
    srv.send_frame([((1.0, 0.0, 0.5), (1.0, 0.0, 0.0, 0.0), True),
                    ((0.0, -1.0, 0.5), (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)), k % 2 == 0)], k * 0.005)
    k += 1
    time.sleep(0.005)
"""


def test_real_client_reads_the_server():
    # motioncapture's connect() holds the GIL while it waits for the server's reply, so the
    # server runs in its own process (as formflight sitl does)
    proc = subprocess.Popen([sys.executable, "-c", SERVER], stdout=subprocess.PIPE, text=True)
    try:
        word, port = proc.stdout.readline().split()  # the server's chosen port
        assert word == "ready"
        src = MotionCaptureSource(
            f"optitrack://127.0.0.1:{port}?interface=127.0.0.1", ["leader", "follower1"]
        ).start()
        t0 = time.monotonic()
        got: list = []
        # until 200 frames of the leader have arrived (the follower is in every other one)
        while time.monotonic() - t0 < 60.0 and sum(s.name == "leader" for s in got) < 200:
            got += src.drain()
            time.sleep(0.05)
        assert src.error == "" and src.connected
        lead = [s for s in got if s.name == "leader"]
        fol = [s for s in got if s.name == "follower1"]
        assert np.allclose(lead[-1].position, (1.0, 0.0, 0.5), atol=1e-6)
        assert np.allclose(fol[-1].quaternion, (math.sqrt(0.5), 0, 0, math.sqrt(0.5)), atol=1e-6)
        # the follower is "occluded" every other frame: the client omits it then
        assert 0.3 < len(fol) / len(lead) < 0.7
        assert all(b.t >= a.t for a, b in itertools.pairwise(lead))  # host stamps, in order
        src.close()
    finally:
        proc.kill()
        proc.wait()


def test_url_parsing_and_axes():
    assert parse_mocap_url("vicon://10.0.0.5") == ("vicon", {"hostname": "10.0.0.5"}, "z-up")
    sysname, opts, axes = parse_mocap_url("optitrack://127.0.0.1:1510?interface=127.0.0.1&axes=y-up")
    assert sysname == "optitrack" and opts["port_command"] == "1510" and axes == "y-up"
    p, q = to_z_up((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), "y-up")
    assert np.allclose(p, (1.0, -3.0, 2.0)) and np.allclose(q, (1.0, 0, 0, 0))
    from formflight.errors import UserError

    with pytest.raises(UserError, match="expected vicon"):
        parse_mocap_url("webcam://x")


def test_the_data_port_is_free_and_outside_the_range_port_0_draws_from():
    """The data port the server names is bound later by the client: it must be one no other
    socket bound to port 0 (the suite's links, servers and clients) can be handed first."""
    import socket

    from formflight.interfaces.mocap.natnet import _ephemeral_ports, free_udp_port

    lo, hi = _ephemeral_ports()
    held = []
    try:
        for _ in range(20):  # each port named is free: bind it, and the next is another
            port = free_udp_port()
            assert 10000 <= port < lo
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", port))
            held.append(s)
        assert len({s.getsockname()[1] for s in held}) == 20
    finally:
        for s in held:
            s.close()


def test_in_lockstep_the_reader_gets_every_frame_the_lab_sent_stamped_in_lab_time():
    """A lockstep lab (``SitlLab(lockstep=True)``) and the real client: after each advance
    the reader has, or soon has, every frame the lab says it sent (``wait_frames``), and
    each sample carries the lab time of the step it was parsed in, not a host time."""
    import threading

    from formflight.clock import make_clock
    from formflight.scenario import load_scenario
    from formflight.worlds.sitl import SitlLab

    lab = SitlLab(load_scenario("paper"), base_port=0, mocap_port=0, estimator="onboard", lockstep=True)
    th = threading.Thread(target=lab.run, daemon=True)
    th.start()
    clock = make_clock(lab.clock_url)
    port = lab.natnet.command_port
    src = MotionCaptureSource(f"optitrack://127.0.0.1:{port}?interface=127.0.0.1", lab.st.names, clock=clock)
    try:
        src.start()
        t0 = time.monotonic()
        while not src.connected and not src.error and time.monotonic() - t0 < 60.0:
            src.wait(0.05)  # connected before the first step: no frame is sent before it listens
        assert src.connected, src.error
        stamps = set()
        for k in range(1, 101):
            clock.sleep_until(k / 200)
            assert src.wait_frames(clock.frames_sent, timeout=30.0), (k, src.frames, clock.frames_sent)
            got = src.drain()
            assert {s.name for s in got} == set(lab.st.names)  # one frame a step, every body
            stamps |= {s.t for s in got}
            assert all(s.t == clock.now() for s in got)
        assert src.frames == clock.frames_sent == 100
        assert len(stamps) == 100 and src.last_seen("leader") == 0.5
        assert not src.wait_frames(clock.frames_sent + 1, timeout=0.2)  # nothing more without a step
    finally:
        src.close()
        clock.stop()
        th.join(10)
        lab.close()
