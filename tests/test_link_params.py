"""PARAM_VALUE's encodings (interfaces/link/params.py), against what the real firmwares sent.

``tests/data/firmware/param_values.csv`` holds PARAM_VALUE fields as PX4 (SIH) and ArduCopter
software-in-the-loop builds sent them to ``formflight fly`` (recorded by
``benchmarks/real_firmware.py --record-traces``): the four bytes of the float field, the type,
and the value the firmware's own parameter has.
"""

import csv
import math
import struct
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from formflight.interfaces.link import params

TRACE = Path(__file__).parent / "data" / "firmware" / "param_values.csv"


def trace_rows(firmware: str) -> list[dict]:
    with TRACE.open(newline="") as fh:
        return [r for r in csv.DictReader(fh) if r["firmware"] == firmware]


def as_sent(raw_hex: str) -> float:
    """The float field as pymavlink hands it to the station."""
    return struct.unpack("<f", bytes.fromhex(raw_hex))[0]


def test_px4_sends_integers_bytewise_and_they_decode_to_their_values():
    rows = trace_rows("px4")
    ints = [r for r in rows if int(r["param_type"]) == params.INT32]
    assert {"NAV_RCL_ACT", "COM_OBL_RC_ACT", "NAV_DLL_ACT"} <= {r["name"] for r in ints}
    for r in rows:
        got = params.decode(as_sent(r["raw_hex"]), int(r["param_type"]), bytewise=True)
        assert math.isclose(got, float(r["value"]), rel_tol=1e-6), r
    # what the station read before: the float itself, a denormal (NAV_RCL_ACT = 2, Return,
    # read as 2.8e-45: its failsafe check passed everything)
    rcl = next(r for r in ints if r["name"] == "NAV_RCL_ACT")
    assert float(rcl["value"]) >= 1.0 and 0.0 < as_sent(rcl["raw_hex"]) < 1e-40
    assert as_sent(params.raw_hex(params.encode(2, params.INT32, True))) == pytest.approx(2.8e-45, rel=0.01)


def test_ardupilot_casts_integers_and_they_decode_to_their_values():
    rows = trace_rows("ardupilot")
    assert any(int(r["param_type"]) != params.REAL32 for r in rows)
    for r in rows:
        got = params.decode(as_sent(r["raw_hex"]), int(r["param_type"]), bytewise=False)
        assert math.isclose(got, float(r["value"]), rel_tol=1e-6), r
        assert as_sent(r["raw_hex"]) == float(r["value"])  # the float is the value


@given(
    st.integers(-(2**31), 2**31 - 1).filter(
        lambda v: not math.isnan(struct.unpack("<f", struct.pack("<i", v))[0])
    )
)
def test_bytewise_int32_round_trips(v):
    assert params.decode(params.encode(v, params.INT32, True), params.INT32, True) == v


@given(st.integers(-128, 127), st.integers(0, 255), st.integers(-(2**15), 2**15 - 1))
def test_bytewise_small_integers_use_the_low_bytes(i8, u8, i16):
    for v, typ in ((i8, params.INT8), (u8, params.UINT8), (i16, params.INT16)):
        assert params.decode(params.encode(v, typ, True), typ, True) == v


def test_floats_and_cast_integers_are_the_float_itself():
    assert params.decode(0.35, params.REAL32, True) == 0.35
    assert params.decode(5.0, params.INT8, False) == 5.0
    assert params.encode(5, params.INT8, False) == 5.0


def test_the_capability_bits_decide_and_the_dialect_fills_in():
    assert params.bytewise_from_capabilities(params.CAP_PARAM_ENCODE_BYTEWISE, False) is True
    assert params.bytewise_from_capabilities(params.CAP_PARAM_ENCODE_C_CAST, True) is False
    assert params.bytewise_from_capabilities(0, True) is True  # says neither: the dialect's own
    assert params.DIALECT_BYTEWISE == {"px4": True, "ardupilot": False}
