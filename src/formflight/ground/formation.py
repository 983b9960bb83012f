"""Circular leader-follower geometry (eqs 14-15, corrected as eq 14') and N-follower specs.

Eq 14' (default, ``GEOMETRY_ATAN2``): follower ``F`` sits on the circle of radius
``rho = D_LF - r_L`` about the arena centre, at bearing ``theta_L - alpha_LF``::

    r_L = |p_L,xy|, theta_L = atan2(y_L, x_L), D_LF = D_LC + D_FC          (eq 15)
    p_F* = rho [cos(theta_L - alpha_LF), sin(theta_L - alpha_LF)]

The printed eq 14 (``GEOMETRY_PAPER``) computes ``x_F = A / sqrt(1 + B^2)``,
``y_F = x_F B`` with ``B = tan(-alpha + atan(y_L / x_L))``. It equals
``sign(cos(theta_L - alpha)) p_F*`` (for either sign of x_L: atan's pi ambiguity cancels):
it is mirrored through the centre for half of every orbit, is singular where cos = 0 and NaN for a leader at
the origin. It is kept for reproduction only.

Guards (eq 14'): rho is clipped to [rho_min, rho_max] (flag ``FLAG_RHO_CLIPPED``); when the
leader is within ``r_hold`` of the centre its bearing is undefined and the last bearing is
held (flag ``FLAG_BEARING_HELD``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .._jit import inline_kernel

GEOMETRY_ATAN2 = 0
GEOMETRY_PAPER = 1
GEOMETRY_NAMES = {"atan2": GEOMETRY_ATAN2, "paper": GEOMETRY_PAPER}

FLAG_RHO_CLIPPED = 1
FLAG_BEARING_HELD = 2
FLAG_PAPER_SINGULAR = 4

R_HOLD_M = 0.05


@dataclass(frozen=True)
class FollowerSpec:
    """One follower's place in the formation, relative to the leader.

    Attributes:
        name: mocap rigid-body name.
        angle_deg: alpha_LF [deg]: the follower's bearing lags the leader's by this angle
            (positive = behind, for a counter-clockwise leader).
        distance_m: D_FC [m], the follower's nominal distance from the centre.
        height_m: flight height [m]; ``None`` means the leader's height.
    """

    name: str
    angle_deg: float
    distance_m: float
    height_m: float | None = None

    @property
    def alpha_rad(self) -> float:
        """alpha_LF [rad]."""
        return math.radians(self.angle_deg)


@inline_kernel
def wrap_angle(a: float) -> float:
    """Wrap an angle [rad] to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


@inline_kernel
def follower_reference(
    xl: float,
    yl: float,
    alpha: float,
    d_lf: float,
    geometry: int,
    rho_min: float,
    rho_max: float,
    last_bearing: float,
) -> tuple[float, float, float, int]:
    """Follower reference position from the leader's position (eq 14' or printed eq 14).

    Args:
        xl, yl: leader position [m; world].
        alpha: alpha_LF [rad].
        d_lf: D_LF = D_LC + D_FC [m] (eq 15).
        geometry: GEOMETRY_ATAN2 (eq 14') or GEOMETRY_PAPER (eq 14 as printed).
        rho_min, rho_max: radius guard [m] (eq 14' only).
        last_bearing: bearing [rad] to hold when the leader is near the centre.

    Returns:
        (x_F, y_F, bearing [rad], flags): reference [m]; the bearing used; FLAG_* bits.
        For the printed form a NaN result is flagged FLAG_PAPER_SINGULAR.
    """
    r = math.sqrt(xl * xl + yl * yl)
    flags = 0
    if geometry == GEOMETRY_PAPER:
        a = d_lf - r
        if xl == 0.0 and yl == 0.0:
            return math.nan, math.nan, last_bearing, FLAG_PAPER_SINGULAR
        if xl == 0.0:
            ang = math.copysign(0.5 * math.pi, yl)
        else:
            ang = math.atan(yl / xl)
        b = math.tan(-alpha + ang)
        xf = a / math.sqrt(1.0 + b * b)
        yf = xf * b
        if not (math.isfinite(xf) and math.isfinite(yf)):
            return math.nan, math.nan, last_bearing, FLAG_PAPER_SINGULAR
        return xf, yf, math.atan2(yf, xf), flags
    if r < R_HOLD_M:
        bearing = last_bearing
        flags |= FLAG_BEARING_HELD
    else:
        bearing = math.atan2(yl, xl) - alpha
    rho = d_lf - r
    if rho < rho_min:
        rho = rho_min
        flags |= FLAG_RHO_CLIPPED
    elif rho > rho_max:
        rho = rho_max
        flags |= FLAG_RHO_CLIPPED
    return rho * math.cos(bearing), rho * math.sin(bearing), wrap_angle(bearing), flags


@inline_kernel
def follower_reference_derivatives(
    px: float, py: float, vx: float, vy: float, ax: float, ay: float, alpha: float, d_lf: float, geometry: int
) -> tuple[float, float, float, float]:
    """Velocity and acceleration of the eq-14' reference for a leader moving with
    (p, v, a) [m, m/s, m/s^2; world xy], e.g. its plan.

    With r_L, theta_L as in eq 14', rho = D_LF - r_L and beta = theta_L - alpha::

        p*' = rho' u + rho beta' u_perp
        p*'' = (rho'' - rho beta'^2) u + (2 rho' beta' + rho beta'') u_perp

    For a leader on a circle about the centre this is ``-rho w^2`` along the follower's
    radius (the centripetal feed-forward the paper lacks). The printed eq 14 is
    sign(cos beta) p*, so its derivatives carry the same sign (away from the jumps).
    Returns (vx, vy, ax, ay); zeros near the centre.
    """
    r = math.sqrt(px * px + py * py)
    if r < R_HOLD_M:
        return 0.0, 0.0, 0.0, 0.0
    rd = (px * vx + py * vy) / r
    rdd = (vx * vx + vy * vy + px * ax + py * ay) / r - rd * rd / r
    thd = (px * vy - py * vx) / (r * r)
    thdd = (px * ay - py * ax) / (r * r) - 2.0 * rd * thd / r
    rho = d_lf - r
    beta = math.atan2(py, px) - alpha
    c, s = math.cos(beta), math.sin(beta)
    rhod, rhodd = -rd, -rdd
    vr = rhod
    vt = rho * thd
    ar = rhodd - rho * thd * thd
    at = 2.0 * rhod * thd + rho * thdd
    out_vx, out_vy = vr * c - vt * s, vr * s + vt * c
    out_ax, out_ay = ar * c - at * s, ar * s + at * c
    if geometry == GEOMETRY_PAPER:
        sg = 1.0 if c >= 0.0 else -1.0
        return sg * out_vx, sg * out_vy, sg * out_ax, sg * out_ay
    return out_vx, out_vy, out_ax, out_ay


def formation_errors(
    p_leader: np.ndarray, p_follower: np.ndarray, alpha: float, d_lf: float
) -> tuple[np.ndarray, np.ndarray]:
    """Formation-space errors for reporting (docs/control.md), vectorised over time.

    Args:
        p_leader, p_follower: positions (T, 2 or 3) [m; world].
        alpha: alpha_LF [rad]; d_lf: D_LF [m].

    Returns:
        (e_D [m], e_alpha [rad]), each shape (T,): e_D = D_LF - (r_L + r_F),
        e_alpha = wrap(alpha - (theta_L - theta_F)).
    """
    rl = np.hypot(p_leader[:, 0], p_leader[:, 1])
    rf = np.hypot(p_follower[:, 0], p_follower[:, 1])
    tl = np.arctan2(p_leader[:, 1], p_leader[:, 0])
    tf = np.arctan2(p_follower[:, 1], p_follower[:, 0])
    e_d = d_lf - (rl + rf)
    e_a = np.angle(np.exp(1j * (alpha - (tl - tf))))
    return e_d, e_a


def reference_path(
    leader_xy: np.ndarray,
    spec: FollowerSpec,
    leader_radius: float,
    geometry: str = "atan2",
    rho_min: float = 0.2,
    rho_max: float = 10.0,
) -> np.ndarray:
    """Eq-14' (or printed eq-14) reference for a whole leader path, shape (T, 2) [m].

    Vectorised form of :func:`follower_reference` (same guards: rho clipped, bearing held
    while the leader is within ``R_HOLD_M`` of the centre; the printed form gives NaN where
    it is undefined).
    """
    xy = np.asarray(leader_xy, dtype=float)[:, :2]
    d_lf = leader_radius + spec.distance_m
    r = np.hypot(xy[:, 0], xy[:, 1])
    if geometry == "paper":
        with np.errstate(divide="ignore", invalid="ignore"):
            ang = np.where(
                xy[:, 0] == 0.0, np.copysign(0.5 * np.pi, xy[:, 1]), np.arctan(xy[:, 1] / xy[:, 0])
            )
            b = np.tan(-spec.alpha_rad + ang)
            xf = (d_lf - r) / np.sqrt(1.0 + b * b)
            out = np.column_stack([xf, xf * b])
        out[r == 0.0] = np.nan
        return out
    bearing = np.arctan2(xy[:, 1], xy[:, 0]) - spec.alpha_rad
    near = r < R_HOLD_M
    if near.any():  # hold the last bearing seen outside the hold radius (0 before any)
        idx = np.where(~near, np.arange(len(r)), -1)
        idx = np.maximum.accumulate(idx)
        held = np.where(idx >= 0, bearing[np.maximum(idx, 0)], 0.0)
        bearing = np.where(near, held, bearing)
    rho = np.clip(d_lf - r, rho_min, rho_max)
    return np.column_stack([rho * np.cos(bearing), rho * np.sin(bearing)])


def check_separation(
    leader_path_xy: np.ndarray,
    leader_radius: float,
    followers: Sequence[FollowerSpec],
    min_separation_m: float,
    rho_min: float = 0.2,
) -> tuple[float, str]:
    """Closest approach of the formation's references along a leader path.

    Args:
        leader_path_xy: sampled leader positions (T, 2) [m].
        leader_radius: D_LC [m].
        followers: the specs.
        min_separation_m: required minimum [m].

    Returns:
        (closest distance [m], "a-b" naming the pair).

    Raises:
        ValueError: when any two references (leader included) come closer than
            ``min_separation_m``, naming the pair and the distance.
    """
    pts = [np.asarray(leader_path_xy, dtype=float)[:, :2]]
    names = ["leader"]
    for f in followers:
        pts.append(reference_path(pts[0], f, leader_radius, rho_min=rho_min))
        names.append(f.name)
    best, pair = math.inf, ""
    for a in range(len(pts)):
        for b in range(a + 1, len(pts)):
            d = float(np.min(np.hypot(*(pts[a] - pts[b]).T)))
            if d < best:
                best, pair = d, f"{names[a]}-{names[b]}"
    if best < min_separation_m:
        raise ValueError(
            f"references of {pair} come {best:.3f} m apart, closer than min_separation_m = "
            f"{min_separation_m} m"
        )
    return best, pair
