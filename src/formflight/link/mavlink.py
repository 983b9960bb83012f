"""MAVLink to PX4 (OFFBOARD) or ArduPilot (GUIDED) vehicles, ground-station side.

Links: ``udp:HOST:PORT`` (the vehicle listens there), ``tcp:HOST:PORT``,
``serial:/dev/ttyUSB0:57600``. Frames are converted only here (``link.frames``): the caller
speaks ENU/FLU, SI units, and the thrust of an attitude target as a fraction 0..1 of the
vehicle's maximum total thrust.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ..errors import UserError
from .frames import enu_to_ned, ned_to_enu, quat_enu_to_ned, quat_ned_to_enu, yaw_enu_to_ned

if TYPE_CHECKING:
    import numpy as np

    Vector = Sequence[float] | np.ndarray  # a 3-vector or quaternion, as a sequence or an array

os.environ.setdefault("MAVLINK20", "1")

MAV_CMD_ARM, MAV_CMD_SET_MODE, MAV_CMD_LAND, MAV_CMD_TERMINATE = 400, 176, 21, 185
MAV_CMD_TAKEOFF = 22  # MAV_CMD_NAV_TAKEOFF
PX4_AUTO_TAKEOFF = (4 << 16) | (2 << 24)  # PX4 custom mode: main AUTO, sub TAKEOFF
FORCE_DISARM = 21196
PX4_OFFBOARD = 6  # PX4 custom main mode
APM_GUIDED, APM_GUIDED_NOGPS, APM_LAND = 4, 20, 9
MASK_POSITION_YAW = 2552
MSG_BYTES = {
    "SET_ATTITUDE_TARGET": 51,
    "SET_POSITION_TARGET_LOCAL_NED": 65,
    "VISION_POSITION_ESTIMATE": 48,
    "HEARTBEAT": 21,
}


def mavutil() -> Any:
    """pymavlink's mavutil, imported lazily (optional extra ``formflight[lab]``)."""
    try:
        from pymavlink import mavutil as mu
    except ImportError:
        raise UserError("MAVLink links need the lab extra: pip install 'formflight[lab]'") from None
    return mu


def load_signing_key(path: str | os.PathLike) -> bytes:
    """MAVLink 2 signing secret from a key file: SHA-256 of its stripped contents (32 bytes),
    so any passphrase file works and both ends derive the same key.

    Raises:
        UserError: the file cannot be read or is empty.
    """
    import hashlib

    try:
        with open(path, "rb") as fh:
            data = fh.read().strip()
    except OSError as exc:
        raise UserError(f"--signing-key = {str(path)!r}: {exc.strerror}") from None
    if not data:
        raise UserError(f"--signing-key = {str(path)!r}: the key file is empty")
    return hashlib.sha256(data).digest()


def parse_link(url: str) -> tuple[str, int | None, str]:
    """``udp:127.0.0.1:14541[?baud=57600]`` -> (pymavlink device, baud or None, kind).

    ``?baud=`` declares the radio behind a network link (a radio bridge, or ``sitl --radio``)
    so that the pre-flight byte-budget check applies to it.

    Raises:
        UserError: naming the accepted forms.
    """
    base, _, query = url.partition("?")
    parts = base.split(":")
    kind = parts[0]
    declared = None
    if query:
        if not query.startswith("baud="):
            raise UserError(f"link {url!r}: the only option is ?baud=N (the radio behind a network link)")
        try:
            declared = int(query[5:])
        except ValueError:
            raise UserError(f"link {url!r}: baud must be a whole number") from None
    try:
        if kind == "udp" and len(parts) == 3:
            return f"udpout:{parts[1]}:{int(parts[2])}", declared, "udp"
        if kind == "tcp" and len(parts) == 3:
            return f"tcp:{parts[1]}:{int(parts[2])}", declared, "tcp"
        if kind == "serial" and len(parts) == 3:
            return parts[1], int(parts[2]), "serial"
    except ValueError:
        pass
    raise UserError(f"link {url!r}: expected udp:HOST:PORT, tcp:HOST:PORT or serial:/dev/ttyUSB0:BAUD")


def link_budget(
    rate_setpoint_hz: float, rate_vision_hz: float, baud: int | None, setpoint: str = "SET_ATTITUDE_TARGET"
) -> tuple[float, float]:
    """(bytes per second the plan needs, bytes per second the link carries; inf for UDP/TCP)."""
    need = (
        rate_setpoint_hz * MSG_BYTES[setpoint]
        + rate_vision_hz * MSG_BYTES["VISION_POSITION_ESTIMATE"]
        + MSG_BYTES["HEARTBEAT"]
    )
    return need, (baud / 10.0 if baud else math.inf)


@dataclass
class Telemetry:
    """The newest telemetry of a vehicle, in the mocap frame (ENU), host-stamped [s]."""

    t_heartbeat: float = -math.inf
    t_rx: float = -math.inf  # any valid message from the vehicle: the link watchdog's clock
    t_position: float = -math.inf
    position: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] | None = None
    quaternion: tuple[float, float, float, float] | None = None
    armed: bool = False
    custom_mode: int = 0
    battery_v: float = math.nan
    rx_messages: int = 0
    bad_data: int = 0
    foreign: int = 0  # messages from other systems on the same link (ignored)
    acks: list[tuple[int, int]] = field(default_factory=list)


class MavlinkVehicle:
    """One vehicle on one link (one radio per vehicle: mocap messages carry no target)."""

    def __init__(self, name: str, url: str, dialect: str = "px4", signing_key: bytes | None = None) -> None:
        if dialect not in ("px4", "ardupilot"):
            raise UserError(f"autopilot = {dialect!r}: allowed px4, ardupilot")
        mu = mavutil()
        self.name, self.url, self.dialect = name, url, dialect
        device, baud, self.kind = parse_link(url)
        self.baud = baud
        try:
            self.conn = mu.mavlink_connection(
                device, baud=baud or 57600, source_system=255, source_component=190
            )
        except OSError as exc:
            raise UserError(f"link {url!r} for {name}: {exc}") from None
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.mav = self.conn.mav
        self.target = 1
        self.autopilot: tuple[int, int] | None = None  # (system, component) of the vehicle
        self.tm = Telemetry()
        self.sent = 0
        #: messages sent, by kind: setpoints (attitude or position targets), vision
        #: estimates, commands (COMMAND_LONG), heartbeats
        self.sent_by_kind = {"setpoint": 0, "vision": 0, "command": 0, "heartbeat": 0}
        self._boot = time.monotonic()

    def _count(self, kind: str) -> None:
        self.sent += 1
        self.sent_by_kind[kind] += 1

    def _ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF

    def _datagrams(self) -> list:
        """UDP: every pending datagram parsed on its own. A frame never spans datagrams, so
        the parser's partial state is dropped after each one; a stream parser would let a
        truncated or lying frame swallow the start of the next, good, datagram."""
        out: list = []
        mav = self.mav
        while True:
            try:
                data = self.conn.recv()
            except OSError:
                break
            if not data:
                break
            try:
                out.extend(mav.parse_buffer(data) or [])
            except Exception:  # pymavlink raises plain errors on malformed or badly signed frames
                self.tm.bad_data += 1
            mav.buf, mav.buf_index = bytearray(), 0
            mav.expected_length = mavutil().mavlink.HEADER_LEN_V1 + 2
        return out

    def _stream(self) -> list:
        """Serial and TCP: pymavlink's stream parser (it resynchronises on the next magic byte)."""
        out: list = []
        while True:
            try:
                m = self.conn.recv_match(blocking=False)
            except Exception:  # malformed or badly signed frames
                self.tm.bad_data += 1
                continue
            if m is None:
                return out
            out.append(m)

    def poll(self) -> int:
        """Read every pending message (non-blocking); returns how many were read."""
        msgs = self._datagrams() if self.kind == "udp" else self._stream()
        for m in msgs:
            t = time.monotonic()
            typ = m.get_type()
            if typ == "BAD_DATA":
                self.tm.bad_data += 1
                continue
            src = (m.get_srcSystem(), m.get_srcComponent())
            if self.autopilot is None and typ == "HEARTBEAT" and self._is_autopilot(m):
                self.autopilot = src  # the first autopilot heard is this link's vehicle
                self.target = src[0]
            if self.autopilot is None:
                continue  # nothing is attributed to the link before its autopilot's heartbeat
            if src[0] != self.autopilot[0]:
                self.tm.foreign += 1  # another system (a second GCS, a stray vehicle, forged)
                continue
            self.tm.rx_messages += 1
            self.tm.t_rx = t
            if typ == "HEARTBEAT" and src == self.autopilot:
                self.tm.t_heartbeat = t
                self.tm.armed = bool(m.base_mode & 128)
                self.tm.custom_mode = int(m.custom_mode)
            elif typ == "LOCAL_POSITION_NED":
                self.tm.t_position = t
                self.tm.position = ned_to_enu((m.x, m.y, m.z))
                self.tm.velocity = ned_to_enu((m.vx, m.vy, m.vz))
            elif typ == "ATTITUDE_QUATERNION":
                self.tm.quaternion = quat_ned_to_enu((m.q1, m.q2, m.q3, m.q4))
            elif typ == "SYS_STATUS":
                self.tm.battery_v = m.voltage_battery / 1000.0 if m.voltage_battery != 65535 else math.nan
            elif typ == "COMMAND_ACK":
                self.tm.acks.append((int(m.command), int(m.result)))
        return len(msgs)

    @staticmethod
    def _is_autopilot(m: Any) -> bool:
        mu = mavutil().mavlink
        return int(m.autopilot) != mu.MAV_AUTOPILOT_INVALID and int(m.type) not in (
            mu.MAV_TYPE_GCS,
            mu.MAV_TYPE_ONBOARD_CONTROLLER,
        )

    def takeoff(self, height_m: float) -> None:
        """MAV_CMD_NAV_TAKEOFF to ``height_m`` above the take-off point (the autopilot's own
        take-off; ``fly`` takes off through its own controller and does not use it)."""
        self._command(MAV_CMD_TAKEOFF, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, float(height_m))

    def _command(self, cmd: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.mav.command_long_send(self.target, 1, cmd, 0, *p)
        self._count("command")

    def heartbeat(self) -> None:
        mu = mavutil()
        self.mav.heartbeat_send(mu.mavlink.MAV_TYPE_GCS, mu.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self._count("heartbeat")

    def arm(self, on: bool = True) -> None:
        self._command(MAV_CMD_ARM, 1.0 if on else 0.0)

    def set_offboard(self) -> None:
        """PX4: OFFBOARD; ArduPilot: GUIDED_NOGPS (attitude targets)."""
        self._command(
            MAV_CMD_SET_MODE, 1.0, float(PX4_OFFBOARD if self.dialect == "px4" else APM_GUIDED_NOGPS)
        )

    def land(self) -> None:
        """The autopilot's own landing (no position control from the station needed)."""
        self._command(MAV_CMD_LAND)

    def kill(self) -> None:
        """Motors off now: force-disarm (works in flight on PX4 and ArduPilot)."""
        self._command(MAV_CMD_ARM, 0.0, float(FORCE_DISARM))

    def send_attitude(self, q_enu: Vector, thrust_frac: float) -> None:
        """SET_ATTITUDE_TARGET: attitude (w, x, y, z; body FLU -> ENU) and thrust 0..1."""
        q = quat_enu_to_ned(q_enu)
        self.mav.set_attitude_target_send(
            self._ms(), self.target, 1, 7, list(q), 0.0, 0.0, 0.0, float(min(1.0, max(0.0, thrust_frac)))
        )
        self._count("setpoint")

    def send_position(self, p_enu: Vector, yaw_enu: float = 0.0) -> None:
        """SET_POSITION_TARGET_LOCAL_NED (position + yaw)."""
        x, y, z = enu_to_ned(p_enu)
        self.mav.set_position_target_local_ned_send(
            self._ms(),
            self.target,
            1,
            1,
            MASK_POSITION_YAW,
            x,
            y,
            z,
            0,
            0,
            0,
            0,
            0,
            0,
            yaw_enu_to_ned(yaw_enu),
            0,
        )
        self._count("setpoint")

    def send_velocity_acceleration(
        self, p_enu: Vector, v_enu: Vector, a_enu: Vector, yaw_enu: float = 0.0
    ) -> None:
        """SET_POSITION_TARGET_LOCAL_NED with position, velocity and acceleration (mask 2048)."""
        x, y, z = enu_to_ned(p_enu)
        vx, vy, vz = enu_to_ned(v_enu)
        ax, ay, az = enu_to_ned(a_enu)
        self.mav.set_position_target_local_ned_send(
            self._ms(), self.target, 1, 1, 2048, x, y, z, vx, vy, vz, ax, ay, az, yaw_enu_to_ned(yaw_enu), 0
        )
        self._count("setpoint")

    def send_acceleration(self, a_enu: Vector, yaw_enu: float = 0.0) -> None:
        """SET_POSITION_TARGET_LOCAL_NED with acceleration + yaw only (mask 2111)."""
        ax, ay, az = enu_to_ned(a_enu)
        self.mav.set_position_target_local_ned_send(
            self._ms(), self.target, 1, 1, 2111, 0, 0, 0, 0, 0, 0, ax, ay, az, yaw_enu_to_ned(yaw_enu), 0
        )
        self._count("setpoint")

    def send_vision(self, p_enu: Vector, q_enu: Vector, t_host: float) -> None:
        """VISION_POSITION_ESTIMATE (mocap into the autopilot's estimator; covariance unknown)."""
        from .frames import quat_enu_to_ned as qn

        x, y, z = enu_to_ned(p_enu)
        w, qx, qy, qz = qn(q_enu)
        roll = math.atan2(2 * (w * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (w * qy - qz * qx))))
        yaw = math.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        self.mav.vision_position_estimate_send(
            int(t_host * 1e6), x, y, z, roll, pitch, yaw, [math.nan] + [0.0] * 20
        )
        self._count("vision")

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.conn.close()
