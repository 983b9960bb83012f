"""Position control (eqs 9-11), sliding-mode formation term (eqs 16-17) and the mapping from
acceleration to attitude and thrust (eqs 7-8, corrected). The onboard attitude loop that
flies the attitude this computes is the vehicle's (:mod:`formflight.vehicle.autopilot`).

The same compiled functions run in the simulator and in the ground station.

Per horizontal axis, per control tick (docs/control.md)::

    e_p = p - r, e_v = v - r'                                   (eqs 9-10)
    sigma = e_v + c e_p                                         (sliding surface)
    u_nl = -K f(sigma), f = sigma / (|sigma| + delta)           (eqs 16-17; sat, sign optional)
    a = r''_ff - Kp e_p - Ki int(e_p) - Kd e_v - Kdp e_p' - Kdv e_v' + u_nl   (eq 11 + u_nl)

``e_p'`` and ``e_v'`` are differences of the sampled errors over the control period: Kdp is
then equivalent to a larger Kd with other eq-12 weights, Kdv is double-differenced noise. Both
are kept configurable so a study can show it. The integral is clamped (anti-windup:
|Ki int e| <= i_limit). Altitude has its own PID of the same structure (no sliding term).

Departures from the print: eq 8 reads ``y'' = -phi g`` (the print repeats theta); we use the
exact thrust-vector form (body z along a + g e_z) rather than the small-angle eqs 7-8, with
a tilt limit (default 25 deg).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .._jit import inline_kernel, kernel
from ..layout import layout
from .formation import MAX_SHAPES, SH

if TYPE_CHECKING:
    import numpy as np

#: per-vehicle controller parameters: row of an (N, CP.SIZE) float64 array
# fmt: off
CP = layout(
    "CPLayout",
    "controller parameters",
    [
        ("KP", 1), ("KI", 1), ("KD", 1), ("KDP", 1), ("KDV", 1),  # eq 9-11 gains
        ("C", 1), ("K", 1), ("DELTA", 1), ("SMC", 1),  # eq 16-17: c, k, delta, switching (SMC_*)
        ("ILIM", 1),  # horizontal integral limit [m/s^2]
        ("KPZ", 1), ("KIZ", 1), ("KDZ", 1), ("ILIMZ", 1),  # height loop
        ("TILT", 1), ("AZMIN", 1), ("AZMAX", 1),  # tilt limit [rad], vertical acceleration limits [m/s^2]
        ("MASS", 1), ("G", 1), ("YAW", 1),  # [kg], [m/s^2], yaw setpoint [rad]
        ("VMODE", 1), ("VTARGET", 1), ("L", 3),  # velocity filter (FILTER_*), its target, eq-12 weights
        ("FF", 1),  # feed-forward source (FF_*)
        ("ROLE", 1), ("ALPHA", 1), ("DLF", 1),  # role (ROLE_*), eq-14 bearing [rad] and distance [m]
        ("HEIGHT", 1),  # flight height [m]
        ("GEOM", 1), ("RHOMIN", 1), ("RHOMAX", 1),  # formation geometry (GEOMETRY_*), guard radii [m]
        ("PAD", 2),  # take-off pad [m; world]
        ("HEAD0", 1),  # heading geometry: the heading held until the leader first moves [rad]
        ("NSH", 1), ("SH", (SH, MAX_SHAPES)),  # offset geometries: the shape schedule, its entries
        ("AVOID", 1), ("AVOID_D", 1), ("AVOID_K", 2),  # collision avoidance (AVOID_*), distance [m], k0, k1
        # FF_ESTIMATED: the leader filter's white-jerk density [m^2/s^5], mocap variance [m^2]
        ("KFQ", 1), ("KFR", 1),
    ],
)
# fmt: on

SMC_OFF, SMC_SMOOTH, SMC_SAT, SMC_SIGN = 0, 1, 2, 3
SMC_NAMES = {"off": SMC_OFF, "smooth": SMC_SMOOTH, "sat": SMC_SAT, "sign": SMC_SIGN}
FF_NONE, FF_PLAN, FF_DIFFERENCED, FF_ESTIMATED = 0, 1, 2, 3
FF_NAMES = {"none": FF_NONE, "plan": FF_PLAN, "differenced": FF_DIFFERENCED, "estimated": FF_ESTIMATED}
TARGET_BOTH, TARGET_REFERENCE = 0, 1
TARGET_NAMES = {"both": TARGET_BOTH, "reference": TARGET_REFERENCE}
ROLE_LEADER, ROLE_FOLLOWER = 0, 1

#: position-loop memory (a field of the controller-state row, :data:`formflight.ground.mission.CS`)
# fmt: off
PL = layout(
    "PLLayout",
    "position-loop memory",
    [("INT", 3), ("EP", 3), ("EV", 3), ("OK", 1)],  # integral of e_p, previous e_p, e_v; valid
)
# fmt: on


@inline_kernel
def switching(mode: int, sigma: float, delta: float) -> float:
    """Switching function of the sliding term: eq 17's smooth sigma/(|sigma|+delta) (default),
    sat(sigma/delta) or sign(sigma). Output in [-1, 1]."""
    if mode == SMC_SMOOTH:
        return sigma / (abs(sigma) + delta)
    if mode == SMC_SAT:
        s = sigma / delta
        return min(1.0, max(-1.0, s))
    if mode == SMC_SIGN:
        if sigma > 0.0:
            return 1.0
        if sigma < 0.0:
            return -1.0
        return 0.0
    return 0.0


@inline_kernel
def position_control(
    mem: np.ndarray,
    i: int,
    base: int,
    cp: np.ndarray,
    dt: float,
    px: float,
    py: float,
    pz: float,
    vx: float,
    vy: float,
    vz: float,
    rx: float,
    ry: float,
    rz: float,
    rvx: float,
    rvy: float,
    rvz: float,
    rax: float,
    ray: float,
    raz: float,
    sliding: bool,
    integrate: bool | np.bool_,
) -> tuple[float, float, float, float, float]:
    """Eq 9-11 plus the eq 16-17 sliding term: acceleration command [m/s^2; world].

    Args:
        mem: controller-state array; row ``i``, ``PL.SIZE`` values from ``base`` hold the
            integral and previous errors.
        cp: controller parameters (N, CP.SIZE).
        dt: control period [s] (for the integral and the damping-term differences).
        p, v: estimated position [m] and velocity [m/s] (world).
        r, rv, ra: reference position, velocity and feed-forward acceleration.
        sliding: add u_nl on x and y (followers in formation).
        integrate: run the integrators (airborne); otherwise they are held.

    Returns:
        (ax, ay, az, sigma_x, sigma_y).
    """
    ep = (float(px - rx), float(py - ry), float(pz - rz))
    ev = (float(vx - rvx), float(vy - rvy), float(vz - rvz))
    ra = (float(rax), float(ray), float(raz))
    ok = mem[i, base + PL.OK] > 0.5
    out0 = 0.0
    out1 = 0.0
    out2 = 0.0
    sig0 = 0.0
    sig1 = 0.0
    for a in range(3):
        if a < 2:
            kp, ki, kd, lim = cp[i, CP.KP], cp[i, CP.KI], cp[i, CP.KD], cp[i, CP.ILIM]
        else:
            kp, ki, kd, lim = cp[i, CP.KPZ], cp[i, CP.KIZ], cp[i, CP.KDZ], cp[i, CP.ILIMZ]
        if integrate and ki > 0.0:
            s = mem[i, base + PL.INT + a] + ep[a] * dt
            bound = lim / ki
            mem[i, base + PL.INT + a] = min(bound, max(-bound, s))
        dep = 0.0
        dev = 0.0
        if ok and dt > 0.0:
            dep = (ep[a] - mem[i, base + PL.EP + a]) / dt
            dev = (ev[a] - mem[i, base + PL.EV + a]) / dt
        acc = (
            ra[a]
            - kp * ep[a]
            - ki * mem[i, base + PL.INT + a]
            - kd * ev[a]
            - cp[i, CP.KDP] * dep
            - cp[i, CP.KDV] * dev
        )
        if sliding and a < 2:
            sigma = ev[a] + cp[i, CP.C] * ep[a]
            acc -= cp[i, CP.K] * switching(int(cp[i, CP.SMC]), sigma, cp[i, CP.DELTA])
            if a == 0:
                sig0 = sigma
            else:
                sig1 = sigma
        mem[i, base + PL.EP + a] = ep[a]
        mem[i, base + PL.EV + a] = ev[a]
        if a == 0:
            out0 = acc
        elif a == 1:
            out1 = acc
        else:
            out2 = acc
    mem[i, base + PL.OK] = 1.0
    return out0, out1, out2, sig0, sig1


@inline_kernel
def reset_position_memory(mem: np.ndarray, i: int, base: int) -> None:
    """Clear integrals and previous errors (on the ground, before take-off)."""
    for k in range(PL.SIZE):
        mem[i, base + k] = 0.0


@kernel
def acceleration_to_attitude(
    ax: float,
    ay: float,
    az: float,
    yaw: float,
    mass: float,
    g: float,
    tilt_max: float,
    az_min: float,
    az_max: float,
) -> tuple[float, float, float, float, float, float, float, float]:
    """Acceleration command [m/s^2; world] -> attitude setpoint and thrust (eqs 7-8 corrected).

    The body z axis is aligned with ``a + g e_z`` (exact form; for small angles this is
    theta = (c_psi a_x + s_psi a_y)/g, phi = (s_psi a_x - c_psi a_y)/g), heading ``yaw``
    [rad]. ``a_z`` is clamped to [az_min, az_max] first, then the horizontal part is limited
    so the tilt stays within ``tilt_max`` [rad] (|a_xy| <= (g + a_z) tan tilt_max).
    Thrust U1 = m |a + g e_z| = m (g + a_z) / (c_phi c_theta).

    Returns:
        (qw, qx, qy, qz, thrust [N], ax, ay, az) with the limited acceleration.
    """
    az = min(az_max, max(az_min, az))
    fz = g + az
    lim = fz * math.tan(tilt_max)
    axy = math.sqrt(ax * ax + ay * ay)
    if axy > lim:
        s = lim / axy
        ax *= s
        ay *= s
    n = math.sqrt(ax * ax + ay * ay + fz * fz)
    zx, zy, zz = ax / n, ay / n, fz / n
    # heading: x_b = (y_c x z_b)/|.| with y_c = (-sin yaw, cos yaw, 0) keeps x_b in the
    # vertical plane of the heading, so the ZYX yaw of the result is exactly ``yaw``
    ycx, ycy = -math.sin(yaw), math.cos(yaw)
    xbx = ycy * zz
    xby = -ycx * zz
    xbz = ycx * zy - ycy * zx
    nx = math.sqrt(xbx * xbx + xby * xby + xbz * xbz)
    xbx, xby, xbz = xbx / nx, xby / nx, xbz / nx
    ybx = zy * xbz - zz * xby
    yby = zz * xbx - zx * xbz
    ybz = zx * xby - zy * xbx
    # rotation matrix [xb yb zb] -> quaternion (body -> world)
    r00, r01, r02 = xbx, ybx, zx
    r10, r11, r12 = xby, yby, zy
    r20, r21, r22 = xbz, ybz, zz
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 0.5 / math.sqrt(tr + 1.0)
        qw = 0.25 / s
        qx = (r21 - r12) * s
        qy = (r02 - r20) * s
        qz = (r10 - r01) * s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        qw = (r21 - r12) / s
        qx = 0.25 * s
        qy = (r01 + r10) / s
        qz = (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        qw = (r02 - r20) / s
        qx = (r01 + r10) / s
        qy = 0.25 * s
        qz = (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        qw = (r10 - r01) / s
        qx = (r02 + r20) / s
        qy = (r12 + r21) / s
        qz = 0.25 * s
    if qw < 0.0:
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    return qw, qx, qy, qz, mass * n, ax, ay, az
