"""PX4 as the ground station speaks to it: OFFBOARD for every command, bytewise integer
parameters, ATTITUDE_QUATERNION, a landing flown down by position targets.

Its failsafe parameters and their meanings: ``src/modules/commander/commander_params.yaml``
(COM_OBL_RC_ACT, NAV_DLL_ACT, NAV_RCL_ACT), ``src/modules/navigator/geofence_params.c``
(GF_ACTION), ``rtl_params.c`` (RTL_RETURN_ALT); its tuning: ``mc_pos_control_params.c``
(MPC_THR_HOVER), ``mc_att_control_params.yaml`` (MC_ROLL_P, MC_PITCH_P; 4.0 since PX4 PR
24968, June 2025, 6.5 before); its estimator's height source: ekf2 ``params_*.yaml``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from .dialect import Dialect, Mode, value_name
from .protocol import PX4_AUTO, PX4_AUTO_LAND, PX4_AUTO_MISSION, PX4_OFFBOARD, PX4_SUB_LAND, PX4_SUB_MISSION

_OBL = {0: "Position", 1: "Altitude", 2: "Stabilized", 3: "Return", 4: "Land", 5: "Hold"}
_OBL |= {6: "Terminate", 7: "Disarm"}
_NAV = {0: "disabled", 1: "Hold", 2: "Return", 3: "Land", 5: "Terminate", 6: "Disarm", 7: "Hold"}
_GF = {0: "none", 1: "warning", 2: "Hold", 3: "Return", 4: "Terminate", 5: "Land"}
#: the Return failsafes: (parameter, meanings, its Return value, its Land value, on what)
_RETURNS = (
    ("COM_OBL_RC_ACT", _OBL, 3, 4, "offboard loss"),
    ("NAV_DLL_ACT", _NAV, 2, 3, "ground-station link loss"),
    ("NAV_RCL_ACT", _NAV, 2, 3, "RC loss"),
    ("GF_ACTION", _GF, 3, 5, "a geofence breach"),
)

#: OFFBOARD (main mode 6; any sub mode shows it)
OFFBOARD = Mode("OFFBOARD", PX4_OFFBOARD, 0, PX4_OFFBOARD << 16, 0xFF << 16)
#: AUTO.MISSION and AUTO.LAND (main 4, sub 4 and 6)
MISSION = Mode("MISSION", PX4_AUTO, PX4_SUB_MISSION, PX4_AUTO_MISSION)
LAND = Mode("LAND", PX4_AUTO, PX4_SUB_LAND, PX4_AUTO_LAND)


@dataclass(frozen=True, eq=False)
class PX4(Dialect):
    """PX4 (see the module docstring): OFFBOARD takes attitude, acceleration and position
    targets, and needs a setpoint stream before it is accepted."""

    name: str = "px4"
    label: str = "PX4"
    attitude_message: str = "ATTITUDE_QUATERNION"
    params_bytewise: bool = True  # mavlink_parameters.cpp copies an int32's bytes
    mission_mode: Mode = MISSION
    land_mode: Mode = LAND
    streams_before_offboard: bool = True
    # its AUTO.LAND from the air touches down at 0.35-0.44 m/s (MPC_LAND_SPEED >= 0.6 m/s)
    lands_gently: bool = False
    descends_by_position: bool = True
    failsafe_params: tuple[str, ...] = (
        "COM_OBL_RC_ACT",
        "NAV_DLL_ACT",
        "NAV_RCL_ACT",
        "GF_ACTION",
        "RTL_RETURN_ALT",
    )
    failsafe_defaults: Mapping[str, float] = field(
        default_factory=lambda: {
            "COM_OBL_RC_ACT": 0.0,
            "NAV_DLL_ACT": 0.0,
            "NAV_RCL_ACT": 2.0,
            "GF_ACTION": 2.0,
            "RTL_RETURN_ALT": 30.0,  # as read from its SITL build (rtl_params.c)
            # the estimator's height source (ekf2 params_*.yaml): GPS, with the barometer fused
            "EKF2_HGT_REF": 1.0,
            "EKF2_BARO_CTRL": 1.0,
        }
    )
    # COM_OF_LOSS_T 0.5 s (the station streams setpoints at 50 Hz; PX4's default 1 s)
    failsafe_lab_values: Mapping[str, float] = field(
        default_factory=lambda: {
            "COM_OBL_RC_ACT": 4.0,
            "NAV_DLL_ACT": 3.0,
            "NAV_RCL_ACT": 3.0,
            "COM_OF_LOSS_T": 0.5,
        }
    )
    height_params: tuple[str, ...] = ("EKF2_HGT_REF", "EKF2_BARO_CTRL")
    tuning_params: tuple[str, ...] = ("MPC_THR_HOVER", "MC_ROLL_P", "MC_PITCH_P")
    tuning_defaults: Mapping[str, float] = field(
        default_factory=lambda: {"MPC_THR_HOVER": 0.5, "MC_ROLL_P": 4.0, "MC_PITCH_P": 4.0}
    )
    hover_param: str = "MPC_THR_HOVER"
    gain_params: tuple[str, str] = ("MC_ROLL_P", "MC_PITCH_P")
    origin_hint: str = ", and EKF2_HGT_REF = 3 (vision)"
    vision_hint: str = "EKF2_EV_CTRL, EKF2_HGT_REF = 3 (vision)"

    def command_mode(self, command: str) -> Mode:
        """OFFBOARD, whatever the command (its main mode, ``custom_mode >> 16``)."""
        return OFFBOARD

    def telemetry_hint(self, typ: str, hz: float) -> tuple[str, str]:
        """Asked with MAV_CMD_SET_MESSAGE_INTERVAL; the link's MAVLink instance sets it."""
        return (
            "MAV_CMD_SET_MESSAGE_INTERVAL",
            "PX4: the link's MAVLink instance must stream it (MAV_n_MODE, MAV_n_RATE)",
        )

    def failsafe_problems(self, params: Mapping[str, float], ceiling_m: float) -> list[str]:
        """Offboard loss must land (COM_OBL_RC_ACT = 4); no Return failsafe may climb to an
        RTL_RETURN_ALT [m] above ``ceiling_m`` [m]."""
        out = super().failsafe_problems(params, ceiling_m)
        rtl_m = params.get("RTL_RETURN_ALT", self.failsafe_defaults["RTL_RETURN_ALT"])  # [m]
        climbs = rtl_m > ceiling_m
        obl = params.get("COM_OBL_RC_ACT")
        if obl is not None and int(obl) != 4 and not (int(obl) == 3 and climbs):
            does = (
                "falls" if int(obl) in (6, 7) else "stays in the air" if int(obl) in (0, 3, 5) else "drifts"
            )
            out.append(
                f"COM_OBL_RC_ACT = {obl:g} ({value_name(_OBL, obl)}): on offboard loss it {does}"
                " instead of landing where it is; set COM_OBL_RC_ACT = 4 (Land)"
            )
        for name, table, ret, land, what in _RETURNS:
            if name in params and int(params[name]) == ret and climbs:
                out.append(
                    f"{name} = {params[name]:g} (Return): on {what} it climbs to RTL_RETURN_ALT = "
                    f"{rtl_m:g} m, above the {ceiling_m:g} m ceiling; set {name} = {land} "
                    f"({table[land]})"
                )
        return out

    def height_problems(self, params: Mapping[str, float]) -> list[str]:
        """EKF2's height must not come from the barometer (nor from absent vision)."""
        out = super().height_problems(params)
        ref, baro = params.get("EKF2_HGT_REF"), params.get("EKF2_BARO_CTRL")
        if ref is not None and int(ref) == 0:
            out.append("EKF2_HGT_REF = 0 (barometer): set EKF2_HGT_REF = 1 (GPS) and EKF2_BARO_CTRL = 0")
        elif ref is not None and int(ref) == 3:
            out.append("EKF2_HGT_REF = 3 (vision) with no vision to fuse: fly with a mocap system instead")
        elif baro is not None and int(baro) != 0 and (ref is None or int(ref) != 2):
            out.append(
                f"EKF2_BARO_CTRL = {baro:g}: the barometer is fused into the height (it drifted "
                "0.8-1.3 m in PX4's SITL); set EKF2_BARO_CTRL = 0, or fly with a mocap system"
            )
        return out


DIALECT = PX4()
