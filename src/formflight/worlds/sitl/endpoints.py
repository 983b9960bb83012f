"""The emulated vehicles' MAVLink endpoints: a UDP server that answers the last sender of
valid MAVLink (as a vehicle on a radio does), or a pseudo-terminal that ``fly`` opens as a
serial port through pyserial."""

from __future__ import annotations

import contextlib
import os
import time
from typing import Any

from ...interfaces.link.mavlink import mavutil


def pty_link_class() -> Any:
    """A pymavlink ``mavfile`` on the master side of a pseudo-terminal: the vehicle's serial
    port, which ``fly`` opens as ``serial:/dev/pts/N:BAUD`` through pyserial like a radio's
    USB serial port. The slave side is kept open here, so the port survives the ground
    station closing and reopening it. No byte rate is imposed (use ``--radio`` for that)."""
    mu = mavutil()

    class _PtyLink(mu.mavfile):  # type: ignore[name-defined]  # pymavlink: no type stubs
        def __init__(self, source_system: int) -> None:
            import tty

            self.master, self._slave = os.openpty()
            tty.setraw(self._slave)
            tty.setraw(self.master)
            os.set_blocking(self.master, False)
            self.device = os.ttyname(self._slave)
            mu.mavfile.__init__(
                self, self.master, self.device, source_system=source_system, source_component=1
            )

        def recv(self, n: int | None = None) -> bytes:
            try:
                return os.read(self.master, n or 4096)
            except (BlockingIOError, OSError):
                return b""

        def write(self, buf: bytes) -> int:
            try:
                return os.write(self.master, buf)
            except (BlockingIOError, OSError):  # nobody reading and the buffer is full: dropped
                return 0

        def close(self) -> None:
            for fd in (self.master, self._slave):
                with contextlib.suppress(OSError):
                    os.close(fd)

    return _PtyLink


def udp_server_class() -> Any:
    """pymavlink's UDP server (``udpin:``) that also records the sender of the datagram it
    read last (``sender``): the lab answers only the last sender of valid MAVLink, where
    pymavlink's own server sends to every address it has heard from, garbage included."""
    mu = mavutil()

    class _UdpServer(mu.mavudp):  # type: ignore[name-defined]  # pymavlink: no type stubs
        sender: tuple | None = None

        def __init__(self, address: str, source_system: int, source_component: int) -> None:
            super().__init__(
                address, input=True, source_system=source_system, source_component=source_component
            )

        def recv(self, n: int | None = None) -> bytes | str:
            try:
                data, addr = self.port.recvfrom(65535)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                return ""
            self.sender = addr
            self.clients.add(addr)
            self.clients_last_alive[addr] = time.time()
            return data

    return _UdpServer
