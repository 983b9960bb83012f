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
other vehicle, solved by Hildreth's dual coordinate ascent (the constraints are few: one per
other vehicle), and exactly by :func:`exact_projection` on the ticks where the ascent has
not converged in :data:`MAX_SWEEPS` sweeps. Held with equality, the condition is
h'' + k1 h' + k0 h = 0, stable for k0, k1 > 0: h stays >= 0 from a start with h >= 0 and h'
not too negative (approaching slower than the gains can stop), as long as the filtered
command is flown. The tilt and thrust limits come after the filter, and the supervisor's
separation rule stays the last line behind it (formflight.ground.safety).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .._jit import inline_kernel, kernel

if TYPE_CHECKING:
    import numpy as np

AVOID_OFF, AVOID_CBF = 0, 1
AVOIDANCE_NAMES = {"off": AVOID_OFF, "cbf": AVOID_CBF}
#: most vehicles a filter looks at (the station's limit on a formation is larger than a lab)
MAX_OTHERS = 16
#: the filter's scratch per vehicle: the dual variables (:data:`MAX_OTHERS`), then each
#: other's half-space ``a.u >= c`` as (a_x, a_y, a_z, c) (4 x :data:`MAX_OTHERS`)
SCRATCH = 5 * MAX_OTHERS
#: vehicles below this height [m] are on the floor (on their pads) and not avoided
AVOID_MIN_Z_M = 0.2
#: the position law's integrators hold while the filter changes its command by more than
#: this [m/s^2] (a detour's error is not the law's to integrate: it would wind up, then
#: overshoot); below it the filter is trimming noise and the integrators run
AVOID_HOLD_I_M_S2 = 0.2
#: Hildreth sweeps: the solver stops earlier once a whole sweep changes no dual variable by
#: more than :data:`TOLERANCE` [m/s^2] (then no constraint is violated by more than a few
#: times that). Not once a sweep finds every constraint held: a dual variable that still
#: falls lets the command slide back across a constraint the same sweep already passed.
MAX_SWEEPS = 200
TOLERANCE = 1e-10
#: a candidate of :func:`exact_projection` violating no constraint by more than this
#: [m/s^2] is feasible
FEASIBLE_TOLERANCE = 1e-9
#: pairs and triples of constraints whose normals' Gram determinant is below this are
#: dependent (their intersection is given by a smaller set)
DEPENDENT_GRAM = 1e-12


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


@kernel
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
            ``lcol``, :data:`SCRATCH` slots for vehicle i's dual variables and half-spaces.
        d: the distance to keep [m]; k0 [1/s^2], k1 [1/s]: the barrier's gains.

    Returns:
        (ux, uy, uz, the number of constraints active at the solution, or -1 when they
        cannot all hold: squeezed between others, no command keeps every pair; the command
        is then the sweeps' last iterate). Vehicles beyond the first :data:`MAX_OTHERS`
        others are not avoided (the scenario allows fewer).
    """
    n = rows.shape[0]
    m = 0  # the others' half-spaces, once per tick
    for j in range(n):
        if j == i or rows[j, fcol] < 0.0 or m >= MAX_OTHERS:
            continue
        h = lcol + MAX_OTHERS + 4 * m
        px, py, pz = (
            rows[i, pcol] - rows[j, pcol],
            rows[i, pcol + 1] - rows[j, pcol + 1],
            rows[i, pcol + 2] - rows[j, pcol + 2],
        )
        if px * px + py * py + pz * pz > 0.0:
            ax, ay, az, b = barrier(
                px,
                py,
                pz,
                rows[i, vcol] - rows[j, vcol],
                rows[i, vcol + 1] - rows[j, vcol + 1],
                rows[i, vcol + 2] - rows[j, vcol + 2],
                d,
                k0,
                k1,
            )
            rows[i, h] = ax
            rows[i, h + 1] = ay
            rows[i, h + 2] = az
            rows[i, h + 3] = 0.5 * b if rows[j, fcol] > 0.5 else b  # its share, or all of it
        else:  # two poses at one point: no direction to part (0.u >= 0 always holds)
            rows[i, h] = rows[i, h + 1] = rows[i, h + 2] = rows[i, h + 3] = 0.0
        m += 1
    for k in range(MAX_OTHERS):
        rows[i, lcol + k] = 0.0
    sx, sy, sz = ux, uy, uz
    for _ in range(MAX_SWEEPS):
        change = 0.0
        for k in range(m):
            h = lcol + MAX_OTHERS + 4 * k
            ax, ay, az = rows[i, h], rows[i, h + 1], rows[i, h + 2]
            lam = rows[i, lcol + k]
            new = max(0.0, lam + rows[i, h + 3] - (ax * sx + ay * sy + az * sz))  # |a| = 1
            rows[i, lcol + k] = new
            sx += (new - lam) * ax
            sy += (new - lam) * ay
            sz += (new - lam) * az
            change = max(change, abs(new - lam))
        if change <= TOLERANCE:
            active = 0
            for k in range(m):
                if rows[i, lcol + k] > 0.0:
                    active += 1
            return sx, sy, sz, active
    # infeasible (the dual grows without bound), or slow: decide exactly
    # (a view of the scratch and a float count: literal integer arguments would have numba
    # compile the solver once more for each literal it meets while typing this function)
    return exact_projection(rows[i, lcol : lcol + SCRATCH], float(m), ux, uy, uz, sx, sy, sz)


@kernel
def _half(scratch: np.ndarray, k: int) -> tuple[float, float, float, float]:
    """The k-th half-space (a_x, a_y, a_z, c) in a vehicle's scratch; none (zeros) for k < 0."""
    if k < 0:
        return 0.0, 0.0, 0.0, 0.0
    h = MAX_OTHERS + 4 * k
    return scratch[h], scratch[h + 1], scratch[h + 2], scratch[h + 3]


@kernel
def _project(
    ux: float,
    uy: float,
    uz: float,
    a1x: float,
    a1y: float,
    a1z: float,
    r1: float,
    a2x: float,
    a2y: float,
    a2z: float,
    r2: float,
    a3x: float,
    a3y: float,
    a3z: float,
    r3: float,
) -> tuple[bool, float, float, float, float, float, float]:
    """The projection of u onto the planes ``a_k.x = a_k.u + r_k`` of up to three unit normals
    (a zero normal with r = 0 for none): ``u + sum mu_k a_k`` with ``G mu = r``, G the Gram
    matrix [[1, g12, g13], [g12, 1, g23], [g13, g23, 1]] solved by Cramer's rule. Returns
    (whether it is a KKT candidate: independent normals and every mu >= 0, x, y, z, mu1, mu2,
    mu3)."""
    g12 = a1x * a2x + a1y * a2y + a1z * a2z
    g13 = a1x * a3x + a1y * a3y + a1z * a3z
    g23 = a2x * a3x + a2y * a3y + a2z * a3z
    det = 1.0 + 2.0 * g12 * g13 * g23 - g12 * g12 - g13 * g13 - g23 * g23
    if det <= DEPENDENT_GRAM:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    mu1 = (r1 * (1.0 - g23 * g23) - g12 * (r2 - g23 * r3) + g13 * (r2 * g23 - r3)) / det
    mu2 = ((r2 - g23 * r3) - g12 * (r1 - g13 * r3) + g13 * (r1 * g23 - r2 * g13)) / det
    mu3 = ((r3 - g23 * r2) - g12 * (g12 * r3 - g13 * r2) + r1 * (g12 * g23 - g13)) / det
    if mu1 < 0.0 or mu2 < 0.0 or mu3 < 0.0:  # not the optimum (KKT)
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    x = ux + mu1 * a1x + mu2 * a2x + mu3 * a3x
    y = uy + mu1 * a1y + mu2 * a2y + mu3 * a3y
    z = uz + mu1 * a1z + mu2 * a2z + mu3 * a3z
    return True, x, y, z, mu1, mu2, mu3


@kernel
def exact_projection(
    scratch: np.ndarray,
    others: float,
    ux: float,
    uy: float,
    uz: float,
    gx: float,
    gy: float,
    gz: float,
) -> tuple[float, float, float, int]:
    """The filter's quadratic programme solved exactly, for when Hildreth's sweeps have not
    converged (dependent constraints, as for vehicles flying in one plane, make its ascent
    slow) or the constraints cannot all hold.

    The solution is the projection of u onto the intersection of the planes of its active
    constraints, and some linearly independent subset of at most three of them gives the same
    point; so it is the closest of the projections of u onto every such subset (and u itself)
    that holds every constraint. Enumerating them costs O(m^4) for m half-spaces: at most
    some 10^4 multiply-adds for :data:`MAX_OTHERS`, and only on the ticks the sweeps leave
    undecided.

    Args:
        scratch: a vehicle's :data:`SCRATCH` slots as :func:`cbf_filter` wrote them (its
            dual variables are overwritten with the solution's), shape (SCRATCH,).
        others: the number m of half-spaces in it (a whole number).
        ux, uy, uz: the command to filter [m/s^2; world]; gx, gy, gz: the command returned
            when nothing holds every constraint (the sweeps' last iterate) [m/s^2].

    Returns:
        As :func:`cbf_filter`.
    """
    m = int(others)
    best = math.inf
    bx, by, bz, m1, m2, m3, l1, l2, l3 = gx, gy, gz, -1, -1, -1, 0.0, 0.0, 0.0
    # every set {k1 < k2 < k3} of at most three half-spaces, once, smallest sets first: a
    # negative index is "none" (a zero normal: the projection then reduces to the smaller
    # set's), allowed as k1 = -3, k2 = -2, k3 = -1 only
    for k1 in range(-3, m):
        if -3 < k1 < 0:
            continue
        a1x, a1y, a1z, c1 = _half(scratch, k1)
        r1 = c1 - (a1x * ux + a1y * uy + a1z * uz)
        for k2 in range(k1 + 1, m):
            if k2 == -1:
                continue
            a2x, a2y, a2z, c2 = _half(scratch, k2)
            r2 = c2 - (a2x * ux + a2y * uy + a2z * uz)
            for k3 in range(k2 + 1, m):
                a3x, a3y, a3z, c3 = _half(scratch, k3)
                r3 = c3 - (a3x * ux + a3y * uy + a3z * uz)
                ok, x, y, z, mu1, mu2, mu3 = _project(
                    ux, uy, uz, a1x, a1y, a1z, r1, a2x, a2y, a2z, r2, a3x, a3y, a3z, r3
                )
                if not ok:
                    continue
                dist = (x - ux) * (x - ux) + (y - uy) * (y - uy) + (z - uz) * (z - uz)
                if dist >= best:
                    continue
                for k in range(m):  # does it hold every half-space?
                    ax, ay, az, c = _half(scratch, k)
                    if c - (ax * x + ay * y + az * z) > FEASIBLE_TOLERANCE:
                        ok = False
                        break
                if ok:
                    best, bx, by, bz, m1, m2, m3, l1, l2, l3 = dist, x, y, z, k1, k2, k3, mu1, mu2, mu3
    if best == math.inf:  # the half-spaces do not meet: no command keeps every pair
        return gx, gy, gz, -1
    active = 0
    for k in range(m):
        lam = l1 if k == m1 else (l2 if k == m2 else (l3 if k == m3 else 0.0))
        scratch[k] = lam
        active += lam > 0.0
    return bx, by, bz, active
