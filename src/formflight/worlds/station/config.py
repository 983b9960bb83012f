"""The station's settings and limits: the safety settings a flight is given, the result it
returns, and the named constants every step shares (measured values say where from)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ...scenario import Scenario

#: after every vehicle is handed to its autopilot's LAND, how long they have to be confirmed
#: disarmed [s] (measured: PX4's land detector says ON_GROUND 1-3 s after touchdown,
#: ArduCopter's 1-2 s; docs/lab-guide.md)
DISARM_TIMEOUT_S = 10.0
#: telemetry the station asks each autopilot for [Hz] ("attitude": ATTITUDE_QUATERNION on
#: PX4, ATTITUDE on ArduPilot), and the least it accepts in pre-flight [Hz]
TELEMETRY_HZ = {"LOCAL_POSITION_NED": 50.0, "attitude": 50.0, "SYS_STATUS": 2.0}
#: asked for but not required: the autopilot's land detector (an autopilot without it is
#: disarmed by its own LAND)
OPTIONAL_TELEMETRY_HZ = {"EXTENDED_SYS_STATE": 10.0}
#: AUTOPILOT_VERSION (how integer parameters are encoded) is waited for this long before the
#: dialect's own encoding is assumed [s]
VERSION_WAIT_S = 3.0
MIN_TELEMETRY_HZ = {"LOCAL_POSITION_NED": 10.0, "attitude": 10.0, "SYS_STATUS": 0.5}
PAD_TOLERANCE_M = 0.3  # pre-flight: a vehicle must stand within this of its pad (horizontally)
ON_FLOOR_M = 0.3
#: with the autopilots' estimates as mocap (``--mocap mavlink``) each position may be off by
#: this much (measured on PX4 with simulated GPS: 0.14-0.19 m): the separation rule adds it
#: for both vehicles of a pair
ESTIMATE_ERROR_M = 0.2
#: with real mocap: the farthest a vehicle's own position estimate may be from mocap before
#: take-off, and in flight (for longer than the grace time it lands) [m, s]
ESTIMATE_PREFLIGHT_M = 0.3
ESTIMATE_FLIGHT_M = 0.5
#: an estimate whose height alone is off by more than this [m] has the wrong EKF origin altitude
ORIGIN_ALTITUDE_M = 5.0
ESTIMATE_GRACE_S = 0.5  # pre-flight: ... and no higher than this (it is on the floor, not held up)
#: a refused arm or mode change is retried with the next command (every 0.5 s); after this
#: many refusals of one vehicle the flight is aborted before take-off (everyone lands)
MAX_REFUSALS = 6
#: the schedule waits before take-off for every autopilot to confirm (by its heartbeat) that
#: it is armed and in the command mode; after this long the flight is aborted
ARM_TIMEOUT_S = 5.0
#: when the formation begins every vehicle must be within this of its take-off height [m]
TAKEOFF_TOLERANCE_M = 0.10
#: the longest the schedule waits at the end of the take-off for every vehicle to reach its
#: height [s] (PX4 in position mode: COM_SPOOLUP_TIME 1 s + MPC_TKO_RAMP_T 3 s, measured on
#: its SITL build; ArduCopter: 1.9 s from MAV_CMD_NAV_TAKEOFF to lift-off)
TAKEOFF_WAIT_S = 8.0
#: a vehicle reported out of the command mode (or disarmed) in flight for this long is left
#: to its autopilot: every heartbeat in it said so (two, at 1 Hz)
TAKEN_CONFIRM_S = 1.5
#: an external leader's planned mode changes (to its mission when the formation begins, back
#: to the command mode for the landing) are given this long to show in its heartbeats [s]
#: before it counts as taken (PX4 takes OFFBOARD only over a setpoint stream 0.8 s old)
MODE_SWITCH_S = 5.0
TAKEOFF_RETRY_S = 0.5  # ArduPilot GUIDED: MAV_CMD_NAV_TAKEOFF repeated until accepted


@dataclass(frozen=True)
class SafetyConfig:
    """The station's safety settings: the scenario's ``[safety]`` values and its vehicles'
    plausible speed (:meth:`from_scenario`, the one source of their defaults), which
    ``fly``'s options override, plus the link watchdog, which only a flight has."""

    geofence_margin_m: float
    min_separation_m: float
    mocap_timeout_s: float
    others_on_loss: str  # "land" | "hold" | "continue"
    max_speed_m_s: float  # Table I's 12 m/s (vehicle.max_speed_m_s): faster mocap jumps are implausible
    link_timeout_s: float = 1.5  # a flight's own: no valid message for this long [s]

    @classmethod
    def from_scenario(cls, sc: Scenario, **overrides: Any) -> SafetyConfig:
        """The scenario's rules (``overrides`` that are None keep the scenario's value)."""
        s = sc.safety
        own = {
            "geofence_margin_m": s.geofence_margin_m,
            "min_separation_m": s.separation_fraction * sc.formation.min_separation_m,
            "mocap_timeout_s": s.mocap_timeout_s,
            "others_on_loss": s.on_loss,
            "max_speed_m_s": sc.vehicle.max_speed_m_s,
        }
        return cls(**{**own, **{k: v for k, v in overrides.items() if v is not None}})


@dataclass
class FlightResult:
    completed: bool
    reason: str
    events: list = field(default_factory=list)
    log_dir: Path | None = None
