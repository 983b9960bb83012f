"""MAVLink numbers the ground station and the emulated autopilots share: command ids, the
firmwares' custom-mode numbers, type masks, land-detector states, STATUSTEXT severities and
the words that make a text an alarm; and pymavlink, imported lazily.

The numbers are the firmwares' own: PX4 ``px4_custom_mode.h`` (a custom mode is
``main << 16 | sub << 24``), ArduCopter ``mode.h`` (Mode::Number). Which dialect uses which
is said by the dialect objects (:mod:`formflight.interfaces.link.px4`,
:mod:`formflight.interfaces.link.ardupilot`).
"""

from __future__ import annotations

import os
from typing import Any

from ...errors import UserError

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
#: SET_POSITION_TARGET_LOCAL_NED type masks (bits set = fields ignored): position + yaw;
#: acceleration + yaw (position, velocity and yaw rate ignored); everything but the yaw rate
MASK_POSITION_YAW = 2552
MASK_ACCELERATION_YAW = 2111
MASK_KINEMATIC_YAW = 2048
#: SET_ATTITUDE_TARGET type mask: body rates ignored (attitude and thrust flown)
MASK_ATTITUDE_THRUST = 7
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
#: COMMAND_ACK results that refuse a command (MAV_RESULT), by name
REFUSED = {1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED", 6: "CANCELLED"}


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


#: MAVLink 2 for every link (pymavlink picks its dialect module by this when it is first
#: imported): set here, where everything that speaks MAVLink gets pymavlink from
os.environ.setdefault("MAVLINK20", "1")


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
