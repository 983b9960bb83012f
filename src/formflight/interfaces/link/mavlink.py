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
from . import params as param_codec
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
PX4_SUB_LAND = 6  # px4_custom_mode.h: PX4_CUSTOM_SUB_MODE_AUTO_LAND
PX4_AUTO_LAND = (4 << 16) | (PX4_SUB_LAND << 24)  # main AUTO, sub LAND (px4_custom_mode.h)
PX4_AUTO_RTL = (4 << 16) | (5 << 24)  # main AUTO, sub RTL
PX4_AUTO, PX4_SUB_MISSION = 4, 4  # main AUTO, sub MISSION (px4_custom_mode.h)
PX4_AUTO_MISSION = (PX4_AUTO << 16) | (PX4_SUB_MISSION << 24)
APM_AUTO = 3  # ArduCopter's mission mode (mode.h, Mode::Number::AUTO)
FORCE_DISARM = 21196
PX4_OFFBOARD = 6  # PX4 custom main mode
APM_GUIDED, APM_GUIDED_NOGPS, APM_LAND, APM_RTL = 4, 20, 9, 6
MASK_POSITION_YAW = 2552
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MSG_AUTOPILOT_VERSION = 148
#: MAV_LANDED_STATE (EXTENDED_SYS_STATE.landed_state): the autopilot's own land detector
LANDED_UNDEFINED, LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 0, 1, 2, 3, 4
LANDED_NAMES = {0: "undefined", 1: "on ground", 2: "in air", 3: "taking off", 4: "landing"}
#: SYS_STATUS sensor bit: the autopilot's own pre-arm checks pass (both firmwares set it)
SENSOR_PREARM_CHECK = 0x10000000
#: STATUSTEXT severities (MAV_SEVERITY): emergency, alert, critical, error, warning
SEV_CRITICAL, SEV_WARNING = 2, 4
#: words of an autopilot's STATUSTEXT that mean the flight went wrong (a crash or a failsafe
#: of its own), whatever its severity up to warning: PX4 "Attitude failure (roll)",
#: "Failsafe activated", "Critical navigation failure"; ArduCopter "Crash: Disarming",
#: "GCS Failsafe", "EKF Failsafe", "Potential Thrust Loss"
ALARM_WORDS = ("crash", "failsafe", "attitude failure", "flip", "thrust loss", "navigation failure",
               "parachute", "terminat", "free fall", "freefall", "motor failure", "emergency")  # fmt: skip
#: ... and the texts of severity critical or worse that are not alarms: refusals of a command
#: (answered by its COMMAND_ACK, handled as refusals) and pre-arm reports
NOT_ALARMS = ("denied", "rejected", "refused", "prearm", "pre-arm", "arm:", "not landed", "preflight")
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


def is_alarm(severity: int, text: str) -> bool:
    """Whether an autopilot's STATUSTEXT says the flight went wrong: one of
    :data:`ALARM_WORDS` at warning severity or worse, or anything critical or worse that is
    not a refusal or a pre-arm report (:data:`NOT_ALARMS`)."""
    if severity > SEV_WARNING:
        return False
    low = text.lower()
    if any(w in low for w in ALARM_WORDS):
        return True
    return severity <= SEV_CRITICAL and not any(w in low for w in NOT_ALARMS)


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
    #: parameters read (PARAM_VALUE), by name, decoded as the autopilot encodes them
    #: (:mod:`formflight.interfaces.link.params`)
    params: dict[str, float] = field(default_factory=dict)
    #: each parameter as it arrived: (param_value float, param_type), for re-decoding once
    #: AUTOPILOT_VERSION says how integers are encoded, and for the flight log
    params_raw: dict[str, tuple[float, int]] = field(default_factory=dict)
    #: integers in PARAM_VALUE bytewise (PX4) or cast (ArduPilot): the dialect's own until
    #: AUTOPILOT_VERSION's capabilities say (``capabilities`` is then set, else None)
    bytewise: bool = False
    capabilities: int | None = None
    #: the autopilot's land detector (EXTENDED_SYS_STATE.landed_state, LANDED_*) and when it
    #: last said so [s, host]; LANDED_UNDEFINED until it reports
    landed_state: int = 0
    t_landed_state: float = -math.inf
    #: the autopilot's own pre-arm checks (SYS_STATUS SENSOR_PREARM_CHECK): None until a
    #: SYS_STATUS reports the bit as present
    prearm_ok: bool | None = None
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
        self.tm.bytewise = param_codec.DIALECT_BYTEWISE[dialect]
        self.land_asked: int | None = None  # index in tm.acks of the first LAND request

    def _capabilities(self, capabilities: int) -> None:
        """AUTOPILOT_VERSION's capability bits: how integer parameters are encoded. The
        parameters read before it are decoded again."""
        self.tm.capabilities = capabilities
        self.tm.bytewise = param_codec.bytewise_from_capabilities(capabilities, self.tm.bytewise)
        for name, (value, typ) in self.tm.params_raw.items():
            self.tm.params[name] = param_codec.decode(value, typ, self.tm.bytewise)

    def request_version(self) -> None:
        """MAV_CMD_REQUEST_MESSAGE for AUTOPILOT_VERSION (its capabilities: parameter encoding)."""
        self._command(MAV_CMD_REQUEST_MESSAGE, float(MSG_AUTOPILOT_VERSION), what="request AUTOPILOT_VERSION")

    def alarms_since(self, t0: float) -> list[str]:
        """The autopilot's STATUSTEXTs since host time ``t0`` [s] that say the flight went
        wrong: :data:`ALARM_WORDS` at warning or worse, or anything critical or worse that is
        not a refusal or pre-arm report (:data:`NOT_ALARMS`)."""
        return [text for tt, severity, text in self.tm.texts if tt >= t0 and is_alarm(severity, text)]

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
                if int(m.onboard_control_sensors_present) & SENSOR_PREARM_CHECK:
                    self.tm.prearm_ok = bool(int(m.onboard_control_sensors_health) & SENSOR_PREARM_CHECK)
            elif typ == "COMMAND_ACK":
                cmd, res = int(m.command), int(m.result)
                self.tm.acks.append((cmd, res))
                if res in REFUSED:
                    what = self.asked.get(cmd, f"command {cmd}")
                    self.tm.refusals.append((t, what, REFUSED[res], self._reason(t)))
            elif typ == "PARAM_VALUE":
                pid = (
                    m.param_id.decode(errors="replace") if isinstance(m.param_id, bytes) else str(m.param_id)
                ).rstrip("\x00")
                self.tm.params_raw[pid] = (float(m.param_value), int(m.param_type))
                self.tm.params[pid] = param_codec.decode(m.param_value, m.param_type, self.tm.bytewise)
            elif typ == "AUTOPILOT_VERSION":
                self._capabilities(int(m.capabilities))
            elif typ == "EXTENDED_SYS_STATE":
                self.tm.landed_state = int(m.landed_state)
                self.tm.t_landed_state = t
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
        """The autopilot's own landing (no position control from the station needed):
        MAV_CMD_DO_SET_MODE to its LAND mode (PX4 AUTO.LAND, ``px4_custom_mode.h``: main 4,
        sub 6; ArduCopter LAND, 9), which both firmwares honour from any armed mode, then
        MAV_CMD_NAV_LAND as well (PX4 ``Commander.cpp``, ArduCopter ``GCS_Mavlink.cpp``).
        Repeat until :meth:`in_land_mode` (a lost datagram must not leave it flying)."""
        if self.land_asked is None:
            self.land_asked = len(self.tm.acks)  # the acks from here on answer the LAND requests
        if self.dialect == "px4":
            self._command(MAV_CMD_SET_MODE, 1.0, float(PX4_AUTO), float(PX4_SUB_LAND), what="mode LAND")
        else:
            self._command(MAV_CMD_SET_MODE, 1.0, float(APM_LAND), what="mode LAND")
        self._command(MAV_CMD_LAND, what="land")

    @property
    def lands_gently(self) -> bool:
        """Whether the autopilot's own LAND, asked in the air, touches down slowly (under
        0.3 m/s): ArduCopter at LAND_SPEED (30 cm/s in the lab guide), not PX4, whose
        MPC_LAND_SPEED is at least 0.6 m/s (0.35-0.38 m/s at contact measured on its SITL
        build). A vehicle that does not is flown down by position targets first (the vision
        relay, when the station dies: :mod:`formflight.interfaces.mocap.relay`)."""
        return self.dialect == "ardupilot"

    def in_land_mode(self) -> bool:
        """Whether the last HEARTBEAT says the vehicle is in its own LAND mode."""
        if self.dialect == "px4":
            return self.tm.custom_mode == PX4_AUTO_LAND
        return self.tm.custom_mode == APM_LAND

    def land_accepted(self) -> bool:
        """Whether the autopilot accepted the last LAND request (its COMMAND_ACK) or its
        heartbeat already shows LAND: the station may stop sending setpoints."""
        if self.in_land_mode():
            return True
        if self.land_asked is None:
            return False
        return any(
            cmd in (MAV_CMD_SET_MODE, MAV_CMD_LAND) and res == 0
            for cmd, res in self.tm.acks[self.land_asked :]
        )

    def send_neutral(self, p_enu: Vector, hover_frac: float) -> None:
        """The command that leaves the vehicle safe if nothing follows it: in attitude mode
        level at the hover thrust ``hover_frac`` (0..1); otherwise a position target at
        ``p_enu`` [m] with zero velocity and acceleration (held by the firmware for as long
        as it is in the mode: neither GUID_TIMEOUT nor a zero acceleration lets it coast)."""
        if self.command == "attitude":
            self.send_attitude((1.0, 0.0, 0.0, 0.0), hover_frac)
        else:
            self.send_velocity_acceleration(p_enu, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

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

    def send_acceleration(self, a_enu: Vector, p_enu: Vector, v_enu: Vector, yaw_enu: float = 0.0) -> None:
        """The commanded acceleration ``a_enu`` [m/s^2, gravity excluded], as the autopilot
        will fly it: PX4 takes an acceleration-only target (mask 2111) as the acceleration
        setpoint of its offboard control. ArduCopter does not: GUIDED integrates an
        acceleration-only target into a position and velocity target and its own position
        loop then pulls the vehicle onto that drifting path (``mode_guided.cpp``
        accel_control_run, ``AC_PosControl.cpp`` input_accel_xy/z; on its SITL build the
        station's landing went bang-bang between +-5 m/s^2 and touched down at 1.26 m/s). So
        ArduCopter gets a whole kinematic target (mask 2048): the vehicle's own position
        ``p_enu`` [m] and velocity ``v_enu`` [m/s] (mocap) with the acceleration: its position
        and velocity errors are zero and the acceleration is flown as the feed-forward."""
        if self.dialect == "ardupilot":
            self.send_velocity_acceleration(p_enu, v_enu, a_enu, yaw_enu)
            return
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
        :meth:`heard_from`); its dialect and autopilot (system, component) once heard, for
        the relay's LAND should the station die."""
        fd = int(self.conn.port.fileno())
        own = {"dialect": self.dialect, "target": list(self.autopilot) if self.autopilot else None}
        if self.kind != "udp":
            return {"fd": fd, "kind": "stream", "dest": None, **own}
        return {"fd": fd, "kind": "udp", "dest": self.heard_from(), **own}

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
