"""The ground station's per-tick work, shared by the simulator and the real ground station:
mocap samples in -> estimation -> formation reference -> flight phase -> control -> command.

Flight sequence (all vehicles on one schedule, as in a real lab session): PREFLIGHT (on the
pad, disarmed) -> ARMED (idle) -> TAKEOFF (climb, min-jerk) -> JOIN (blend from the pad
column to the formation reference) -> FORMATION (leader on its path; followers on eq 14' or
at their offsets from it, formflight.ground.formation)
-> LAND (hold xy, descend) -> LANDED (disarmed once on the floor).

Controller state is one float64 row per vehicle (the layout :data:`CS`); parameters are the
rows of :data:`formflight.ground.control.CP`; the schedule is one :data:`MP` row.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .._jit import inline_kernel, kernel, stage_kernel
from ..command import CMD
from ..events import EV_FORMATION_FLAG, EV_PHASE, log_event
from ..layout import layout
from ..log import LOG
from ..vehicle.dynamics import quat_to_euler
from .avoidance import AVOID_CBF, AVOID_HOLD_I_M_S2, AVOID_MIN_Z_M, SCRATCH, cbf_filter
from .control import (
    CP,
    FF_DIFFERENCED,
    FF_ESTIMATED,
    FF_NONE,
    FF_PLAN,
    PL,
    ROLE_LEADER,
    TARGET_BOTH,
    acceleration_to_attitude,
    position_control,
    reset_position_memory,
)
from .estimation import CH, FILTER_NONE, KF, channel_push, kf_push, kf_state
from .formation import (
    GEOMETRY_HEADING,
    follower_reference,
    follower_reference_derivatives,
    offset_reference,
    offset_reference_derivatives,
    shape_offset,
)
from .trajectory import min_jerk, plan

#: the ground station's state of one vehicle: row of an (N, CS.SIZE) float64 array
# fmt: off
CS = layout(
    "CSLayout",
    "controller state",
    [
        ("OWN", CH),  # own-velocity estimator channel (CH)
        ("REF", CH),  # formation-reference channel, followers (CH)
        ("PL", PL),  # position-loop memory (PL)
        ("BEARING", 1),
        ("FFLAGS", 1),  # OR of formation guard flags seen
        ("ADIFF", 3),  # differenced reference acceleration [m/s^2]
        ("MNEXT", 1),  # next mocap sample index to consume
        ("MTIME", 1),  # time of the last valid own sample [s]
        ("PHASE", 1),
        ("START", 3),  # where the current blend starts [m]
        ("R", 3), ("RV", 3), ("RA", 3),  # reference in use, its velocity and acceleration
        ("ACC", 3),  # commanded acceleration after limits [m/s^2]
        ("CMD", CMD),  # the attitude command: quaternion, thrust [N], armed (formflight.command)
        ("SIGMA", 2),  # sliding variable x, y
        ("QMEAS", 4),  # last measured quaternion
        ("NSAMP", 1),  # valid own samples consumed
        ("FORCE", 1),  # phase forced by the safety supervisor (-1: follow the schedule)
        ("PHASE_T0", 1),  # time the current phase began [s]
        ("SAFETY", 1),  # bits of the safety rules that held at the last tick (formflight.ground.safety)
        ("SAFETY_NOW", 1),  # the safety tick's scratch: this tick's bits
        ("SAFETY_JUDGED", 1),  # ... and whether the pose is judged (fresh, not landed)
        ("AVOIDING", 1),  # -1: not avoided (on the floor); 0: avoided; 1: avoided and filtering
        ("CBF", SCRATCH),  # the avoidance filter's scratch (formflight.ground.avoidance)
        ("CBF_DU", 1),  # how much the avoidance filter changed the last command [m/s^2]
        ("LKF", KF),  # the leader's row: the Kalman filter of its motion (FF_ESTIMATED)
        ("LAW", 8),  # a user's formation law's own memory (formflight.ground.law)
    ],
)
# fmt: on

#: the flight schedule (MP.SIZE,) float64 [s unless stated]
# fmt: off
MP = layout(
    "MPLayout",
    "schedule",
    [
        ("T_ARM", 1), ("T_TAKEOFF", 1), ("TO_DUR", 1), ("T_JOIN", 1), ("JOIN_DUR", 1),
        ("T_FORM", 1), ("FORM_DUR", 1), ("T_LAND", 1), ("LAND_DUR", 1),
        ("LAND_DEPTH", 1),  # how far below the floor the landing reference ends [m]
        ("IDLE_FRAC", 1),  # armed idle thrust, fraction of m g
        ("LAND_SPEED", 1),  # descent speed of the landing's first part [m/s] (mission.land_speed_m_s)
    ],
)
# fmt: on

PH_PREFLIGHT, PH_ARMED, PH_TAKEOFF, PH_JOIN, PH_FORMATION, PH_LAND, PH_LANDED, PH_HOLD = (
    0,
    1,
    2,
    3,
    4,
    5,
    6,
    7,
)
PHASE_NAMES = ("preflight", "armed", "takeoff", "join", "formation", "land", "landed", "hold")

LANDED_Z_M = 0.03
#: the landing's final part: from this height [m] the reference descends at a constant
#: :data:`LAND_FINAL_SPEED_M_S` to the landing depth, so the vehicle touches down slowly
#: (the autopilots' own landings do the same: PX4 MPC_LAND_SPEED, ArduPilot LAND_SPEED)
LAND_FINAL_Z_M = 0.3
LAND_FINAL_SPEED_M_S = 0.15


@inline_kernel
def controller_log_row(cs: np.ndarray, i: int, t: float, row: np.ndarray) -> None:
    """The fields of vehicle i's log row (``log.LOG_FIELDS``) that come from the ground
    station's state at time t [s]: phase, measured position, estimated velocity, the
    reference and its derivatives, the feed-forward and commanded accelerations, the
    commanded attitude and thrust, the mocap age and the sliding variables. Both worlds'
    rows start from it: the simulator adds its truth (``loop._write_log``), the ground
    station the measured attitude and the autopilot's armed state (``GroundStation._log``)."""
    row[LOG.PHASE] = cs[i, CS.PHASE]
    for a in range(3):
        row[LOG.XMEAS + a] = cs[i, CS.OWN + CH.P + a]
        row[LOG.VEST + a] = cs[i, CS.OWN + CH.OUT1 + a]
        row[LOG.XREF + a] = cs[i, CS.R + a]
        row[LOG.VREF + a] = cs[i, CS.RV + a]
        row[LOG.AFF + a] = cs[i, CS.RA + a]
        row[LOG.ACMD + a] = cs[i, CS.ACC + a]
    cphi, cth, _ = quat_to_euler(
        cs[i, CS.CMD + CMD.Q], cs[i, CS.CMD + CMD.Q + 1], cs[i, CS.CMD + CMD.Q + 2], cs[i, CS.CMD + CMD.Q + 3]
    )
    row[LOG.ATTCMD] = cphi
    row[LOG.ATTCMD + 1] = cth
    row[LOG.THRUST] = cs[i, CS.CMD + CMD.THRUST]
    row[LOG.MOCAP_AGE] = t - cs[i, CS.MTIME]
    row[LOG.SIGMA] = cs[i, CS.SIGMA]
    row[LOG.SIGMA + 1] = cs[i, CS.SIGMA + 1]


@kernel
def init_controller(cs: np.ndarray, cp: np.ndarray, mp: np.ndarray) -> None:
    """Initial controller state: on the pads, preflight, bearings from the pads."""
    n = cs.shape[0]
    for i in range(n):
        for k in range(CS.SIZE):
            cs[i, k] = 0.0
        cs[i, CS.PHASE] = PH_PREFLIGHT
        cs[i, CS.FORCE] = -1.0
        cs[i, CS.CMD + CMD.Q] = 1.0
        cs[i, CS.QMEAS] = 1.0
        cs[i, CS.R] = cp[i, CP.PAD]
        cs[i, CS.R + 1] = cp[i, CP.PAD + 1]
        cs[i, CS.START] = cp[i, CP.PAD]
        cs[i, CS.START + 1] = cp[i, CP.PAD + 1]
        cs[i, CS.BEARING] = cp[i, CP.HEAD0]
        cs[i, CS.AVOIDING] = -1.0


@kernel
def consume_sample(
    cs: np.ndarray,
    cp: np.ndarray,
    i: int,
    t: float,
    px: float,
    py: float,
    pz: float,
    qw: float,
    qx: float,
    qy: float,
    qz: float,
    ev: np.ndarray,
    evn: np.ndarray,
) -> None:
    """Feed one valid mocap sample of vehicle ``i`` (taken at time t [s]) to the estimators.

    Own velocity: differenced and, when the filter target is "both", eq-12 filtered.
    When ``i`` is the leader, every follower's formation reference (eq 14') is updated from
    this sample and its velocity is differenced and eq-12 filtered (the paper's filter).
    """
    own_mode = int(cp[i, CP.VMODE]) if int(cp[i, CP.VTARGET]) == TARGET_BOTH else FILTER_NONE
    channel_push(cs, i, CS.OWN, t, px, py, pz, own_mode, cp[i, CP.L], cp[i, CP.L + 1], cp[i, CP.L + 2])
    cs[i, CS.QMEAS] = qw
    cs[i, CS.QMEAS + 1] = qx
    cs[i, CS.QMEAS + 2] = qy
    cs[i, CS.QMEAS + 3] = qz
    cs[i, CS.MTIME] = t
    cs[i, CS.NSAMP] += 1.0
    if int(cp[i, CP.ROLE]) != ROLE_LEADER:
        return
    if int(cp[i, CP.FF]) == FF_ESTIMATED:  # the followers' estimate of the leader's motion
        kf_push(cs, i, CS.LKF, t, px, py, pz, cp[i, CP.KFQ], cp[i, CP.KFR])
    n = cs.shape[0]
    for j in range(n):
        if int(cp[j, CP.ROLE]) == ROLE_LEADER:
            continue
        geometry = int(cp[j, CP.GEOM])
        if geometry >= GEOMETRY_HEADING:  # an offset from the leader (its course: own estimate)
            dx, dy, _, _, _, _ = shape_offset(cp, j, CP.SH, int(cp[j, CP.NSH]), t)
            xf, yf, bearing, flags = offset_reference(
                px,
                py,
                cs[i, CS.OWN + CH.OUT1],
                cs[i, CS.OWN + CH.OUT1 + 1],
                dx,
                dy,
                geometry,
                cs[j, CS.BEARING],
            )
        else:
            xf, yf, bearing, flags = follower_reference(
                px,
                py,
                cp[j, CP.ALPHA],
                cp[j, CP.DLF],
                geometry,
                cp[j, CP.RHOMIN],
                cp[j, CP.RHOMAX],
                cs[j, CS.BEARING],
            )
        if flags != 0 and (int(cs[j, CS.FFLAGS]) & flags) != flags:
            cs[j, CS.FFLAGS] = float(int(cs[j, CS.FFLAGS]) | flags)
            log_event(ev, evn, t, j, EV_FORMATION_FLAG, float(flags))
        if xf != xf:  # NaN from the printed eq 14: hold the previous reference
            continue
        cs[j, CS.BEARING] = bearing
        t_prev = cs[j, CS.REF + CH.T]
        had = cs[j, CS.REF + CH.OK] > 0.5
        v0 = cs[j, CS.REF + CH.OUT1]
        v1 = cs[j, CS.REF + CH.OUT1 + 1]
        channel_push(
            cs,
            j,
            CS.REF,
            t,
            xf,
            yf,
            cp[j, CP.HEIGHT],
            int(cp[j, CP.VMODE]),
            cp[j, CP.L],
            cp[j, CP.L + 1],
            cp[j, CP.L + 2],
        )
        if had and t > t_prev:
            cs[j, CS.ADIFF] = (cs[j, CS.REF + CH.OUT1] - v0) / (t - t_prev)
            cs[j, CS.ADIFF + 1] = (cs[j, CS.REF + CH.OUT1 + 1] - v1) / (t - t_prev)


@inline_kernel
def write_command(
    cs: np.ndarray,
    i: int,
    ax: float,
    ay: float,
    az: float,
    sgx: float,
    sgy: float,
    qw: float,
    qx: float,
    qy: float,
    qz: float,
    thrust: float,
) -> None:
    """Vehicle i's command of this tick into its state: the commanded acceleration [m/s^2]
    after the limits, the sliding variables [m/s], and the attitude command (quaternion,
    thrust [N], armed) the link sends."""
    cs[i, CS.ACC], cs[i, CS.ACC + 1], cs[i, CS.ACC + 2] = ax, ay, az
    cs[i, CS.SIGMA], cs[i, CS.SIGMA + 1] = sgx, sgy
    cs[i, CS.CMD + CMD.Q] = qw
    cs[i, CS.CMD + CMD.Q + 1] = qx
    cs[i, CS.CMD + CMD.Q + 2] = qy
    cs[i, CS.CMD + CMD.Q + 3] = qz
    cs[i, CS.CMD + CMD.THRUST] = thrust
    cs[i, CS.CMD + CMD.ARMED] = 1.0


@inline_kernel
def keep_apart(
    cs: np.ndarray, cp: np.ndarray, i: int, ax: float, ay: float, az: float
) -> tuple[float, float, float]:
    """Vehicle i's acceleration [m/s^2; world] through the avoidance filter
    (:func:`formflight.ground.avoidance.cbf_filter`) on the station's estimates of every
    vehicle, with vehicle i's distance and gains."""
    fx, fy, fz, _ = cbf_filter(
        cs,
        CS.OWN + CH.P,
        CS.OWN + CH.OUT1,
        CS.AVOIDING,
        CS.CBF,
        i,
        ax,
        ay,
        az,
        cp[i, CP.AVOID_D],
        cp[i, CP.AVOID_K],
        cp[i, CP.AVOID_K + 1],
    )
    return fx, fy, fz


@inline_kernel
def phase_at(mp: np.ndarray, t: float) -> int:
    """Scheduled phase at time t [s] (LANDED is reached from LAND by touchdown, not time).

    The times are read before the first branch, so that the array's last use ends that
    block and numba drops its reference counts in the callers (docs/performance.md)."""
    t_arm, t_takeoff, t_join = mp[MP.T_ARM], mp[MP.T_TAKEOFF], mp[MP.T_JOIN]
    t_form, t_land = mp[MP.T_FORM], mp[MP.T_LAND]
    if t < t_arm:
        return PH_PREFLIGHT
    if t < t_takeoff:
        return PH_ARMED
    if t < t_join:
        return PH_TAKEOFF
    if t < t_form:
        return PH_JOIN
    if t < t_land:
        return PH_FORMATION
    return PH_LAND


def _control_tick_of(avoiding: bool) -> Any:
    """The control tick (:data:`control_tick`, :data:`control_tick_avoiding`), with or without
    the avoidance filter's code: ``avoiding`` is a constant of the compiled function, so
    without it numba prunes the filter's branch before typing and never compiles the filter
    (about 3 s of CPU on a cold cache that a scenario without it would spend for nothing).
    The two compile and cache apart (numba keys a closure's cache entry by its constants)."""

    @stage_kernel
    def control_tick(
        cs: np.ndarray,
        cp: np.ndarray,
        tp: np.ndarray,
        mp: np.ndarray,
        t: float,
        dt: float,
        ev: np.ndarray,
        evn: np.ndarray,
    ) -> None:
        """One ground-station control tick at time t [s] for every vehicle.

        Reads the estimators (own position = last valid mocap sample, velocity = channel
        estimate), chooses each vehicle's reference by phase, runs eq 9-11 (+ eq 16-17 for
        followers in formation) and maps the acceleration to an attitude/thrust command, left in
        ``CS.CMD`` (the attitude command, :data:`formflight.command.CMD`) for the link to send.
        """
        n = cs.shape[0]
        sched = phase_at(mp, t)
        for i in range(n):
            ph = int(cs[i, CS.PHASE])
            new = ph
            forced = int(cs[i, CS.FORCE])
            if ph != PH_LANDED:
                new = sched
                if forced >= 0:
                    # the supervisor's land/hold; landing from the ground means staying there
                    new = forced if ph not in (PH_PREFLIGHT, PH_ARMED) else PH_LANDED
                elif ph == PH_HOLD:
                    new = PH_HOLD
            if new != ph:
                cs[i, CS.PHASE] = new
                cs[i, CS.PHASE_T0] = t
                log_event(ev, evn, t, i, EV_PHASE, float(new))
                # a blend starts from the reference in use when the phase begins
                cs[i, CS.START] = cs[i, CS.R]
                cs[i, CS.START + 1] = cs[i, CS.R + 1]
                cs[i, CS.START + 2] = cs[i, CS.R + 2]
            ph = new
            mass, g = cp[i, CP.MASS], cp[i, CP.G]
            px, py, pz = cs[i, CS.OWN + CH.P], cs[i, CS.OWN + CH.P + 1], cs[i, CS.OWN + CH.P + 2]
            vx, vy, vz = cs[i, CS.OWN + CH.OUT1], cs[i, CS.OWN + CH.OUT1 + 1], cs[i, CS.OWN + CH.OUT1 + 2]
            if ph == PH_PREFLIGHT or ph == PH_LANDED or ph == PH_ARMED:
                reset_position_memory(cs, i, CS.PL)
                cs[i, CS.CMD + CMD.Q] = 1.0
                cs[i, CS.CMD + CMD.Q + 1] = 0.0
                cs[i, CS.CMD + CMD.Q + 2] = 0.0
                cs[i, CS.CMD + CMD.Q + 3] = 0.0
                cs[i, CS.CMD + CMD.THRUST] = mp[MP.IDLE_FRAC] * mass * g if ph == PH_ARMED else 0.0
                cs[i, CS.CMD + CMD.ARMED] = 1.0 if ph == PH_ARMED else 0.0
                cs[i, CS.AVOIDING] = -1.0
                for a in range(3):
                    cs[i, CS.ACC + a] = 0.0
                    cs[i, CS.RV + a] = 0.0
                    cs[i, CS.RA + a] = 0.0
                continue
            h = cp[i, CP.HEIGHT]
            leader = int(cp[i, CP.ROLE]) == ROLE_LEADER
            ff = int(cp[i, CP.FF])
            # formation target of this vehicle (where it should be in FORMATION)
            if leader:
                tx, ty, tz, tvx, tvy, tvz, tax, tay, taz = plan(tp, t - mp[MP.T_FORM])
                if ff == FF_NONE:
                    tax, tay, taz = 0.0, 0.0, 0.0
            else:
                tx, ty, tz = cs[i, CS.REF + CH.P], cs[i, CS.REF + CH.P + 1], h
                tvx, tvy, tvz = cs[i, CS.REF + CH.OUT1], cs[i, CS.REF + CH.OUT1 + 1], 0.0
                tax, tay, taz = 0.0, 0.0, 0.0
                if ff == FF_PLAN or ff == FF_ESTIMATED:
                    # the leader's motion: its plan, or (a plan the followers do not know) the
                    # Kalman filter of its mocap samples, on the leader's row (vehicle 0)
                    if ff == FF_PLAN:
                        lx, ly, lz, lvx, lvy, lvz, lax, lay, laz = plan(tp, t - mp[MP.T_FORM])
                    else:
                        lx, ly, lz, lvx, lvy, lvz, lax, lay, laz = kf_state(cs, 0, CS.LKF, t)
                    geometry = int(cp[i, CP.GEOM])
                    if geometry >= GEOMETRY_HEADING:
                        dx, dy, ddx, ddy, adx, ady = shape_offset(cp, i, CP.SH, int(cp[i, CP.NSH]), t)
                        _, _, tax, tay = offset_reference_derivatives(
                            lvx, lvy, lax, lay, dx, dy, ddx, ddy, adx, ady, geometry, cs[i, CS.BEARING]
                        )
                    else:
                        _, _, tax, tay = follower_reference_derivatives(
                            lx, ly, lvx, lvy, lax, lay, cp[i, CP.ALPHA], cp[i, CP.DLF], geometry
                        )
                elif ff == FF_DIFFERENCED:
                    tax, tay = cs[i, CS.ADIFF], cs[i, CS.ADIFF + 1]
                if cs[i, CS.REF + CH.OK] < 0.5:  # no leader sample yet: hold the pad column
                    tx, ty, tvx, tvy, tax, tay = cp[i, CP.PAD], cp[i, CP.PAD + 1], 0.0, 0.0, 0.0, 0.0
            sx, sy, sz = cs[i, CS.START], cs[i, CS.START + 1], cs[i, CS.START + 2]
            sliding = False
            integrate = True
            if ph == PH_TAKEOFF:
                T = mp[MP.TO_DUR]
                s, ds, dds = min_jerk((t - mp[MP.T_TAKEOFF]) / T)
                rx, ry, rz = sx, sy, s * h
                rvx, rvy, rvz = 0.0, 0.0, ds * h / T
                rax, ray, raz = 0.0, 0.0, dds * h / (T * T)
            elif ph == PH_JOIN:
                T = mp[MP.JOIN_DUR]
                s, ds, dds = min_jerk((t - mp[MP.T_JOIN]) / T)
                ds /= T
                dds /= T * T
                rx = sx + s * (tx - sx)
                ry = sy + s * (ty - sy)
                rz = sz + s * (tz - sz)
                rvx = ds * (tx - sx) + s * tvx
                rvy = ds * (ty - sy) + s * tvy
                rvz = ds * (tz - sz) + s * tvz
                rax = dds * (tx - sx) + 2.0 * ds * tvx
                ray = dds * (ty - sy) + 2.0 * ds * tvy
                raz = dds * (tz - sz)
            elif ph == PH_FORMATION:
                rx, ry, rz, rvx, rvy, rvz, rax, ray, raz = tx, ty, tz, tvx, tvy, tvz, tax, tay, taz
                sliding = not leader
            elif ph == PH_HOLD:  # hover where the hold began
                rx, ry, rz, rvx, rvy, rvz, rax, ray, raz = sx, sy, sz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
            else:  # PH_LAND: hold xy where the landing began; a min-jerk descent at the
                # landing speed to LAND_FINAL_Z_M, then a slow constant one to below the floor
                z1 = min(sz, LAND_FINAL_Z_M)
                T = max((sz - z1) / mp[MP.LAND_SPEED], 0.5)
                tau = t - cs[i, CS.PHASE_T0]
                rx, ry, rvx, rvy, rax, ray = sx, sy, 0.0, 0.0, 0.0, 0.0
                if tau < T:
                    s, ds, dds = min_jerk(tau / T)
                    dz = z1 - sz
                    rz, rvz, raz = sz + s * dz, ds * dz / T, dds * dz / (T * T)
                else:
                    rz, rvz, raz = z1 - LAND_FINAL_SPEED_M_S * (tau - T), -LAND_FINAL_SPEED_M_S, 0.0
                    if rz < -mp[MP.LAND_DEPTH]:
                        rz, rvz = -mp[MP.LAND_DEPTH], 0.0
                integrate = False
                # landed once the reference has pressed half the landing depth below the floor
                # (0.5 s at the final speed) with the vehicle near it: contact is then certain,
                # and the motors never stop above the floor (a drop from 3 cm is 0.8 m/s)
                if pz < LANDED_Z_M and rz < -0.5 * mp[MP.LAND_DEPTH]:
                    cs[i, CS.PHASE] = PH_LANDED
                    log_event(ev, evn, t, i, EV_PHASE, float(PH_LANDED))
                    cs[i, CS.CMD + CMD.THRUST] = 0.0
                    cs[i, CS.CMD + CMD.ARMED] = 0.0
                    cs[i, CS.AVOIDING] = -1.0
                    continue
            cs[i, CS.R], cs[i, CS.R + 1], cs[i, CS.R + 2] = rx, ry, rz
            cs[i, CS.RV], cs[i, CS.RV + 1], cs[i, CS.RV + 2] = rvx, rvy, rvz
            cs[i, CS.RA], cs[i, CS.RA + 1], cs[i, CS.RA + 2] = rax, ray, raz
            ax, ay, az, sgx, sgy = position_control(
                cs,
                i,
                CS.PL,
                cp,
                dt,
                px,
                py,
                pz,
                vx,
                vy,
                vz,
                rx,
                ry,
                rz,
                rvx,
                rvy,
                rvz,
                rax,
                ray,
                raz,
                sliding,
                # the integrators hold while the avoidance filter overrides the command: the
                # detour's error is not the law's to integrate (it would wind up, then overshoot)
                integrate and pz > 0.02 and cs[i, CS.CBF_DU] < AVOID_HOLD_I_M_S2,
            )
            # the leader keeps its path (everyone's references come from it): the followers give
            # way to it in full and share the avoidance between themselves
            filters = int(cp[i, CP.AVOID]) == AVOID_CBF and not leader
            cs[i, CS.AVOIDING] = (1.0 if filters else 0.0) if pz > AVOID_MIN_Z_M else -1.0
            if avoiding and filters and pz > AVOID_MIN_Z_M:  # keep apart (before the limits)
                nx, ny, nz = ax, ay, az
                ax, ay, az = keep_apart(cs, cp, i, ax, ay, az)
                cs[i, CS.CBF_DU] = math.sqrt((ax - nx) ** 2 + (ay - ny) ** 2 + (az - nz) ** 2)
            qw, qx, qy, qz, thrust, ax, ay, az = acceleration_to_attitude(
                ax, ay, az, cp[i, CP.YAW], mass, g, cp[i, CP.TILT], cp[i, CP.AZMIN], cp[i, CP.AZMAX]
            )
            write_command(cs, i, ax, ay, az, sgx, sgy, qw, qx, qy, qz, thrust)

    return control_tick


#: the control tick of a run where no vehicle filters (``control.avoidance = "off"``)
control_tick = _control_tick_of(False)
#: the control tick with the avoidance filter (:func:`control_tick_for` chooses)
control_tick_avoiding = _control_tick_of(True)


def avoids(cp: np.ndarray) -> bool:
    """Whether any vehicle of the packed parameters ``cp`` (N, CP.SIZE) flies with the
    avoidance filter (``CP.AVOID``)."""
    return bool(np.any(cp[:, CP.AVOID] == AVOID_CBF))


def control_tick_for(avoiding: bool) -> Any:
    """The control tick for a run where some vehicle filters (``avoiding``, :func:`avoids`):
    :data:`control_tick_avoiding`, else :data:`control_tick` (the same arithmetic: without
    the filter its branch is never taken)."""
    return control_tick_avoiding if avoiding else control_tick
