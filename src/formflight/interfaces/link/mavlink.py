"""MAVLink to PX4 (OFFBOARD), ArduPilot (GUIDED) or any registered dialect's vehicles,
ground-station side.

Links: ``udpout:HOST:PORT`` or ``udp:HOST:PORT`` (the vehicle listens there),
``udpin:HOST:PORT`` (the station listens there), ``tcp:HOST:PORT``,
``serial:/dev/ttyUSB0:57600``. Frames are converted only here (``link.frames``): the caller
speaks ENU/FLU, SI units, and the thrust of an attitude target as a fraction 0..1 of the
vehicle's maximum total thrust. What differs between autopilots is asked of the vehicle's
dialect (:mod:`formflight.interfaces.link.dialect`), never tested by name here; the
telemetry is decoded by :mod:`formflight.interfaces.link.telemetry`. The MAVLink numbers are
:mod:`formflight.interfaces.link.protocol`'s, re-exported here.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from ...errors import UserError
from .ardupilot import APM_STREAMS
from .dialect import Command, Dialect
from .frames import enu_to_ned, quat_enu_to_ned, quat_to_euler_frd, yaw_enu_to_ned
from .protocol import (
    ALARM_WORDS,
    APM_AUTO,
    APM_GUIDED,
    APM_GUIDED_NOGPS,
    APM_LAND,
    APM_RTL,
    FORCE_DISARM,
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_NAMES,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    LANDED_UNDEFINED,
    MASK_ATTITUDE_THRUST,
    MASK_KINEMATIC_YAW,
    MASK_POSITION_YAW,
    MAV_CMD_ARM,
    MAV_CMD_LAND,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_CMD_SET_MODE,
    MAV_CMD_TAKEOFF,
    MAV_CMD_TERMINATE,
    MSG_AUTOPILOT_VERSION,
    NOT_ALARMS,
    PX4_AUTO,
    PX4_AUTO_LAND,
    PX4_AUTO_MISSION,
    PX4_AUTO_RTL,
    PX4_AUTO_TAKEOFF,
    PX4_OFFBOARD,
    PX4_SUB_LAND,
    PX4_SUB_MISSION,
    REFUSED,
    SENSOR_PREARM_CHECK,
    SEV_CRITICAL,
    SEV_WARNING,
    is_alarm,
    mavutil,
)
from .registry import get_dialect
from .telemetry import Telemetry, record

if TYPE_CHECKING:
    import numpy as np

    Vector = Sequence[float] | np.ndarray  # a 3-vector or quaternion, as a sequence or an array

__all__ = [
    "ALARM_WORDS",
    "APM_AUTO",
    "APM_GUIDED",
    "APM_GUIDED_NOGPS",
    "APM_LAND",
    "APM_RTL",
    "APM_STREAMS",
    "FORCE_DISARM",
    "LANDED_IN_AIR",
    "LANDED_LANDING",
    "LANDED_NAMES",
    "LANDED_ON_GROUND",
    "LANDED_TAKEOFF",
    "LANDED_UNDEFINED",
    "MASK_POSITION_YAW",
    "MAV_CMD_ARM",
    "MAV_CMD_LAND",
    "MAV_CMD_REQUEST_MESSAGE",
    "MAV_CMD_SET_MESSAGE_INTERVAL",
    "MAV_CMD_SET_MODE",
    "MAV_CMD_TAKEOFF",
    "MAV_CMD_TERMINATE",
    "MSG_AUTOPILOT_VERSION",
    "MSG_BYTES",
    "NOT_ALARMS",
    "PX4_AUTO",
    "PX4_AUTO_LAND",
    "PX4_AUTO_MISSION",
    "PX4_AUTO_RTL",
    "PX4_AUTO_TAKEOFF",
    "PX4_OFFBOARD",
    "PX4_SUB_LAND",
    "PX4_SUB_MISSION",
    "REFUSED",
    "SENSOR_PREARM_CHECK",
    "SEV_CRITICAL",
    "SEV_WARNING",
    "MavlinkVehicle",
    "Telemetry",
    "is_alarm",
    "link_budget",
    "load_signing_key",
    "mavutil",
    "parse_link",
]

MSG_BYTES = {
    "SET_ATTITUDE_TARGET": 51,
    "SET_POSITION_TARGET_LOCAL_NED": 65,
    "VISION_POSITION_ESTIMATE": 48,
    "HEARTBEAT": 21,
}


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


class MavlinkVehicle:
    """One vehicle on one link (one radio per vehicle: mocap messages carry no target).

    Args:
        name: the vehicle's name (its mocap rigid body).
        url: its link (:func:`parse_link`).
        dialect: its autopilot, a registered name ("px4", "ardupilot") or a
            :class:`~formflight.interfaces.link.dialect.Dialect`; kept as :attr:`dialect`.
        signing_key: MAVLink 2 signing secret (32 bytes), or None.
        command: what the station sends: "attitude", "acceleration" or "position" targets.
        clock: host time [s], read for every timestamp the vehicle takes (arrivals,
            heartbeats, refusals, the boot time its messages are stamped with);
            ``time.monotonic`` unless a simulated clock drives it.

    Raises:
        UserError: an unknown dialect, or a link that cannot be opened.
    """

    def __init__(
        self,
        name: str,
        url: str,
        dialect: str | Dialect = "px4",
        signing_key: bytes | None = None,
        command: str = "attitude",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        #: the autopilot's dialect: everything the station does differently for it
        self.dialect: Dialect = get_dialect(dialect)
        self.command = command
        self.clock = clock
        mu = mavutil()
        self.name, self.url = name, url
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
        self._boot = clock()
        self.tm.bytewise = self.dialect.params_bytewise
        self.land_asked: int | None = None  # index in tm.acks of the first LAND request

    # ---- reading --------------------------------------------------------------------

    def _capabilities(self, capabilities: int) -> None:
        """AUTOPILOT_VERSION's capability bits (:meth:`Telemetry.set_capabilities`)."""
        self.tm.set_capabilities(capabilities)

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
        """Read every pending message (non-blocking); returns how many were read. Only the
        first autopilot heard (its HEARTBEAT) is this link's vehicle; what others send is
        counted as foreign and dropped."""
        msgs = self._datagrams() if self.kind == "udp" else self._stream()
        for m in msgs:
            t = self.clock()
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
            self.tm.arrived(typ, t)
            if typ == "HEARTBEAT":
                if src == self.autopilot:
                    self.tm.t_heartbeat = t
                    self.tm.armed = bool(m.base_mode & 128)
                    self.tm.custom_mode = int(m.custom_mode)
            else:
                record(self.tm, m, typ, t, self.asked)
        return len(msgs)

    @staticmethod
    def _is_autopilot(m: Any) -> bool:
        mu = mavutil().mavlink
        return int(m.autopilot) != mu.MAV_AUTOPILOT_INVALID and int(m.type) not in (
            mu.MAV_TYPE_GCS,
            mu.MAV_TYPE_ONBOARD_CONTROLLER,
        )

    def alarms_since(self, t0: float) -> list[str]:
        """The autopilot's STATUSTEXTs since host time ``t0`` [s] that say the flight went
        wrong: :data:`ALARM_WORDS` at warning or worse, or anything critical or worse that is
        not a refusal or pre-arm report (:data:`NOT_ALARMS`)."""
        return [text for tt, severity, text in self.tm.texts if tt >= t0 and is_alarm(severity, text)]

    def _reason(self, t: float, window_s: float = 2.0) -> str:
        """The autopilot's reason for a refusal at host time ``t`` [s] (:meth:`Telemetry.reason`)."""
        return self.tm.reason(t, window_s)

    # ---- commands -------------------------------------------------------------------

    def _count(self, kind: str) -> None:
        self.sent += 1
        self.sent_by_kind[kind] += 1

    def _ms(self) -> int:
        """Milliseconds since this vehicle was opened (by :attr:`clock`), as messages carry."""
        return int((self.clock() - self._boot) * 1000) & 0xFFFFFFFF

    def _command(self, cmd: int, *params: float, what: str = "") -> None:
        self.asked[cmd] = what or f"command {cmd}"
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.mav.command_long_send(self.target, 1, cmd, 0, *p)
        self._count("command")

    def _send(self, *commands: Command) -> None:
        """Send each of the dialect's commands (COMMAND_LONG)."""
        for c in commands:
            self._command(c.id, *c.params, what=c.what)

    def request_version(self) -> None:
        """MAV_CMD_REQUEST_MESSAGE for AUTOPILOT_VERSION (its capabilities: parameter encoding)."""
        self._command(MAV_CMD_REQUEST_MESSAGE, float(MSG_AUTOPILOT_VERSION), what="request AUTOPILOT_VERSION")

    def request_params(self, names: Sequence[str]) -> None:
        """PARAM_REQUEST_READ for each name (answered with PARAM_VALUE, read by :meth:`poll`)."""
        for name in names:
            self.mav.param_request_read_send(self.target, 1, name.encode(), -1)
            self._count("command")

    def request_streams(self, rates_hz: dict[str, float], fallback: bool = False) -> None:
        """Ask the autopilot to stream each message at its rate [Hz]:
        MAV_CMD_SET_MESSAGE_INTERVAL. With ``fallback`` (a repeated request: the interval
        commands were refused or not honoured), a dialect with ``stream_fallback``
        (ArduPilot) also gets REQUEST_DATA_STREAM for the stream group that carries it
        (``dialect.data_streams``, ArduPilot :data:`APM_STREAMS`: it sets the link's SRn_* rates)."""
        mu = mavutil().mavlink
        groups = self.dialect.data_streams if fallback and self.dialect.stream_fallback else {}
        for typ, hz in rates_hz.items():
            msg_id = getattr(mu, f"MAVLINK_MSG_ID_{typ}")
            self._command(MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6 / hz, what=f"interval {typ}")
            if typ in groups:
                stream, _ = groups[typ]
                self.mav.request_data_stream_send(self.target, 1, stream, max(1, round(hz)), 1)
                self._count("command")

    def heartbeat(self) -> None:
        """The ground station's HEARTBEAT (MAV_TYPE_GCS)."""
        mu = mavutil()
        self.mav.heartbeat_send(mu.mavlink.MAV_TYPE_GCS, mu.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self._count("heartbeat")

    def arm(self, on: bool = True) -> None:
        """Arm (``on``) or disarm, as the dialect asks (:meth:`Dialect.arm_command`)."""
        self._send(self.dialect.arm_command(on))

    def kill(self) -> None:
        """Motors off now: force-disarm (works in flight on PX4 and ArduPilot)."""
        self._send(self.dialect.kill_command())

    def takeoff(self, height_m: float) -> None:
        """The autopilot's own take-off to ``height_m`` [m] above the take-off point
        (MAV_CMD_NAV_TAKEOFF, :meth:`Dialect.takeoff_command`): ``fly`` uses it where
        :meth:`Dialect.flies_own_takeoff` (ArduCopter in GUIDED, where a landed copter ignores
        position and acceleration targets)."""
        self._send(self.dialect.takeoff_command(height_m))

    # ---- modes ----------------------------------------------------------------------

    @property
    def command_mode(self) -> int:
        """The custom (main) mode number that honours :attr:`command`
        (:meth:`Dialect.command_mode`: PX4 OFFBOARD; ArduCopter GUIDED_NOGPS for attitude
        targets, GUIDED for position and acceleration targets)."""
        return self.dialect.command_mode(self.command).main

    @property
    def mode_name(self) -> str:
        """The name of the command mode ("OFFBOARD", "GUIDED_NOGPS", "GUIDED", ...)."""
        return self.dialect.mode_name(self.command)

    def in_command_mode(self) -> bool:
        """Whether the last HEARTBEAT says the vehicle is in its command mode."""
        return self.dialect.command_mode(self.command).shown_by(self.tm.custom_mode)

    def set_offboard(self) -> None:
        """Switch to the command mode (:meth:`Dialect.mode_commands`, MAV_CMD_DO_SET_MODE)."""
        self._send(*self.dialect.mode_commands(self.dialect.command_mode(self.command)))

    def set_mission(self) -> None:
        """Switch to the autopilot's own mission (PX4 AUTO.MISSION, ArduCopter AUTO): for a
        leader that flies on its own while the station flies its followers."""
        self._send(*self.dialect.mode_commands(self.dialect.mission_mode))

    def in_mission_mode(self) -> bool:
        """Whether the last HEARTBEAT says the vehicle flies its own mission."""
        return self.dialect.mission_mode.shown_by(self.tm.custom_mode)

    def land(self) -> None:
        """The autopilot's own landing (no position control from the station needed): its
        LAND mode (PX4 AUTO.LAND, ``px4_custom_mode.h``: main 4, sub 6; ArduCopter LAND, 9),
        which both firmwares honour from any armed mode, then MAV_CMD_NAV_LAND as well
        (:meth:`Dialect.land_commands`). Repeat until :meth:`in_land_mode` (a lost datagram
        must not leave it flying)."""
        if self.land_asked is None:
            self.land_asked = len(self.tm.acks)  # the acks from here on answer the LAND requests
        self._send(*self.dialect.land_commands())

    @property
    def lands_gently(self) -> bool:
        """Whether the autopilot's own LAND, asked in the air, touches down slowly (under
        0.3 m/s): ArduCopter at LAND_SPEED (30 cm/s in the lab guide), not PX4, whose
        MPC_LAND_SPEED is at least 0.6 m/s (0.35-0.38 m/s at contact measured on its SITL
        build). A vehicle that does not is flown down by position targets first (the vision
        relay, when the station dies: :mod:`formflight.interfaces.mocap.relay`)."""
        return self.dialect.lands_gently

    def in_land_mode(self) -> bool:
        """Whether the last HEARTBEAT says the vehicle is in its own LAND mode."""
        return self.dialect.land_mode.shown_by(self.tm.custom_mode)

    def land_accepted(self) -> bool:
        """Whether the autopilot accepted the last LAND request (its COMMAND_ACK) or its
        heartbeat already shows LAND: the station may stop sending setpoints."""
        if self.in_land_mode():
            return True
        if self.land_asked is None:
            return False
        ids = {c.id for c in self.dialect.land_commands()}
        return any(cmd in ids and res == 0 for cmd, res in self.tm.acks[self.land_asked :])

    # ---- setpoints ------------------------------------------------------------------

    def send_neutral(self, p_enu: Vector, hover_frac: float) -> None:
        """The command that leaves the vehicle safe if nothing follows it: in attitude mode
        level at the hover thrust ``hover_frac`` (0..1); otherwise a position target at
        ``p_enu`` [m] with zero velocity and acceleration (held by the firmware for as long
        as it is in the mode: neither GUID_TIMEOUT nor a zero acceleration lets it coast)."""
        if self.command == "attitude":
            self.send_attitude((1.0, 0.0, 0.0, 0.0), hover_frac)
        else:
            self.send_velocity_acceleration(p_enu, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    def send_attitude(self, q_enu: Vector, thrust_frac: float) -> None:
        """SET_ATTITUDE_TARGET: attitude (w, x, y, z; body FLU -> ENU) and thrust 0..1."""
        q = quat_enu_to_ned(q_enu)
        thrust = float(min(1.0, max(0.0, thrust_frac)))
        self.mav.set_attitude_target_send(
            self._ms(), self.target, 1, MASK_ATTITUDE_THRUST, list(q), 0.0, 0.0, 0.0, thrust
        )
        self._count("setpoint")

    def _position_target(
        self,
        mask: int,
        p_ned: Sequence[float],
        v_ned: Sequence[float],
        a_ned: Sequence[float],
        yaw_enu: float,
    ) -> None:
        """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) with type mask ``mask``."""
        x, y, z = p_ned
        vx, vy, vz = v_ned
        ax, ay, az = a_ned
        self.mav.set_position_target_local_ned_send(
            self._ms(), self.target, 1, 1, mask, x, y, z, vx, vy, vz, ax, ay, az, yaw_enu_to_ned(yaw_enu), 0
        )
        self._count("setpoint")

    def send_position(self, p_enu: Vector, yaw_enu: float = 0.0) -> None:
        """SET_POSITION_TARGET_LOCAL_NED (position [m, ENU] + yaw [rad, ENU])."""
        self._position_target(MASK_POSITION_YAW, enu_to_ned(p_enu), (0, 0, 0), (0, 0, 0), yaw_enu)

    def send_velocity_acceleration(
        self, p_enu: Vector, v_enu: Vector, a_enu: Vector, yaw_enu: float = 0.0
    ) -> None:
        """SET_POSITION_TARGET_LOCAL_NED with position [m], velocity [m/s] and acceleration
        [m/s^2] (ENU; mask 2048)."""
        self._position_target(
            MASK_KINEMATIC_YAW, enu_to_ned(p_enu), enu_to_ned(v_enu), enu_to_ned(a_enu), yaw_enu
        )

    def send_acceleration(self, a_enu: Vector, p_enu: Vector, v_enu: Vector, yaw_enu: float = 0.0) -> None:
        """The commanded acceleration ``a_enu`` [m/s^2, gravity excluded], as the autopilot
        will fly it (:meth:`Dialect.acceleration_target`): PX4 takes an acceleration-only
        target (mask 2111) as the acceleration setpoint of its offboard control; ArduCopter
        gets a whole kinematic target (mask 2048) with the vehicle's own position ``p_enu``
        [m] and velocity ``v_enu`` [m/s] (mocap), so that it flies the acceleration as the
        feed-forward."""
        mask, p, v, a = self.dialect.acceleration_target(
            enu_to_ned(a_enu), enu_to_ned(p_enu), enu_to_ned(v_enu)
        )
        self._position_target(mask, p, v, a, yaw_enu)

    def send_vision(self, p_enu: Vector, q_enu: Vector, t_host: float) -> None:
        """VISION_POSITION_ESTIMATE (mocap into the autopilot's estimator; covariance unknown)."""
        x, y, z = enu_to_ned(p_enu)
        roll, pitch, yaw = quat_to_euler_frd(quat_enu_to_ned(q_enu))
        self.mav.vision_position_estimate_send(
            int(t_host * 1e6), x, y, z, roll, pitch, yaw, [math.nan] + [0.0] * 20
        )
        self._count("vision")

    # ---- the link -------------------------------------------------------------------

    def relay_endpoint(self) -> dict:
        """This link as the vision relay (:mod:`formflight.interfaces.mocap.relay`) uses it: its file
        descriptor (inherited by the mocap reader process), ``"udp"`` (datagrams) or
        ``"stream"`` (serial, TCP), and for UDP where it sends: a ``udpout:`` link's
        destination, a ``udpin:`` link's vehicle once heard (None before: see
        :meth:`heard_from`); its dialect's name and autopilot (system, component) once heard,
        for the relay's LAND should the station die."""
        fd = int(self.conn.port.fileno())
        own = {"dialect": self.dialect.name, "target": list(self.autopilot) if self.autopilot else None}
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

    def close(self) -> None:
        """Close the link (errors of an already closed one are ignored)."""
        with contextlib.suppress(OSError):
            self.conn.close()
