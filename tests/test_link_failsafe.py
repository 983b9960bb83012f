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
    # offboard loss holds position by default, RC loss chooses Return: both named
    px4 = problems("px4", DEFAULTS["px4"], 2.7)
    assert len(px4) == 2
    assert px4[0] == (
        "COM_OBL_RC_ACT = 0 (Position): on offboard loss it stays in the air instead of landing "
        "where it is; set COM_OBL_RC_ACT = 4 (Land)"
    )
    assert px4[1].startswith("NAV_RCL_ACT = 2 (Return): on RC loss it climbs to")
    assert px4[1].endswith("RTL_RETURN_ALT = 30 m, above the 2.7 m ceiling; set NAV_RCL_ACT = 3 (Land)")


def test_every_offboard_loss_action_but_land_is_refused():
    for value, word in ((0, "stays in the air"), (1, "drifts"), (2, "drifts"), (5, "stays in the air"),
                        (6, "falls"), (7, "falls")):  # fmt: skip
        got = problems("px4", {**DEFAULTS["px4"], **LAB_VALUES["px4"], "COM_OBL_RC_ACT": value}, 2.7)
        assert len(got) == 1 and got[0].startswith(f"COM_OBL_RC_ACT = {value} (") and word in got[0]
    got = problems("px4", {**DEFAULTS["px4"], **LAB_VALUES["px4"], "COM_OBL_RC_ACT": 3}, 2.7)
    assert got[0].startswith("COM_OBL_RC_ACT = 3 (Return): on offboard loss it climbs")


def test_the_guide_lists_the_one_set_of_lab_values():
    """docs/lab-guide.md's parameter tables give each value failsafe.LAB_VALUES and
    tuning.LAB_VALUES hold (what `formflight sitl --guide-params` sets)."""
    import re
    from pathlib import Path

    from formflight.interfaces.link import tuning

    guide = (Path(__file__).parents[1] / "docs" / "lab-guide.md").read_text()
    for dialect in ("px4", "ardupilot"):
        for name, value in {**LAB_VALUES[dialect], **tuning.LAB_VALUES[dialect]}.items():
            rows = re.findall(rf"^\| `{name}` \| ([^|]+) \|", guide, flags=re.M)
            assert rows, f"{name} has no row in docs/lab-guide.md"
            assert any(re.match(rf"{value:g}\b", r.strip()) for r in rows), (name, value, rows)


def test_a_return_below_the_ceiling_is_allowed():
    # RTL that stays under the ceiling does not climb out (RTL_ALT is in cm on ArduPilot)
    assert problems("ardupilot", {**DEFAULTS["ardupilot"], "FS_GCS_ENABLE": 1, "RTL_ALT": 200}, 2.7) == []
    low = {**DEFAULTS["px4"], **LAB_VALUES["px4"], "NAV_RCL_ACT": 2, "RTL_RETURN_ALT": 2.0}
    assert problems("px4", low, 2.7) == []


def test_fence_actions():
    fenced = {**DEFAULTS["ardupilot"], **LAB_VALUES["ardupilot"], "FENCE_ENABLE": 1, "FENCE_ACTION": 1}
    assert [p.split(" (")[0] for p in problems("ardupilot", fenced, 2.7)] == ["FENCE_ACTION = 1"]
    assert problems("ardupilot", {**fenced, "FENCE_ENABLE": 0}, 2.7) == []  # no fence, no action
    px4 = {**DEFAULTS["px4"], **LAB_VALUES["px4"], "GF_ACTION": 3}
    assert problems("px4", px4, 2.7)[0].startswith("GF_ACTION = 3 (Return): on a geofence breach")


def test_unread_parameters_are_named():
    got = problems("px4", {}, 2.7)
    assert got == [f"{n}: not read (no PARAM_VALUE)" for n in PARAMS["px4"]]
