"""A vehicle's telemetry as the ground station keeps it: the newest of each message from
its autopilot, converted to the mocap frame (ENU, FLU body) and SI units, host-stamped.

:func:`record` decodes one message (already attributed to the vehicle by
:meth:`formflight.interfaces.link.mavlink.MavlinkVehicle.poll`) into a :class:`Telemetry`.
Every timestamp is the host time ``t`` [s] the caller read from its clock.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from . import params as param_codec
from .frames import euler_to_quat_frd, ned_to_enu, quat_ned_to_enu
from .protocol import REFUSED, SENSOR_PREARM_CHECK, SEV_WARNING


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
        """How many ``typ`` messages arrived per second over the last ``window_s`` [s]
        before host time ``now`` [s]."""
        got = self.arrivals.get(typ, ())
        return sum(1 for t in got if now - t <= window_s) / window_s

    def arrived(self, typ: str, t: float) -> None:
        """Count one valid message of type ``typ`` from the vehicle at host time ``t`` [s]."""
        self.rx_messages += 1
        self.t_rx = t
        got = self.arrivals.get(typ)
        if got is None:
            got = self.arrivals[typ] = deque(maxlen=512)
        got.append(t)

    def reason(self, t: float, window_s: float = 2.0) -> str:
        """The newest warning-or-worse STATUSTEXT of the ``window_s`` [s] before host time
        ``t`` [s]: the autopilot's reason for a refusal (it sends the text just before the ACK)."""
        for tt, severity, text in reversed(self.texts):
            if t - tt > window_s:
                break
            if severity <= SEV_WARNING:
                return text
        return ""

    def set_capabilities(self, capabilities: int) -> None:
        """AUTOPILOT_VERSION's capability bits: how integer parameters are encoded. The
        parameters read before it are decoded again."""
        self.capabilities = capabilities
        self.bytewise = param_codec.bytewise_from_capabilities(capabilities, self.bytewise)
        for name, (value, typ) in self.params_raw.items():
            self.params[name] = param_codec.decode(value, typ, self.bytewise)


def _text(value: Any) -> str:
    return (value.decode(errors="replace") if isinstance(value, bytes) else str(value)).rstrip("\x00")


def _position(tm: Telemetry, m: Any, t: float, asked: Mapping[int, str]) -> None:
    tm.t_position = t
    boot = m.time_boot_ms / 1000.0
    if boot < tm.t_position_boot:  # the autopilot rebooted (or wrapped): start again
        tm._boot_offset = math.inf
    tm.t_position_boot = boot
    tm._boot_offset = min(tm._boot_offset + 1e-4, t - boot)
    tm.t_position_stamp = boot + tm._boot_offset
    tm.position = ned_to_enu((m.x, m.y, m.z))
    tm.velocity = ned_to_enu((m.vx, m.vy, m.vz))


def _attitude_quaternion(tm: Telemetry, m: Any, t: float, asked: Mapping[int, str]) -> None:
    tm.quaternion = quat_ned_to_enu((m.q1, m.q2, m.q3, m.q4))


def _attitude(tm: Telemetry, m: Any, t: float, asked: Mapping[int, str]) -> None:
    if "ATTITUDE_QUATERNION" not in tm.arrivals:  # roll, pitch, yaw [rad], NED/FRD
        tm.quaternion = quat_ned_to_enu(euler_to_quat_frd(m.roll, m.pitch, m.yaw))


def _sys_status(tm: Telemetry, m: Any, t: float, asked: Mapping[int, str]) -> None:
    tm.battery_v = m.voltage_battery / 1000.0 if m.voltage_battery != 65535 else math.nan
    if int(m.onboard_control_sensors_present) & SENSOR_PREARM_CHECK:
        tm.prearm_ok = bool(int(m.onboard_control_sensors_health) & SENSOR_PREARM_CHECK)


def _command_ack(tm: Telemetry, m: Any, t: float, asked: Mapping[int, str]) -> None:
    cmd, res = int(m.command), int(m.result)
    tm.acks.append((cmd, res))
    if res in REFUSED:
        tm.refusals.append((t, asked.get(cmd, f"command {cmd}"), REFUSED[res], tm.reason(t)))


def _param_value(tm: Telemetry, m: Any, t: float, asked: Mapping[int, str]) -> None:
    pid = _text(m.param_id)
    tm.params_raw[pid] = (float(m.param_value), int(m.param_type))
    tm.params[pid] = param_codec.decode(m.param_value, m.param_type, tm.bytewise)


def _autopilot_version(tm: Telemetry, m: Any, t: float, asked: Mapping[int, str]) -> None:
    tm.set_capabilities(int(m.capabilities))


def _extended_sys_state(tm: Telemetry, m: Any, t: float, asked: Mapping[int, str]) -> None:
    tm.landed_state = int(m.landed_state)
    tm.t_landed_state = t


def _statustext(tm: Telemetry, m: Any, t: float, asked: Mapping[int, str]) -> None:
    tm.texts.append((t, int(m.severity), _text(m.text).strip()))


#: the decoder of each message type the station reads (HEARTBEAT is the vehicle's own)
DECODERS: dict[str, Callable[[Telemetry, Any, float, Mapping[int, str]], None]] = {
    "LOCAL_POSITION_NED": _position,
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "ATTITUDE": _attitude,
    "SYS_STATUS": _sys_status,
    "COMMAND_ACK": _command_ack,
    "PARAM_VALUE": _param_value,
    "AUTOPILOT_VERSION": _autopilot_version,
    "EXTENDED_SYS_STATE": _extended_sys_state,
    "STATUSTEXT": _statustext,
}


def record(tm: Telemetry, m: Any, typ: str, t: float, asked: Mapping[int, str]) -> None:
    """Decode message ``m`` of type ``typ`` into ``tm`` at host time ``t`` [s]; ``asked``:
    what the last command of each id asked (a refusal's name). Other types are only counted."""
    decode = DECODERS.get(typ)
    if decode is not None:
        decode(tm, m, t, asked)
