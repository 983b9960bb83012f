"""MAVLink parameter values as each firmware puts them in PARAM_VALUE's float field.

PARAM_VALUE carries every parameter in one 32-bit float (``param_value``) with its type
(``param_type``, MAV_PARAM_TYPE). An autopilot says how it fills the float for integers in
AUTOPILOT_VERSION's ``capabilities``:

- **bytewise** (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, PX4: ``mavlink_parameters.cpp``
  copies the int32's four bytes into the float): NAV_RCL_ACT = 2 arrives as the float whose
  bits are 0x00000002, 2.8e-45. ``float(param_value)`` reads it as zero.
- **C cast** (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST, ArduPilot: ``GCS_Param.cpp``
  sends ``(float)value``): the float is the integer's value.

Measured on both firmwares' software-in-the-loop builds (``tests/data/param_values.csv``).
Before AUTOPILOT_VERSION arrives the station assumes the dialect's own encoding
(``Dialect.params_bytewise``, by name :data:`DIALECT_BYTEWISE`); floats (REAL32) are the same in both.
"""

from __future__ import annotations

import struct

from .registry import DIALECTS

UINT8, INT8, UINT16, INT16, UINT32, INT32, UINT64, INT64, REAL32, REAL64 = range(1, 11)
CAP_PARAM_ENCODE_BYTEWISE = 16  # MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
CAP_PARAM_ENCODE_C_CAST = 131072  # MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
#: the struct format of each integer type's bytes, little-endian (MAVLink's byte order)
_INT_FORMATS = {UINT8: "<B", INT8: "<b", UINT16: "<H", INT16: "<h", UINT32: "<I", INT32: "<i"}
#: how each dialect encodes integers when it has not (yet) said so in AUTOPILOT_VERSION
DIALECT_BYTEWISE = {n: d.params_bytewise for n, d in DIALECTS.items()}


def bytewise_from_capabilities(capabilities: int, default: bool) -> bool:
    """Whether integers come bytewise, from AUTOPILOT_VERSION's ``capabilities`` bit field
    (``default`` when it names neither encoding)."""
    if capabilities & CAP_PARAM_ENCODE_BYTEWISE:
        return True
    if capabilities & CAP_PARAM_ENCODE_C_CAST:
        return False
    return default


def decode(value: float, param_type: int, bytewise: bool) -> float:
    """The parameter's value from PARAM_VALUE's ``param_value`` float and ``param_type``.

    Bytewise integers are read from the float's own four bytes (the low bytes for 8- and
    16-bit types); C-cast integers and every float are the float itself. 64-bit types do not
    fit in the field: read as the float.
    """
    fmt = _INT_FORMATS.get(int(param_type))
    if not bytewise or fmt is None:
        return float(value)
    raw = struct.pack("<f", value)
    size = struct.calcsize(fmt)
    return float(struct.unpack(fmt, raw[:size])[0])


def encode(value: float, param_type: int, bytewise: bool) -> float:
    """The float a firmware puts in ``param_value`` for ``value`` of ``param_type``: the
    inverse of :func:`decode` (the emulated autopilots send their parameters with it)."""
    fmt = _INT_FORMATS.get(int(param_type))
    if not bytewise or fmt is None:
        return float(value)
    raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
    return float(struct.unpack("<f", raw)[0])


def raw_hex(value: float) -> str:
    """The four bytes of ``param_value`` as sent (little-endian), as hex: what a recorded
    trace keeps, so that a test can compare encodings bit for bit."""
    return struct.pack("<f", value).hex()
