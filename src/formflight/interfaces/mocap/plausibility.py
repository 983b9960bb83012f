"""Whether a mocap pose is plausible: the one rule the ground station (before a pose reaches
the estimators) and the vision relay (before it reaches an autopilot,
:mod:`formflight.interfaces.mocap.relay`) apply. Plain floats and ``math``: it runs for every body in
every frame, and in the reader process that must start fast.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

#: plausibility of a mocap pose after the last accepted one: the largest acceleration a
#: quadrotor can reach (about 2 g) and a margin for noise and the velocity estimate's error
MAX_ACCEL_M_S2 = 20.0
JUMP_MARGIN_M = 0.05
#: ... and for frames whose host stamps are late (a reader that was not scheduled, frames
#: read in a burst): the prediction may be off by this much time at the estimated speed [s]
TIMING_SLACK_S = 0.2


def implausible(
    prev: tuple | None,
    t: float,
    p: Any,
    q: Any,
    max_speed: float,
    frame_dt: float,
    v_prev: Sequence[float] | Any | None = None,
    max_accel: float = MAX_ACCEL_M_S2,
) -> str:
    """Why a mocap pose must be rejected ("" if it is plausible): non-finite values, a
    position farther than 100 m from the origin, a non-unit quaternion, or a jump from the
    previous accepted pose ``prev = (t, p, q)``: faster than ``max_speed`` [m/s], or farther
    from where that pose and its velocity ``v_prev`` [m/s] (the estimate) predict than an
    acceleration of ``max_accel`` [m/s^2] could take it (plus :data:`JUMP_MARGIN_M` for
    noise and :data:`TIMING_SLACK_S` of late stamps at the estimated speed). The second
    test keeps a pose that jumped and stayed rejected: by speed alone a 2 m jump becomes
    "plausible" 0.17 s later. (Plain floats: it runs for every body in every frame.)"""
    x, y, z = float(p[0]), float(p[1]), float(p[2])
    qw, qx, qy, qz = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    if not all(map(math.isfinite, (x, y, z, qw, qx, qy, qz))):
        return "non-finite pose"
    if abs(x) > 100.0 or abs(y) > 100.0 or abs(z) > 100.0:
        return f"absurd position ({x:.1f}, {y:.1f}, {z:.1f}) m"
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    if abs(n2 - 1.0) > 0.05:
        return f"non-unit quaternion (|q|^2 = {n2:.3f})"
    if prev is not None:
        pp = prev[1]
        dt = max(t - prev[0], frame_dt)
        d = math.sqrt((x - pp[0]) ** 2 + (y - pp[1]) ** 2 + (z - pp[2]) ** 2)
        if d / dt > max_speed:
            return f"jump of {d:.2f} m"
        vx, vy, vz = (float(c) for c in v_prev) if v_prev is not None else (0.0, 0.0, 0.0)
        ex, ey, ez = x - pp[0] - vx * dt, y - pp[1] - vy * dt, z - pp[2] - vz * dt
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        allowed = JUMP_MARGIN_M + speed * TIMING_SLACK_S + 0.5 * max_accel * dt * dt
        if math.sqrt(ex * ex + ey * ey + ez * ez) > allowed:
            return f"jump of {d:.2f} m"
    return ""
