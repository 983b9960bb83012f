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

Each dialect holds its own parameters, defaults and checks
(:class:`formflight.interfaces.link.dialect.Dialect`: ``tuning_params``, ``hover_param``,
``gain_params``, :meth:`~formflight.interfaces.link.dialect.Dialect.tuning_problems`, ...);
this module is their view by dialect name.
"""

from __future__ import annotations

from collections.abc import Mapping

from .ardupilot import THRUST_AS_THRUST
from .dialect import GAIN_TOLERANCE, HOVER_RANGE, Dialect
from .registry import DIALECTS, get_dialect

__all__ = [
    "DEFAULTS",
    "GAIN_TOLERANCE",
    "HOVER_RANGE",
    "LAB_VALUES",
    "PARAMS",
    "THRUST_AS_THRUST",
    "advice",
    "attitude_gain",
    "default_attitude_gain",
    "hover_thrust",
    "problems",
]

#: the parameters read from each dialect, in the order they are asked for
PARAMS = {n: d.tuning_params for n, d in DIALECTS.items()}

#: the firmwares' defaults of the parameters the station reads (what a vehicle has before
#: the lab guide's settings; the simulated lab's other onboard parameters are its own:
#: ``formflight.worlds.sitl.px4``, ``formflight.worlds.sitl.ardupilot``)
DEFAULTS: dict[str, dict[str, float]] = {n: dict(d.tuning_defaults) for n, d in DIALECTS.items()}

#: what the lab guide tells a lab to set (beside the failsafes)
LAB_VALUES = {n: dict(d.tuning_lab_values) for n, d in DIALECTS.items()}


def hover_thrust(dialect: str | Dialect, params: Mapping[str, float]) -> float:
    """The autopilot's hover thrust, fraction 0..1 of its maximum (MOT_THST_HOVER or
    MPC_THR_HOVER as read; the firmware default if it was not read)."""
    return get_dialect(dialect).hover_thrust(params)


def attitude_gain(dialect: str | Dialect, params: Mapping[str, float]) -> tuple[float, float]:
    """The onboard angle P gains (roll, pitch) [1/s] as read (firmware defaults if not)."""
    return get_dialect(dialect).attitude_gain(params)


def default_attitude_gain(dialect: str | Dialect) -> float:
    """The firmware's default onboard angle gain [1/s], as the emulator flies it (one gain
    for roll and pitch: the lower), and ``simulate --firmware``."""
    return get_dialect(dialect).default_attitude_gain()


def problems(dialect: str | Dialect, params: Mapping[str, float], command: str) -> list[str]:
    """What makes the ``command`` mode ("attitude", "acceleration", "position") unflyable
    with these parameters, as "NAME = value: why; set NAME = value" (empty: flyable).
    ``params``: name -> value as read."""
    return get_dialect(dialect).tuning_problems(params, command)


def advice(dialect: str | Dialect, params: Mapping[str, float], att_rp: float) -> str:
    """ "" when the onboard attitude gains are within :data:`GAIN_TOLERANCE` of the scenario's
    ``att_rp`` [1/s]; otherwise what differs and the two ways to make them agree."""
    return get_dialect(dialect).gain_advice(params, att_rp)
