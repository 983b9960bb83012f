"""Which autopilot failsafe settings are unsafe under a low ceiling (closed cases)."""

from formflight.interfaces.link.failsafe import DEFAULTS, LAB_VALUES, PARAMS, problems


def test_the_lab_guides_values_are_safe_on_both_firmwares():
    for dialect in ("px4", "ardupilot"):
        params = {**DEFAULTS[dialect], **LAB_VALUES[dialect]}
        assert problems(dialect, params, 2.7) == [], dialect


def test_firmware_defaults_name_what_to_change():
    apm = problems("ardupilot", DEFAULTS["ardupilot"], 2.7)
    assert apm == [
        "FS_GCS_ENABLE = 0 (disabled): a vehicle that loses the station keeps its last command; "
        "set FS_GCS_ENABLE = 5 (Land)"
    ]
    px4 = problems("px4", DEFAULTS["px4"], 2.7)  # RC loss chooses Return by default
    assert len(px4) == 1 and px4[0].startswith("NAV_RCL_ACT = 2 (Return): on RC loss it climbs to")
    assert px4[0].endswith("RTL_RETURN_ALT = 60 m, above the 2.7 m ceiling; set NAV_RCL_ACT = 3 (Land)")


def test_a_return_below_the_ceiling_is_allowed():
    # RTL that stays under the ceiling does not climb out (RTL_ALT is in cm on ArduPilot)
    assert problems("ardupilot", {**DEFAULTS["ardupilot"], "FS_GCS_ENABLE": 1, "RTL_ALT": 200}, 2.7) == []
    assert problems("px4", {**DEFAULTS["px4"], "NAV_RCL_ACT": 2, "RTL_RETURN_ALT": 2.0}, 2.7) == []


def test_fence_actions():
    fenced = {**DEFAULTS["ardupilot"], **LAB_VALUES["ardupilot"], "FENCE_ENABLE": 1, "FENCE_ACTION": 1}
    assert [p.split(" (")[0] for p in problems("ardupilot", fenced, 2.7)] == ["FENCE_ACTION = 1"]
    assert problems("ardupilot", {**fenced, "FENCE_ENABLE": 0}, 2.7) == []  # no fence, no action
    px4 = {**DEFAULTS["px4"], **LAB_VALUES["px4"], "GF_ACTION": 3}
    assert problems("px4", px4, 2.7)[0].startswith("GF_ACTION = 3 (Return): on a geofence breach")


def test_unread_parameters_are_named():
    got = problems("px4", {}, 2.7)
    assert got == [f"{n}: not read (no PARAM_VALUE)" for n in PARAMS["px4"]]
