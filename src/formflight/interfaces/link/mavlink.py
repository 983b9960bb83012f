"""MAVLink to PX4 (OFFBOARD) or ArduPilot (GUIDED) vehicles, ground-station side.

Links: ``udpout:HOST:PORT`` or ``udp:HOST:PORT`` (the vehicle listens there),
``udpin:HOST:PORT`` (the station listens there), ``tcp:HOST:PORT``,
``serial:/dev/ttyUSB0:57600``. Frames are converted only here (``link.frames``): the caller
speaks ENU/FLU, SI units, and the thrust of an attitude target as a fraction 0..1 of the
vehicle's maximum total thrust.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ...errors import UserError
from .frames import (
    enu_to_ned,
    euler_to_quat_frd,
    ned_to_enu,
    quat_enu_to_ned,
    quat_ned_to_enu,
    quat_to_euler_frd,
    yaw_enu_to_ned,
)

if TYPE_CHECKING:
    import numpy as np

    Vector = Sequence[float] | np.ndarray  # a 3-vector or quaternion, as a sequence or an array

os.environ.setdefault("MAVLINK20", "1")

MAV_CMD_ARM, MAV_CMD_SET_MODE, MAV_CMD_LAND, MAV_CMD_TERMINATE = 400, 176, 21, 185
MAV_CMD_TAKEOFF = 22  # MAV_CMD_NAV_TAKEOFF
PX4_AUTO_TAKEOFF = (4 << 16) | (2 << 24)  # PX4 custom mode: main AUTO, sub TAKEOFF
PX4_AUTO_LAND = (4 << 16) | (6 << 24)  # main AUTO, sub LAND (px4_custom_mode.h)
PX4_AUTO_RTL = (4 << 16) | (5 << 24)  # main AUTO, sub RTL
PX4_AUTO, PX4_SUB_MISSION = 4, 4  # main AUTO, sub MISSION (px4_custom_mode.h)
PX4_AUTO_MISSION = (PX4_AUTO << 16) | (PX4_SUB_MISSION << 24)
APM_AUTO = 3  # ArduCopter's mission mode (mode.h, Mode::Number::AUTO)
FORCE_DISARM = 21196
PX4_OFFBOARD = 6  # PX4 custom main mode
APM_GUIDED, APM_GUIDED_NOGPS, APM_LAND, APM_RTL = 4, 20, 9, 6
MASK_POSITION_YAW = 2552
MAV_CMD_SET_MESSAGE_INTERVAL = 511
#: ArduPilot's stream group (MAV_DATA_STREAM) for each message the station needs, and the
#: parameter that sets its rate on serial port 0 (``SRn_`` for port n; GCS_Mavlink.cpp)
APM_STREAMS = {
    "LOCAL_POSITION_NED": (6, "SR0_POSITION"),
    "ATTITUDE": (10, "SR0_EXTRA1"),
    "ATTITUDE_QUATERNION": (10, "SR0_EXTRA1"),
    "SYS_STATUS": (2, "SR0_EXT_STAT"),
}
#: COMMAND_ACK results that refuse a command (MAV_RESULT), by name
REFUSED = {1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED", 6: "CANCELLED"}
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
        raise UserError(
            "MAVLink links need pymavlink, from the lab extra: pip install 'formflight[lab]' "
            "(from a source checkout: pip install '.[lab]')"
        ) from None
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

    Which side listens: ``udpout:HOST:PORT`` (or plain ``udp:``) sends to a vehicle that
    listens on HOST:PORT; ``udpin:HOST:PORT`` listens there and answers whoever sends
    (PX4's software-in-the-loop sends its offboard stream to 14540 + N, and listens on
    14580 + N; ArduPilot's listens on the port its ``--out``/``-A`` option names). These
    are pymavlink's and MAVSDK's prefixes.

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
        if kind in ("udp", "udpout") and len(parts) == 3:
            return f"udpout:{parts[1]}:{int(parts[2])}", declared, "udp"
        if kind == "udpin" and len(parts) == 3:
            return f"udpin:{parts[1]}:{int(parts[2])}", declared, "udp"
        if kind == "tcp" and len(parts) == 3:
            return f"tcp:{parts[1]}:{int(parts[2])}", declared, "tcp"
        if kind == "serial" and len(parts) == 3:
            return parts[1], int(parts[2]), "serial"
    except ValueError:
        pass
    raise UserError(
        f"link {url!r}: expected udpout:HOST:PORT (or udp:, the vehicle listens there), "
        "udpin:HOST:PORT (the station listens there), tcp:HOST:PORT or serial:/dev/ttyUSB0:BAUD"
    )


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
    #: the autopilot's own time of that position [s] (LOCAL_POSITION_NED.time_boot_ms), and
    #: the host's estimate of it: boot time + the smallest host-minus-boot offset seen
    #: (the least-delayed message; allowed to drift 1e-4 s per message)
    t_position_boot: float = math.nan
    t_position_stamp: float = -math.inf
    _boot_offset: float = math.inf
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
    #: STATUSTEXT messages (host time, severity, text), newest last (the autopilot's reasons)
    texts: deque[tuple[float, int, str]] = field(default_factory=lambda: deque(maxlen=64))
    #: refused commands (host time, what was asked, result name, the autopilot's reason)
    refusals: list[tuple[float, str, str, str]] = field(default_factory=list)
    #: parameters read (PARAM_VALUE), by name
    params: dict[str, float] = field(default_factory=dict)
    #: host arrival times of the newest messages, by message type (rates for pre-flight)
    arrivals: dict[str, deque[float]] = field(default_factory=dict)

    def rate_hz(self, typ: str, now: float, window_s: float = 1.0) -> float:
        """How many ``typ`` messages arrived per second over the last ``window_s``."""
        got = self.arrivals.get(typ, ())
        return sum(1 for t in got if now - t <= window_s) / window_s


class MavlinkVehicle:
    """One vehicle on one link (one radio per vehicle: mocap messages carry no target)."""

    def __init__(
        self,
        name: str,
        url: str,
        dialect: str = "px4",
        signing_key: bytes | None = None,
        command: str = "attitude",
    ) -> None:
        if dialect not in ("px4", "ardupilot"):
            raise UserError(f"autopilot = {dialect!r}: allowed px4, ardupilot")
        #: what the station sends: "attitude", "acceleration" or "position" targets
        self.command = command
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
        self.asked: dict[int, str] = {}  # what the last command of each id asked (for its ACK)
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
            arrivals = self.tm.arrivals.get(typ)
            if arrivals is None:
                arrivals = self.tm.arrivals[typ] = deque(maxlen=512)
            arrivals.append(t)
            if typ == "HEARTBEAT" and src == self.autopilot:
                self.tm.t_heartbeat = t
                self.tm.armed = bool(m.base_mode & 128)
                self.tm.custom_mode = int(m.custom_mode)
            elif typ == "LOCAL_POSITION_NED":
                self.tm.t_position = t
                boot = m.time_boot_ms / 1000.0
                if boot < self.tm.t_position_boot:  # the autopilot rebooted (or wrapped): start again
                    self.tm._boot_offset = math.inf
                self.tm.t_position_boot = boot
                self.tm._boot_offset = min(self.tm._boot_offset + 1e-4, t - boot)
                self.tm.t_position_stamp = boot + self.tm._boot_offset
                self.tm.position = ned_to_enu((m.x, m.y, m.z))
                self.tm.velocity = ned_to_enu((m.vx, m.vy, m.vz))
            elif typ == "ATTITUDE_QUATERNION":
                self.tm.quaternion = quat_ned_to_enu((m.q1, m.q2, m.q3, m.q4))
            elif typ == "ATTITUDE" and "ATTITUDE_QUATERNION" not in self.tm.arrivals:
                # ArduPilot's usual attitude message (roll, pitch, yaw [rad], NED/FRD)
                self.tm.quaternion = quat_ned_to_enu(euler_to_quat_frd(m.roll, m.pitch, m.yaw))
            elif typ == "SYS_STATUS":
                self.tm.battery_v = m.voltage_battery / 1000.0 if m.voltage_battery != 65535 else math.nan
            elif typ == "COMMAND_ACK":
                cmd, res = int(m.command), int(m.result)
                self.tm.acks.append((cmd, res))
                if res in REFUSED:
                    what = self.asked.get(cmd, f"command {cmd}")
                    self.tm.refusals.append((t, what, REFUSED[res], self._reason(t)))
            elif typ == "PARAM_VALUE":
                pid = (
                    m.param_id.decode(errors="replace") if isinstance(m.param_id, bytes) else str(m.param_id)
                )
                self.tm.params[pid.rstrip("\x00")] = float(m.param_value)
            elif typ == "STATUSTEXT":
                text = m.text.decode(errors="replace") if isinstance(m.text, bytes) else str(m.text)
                self.tm.texts.append((t, int(m.severity), text.rstrip("\x00").strip()))
        return len(msgs)

    @staticmethod
    def _is_autopilot(m: Any) -> bool:
        mu = mavutil().mavlink
        return int(m.autopilot) != mu.MAV_AUTOPILOT_INVALID and int(m.type) not in (
            mu.MAV_TYPE_GCS,
            mu.MAV_TYPE_ONBOARD_CONTROLLER,
        )

    def takeoff(self, height_m: float) -> None:
        """MAV_CMD_NAV_TAKEOFF to ``height_m`` above the take-off point: the autopilot's own
        take-off (``fly`` uses it for ArduCopter in GUIDED, where a landed copter ignores
        position and acceleration targets; elsewhere it takes off through its own controller)."""
        self._command(
            MAV_CMD_TAKEOFF, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, float(height_m), what="take-off"
        )

    def _reason(self, t: float, window_s: float = 2.0) -> str:
        """The newest warning-or-worse STATUSTEXT of the last ``window_s`` seconds: the
        autopilot's reason for a refusal (it sends the text just before the ACK)."""
        for tt, severity, text in reversed(self.tm.texts):
            if t - tt > window_s:
                break
            if severity <= 4:  # MAV_SEVERITY_WARNING or worse
                return text
        return ""

    def _command(self, cmd: int, *params: float, what: str = "") -> None:
        self.asked[cmd] = what or f"command {cmd}"
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.mav.command_long_send(self.target, 1, cmd, 0, *p)
        self._count("command")

    def request_params(self, names: Sequence[str]) -> None:
        """PARAM_REQUEST_READ for each name (answered with PARAM_VALUE, read by :meth:`poll`)."""
        for name in names:
            self.mav.param_request_read_send(self.target, 1, name.encode(), -1)
            self._count("command")

    def request_streams(self, rates_hz: dict[str, float], fallback: bool = False) -> None:
        """Ask the autopilot to stream each message at its rate: MAV_CMD_SET_MESSAGE_INTERVAL
        (PX4 and ArduPilot). With ``fallback`` (ArduPilot, when the interval commands were
        refused or not honoured) also REQUEST_DATA_STREAM for the stream group that carries
        it (:data:`APM_STREAMS`), which sets the link's SRn_* rates."""
        mu = mavutil().mavlink
        for typ, hz in rates_hz.items():
            msg_id = getattr(mu, f"MAVLINK_MSG_ID_{typ}")
            self._command(MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6 / hz, what=f"interval {typ}")
            if fallback and typ in APM_STREAMS:
                stream, _ = APM_STREAMS[typ]
                self.mav.request_data_stream_send(self.target, 1, stream, max(1, round(hz)), 1)
                self._count("command")

    def heartbeat(self) -> None:
        mu = mavutil()
        self.mav.heartbeat_send(mu.mavlink.MAV_TYPE_GCS, mu.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self._count("heartbeat")

    def arm(self, on: bool = True) -> None:
        self._command(MAV_CMD_ARM, 1.0 if on else 0.0, what="arm" if on else "disarm")

    @property
    def command_mode(self) -> int:
        """The custom mode that honours :attr:`command`: PX4 OFFBOARD for every command
        (as its main mode, ``custom_mode >> 16``); ArduCopter GUIDED_NOGPS for attitude
        targets (it ignores the others, ``mode_guided_nogps.cpp``) and GUIDED for position
        and acceleration targets (which need a take-off command first, :meth:`takeoff`)."""
        if self.dialect == "px4":
            return PX4_OFFBOARD
        return APM_GUIDED_NOGPS if self.command == "attitude" else APM_GUIDED

    @property
    def mode_name(self) -> str:
        return {PX4_OFFBOARD: "OFFBOARD", APM_GUIDED_NOGPS: "GUIDED_NOGPS", APM_GUIDED: "GUIDED"}[
            self.command_mode
        ]

    def in_command_mode(self) -> bool:
        """Whether the last HEARTBEAT says the vehicle is in :attr:`command_mode`."""
        if self.dialect == "px4":
            return (self.tm.custom_mode >> 16) & 0xFF == PX4_OFFBOARD
        return self.tm.custom_mode == self.command_mode

    def set_offboard(self) -> None:
        """Switch to :attr:`command_mode` (MAV_CMD_DO_SET_MODE)."""
        self._command(MAV_CMD_SET_MODE, 1.0, float(self.command_mode), what=f"mode {self.mode_name}")

    def set_mission(self) -> None:
        """Switch to the autopilot's own mission (PX4 AUTO.MISSION, ArduCopter AUTO): for a
        leader that flies on its own while the station flies its followers."""
        if self.dialect == "px4":
            self._command(MAV_CMD_SET_MODE, 1.0, float(PX4_AUTO), float(PX4_SUB_MISSION), what="mode MISSION")
        else:
            self._command(MAV_CMD_SET_MODE, 1.0, float(APM_AUTO), what="mode AUTO")

    def in_mission_mode(self) -> bool:
        """Whether the last HEARTBEAT says the vehicle flies its own mission."""
        if self.dialect == "px4":
            return self.tm.custom_mode == PX4_AUTO_MISSION
        return self.tm.custom_mode == APM_AUTO

    def land(self) -> None:
        """The autopilot's own landing (no position control from the station needed)."""
        self._command(MAV_CMD_LAND, what="land")

    def kill(self) -> None:
        """Motors off now: force-disarm (works in flight on PX4 and ArduPilot)."""
        self._command(MAV_CMD_ARM, 0.0, float(FORCE_DISARM), what="force-disarm")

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

    def relay_endpoint(self) -> dict:
        """This link as the vision relay (:mod:`formflight.interfaces.mocap.relay`) uses it: its file
        descriptor (inherited by the mocap reader process), ``"udp"`` (datagrams) or
        ``"stream"`` (serial, TCP), and for UDP where it sends: a ``udpout:`` link's
        destination, a ``udpin:`` link's vehicle once heard (None before: see
        :meth:`heard_from`)."""
        fd = int(self.conn.port.fileno())
        if self.kind != "udp":
            return {"fd": fd, "kind": "stream", "dest": None}
        return {"fd": fd, "kind": "udp", "dest": self.heard_from()}

    def heard_from(self) -> list | None:
        """UDP: the address this link sends to ([host, port]; a ``udpin:`` link's is the
        first sender heard), or None."""
        if getattr(self.conn, "udp_server", False):
            clients = sorted(getattr(self.conn, "clients", ()))
            return list(clients[0]) if clients else None
        dest = getattr(self.conn, "destination_addr", None)
        return list(dest) if dest else None

    def send_vision(self, p_enu: Vector, q_enu: Vector, t_host: float) -> None:
        """VISION_POSITION_ESTIMATE (mocap into the autopilot's estimator; covariance unknown)."""
        x, y, z = enu_to_ned(p_enu)
        roll, pitch, yaw = quat_to_euler_frd(quat_enu_to_ned(q_enu))
        self.mav.vision_position_estimate_send(
            int(t_host * 1e6), x, y, z, roll, pitch, yaw, [math.nan] + [0.0] * 20
        )
        self._count("vision")

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.conn.close()
