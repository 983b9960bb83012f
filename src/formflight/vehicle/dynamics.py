"""Rigid-body dynamics of a quadrotor (eqs 1-6), with ground contact.

State of one vehicle, a row of an (N, X.SIZE) float64 array (world = mocap frame, z up):

- position [m; world], velocity [m/s; world]
- quaternion [qw, qx, qy, qz; body -> world]
- body rates p, q, r [rad/s; body FLU] (eq 3: these are rates, not angles)
- motor thrusts F1..F4 [N] (state of the first-order motor lag)
- ground-contact flag (1 while resting on the floor)

Two models:

- ``MODEL_FULL`` (default): Newton-Euler, eq 1 with the identity ``m I3`` (the print's
  ``m J3x3`` is a typo) written in the world frame for translation, ``J w' = tau - w x J w``
  for rotation, quaternion kinematics (no gimbal lock).
- ``MODEL_PAPER``: the simplified eq 6: translational rows of eq 6 (exact given the Euler
  angles), rotational rows ``phi'' = U2/Jxx`` etc., i.e. Euler-angle accelerations driven
  directly by the torques, gyroscopic coupling dropped. The body-rate slots then hold the
  Euler-angle rates.

Integration: motors exactly discretised, then translation with ``p += h v + h^2 a / 2,
v += h a`` (exact for constant acceleration), rotation semi-implicit (rates first, then the
quaternion, renormalised). Steps are at most the physics period (1 ms by default).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .._jit import inline_kernel, kernel
from ..layout import layout
from .airframe import VP, mix

if TYPE_CHECKING:
    import numpy as np

#: one vehicle's true state: row of an (N, X.SIZE) float64 array (eq 1-6)
# fmt: off
X = layout(
    "XLayout",
    "vehicle state",
    [
        ("P", 3),  # position [m; world]
        ("V", 3),  # velocity [m/s; world]
        ("Q", 4),  # attitude quaternion w, x, y, z (body -> world)
        ("W", 3),  # body rates [rad/s; body]
        ("F", 4),  # motor thrusts F1..F4 [N]
        ("GROUND", 1),  # resting on the floor
    ],
)
# fmt: on

MODEL_FULL = 0
MODEL_PAPER = 1


@kernel
def quat_to_euler(qw: float, qx: float, qy: float, qz: float) -> tuple[float, float, float]:
    """Quaternion (body -> world) -> ZYX Euler angles (roll phi, pitch theta, yaw psi) [rad].

    Convention of eq 2: world -> body is R_x(phi) R_y(theta) R_z(psi) transposed, i.e.
    body -> world = R_z(psi) R_y(theta) R_x(phi).
    """
    sinr = 2.0 * (qw * qx + qy * qz)
    cosr = 1.0 - 2.0 * (qx * qx + qy * qy)
    phi = math.atan2(sinr, cosr)
    sinp = 2.0 * (qw * qy - qz * qx)
    sinp = min(1.0, max(-1.0, sinp))
    theta = math.asin(sinp)
    siny = 2.0 * (qw * qz + qx * qy)
    cosy = 1.0 - 2.0 * (qy * qy + qz * qz)
    psi = math.atan2(siny, cosy)
    return phi, theta, psi


@kernel
def euler_to_quat(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles [rad] -> quaternion (qw, qx, qy, qz; body -> world)."""
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


@inline_kernel
def quat_body_z(qw: float, qx: float, qy: float, qz: float) -> tuple[float, float, float]:
    """Third column of R(q): the body z axis in the world frame (unit vector)."""
    return (
        2.0 * (qx * qz + qw * qy),
        2.0 * (qy * qz - qw * qx),
        1.0 - 2.0 * (qx * qx + qy * qy),
    )


@kernel
def quat_mul(
    aw: float, ax: float, ay: float, az: float, bw: float, bx: float, by: float, bz: float
) -> tuple[float, float, float, float]:
    """Hamilton product a * b of two quaternions given as scalars (w, x, y, z)."""
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@inline_kernel
def step_vehicle(
    x: np.ndarray,
    i: int,
    vp: np.ndarray,
    fcmd: np.ndarray,
    h: float,
    alpha: float,
    model: int,
    fx_ext: float,
    fy_ext: float,
    fz_ext: float,
) -> None:
    """Advance vehicle ``i`` by ``h`` seconds in place.

    Args:
        x: state array (N, X.SIZE), updated in row ``i``.
        vp: packed vehicle parameters (N, VP.SIZE).
        fcmd: commanded motor thrusts (N, 4) [N] (motor-lag inputs).
        h: step [s], > 0.
        alpha: motor-lag factor for this step, ``vehicle.motor_lag_factor(h, tau)``.
        model: MODEL_FULL or MODEL_PAPER.
        fx_ext, fy_ext, fz_ext: extra world-frame force this step [N] (gusts).
    """
    # every parameter is read here, before the first branch (the motor loop unrolled): the
    # inlined copies of ``vp`` and ``fcmd`` then die in the block they were made in, and
    # numba drops their reference counts, which were otherwise paid at every physics step
    # (docs/performance.md, "Reference counts in the loop")
    m = vp[i, VP.MASS]
    g = vp[i, VP.G]
    arm, km = vp[i, VP.L], vp[i, VP.KM]
    drag_xy, drag_z = vp[i, VP.DRAG_XY], vp[i, VP.DRAG_Z]
    fdx, fdy, fdz = vp[i, VP.FD], vp[i, VP.FD + 1], vp[i, VP.FD + 2]
    jxx, jyy, jzz = vp[i, VP.JXX], vp[i, VP.JYY], vp[i, VP.JZZ]
    tdx, tdy, tdz = vp[i, VP.TD], vp[i, VP.TD + 1], vp[i, VP.TD + 2]
    # motors: first-order lag, exact discretisation
    x[i, X.F] += alpha * (fcmd[i, 0] - x[i, X.F])
    x[i, X.F + 1] += alpha * (fcmd[i, 1] - x[i, X.F + 1])
    x[i, X.F + 2] += alpha * (fcmd[i, 2] - x[i, X.F + 2])
    x[i, X.F + 3] += alpha * (fcmd[i, 3] - x[i, X.F + 3])
    u1, u2, u3, u4 = mix(x[i, X.F], x[i, X.F + 1], x[i, X.F + 2], x[i, X.F + 3], arm, km)
    qw, qx, qy, qz = x[i, X.Q], x[i, X.Q + 1], x[i, X.Q + 2], x[i, X.Q + 3]
    bx, by, bz = quat_body_z(qw, qx, qy, qz)
    vx, vy, vz = x[i, X.V], x[i, X.V + 1], x[i, X.V + 2]
    # translational (world frame), eq 1 / eq 6 rows 1-3
    fx = u1 * bx - drag_xy * vx + fdx + fx_ext
    fy = u1 * by - drag_xy * vy + fdy + fy_ext
    fz = u1 * bz - drag_z * vz + fdz + fz_ext - m * g
    ax, ay, az = fx / m, fy / m, fz / m

    on_ground = x[i, X.GROUND] > 0.5
    if on_ground and az <= 0.0:
        # resting on the floor: the floor carries the vehicle, friction holds it
        x[i, X.V] = 0.0
        x[i, X.V + 1] = 0.0
        x[i, X.V + 2] = 0.0
        x[i, X.P + 2] = 0.0
        x[i, X.W] = 0.0
        x[i, X.W + 1] = 0.0
        x[i, X.W + 2] = 0.0
        return

    x[i, X.P] += h * vx + 0.5 * h * h * ax
    x[i, X.P + 1] += h * vy + 0.5 * h * h * ay
    x[i, X.P + 2] += h * vz + 0.5 * h * h * az
    x[i, X.V] = vx + h * ax
    x[i, X.V + 1] = vy + h * ay
    x[i, X.V + 2] = vz + h * az

    tx = u2 + tdx
    ty = u3 + tdy
    tz = u4 + tdz
    wx, wy, wz = x[i, X.W], x[i, X.W + 1], x[i, X.W + 2]
    if model == MODEL_FULL:
        # J w' = tau - w x (J w)
        dwx = (tx - (wy * jzz * wz - wz * jyy * wy)) / jxx
        dwy = (ty - (wz * jxx * wx - wx * jzz * wz)) / jyy
        dwz = (tz - (wx * jyy * wy - wy * jxx * wx)) / jzz
        wx += h * dwx
        wy += h * dwy
        wz += h * dwz
        # q' = 0.5 q * (0, w)
        dw, dx, dy, dz = quat_mul(qw, qx, qy, qz, 0.0, wx, wy, wz)
        qw += 0.5 * h * dw
        qx += 0.5 * h * dx
        qy += 0.5 * h * dy
        qz += 0.5 * h * dz
    else:
        # eq 6, rows 4-6: Euler-angle accelerations = torque / inertia
        phi, theta, psi = quat_to_euler(qw, qx, qy, qz)
        wx += h * tx / jxx
        wy += h * ty / jyy
        wz += h * tz / jzz
        phi += h * wx
        theta += h * wy
        psi += h * wz
        qw, qx, qy, qz = euler_to_quat(phi, theta, psi)
    n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    x[i, X.Q] = qw * n
    x[i, X.Q + 1] = qx * n
    x[i, X.Q + 2] = qy * n
    x[i, X.Q + 3] = qz * n
    x[i, X.W] = wx
    x[i, X.W + 1] = wy
    x[i, X.W + 2] = wz

    # ground contact: the floor at z = 0 cannot be passed
    if x[i, X.P + 2] <= 0.0:
        x[i, X.P + 2] = 0.0
        if x[i, X.V + 2] < 0.0:
            x[i, X.V + 2] = 0.0
        if az <= 0.0:
            x[i, X.GROUND] = 1.0
            # touchdown: level the airframe, keep its heading
            _, _, psi = quat_to_euler(x[i, X.Q], x[i, X.Q + 1], x[i, X.Q + 2], x[i, X.Q + 3])
            cw, sw, cx_, sx_ = euler_to_quat(0.0, 0.0, psi)
            x[i, X.Q], x[i, X.Q + 1], x[i, X.Q + 2], x[i, X.Q + 3] = cw, sw, cx_, sx_
    else:
        x[i, X.GROUND] = 0.0
