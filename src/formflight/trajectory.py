"""Leader paths and their planned derivatives (for reference feed-forward).

A path is packed into a 1-D float64 array (``pack_*``) that the compiled kernels read with
:func:`plan`. Time ``tau`` [s] counts from the start of the formation phase; every path
starts and ends at rest: circle and figure-eight ramp their phase rate up and down with a
smoothstep over ``ramp_s`` at both ends, waypoint segments are minimum-jerk. Positions in m,
world (mocap) frame, z up.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ._jit import inline_kernel, kernel

PATH_CIRCLE = 0
PATH_FIGURE8 = 1
PATH_WAYPOINTS = 2
PATH_NAMES = {"circle": PATH_CIRCLE, "figure8": PATH_FIGURE8, "waypoints": PATH_WAYPOINTS}

TP_KIND, TP_DURATION, TP_RAMP = 0, 1, 2
TP_CX, TP_CY, TP_A, TP_OMEGA, TP_Z, TP_B = 3, 4, 5, 6, 7, 8  # circle / figure-eight
TP_PHASE0 = 9
TP_NWP = 3  # waypoints: count, then (t, x, y, z) per waypoint from TP_WP
TP_WP = 4


def pack_circle(
    center: Sequence[float],
    radius: float,
    omega: float,
    height: float,
    duration: float,
    ramp: float,
    phase0: float = 0.0,
) -> np.ndarray:
    """Circle about ``center`` [m] of ``radius`` [m] at angular speed ``omega`` [rad/s]
    (positive = counter-clockwise seen from above) and ``height`` [m]; starts at angle
    ``phase0`` [rad]."""
    tp = np.zeros(10)
    tp[TP_KIND] = PATH_CIRCLE
    tp[TP_DURATION], tp[TP_RAMP] = duration, ramp
    tp[TP_CX], tp[TP_CY], tp[TP_A], tp[TP_OMEGA], tp[TP_Z] = center[0], center[1], radius, omega, height
    tp[TP_PHASE0] = phase0
    return tp


def pack_figure8(
    center: Sequence[float],
    half_width: float,
    half_height: float,
    omega: float,
    height: float,
    duration: float,
    ramp: float,
) -> np.ndarray:
    """Gerono lemniscate x = cx + a sin s, y = cy + b sin s cos s, s' = omega [rad/s]."""
    tp = np.zeros(10)
    tp[TP_KIND] = PATH_FIGURE8
    tp[TP_DURATION], tp[TP_RAMP] = duration, ramp
    tp[TP_CX], tp[TP_CY], tp[TP_A], tp[TP_OMEGA], tp[TP_Z] = center[0], center[1], half_width, omega, height
    tp[TP_B] = half_height
    return tp


def pack_waypoints(
    times: Sequence[float] | np.ndarray, points: Sequence[Sequence[float]] | np.ndarray, duration: float
) -> np.ndarray:
    """Waypoints ``points`` (M, 3) [m] reached at ``times`` (M,) [s, from formation start,
    increasing, first 0]; minimum-jerk between consecutive ones, at rest at each."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    ts = np.asarray(times, dtype=float).reshape(-1)
    tp = np.zeros(TP_WP + 4 * len(ts))
    tp[TP_KIND] = PATH_WAYPOINTS
    tp[TP_DURATION] = duration
    tp[TP_NWP] = len(ts)
    for k in range(len(ts)):
        tp[TP_WP + 4 * k] = ts[k]
        tp[TP_WP + 4 * k + 1 : TP_WP + 4 * k + 4] = pts[k]
    return tp


@kernel
def min_jerk(u: float) -> tuple[float, float, float]:
    """Minimum-jerk blend s(u) = 10u^3 - 15u^4 + 6u^5 on [0, 1] and its first two
    derivatives with respect to u (clamped outside [0, 1])."""
    if u <= 0.0:
        return 0.0, 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0, 0.0
    u2 = u * u
    u3 = u2 * u
    return (
        10.0 * u3 - 15.0 * u3 * u + 6.0 * u3 * u2,
        30.0 * u2 - 60.0 * u3 + 30.0 * u3 * u,
        60.0 * u - 180.0 * u2 + 120.0 * u3,
    )


@inline_kernel
def ramped_phase(tau: float, duration: float, ramp: float, omega: float) -> tuple[float, float, float]:
    """Phase s(tau) [rad], rate s' and s'' of a path whose rate ramps smoothly from 0 to
    ``omega`` over ``ramp`` seconds, holds, and ramps back to 0 by ``duration``.

    Ramp profile g(u) = 3u^2 - 2u^3, so s = omega * ramp * (u^3 - u^4/2) on the way up.
    """
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    tr = min(ramp, 0.5 * duration)
    if tau >= duration:
        tau = duration
    if tr <= 0.0:
        return omega * tau, omega, 0.0
    full = omega * tr * 0.5  # phase gained during one ramp
    if tau < tr:
        u = tau / tr
        return (
            omega * tr * (u**3 - 0.5 * u**4),
            omega * (3 * u * u - 2 * u**3),
            omega * (6 * u - 6 * u * u) / tr,
        )
    if tau <= duration - tr:
        return full + omega * (tau - tr), omega, 0.0
    u = (duration - tau) / tr
    s_end = 2.0 * full + omega * (duration - 2.0 * tr)
    return (
        s_end - omega * tr * (u**3 - 0.5 * u**4),
        omega * (3 * u * u - 2 * u**3),
        -omega * (6 * u - 6 * u * u) / tr,
    )


@kernel
def plan(tp: np.ndarray, tau: float) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Planned leader state at ``tau`` [s]: (px, py, pz, vx, vy, vz, ax, ay, az) [SI, world]."""
    kind = int(tp[TP_KIND])
    if kind == PATH_WAYPOINTS:
        n = int(tp[TP_NWP])
        if tau <= tp[TP_WP] or n == 1:
            b = TP_WP
            return tp[b + 1], tp[b + 2], tp[b + 3], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        for k in range(n - 1):
            b0 = TP_WP + 4 * k
            b1 = b0 + 4
            if tau < tp[b1]:
                T = tp[b1] - tp[b0]
                s, ds, dds = min_jerk((tau - tp[b0]) / T)
                dx = tp[b1 + 1] - tp[b0 + 1]
                dy = tp[b1 + 2] - tp[b0 + 2]
                dz = tp[b1 + 3] - tp[b0 + 3]
                return (
                    tp[b0 + 1] + s * dx,
                    tp[b0 + 2] + s * dy,
                    tp[b0 + 3] + s * dz,
                    ds * dx / T,
                    ds * dy / T,
                    ds * dz / T,
                    dds * dx / (T * T),
                    dds * dy / (T * T),
                    dds * dz / (T * T),
                )
        b = TP_WP + 4 * (n - 1)
        return tp[b + 1], tp[b + 2], tp[b + 3], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    s, ds, dds = ramped_phase(tau, tp[TP_DURATION], tp[TP_RAMP], tp[TP_OMEGA])
    cx, cy, a, z = tp[TP_CX], tp[TP_CY], tp[TP_A], tp[TP_Z]
    if kind == PATH_CIRCLE:
        th = s + tp[TP_PHASE0]
        c, sn = math.cos(th), math.sin(th)
        return (
            cx + a * c,
            cy + a * sn,
            z,
            -a * sn * ds,
            a * c * ds,
            0.0,
            -a * c * ds * ds - a * sn * dds,
            -a * sn * ds * ds + a * c * dds,
            0.0,
        )
    # figure-eight (Gerono): x = a sin s, y = b sin s cos s = (b/2) sin 2s
    b = tp[TP_B]
    sn, c = math.sin(s), math.cos(s)
    s2, c2 = math.sin(2 * s), math.cos(2 * s)
    return (
        cx + a * sn,
        cy + 0.5 * b * s2,
        z,
        a * c * ds,
        b * c2 * ds,
        0.0,
        -a * sn * ds * ds + a * c * dds,
        -2 * b * s2 * ds * ds + b * c2 * dds,
        0.0,
    )
