"""The lab's side of a lockstep session (``formflight sitl --lockstep``): the socket the
station's :class:`formflight.clock.LockstepClock` talks to, and the protocol's requests and
replies (the wire format is in :mod:`formflight.clock`).

The lab binds one loopback UDP socket on a free port and answers one request at a time:
each advance steps the lab's world to the requested lab time (``SitlLab.advance_to``, the
same step the real-time loop runs) before the reply goes out. Loopback delivery on Linux is
synchronous (a datagram is in the receiver's buffer when ``sendto`` returns), so everything
the lab sent while stepping is waiting in the station's sockets when the reply arrives.
"""

from __future__ import annotations

import contextlib
import select
import socket
from dataclasses import dataclass

from ...clock import MAGIC, REPLY, REQ_ADVANCE, REQ_STOP, REQUEST, ST_BAD, ST_ENDED, ST_OK, VERSION
from ...errors import UserError


@dataclass
class Request:
    """One station request: ``op`` (``REQ_ADVANCE``/``REQ_STOP``), its number ``seq`` and the
    lab time ``t`` [s] to advance to; ``addr`` the station's address (the reply's)."""

    op: int
    seq: int
    t: float
    addr: tuple


class LockstepServer:
    """The lab's lockstep socket on ``host`` (a free port: :attr:`port`)."""

    def __init__(self, host: str) -> None:
        self.host = host
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, 0))
        except OSError as exc:
            raise UserError(f"--lockstep: cannot open a UDP socket on {host} ({exc})") from None
        self.port = int(self.sock.getsockname()[1])
        self.requests = 0  # requests answered

    @property
    def url(self) -> str:
        """What ``fly --clock`` takes: ``lockstep://HOST:PORT``."""
        return f"lockstep://{self.host}:{self.port}"

    def next_request(self, wait_s: float) -> Request | None:
        """The next well-formed request, waiting up to ``wait_s`` [s, wall time] (None: none
        came). A malformed one is answered ``ST_BAD`` and skipped."""
        ready, _, _ = select.select([self.sock], [], [], wait_s)
        if not ready:
            return None
        try:
            data, addr = self.sock.recvfrom(256)
        except OSError:
            return None
        if len(data) != REQUEST.size:
            self._send(addr, ST_BAD, 0, 0.0, 0)
            return None
        magic, version, op, _, seq, t = REQUEST.unpack(data)
        if magic != MAGIC or version != VERSION or op not in (REQ_ADVANCE, REQ_STOP) or t != t:
            self._send(addr, ST_BAD, seq, 0.0, 0)
            return None
        return Request(op, seq, float(t), addr)

    def reply(self, req: Request, t_lab: float, frames_sent: int, ended: bool) -> None:
        """Answer ``req``: the lab is at ``t_lab`` [s] having sent ``frames_sent`` mocap frames
        in total; ``ended``: the session is over."""
        self.requests += 1
        self._send(req.addr, ST_ENDED if ended else ST_OK, req.seq, t_lab, frames_sent)

    def _send(self, addr: tuple, status: int, seq: int, t: float, frames: int) -> None:
        with contextlib.suppress(OSError):  # the station is gone: it will not ask again
            self.sock.sendto(REPLY.pack(MAGIC, VERSION, status, 0, seq, t, frames), addr)

    def close(self) -> None:
        self.sock.close()
