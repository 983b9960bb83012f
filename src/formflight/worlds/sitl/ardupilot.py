"""ArduCopter as the simulated lab emulates it, each behaviour with the ArduPilot source it
follows."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from ...ground.control import CP
from ...interfaces.link import params as param_codec
from ...interfaces.link import tuning
from ...interfaces.link.mavlink import (
    APM_AUTO,
    APM_GUIDED,
    APM_GUIDED_NOGPS,
    APM_LAND,
    APM_RTL,
    MAV_CMD_SET_MODE,
)
from ...vehicle.dynamics import X
from .firmware import Firmware
from .vehicle import MODE_LAND, MODE_MANUAL, MODE_MISSION, MODE_OFFBOARD, MODE_RTL, MODE_TAKEOFF, SitlVehicle

#: ArduPilot's REQUEST_DATA_STREAM group of each stream (MAV_DATA_STREAM: POSITION, EXTRA1,
#: EXTENDED_STATUS; ``GCS_Mavlink.cpp``)
APM_GROUP_OF = {"LOCAL_POSITION_NED": 6, "ATTITUDE": 10, "SYS_STATUS": 2}


class ArduPilot(Firmware):
    """ArduCopter (GUIDED and GUIDED_NOGPS over MAVLink)."""

    dialect = "ardupilot"
    #: nothing but HEARTBEAT until a ground station asks: its SRn_* stream rates default to
    #: 0 (``GCS_Mavlink.cpp``, ``Parameters.cpp``)
    default_streams: ClassVar[dict[str, float]] = {}
    #: the GUIDED take-off and climb-rate thrust (``AC_WPNav.cpp``: WPNAV_SPEED_UP/DN
    #: [cm/s], WPNAV_ACCEL_Z [cm/s^2]); the position controller (``AC_PosControl.cpp``,
    #: POSCONTROL_* defaults: PSC_POSXY_P, PSC_VELXY_P [1/s], PSC_VELXY_I [1/s^2], PSC_POSZ_P,
    #: PSC_VELZ_P [1/s], PSC_VELZ_I 0) and its lean limit (``ArduCopter/config.h``
    #: DEFAULT_ANGLE_MAX, ANGLE_MAX [cdeg]); the lowest throttle in flight (MOT_SPIN_MIN,
    #: ``AP_MotorsMulticopter.cpp``); LAND_SPEED [cm/s] and DISARM_DELAY [s]
    #: (``ArduCopter/Parameters.cpp``)
    onboard_defaults: ClassVar[dict[str, float]] = {
        "WPNAV_SPEED_UP": 250.0,
        "WPNAV_SPEED_DN": 150.0,
        "WPNAV_ACCEL_Z": 100.0,
        "PSC_POSXY_P": 1.0,
        "PSC_VELXY_P": 2.0,
        "PSC_VELXY_I": 1.0,
        "PSC_POSZ_P": 1.0,
        "PSC_VELZ_P": 5.0,
        "PSC_VELZ_I": 0.0,
        "ANGLE_MAX": 3000.0,
        "MOT_SPIN_MIN": 0.15,
        "LAND_SPEED": 50.0,
        "DISARM_DELAY": 10.0,
    }
    #: the integer parameters' types (``AP_Param``: AP_Int8/16/32), cast to float in
    #: PARAM_VALUE (``GCS_Param.cpp``; AUTOPILOT_VERSION has
    #: MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
    param_types: ClassVar[dict[str, int]] = {
        **dict.fromkeys(("FS_GCS_ENABLE", "FENCE_ENABLE", "FENCE_ACTION", "EK3_SRC1_POSZ"), param_codec.INT8),
        **dict.fromkeys(("LAND_SPEED",), param_codec.INT16),
        **dict.fromkeys(("RTL_ALT", "GUID_OPTIONS"), param_codec.INT32),
    }
    bytewise = False
    capabilities = param_codec.CAP_PARAM_ENCODE_C_CAST
    #: ``land_detector.cpp``: LAND_DETECTOR_TRIGGER_SEC (1 s) at minimum throttle, once the
    #: descent has brought the throttle down: 1.9-2.3 s from the floor contact to ON_GROUND
    #: measured on its SITL build (tests/data/firmware/land.csv); LAND disarms once the motors
    #: have spooled down to ground idle (``mode_land.cpp``; 0.5-0.8 s later measured)
    land_detect_s = 2.1
    land_disarm_s = 0.5
    prearm_present = True

    @staticmethod
    def min_throttle(params: dict[str, float]) -> float:
        """MOT_SPIN_MIN (``AP_MotorsMulticopter.cpp``): the lowest throttle in flight."""
        return float(params["MOT_SPIN_MIN"])

    def parameters(self, hover_true: float, overrides: dict[str, float]) -> dict[str, float]:
        """The defaults, with MOT_THST_HOVER as learned in flight and saved
        (MOT_HOVER_LEARN = 2, ``AP_MotorsMulticopter.cpp``): the airframe's true hover
        throttle."""
        return super().parameters(hover_true, {"MOT_THST_HOVER": round(float(hover_true), 3), **overrides})

    @staticmethod
    def cascade_gains(
        params: dict[str, float],
    ) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
        """``AC_PosControl.cpp``: a (square-root, linear near the target) position P to a
        velocity PID plus the feed-forward acceleration, horizontally and vertically (z then
        goes through an acceleration PID to throttle, taken here as exact)."""
        xy = (params["PSC_POSXY_P"], params["PSC_VELXY_P"], params["PSC_VELXY_I"])
        z = (params["PSC_POSZ_P"], params["PSC_VELZ_P"], params["PSC_VELZ_I"])
        return xy, z, math.radians(params["ANGLE_MAX"] / 100.0)

    def refusal_result(self) -> int:
        """``GCS_Mavlink.cpp``: MAV_RESULT_FAILED."""
        return int(self.mu.mavlink.MAV_RESULT_FAILED)

    def arming_refusal(self, arm: bool) -> str:
        """``handle_command_component_arm_disarm``: FAILED, the reason (if any) in its own
        STATUSTEXT ("PreArm: ..." for arming)."""
        return "PreArm: refused (fault)" if arm else ""

    def set_mode(self, v: SitlVehicle, want: int, t: float, sub: int = 0) -> bool | None:
        """GUIDED needs a position estimate (``mode.cpp``, Mode::requires_position);
        GUIDED_NOGPS does not; LAND is a mode; AUTO (``mode.h``: 3) flies the mission."""
        if want == APM_AUTO:
            return self.enter_mission(v, t)
        if want == APM_GUIDED and self.no_position(v, t):
            warning = self.mu.mavlink.MAV_SEVERITY_WARNING
            self.refuse(v, MAV_CMD_SET_MODE, "Mode change failed: GUIDED requires position", warning)
            return None
        if want in (APM_GUIDED, APM_GUIDED_NOGPS):
            v.nogps = want == APM_GUIDED_NOGPS
            self.enter_offboard(v, t, [s for s in v.setpoint_times if t - s <= 1.0])
            return True
        if want == APM_LAND:
            self.start_land(v, t)
            return True
        return False

    def takeoff_allowed(self, v: SitlVehicle, h: float) -> bool:
        """Armed, landed, in GUIDED and to a height above the current one (``takeoff.cpp``,
        Mode::do_user_takeoff)."""
        x = self.lab.x
        return v.mode == MODE_OFFBOARD and not v.nogps and self.on_floor(v) and h > x[v.index, X.P + 2]

    def guided_landed(self, v: SitlVehicle) -> bool:
        """In GUIDED (not GUIDED_NOGPS), on the floor, without a take-off command since
        arming: position and acceleration targets are ignored (``mode_guided.cpp``:
        ``is_disarmed_or_landed()`` -> ``make_safe_ground_handling()``)."""
        return not v.nogps and not v.took_off and self.on_floor(v)

    def ignores_targets(self, v: SitlVehicle) -> bool:
        """GUIDED_NOGPS takes attitude targets only (``mode_guided_nogps.cpp``); GUIDED on
        the floor ignores them until a take-off command."""
        return v.nogps or self.guided_landed(v)

    def idles_on_floor(self, v: SitlVehicle) -> bool:
        return self.guided_landed(v)

    def land_speed(self, v: SitlVehicle) -> float:
        return float(v.params["LAND_SPEED"]) / 100.0

    def vertical_speed_gain(self, v: SitlVehicle) -> float:
        return float(v.params["PSC_VELZ_P"])

    def climb_limits(self, v: SitlVehicle) -> tuple[float, float]:
        """GUIDED's take-off: WPNAV_SPEED_UP, WPNAV_ACCEL_Z."""
        return v.params["WPNAV_SPEED_UP"] / 100.0, v.params["WPNAV_ACCEL_Z"] / 100.0

    def takeoff_done(self, v: SitlVehicle) -> None:
        """GUIDED's take-off is done: hold there, take targets."""
        v.mode = MODE_OFFBOARD
        v.vel, v.accel, v.accel_only = np.zeros(3), np.zeros(3), False
        self.say(v, f"take-off complete at {self.lab.x[v.index, X.P + 2]:.2f} m")

    def attitude_thrust(self, v: SitlVehicle) -> float:
        """With GUID_OPTIONS bit 3, a normalised throttle (the airframe hovering at
        :attr:`SitlLab.hover_true`). Without it, a climb rate: 0.5 = hold, up to
        WPNAV_SPEED_UP above and WPNAV_SPEED_DN below (``GCS_MAVLink_Copter.cpp``,
        handle_message_set_attitude_target)."""
        lab, i = self.lab, v.index
        cp = lab.st.cp
        thr = min(1.0, max(0.0, v.thrust_frac))
        if not int(v.params.get("GUID_OPTIONS", 0)) & tuning.THRUST_AS_THRUST:
            up, down = v.params["WPNAV_SPEED_UP"] / 100.0, v.params["WPNAV_SPEED_DN"] / 100.0
            climb = (thr - 0.5) * 2.0 * up if thr >= 0.5 else (thr - 0.5) * 2.0 * down
            if self.on_floor(v) and climb <= 0.0:
                return 0.1 * cp[i, CP.MASS] * cp[i, CP.G]  # landed, not climbing: ground idle
            return self.climb_force(i, climb, v.att)
        return float(min(thr / lab.hover_true[i] * cp[i, CP.MASS] * cp[i, CP.G], lab.fmax_total[i]))

    def failsafes(self, v: SitlVehicle, t: float) -> None:
        """Attitude and acceleration targets time out after GUID_TIMEOUT (default 3 s): level
        and hold height, or stop (``mode_guided.cpp``); no station HEARTBEAT for
        FS_GCS_TIMEOUT (default 5 s) in flight -> FS_GCS_ENABLE: 1/2/3/6 RTL (climb to RTL_ALT
        first), 4/5/7 Land, 0 nothing (``events.cpp``, ``Parameters.cpp``); on the floor
        armed and idle for DISARM_DELAY (10 s) it disarms itself (``motors.cpp``,
        auto_disarm_check)."""
        airborne = not self.on_floor(v)
        guid_timeout = v.params.get("GUID_TIMEOUT", 3.0)
        stale = v.last_setpoint > -math.inf and t - v.last_setpoint > guid_timeout
        if v.armed and v.mode == MODE_OFFBOARD and stale:
            if v.accel_only:  # GUID_TIMEOUT: stop
                v.target, v.accel_only = self.here(v), False
                v.vel, v.accel = np.zeros(3), np.zeros(3)
            elif v.target is None and v.att != (1.0, 0.0, 0.0, 0.0):  # level, hold height
                v.att, v.level_hold = (1.0, 0.0, 0.0, 0.0), True
        gcs_timeout = v.params.get("FS_GCS_TIMEOUT", 5.0)
        if (
            v.armed
            and airborne
            and not v.gcs_failsafe
            and t - v.last_gcs > gcs_timeout
            and v.last_gcs > -math.inf
        ):
            v.gcs_failsafe = True
            act = int(v.params.get("FS_GCS_ENABLE", 0))
            if act in (1, 2, 3, 6):
                self.start_rtl(v, t, v.params.get("RTL_ALT", 1500.0) / 100.0, "GCS failsafe: RTL")
            elif act in (4, 5, 7):
                self.start_land(v, t, "failsafe land (GCS lost)")
            else:
                self.say(v, "GCS lost (FS_GCS_ENABLE = 0: no failsafe)")
        if not v.armed or airborne or v.mode in (MODE_TAKEOFF, MODE_RTL):
            v.ground_since = t
        elif t - v.ground_since > v.params.get("DISARM_DELAY", 10.0) > 0:
            v.armed, v.mode = False, MODE_MANUAL
            self.say(v, "auto-disarmed (DISARM_DELAY on the floor)")

    def heartbeat_mode(self, v: SitlVehicle) -> tuple[int, int]:
        custom = {
            MODE_OFFBOARD: APM_GUIDED_NOGPS if v.nogps else APM_GUIDED,
            MODE_TAKEOFF: APM_GUIDED,
            MODE_LAND: APM_LAND,
            MODE_RTL: APM_RTL,
            MODE_MISSION: APM_AUTO,
        }.get(v.mode, 0)
        return custom, int(self.mu.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)

    def other_message(self, v: SitlVehicle, m: Any, typ: str, t: float) -> None:
        """REQUEST_DATA_STREAM: ArduPilot's SRn_* stream groups (``GCS_Mavlink.cpp``)."""
        if typ != "REQUEST_DATA_STREAM" or self.lab.faults.active("no-streams", v.name, t, from_start=True):
            return
        hz = float(m.req_message_rate) if m.start_stop else 0.0
        for stream, group in APM_GROUP_OF.items():
            if int(m.req_stream_id) in (0, group):
                self.set_stream(v, stream, hz, t)
