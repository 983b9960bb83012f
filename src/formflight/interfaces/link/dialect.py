"""What an autopilot dialect is to the ground station: the template a new autopilot fills in.

Everything the station does differently for one autopilot firmware lives in one object,
a :class:`Dialect`; everything else (the link, the telemetry, frames, the station's tick) is
the same for all. :class:`formflight.interfaces.link.mavlink.MavlinkVehicle` holds its
vehicle's dialect as ``vehicle.dialect`` and asks it, never its name.

A new autopilot = one new module here plus one line in
:data:`formflight.interfaces.link.registry.DIALECTS`. Its module defines a frozen dataclass
that subclasses :class:`Dialect` and gives:

- **required fields** (no default in the base): ``name`` (the ``--autopilot`` value),
  ``label`` (as people write it, for messages), ``attitude_message`` (the attitude telemetry
  it streams, "ATTITUDE_QUATERNION" or "ATTITUDE"), ``params_bytewise`` (how it puts integer
  parameters in PARAM_VALUE until AUTOPILOT_VERSION says: :mod:`.params`), ``mission_mode``
  and ``land_mode`` (its own mission and its own LAND, as :class:`Mode`);
- **required method**: :meth:`Dialect.command_mode` (the mode that flies each command: "attitude",
  "acceleration" or "position" targets);
- **optional fields and methods**, whose defaults are MAVLink's common behaviour: how a
  mode, arming, a kill, a landing and a take-off are sent (:meth:`Dialect.mode_commands`,
  :meth:`Dialect.arm_command`, :meth:`Dialect.kill_command`, :meth:`Dialect.land_commands`,
  :meth:`Dialect.takeoff_command`), whether it flies its own take-off
  (:meth:`Dialect.flies_own_takeoff`), how an acceleration target is encoded
  (:meth:`Dialect.acceleration_target`), its stream requests (``stream_fallback``,
  ``data_streams``, ``streams_before_offboard``), its landing (``lands_gently``,
  ``descends_by_position``, ``relay_position_mode``), the parameters the station reads and
  judges (``failsafe_params``, ``height_params``, ``tuning_params``, ``hover_param``,
  ``gain_params`` with the firmware's defaults and the lab guide's values, and the checks
  :meth:`Dialect.failsafe_problems`, :meth:`Dialect.height_problems`,
  :meth:`Dialect.tuning_problems`), and its advice texts (:meth:`Dialect.telemetry_hint`,
  ``origin_hint``, ``vision_hint``).

Frames: every vector a dialect method takes or returns is already NED (the vehicle converts
at its edge, :mod:`.frames`); units SI.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

from .protocol import (
    FORCE_DISARM,
    MASK_ACCELERATION_YAW,
    MAV_CMD_ARM,
    MAV_CMD_LAND,
    MAV_CMD_SET_MODE,
    MAV_CMD_TAKEOFF,
)

#: a 3-vector [m, m/s or m/s^2; NED]
Vec3 = tuple[float, float, float]

HOVER_RANGE = (0.1, 0.8)  # a hover thrust outside this is a wrong parameter, not a vehicle
GAIN_TOLERANCE = 0.25  # relative difference of attitude gains reported by :meth:`Dialect.gain_advice`
ZERO: Vec3 = (0.0, 0.0, 0.0)


class Command(NamedTuple):
    """One COMMAND_LONG: its id (MAV_CMD), its parameters (up to 7; the rest are 0) and what
    it asks, in words (the name a refusal is reported under)."""

    id: int
    params: tuple[float, ...]
    what: str


@dataclass(frozen=True)
class Mode:
    """An autopilot's custom flight mode: how MAV_CMD_DO_SET_MODE asks for it (``main``
    as param2, ``sub`` as param3, with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED as param1) and how a
    HEARTBEAT shows it: its ``custom_mode`` masked with ``mask`` equals ``shows``."""

    name: str
    main: int
    sub: int
    shows: int
    mask: int = 0xFFFFFFFF

    def shown_by(self, custom_mode: int) -> bool:
        """Whether a HEARTBEAT's ``custom_mode`` says the vehicle is in this mode."""
        return (int(custom_mode) & self.mask) == self.shows


def not_read(names: tuple[str, ...], params: Mapping[str, float]) -> list[str]:
    """One "NAME: not read (no PARAM_VALUE)" for each of ``names`` missing from ``params``."""
    return [f"{n}: not read (no PARAM_VALUE)" for n in names if n not in params]


def value_name(table: Mapping[int, str], value: float) -> str:
    """The meaning of an enumerated parameter's ``value`` in ``table`` ("unknown" if none)."""
    return table.get(int(value), "unknown")


@dataclass(frozen=True, eq=False)
class Dialect(ABC):
    """One autopilot firmware as the ground station speaks to it (the module docstring is the
    contract). Instances are immutable and shared by every vehicle of that firmware."""

    #: the ``--autopilot`` value ("px4", "ardupilot") and the firmware's name in messages
    name: str
    label: str
    #: the attitude telemetry it streams (LOCAL_POSITION_NED and SYS_STATUS are common)
    attitude_message: str
    #: integers in PARAM_VALUE bytewise (True) or C-cast (False) until AUTOPILOT_VERSION
    #: says (:func:`formflight.interfaces.link.params.bytewise_from_capabilities`)
    params_bytewise: bool
    #: its own mission (a leader flying on its own) and its own LAND mode
    mission_mode: Mode
    land_mode: Mode
    #: a repeated stream request also sends REQUEST_DATA_STREAM for the message's group
    #: (``data_streams``: message type -> (MAV_DATA_STREAM id, the parameter that sets its rate))
    stream_fallback: bool = False
    data_streams: Mapping[str, tuple[int, str]] = field(default_factory=dict)
    #: it accepts its command mode only while a setpoint stream is flowing (the station sends
    #: a neutral attitude target in pre-flight)
    streams_before_offboard: bool = False
    #: its own LAND, asked in the air, touches down slowly (under 0.3 m/s); if not, it is
    #: flown down by position targets first (the station's ceiling rule, its exit)
    lands_gently: bool = False
    #: the vision relay flies it down by position targets when the station is gone, in
    #: ``relay_position_mode`` (None: its command mode takes position targets) before its LAND
    descends_by_position: bool = False
    relay_position_mode: Mode | None = None
    #: failsafe parameters read before take-off, their firmware defaults (with others the
    #: emulator needs) and the lab guide's values (:mod:`.failsafe`)
    failsafe_params: tuple[str, ...] = ()
    failsafe_defaults: Mapping[str, float] = field(default_factory=dict)
    failsafe_lab_values: Mapping[str, float] = field(default_factory=dict)
    #: with its own estimate as the station's mocap: the parameters choosing its height source
    height_params: tuple[str, ...] = ()
    #: the parameters the commands depend on (:mod:`.tuning`), defaults and lab values
    tuning_params: tuple[str, ...] = ()
    tuning_defaults: Mapping[str, float] = field(default_factory=dict)
    tuning_lab_values: Mapping[str, float] = field(default_factory=dict)
    #: its hover thrust (fraction 0..1) and onboard angle P gains (roll, pitch) [1/s]
    hover_param: str = ""
    gain_params: tuple[str, str] = ("", "")
    #: pre-flight hints when its estimate is far from mocap: what to set before its EKF takes
    #: its own origin, and how to make it fuse vision
    origin_hint: str = ""
    vision_hint: str = ""

    # ---- modes and commands -------------------------------------------------------------

    @abstractmethod
    def command_mode(self, command: str) -> Mode:
        """The mode that flies ``command`` ("attitude", "acceleration", "position") targets
        (every dialect names its own: the one method a new dialect must write)."""

    def mode_name(self, command: str) -> str:
        """The name of :meth:`command_mode` (e.g. "OFFBOARD", "GUIDED_NOGPS")."""
        return self.command_mode(command).name

    def mode_commands(self, mode: Mode) -> list[Command]:
        """The commands that switch to ``mode``: MAV_CMD_DO_SET_MODE (custom mode)."""
        return [Command(MAV_CMD_SET_MODE, (1.0, float(mode.main), float(mode.sub)), f"mode {mode.name}")]

    def arm_command(self, on: bool) -> Command:
        """Arm (``on``) or disarm: MAV_CMD_COMPONENT_ARM_DISARM."""
        return Command(MAV_CMD_ARM, (1.0 if on else 0.0,), "arm" if on else "disarm")

    def kill_command(self) -> Command:
        """Motors off now, in flight too: MAV_CMD_COMPONENT_ARM_DISARM with the force magic."""
        return Command(MAV_CMD_ARM, (0.0, float(FORCE_DISARM)), "force-disarm")

    def land_commands(self) -> list[Command]:
        """Its own landing: the switch to :attr:`land_mode`, then MAV_CMD_NAV_LAND as well."""
        return [*self.mode_commands(self.land_mode), Command(MAV_CMD_LAND, (), "land")]

    def takeoff_command(self, height_m: float) -> Command:
        """MAV_CMD_NAV_TAKEOFF to ``height_m`` [m] above the take-off point (param7; ArduCopter
        reads it relative to home, its pad)."""
        nan = float("nan")
        return Command(MAV_CMD_TAKEOFF, (0.0, 0.0, 0.0, nan, nan, nan, float(height_m)), "take-off")

    def flies_own_takeoff(self, command: str) -> bool:
        """Whether, flying ``command`` targets, the autopilot takes off by itself
        (:meth:`takeoff_command`) and the station sends targets only from the join on."""
        return False

    def acceleration_target(self, a_ned: Vec3, p_ned: Vec3, v_ned: Vec3) -> tuple[int, Vec3, Vec3, Vec3]:
        """SET_POSITION_TARGET_LOCAL_NED for a commanded acceleration ``a_ned`` [m/s^2,
        gravity excluded] of a vehicle at ``p_ned`` [m] moving at ``v_ned`` [m/s]: (type mask,
        position, velocity, acceleration). Default: acceleration only (mask 2111)."""
        return MASK_ACCELERATION_YAW, ZERO, ZERO, a_ned

    # ---- pre-flight -------------------------------------------------------------------

    def telemetry_hint(self, typ: str, hz: float) -> tuple[str, str]:
        """For a stream ``typ`` that does not arrive though asked at ``hz`` [Hz]: (how it was
        asked, which parameter sets it)."""
        how = "MAV_CMD_SET_MESSAGE_INTERVAL"
        if self.stream_fallback and typ in self.data_streams:
            how += " and REQUEST_DATA_STREAM"
        return how, f"{self.label}: configure the link to stream {typ} at {hz:g} Hz"

    def params_needed(self, command: str, own_estimate: bool) -> tuple[str, ...]:
        """The parameters read before take-off: failsafes, the tuning ``command`` depends on,
        and with its own estimate as the mocap (``own_estimate``, ``--mocap mavlink``) its
        height source."""
        return self.failsafe_params + self.tuning_params + (self.height_params if own_estimate else ())

    def failsafe_problems(self, params: Mapping[str, float], ceiling_m: float) -> list[str]:
        """Each failsafe setting that would climb out of (or stay flying in) a lab whose
        ceiling is ``ceiling_m`` [m], as "NAME = value (meaning): why; set NAME = safe"; and
        each parameter that could not be read. ``params``: name -> value as read."""
        return not_read(self.failsafe_params, params)

    def height_problems(self, params: Mapping[str, float]) -> list[str]:
        """With its own position estimate as the station's only position source: each
        setting that makes its height drift, and each parameter not read."""
        return not_read(self.height_params, params)

    def thrust_problems(self, params: Mapping[str, float], command: str) -> list[str]:
        """How it would misread the thrust of ``command`` targets (default: it reads it as a
        thrust fraction): the dialect's own part of :meth:`tuning_problems`."""
        return []

    def tuning_problems(self, params: Mapping[str, float], command: str) -> list[str]:
        """What makes ``command`` targets unflyable with these parameters, as "NAME = value:
        why; set NAME = value" (empty: flyable); each parameter not read."""
        out = not_read(self.tuning_params, params) + self.thrust_problems(params, command)
        name = self.hover_param
        if command == "attitude" and name in params and not HOVER_RANGE[0] <= params[name] <= HOVER_RANGE[1]:
            out.append(
                f"{name} = {params[name]:g}: not a hover thrust (allowed {HOVER_RANGE[0]:g} to "
                f"{HOVER_RANGE[1]:g}); set it to the vehicle's hover thrust (docs/lab-guide.md)"
            )
        return out

    def hover_thrust(self, params: Mapping[str, float]) -> float:
        """Its hover thrust, fraction 0..1 of its maximum, as read (the firmware default if
        it was not read)."""
        return float(params.get(self.hover_param, self.tuning_defaults[self.hover_param]))

    def attitude_gain(self, params: Mapping[str, float]) -> tuple[float, float]:
        """Its onboard angle P gains (roll, pitch) [1/s] as read (firmware defaults if not)."""
        roll, pitch = (float(params.get(n, self.tuning_defaults[n])) for n in self.gain_params)
        return roll, pitch

    def default_attitude_gain(self) -> float:
        """The firmware's default onboard angle gain [1/s] (the lower of roll and pitch)."""
        return min(self.attitude_gain(self.tuning_defaults))

    def gain_advice(self, params: Mapping[str, float], att_rp: float) -> str:
        """ "" when its onboard attitude gains are within :data:`GAIN_TOLERANCE` of the
        scenario's ``att_rp`` [1/s]; otherwise what differs and the two ways to agree."""
        roll, pitch = self.attitude_gain(params)
        if max(abs(roll - att_rp), abs(pitch - att_rp)) <= GAIN_TOLERANCE * att_rp:
            return ""
        r, p = self.gain_params
        return (
            f"{r} = {roll:g}, {p} = {pitch:g}, but the scenario's gains assume an attitude "
            f"loop of autopilot.att_rp = {att_rp:g} 1/s: set {r} = {p} = {att_rp:g} to fly "
            f"as the scenario predicts, or set autopilot.att_rp = {min(roll, pitch):g} in the scenario to "
            f"predict this vehicle (`formflight simulate --firmware {self.name}` flies the firmware's "
            "defaults)"
        )
