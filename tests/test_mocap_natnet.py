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
