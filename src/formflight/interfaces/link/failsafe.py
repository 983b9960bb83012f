"""The autopilot failsafe parameters a mocap lab depends on, and which values are unsafe there.

A link-loss or geofence failsafe that chooses Return climbs to the return altitude first
(ArduPilot ``RTL_ALT``, 15 m by default; PX4 ``RTL_RETURN_ALT``), far above a 2.7 m
ceiling; one that does nothing leaves a vehicle flying its last command. In a low-ceiling
lab each failsafe must land in place. The station reads these parameters before take-off
(PARAM_REQUEST_READ) and refuses to fly on an unsafe value (``fly --allow-unsafe-failsafe``
makes it a warning), naming the parameter, its value and the safe one.

Values and meanings are the firmwares' own: ArduPilot ``ArduCopter/Parameters.cpp``
(FS_GCS_ENABLE), ``libraries/AC_Fence/AC_Fence.cpp`` (FENCE_ACTION); PX4
``src/modules/commander/commander_params.yaml`` (COM_OBL_RC_ACT, NAV_DLL_ACT, NAV_RCL_ACT)
and ``src/modules/navigator/geofence_params.c`` (GF_ACTION).
"""

from __future__ import annotations

from collections.abc import Mapping

#: the parameters read from each dialect, in the order they are asked for
PARAMS = {
    "ardupilot": ("FS_GCS_ENABLE", "RTL_ALT", "FENCE_ENABLE", "FENCE_ACTION"),
    "px4": ("COM_OBL_RC_ACT", "NAV_DLL_ACT", "NAV_RCL_ACT", "GF_ACTION", "RTL_RETURN_ALT"),
}

#: the firmwares' defaults (what a vehicle has before the lab guide's settings)
DEFAULTS = {
    "ardupilot": {
        "FS_GCS_ENABLE": 0.0,
        "RTL_ALT": 1500.0,
        "FENCE_ENABLE": 0.0,
        "FENCE_ACTION": 1.0,
        # not read by the station (the guide sets them): how long each failsafe waits [s]
        "FS_GCS_TIMEOUT": 5.0,
        "GUID_TIMEOUT": 3.0,
    },
    "px4": {
        "COM_OBL_RC_ACT": 0.0,
        "NAV_DLL_ACT": 0.0,
        "NAV_RCL_ACT": 2.0,
        "GF_ACTION": 2.0,
        "RTL_RETURN_ALT": 30.0,  # as read from its SITL build (rtl_params.c)
        # the estimator's height source (ekf2 params_*.yaml): GPS, with the barometer fused
        "EKF2_HGT_REF": 1.0,
        "EKF2_BARO_CTRL": 1.0,
    },
}
DEFAULTS["ardupilot"]["EK3_SRC1_POSZ"] = 1.0  # barometer (AP_NavEKF_Source.cpp)

#: the values the lab guide tells a low-ceiling mocap lab to set (each lands in place): the
#: one source of them (``docs/lab-guide.md``'s tables and ``formflight sitl --guide-params``
#: are checked against it, ``tests/test_link_failsafe.py``). The timeouts are the shortest
#: each firmware allows that a healthy link never trips: when the station dies its vision
#: relay lands the vehicles at once (:mod:`formflight.interfaces.mocap.relay`); these are the
#: backstop for when the relay dies with it (the ground PC itself fails).
LAB_VALUES = {
    # FS_GCS_TIMEOUT 2 s (the minimum of its range 2-120, ArduCopter/Parameters.cpp) and
    # GUID_TIMEOUT 1 s (range 0.1-5; the station streams targets at 50 Hz): a vehicle left
    # alone flies its last attitude for 1 s (not 3), and lands after 2 s (not 5);
    # LAND_SPEED 30 cm/s (the minimum of its range 30-200): its own landing touches down slowly
    "ardupilot": {
        "FS_GCS_ENABLE": 5.0,
        "FENCE_ACTION": 2.0,
        "FS_GCS_TIMEOUT": 2.0,
        "GUID_TIMEOUT": 1.0,
        "LAND_SPEED": 30.0,
    },
    # COM_OF_LOSS_T 0.5 s (the station streams setpoints at 50 Hz; PX4's default 1 s)
    "px4": {"COM_OBL_RC_ACT": 4.0, "NAV_DLL_ACT": 3.0, "NAV_RCL_ACT": 3.0, "COM_OF_LOSS_T": 0.5},
}

#: with the autopilots' own estimates as the station's mocap (``fly --mocap mavlink``): the
#: parameters that choose each estimator's height source
HEIGHT_PARAMS = {"px4": ("EKF2_HGT_REF", "EKF2_BARO_CTRL"), "ardupilot": ("EK3_SRC1_POSZ",)}

_APM_GCS = {0: "disabled", 1: "RTL", 2: "continue mission, else RTL", 3: "SmartRTL or RTL"}
_APM_GCS |= {4: "SmartRTL or Land", 5: "Land", 6: "DO_LAND_START or RTL", 7: "Brake or Land"}
_APM_FENCE = {0: "report only", 1: "RTL or Land", 2: "Land", 3: "SmartRTL or RTL or Land"}
_APM_FENCE |= {4: "Brake or Land", 5: "SmartRTL or Land"}
_PX4_OBL = {0: "Position", 1: "Altitude", 2: "Stabilized", 3: "Return", 4: "Land", 5: "Hold"}
_PX4_OBL |= {6: "Terminate", 7: "Disarm"}
_PX4_NAV = {0: "disabled", 1: "Hold", 2: "Return", 3: "Land", 5: "Terminate", 6: "Disarm", 7: "Hold"}
_PX4_GF = {0: "none", 1: "warning", 2: "Hold", 3: "Return", 4: "Terminate", 5: "Land"}


def _name(table: dict[int, str], value: float) -> str:
    return table.get(int(value), "unknown")


def problems(dialect: str, params: Mapping[str, float], ceiling_m: float) -> list[str]:
    """Each failsafe setting that would climb out of (or stay flying in) a lab whose
    ceiling is ``ceiling_m`` [m], as "NAME = value (meaning): why; set NAME = safe"; and
    each parameter that could not be read. ``params``: name -> value as read."""
    out = [f"{n}: not read (no PARAM_VALUE)" for n in PARAMS[dialect] if n not in params]
    if dialect == "ardupilot":
        rtl_m = params.get("RTL_ALT", DEFAULTS["ardupilot"]["RTL_ALT"]) / 100.0  # [cm]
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
                    f"FS_GCS_ENABLE = {v:g} ({_name(_APM_GCS, v)}): RTL climbs to RTL_ALT = "
                    f"{rtl_m:g} m, above the {ceiling_m:g} m ceiling; set FS_GCS_ENABLE = 5 (Land)"
                )
        if params.get("FENCE_ENABLE", 0.0) >= 1 and "FENCE_ACTION" in params:
            v = params["FENCE_ACTION"]
            if int(v) in (1, 3) and climbs:
                out.append(
                    f"FENCE_ACTION = {v:g} ({_name(_APM_FENCE, v)}) with FENCE_ENABLE = 1: a breach "
                    f"climbs to RTL_ALT = {rtl_m:g} m; set FENCE_ACTION = 2 (Land)"
                )
    else:
        rtl_m = params.get("RTL_RETURN_ALT", DEFAULTS["px4"]["RTL_RETURN_ALT"])  # [m]
        climbs = rtl_m > ceiling_m
        checks = (
            ("COM_OBL_RC_ACT", _PX4_OBL, 3, 4, "offboard loss"),
            ("NAV_DLL_ACT", _PX4_NAV, 2, 3, "ground-station link loss"),
            ("NAV_RCL_ACT", _PX4_NAV, 2, 3, "RC loss"),
            ("GF_ACTION", _PX4_GF, 3, 5, "a geofence breach"),
        )
        obl = params.get("COM_OBL_RC_ACT")
        if obl is not None and int(obl) != 4 and not (int(obl) == 3 and climbs):
            out.append(
                f"COM_OBL_RC_ACT = {obl:g} ({_name(_PX4_OBL, obl)}): on offboard loss it "
                + (
                    "falls"
                    if int(obl) in (6, 7)
                    else "stays in the air"
                    if int(obl) in (0, 3, 5)
                    else "drifts"
                )
                + " instead of landing where it is; set COM_OBL_RC_ACT = 4 (Land)"
            )
        for name, table, ret, land, what in checks:
            if name in params and int(params[name]) == ret and climbs:
                out.append(
                    f"{name} = {params[name]:g} (Return): on {what} it climbs to RTL_RETURN_ALT = "
                    f"{rtl_m:g} m, above the {ceiling_m:g} m ceiling; set {name} = {land} "
                    f"({table[land]})"
                )
    return out


def height_problems(dialect: str, params: Mapping[str, float]) -> list[str]:
    """With the autopilot's own position estimate as the station's only position source
    (``fly --mocap mavlink``): each setting that makes its height drift, as "NAME = value:
    why; set ...". A barometer indoors drifts by decimetres under propeller wash; on PX4's
    software-in-the-loop build (GPS height reference with the barometer fused, its defaults)
    the estimate's height drifted 0.8-1.3 m from the truth in a one-minute flight, and a
    landing flown on it hit the floor at 3.2 m/s. ``params``: name -> value as read."""
    out = [f"{n}: not read (no PARAM_VALUE)" for n in HEIGHT_PARAMS[dialect] if n not in params]
    if dialect == "px4":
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
    elif "EK3_SRC1_POSZ" in params:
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
