"""Leader-follower geometry: the paper's circular one (eqs 14-15, corrected as eq 14'), offsets
from the leader (beyond the paper), named N-vehicle shapes and scheduled shape changes.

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

Offset geometries (beyond the paper): follower ``F`` sits at an offset ``d_F(t)`` from the
leader, in the leader's heading frame (``GEOMETRY_HEADING``: x forward along the leader's
course, y to its left) or in the world frame (``GEOMETRY_WORLD``)::

    p_F* = p_L + R(psi_L) d_F(t),   psi_L = atan2(v_L,y, v_L,x)   (world: psi_L = 0)

The heading is the leader's course (its velocity's direction, from the station's velocity
estimate), not its yaw: formflight holds every vehicle's yaw constant, so a yaw frame would
be the world frame. Below :data:`V_HOLD_M_S` the course is undefined and the last heading is
held (flag ``FLAG_HEADING_HELD``), starting from the course the leader's plan begins with.
``d_F(t)`` is a schedule of shapes (:data:`SH` entries): each change blends every offset from
the previous shape to the next by a minimum-jerk profile over its transition time, so the
references move without a step in position, velocity or acceleration.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .._jit import inline_kernel, kernel
from ..layout import layout
from .trajectory import min_jerk

GEOMETRY_ATAN2 = 0
GEOMETRY_PAPER = 1
GEOMETRY_HEADING = 2
GEOMETRY_WORLD = 3
GEOMETRY_NAMES = {
    "atan2": GEOMETRY_ATAN2,
    "paper": GEOMETRY_PAPER,
    "heading": GEOMETRY_HEADING,
    "world": GEOMETRY_WORLD,
}
#: the geometries that place followers by an offset from the leader (the rest: eq 14)
OFFSET_GEOMETRIES = ("heading", "world")

FLAG_RHO_CLIPPED = 1
FLAG_BEARING_HELD = 2
FLAG_PAPER_SINGULAR = 4
FLAG_HEADING_HELD = 8

R_HOLD_M = 0.05
#: below this leader speed [m/s] its course is not trusted and the last heading is held
V_HOLD_M_S = 0.1

#: one entry of a follower's shape schedule: from time T [s, simulation clock] the offset
#: blends to OFF [m; formation frame] over DUR [s] (entry 0: the initial offset, DUR 0)
SH = layout("SHLayout", "shape-schedule entry", [("T", 1), ("DUR", 1), ("OFF", 2)])
#: most entries of a schedule: the initial shape and up to seven changes
MAX_SHAPES = 8

#: named N-vehicle shapes (:func:`shape_offsets`)
SHAPE_NAMES = ("line", "column", "wedge", "polygon")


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


@kernel
def shape_offset(
    rows: np.ndarray, i: int, base: int, n: int, t: float
) -> tuple[float, float, float, float, float, float]:
    """Follower ``i``'s offset from the leader at time t [s] from its shape schedule: ``n``
    :data:`SH` entries from ``base`` in row ``i`` of ``rows`` (the controller parameters).

    Entry 0 is the initial offset; from each later entry's T the offset blends by min-jerk
    to the entry's OFF over its DUR (entries do not overlap: checked on load).

    Returns:
        (dx, dy [m], dx', dy' [m/s], dx'', dy'' [m/s^2]) in the formation frame.
    """
    dx, dy = rows[i, base + SH.OFF], rows[i, base + SH.OFF + 1]
    vx, vy, ax, ay = 0.0, 0.0, 0.0, 0.0
    k = 1
    # no ``break`` (see formflight.interfaces.link.simulated.receive)
    while k < n and not t < rows[i, base + SH.SIZE * k + SH.T]:
        e = base + SH.SIZE * k
        t0 = rows[i, e + SH.T]
        k += 1
        dur = rows[i, e + SH.DUR]
        s, ds, dds = min_jerk((t - t0) / dur)
        ex, ey = rows[i, e + SH.OFF] - dx, rows[i, e + SH.OFF + 1] - dy
        dx, dy = dx + s * ex, dy + s * ey
        vx, vy = ds * ex / dur, ds * ey / dur
        ax, ay = dds * ex / (dur * dur), dds * ey / (dur * dur)
    return dx, dy, vx, vy, ax, ay


@kernel
def offset_reference(
    xl: float,
    yl: float,
    vxl: float,
    vyl: float,
    dx: float,
    dy: float,
    geometry: int,
    last_heading: float,
) -> tuple[float, float, float, int]:
    """Follower reference at an offset from the leader (``GEOMETRY_HEADING`` or ``_WORLD``).

    Args:
        xl, yl: leader position [m; world]; vxl, vyl: its estimated velocity [m/s].
        dx, dy: the offset [m; formation frame] (:func:`shape_offset`).
        geometry: GEOMETRY_HEADING (x along the leader's course) or GEOMETRY_WORLD.
        last_heading: heading [rad] to hold while the leader is slower than V_HOLD_M_S.

    Returns:
        (x_F, y_F [m], heading used [rad], FLAG_* bits).
    """
    heading = 0.0
    flags = 0
    if geometry == GEOMETRY_HEADING:
        if vxl * vxl + vyl * vyl < V_HOLD_M_S * V_HOLD_M_S:
            heading = last_heading
            flags = FLAG_HEADING_HELD
        else:
            heading = math.atan2(vyl, vxl)
    c, sn = math.cos(heading), math.sin(heading)
    return xl + c * dx - sn * dy, yl + sn * dx + c * dy, heading, flags


@kernel
def offset_reference_derivatives(
    vx: float,
    vy: float,
    ax: float,
    ay: float,
    dx: float,
    dy: float,
    ddx: float,
    ddy: float,
    adx: float,
    ady: float,
    geometry: int,
    heading: float,
) -> tuple[float, float, float, float]:
    """Velocity and acceleration of the offset reference for a leader moving with (v, a)
    [m/s, m/s^2; world xy] (e.g. its plan) and an offset d with rates d', d'' (formation
    frame, :func:`shape_offset`). With R = R(psi), J the quarter turn and
    psi' = (v_x a_y - v_y a_x) / |v|^2::

        p*'  = v_L + R d' + psi' J R d
        p*'' = a_L + R d'' + 2 psi' J R d' - psi'^2 R d      (+ psi'' J R d, not included)

    psi'' needs the leader's jerk, which the plan does not give: it is zero on a circle or a
    straight leg at constant speed, and small on a smooth path. In the world frame psi = 0.
    ``heading`` [rad] is the one the reference used (held when the leader is slow: psi' = 0).
    Returns (vx, vy, ax, ay).
    """
    c, sn = math.cos(heading), math.sin(heading)
    rdx, rdy = c * dx - sn * dy, sn * dx + c * dy
    rvx, rvy = c * ddx - sn * ddy, sn * ddx + c * ddy
    rax, ray = c * adx - sn * ady, sn * adx + c * ady
    w = 0.0
    v2 = vx * vx + vy * vy
    if geometry == GEOMETRY_HEADING and v2 >= V_HOLD_M_S * V_HOLD_M_S:
        w = (vx * ay - vy * ax) / v2
    out_vx = vx + rvx - w * rdy
    out_vy = vy + rvy + w * rdx
    out_ax = ax + rax - 2.0 * w * rvy - w * w * rdx
    out_ay = ay + ray + 2.0 * w * rvx - w * w * rdy
    return out_vx, out_vy, out_ax, out_ay


def shape_offsets(shape: str, n: int, spacing_m: float) -> np.ndarray:
    """Offsets (n, 2) [m; formation frame: x forward, y left] of ``n`` followers in a named
    shape around the leader, neighbours ``spacing_m`` apart:

    - ``line`` (line abreast): alternately left and right of the leader, y = +s, -s, +2s, ...
    - ``column``: one behind the other, x = -s, -2s, ...
    - ``wedge`` (V, leader at the apex): alternately on the left and right arm, 45 deg behind
      the leader's beam, rank r at r s along the arm.
    - ``polygon``: the vertices of a regular n-gon centred on the leader, side ``s`` (the
      circumradius s / (2 sin(pi/n))), symmetric about the leader's x axis, in order front to
      back and left before right; one follower: s behind.
    """
    if shape not in SHAPE_NAMES:
        raise ValueError(f"unknown shape {shape!r}; shapes: {', '.join(SHAPE_NAMES)}")
    k = np.arange(n)
    rank = k // 2 + 1
    side = np.where(k % 2 == 0, 1.0, -1.0)
    if shape == "line":
        return np.column_stack([np.zeros(n), side * rank * spacing_m])
    if shape == "column":
        return np.column_stack([-(k + 1.0) * spacing_m, np.zeros(n)])
    if shape == "wedge":
        c = math.sqrt(0.5)
        return np.column_stack([-rank * spacing_m * c, side * rank * spacing_m * c])
    if n == 1:
        return np.array([[-spacing_m, 0.0]])
    radius = spacing_m / (2.0 * math.sin(math.pi / n))
    ang = math.pi + math.pi * (n % 2 == 0) / n + 2.0 * math.pi * k / n  # symmetric about the x axis
    pts = np.column_stack([radius * np.cos(ang), radius * np.sin(ang)])
    # front to back, left before right at each rank: the order of the other shapes, so that
    # a change between shapes moves each follower to the nearby place, not across the leader
    order = np.lexsort((-np.round(pts[:, 1], 9), -np.round(pts[:, 0], 9)))
    return pts[order]


def offsets_at(table: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Vectorised :func:`shape_offset` (positions only): a follower's offsets (T, 2) [m] at
    times ``tau`` (T,) [s] from its schedule ``table`` (K, 4) of (start [s], transition [s],
    dx, dy [m]) rows, in the same clock as ``tau``."""
    tau = np.asarray(tau, dtype=float)
    out = np.tile(table[0, 2:4], (len(tau), 1))
    for t0, dur, dx, dy in table[1:]:
        u = np.clip((tau - t0) / dur, 0.0, 1.0)
        s = u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
        prev = out.copy()
        on = tau >= t0
        out[on] = prev[on] + s[on, None] * (np.array([dx, dy]) - prev[on])
    return out


def course_heading(vxy: np.ndarray, heading0: float) -> np.ndarray:
    """Vectorised heading of the ``heading`` geometry: atan2 of the velocity (T, 2) [m/s],
    the last heading held while slower than :data:`V_HOLD_M_S` (``heading0`` [rad] before)."""
    v = np.asarray(vxy, dtype=float)
    h = np.arctan2(v[:, 1], v[:, 0])
    slow = np.hypot(v[:, 0], v[:, 1]) < V_HOLD_M_S
    if slow.any():
        idx = np.maximum.accumulate(np.where(~slow, np.arange(len(h)), -1))
        h = np.where(slow, np.where(idx >= 0, h[np.maximum(idx, 0)], heading0), h)
    return h


@dataclass(frozen=True)
class FormationPlan:
    """A scenario's formation, Python side (checks on load, pads, pre-flight, metrics).

    Attributes:
        geometry: a key of :data:`GEOMETRY_NAMES`.
        d_lc: D_LC [m] (eq 15; eq-14 geometries).
        rho_min, rho_max: eq 14' guard radii [m].
        followers: the eq-14 specs (angle and distance are unused by offset geometries).
        shapes: per follower, its schedule (K, 4) of (start [s, formation-phase time],
            transition [s], dx, dy [m; formation frame]); empty for eq-14 geometries.
        heading0: heading [rad] held until the leader first moves (``heading``).
    """

    geometry: str
    d_lc: float
    rho_min: float
    rho_max: float
    followers: tuple[FollowerSpec, ...]
    shapes: tuple[np.ndarray, ...] = field(default=())
    heading0: float = 0.0

    @property
    def offset(self) -> bool:
        """Whether followers sit at offsets from the leader (not on eq 14)."""
        return self.geometry in OFFSET_GEOMETRIES

    def references(self, leader_xy: np.ndarray, leader_vxy: np.ndarray, tau: np.ndarray) -> list[np.ndarray]:
        """Every follower's reference (T, 2) [m] for a leader at ``leader_xy`` (T, 2) [m]
        moving at ``leader_vxy`` (T, 2) [m/s] at formation-phase times ``tau`` (T,) [s].
        Eq-14 geometries use eq 14' (the printed eq 14 jumps by design)."""
        xy = np.asarray(leader_xy, dtype=float)[:, :2]
        if not self.offset:
            return [
                reference_path(xy, f, self.d_lc, "atan2", self.rho_min, self.rho_max) for f in self.followers
            ]
        if self.geometry == "heading":
            h = course_heading(np.asarray(leader_vxy, dtype=float)[:, :2], self.heading0)
        else:
            h = np.zeros(len(xy))
        c, s = np.cos(h), np.sin(h)
        out = []
        for table in self.shapes:
            d = offsets_at(table, tau)
            out.append(
                np.column_stack([xy[:, 0] + c * d[:, 0] - s * d[:, 1], xy[:, 1] + s * d[:, 0] + c * d[:, 1]])
            )
        return out

    def to_meta(self) -> dict:
        """The plan as JSON-ready metadata (a run's log keeps it for its metrics)."""
        return {
            "geometry": self.geometry,
            "d_lc": self.d_lc,
            "rho_min": self.rho_min,
            "rho_max": self.rho_max,
            "followers": [
                {"name": f.name, "angle_deg": f.angle_deg, "distance_m": f.distance_m} for f in self.followers
            ],
            "shapes": [t.tolist() for t in self.shapes],
            "heading0_rad": self.heading0,
        }

    @classmethod
    def from_meta(cls, meta: dict) -> FormationPlan:
        """The plan of a run from its metadata (:func:`formflight.worlds.packing.run_meta`)."""
        return cls(
            geometry=meta["geometry"],
            d_lc=meta["d_lc"],
            rho_min=meta["rho_min"],
            rho_max=meta["rho_max"],
            followers=tuple(
                FollowerSpec(f["name"], f["angle_deg"], f["distance_m"]) for f in meta["followers"]
            ),
            shapes=tuple(np.asarray(t, dtype=float).reshape(-1, 4) for t in meta.get("shapes", [])),
            heading0=float(meta.get("heading0_rad", 0.0)),
        )


def closest_pair(
    paths: Sequence[np.ndarray], names: Sequence[str], tau: np.ndarray
) -> tuple[float, str, float]:
    """Closest approach of any two of ``paths`` (each (T, 2) [m], sampled at ``tau`` (T,)
    [s]): (distance [m], "a-b" naming the pair, the time [s])."""
    best, pair, when = math.inf, "", math.nan
    for a in range(len(paths)):
        for b in range(a + 1, len(paths)):
            d = np.hypot(*(paths[a] - paths[b]).T)
            k = int(np.argmin(d))
            if d[k] < best:
                best, pair, when = float(d[k]), f"{names[a]}-{names[b]}", float(tau[k])
    return best, pair, when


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
