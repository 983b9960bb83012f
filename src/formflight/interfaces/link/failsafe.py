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
        "RTL_RETURN_ALT": 60.0,
    },
}

#: the values the lab guide tells a low-ceiling mocap lab to set (each lands in place)
LAB_VALUES = {
    # FS_GCS_TIMEOUT 2 s (its minimum) and GUID_TIMEOUT 1 s: a vehicle whose station died
    # flies its last attitude for 1 s (not 3), and lands after 2 s (not 5)
    "ardupilot": {"FS_GCS_ENABLE": 5.0, "FENCE_ACTION": 2.0, "FS_GCS_TIMEOUT": 2.0, "GUID_TIMEOUT": 1.0},
    "px4": {"COM_OBL_RC_ACT": 4.0, "NAV_DLL_ACT": 3.0, "NAV_RCL_ACT": 3.0},
}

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
        for name, table, ret, land, what in checks:
            if name in params and int(params[name]) == ret and climbs:
                out.append(
                    f"{name} = {params[name]:g} (Return): on {what} it climbs to RTL_RETURN_ALT = "
                    f"{rtl_m:g} m, above the {ceiling_m:g} m ceiling; set {name} = {land} "
                    f"({table[land]})"
                )
    return out
