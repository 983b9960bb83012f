"""The autopilot parameters the station's commands depend on, besides the failsafes
(:mod:`formflight.interfaces.link.failsafe`): how an attitude target's thrust is read, the hover
thrust, and the onboard attitude loop's gain.

- **Thrust semantics.** ArduCopter reads SET_ATTITUDE_TARGET's ``thrust`` as a climb rate
  (0.5 = hold height, 1 = climb at WPNAV_SPEED_UP, 0 = descend at WPNAV_SPEED_DN) unless
  GUID_OPTIONS bit 3 ("SetAttitudeTarget interprets Thrust As Thrust", value 8) is set
  (``ArduCopter/mode.h`` enum GuidedOptions, ``GCS_Mavlink.cpp``
  handle_message_set_attitude_target). The station's attitude command is a thrust, so it
  refuses ArduPilot attitude mode without that bit. PX4 always reads it as normalised thrust.
- **Hover thrust.** The station's thrust is a force [N]; the autopilot wants a fraction
  0..1. The station scales by the hover thrust the autopilot reports: ArduCopter
  MOT_THST_HOVER (learned in flight and saved with the default MOT_HOVER_LEARN = 2,
  ``AP_MotorsMulticopter.cpp``), PX4 MPC_THR_HOVER (``mc_pos_control_params.c``; PX4's hover
  thrust estimator does not write it back, so a lab sets it from a log). Thrust fraction =
  hover x (force / (m g)), with the linearised thrust both firmwares command (ArduCopter
  MOT_THST_EXPO, PX4 THR_MDL_FAC).
- **Attitude-loop gain.** The station's outer-loop gains were designed, and ``simulate``
  predicts, for the scenario's onboard attitude gain ``autopilot.att_rp`` [1/s]. The
  firmware's angle P gain (PX4 MC_ROLL_P / MC_PITCH_P, ``mc_att_control_params.c``;
  ArduCopter ATC_ANG_RLL_P / ATC_ANG_PIT_P, ``AC_AttitudeControl_Multi.cpp``) is the same
  quantity: the rate a small angle error is closed at. A mismatch is reported with the
  values that make the two agree (:func:`advice`).
"""

from __future__ import annotations

from collections.abc import Mapping

#: the parameters read from each dialect, in the order they are asked for
PARAMS = {
    "ardupilot": ("GUID_OPTIONS", "MOT_THST_HOVER", "ATC_ANG_RLL_P", "ATC_ANG_PIT_P"),
    "px4": ("MPC_THR_HOVER", "MC_ROLL_P", "MC_PITCH_P"),
}

#: the firmwares' defaults of the parameters the station reads (what a vehicle has before
#: the lab guide's settings; the simulated lab's other onboard parameters are its own:
#: ``formflight.worlds.sitl.px4``, ``formflight.worlds.sitl.ardupilot``). PX4's
#: MC_ROLL_P/MC_PITCH_P are 4.0 since PX4 PR 24968 (June 2025; 6.5 before,
#: ``mc_att_control_params.yaml``)
DEFAULTS: dict[str, dict[str, float]] = {
    "ardupilot": {"GUID_OPTIONS": 0.0, "MOT_THST_HOVER": 0.35, "ATC_ANG_RLL_P": 4.5, "ATC_ANG_PIT_P": 4.5},
    "px4": {"MPC_THR_HOVER": 0.5, "MC_ROLL_P": 4.0, "MC_PITCH_P": 4.0},
}

#: what the lab guide tells a lab to set (beside the failsafes)
LAB_VALUES = {"ardupilot": {"GUID_OPTIONS": 8.0}, "px4": {}}

THRUST_AS_THRUST = 8  # GUID_OPTIONS bit 3
HOVER_RANGE = (0.1, 0.8)  # a hover thrust outside this is a wrong parameter, not a vehicle
GAIN_TOLERANCE = 0.25  # relative difference of attitude gains reported by :func:`advice`


def hover_thrust(dialect: str, params: Mapping[str, float]) -> float:
    """The autopilot's hover thrust, fraction 0..1 of its maximum (MOT_THST_HOVER or
    MPC_THR_HOVER as read; the firmware default if it was not read)."""
    name = "MOT_THST_HOVER" if dialect == "ardupilot" else "MPC_THR_HOVER"
    return float(params.get(name, DEFAULTS[dialect][name]))


def attitude_gain(dialect: str, params: Mapping[str, float]) -> tuple[float, float]:
    """The onboard angle P gains (roll, pitch) [1/s] as read (firmware defaults if not)."""
    names = ("ATC_ANG_RLL_P", "ATC_ANG_PIT_P") if dialect == "ardupilot" else ("MC_ROLL_P", "MC_PITCH_P")
    return tuple(float(params.get(n, DEFAULTS[dialect][n])) for n in names)  # type: ignore[return-value]


def default_attitude_gain(dialect: str) -> float:
    """The firmware's default onboard angle gain [1/s], as the emulator flies it (one gain
    for roll and pitch: the lower), and ``simulate --firmware``."""
    return min(attitude_gain(dialect, DEFAULTS[dialect]))


def problems(dialect: str, params: Mapping[str, float], command: str) -> list[str]:
    """What makes the ``command`` mode ("attitude", "acceleration", "position") unflyable
    with these parameters, as "NAME = value: why; set NAME = value" (empty: flyable).
    ``params``: name -> value as read."""
    out = [f"{n}: not read (no PARAM_VALUE)" for n in PARAMS[dialect] if n not in params]
    if command == "attitude" and dialect == "ardupilot" and "GUID_OPTIONS" in params:
        v = int(params["GUID_OPTIONS"])
        if not v & THRUST_AS_THRUST:
            out.append(
                f"GUID_OPTIONS = {v}: ArduCopter reads an attitude target's thrust as a climb rate "
                f"(0.5 = hold) unless bit 3 is set; set GUID_OPTIONS = {v | THRUST_AS_THRUST} "
                "(thrust as thrust)"
            )
    if command == "attitude":
        name = "MOT_THST_HOVER" if dialect == "ardupilot" else "MPC_THR_HOVER"
        if name in params and not HOVER_RANGE[0] <= params[name] <= HOVER_RANGE[1]:
            out.append(
                f"{name} = {params[name]:g}: not a hover thrust (allowed {HOVER_RANGE[0]:g} to "
                f"{HOVER_RANGE[1]:g}); set it to the vehicle's hover thrust (docs/lab-guide.md)"
            )
    return out


def advice(dialect: str, params: Mapping[str, float], att_rp: float) -> str:
    """ "" when the onboard attitude gains are within :data:`GAIN_TOLERANCE` of the scenario's
    ``att_rp`` [1/s]; otherwise what differs and the two ways to make them agree."""
    roll, pitch = attitude_gain(dialect, params)
    if max(abs(roll - att_rp), abs(pitch - att_rp)) <= GAIN_TOLERANCE * att_rp:
        return ""
    names = ("ATC_ANG_RLL_P", "ATC_ANG_PIT_P") if dialect == "ardupilot" else ("MC_ROLL_P", "MC_PITCH_P")
    return (
        f"{names[0]} = {roll:g}, {names[1]} = {pitch:g}, but the scenario's gains assume an attitude "
        f"loop of autopilot.att_rp = {att_rp:g} 1/s: set {names[0]} = {names[1]} = {att_rp:g} to fly "
        f"as the scenario predicts, or set autopilot.att_rp = {min(roll, pitch):g} in the scenario to "
        f"predict this vehicle (`formflight simulate --firmware {dialect}` flies the firmware's defaults)"
    )
