"""ArduCopter as the ground station speaks to it: GUIDED_NOGPS for attitude targets, GUIDED
(with its own take-off) for position and acceleration targets, C-cast integer parameters,
ATTITUDE, REQUEST_DATA_STREAM as the fallback of stream requests, a gentle LAND of its own.

Its failsafe parameters and their meanings: ``ArduCopter/Parameters.cpp`` (FS_GCS_ENABLE,
FS_GCS_TIMEOUT, GUID_TIMEOUT, LAND_SPEED), ``libraries/AC_Fence/AC_Fence.cpp``
(FENCE_ACTION); its tuning: ``ArduCopter/mode.h`` enum GuidedOptions (GUID_OPTIONS bit 3,
"SetAttitudeTarget interprets Thrust As Thrust"), ``AP_MotorsMulticopter.cpp``
(MOT_THST_HOVER), ``AC_AttitudeControl_Multi.cpp`` (ATC_ANG_RLL_P, ATC_ANG_PIT_P); its
stream groups: ``GCS_Mavlink.cpp``; its height source: ``AP_NavEKF_Source.cpp``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from .dialect import Dialect, Mode, Vec3, value_name
from .protocol import APM_AUTO, APM_GUIDED, APM_GUIDED_NOGPS, APM_LAND, MASK_KINEMATIC_YAW

#: its stream group (MAV_DATA_STREAM) for each message the station needs, and the parameter
#: that sets its rate on serial port 0 (``SRn_`` for port n; GCS_Mavlink.cpp)
APM_STREAMS = {
    "LOCAL_POSITION_NED": (6, "SR0_POSITION"),
    "ATTITUDE": (10, "SR0_EXTRA1"),
    "ATTITUDE_QUATERNION": (10, "SR0_EXTRA1"),
    "SYS_STATUS": (2, "SR0_EXT_STAT"),
}
THRUST_AS_THRUST = 8  # GUID_OPTIONS bit 3
_GCS = {0: "disabled", 1: "RTL", 2: "continue mission, else RTL", 3: "SmartRTL or RTL"}
_GCS |= {4: "SmartRTL or Land", 5: "Land", 6: "DO_LAND_START or RTL", 7: "Brake or Land"}
_FENCE = {0: "report only", 1: "RTL or Land", 2: "Land", 3: "SmartRTL or RTL or Land"}
_FENCE |= {4: "Brake or Land", 5: "SmartRTL or Land"}

GUIDED = Mode("GUIDED", APM_GUIDED, 0, APM_GUIDED)
GUIDED_NOGPS = Mode("GUIDED_NOGPS", APM_GUIDED_NOGPS, 0, APM_GUIDED_NOGPS)
AUTO = Mode("AUTO", APM_AUTO, 0, APM_AUTO)
LAND = Mode("LAND", APM_LAND, 0, APM_LAND)


@dataclass(frozen=True, eq=False)
class ArduPilot(Dialect):
    """ArduCopter (see the module docstring)."""

    name: str = "ardupilot"
    label: str = "ArduPilot"
    attitude_message: str = "ATTITUDE"
    params_bytewise: bool = False  # GCS_Param.cpp sends (float)value
    mission_mode: Mode = AUTO
    land_mode: Mode = LAND
    stream_fallback: bool = True
    data_streams: Mapping[str, tuple[int, str]] = field(default_factory=lambda: dict(APM_STREAMS))
    # its LAND descends at LAND_SPEED (30 cm/s with the lab guide's values)
    lands_gently: bool = True
    # flown down in GUIDED (relay_position_mode Mode("GUIDED", 4, 0, 4)) it touched down at
    # 0.15 m/s on its SITL build, but the emulator then never landed it (not understood yet:
    # tests/test_station.py's kill test timed out), so its LAND (0.29-0.33 m/s) stays
    descends_by_position: bool = False
    failsafe_params: tuple[str, ...] = ("FS_GCS_ENABLE", "RTL_ALT", "FENCE_ENABLE", "FENCE_ACTION")
    failsafe_defaults: Mapping[str, float] = field(
        default_factory=lambda: {
            "FS_GCS_ENABLE": 0.0,
            "RTL_ALT": 1500.0,
            "FENCE_ENABLE": 0.0,
            "FENCE_ACTION": 1.0,
            # not read by the station (the guide sets them): how long each failsafe waits [s]
            "FS_GCS_TIMEOUT": 5.0,
            "GUID_TIMEOUT": 3.0,
            "EK3_SRC1_POSZ": 1.0,  # barometer (AP_NavEKF_Source.cpp)
        }
    )
    # FS_GCS_TIMEOUT 2 s (the minimum of its range 2-120) and GUID_TIMEOUT 1 s (range 0.1-5;
    # the station streams targets at 50 Hz): a vehicle left alone flies its last attitude for
    # 1 s (not 3), and lands after 2 s (not 5); LAND_SPEED 30 cm/s (the minimum of its range
    # 30-200): its own landing touches down slowly
    failsafe_lab_values: Mapping[str, float] = field(
        default_factory=lambda: {
            "FS_GCS_ENABLE": 5.0,
            "FENCE_ACTION": 2.0,
            "FS_GCS_TIMEOUT": 2.0,
            "GUID_TIMEOUT": 1.0,
            "LAND_SPEED": 30.0,
        }
    )
    height_params: tuple[str, ...] = ("EK3_SRC1_POSZ",)
    tuning_params: tuple[str, ...] = ("GUID_OPTIONS", "MOT_THST_HOVER", "ATC_ANG_RLL_P", "ATC_ANG_PIT_P")
    tuning_defaults: Mapping[str, float] = field(
        default_factory=lambda: {
            "GUID_OPTIONS": 0.0,
            "MOT_THST_HOVER": 0.35,
            "ATC_ANG_RLL_P": 4.5,
            "ATC_ANG_PIT_P": 4.5,
        }
    )
    tuning_lab_values: Mapping[str, float] = field(default_factory=lambda: {"GUID_OPTIONS": 8.0})
    hover_param: str = "MOT_THST_HOVER"
    gain_params: tuple[str, str] = ("ATC_ANG_RLL_P", "ATC_ANG_PIT_P")
    origin_hint: str = ", before EKF3 takes its own"
    vision_hint: str = "EK3_SRC1_POSXY/POSZ = 6, VISO_TYPE = 1"

    def command_mode(self, command: str) -> Mode:
        """GUIDED_NOGPS for attitude targets (it ignores the others,
        ``mode_guided_nogps.cpp``); GUIDED for position and acceleration targets (which need
        its own take-off first: :meth:`flies_own_takeoff`)."""
        return GUIDED_NOGPS if command == "attitude" else GUIDED

    def flies_own_takeoff(self, command: str) -> bool:
        """In GUIDED (position, acceleration) a landed copter ignores targets: it takes off
        by MAV_CMD_NAV_TAKEOFF."""
        return command != "attitude"

    def acceleration_target(self, a_ned: Vec3, p_ned: Vec3, v_ned: Vec3) -> tuple[int, Vec3, Vec3, Vec3]:
        """A whole kinematic target (mask 2048): GUIDED integrates an acceleration-only target
        into a drifting position and velocity target its own position loop then pulls onto
        (``mode_guided.cpp`` accel_control_run, ``AC_PosControl.cpp`` input_accel_xy/z; on its
        SITL build the station's landing went bang-bang between +-5 m/s^2 and touched down at
        1.26 m/s). With the vehicle's own position and velocity its errors are zero and the
        acceleration is flown as the feed-forward."""
        return MASK_KINEMATIC_YAW, p_ned, v_ned, a_ned

    def telemetry_hint(self, typ: str, hz: float) -> tuple[str, str]:
        """Asked with both requests; the SRn_* parameter of the link's serial port sets it."""
        param = self.data_streams[typ][1] if typ in self.data_streams else "SRn_*"
        return (
            "MAV_CMD_SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM",
            f"ArduPilot: set {param} (SRn_* of the link's serial port n) to {hz:g}",
        )

    def failsafe_problems(self, params: Mapping[str, float], ceiling_m: float) -> list[str]:
        """Losing the station must land (FS_GCS_ENABLE = 5); no RTL (GCS or fence failsafe)
        may climb to an RTL_ALT [cm] above ``ceiling_m`` [m]."""
        out = super().failsafe_problems(params, ceiling_m)
        rtl_m = params.get("RTL_ALT", self.failsafe_defaults["RTL_ALT"]) / 100.0  # [cm]
        climbs = rtl_m > ceiling_m
        if "FS_GCS_ENABLE" in params:
            v = params["FS_GCS_ENABLE"]
            if int(v) == 0:
                out.append(
                    "FS_GCS_ENABLE = 0 (disabled): a vehicle that loses the station keeps its last "
                    "command; set FS_GCS_ENABLE = 5 (Land)"
                )
            elif int(v) in (1, 2, 3, 6) and climbs:
                out.append(
                    f"FS_GCS_ENABLE = {v:g} ({value_name(_GCS, v)}): RTL climbs to RTL_ALT = "
                    f"{rtl_m:g} m, above the {ceiling_m:g} m ceiling; set FS_GCS_ENABLE = 5 (Land)"
                )
        if params.get("FENCE_ENABLE", 0.0) >= 1 and "FENCE_ACTION" in params:
            v = params["FENCE_ACTION"]
            if int(v) in (1, 3) and climbs:
                out.append(
                    f"FENCE_ACTION = {v:g} ({value_name(_FENCE, v)}) with FENCE_ENABLE = 1: a breach "
                    f"climbs to RTL_ALT = {rtl_m:g} m; set FENCE_ACTION = 2 (Land)"
                )
        return out

    def height_problems(self, params: Mapping[str, float]) -> list[str]:
        """EKF3's height must not come from the barometer (nor from absent external nav)."""
        out = super().height_problems(params)
        if "EK3_SRC1_POSZ" in params:
            v = int(params["EK3_SRC1_POSZ"])
            if v == 1:
                out.append(
                    "EK3_SRC1_POSZ = 1 (barometer): set EK3_SRC1_POSZ = 3 (GPS), or fly with a mocap system"
                )
            elif v == 6:
                out.append(
                    "EK3_SRC1_POSZ = 6 (external nav) with no vision to fuse: fly with a mocap system instead"
                )
        return out

    def thrust_problems(self, params: Mapping[str, float], command: str) -> list[str]:
        """ArduCopter reads an attitude target's thrust as a climb rate (0.5 = hold height)
        unless GUID_OPTIONS bit 3 (thrust as thrust) is set."""
        if command != "attitude" or "GUID_OPTIONS" not in params:
            return []
        v = int(params["GUID_OPTIONS"])
        if v & THRUST_AS_THRUST:
            return []
        return [
            f"GUID_OPTIONS = {v}: ArduCopter reads an attitude target's thrust as a climb rate "
            f"(0.5 = hold) unless bit 3 is set; set GUID_OPTIONS = {v | THRUST_AS_THRUST} "
            "(thrust as thrust)"
        ]


DIALECT = ArduPilot()
