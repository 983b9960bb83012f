"""The one place where the mocap frame (ENU: x, y, z up; body FLU) meets MAVLink's NED/FRD.

- positions, velocities, accelerations: ``(x, y, z)_ENU -> (y, x, -z)_NED`` (an involution)
- quaternions (body -> world): ``q_ned = (w + z, x + y, x - y, w - z) / sqrt(2)`` for
  ``q_enu = (w, x, y, z)``; this includes the body change FLU -> FRD
- yaw: ``yaw_ned = pi/2 - yaw_enu``
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

S2 = 1.0 / math.sqrt(2.0)


def enu_to_ned(v: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """Vector ENU -> NED (position [m], velocity [m/s], acceleration [m/s^2])."""
    return (float(v[1]), float(v[0]), -float(v[2]))


def ned_to_enu(v: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """Vector NED -> ENU (the same swap; it is its own inverse)."""
    return (float(v[1]), float(v[0]), -float(v[2]))


def quat_enu_to_ned(q: Sequence[float] | np.ndarray) -> tuple[float, float, float, float]:
    """Attitude (w, x, y, z), body FLU -> world ENU, to body FRD -> world NED."""
    w, x, y, z = (float(c) for c in q)
    return ((w + z) * S2, (x + y) * S2, (x - y) * S2, (w - z) * S2)


def quat_ned_to_enu(q: Sequence[float] | np.ndarray) -> tuple[float, float, float, float]:
    """Inverse of :func:`quat_enu_to_ned`."""
    a, b, c, d = (float(v) for v in q)
    # w + z = a s2^-1, w - z = d s2^-1, x + y = b s2^-1, x - y = c s2^-1
    return ((a + d) * S2, (b + c) * S2, (b - c) * S2, (a - d) * S2)


def yaw_enu_to_ned(yaw: float) -> float:
    """Heading [rad] ENU (from x, counter-clockwise) -> NED (from north, clockwise)."""
    return math.atan2(math.sin(math.pi / 2 - yaw), math.cos(math.pi / 2 - yaw))


def yaw_ned_to_enu(yaw: float) -> float:
    """Inverse of :func:`yaw_enu_to_ned` (the same map)."""
    return yaw_enu_to_ned(yaw)


def euler_to_quat_frd(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """MAVLink ATTITUDE angles [rad] (Z-Y-X: yaw, then pitch, then roll; body FRD -> world
    NED) -> quaternion (w, x, y, z) in the same frames."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quat_to_euler_frd(q: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`euler_to_quat_frd`: (roll, pitch, yaw) [rad]."""
    w, x, y, z = (float(c) for c in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw
