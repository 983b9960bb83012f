"""PX4 as the simulated lab emulates it, each behaviour with the PX4 source it follows."""

from __future__ import annotations

import math
from typing import Any, ClassVar

from ...ground.control import CP
from ...interfaces.link import params as param_codec
from ...interfaces.link.mavlink import (
    PX4_AUTO,
    PX4_AUTO_LAND,
    PX4_AUTO_MISSION,
    PX4_AUTO_RTL,
    PX4_AUTO_TAKEOFF,
    PX4_OFFBOARD,
    PX4_SUB_LAND,
    PX4_SUB_MISSION,
)
from .firmware import Firmware
from .vehicle import MODE_LAND, MODE_MISSION, MODE_OFFBOARD, MODE_RTL, MODE_TAKEOFF, SitlVehicle

#: AUTOPILOT_VERSION.capabilities as PX4 sends it (recorded: tests/data/param_values.csv)
PX4_CAPABILITIES = param_codec.CAP_PARAM_ENCODE_BYTEWISE


class Px4(Firmware):
    """PX4 (multicopter, offboard control over MAVLink)."""

    dialect = "px4"
    #: its MAVLink instance on the offboard port runs in onboard mode (``mavlink_main.cpp``,
    #: ``MAVLINK_MODE_ONBOARD``: LOCAL_POSITION_NED 30 Hz, ATTITUDE_QUATERNION 50 Hz;
    #: SYS_STATUS as in every mode)
    default_streams: ClassVar[dict[str, float]] = {
        "LOCAL_POSITION_NED": 30.0,
        "ATTITUDE_QUATERNION": 50.0,
        "SYS_STATUS": 1.0,
    }
    #: the position controller's gains (``mc_pos_control/multicopter_position_control_gain_params.c``:
    #: MPC_XY_P [1/s], MPC_XY_VEL_P_ACC [1/s], MPC_XY_VEL_I_ACC [1/s^2], the same for z),
    #: its tilt limit and lowest throttle (``multicopter_position_control_limits_params.c``:
    #: MPC_TILTMAX_AIR [deg], MPC_THR_MIN [0..1])
    #: and the landing speed (MPC_LAND_SPEED [m/s])
    onboard_defaults: ClassVar[dict[str, float]] = {
        "MPC_XY_P": 0.95,
        "MPC_XY_VEL_P_ACC": 1.8,
        "MPC_XY_VEL_I_ACC": 0.4,
        "MPC_Z_P": 1.0,
        "MPC_Z_VEL_P_ACC": 4.0,
        "MPC_Z_VEL_I_ACC": 2.0,
        "MPC_TILTMAX_AIR": 45.0,
        "MPC_THR_MIN": 0.12,
        "MPC_LAND_SPEED": 0.7,
    }
    #: integer parameters are INT32 (``param.h``: PX4 has INT32 and FLOAT only), sent
    #: bytewise (``mavlink_parameters.cpp``; AUTOPILOT_VERSION has
    #: MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, ``mavlink_main.cpp``)
    param_types: ClassVar[dict[str, int]] = dict.fromkeys(
        ("COM_OBL_RC_ACT", "NAV_DLL_ACT", "NAV_RCL_ACT", "GF_ACTION", "EKF2_HGT_REF", "EKF2_BARO_CTRL"),
        param_codec.INT32,
    )
    bytewise = True
    capabilities = PX4_CAPABILITIES
    #: ``MulticopterLandDetector.cpp``: ground contact, maybe landed, landed, each held for
    #: LNDMC_TRIG_TIME: 2.3-4.6 s from the floor contact to ON_GROUND in AUTO.LAND, 3.4 s
    #: the median (measured on its SITL build: tests/data/firmware/land.csv); then
    #: COM_DISARM_LAND (2 s) to its own disarm
    land_detect_s = 3.4
    land_disarm_s = 2.0
    prearm_present = False

    @staticmethod
    def min_throttle(params: dict[str, float]) -> float:
        """MPC_THR_MIN (``multicopter_position_control_limits_params.c``)."""
        return float(params["MPC_THR_MIN"])

    @staticmethod
    def cascade_gains(
        params: dict[str, float],
    ) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
        """``PositionControl.cpp``: velocity setpoint = feed-forward + MPC_XY_P (r - p), then a
        velocity PID (its D acts on the measured acceleration and is left out here) plus the
        feed-forward acceleration; the same on z."""
        xy = (params["MPC_XY_P"], params["MPC_XY_VEL_P_ACC"], params["MPC_XY_VEL_I_ACC"])
        z = (params["MPC_Z_P"], params["MPC_Z_VEL_P_ACC"], params["MPC_Z_VEL_I_ACC"])
        return xy, z, math.radians(params["MPC_TILTMAX_AIR"])

    def refusal_result(self) -> int:
        """``Commander.cpp``: MAV_RESULT_TEMPORARILY_REJECTED."""
        return int(self.mu.mavlink.MAV_RESULT_TEMPORARILY_REJECTED)

    def arming_refusal(self, arm: bool) -> str:
        """``Commander::arm`` / ``Commander::disarm``: the reason as a STATUSTEXT first."""
        return "Arming denied: not landed" if arm else "Disarming denied: not landed"

    def arm_check(self, v: SitlVehicle, t: float) -> str:
        """EKF2 with vision as its only position source has none yet: the health checks fail
        (``Commander.cpp``, HealthAndArmingChecks)."""
        return "Arming denied: Resolve system health failures first" if self.no_position(v, t) else ""

    def set_mode(self, v: SitlVehicle, want: int, t: float, sub: int = 0) -> bool | None:
        """OFFBOARD only over a setpoint stream already running: at least 3 setpoints in the
        last second, the first 0.8 s ago (``Commander.cpp``, COM_OF_LOSS_T's stream check);
        AUTO.MISSION in flight (``px4_custom_mode.h``: main 4, sub 4)."""
        if want == PX4_AUTO and sub == PX4_SUB_MISSION:
            return self.enter_mission(v, t)
        if want == PX4_AUTO and sub == PX4_SUB_LAND:
            self.start_land(v, t)
            return True
        if want != PX4_OFFBOARD:
            return False
        v.nogps = False
        recent = [s for s in v.setpoint_times if t - s <= 1.0]
        ok = len(recent) >= 3 and t - recent[0] >= 0.8
        if ok:
            self.enter_offboard(v, t, recent)
        return ok

    def takeoff_allowed(self, v: SitlVehicle, h: float) -> bool:
        """AUTO.TAKEOFF from any armed state."""
        return True

    def land_speed(self, v: SitlVehicle) -> float:
        return float(v.params["MPC_LAND_SPEED"])

    def vertical_speed_gain(self, v: SitlVehicle) -> float:
        return float(v.params["MPC_Z_VEL_P_ACC"])

    def climb_limits(self, v: SitlVehicle) -> tuple[float, float]:
        """AUTO.TAKEOFF's climb: 1 m/s at up to 1 m/s^2."""
        return 1.0, 1.0

    def takeoff_done(self, v: SitlVehicle) -> None:
        """AUTO.TAKEOFF holds at the height (as AUTO.LOITER) until the station switches to
        OFFBOARD: the mode stays."""
        return

    def other_message(self, v: SitlVehicle, m: Any, typ: str, t: float) -> None:
        """PX4 does not implement REQUEST_DATA_STREAM (or anything else not handled in
        common): ignored."""
        return

    def attitude_thrust(self, v: SitlVehicle) -> float:
        """An attitude target's thrust is a normalised throttle; the airframe hovers at
        :attr:`SitlLab.hover_true`."""
        lab, i = self.lab, v.index
        cp = lab.st.cp
        thr = min(1.0, max(0.0, v.thrust_frac))
        return float(min(thr / lab.hover_true[i] * cp[i, CP.MASS] * cp[i, CP.G], lab.fmax_total[i]))

    def failsafes(self, v: SitlVehicle, t: float) -> None:
        """Setpoints lost in OFFBOARD for COM_OF_LOSS_T (the scenario's
        ``autopilot.failsafe_s``) -> COM_OBL_RC_ACT: 4 Land, 3 Return (climb to
        RTL_RETURN_ALT), else hold where it is (``commander_params.yaml``); with no position
        to hold, down."""
        streamed = v.last_setpoint >= v.mode_since - 1.0  # setpoints came in this mode
        lost = t - v.last_setpoint > self.lab.sc.autopilot.failsafe_s
        if v.armed and v.mode == MODE_OFFBOARD and streamed and lost:
            act = int(v.params.get("COM_OBL_RC_ACT", 0))
            if act == 4 or self.no_position(v, t):
                self.start_land(v, t, "failsafe land (setpoints lost)")
            elif act == 3:
                self.start_rtl(v, t, v.params.get("RTL_RETURN_ALT", 60.0), "failsafe RTL (setpoints lost)")
            else:
                v.mode, v.target = MODE_TAKEOFF, self.here(v)  # AUTO.LOITER: hold here
                v.climb_to = float(v.target[2])
                self.say(v, "failsafe hold (setpoints lost)")

    def heartbeat_mode(self, v: SitlVehicle) -> tuple[int, int]:
        """Custom mode as ``px4_custom_mode.h`` packs it."""
        custom = {
            MODE_OFFBOARD: PX4_OFFBOARD << 16,
            MODE_TAKEOFF: PX4_AUTO_TAKEOFF,
            MODE_LAND: PX4_AUTO_LAND,
            MODE_RTL: PX4_AUTO_RTL,
            MODE_MISSION: PX4_AUTO_MISSION,
        }.get(v.mode, 0)
        return custom, int(self.mu.mavlink.MAV_AUTOPILOT_PX4)
