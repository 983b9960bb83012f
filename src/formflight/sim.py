"""The simulated world: vehicles + simulated Vicon + simulated radio + the ground-station
controller, advanced on one event clock.

Rates are independent (none has to divide another): physics steps of at most
``physics_hz^-1`` are cut to land exactly on the next event (mocap frame, control tick,
link packet, autopilot tick, log tick), so every event happens at its own exact time.
Order at a shared instant: mocap capture, ground-station control, link send, autopilot,
log.

The whole loop is compiled: :func:`advance` over arrays with the vehicle as leading axis,
calling its compiled stages (:func:`stages`) through function pointers; it can be called
in chunks (progress bars, live use) because all state lives in the arrays of a
:class:`World`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ._jit import inline_kernel, kernel, stage_kernel
from .autopilot import (
    SP_ARMED,
    SP_GUST,
    SP_OUTSIDE,
    SP_SIZE,
    AutopilotParams,
    autopilot_tick,
    init_autopilot,
    pack_autopilot,
)
from .control import (
    CP_ALPHA,
    CP_AZMAX,
    CP_AZMIN,
    CP_C,
    CP_DELTA,
    CP_DLF,
    CP_FF,
    CP_G,
    CP_GEOM,
    CP_HEIGHT,
    CP_ILIM,
    CP_ILIMZ,
    CP_K,
    CP_KD,
    CP_KDP,
    CP_KDV,
    CP_KDZ,
    CP_KI,
    CP_KIZ,
    CP_KP,
    CP_KPZ,
    CP_L1,
    CP_MASS,
    CP_PADX,
    CP_PADY,
    CP_RHOMAX,
    CP_RHOMIN,
    CP_ROLE,
    CP_SIZE,
    CP_SMC,
    CP_TILT,
    CP_VMODE,
    CP_VTARGET,
    CP_YAW,
    FF_NAMES,
    ROLE_FOLLOWER,
    ROLE_LEADER,
    SMC_NAMES,
    TARGET_NAMES,
)
from .dynamics import (
    MODEL_FULL,
    MODEL_PAPER,
    X_F1,
    X_GROUND,
    X_PX,
    X_QW,
    X_SIZE,
    X_VX,
    X_WX,
    quat_to_euler,
    step_vehicle,
)
from .estimation import CH_OUT1, FILTER_NAMES
from .events import EV_ARENA_EXIT, EV_PHASE, EVENT_NAMES, log_event
from .formation import GEOMETRY_NAMES
from .link.simulated import LinkConfig, generate_loss, send
from .link.simulated import ring_size as link_ring
from .log import (
    L_ARMED,
    L_AXCMD,
    L_AXFF,
    L_F1,
    L_GROUND,
    L_MAGE,
    L_P,
    L_PHASE,
    L_ROLL,
    L_ROLLCMD,
    L_SIGX,
    L_THRUST,
    L_VX,
    L_VXEST,
    L_VXREF,
    L_X,
    L_XMEAS,
    L_XREF,
    LOG_SIZE,
    FlightLog,
)
from .mission import (
    CS_ACC,
    CS_CMD,
    CS_MNEXT,
    CS_MTIME,
    CS_OWN,
    CS_PHASE,
    CS_R,
    CS_RA,
    CS_RV,
    CS_SIGMA,
    CS_SIZE,
    LAND_FINAL_SPEED_M_S,
    LAND_FINAL_Z_M,
    MP_FORM_DUR,
    MP_IDLE_FRAC,
    MP_JOIN_DUR,
    MP_LAND_DEPTH,
    MP_LAND_DUR,
    MP_LAND_SPEED,
    MP_SIZE,
    MP_T_ARM,
    MP_T_FORM,
    MP_T_JOIN,
    MP_T_LAND,
    MP_T_TAKEOFF,
    MP_TO_DUR,
    PHASE_NAMES,
    consume_sample,
    control_tick,
    init_controller,
)
from .mocap.simulated import MR_P, MR_Q, MR_T, MR_VALID, MocapConfig, capture_frame, generate_noise
from .mocap.simulated import ring_size as mocap_ring
from .precompile import begin, compiled_advance
from .vehicle import VP_TAU, VehicleParams, motor_lag_factor, pack_vehicles

if TYPE_CHECKING:
    from .scenario import Disturbance, Scenario

    _A = np.ndarray
    #: the stages' signatures, as :func:`advance` calls them (see :func:`stages`)
    IntegrateFn = Callable[[_A, _A, _A, _A, _A, float, float, float, int], int]
    CaptureFn = Callable[[_A, _A, int, float, _A, _A], None]
    ConsumeFn = Callable[[_A, _A, _A, int, float, float, int, _A, _A], None]
    ControlFn = Callable[[_A, _A, _A, _A, float, float, _A, _A], None]
    SendFn = Callable[[_A, int, _A, _A, int, float, float, _A], None]
    AutopilotFn = Callable[[_A, _A, _A, _A, _A, _A, _A, float, float, _A, _A], None]
    WriteLogFn = Callable[[_A, _A, _A, _A, _A, int, float], None]

# ---- clock (int64) ----
C_KM, C_KC, C_KL, C_KA, C_KLOG, C_NPHYS, C_NLOG = 0, 1, 2, 3, 4, 5, 6
C_SIZE = 7
# ---- world parameters (float64) ----
GP_DT, GP_FM, GP_FC, GP_FL, GP_FA, GP_FLOG, GP_MLAT, GP_LLAT, GP_MODEL = 0, 1, 2, 3, 4, 5, 6, 7, 8
GP_ARENA = 9  # xmin, xmax, ymin, ymax, zmin, zmax
GP_SIZE = 15


@dataclass
class World:
    """All arrays of one simulated run (see the module docstrings for each layout).

    Shapes: ``x`` (N, X_SIZE) true states; ``vp`` (N, VP_SIZE); ``cp`` (N, CP_SIZE);
    ``cs`` (N, CS_SIZE); ``op`` (N, OP_SIZE); ``sp`` (N, SP_SIZE); ``fcmd`` (N, 4) [N];
    ``mring`` (N, R, MR_SIZE); ``lring`` (N, R, LR_SIZE); ``lcount`` (N, 2) int64;
    ``mnoise`` (K_m, N, 6); ``mmiss`` (K_m, N) uint8; ``lloss`` (K_l, N) uint8;
    ``gusts`` (N, G, 5) = (t0, duration, fx, fy, fz); ``log_t`` (L,), ``log`` (L, N, LOG_SIZE);
    ``ev`` (E, 4), ``evn`` (1,) int64; ``clock`` (C_SIZE,) int64; ``tnow`` (1,) [s];
    ``gp`` world parameters, ``mp`` schedule, ``tp`` leader path.
    """

    x: np.ndarray
    vp: np.ndarray
    cp: np.ndarray
    cs: np.ndarray
    op: np.ndarray
    sp: np.ndarray
    fcmd: np.ndarray
    mring: np.ndarray
    lring: np.ndarray
    lcount: np.ndarray
    mnoise: np.ndarray
    mmiss: np.ndarray
    lloss: np.ndarray
    gusts: np.ndarray
    log_t: np.ndarray
    log: np.ndarray
    ev: np.ndarray
    evn: np.ndarray
    clock: np.ndarray
    tnow: np.ndarray
    gp: np.ndarray
    mp: np.ndarray
    tp: np.ndarray

    def advance(self, t_stop: float) -> None:
        """Run the compiled loop until simulated time ``t_stop`` [s]."""
        compiled_advance(self)(t_stop, *stages(), *(getattr(self, f) for f in WORLD_FIELDS))


#: the World's arrays in the order :func:`advance` takes them (after the stages)
WORLD_FIELDS = tuple(World.__dataclass_fields__)


def new_world(
    n: int,
    *,
    x0: np.ndarray,
    vp: np.ndarray,
    cp: np.ndarray,
    op: np.ndarray,
    gp: np.ndarray,
    mp: np.ndarray,
    tp: np.ndarray,
    mnoise: np.ndarray,
    mmiss: np.ndarray,
    lloss: np.ndarray,
    gusts: np.ndarray,
    mocap_ring: int,
    link_ring: int,
    log_len: int,
    events: int = 4096,
) -> World:
    """Allocate every array of a run once (nothing is allocated inside the loop)."""
    cs = np.zeros((n, CS_SIZE))
    sp = np.zeros((n, SP_SIZE))
    init_controller(cs, cp, mp)
    init_autopilot(sp)
    return World(
        x=x0.copy(),
        vp=vp,
        cp=cp,
        cs=cs,
        op=op,
        sp=sp,
        fcmd=np.zeros((n, 4)),
        mring=np.zeros((n, mocap_ring, 9)),
        lring=np.zeros((n, link_ring, 7)),
        lcount=np.zeros((n, 2), dtype=np.int64),
        mnoise=mnoise,
        mmiss=mmiss,
        lloss=lloss,
        gusts=gusts,
        log_t=np.zeros(log_len),
        log=_touched((log_len, n, LOG_SIZE)),
        ev=np.zeros((events, 4)),
        evn=np.zeros(1, dtype=np.int64),
        clock=np.zeros(C_SIZE, dtype=np.int64),
        tnow=np.zeros(1),
        gp=gp,
        mp=mp,
        tp=tp,
    )


def _touched(shape: tuple[int, ...]) -> np.ndarray:
    """A zeroed array whose pages are already mapped (``np.zeros`` maps them lazily, so the
    first write of each page would otherwise fault inside the timed loop)."""
    a = np.empty(shape)
    a.fill(0.0)
    return a


@inline_kernel
def _gust_force(gusts: np.ndarray, sp: np.ndarray, i: int, t: float) -> tuple[float, float, float]:
    """World-frame gust force on vehicle i at time t [N]: 1-cosine pulses, one at a time."""
    g = int(sp[i, SP_GUST])
    ng = gusts.shape[1]
    while g < ng and t > gusts[i, g, 0] + gusts[i, g, 1]:
        g += 1
    sp[i, SP_GUST] = g
    if g >= ng or t < gusts[i, g, 0] or gusts[i, g, 1] <= 0.0:
        return 0.0, 0.0, 0.0
    s = 0.5 * (1.0 - math.cos(2.0 * math.pi * (t - gusts[i, g, 0]) / gusts[i, g, 1]))
    return s * gusts[i, g, 2], s * gusts[i, g, 3], s * gusts[i, g, 4]


@stage_kernel
def _integrate(
    x: np.ndarray,
    vp: np.ndarray,
    fcmd: np.ndarray,
    sp: np.ndarray,
    gusts: np.ndarray,
    t: float,
    t_ev: float,
    inv_dt: float,
    model: int,
) -> int:
    """Physics from t to t_ev [s] in equal steps of at most the physics period; returns the
    number of steps. Vehicles do not interact between events, so each one is integrated
    through the whole interval (motor-lag factor computed once per vehicle and interval)."""
    nsub = int(math.ceil((t_ev - t) * inv_dt - 1e-7))
    h = (t_ev - t) / nsub
    for i in range(x.shape[0]):
        alpha = motor_lag_factor(h, vp[i, VP_TAU])
        ts = t
        for _ in range(nsub):
            gx, gy, gz = _gust_force(gusts, sp, i, ts)
            step_vehicle(x, i, vp, fcmd, h, alpha, model, gx, gy, gz)
            ts += h
    return nsub


@stage_kernel
def _consume_mocap(
    cs: np.ndarray,
    cp: np.ndarray,
    mring: np.ndarray,
    i: int,
    t: float,
    latency: float,
    k_written: int,
    ev: np.ndarray,
    evn: np.ndarray,
) -> None:
    """Deliver to the ground station every frame of body i that has arrived by t."""
    r = mring.shape[1]
    k = int(cs[i, CS_MNEXT])
    while k < k_written:
        slot = k % r
        ts = mring[i, slot, MR_T]
        if ts + latency > t + 1e-12:
            break
        if mring[i, slot, MR_VALID] > 0.5:
            consume_sample(
                cs,
                cp,
                i,
                ts,
                mring[i, slot, MR_P],
                mring[i, slot, MR_P + 1],
                mring[i, slot, MR_P + 2],
                mring[i, slot, MR_Q],
                mring[i, slot, MR_Q + 1],
                mring[i, slot, MR_Q + 2],
                mring[i, slot, MR_Q + 3],
                ev,
                evn,
            )
        k += 1
    cs[i, CS_MNEXT] = k


@stage_kernel
def _write_log(
    x: np.ndarray, cs: np.ndarray, sp: np.ndarray, log_t: np.ndarray, log: np.ndarray, k: int, t: float
) -> None:
    log_t[k] = t
    n = x.shape[0]
    for i in range(n):
        row = log[k, i]
        row[L_PHASE] = cs[i, CS_PHASE]
        for a in range(3):
            row[L_X + a] = x[i, X_PX + a]
            row[L_VX + a] = x[i, X_VX + a]
            row[L_P + a] = x[i, X_WX + a]
            row[L_XMEAS + a] = cs[i, CS_OWN + a]
            row[L_VXEST + a] = cs[i, CS_OWN + CH_OUT1 + a]
            row[L_XREF + a] = cs[i, CS_R + a]
            row[L_VXREF + a] = cs[i, CS_RV + a]
            row[L_AXFF + a] = cs[i, CS_RA + a]
            row[L_AXCMD + a] = cs[i, CS_ACC + a]
        phi, theta, psi = quat_to_euler(x[i, X_QW], x[i, X_QW + 1], x[i, X_QW + 2], x[i, X_QW + 3])
        row[L_ROLL] = phi
        row[L_ROLL + 1] = theta
        row[L_ROLL + 2] = psi
        cphi, cth, _ = quat_to_euler(cs[i, CS_CMD], cs[i, CS_CMD + 1], cs[i, CS_CMD + 2], cs[i, CS_CMD + 3])
        row[L_ROLLCMD] = cphi
        row[L_ROLLCMD + 1] = cth
        row[L_THRUST] = cs[i, CS_CMD + 4]
        row[L_ARMED] = sp[i, SP_ARMED]
        row[L_MAGE] = t - cs[i, CS_MTIME]
        row[L_SIGX] = cs[i, CS_SIGMA]
        row[L_SIGX + 1] = cs[i, CS_SIGMA + 1]
        row[L_GROUND] = x[i, X_GROUND]
        for a in range(4):
            row[L_F1 + a] = x[i, X_F1 + a]


@kernel
def advance(
    t_stop: float,
    integrate: IntegrateFn,
    capture: CaptureFn,
    consume: ConsumeFn,
    control: ControlFn,
    send_packet: SendFn,
    autopilot: AutopilotFn,
    write_log: WriteLogFn,
    x: np.ndarray,
    vp: np.ndarray,
    cp: np.ndarray,
    cs: np.ndarray,
    op: np.ndarray,
    sp: np.ndarray,
    fcmd: np.ndarray,
    mring: np.ndarray,
    lring: np.ndarray,
    lcount: np.ndarray,
    mnoise: np.ndarray,
    mmiss: np.ndarray,
    lloss: np.ndarray,
    gusts: np.ndarray,
    log_t: np.ndarray,
    log: np.ndarray,
    ev: np.ndarray,
    evn: np.ndarray,
    clock: np.ndarray,
    tnow: np.ndarray,
    gp: np.ndarray,
    mp: np.ndarray,
    tp: np.ndarray,
) -> None:
    """Advance the world to ``t_stop`` [s] (see :class:`World` for the arrays).

    The loop's stages come in as arguments (:func:`stages`, in that order) and are called
    through function pointers: this function then compiles without them and links none of
    their code, so it and each stage compile independently (``formflight.precompile``).
    The indirect calls cost 4-7 % of the loop at two vehicles, less with more (each call
    serves every vehicle); ``docs/performance.md`` has the measurements."""
    n = x.shape[0]
    dt = gp[GP_DT]
    fm, fc, fl, fa, flog = gp[GP_FM], gp[GP_FC], gp[GP_FL], gp[GP_FA], gp[GP_FLOG]
    mlat, llat = gp[GP_MLAT], gp[GP_LLAT]
    model = int(gp[GP_MODEL])
    inv_dt = 1.0 / dt
    t = tnow[0]
    eps = 1e-9
    # next instant of each event: k / f, recomputed only when that event fires
    t_m = clock[C_KM] / fm
    t_c = clock[C_KC] / fc
    t_l = clock[C_KL] / fl
    t_a = clock[C_KA] / fa
    t_g = clock[C_KLOG] / flog
    while t < t_stop - eps:
        t_ev = min(t_m, t_c, t_l, t_a, t_g, t_stop)
        if t_ev > t + eps:
            clock[C_NPHYS] += integrate(x, vp, fcmd, sp, gusts, t, t_ev, inv_dt, model)
        t = t_ev
        if t >= t_m - eps:
            capture(x, mring, clock[C_KM], t_m, mnoise, mmiss)
            clock[C_KM] += 1
            t_m = clock[C_KM] / fm
        if t >= t_c - eps:
            for i in range(n):
                consume(cs, cp, mring, i, t, mlat, clock[C_KM], ev, evn)
            control(cs, cp, tp, mp, t, 1.0 / fc, ev, evn)
            for i in range(n):
                out = (
                    x[i, X_PX] < gp[GP_ARENA]
                    or x[i, X_PX] > gp[GP_ARENA + 1]
                    or x[i, X_PX + 1] < gp[GP_ARENA + 2]
                    or x[i, X_PX + 1] > gp[GP_ARENA + 3]
                    or x[i, X_PX + 2] > gp[GP_ARENA + 5]
                )
                if out and sp[i, SP_OUTSIDE] < 0.5:
                    log_event(ev, evn, t, i, EV_ARENA_EXIT, x[i, X_PX + 2])
                sp[i, SP_OUTSIDE] = 1.0 if out else 0.0
            clock[C_KC] += 1
            t_c = clock[C_KC] / fc
        if t >= t_l - eps:
            send_packet(cs, CS_CMD, lring, lcount, clock[C_KL], t, llat, lloss)
            clock[C_KL] += 1
            t_l = clock[C_KL] / fl
        if t >= t_a - eps:
            autopilot(x, vp, op, sp, fcmd, lring, lcount, t, 1.0 / fa, ev, evn)
            clock[C_KA] += 1
            t_a = clock[C_KA] / fa
        if t >= t_g - eps:
            k = clock[C_NLOG]
            if k < log.shape[0]:
                write_log(x, cs, sp, log_t, log, k, t)
                clock[C_NLOG] = k + 1
            clock[C_KLOG] += 1
            t_g = clock[C_KLOG] / flog
    tnow[0] = t


def stages() -> tuple[IntegrateFn, CaptureFn, ConsumeFn, ControlFn, SendFn, AutopilotFn, WriteLogFn]:
    """The loop's stages in the order :func:`advance` takes them: physics, mocap capture,
    mocap delivery, control, link, autopilot, log."""
    return (_integrate, capture_frame, _consume_mocap, control_tick, send, autopilot_tick, _write_log)


def timed_advance(world: World, t_stop: float) -> float:
    """Advance and return the wall time spent in the compiled loop [s]."""
    t0 = time.perf_counter()
    world.advance(t_stop)
    return time.perf_counter() - t0


# ---------------------------------------------------------------------------------------
# building a world from a scenario, and running it
# ---------------------------------------------------------------------------------------


@dataclass
class RunInfo:
    """What a run needs besides the arrays: names, schedule and metric settings."""

    names: list[str]
    t_end: float
    t_form: float
    t_land: float
    settle_s: float
    ramp_s: float
    seed: int
    scenario: str


def schedule(sc: Scenario) -> np.ndarray:
    """Flight schedule (MP_* layout) from a scenario: arm, spin up, take off, join, formation
    for ``duration_s``, land at ``land_speed_m_s``."""
    m = sc.mission
    mp = np.zeros(MP_SIZE)
    mp[MP_T_ARM] = m.arm_s
    mp[MP_T_TAKEOFF] = m.arm_s + m.spinup_s
    mp[MP_TO_DUR] = m.takeoff_s
    mp[MP_T_JOIN] = mp[MP_T_TAKEOFF] + m.takeoff_s
    mp[MP_JOIN_DUR] = m.join_s
    mp[MP_T_FORM] = mp[MP_T_JOIN] + m.join_s
    mp[MP_FORM_DUR] = sc.duration_s
    mp[MP_T_LAND] = mp[MP_T_FORM] + sc.duration_s
    mp[MP_LAND_DEPTH] = 0.15
    mp[MP_LAND_SPEED] = m.land_speed_m_s
    top = max([sc.leader_height] + [sc.follower_height(k) for k in range(len(sc.followers))])
    # the longest landing: the min-jerk part from the highest vehicle, then the final part
    first = max(top - min(top, LAND_FINAL_Z_M), 0.0) / m.land_speed_m_s
    mp[MP_LAND_DUR] = max(first, 0.5) + (min(top, LAND_FINAL_Z_M) + mp[MP_LAND_DEPTH]) / LAND_FINAL_SPEED_M_S
    mp[MP_IDLE_FRAC] = m.idle_thrust_frac
    return mp


def _gust_events(d: Disturbance, t_end: float, rng: np.random.Generator, max_events: int) -> np.ndarray:
    """1-cosine gust events (t0, duration, fx, fy, fz) for one vehicle: Poisson arrivals,
    horizontal direction uniform, peak force ``gust_peak_n``; never overlapping."""
    out = np.zeros((max_events, 5))
    out[:, 0] = np.inf
    if d.gust_rate_per_s <= 0.0 or d.gust_peak_n <= 0.0:
        return out
    t, k = 0.0, 0
    while k < max_events:
        t += rng.exponential(1.0 / d.gust_rate_per_s)
        if t >= t_end:
            break
        ang = rng.uniform(0.0, 2.0 * math.pi)
        out[k] = (t, d.gust_duration_s, d.gust_peak_n * math.cos(ang), d.gust_peak_n * math.sin(ang), 0.0)
        t += d.gust_duration_s
        k += 1
    return out


@dataclass
class Setup:
    """Everything a scenario fixes before any randomness: vehicles, controller, autopilot,
    schedule, path and pads. Shared by the simulator, the SITL lab and the ground station.

    Shapes: ``vp`` (N, VP_SIZE), ``cp`` (N, CP_SIZE), ``op`` (N, OP_SIZE), ``mp`` (MP_SIZE,),
    ``tp`` path array, ``pads`` (N, 2) [m].
    """

    names: list[str]
    params: list[VehicleParams]
    model: int
    vp: np.ndarray
    cp: np.ndarray
    op: np.ndarray
    mp: np.ndarray
    tp: np.ndarray
    pads: np.ndarray

    @property
    def t_end(self) -> float:
        """End of a whole session: landing plus 2 s [s]."""
        return float(self.mp[MP_T_LAND] + self.mp[MP_LAND_DUR] + 2.0)


def run_info(sc: Scenario, st: Setup, seed: int) -> RunInfo:
    """Names, schedule and metric settings of a run of ``sc`` (simulated or flown)."""
    return RunInfo(
        names=st.names,
        t_end=st.t_end,
        t_form=float(st.mp[MP_T_FORM]),
        t_land=float(st.mp[MP_T_LAND]),
        settle_s=sc.settle_s,
        ramp_s=sc.ramp_s,
        seed=seed,
        scenario=sc.name,
    )


def setup(sc: Scenario) -> Setup:
    """Build the deterministic arrays of a scenario (see :class:`Setup`)."""
    names = sc.names
    n = len(names)
    mp = schedule(sc)
    # vehicles
    base = sc.vehicle.model_dump()
    model = MODEL_PAPER if base.pop("model") == "paper" else MODEL_FULL
    params = []
    for name in names:
        d = dict(base)
        if name in sc.vehicles:
            d.update({k: v for k, v in sc.vehicles[name].model_dump().items() if v is not None})
        dist = sc.disturbances.get(name, sc.disturbance)
        params.append(
            VehicleParams(**d, disturbance_force_n=dist.force_n, disturbance_torque_nm=dist.torque_nm)
        )
    vp = pack_vehicles(params)

    # controller
    c = sc.control
    cp = np.zeros((n, CP_SIZE))
    pads = sc.pads()
    w = sc.weights
    for i in range(n):
        cp[i, CP_KP], cp[i, CP_KI], cp[i, CP_KD], cp[i, CP_KDP], cp[i, CP_KDV] = (
            c.kp,
            c.ki,
            c.kd,
            c.kdp,
            c.kdv,
        )
        cp[i, CP_C], cp[i, CP_K], cp[i, CP_DELTA], cp[i, CP_SMC] = c.c, c.k_smc, c.delta, SMC_NAMES[c.smc]
        cp[i, CP_ILIM] = c.i_limit_m_s2
        cp[i, CP_KPZ], cp[i, CP_KIZ], cp[i, CP_KDZ], cp[i, CP_ILIMZ] = (
            c.kp_z,
            c.ki_z,
            c.kd_z,
            c.i_limit_z_m_s2,
        )
        cp[i, CP_TILT] = math.radians(c.tilt_max_deg)
        cp[i, CP_AZMIN], cp[i, CP_AZMAX] = c.az_min_m_s2, c.az_max_m_s2
        cp[i, CP_MASS], cp[i, CP_G] = params[i].mass_kg, params[i].gravity_m_s2
        cp[i, CP_YAW] = math.radians(c.yaw_deg)
        cp[i, CP_VMODE] = FILTER_NAMES[c.velocity_filter]
        cp[i, CP_VTARGET] = TARGET_NAMES[c.filter_target]
        cp[i, CP_L1 : CP_L1 + 3] = w
        cp[i, CP_FF] = FF_NAMES[c.feedforward]
        cp[i, CP_GEOM] = GEOMETRY_NAMES[sc.formation.geometry]
        cp[i, CP_RHOMIN], cp[i, CP_RHOMAX] = sc.formation.rho_min_m, sc.formation.rho_max_m
        cp[i, CP_PADX], cp[i, CP_PADY] = pads[i]
        if i == 0:
            cp[i, CP_ROLE] = ROLE_LEADER
            cp[i, CP_HEIGHT] = sc.leader_height
        else:
            f = sc.followers[i - 1]
            cp[i, CP_ROLE] = ROLE_FOLLOWER
            cp[i, CP_ALPHA] = math.radians(f.angle_deg)
            cp[i, CP_DLF] = sc.d_lc + f.distance_m
            cp[i, CP_HEIGHT] = sc.follower_height(i - 1)

    ap = sc.autopilot.model_dump()
    op = pack_autopilot([AutopilotParams(**ap) for _ in range(n)])

    return Setup(
        names=names, params=params, model=model, vp=vp, cp=cp, op=op, mp=mp, tp=sc.pack_path(), pads=pads
    )


def build_world(sc: Scenario, seed: int | None = None, log_hz: float | None = None) -> tuple[World, RunInfo]:
    """Turn a validated scenario into a :class:`World` ready to :meth:`World.advance`.

    Randomness: one ``SeedSequence(seed)`` spawns independent streams for mocap noise,
    occlusions, link loss and gusts, so a change to one (say, the link) leaves the others'
    draws identical, and every variant of a study sees the same noise for the same seed.
    """

    begin()  # on a cold cache, a helper process starts compiling the loop's kernels
    seed = sc.seed if seed is None else int(seed)
    st = setup(sc)
    names, n, mp, vp, cp, op, pads, model = (
        st.names,
        len(st.names),
        st.mp,
        st.vp,
        st.cp,
        st.op,
        st.pads,
        st.model,
    )
    t_end = st.t_end
    c = sc.control
    mcfg = MocapConfig(
        rate_hz=sc.mocap.rate_hz or sc.rates.mocap_hz,
        noise_m=sc.mocap.noise_m,
        noise_deg=sc.mocap.noise_deg,
        latency_s=sc.mocap.latency_s,
        dropout_rate_per_s=sc.mocap.dropout_rate_per_s,
        dropout_mean_s=sc.mocap.dropout_mean_s,
    )
    lcfg = LinkConfig(rate_hz=sc.link.rate_hz, latency_s=sc.link.latency_s, loss=sc.link.loss)
    ss = np.random.SeedSequence(seed)
    s_mocap, s_link, s_gust = (np.random.default_rng(s) for s in ss.spawn(3))
    n_frames = int(math.ceil(t_end * mcfg.rate_hz)) + 2
    mnoise, mmiss = generate_noise(mcfg, n_frames, n, s_mocap)
    lloss = generate_loss(lcfg, int(math.ceil(t_end * lcfg.rate_hz)) + 2, n, s_link)
    max_g = 1 + int(
        max([d.gust_rate_per_s for d in [sc.disturbance, *sc.disturbances.values()]]) * t_end * 2 + 8
    )
    gusts = np.stack(
        [_gust_events(sc.disturbances.get(name, sc.disturbance), t_end, s_gust, max_g) for name in names]
    )

    gp = np.zeros(GP_SIZE)
    gp[GP_DT] = 1.0 / sc.rates.physics_hz
    gp[GP_FM], gp[GP_FC], gp[GP_FL], gp[GP_FA] = (
        mcfg.rate_hz,
        sc.rates.control_hz,
        lcfg.rate_hz,
        sc.rates.autopilot_hz,
    )
    gp[GP_FLOG] = log_hz or sc.rates.log_hz
    gp[GP_MLAT], gp[GP_LLAT], gp[GP_MODEL] = mcfg.latency_s, lcfg.latency_s, model
    a = sc.arena
    gp[GP_ARENA : GP_ARENA + 6] = (*a.x_m, *a.y_m, *a.z_m)

    x0 = np.zeros((n, X_SIZE))
    yaw = math.radians(c.yaw_deg)
    for i in range(n):
        x0[i, X_PX], x0[i, X_PX + 1] = pads[i]
        x0[i, X_QW], x0[i, X_QW + 3] = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
        x0[i, X_GROUND] = 1.0
    log_len = int(math.ceil(t_end * gp[GP_FLOG])) + 2
    world = new_world(
        n,
        x0=x0,
        vp=vp,
        cp=cp,
        op=op,
        gp=gp,
        mp=mp,
        tp=sc.pack_path(),
        mnoise=mnoise,
        mmiss=mmiss,
        lloss=lloss,
        gusts=gusts,
        mocap_ring=mocap_ring(mcfg, sc.rates.control_hz),
        link_ring=link_ring(lcfg),
        log_len=log_len,
    )
    info = run_info(sc, st, seed)
    return world, info


@dataclass
class SimResult:
    """A finished run: its log, info, timing and the world's final arrays.

    ``wall_s`` is the compiled loop alone; ``prepare_s`` the one-off compile (or cache load)
    before it."""

    log: FlightLog
    info: RunInfo
    prepare_s: float  # compiling or loading the compiled loop (not in wall_s)
    wall_s: float
    sim_s: float
    physics_steps: int
    world: World

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second of the compiled loop."""
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.inf


def events_of(world: World, names: list[str]) -> list[tuple[float, str, str, float | str]]:
    """The world's event table as (t, vehicle, event name, value) rows."""
    out = []
    for k in range(min(int(world.evn[0]), world.ev.shape[0])):
        t, v, code, val = world.ev[k]
        code = int(code)
        name = EVENT_NAMES.get(code, str(code))
        value: float | str = val
        if code == EV_PHASE:
            value = PHASE_NAMES[int(val)]
        out.append((float(t), names[int(v)], name, value))
    return out


def simulate(
    sc: Scenario,
    seed: int | None = None,
    *,
    log_hz: float | None = None,
    progress: Callable[[float, float], None] | None = None,
    chunk_s: float = 10.0,
) -> SimResult:
    """Run a scenario to the end of its landing.

    Args:
        sc: a validated :class:`~formflight.scenario.Scenario`.
        seed: overrides ``sc.seed``.
        log_hz: log decimation (default ``sc.rates.log_hz``).
        progress: optional callable(sim_time_done [s], sim_time_total [s]).
        chunk_s: simulated seconds per compiled call (progress granularity).

    Returns:
        :class:`SimResult`; ``wall_s`` counts only the compiled loop.
    """
    world, info = build_world(sc, seed, log_hz)
    # compile, or load the compiled code from the disk cache, outside the timed loop
    t0 = time.perf_counter()
    world.advance(0.0)
    prepare = time.perf_counter() - t0
    wall = 0.0
    t = 0.0
    while t < info.t_end - 1e-9:
        t = min(info.t_end, t + chunk_s)
        wall += timed_advance(world, t)
        if progress is not None:
            progress(t, info.t_end)
    log = log_of(world, info, sc)
    return SimResult(
        log=log,
        info=info,
        prepare_s=prepare,
        wall_s=wall,
        sim_s=info.t_end,
        physics_steps=int(world.clock[C_NPHYS]),
        world=world,
    )


def log_of(world: World, info: RunInfo, sc: Scenario) -> FlightLog:
    """The run's log as a :class:`~formflight.log.FlightLog` (views of the world's arrays)."""
    n = int(world.clock[C_NLOG])
    return FlightLog(
        names=info.names,
        t=world.log_t[:n],
        data=world.log[:n],
        events=events_of(world, info.names),
        meta=run_meta(sc, info),
    )


def run_meta(sc: Scenario, info: RunInfo) -> dict:
    """Metadata that metrics and plots need from a run (also stored in the log)."""
    return {
        "scenario": sc.name,
        "seed": info.seed,
        "duration_s": sc.duration_s,
        "t_form": info.t_form,
        "t_land": info.t_land,
        "settle_s": info.settle_s,
        "ramp_s": info.ramp_s,
        "d_lc": sc.d_lc,
        "geometry": sc.formation.geometry,
        "rho_min": sc.formation.rho_min_m,
        "rho_max": sc.formation.rho_max_m,
        "min_separation_m": sc.formation.min_separation_m,
        "followers": [
            {"name": f.name, "angle_deg": f.angle_deg, "distance_m": f.distance_m} for f in sc.followers
        ],
        "arena": {"x": list(sc.arena.x_m), "y": list(sc.arena.y_m), "z": list(sc.arena.z_m)},
    }


@kernel
def advance_vehicles(
    t_stop: float,
    x: np.ndarray,
    vp: np.ndarray,
    op: np.ndarray,
    sp: np.ndarray,
    fcmd: np.ndarray,
    lring: np.ndarray,
    lcount: np.ndarray,
    gusts: np.ndarray,
    ev: np.ndarray,
    evn: np.ndarray,
    clock: np.ndarray,
    tnow: np.ndarray,
    gp: np.ndarray,
) -> None:
    """Vehicles only (physics + autopilot), for the software-in-the-loop lab: setpoints come
    from outside through ``lring`` (see :func:`push_setpoint`). Same clock rules as
    :func:`advance`."""
    dt = gp[GP_DT]
    fa = gp[GP_FA]
    model = int(gp[GP_MODEL])
    t = tnow[0]
    eps = 1e-9
    t_a = clock[C_KA] / fa
    while t < t_stop - eps:
        t_ev = min(t_a, t_stop)
        if t_ev > t + eps:
            clock[C_NPHYS] += _integrate(x, vp, fcmd, sp, gusts, t, t_ev, 1.0 / dt, model)
        t = t_ev
        if t >= t_a - eps:
            autopilot_tick(x, vp, op, sp, fcmd, lring, lcount, t, 1.0 / fa, ev, evn)
            clock[C_KA] += 1
            t_a = clock[C_KA] / fa
    tnow[0] = t


def push_setpoint(
    lring: np.ndarray,
    lcount: np.ndarray,
    i: int,
    t_arrival: float,
    q: Sequence[float],
    thrust_n: float,
    armed: bool,
) -> None:
    """Hand vehicle ``i``'s autopilot a setpoint (quaternion body FLU -> ENU, thrust [N])."""
    r = lring.shape[1]
    slot = int(lcount[i, 0]) % r
    lring[i, slot, 0] = t_arrival
    lring[i, slot, 1:5] = q
    lring[i, slot, 5] = thrust_n
    lring[i, slot, 6] = 1.0 if armed else 0.0
    lcount[i, 0] += 1
