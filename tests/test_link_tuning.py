"""The autopilot parameters the commands depend on (link/tuning.py)."""

import pytest

from formflight.interfaces.link.tuning import (
    DEFAULTS,
    LAB_VALUES,
    PARAMS,
    advice,
    attitude_gain,
    hover_thrust,
    problems,
)


def test_defaults_cover_what_is_read():
    for dialect in ("px4", "ardupilot"):
        assert set(PARAMS[dialect]) <= set(DEFAULTS[dialect])


def test_ardupilot_attitude_needs_thrust_as_thrust():
    apm = problems("ardupilot", DEFAULTS["ardupilot"], "attitude")
    assert apm == [
        "GUID_OPTIONS = 0: ArduCopter reads an attitude target's thrust as a climb rate (0.5 = hold) "
        "unless bit 3 is set; set GUID_OPTIONS = 8 (thrust as thrust)"
    ]
    # other bits are kept in the advice; the lab guide's value, or any with bit 3, passes
    assert (
        "set GUID_OPTIONS = 12"
        in problems("ardupilot", {**DEFAULTS["ardupilot"], "GUID_OPTIONS": 4}, "attitude")[0]
    )
    assert problems("ardupilot", {**DEFAULTS["ardupilot"], **LAB_VALUES["ardupilot"]}, "attitude") == []
    assert problems("ardupilot", {**DEFAULTS["ardupilot"], "GUID_OPTIONS": 9}, "attitude") == []
    # GUIDED's position and acceleration targets do not read the thrust field
    for command in ("position", "acceleration"):
        assert problems("ardupilot", DEFAULTS["ardupilot"], command) == []
    assert problems("px4", DEFAULTS["px4"], "attitude") == []


def test_unread_and_absurd_hover_thrust():
    assert problems("px4", {}, "position") == [f"{n}: not read (no PARAM_VALUE)" for n in PARAMS["px4"]]
    bad = problems("px4", {**DEFAULTS["px4"], "MPC_THR_HOVER": 0.05}, "attitude")
    assert len(bad) == 1 and bad[0].startswith("MPC_THR_HOVER = 0.05: not a hover thrust")
    assert hover_thrust("ardupilot", {"MOT_THST_HOVER": 0.42}) == 0.42
    assert hover_thrust("px4", {}) == 0.5  # the firmware's default, when not read


@pytest.mark.parametrize(("dialect", "gain"), [("px4", 4.0), ("ardupilot", 4.5)])
def test_attitude_gain_advice(dialect, gain):
    assert attitude_gain(dialect, DEFAULTS[dialect]) == (gain, gain)
    text = advice(dialect, DEFAULTS[dialect], 12.0)
    assert f"= {gain:g}" in text and "att_rp = 12 1/s" in text and f"--firmware {dialect}" in text
    assert advice(dialect, DEFAULTS[dialect], gain) == ""
    assert advice(dialect, DEFAULTS[dialect], gain * 1.2) == ""  # within 25 %
