"""Collision avoidance (beyond the paper): a control-barrier-function filter on each vehicle's
commanded acceleration that keeps every pair at least a distance ``D`` apart.

For vehicles i, j with relative position p = p_i - p_j and velocity v = v_i - v_j [m, m/s;
world], the barrier h = |p| - D (>= 0 when apart) has relative degree two in the
accelerations. With n = p / |p|, its exponential CBF condition (Nguyen and Sreenath, 2016;
the decentralised split of Wang, Ames and Egerstedt, 2017) is::

    h'' + k1 h' + k0 h >= 0,   h' = n.v,   h'' = (|v|^2 - (n.v)^2) / |p| + n.(u_i - u_j)

that is ``n.(u_i - u_j) >= b = -((|v|^2 - (n.v)^2) / |p| + k1 n.v + k0 (|p| - D))``: the pair
may close at an acceleration [m/s^2] that shrinks as they near D and as they close faster.
(The distance, not its square, as the barrier: the margin k0 (|p| - D) is then an
acceleration whatever the distance, so that at rest well apart the filter leaves the command
alone instead of trimming its noise.) Every follower filters its own command, so each takes
its share against another follower: ``n.u_i >= b / 2`` (and j's own filter
``-n.u_j >= b / 2``: the halves add up to the pair's condition). The leader does not filter:
it keeps its path, since every reference comes from it, and the followers give way to it in
full, ``n.u_i >= b``, as if it did not accelerate (its planned acceleration is small; a
leader the station does not fly is treated alike).

The filter is the quadratic programme ``min |u - u_nom|^2`` subject to one half-space per
other vehicle, solved exactly by Hildreth's dual coordinate ascent (the constraints are few:
one per other vehicle). Held with equality, the condition is h'' + k1 h' + k0 h = 0, stable
for k0, k1 > 0: h stays >= 0 from a start with h >= 0 and h' not too negative (approaching
slower than the gains can stop), as long as the filtered command is flown. The tilt and
thrust limits come after the filter, and the supervisor's separation rule stays the last
line behind it (formflight.ground.safety).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .._jit import inline_kernel

if TYPE_CHECKING:
    import numpy as np

AVOID_OFF, AVOID_CBF = 0, 1
AVOIDANCE_NAMES = {"off": AVOID_OFF, "cbf": AVOID_CBF}
#: most vehicles a filter looks at (the station's limit on a formation is larger than a lab)
MAX_OTHERS = 16
#: vehicles below this height [m] are on the floor (on their pads) and not avoided
AVOID_MIN_Z_M = 0.2
#: the position law's integrators hold while the filter changes its command by more than
#: this [m/s^2] (a detour's error is not the law's to integrate: it would wind up, then
#: overshoot); below it the filter is trimming noise and the integrators run
AVOID_HOLD_I_M_S2 = 0.2
#: Hildreth sweeps: the solver stops earlier once no constraint is violated by more than
#: :data:`TOLERANCE`
MAX_SWEEPS = 100
TOLERANCE = 1e-10
#: a constraint still violated by more than this [m/s^2] after the sweeps: infeasible
FEASIBLE_TOLERANCE = 1e-6


@inline_kernel
def barrier(
    px: float, py: float, pz: float, vx: float, vy: float, vz: float, d: float, k0: float, k1: float
) -> tuple[float, float, float, float]:
    """One pair's constraint ``n.(u_i - u_j) >= b`` for relative position p [m] and velocity v
    [m/s], distance ``d`` [m] and gains k0 [1/s^2], k1 [1/s]: (n_x, n_y, n_z, b)."""
    r = math.sqrt(px * px + py * py + pz * pz)
    nx, ny, nz = px / r, py / r, pz / r
    nv = nx * vx + ny * vy + nz * vz
    return nx, ny, nz, -((vx * vx + vy * vy + vz * vz - nv * nv) / r + k1 * nv + k0 * (r - d))


@inline_kernel
def cbf_filter(
    rows: np.ndarray,
    pcol: int,
    vcol: int,
    fcol: int,
    lcol: int,
    i: int,
    ux: float,
    uy: float,
    uz: float,
    d: float,
    k0: float,
    k1: float,
) -> tuple[float, float, float, int]:
    """Vehicle i's acceleration command (ux, uy, uz) [m/s^2; world], filtered.

    Args:
        rows: one row per vehicle (the controller state): its position (3 values from column
            ``pcol``, [m]) and velocity (3 from ``vcol``, [m/s]) as the station estimates
            them; in column ``fcol`` whether it is avoided at all (>= 0) and filters its own
            command (> 0.5): -1 for vehicles not to avoid (on the floor, landed); from column
            ``lcol``, :data:`MAX_OTHERS` slots of scratch for vehicle i's dual variables.
        d: the distance to keep [m]; k0 [1/s^2], k1 [1/s]: the barrier's gains.

    Returns:
        (ux, uy, uz, the number of constraints active at the solution, or -1 when they
        cannot all hold: squeezed between others, no command keeps every pair; the command
        is then the solver's last iterate, the closest it came). Vehicles beyond the first
        :data:`MAX_OTHERS` others are not avoided (the scenario allows fewer).
    """
    n = rows.shape[0]
    for k in range(MAX_OTHERS):
        rows[i, lcol + k] = 0.0
    sx, sy, sz = ux, uy, uz
    pix, piy, piz = rows[i, pcol], rows[i, pcol + 1], rows[i, pcol + 2]
    vix, viy, viz = rows[i, vcol], rows[i, vcol + 1], rows[i, vcol + 2]
    worst = 0.0
    for _ in range(MAX_SWEEPS):
        worst = 0.0
        k = 0
        for j in range(n):
            if j == i or rows[j, fcol] < 0.0 or k >= MAX_OTHERS:
                continue
            px, py, pz = pix - rows[j, pcol], piy - rows[j, pcol + 1], piz - rows[j, pcol + 2]
            if px * px + py * py + pz * pz > 0.0:  # (two poses at one point: no direction to part)
                ax, ay, az, b = barrier(
                    px,
                    py,
                    pz,
                    vix - rows[j, vcol],
                    viy - rows[j, vcol + 1],
                    viz - rows[j, vcol + 2],
                    d,
                    k0,
                    k1,
                )
                c = 0.5 * b if rows[j, fcol] > 0.5 else b  # its share, or all of it
                slack = c - (ax * sx + ay * sy + az * sz)
                lam = rows[i, lcol + k]
                new = max(0.0, lam + slack)  # |a| = 1
                rows[i, lcol + k] = new
                sx += (new - lam) * ax
                sy += (new - lam) * ay
                sz += (new - lam) * az
                worst = max(worst, slack)
            k += 1
        if worst <= TOLERANCE:
            break
    if worst > FEASIBLE_TOLERANCE:  # the half-spaces do not meet: no command keeps every pair
        return sx, sy, sz, -1
    active = 0
    for k in range(MAX_OTHERS):
        if rows[i, lcol + k] > 0.0:
            active += 1
    return sx, sy, sz, active
