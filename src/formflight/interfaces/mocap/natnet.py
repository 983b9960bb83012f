"""A NatNet (OptiTrack) server on loopback, so the ground station reads a simulated lab
through the real ``motioncapture`` OptiTrack client, exactly as it reads Motive.

Protocol (NatNet 3.1, little-endian, as documented by the vendor): the client sends
NAT_CONNECT (0) to the command port and gets NAT_SERVERINFO (1) with the data port and a
multicast group; it asks NAT_REQUEST_MODELDEF (4) and gets NAT_MODELDEF (5) naming the rigid
bodies; frames are NAT_FRAMEOFDATA (7). The client binds to ``interface_ip:data_port``, so on
loopback the frames are sent by unicast to ``127.0.0.1:data_port``. A body that is occluded
is sent with its tracking-valid bit clear (the client then omits it, as Motive's does).
Positions in metres, z up (the lab's axes; Motive's y-up option is the client's concern).
"""

from __future__ import annotations

import contextlib
import random
import socket
import struct
import threading
from collections.abc import Sequence
from pathlib import Path

NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST_MODELDEF, NAT_MODELDEF, NAT_FRAMEOFDATA = 0, 1, 4, 5, 7
VERSION = (3, 1, 0, 0)
MULTICAST = (239, 255, 42, 99)


def server_info(data_port: int, clock_hz: int = 1_000_000) -> bytes:
    """NAT_SERVERINFO payload: app name, versions, clock, data port, multicast group."""
    body = (
        b"formflight-sitl".ljust(256, b"\0")
        + bytes([0, 1, 0, 0])
        + bytes(VERSION)
        + struct.pack("<QH?4B", clock_hz, data_port, True, *MULTICAST)
    )
    return struct.pack("<HH", NAT_SERVERINFO, len(body)) + body + b"\0"


def model_def(names: Sequence[str]) -> bytes:
    """NAT_MODELDEF with one rigid body per name (IDs 1..N, no offsets, no markers)."""
    body = struct.pack("<i", len(names))
    for k, name in enumerate(names):
        body += (
            struct.pack("<i", 1) + name.encode() + b"\0" + struct.pack("<iifffi", k + 1, -1, 0.0, 0.0, 0.0, 0)
        )
    return struct.pack("<HH", NAT_MODELDEF, len(body)) + body


def frame_of_data(
    frame: int, poses: Sequence[tuple[Sequence[float], Sequence[float], bool]], timestamp_s: float
) -> bytes:
    """NAT_FRAMEOFDATA: ``poses`` = (position [m] (3,), quaternion (w, x, y, z), valid)."""
    b = struct.pack("<iii", frame, 0, 0) + struct.pack("<i", len(poses))
    for k, (p, q, valid) in enumerate(poses):
        b += struct.pack("<i3f4ffh", k + 1, p[0], p[1], p[2], q[1], q[2], q[3], q[0], 0.0, 1 if valid else 0)
    ticks = int(timestamp_s * 1e6)
    b += struct.pack("<iiii", 0, 0, 0, 0)  # skeletons, labeled markers, force plates, devices
    b += struct.pack("<IIdQQQhi", 0, 0, timestamp_s, ticks, ticks, ticks, 0, 0)
    return struct.pack("<HH", NAT_FRAMEOFDATA, len(b)) + b


def _ephemeral_ports() -> tuple[int, int]:
    """The range the system draws ``bind(port 0)`` ports from (Linux's
    ``ip_local_port_range``; IANA's 49152-65535 where it cannot be read)."""
    try:
        lo, hi = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 49152, 65535


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free now, chosen below the system's ephemeral range. The NatNet
    client binds the data port itself, so the server can only name one; a port from the
    ephemeral range could be handed to any other socket bound to port 0 before the client
    binds it (a test suite binds many), while a port below the range is only ever taken by
    a program that names it. Checked free by binding it (and releasing it)."""
    lo = _ephemeral_ports()[0]
    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(10000, max(10001, lo))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # all taken: any free port
        s.bind((host, 0))
        return int(s.getsockname()[1])


class NatNetServer:
    """Answers NatNet commands on ``host:command_port`` and sends frames to
    ``host:data_port``. Call :meth:`send_frame` at the mocap rate; :meth:`close` to stop.
    ``command_port=0`` binds a free port; ``data_port=None`` picks a free one."""

    def __init__(
        self,
        names: Sequence[str],
        host: str = "127.0.0.1",
        command_port: int = 1510,
        data_port: int | None = 1511,
    ) -> None:
        self.names = list(names)
        self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._cmd.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._cmd.bind((host, command_port))
        if data_port is None:
            data_port = free_udp_port(host)
        #: the ports in use (``command_port=0`` binds a free one, read back here)
        self.host, self.command_port, self.data_port = host, self._cmd.getsockname()[1], data_port
        self._cmd.settimeout(0.2)
        self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._stop = threading.Event()
        self._frame = 0
        self._thread = threading.Thread(target=self._serve, name="natnet-commands", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self._cmd.recvfrom(4096)
            except (TimeoutError, OSError):
                continue
            if len(data) < 4:
                continue  # garbage: ignore
            mid = struct.unpack("<H", data[:2])[0]
            try:
                if mid == NAT_CONNECT:
                    self._cmd.sendto(server_info(self.data_port), addr)
                elif mid == NAT_REQUEST_MODELDEF:
                    self._cmd.sendto(model_def(self.names), addr)
            except OSError:
                continue

    def send_frame(
        self, poses: Sequence[tuple[Sequence[float], Sequence[float], bool]], timestamp_s: float
    ) -> None:
        """Send one frame (one pose per name, in order)."""
        self._frame += 1
        with contextlib.suppress(OSError):  # nobody listening yet
            self._data.sendto(frame_of_data(self._frame, poses, timestamp_s), (self.host, self.data_port))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._cmd.close()
        self._data.close()
