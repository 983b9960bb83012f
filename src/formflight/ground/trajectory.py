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

from .._jit import inline_kernel, kernel
from ..layout import concat, layout

PATH_CIRCLE = 0
PATH_FIGURE8 = 1
PATH_WAYPOINTS = 2
PATH_NAMES = {"circle": PATH_CIRCLE, "figure8": PATH_FIGURE8, "waypoints": PATH_WAYPOINTS}

#: the header every leader path starts with: kind (PATH_*), duration [s], speed ramp [s]
PATH_HEADER = [("KIND", 1), ("DURATION", 1), ("RAMP", 1)]
#: circle and figure-eight: centre [m], radius or half-width a [m], omega [rad/s], height [m],
#: half-height b [m], starting angle [rad]
# fmt: off
TP = layout(
    "TPLayout",
    "periodic path",
    concat(PATH_HEADER, [("CX", 1), ("CY", 1), ("A", 1), ("OMEGA", 1), ("Z", 1), ("B", 1), ("PHASE0", 1)]),
)
# fmt: on
#: one waypoint: the time it is reached [s, from formation start] and its position [m; world]
WPT = layout("WPTLayout", "waypoint", [("T", 1), ("P", 3)])
#: waypoints: their count, then one WPT per waypoint from ``WP`` on (the first is declared,
#: the others follow it at a stride of WPT.SIZE)
TW = layout("TWLayout", "waypoint path", concat(PATH_HEADER, [("NWP", 1), ("WP", WPT)]))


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
    return TP.new(
        KIND=PATH_CIRCLE,
        DURATION=duration,
        RAMP=ramp,
        CX=center[0],
        CY=center[1],
        A=radius,
        OMEGA=omega,
        Z=height,
        PHASE0=phase0,
    )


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
    return TP.new(
        KIND=PATH_FIGURE8,
        DURATION=duration,
        RAMP=ramp,
        CX=center[0],
        CY=center[1],
        A=half_width,
        OMEGA=omega,
        Z=height,
        B=half_height,
    )


def pack_waypoints(
    times: Sequence[float] | np.ndarray, points: Sequence[Sequence[float]] | np.ndarray, duration: float
) -> np.ndarray:
    """Waypoints ``points`` (M, 3) [m] reached at ``times`` (M,) [s, from formation start,
    increasing, first 0]; minimum-jerk between consecutive ones, at rest at each."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    ts = np.asarray(times, dtype=float).reshape(-1)
    tp = np.zeros(TW.WP + WPT.SIZE * len(ts))
    TW.pack(tp[: TW.SIZE], KIND=PATH_WAYPOINTS, DURATION=duration, NWP=len(ts))
    for k in range(len(ts)):
        b = TW.WP + WPT.SIZE * k
        WPT.pack(tp[b : b + WPT.SIZE], T=ts[k], P=pts[k])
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
    kind = int(tp[TP.KIND])
    if kind == PATH_WAYPOINTS:
        n = int(tp[TW.NWP])
        if tau <= tp[TW.WP + WPT.T] or n == 1:
            b = TW.WP
            return tp[b + WPT.P], tp[b + WPT.P + 1], tp[b + WPT.P + 2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        for k in range(n - 1):
            b0 = TW.WP + WPT.SIZE * k
            b1 = b0 + WPT.SIZE
            if tau < tp[b1 + WPT.T]:
                T = tp[b1 + WPT.T] - tp[b0 + WPT.T]
                s, ds, dds = min_jerk((tau - tp[b0 + WPT.T]) / T)
                dx = tp[b1 + WPT.P] - tp[b0 + WPT.P]
                dy = tp[b1 + WPT.P + 1] - tp[b0 + WPT.P + 1]
                dz = tp[b1 + WPT.P + 2] - tp[b0 + WPT.P + 2]
                return (
                    tp[b0 + WPT.P] + s * dx,
                    tp[b0 + WPT.P + 1] + s * dy,
                    tp[b0 + WPT.P + 2] + s * dz,
                    ds * dx / T,
                    ds * dy / T,
                    ds * dz / T,
                    dds * dx / (T * T),
                    dds * dy / (T * T),
                    dds * dz / (T * T),
                )
        b = TW.WP + WPT.SIZE * (n - 1)
        return tp[b + WPT.P], tp[b + WPT.P + 1], tp[b + WPT.P + 2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    s, ds, dds = ramped_phase(tau, tp[TP.DURATION], tp[TP.RAMP], tp[TP.OMEGA])
    cx, cy, a, z = tp[TP.CX], tp[TP.CY], tp[TP.A], tp[TP.Z]
    if kind == PATH_CIRCLE:
        th = s + tp[TP.PHASE0]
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
    b = tp[TP.B]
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


@kernel
def plan_many(tp: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """:func:`plan` at each time of ``tau`` (n,) [s] -> (n, 9) [SI, world], one row per time:
    the same numbers as calling it n times from Python, without n calls into compiled code
    (a scenario's checks and planned references sample the path thousands of times)."""
    out = np.empty((tau.shape[0], 9))
    for k in range(tau.shape[0]):
        px, py, pz, vx, vy, vz, ax, ay, az = plan(tp, tau[k])
        out[k, 0], out[k, 1], out[k, 2] = px, py, pz
        out[k, 3], out[k, 4], out[k, 5] = vx, vy, vz
        out[k, 6], out[k, 7], out[k, 8] = ax, ay, az
    return out
