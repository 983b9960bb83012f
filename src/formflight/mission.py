"""The ground station's per-tick work, shared by the simulator and the real ground station:
mocap samples in -> estimation -> formation reference -> flight phase -> control -> command.

Flight sequence (all vehicles on one schedule, as in a real lab session): PREFLIGHT (on the
pad, disarmed) -> ARMED (idle) -> TAKEOFF (climb, min-jerk) -> JOIN (blend from the pad
column to the formation reference) -> FORMATION (leader on its path; followers on eq 14')
-> LAND (hold xy, descend) -> LANDED (disarmed once on the floor).

Controller state is one float64 row per vehicle (``CS_*`` offsets); parameters are the
``CP_*`` rows of :mod:`formflight.control`; schedule values are ``MP_*`` in a 1-D array.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ._jit import inline_kernel, kernel, stage_kernel
from .control import (
    CP_ALPHA,
    CP_AZMAX,
    CP_AZMIN,
    CP_DLF,
    CP_FF,
    CP_G,
    CP_GEOM,
    CP_HEIGHT,
    CP_L1,
    CP_L2,
    CP_L3,
    CP_MASS,
    CP_PADX,
    CP_PADY,
    CP_RHOMAX,
    CP_RHOMIN,
    CP_ROLE,
    CP_TILT,
    CP_VMODE,
    CP_VTARGET,
    CP_YAW,
    FF_DIFFERENCED,
    FF_NONE,
    FF_PLAN,
    PL_SIZE,
    ROLE_LEADER,
    TARGET_BOTH,
    acceleration_to_attitude,
    position_control,
    reset_position_memory,
)
from .dynamics import quat_to_euler
from .estimation import CH_OUT1, CH_P, CH_SIZE, CH_T, FILTER_NONE, channel_push
from .events import EV_FORMATION_FLAG, EV_PHASE, log_event
from .formation import follower_reference, follower_reference_derivatives
from .log import (
    L_AXCMD,
    L_AXFF,
    L_MAGE,
    L_PHASE,
    L_ROLLCMD,
    L_SIGX,
    L_THRUST,
    L_VXEST,
    L_VXREF,
    L_XMEAS,
    L_XREF,
)
from .trajectory import min_jerk, plan

if TYPE_CHECKING:
    import numpy as np

# ---- controller-state row layout ----
CS_OWN = 0  # own-velocity estimator channel
CS_REF = CS_OWN + CH_SIZE  # formation-reference channel (followers)
CS_PL = CS_REF + CH_SIZE  # position-loop memory
CS_BEARING = CS_PL + PL_SIZE
CS_FFLAGS = CS_BEARING + 1  # OR of formation guard flags seen
CS_ADIFF = CS_FFLAGS + 1  # differenced reference acceleration (3)
CS_MNEXT = CS_ADIFF + 3  # next mocap sample index to consume
CS_MTIME = CS_MNEXT + 1  # time of the last valid own sample [s]
CS_PHASE = CS_MTIME + 1
CS_START = CS_PHASE + 1  # where the current blend starts (3)
CS_R = CS_START + 3  # reference in use (3)
CS_RV = CS_R + 3
CS_RA = CS_RV + 3
CS_ACC = CS_RA + 3  # commanded acceleration after limits (3)
CS_CMD = CS_ACC + 3  # qw, qx, qy, qz, thrust [N], armed
CS_SIGMA = CS_CMD + 6  # sliding variable x, y
CS_QMEAS = CS_SIGMA + 2  # last measured quaternion (4)
CS_NSAMP = CS_QMEAS + 4  # valid own samples consumed
CS_FORCE = CS_NSAMP + 1  # phase forced by the safety supervisor (-1: follow the schedule)
CS_PHASE_T0 = CS_FORCE + 1  # time the current phase began [s]
CS_SAFETY = CS_PHASE_T0 + 1  # bits of the safety rules that held at the last tick (formflight.safety)
CS_SAFETY_NOW = CS_SAFETY + 1  # the safety tick's scratch: this tick's bits
CS_SAFETY_JUDGED = CS_SAFETY_NOW + 1  # ... and whether the pose is judged (fresh, not landed)
CS_SIZE = CS_SAFETY_JUDGED + 1

# ---- schedule ----
MP_T_ARM, MP_T_TAKEOFF, MP_TO_DUR, MP_T_JOIN, MP_JOIN_DUR = 0, 1, 2, 3, 4
MP_T_FORM, MP_FORM_DUR, MP_T_LAND, MP_LAND_DUR, MP_LAND_DEPTH, MP_IDLE_FRAC = 5, 6, 7, 8, 9, 10
MP_LAND_SPEED = 11  # descent speed of the landing's first part [m/s] (mission.land_speed_m_s)
MP_SIZE = 12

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
    row[L_PHASE] = cs[i, CS_PHASE]
    for a in range(3):
        row[L_XMEAS + a] = cs[i, CS_OWN + a]
        row[L_VXEST + a] = cs[i, CS_OWN + CH_OUT1 + a]
        row[L_XREF + a] = cs[i, CS_R + a]
        row[L_VXREF + a] = cs[i, CS_RV + a]
        row[L_AXFF + a] = cs[i, CS_RA + a]
        row[L_AXCMD + a] = cs[i, CS_ACC + a]
    cphi, cth, _ = quat_to_euler(cs[i, CS_CMD], cs[i, CS_CMD + 1], cs[i, CS_CMD + 2], cs[i, CS_CMD + 3])
    row[L_ROLLCMD] = cphi
    row[L_ROLLCMD + 1] = cth
    row[L_THRUST] = cs[i, CS_CMD + 4]
    row[L_MAGE] = t - cs[i, CS_MTIME]
    row[L_SIGX] = cs[i, CS_SIGMA]
    row[L_SIGX + 1] = cs[i, CS_SIGMA + 1]


@kernel
def init_controller(cs: np.ndarray, cp: np.ndarray, mp: np.ndarray) -> None:
    """Initial controller state: on the pads, preflight, bearings from the pads."""
    n = cs.shape[0]
    for i in range(n):
        for k in range(CS_SIZE):
            cs[i, k] = 0.0
        cs[i, CS_PHASE] = PH_PREFLIGHT
        cs[i, CS_FORCE] = -1.0
        cs[i, CS_CMD] = 1.0
        cs[i, CS_QMEAS] = 1.0
        cs[i, CS_R] = cp[i, CP_PADX]
        cs[i, CS_R + 1] = cp[i, CP_PADY]
        cs[i, CS_START] = cp[i, CP_PADX]
        cs[i, CS_START + 1] = cp[i, CP_PADY]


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
    own_mode = int(cp[i, CP_VMODE]) if int(cp[i, CP_VTARGET]) == TARGET_BOTH else FILTER_NONE
    channel_push(cs, i, CS_OWN, t, px, py, pz, own_mode, cp[i, CP_L1], cp[i, CP_L2], cp[i, CP_L3])
    cs[i, CS_QMEAS] = qw
    cs[i, CS_QMEAS + 1] = qx
    cs[i, CS_QMEAS + 2] = qy
    cs[i, CS_QMEAS + 3] = qz
    cs[i, CS_MTIME] = t
    cs[i, CS_NSAMP] += 1.0
    if int(cp[i, CP_ROLE]) != ROLE_LEADER:
        return
    n = cs.shape[0]
    for j in range(n):
        if int(cp[j, CP_ROLE]) == ROLE_LEADER:
            continue
        xf, yf, bearing, flags = follower_reference(
            px,
            py,
            cp[j, CP_ALPHA],
            cp[j, CP_DLF],
            int(cp[j, CP_GEOM]),
            cp[j, CP_RHOMIN],
            cp[j, CP_RHOMAX],
            cs[j, CS_BEARING],
        )
        if flags != 0 and (int(cs[j, CS_FFLAGS]) & flags) != flags:
            cs[j, CS_FFLAGS] = float(int(cs[j, CS_FFLAGS]) | flags)
            log_event(ev, evn, t, j, EV_FORMATION_FLAG, float(flags))
        if xf != xf:  # NaN from the printed eq 14: hold the previous reference
            continue
        cs[j, CS_BEARING] = bearing
        t_prev = cs[j, CS_REF + CH_T]
        had = cs[j, CS_REF + 4] > 0.5
        v0 = cs[j, CS_REF + CH_OUT1]
        v1 = cs[j, CS_REF + CH_OUT1 + 1]
        channel_push(
            cs,
            j,
            CS_REF,
            t,
            xf,
            yf,
            cp[j, CP_HEIGHT],
            int(cp[j, CP_VMODE]),
            cp[j, CP_L1],
            cp[j, CP_L2],
            cp[j, CP_L3],
        )
        if had and t > t_prev:
            cs[j, CS_ADIFF] = (cs[j, CS_REF + CH_OUT1] - v0) / (t - t_prev)
            cs[j, CS_ADIFF + 1] = (cs[j, CS_REF + CH_OUT1 + 1] - v1) / (t - t_prev)


@inline_kernel
def phase_at(mp: np.ndarray, t: float) -> int:
    """Scheduled phase at time t [s] (LANDED is reached from LAND by touchdown, not time)."""
    if t < mp[MP_T_ARM]:
        return PH_PREFLIGHT
    if t < mp[MP_T_TAKEOFF]:
        return PH_ARMED
    if t < mp[MP_T_JOIN]:
        return PH_TAKEOFF
    if t < mp[MP_T_FORM]:
        return PH_JOIN
    if t < mp[MP_T_LAND]:
        return PH_FORMATION
    return PH_LAND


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
    ``CS_CMD`` (qw, qx, qy, qz, thrust [N], armed) for the link to send.
    """
    n = cs.shape[0]
    sched = phase_at(mp, t)
    for i in range(n):
        ph = int(cs[i, CS_PHASE])
        new = ph
        forced = int(cs[i, CS_FORCE])
        if ph != PH_LANDED:
            new = sched
            if forced >= 0:
                # the supervisor's land/hold; landing from the ground means staying there
                new = forced if ph not in (PH_PREFLIGHT, PH_ARMED) else PH_LANDED
            elif ph == PH_HOLD:
                new = PH_HOLD
        if new != ph:
            cs[i, CS_PHASE] = new
            cs[i, CS_PHASE_T0] = t
            log_event(ev, evn, t, i, EV_PHASE, float(new))
            # a blend starts from the reference in use when the phase begins
            cs[i, CS_START] = cs[i, CS_R]
            cs[i, CS_START + 1] = cs[i, CS_R + 1]
            cs[i, CS_START + 2] = cs[i, CS_R + 2]
        ph = new
        mass, g = cp[i, CP_MASS], cp[i, CP_G]
        px, py, pz = cs[i, CS_OWN + CH_P], cs[i, CS_OWN + CH_P + 1], cs[i, CS_OWN + CH_P + 2]
        vx, vy, vz = cs[i, CS_OWN + CH_OUT1], cs[i, CS_OWN + CH_OUT1 + 1], cs[i, CS_OWN + CH_OUT1 + 2]
        if ph == PH_PREFLIGHT or ph == PH_LANDED or ph == PH_ARMED:
            reset_position_memory(cs, i, CS_PL)
            cs[i, CS_CMD] = 1.0
            cs[i, CS_CMD + 1] = 0.0
            cs[i, CS_CMD + 2] = 0.0
            cs[i, CS_CMD + 3] = 0.0
            cs[i, CS_CMD + 4] = mp[MP_IDLE_FRAC] * mass * g if ph == PH_ARMED else 0.0
            cs[i, CS_CMD + 5] = 1.0 if ph == PH_ARMED else 0.0
            for a in range(3):
                cs[i, CS_ACC + a] = 0.0
                cs[i, CS_RV + a] = 0.0
                cs[i, CS_RA + a] = 0.0
            continue
        h = cp[i, CP_HEIGHT]
        leader = int(cp[i, CP_ROLE]) == ROLE_LEADER
        ff = int(cp[i, CP_FF])
        # formation target of this vehicle (where it should be in FORMATION)
        if leader:
            tx, ty, tz, tvx, tvy, tvz, tax, tay, taz = plan(tp, t - mp[MP_T_FORM])
            if ff == FF_NONE:
                tax, tay, taz = 0.0, 0.0, 0.0
        else:
            tx, ty, tz = cs[i, CS_REF + CH_P], cs[i, CS_REF + CH_P + 1], h
            tvx, tvy, tvz = cs[i, CS_REF + CH_OUT1], cs[i, CS_REF + CH_OUT1 + 1], 0.0
            tax, tay, taz = 0.0, 0.0, 0.0
            if ff == FF_PLAN:
                lx, ly, lz, lvx, lvy, lvz, lax, lay, laz = plan(tp, t - mp[MP_T_FORM])
                _, _, tax, tay = follower_reference_derivatives(
                    lx, ly, lvx, lvy, lax, lay, cp[i, CP_ALPHA], cp[i, CP_DLF], int(cp[i, CP_GEOM])
                )
            elif ff == FF_DIFFERENCED:
                tax, tay = cs[i, CS_ADIFF], cs[i, CS_ADIFF + 1]
            if cs[i, CS_REF + 4] < 0.5:  # no leader sample yet: hold the pad column
                tx, ty, tvx, tvy, tax, tay = cp[i, CP_PADX], cp[i, CP_PADY], 0.0, 0.0, 0.0, 0.0
        sx, sy, sz = cs[i, CS_START], cs[i, CS_START + 1], cs[i, CS_START + 2]
        sliding = False
        integrate = True
        if ph == PH_TAKEOFF:
            T = mp[MP_TO_DUR]
            s, ds, dds = min_jerk((t - mp[MP_T_TAKEOFF]) / T)
            rx, ry, rz = sx, sy, s * h
            rvx, rvy, rvz = 0.0, 0.0, ds * h / T
            rax, ray, raz = 0.0, 0.0, dds * h / (T * T)
        elif ph == PH_JOIN:
            T = mp[MP_JOIN_DUR]
            s, ds, dds = min_jerk((t - mp[MP_T_JOIN]) / T)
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
            T = max((sz - z1) / mp[MP_LAND_SPEED], 0.5)
            tau = t - cs[i, CS_PHASE_T0]
            rx, ry, rvx, rvy, rax, ray = sx, sy, 0.0, 0.0, 0.0, 0.0
            if tau < T:
                s, ds, dds = min_jerk(tau / T)
                dz = z1 - sz
                rz, rvz, raz = sz + s * dz, ds * dz / T, dds * dz / (T * T)
            else:
                rz, rvz, raz = z1 - LAND_FINAL_SPEED_M_S * (tau - T), -LAND_FINAL_SPEED_M_S, 0.0
                if rz < -mp[MP_LAND_DEPTH]:
                    rz, rvz = -mp[MP_LAND_DEPTH], 0.0
            integrate = False
            # landed once the reference has pressed half the landing depth below the floor
            # (0.5 s at the final speed) with the vehicle near it: contact is then certain,
            # and the motors never stop above the floor (a drop from 3 cm is 0.8 m/s)
            if pz < LANDED_Z_M and rz < -0.5 * mp[MP_LAND_DEPTH]:
                cs[i, CS_PHASE] = PH_LANDED
                log_event(ev, evn, t, i, EV_PHASE, float(PH_LANDED))
                cs[i, CS_CMD + 4] = 0.0
                cs[i, CS_CMD + 5] = 0.0
                continue
        cs[i, CS_R], cs[i, CS_R + 1], cs[i, CS_R + 2] = rx, ry, rz
        cs[i, CS_RV], cs[i, CS_RV + 1], cs[i, CS_RV + 2] = rvx, rvy, rvz
        cs[i, CS_RA], cs[i, CS_RA + 1], cs[i, CS_RA + 2] = rax, ray, raz
        ax, ay, az, sgx, sgy = position_control(
            cs,
            i,
            CS_PL,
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
            integrate and pz > 0.02,
        )
        qw, qx, qy, qz, thrust, ax, ay, az = acceleration_to_attitude(
            ax, ay, az, cp[i, CP_YAW], mass, g, cp[i, CP_TILT], cp[i, CP_AZMIN], cp[i, CP_AZMAX]
        )
        cs[i, CS_ACC], cs[i, CS_ACC + 1], cs[i, CS_ACC + 2] = ax, ay, az
        cs[i, CS_SIGMA], cs[i, CS_SIGMA + 1] = sgx, sgy
        cs[i, CS_CMD] = qw
        cs[i, CS_CMD + 1] = qx
        cs[i, CS_CMD + 2] = qy
        cs[i, CS_CMD + 3] = qz
        cs[i, CS_CMD + 4] = thrust
        cs[i, CS_CMD + 5] = 1.0
