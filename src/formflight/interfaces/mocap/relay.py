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
station is gone (the reader's pipe breaks: killed, crashed, or ended with vehicles still
armed), the relay at once lands each vehicle where it is, instead of leaving it on its last
setpoint until a firmware timeout (PX4 COM_OF_LOSS_T, ArduCopter GUID_TIMEOUT then
FS_GCS_TIMEOUT: 1.1-5.3 m of drift measured on both firmwares' software-in-the-loop builds):

- PX4 (its dialect ``descends_by_position``) is held where it was by position targets in OFFBOARD
  (SET_POSITION_TARGET_LOCAL_NED at :data:`SETPOINT_HZ`) whose height comes down at
  :data:`DESCENT_M_S`, and handed to its AUTO.LAND once it stands within :data:`FLOOR_DZ_M`
  of the height it took off from: its AUTO.LAND from the air touches down too fast
  (MPC_LAND_SPEED is at least 0.6 m/s; 0.38 m/s at contact measured);
- ArduCopter, and a vehicle whose autopilot the relay does not know, gets its own LAND at
  once (MAV_CMD_DO_SET_MODE to PX4 AUTO.LAND or ArduCopter LAND, and MAV_CMD_NAV_LAND),
  which holds position and descends at LAND_SPEED (30 cm/s with the lab guide's
  parameters). (The machinery to fly a dialect down in a position mode first, its
  ``relay_position_mode``, is there for one that needs a mode change.)

What each autopilot needs is its dialect's (:mod:`formflight.interfaces.link.dialect`): its
LAND mode and commands, whether it is flown down, in which mode.

A LAND request is repeated every :data:`LAND_REPEAT_S` until the vehicle's HEARTBEAT shows
it landing or disarmed. It keeps sending vision, reads each link
and stops sending to a vehicle once its HEARTBEAT says it is disarmed; it exits when every
vehicle is disarmed, or after ``linger_s`` (default :data:`LINGER_S`) whatever happens.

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

from ...errors import UserError
from ..link.dialect import Command, Dialect, Mode
from ..link.frames import enu_to_ned, quat_enu_to_ned, quat_to_euler_frd
from ..link.protocol import MAV_CMD_LAND as MAV_CMD_NAV_LAND
from ..link.registry import get_dialect
from .plausibility import implausible

LINGER_S = 60.0  # the longest the relay outlives the station [s]
LAND_REPEAT_S = 0.25  # an orphaned relay repeats each vehicle's LAND request this often [s]
DESCENT_M_S = 0.15  # PX4, station gone: the relay's descent speed [m/s] (the station's own)
SETPOINT_HZ = 20.0  # ... and its position targets' rate (PX4 needs > 2 Hz in OFFBOARD)
FLOOR_DZ_M = 0.05  # ... down to this above the take-off height [m], then AUTO.LAND
MASK_POSITION_YAW = 2552  # SET_POSITION_TARGET_LOCAL_NED: position + yaw
#: the longest a vehicle's heartbeat may take to show its dialect's ``relay_position_mode``
#: (the mode that flies position targets where the command mode may not: ArduCopter's
#: GUIDED_NOGPS takes attitude targets only) [s]
POSITION_MODE_WAIT_S = 2.5


def dialect_of(ln: RelayLink) -> Dialect | None:
    """The dialect of a relayed vehicle, or None if the relay does not know it (it then gets
    MAV_CMD_NAV_LAND alone, and is followed until it disarms)."""
    try:
        return get_dialect(ln.dialect)
    except UserError:
        return None


def _position_mode(ln: RelayLink) -> Mode | None:
    d = dialect_of(ln)
    return d.relay_position_mode if d is not None else None


def _land_commands(ln: RelayLink) -> list[Command]:
    d = dialect_of(ln)
    return d.land_commands() if d is not None else [Command(MAV_CMD_NAV_LAND, (), "land")]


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
    #: the vehicle's (system, component) and dialect's name, for its LAND when the station is gone
    target: tuple[int, int] | None = None
    dialect: str = "px4"
    landing: bool = False  # its HEARTBEAT shows its LAND mode (after the station died)
    next_land: float = -math.inf  # when its LAND request is next due [s, host]
    land_requests: int = 0
    ground_z: float | None = None  # the body's height when first seen (on its pad) [m]
    #: PX4, station gone: the descent (x, y, z at the start [m, mocap frame], yaw [rad, NED],
    #: host start time [s]) while it is flown by position targets; None otherwise
    descent: tuple[float, float, float, float, float] | None = None
    next_setpoint: float = -math.inf
    low_since: float | None = None
    mode: int = -1  # its heartbeat's custom mode (after the station died)
    mode_asked: float | None = None  # when its position mode was first asked [s, host]
    next_mode_request: float = -math.inf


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

    def set_target(self, index: int, system: int, component: int) -> None:
        """The autopilot behind body ``index``'s link (the station learns it from its
        HEARTBEAT and tells the relay)."""
        ln = self.links[index]
        if ln is not None:
            ln.target = (int(system), int(component))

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
        if ln.ground_z is None:
            ln.ground_z = p[2]
        if ln.descent is not None:
            self._descend(ln, t, p)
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
        """The station is gone: land every vehicle now (:meth:`land_all`), from now on read
        the links, and stop at disarm or linger."""
        if self.orphaned_at is None:
            self.orphaned_at = time.monotonic()
            for ln in self.links:
                if ln is not None and ln.sock is None:
                    os.set_blocking(ln.fd, False)
            self._start_descents()
            self.land_all()

    def _send(self, ln: RelayLink, msg: Any) -> None:
        data = msg.pack(ln.mav)
        with contextlib.suppress(OSError):
            if ln.sock is not None and ln.dest is not None:
                ln.sock.sendto(data, ln.dest)
            elif ln.sock is None:
                os.write(ln.fd, data)

    def _start_descents(self) -> None:
        """Station gone: hold each vehicle where it is and bring it down slowly (ArduCopter
        switched to GUIDED first: GUIDED_NOGPS ignores position targets)."""
        now = time.monotonic()
        for ln in self.links:
            if ln is None or ln.done or ln.prev is None or ln.target is None:
                continue
            d = dialect_of(ln)
            if d is None or not d.descends_by_position:
                continue
            _, p, q = ln.prev
            yaw = quat_to_euler_frd(quat_enu_to_ned(q))[2]
            ln.descent = (p[0], p[1], p[2], yaw, now)
            if d.relay_position_mode is not None:
                self._ask_position_mode(ln, now)

    def _commands(self, ln: RelayLink, commands: list[Command]) -> None:
        """Send the dialect's ``commands`` (COMMAND_LONG) to the vehicle of ``ln``."""
        assert ln.target is not None
        sysid, comp = ln.target
        for c in commands:
            p = [*c.params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
            self._send(ln, self._mu.MAVLink_command_long_message(sysid, comp, c.id, 0, *p))

    def _ask_position_mode(self, ln: RelayLink, now: float) -> None:
        d, mode = dialect_of(ln), _position_mode(ln)
        assert d is not None and mode is not None
        self._commands(ln, d.mode_commands(mode))
        ln.mode_asked = ln.mode_asked if ln.mode_asked is not None else now
        ln.next_mode_request = now + LAND_REPEAT_S

    def _descend(self, ln: RelayLink, t: float, p: tuple[float, float, float]) -> None:
        """One pose of a vehicle in its relay-flown descent: a position target where it
        was, the height coming down at :data:`DESCENT_M_S`; AUTO.LAND once it has stood within
        :data:`FLOOR_DZ_M` of its take-off height for 0.1 s (ArduCopter: once GUIDED shows)."""
        assert ln.descent is not None and ln.target is not None
        x0, y0, z0, yaw, t0 = ln.descent
        floor = ln.ground_z if ln.ground_z is not None else 0.0
        now = time.monotonic()
        mode = _position_mode(ln)
        if mode is not None and not mode.shown_by(ln.mode):
            if ln.mode_asked is not None and now - ln.mode_asked > POSITION_MODE_WAIT_S:
                ln.descent = None  # its position mode never showed: its own LAND instead
                ln.next_land = -math.inf
                return
            if now >= ln.next_mode_request:
                self._ask_position_mode(ln, now)
        if p[2] - floor <= FLOOR_DZ_M:
            ln.low_since = t if ln.low_since is None else ln.low_since
            if t - ln.low_since >= 0.1:
                ln.descent = None  # on the floor: AUTO.LAND from here (land_all)
                ln.next_land = -math.inf
                return
        else:
            ln.low_since = None
        if t < ln.next_setpoint:
            return
        ln.next_setpoint = t + 1.0 / SETPOINT_HZ
        z = max(floor - FLOOR_DZ_M, z0 - DESCENT_M_S * (time.monotonic() - t0))
        n, e, d = enu_to_ned((x0, y0, z))
        sysid, comp = ln.target
        msg = self._mu.MAVLink_set_position_target_local_ned_message(
            int(t * 1000) & 0xFFFFFFFF, sysid, comp, 1, MASK_POSITION_YAW, n, e, d, 0, 0, 0, 0, 0, 0, yaw, 0
        )
        self._send(ln, msg)

    def land_all(self) -> None:
        """After :meth:`orphan`: ask each vehicle that is neither disarmed nor landing yet
        for its own LAND, every :data:`LAND_REPEAT_S` (MAV_CMD_DO_SET_MODE to the dialect's
        LAND mode, and MAV_CMD_NAV_LAND)."""
        now = time.monotonic()
        for ln in self.links:
            if ln is None or ln.done or ln.landing or ln.target is None or now < ln.next_land:
                continue
            if ln.descent is not None:
                continue  # PX4: flown down by position targets first
            ln.next_land = now + LAND_REPEAT_S
            ln.land_requests += 1
            self._commands(ln, _land_commands(ln))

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
                    if not autopilot:
                        continue
                    if ln.target is None:  # never told by the station: the first autopilot heard
                        ln.target = (m.get_srcSystem(), m.get_srcComponent())
                    if not m.base_mode & self._mu.MAV_MODE_FLAG_SAFETY_ARMED:
                        ln.done = True
                    elif self._lands(ln, int(m.custom_mode)):
                        ln.landing = True
                    ln.mode = int(m.custom_mode)
        self.land_all()

    @staticmethod
    def _lands(ln: RelayLink, custom_mode: int) -> bool:
        """Whether a HEARTBEAT's ``custom_mode`` shows the vehicle's own LAND mode."""
        d = dialect_of(ln)
        return d is not None and d.land_mode.shown_by(custom_mode)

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
        ln = RelayLink(int(item["fd"]), item["kind"], (str(dest[0]), int(dest[1])) if dest else None)
        ln.dialect = str(item.get("dialect", "px4"))
        if item.get("target"):
            ln.target = (int(item["target"][0]), int(item["target"][1]))
        links.append(ln)
    return VisionRelay(
        float(spec["rate_hz"]),
        links,
        key,
        float(spec.get("linger_s", LINGER_S)),
        float(spec["max_speed_m_s"]),
        float(spec["frame_dt"]),
    )
