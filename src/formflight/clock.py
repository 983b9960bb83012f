"""Time for the ground station: one clock object, real or lockstep.

A :class:`RealClock` is the wall clock (``time.monotonic``): a real lab, real firmware,
and ``formflight sitl`` in its default real-time mode. A :class:`LockstepClock` is the
station's side of a lockstep session with ``formflight sitl --lockstep``: simulated time
moves only when the station asks, so a loopback flight runs as fast as the two processes
compute and does the same thing on a busy machine as on an idle one (tests, fast
deterministic loopback flights). Real labs and real firmware always run in real time.

Lockstep protocol (one loopback UDP socket; the lab binds it, the station sends to it;
little-endian; every datagram is one message):

* request, station -> lab, :data:`REQUEST` (``<4sBBHId``, 20 bytes): magic ``b"FFLS"``,
  version u8 (:data:`VERSION`), op u8 (:data:`REQ_ADVANCE`: advance to ``t``;
  :data:`REQ_STOP`: end the session, ``t`` ignored), reserved u16 (0), seq u32 (the
  station's request number, echoed), ``t`` f64 [s, lab time] the time to advance to.
* reply, lab -> station, :data:`REPLY` (``<4sBBHIdQ``, 28 bytes): magic ``b"FFLS"``, version
  u8, status u8 (:data:`ST_OK`; :data:`ST_ENDED`: the lab's session is over, its
  ``--duration`` or a stop request; :data:`ST_BAD`: a request it could not read), reserved
  u16, seq u32 (the request's), ``t`` f64 [s, lab time] where the lab is now (the
  requested time, or the lab's time if that is later), frames u64: the mocap frames the lab
  has sent in total since it started.

On an advance the lab first reads every MAVLink datagram already in its sockets (handled at
its current time: what the station sent before asking), then steps its world to ``t``
exactly as its real-time loop would have over that span (the onboard control, the mocap
frames with their noise, latency, dropouts and faults, the telemetry that falls due), and
replies only after it has sent everything due up to ``t``. On Linux a datagram sent on
loopback is in the receiving socket's buffer when ``sendto`` returns, so when the reply
arrives every MAVLink message and NatNet frame sent before it is already waiting in the
station's sockets. The station then still has to wait for its mocap reader process (a
pipe away) to pass the frames on: ``mocap.wait_frames(clock.frames_sent, timeout)``.
"""

from __future__ import annotations

import select
import socket
import struct
import time
from abc import ABC, abstractmethod
from typing import ClassVar
from urllib.parse import urlparse

from .errors import UserError

MAGIC = b"FFLS"
VERSION = 1
REQ_ADVANCE, REQ_STOP = 1, 2
ST_OK, ST_ENDED, ST_BAD = 0, 1, 2
#: station -> lab: magic, version, op, reserved, seq, target time [s]
REQUEST = struct.Struct("<4sBBHId")
#: lab -> station: magic, version, status, reserved, seq, lab time [s], mocap frames sent
REPLY = struct.Struct("<4sBBHIdQ")
LOCKSTEP_TIMEOUT_S = 60.0  # wall time a step may take before the lab counts as gone [s]
_FORM = "lockstep://HOST:PORT (the line `formflight sitl --lockstep` prints), or none for real time"


class Clock(ABC):
    """The station's time source (abstract: :class:`RealClock`, :class:`LockstepClock`).
    ``now()`` [s] and ``sleep_until(t)`` [s] are on the same time axis (the wall clock's
    monotonic time, or the lab's simulated time); ``lockstep`` says which (a lockstep
    clock's time moves only through :meth:`sleep_until`)."""

    lockstep: ClassVar[bool] = False
    #: lockstep: the mocap frames the lab had sent in total by the time it last replied
    frames_sent: int = 0

    @abstractmethod
    def now(self) -> float:
        """The time now [s]."""

    @abstractmethod
    def sleep_until(self, t: float) -> None:
        """Return once the time is ``t`` [s] or later (at once if it already is)."""

    def stop(self) -> None:  # noqa: B027  (a hook: the wall clock has nothing to end)
        """End the session with what drives the clock (nothing to end for the wall clock)."""

    def close(self) -> None:  # noqa: B027  (a hook: the wall clock holds nothing)
        """Release what the clock holds (nothing for the wall clock)."""


class RealClock(Clock):
    """The wall clock: ``time.monotonic()`` [s] (system-wide on Linux and macOS, so the same
    axis as the mocap reader's host stamps)."""

    lockstep: ClassVar[bool] = False

    def now(self) -> float:
        """Monotonic wall time [s]."""
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        """Sleep until monotonic time ``t`` [s] (at once if it has passed)."""
        delay = t - time.monotonic()
        if delay > 0.0:
            time.sleep(delay)


class LockstepClock(Clock):
    """The station's side of a lockstep session with a lab at ``host:port`` (see the module
    docstring for the protocol).

    ``now()`` is the lab time [s] the lab last confirmed (0 before the first step);
    :attr:`frames_sent` the mocap frames the lab had sent by then (in total).
    ``sleep_until(t)`` asks the lab to advance to ``t`` and blocks until it replies, up to
    ``timeout_s`` of wall time; then it raises :class:`UserError` naming the lab.
    """

    lockstep: ClassVar[bool] = True

    def __init__(self, host: str, port: int, timeout_s: float = LOCKSTEP_TIMEOUT_S) -> None:
        self.address = (host, int(port))
        self.timeout_s = float(timeout_s)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # connected: only the lab's replies are read, and a lab that is gone shows at once
        # (ECONNREFUSED from the ICMP port-unreachable loopback returns)
        self._sock.connect(self.address)
        self._seq = 0
        self._t = 0.0
        #: mocap frames the lab had sent in total at :meth:`now` (from its last reply)
        self.frames_sent = 0
        #: the lab's session is over (its duration, or :meth:`stop`): time no longer moves
        self.ended = False
        self.steps = 0  # requests answered

    @property
    def url(self) -> str:
        """``lockstep://HOST:PORT`` of the lab."""
        return f"lockstep://{self.address[0]}:{self.address[1]}"

    def now(self) -> float:
        """The lab time [s] of the lab's last reply."""
        return self._t

    def sleep_until(self, t: float) -> None:
        """Advance the lab to lab time ``t`` [s] and return when it is there (with every
        MAVLink message and NatNet frame it sent on the way already in this host's
        sockets). A ``t`` at or before :meth:`now` moves no time, but the lab still handles
        what the station has sent (and answers it) before it replies. At once if the lab's
        session has ended.

        Raises:
            UserError: no reply within ``timeout_s`` of wall time.
        """
        if not self.ended:
            self._request(REQ_ADVANCE, t)

    def stop(self) -> None:
        """Tell the lab the session is over (it replies and exits)."""
        if not self.ended:
            self._request(REQ_STOP, self._t)

    def _request(self, op: int, t: float) -> None:
        """One request and its reply (replies to older requests are skipped)."""
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        msg = REQUEST.pack(MAGIC, VERSION, op, 0, self._seq, float(t))
        try:
            self._sock.send(msg)
        except OSError as exc:
            raise self._gone(f"cannot send to it: {exc}") from None
        deadline = time.monotonic() + self.timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0.0:
                raise self._gone(f"no reply within {self.timeout_s:g} s")
            ready, _, _ = select.select([self._sock], [], [], left)
            if not ready:
                continue
            try:
                data = self._sock.recv(256)
            except OSError as exc:  # (ECONNREFUSED: nobody listens on the lab's port)
                raise self._gone(str(exc)) from None
            if len(data) != REPLY.size:
                continue
            magic, version, status, _, seq, t_lab, frames = REPLY.unpack(data)
            if magic != MAGIC or version != VERSION or seq != self._seq:
                continue
            if status == ST_BAD:
                raise UserError(f"the lab at {self.url} could not read the station's request")
            self._t, self.frames_sent = float(t_lab), int(frames)
            self.ended = self.ended or status == ST_ENDED or op == REQ_STOP
            self.steps += 1
            return

    def _gone(self, why: str) -> UserError:
        return UserError(
            f"the lab at {self.url} stopped answering ({why}); is `formflight sitl --lockstep` running?"
        )

    def close(self) -> None:
        """Close the socket (the lab is not told: see :meth:`stop`)."""
        self._sock.close()


def make_clock(url: str | None) -> Clock:
    """The clock ``fly --clock`` names: None or "" or ``real``: the wall clock
    (:class:`RealClock`); ``lockstep://HOST:PORT``: a lockstep session with that lab.

    Raises:
        UserError: any other form, naming the value and the allowed forms.
    """
    if url is None or url.strip() in ("", "real"):
        return RealClock()
    u = urlparse(url.strip())
    if u.scheme != "lockstep" or u.path not in ("", "/") or u.query:
        raise UserError(f"--clock = {url!r}: expected {_FORM}")
    try:
        port = u.port
    except ValueError:
        port = None
    if not u.hostname or not port:
        raise UserError(f"--clock = {url!r}: needs a host and a port 1-65535; expected {_FORM}")
    if u.hostname != "localhost" and not u.hostname.startswith("127."):
        # the protocol relies on loopback delivering a datagram before sendto returns
        raise UserError(f"--clock = {url!r}: lockstep runs on one machine, HOST must be 127.0.0.1")
    try:
        return LockstepClock(u.hostname, port)
    except OSError as exc:  # (a host this machine cannot bind a socket toward)
        raise UserError(f"--clock = {url!r}: cannot open a socket toward {u.hostname} ({exc})") from None
