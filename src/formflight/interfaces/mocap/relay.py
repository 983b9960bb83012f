"""The vision relay: the mocap reader process forwards each body's pose to its vehicle as
VISION_POSITION_ESTIMATE itself, so that the stream outlives the ground station.

Why: in a mocap lab the station is each autopilot's only source of position (EKF2/EKF3 fuse
nothing else). If ``fly`` dies mid-flight the autopilot's own failsafe lands the vehicle,
and without vision that landing is blind (PX4 Descend, ArduCopter LAND without position:
level, drifting; measured on PX4 SITL: 2.78 m of drift, outside the arena). So the
reader process, which has the frames anyway, sends vision on the station's own links: the
link's file descriptor is inherited (``subprocess.Popen(pass_fds=...)``), so the vehicle
sees one peer (the same UDP source address, the same serial line). A UDP datagram, and a
``write()`` of one frame to a tty (Linux holds the tty's write lock for the call), are
never interleaved with the station's own messages.

While the station lives the relay only sends (the station reads the links). When the
station is gone (the reader's pipe breaks), the relay also reads each link and stops
sending to a vehicle once its HEARTBEAT says it is disarmed; it exits when every vehicle
is disarmed, or after ``linger_s`` (default :data:`LINGER_S`) whatever happens.

Poses pass :func:`formflight.interfaces.mocap.plausibility.implausible` first (the station's rule,
with the relay's own velocity from the last two poses); a body that is lost or implausible
gets no vision, as from the station. Messages are signed (link id 1: the station signs
with link id 0) when the station signs.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import time
from dataclasses import dataclass, field
from typing import Any

from ..link.frames import enu_to_ned, quat_enu_to_ned, quat_to_euler_frd
from .plausibility import implausible

LINGER_S = 60.0  # the longest the relay outlives the station [s]


@dataclass
class RelayLink:
    """One vehicle's link as the relay sees it."""

    fd: int
    kind: str  # "udp" (datagrams, to ``dest``) or "stream" (serial, TCP)
    dest: tuple[str, int] | None  # UDP: where the station sends (None until known)
    mav: Any = None  # pymavlink MAVLink encoder/decoder of this link
    sock: socket.socket | None = None
    next_t: float = -math.inf  # host time the next estimate is due [s]
    prev: tuple | None = None  # the last relayed pose (t, p, q)
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)  # estimated from vref [m/s]
    vref: tuple | None = None  # (t, p): the pose the velocity is differenced from
    sent: int = 0
    done: bool = False  # disarmed after the station died: nothing more is sent


@dataclass
class VisionRelay:
    """Relays poses to vehicles (see the module docstring).

    Args:
        rate_hz: estimates per second per vehicle (``fly --vision-rate``).
        links: per body index, its link (None: that body has none).
        key: MAVLink 2 signing secret (32 bytes), or None.
        linger_s: how long to go on after the station died [s].
        max_speed_m_s, frame_dt: the station's plausibility limits (its
            ``SafetyConfig.max_speed_m_s`` and mocap frame period [s]), passed in the spec.
    """

    rate_hz: float
    links: list[RelayLink | None]
    key: bytes | None = None
    linger_s: float = LINGER_S
    max_speed_m_s: float = 12.0
    frame_dt: float = 0.005
    orphaned_at: float | None = None
    _mu: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        from ..link.mavlink import mavutil

        self._mu = mavutil().mavlink
        for ln in self.links:
            if ln is None:
                continue
            ln.mav = self._mu.MAVLink(None, srcSystem=255, srcComponent=190)
            ln.mav.robust_parsing = True
            if self.key is not None:
                ln.mav.signing.secret_key = self.key
                ln.mav.signing.link_id = 1
                ln.mav.signing.sign_outgoing = True
                ln.mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
            if ln.kind == "udp":
                ln.sock = socket.socket(fileno=ln.fd)
                ln.sock.setblocking(False)

    def set_dest(self, index: int, host: str, port: int) -> None:
        """Where body ``index``'s UDP link sends (a ``udpin:`` link learns it from the vehicle)."""
        ln = self.links[index]
        if ln is not None:
            ln.dest = (host, int(port))

    def frame(self, t: float, index: int, p: tuple[float, float, float], q: tuple) -> None:
        """One body's pose at host time ``t`` [s]: relayed if plausible and due."""
        ln = self.links[index]
        if ln is None or ln.done or (ln.kind == "udp" and ln.dest is None):
            return
        if implausible(ln.prev, t, p, q, self.max_speed_m_s, self.frame_dt, ln.vel):
            return
        # the velocity for the next prediction, over at least four frame periods: frames read
        # in a burst carry host stamps microseconds apart, and differencing those would give
        # noise over nothing (a velocity that then rejects every pose after)
        if ln.vref is None:
            ln.vref = (t, p)
        elif t - ln.vref[0] >= 4.0 * self.frame_dt:
            dt, pr = t - ln.vref[0], ln.vref[1]
            ln.vel = ((p[0] - pr[0]) / dt, (p[1] - pr[1]) / dt, (p[2] - pr[2]) / dt)
            ln.vref = (t, p)
        ln.prev = (t, p, q)
        if t < ln.next_t:
            return
        ln.next_t = max(ln.next_t + 1.0 / self.rate_hz, t)  # on schedule, no burst after a gap
        x, y, z = enu_to_ned(p)
        roll, pitch, yaw = quat_to_euler_frd(quat_enu_to_ned(q))
        msg = self._mu.MAVLink_vision_position_estimate_message(
            int(t * 1e6), x, y, z, roll, pitch, yaw, [math.nan] + [0.0] * 20, 0
        )
        data = msg.pack(ln.mav)
        with contextlib.suppress(OSError):
            if ln.sock is not None and ln.dest is not None:
                ln.sock.sendto(data, ln.dest)
            else:
                os.write(ln.fd, data)
            ln.sent += 1

    def stop(self) -> None:
        """The station has finished: nothing more is sent."""
        for ln in self.links:
            if ln is not None:
                ln.done = True

    def orphan(self) -> None:
        """The station is gone: from now on read the links, and stop at disarm or linger."""
        if self.orphaned_at is None:
            self.orphaned_at = time.monotonic()
            for ln in self.links:
                if ln is not None and ln.sock is None:
                    os.set_blocking(ln.fd, False)

    def poll_links(self) -> None:
        """After :meth:`orphan`: read what the vehicles sent; a vehicle whose autopilot's
        HEARTBEAT says disarmed gets nothing more."""
        for ln in self.links:
            if ln is None or ln.done:
                continue
            while True:
                try:
                    data = ln.sock.recv(65536) if ln.sock is not None else os.read(ln.fd, 4096)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    ln.done = True
                    break
                if not data:
                    break
                try:
                    msgs = ln.mav.parse_buffer(data) or []
                except Exception:  # malformed or badly signed frames: skipped
                    msgs = []
                for m in msgs:
                    autopilot = (
                        m.get_type() == "HEARTBEAT" and int(m.autopilot) != self._mu.MAV_AUTOPILOT_INVALID
                    )
                    if autopilot and not m.base_mode & self._mu.MAV_MODE_FLAG_SAFETY_ARMED:
                        ln.done = True

    def finished(self) -> bool:
        """Orphaned, and every vehicle disarmed or ``linger_s`` over."""
        if self.orphaned_at is None:
            return False
        if time.monotonic() - self.orphaned_at > self.linger_s:
            return True
        return all(ln is None or ln.done for ln in self.links)

    def counts(self) -> list[int]:
        """Estimates sent so far, per body index."""
        return [0 if ln is None else ln.sent for ln in self.links]


def relay_from_spec(spec: dict, key: bytes | None) -> VisionRelay:
    """The relay the station asked for (``MotionCaptureSource.start(relay=...)``)."""
    links: list[RelayLink | None] = []
    for item in spec["links"]:
        if item is None:
            links.append(None)
            continue
        dest = item.get("dest")
        links.append(RelayLink(int(item["fd"]), item["kind"], (str(dest[0]), int(dest[1])) if dest else None))
    return VisionRelay(
        float(spec["rate_hz"]),
        links,
        key,
        float(spec.get("linger_s", LINGER_S)),
        float(spec["max_speed_m_s"]),
        float(spec["frame_dt"]),
    )
