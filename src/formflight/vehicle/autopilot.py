"""The simulated autopilot (the Pixhawk's role): takes attitude/thrust setpoints from the
link, runs the attitude and rate loops at its own rate, mixes (eq 5 inverse) and drives the
motors. It has its own link-loss failsafe, as a real autopilot does: when no setpoint has
arrived for ``failsafe_s`` (default 1 s, PX4's COM_OF_LOSS_T) it levels and descends at a
fixed thrust fraction, and disarms once on the floor.

The attitude setpoint can reach the attitude loop late (``att_delay_s``, a transport delay
that real firmware shows: docs/model.md, "The attitude loop's delay"): every tick records
the commanded setpoint in a ring of the last :data:`ATT_DELAY_TICKS` ticks and the loop
acts on the one ``round(att_delay_s / dt)`` ticks old. The default 0 skips the ring.

Attitude gains are chosen for a ~12 rad/s attitude loop over a ~30 rad/s rate loop with the
20 ms motor lag (a stock PX4 tune of a 450-size frame is of that order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._jit import inline_kernel, kernel, stage_kernel
from ..command import CMD
from ..events import EV_FAILSAFE, EV_VEHICLE_DISARMED, log_event
from ..interfaces.link.simulated import LR, receive
from ..layout import layout
from .airframe import VP, allocate
from .dynamics import X, euler_to_quat, quat_mul, quat_to_euler

#: onboard (autopilot) attitude-loop parameters: row of an (N, OP.SIZE) float64 array
# fmt: off
OP = layout(
    "OPLayout",
    "autopilot parameters",
    [
        ("KATT_RP", 1), ("KATT_Y", 1),  # attitude P gains [1/s]
        ("KRATE_RP", 1), ("KRATE_Y", 1), ("KIRATE", 1),  # rate P gains [1/s], rate I gain [1/s^2]
        ("RATE_MAX", 1),  # rate setpoint limit [rad/s]
        ("FAILSAFE_S", 1), ("FAILSAFE_THRUST", 1),  # link-loss time [s], descent thrust (fraction of m g)
        ("ATT_DELAY", 1),  # attitude-setpoint transport delay [s] (0: none)
    ],
)
# fmt: on
#: ticks of attitude setpoints the onboard ring keeps: the longest delay is one less (at the
#: default 500 Hz autopilot rate, 0.51 s; ``scenario.check_scenario`` enforces it)
ATT_DELAY_TICKS = 256
#: one entry of the ring of past attitude setpoints (``SP.QHIST``)
QD = layout("QDLayout", "a past attitude setpoint", [("Q", 4)])  # quaternion (body -> world)
#: onboard (autopilot) state: row of an (N, SP.SIZE) float64 array
# fmt: off
SP = layout(
    "SPLayout",
    "autopilot state",
    [
        ("Q", 4),  # active attitude setpoint
        ("THRUST", 1),  # active thrust setpoint [N]
        ("ARMED", 1),
        ("LASTRX", 1),  # time of the last packet [s]
        ("RINT", 3),  # rate-loop integral [rad/s^2]
        ("FAILSAFE", 1),
        ("GUST", 1),  # simulator bookkeeping: index of the next gust event
        ("OUTSIDE", 1),  # simulator bookkeeping: vehicle outside the arena
        ("EVENTS", 1),  # events of this tick not yet logged (bits: AP_EV_*; autopilot_events logs them)
        ("QHEAD", 1),  # ticks recorded into QHIST so far (with a delay only)
        ("QHIST", (QD, ATT_DELAY_TICKS)),  # ring of the commanded attitude setpoints, one per tick
    ],
)
# fmt: on

#: the autopilot's events, as bits of ``SP.EVENTS`` in the order they are logged
AP_EV_DISARMED_BY_COMMAND, AP_EV_FAILSAFE, AP_EV_DISARMED_BY_FAILSAFE = 1, 2, 4


@dataclass(frozen=True)
class AutopilotParams:
    """Onboard attitude-loop gains and failsafe (per vehicle). The values have one source,
    the scenario's ``[autopilot]`` table (``formflight.scenario.Autopilot().params()``).

    Attributes:
        att_rp, att_yaw: attitude P gains [1/s].
        rate_rp, rate_yaw: rate P gains [1/s] (angular-acceleration per rate error).
        rate_i: rate integral gain [1/s^2].
        rate_max_rad_s: rate setpoint limit [rad/s].
        failsafe_s: link-loss time before the failsafe descent [s].
        failsafe_thrust_frac: thrust during the failsafe descent, fraction of m g.
        att_delay_s: transport delay of the attitude setpoint into the attitude loop [s]
            (not in the paper: measured on PX4 and ArduCopter, docs/model.md); 0: none.
    """

    att_rp: float
    att_yaw: float
    rate_rp: float
    rate_yaw: float
    rate_i: float
    rate_max_rad_s: float
    failsafe_s: float
    failsafe_thrust_frac: float
    att_delay_s: float = 0.0


@inline_kernel
def attitude_control(
    op: np.ndarray,
    i: int,
    qw: float,
    qx: float,
    qy: float,
    qz: float,
    wx: float,
    wy: float,
    wz: float,
    sw: float,
    sx: float,
    sy: float,
    sz: float,
    jxx: float,
    jyy: float,
    jzz: float,
    st: np.ndarray,
    off: int,
    dt: float,
) -> tuple[float, float, float]:
    """Onboard attitude loop (the Pixhawk's role): attitude setpoint -> body torques [N m].

    Quaternion error ``q_e = q^-1 q_sp`` (body frame) -> rate setpoint
    ``w_sp = 2 K_att sign(q_e,w) q_e,xyz`` (limited), then a PI rate loop
    ``tau = J (K_rate (w_sp - w) + I) + w x J w``. ``st[i, off:off+3]`` holds the rate
    integral [rad/s^2] and is updated in place.

    Args:
        op: onboard parameters (N, OP.SIZE).
        q: current attitude (body -> world); w: body rates [rad/s]; s*: setpoint quaternion.
        dt: loop period [s].

    Returns:
        (tau_x, tau_y, tau_z) [N m; body].
    """
    ew, ex, ey, ez = quat_mul(qw, -qx, -qy, -qz, sw, sx, sy, sz)
    if ew < 0.0:
        ex, ey, ez = -ex, -ey, -ez
    rmax = op[i, OP.RATE_MAX]
    rx = min(rmax, max(-rmax, 2.0 * op[i, OP.KATT_RP] * ex))
    ry = min(rmax, max(-rmax, 2.0 * op[i, OP.KATT_RP] * ey))
    rz = min(rmax, max(-rmax, 2.0 * op[i, OP.KATT_Y] * ez))
    ki = op[i, OP.KIRATE]
    st[i, off + 0] = min(20.0, max(-20.0, st[i, off + 0] + ki * (rx - wx) * dt))
    st[i, off + 1] = min(20.0, max(-20.0, st[i, off + 1] + ki * (ry - wy) * dt))
    st[i, off + 2] = min(20.0, max(-20.0, st[i, off + 2] + ki * (rz - wz) * dt))
    dwx = op[i, OP.KRATE_RP] * (rx - wx) + st[i, off + 0]
    dwy = op[i, OP.KRATE_RP] * (ry - wy) + st[i, off + 1]
    dwz = op[i, OP.KRATE_Y] * (rz - wz) + st[i, off + 2]
    tx = jxx * dwx + (wy * jzz * wz - wz * jyy * wy)
    ty = jyy * dwy + (wz * jxx * wx - wx * jzz * wz)
    tz = jzz * dwz + (wx * jyy * wy - wy * jxx * wx)
    return tx, ty, tz


def pack_autopilot(params: list[AutopilotParams]) -> np.ndarray:
    """Pack into the (N, OP.SIZE) layout."""
    op = np.zeros((len(params), OP.SIZE))
    for i, p in enumerate(params):
        OP.pack(
            op[i],
            KATT_RP=p.att_rp,
            KATT_Y=p.att_yaw,
            KRATE_RP=p.rate_rp,
            KRATE_Y=p.rate_yaw,
            KIRATE=p.rate_i,
            RATE_MAX=p.rate_max_rad_s,
            FAILSAFE_S=p.failsafe_s,
            FAILSAFE_THRUST=p.failsafe_thrust_frac,
            ATT_DELAY=p.att_delay_s,
        )
    return op


@kernel
def init_autopilot(sp: np.ndarray) -> None:
    """Disarmed, level setpoint, no packet yet, a ring of level setpoints."""
    for i in range(sp.shape[0]):
        for k in range(SP.SIZE):
            sp[i, k] = 0.0
        sp[i, SP.Q] = 1.0
        for k in range(ATT_DELAY_TICKS):
            sp[i, SP.QHIST + QD.SIZE * k + QD.Q] = 1.0


@inline_kernel
def delayed_setpoint(op: np.ndarray, sp: np.ndarray, i: int, dt: float) -> tuple[float, float, float, float]:
    """Vehicle ``i``'s attitude setpoint as the attitude loop sees it: the commanded one
    (``sp[i, SP.Q]``) of ``d = round(att_delay_s / dt)`` ticks ago, a transport delay (not in
    the paper; docs/model.md). Records this tick's commanded setpoint into the ring
    ``SP.QHIST`` (:data:`ATT_DELAY_TICKS` entries, ``SP.QHEAD`` counts them); until ``d``
    ticks are recorded, the oldest one. ``dt``: the autopilot period [s].

    Returns:
        the delayed setpoint quaternion (w, x, y, z) [body -> world].
    """
    k = int(sp[i, SP.QHEAD])
    b = SP.QHIST + QD.SIZE * (k % ATT_DELAY_TICKS)
    for a in range(4):
        sp[i, b + QD.Q + a] = sp[i, SP.Q + a]
    sp[i, SP.QHEAD] = k + 1.0
    d = min(ATT_DELAY_TICKS - 1, int(op[i, OP.ATT_DELAY] / dt + 0.5))
    j = SP.QHIST + QD.SIZE * (max(k - d, 0) % ATT_DELAY_TICKS) + QD.Q
    return sp[i, j], sp[i, j + 1], sp[i, j + 2], sp[i, j + 3]


@stage_kernel
def autopilot_tick(
    x: np.ndarray,
    vp: np.ndarray,
    op: np.ndarray,
    sp: np.ndarray,
    fcmd: np.ndarray,
    lring: np.ndarray,
    lcount: np.ndarray,
    t: float,
    dt: float,
) -> int:
    """One onboard tick at time t [s] for every vehicle: receive, the attitude setpoint's
    delay (:func:`delayed_setpoint`, with ``att_delay_s`` > 0), failsafe, attitude loop,
    allocation. Writes motor thrust commands (N, 4) [N] into ``fcmd``.

    Returns how many vehicles have events of this tick (disarmed, failsafe), kept in
    ``sp[i, SP.EVENTS]`` for :func:`autopilot_events` to log: the tick itself makes no
    event-table call, because a compiled function that contains one pays reference counts
    on its arrays at every call, even when it is not taken (docs/performance.md)."""
    n = x.shape[0]
    pending = 0
    for i in range(n):
        sp[i, SP.EVENTS] = 0.0
        slot = receive(lring, lcount, i, t)
        if slot >= 0:
            for a in range(4):
                sp[i, SP.Q + a] = lring[i, slot, LR.CMD + CMD.Q + a]
            sp[i, SP.THRUST] = lring[i, slot, LR.CMD + CMD.THRUST]
            was = sp[i, SP.ARMED]
            sp[i, SP.ARMED] = lring[i, slot, LR.CMD + CMD.ARMED]
            sp[i, SP.LASTRX] = t
            if was > 0.5 and sp[i, SP.ARMED] < 0.5:
                sp[i, SP.EVENTS] += AP_EV_DISARMED_BY_COMMAND
            if sp[i, SP.FAILSAFE] > 0.5 and sp[i, SP.ARMED] > 0.5:
                sp[i, SP.ARMED] = 1.0  # keep the failsafe until the ground station disarms
        armed = sp[i, SP.ARMED] > 0.5
        if armed and sp[i, SP.FAILSAFE] < 0.5 and t - sp[i, SP.LASTRX] > op[i, OP.FAILSAFE_S]:
            sp[i, SP.FAILSAFE] = 1.0
            sp[i, SP.EVENTS] += AP_EV_FAILSAFE
        qw, qx, qy, qz = sp[i, SP.Q], sp[i, SP.Q + 1], sp[i, SP.Q + 2], sp[i, SP.Q + 3]
        if op[i, OP.ATT_DELAY] > 0.0:  # the default 0 takes no part of the ring
            qw, qx, qy, qz = delayed_setpoint(op, sp, i, dt)
        thrust = sp[i, SP.THRUST]
        if armed and sp[i, SP.FAILSAFE] > 0.5:
            if x[i, X.GROUND] > 0.5:
                sp[i, SP.ARMED] = 0.0
                armed = False
                sp[i, SP.EVENTS] += AP_EV_DISARMED_BY_FAILSAFE
            else:
                _, _, psi = quat_to_euler(x[i, X.Q], x[i, X.Q + 1], x[i, X.Q + 2], x[i, X.Q + 3])
                qw, qx, qy, qz = euler_to_quat(0.0, 0.0, psi)
                thrust = op[i, OP.FAILSAFE_THRUST] * vp[i, VP.MASS] * vp[i, VP.G]
        if sp[i, SP.EVENTS] != 0.0:
            pending += 1
        if not armed:
            for a in range(4):
                fcmd[i, a] = 0.0
            for a in range(3):
                sp[i, SP.RINT + a] = 0.0
            continue
        if x[i, X.GROUND] > 0.5:
            for a in range(3):
                sp[i, SP.RINT + a] = 0.0
        tx, ty, tz = attitude_control(
            op,
            i,
            x[i, X.Q],
            x[i, X.Q + 1],
            x[i, X.Q + 2],
            x[i, X.Q + 3],
            x[i, X.W],
            x[i, X.W + 1],
            x[i, X.W + 2],
            qw,
            qx,
            qy,
            qz,
            vp[i, VP.JXX],
            vp[i, VP.JYY],
            vp[i, VP.JZZ],
            sp,
            SP.RINT,
            dt,
        )
        f1, f2, f3, f4 = allocate(
            thrust, tx, ty, tz, vp[i, VP.L], vp[i, VP.KM], vp[i, VP.FMIN], vp[i, VP.FMAX]
        )
        fcmd[i, 0] = f1
        fcmd[i, 1] = f2
        fcmd[i, 2] = f3
        fcmd[i, 3] = f4
    return pending


@inline_kernel
def autopilot_events(sp: np.ndarray, t: float, ev: np.ndarray, evn: np.ndarray) -> None:
    """Log the events :func:`autopilot_tick` kept at time t [s], vehicle by vehicle in the
    order it found them, and clear them."""
    for i in range(sp.shape[0]):
        bits = int(sp[i, SP.EVENTS])
        if bits & AP_EV_DISARMED_BY_COMMAND:
            log_event(ev, evn, t, i, EV_VEHICLE_DISARMED, 0.0)
        if bits & AP_EV_FAILSAFE:
            log_event(ev, evn, t, i, EV_FAILSAFE, 1.0)
        if bits & AP_EV_DISARMED_BY_FAILSAFE:
            log_event(ev, evn, t, i, EV_VEHICLE_DISARMED, 1.0)
        sp[i, SP.EVENTS] = 0.0
