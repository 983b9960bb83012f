"""The compiled loop: vehicles + simulated Vicon + simulated radio + the ground-station
controller, advanced on one event clock, over the arrays of a :class:`World`.

Rates are independent (none has to divide another): physics steps of at most
``physics_hz^-1`` are cut to land exactly on the next event (mocap frame, control tick,
link packet, autopilot tick, log tick), so every event happens at its own exact time.
Order at a shared instant: mocap capture, ground-station control, link send, autopilot,
log.

The whole loop is compiled: :func:`advance` over arrays with the vehicle as leading axis,
calling its compiled stages (:func:`stages`) through function pointers; it can be called
in chunks (progress bars, live use) because all state lives in the arrays of a
:class:`World`.

On a cold cache the loop and its stages are compiled on two processes, each stage by
whichever gets to it first (:mod:`formflight.precompile`; :func:`compile_stage`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import _jit, aot, precompile
from .._jit import inline_kernel, kernel, stage_kernel
from ..command import CMD
from ..events import EV_ARENA_EXIT, log_event
from ..ground.law import law_command, law_flies
from ..ground.mission import (
    CS,
    avoids,
    consume_sample,
    control_tick_avoiding,
    control_tick_for,
    controller_log_row,
)
from ..ground.safety import RULE_ARENA, SF, act, decisions, fence_rule, judge, log_onsets, safety_params
from ..interfaces.link.simulated import LC, LR, send
from ..interfaces.mocap.simulated import MR, capture_frame
from ..log import LOG
from ..vehicle.airframe import VP, motor_lag_factor
from ..vehicle.autopilot import SP, autopilot_events, autopilot_tick
from ..vehicle.dynamics import X, quat_to_euler, step_vehicle
from .state import CLK, GP, GU, State

if TYPE_CHECKING:
    _A = np.ndarray
    #: the stages' signatures, as :func:`advance` calls them (see :func:`stages`)
    IntegrateFn = Callable[[_A, _A, _A, _A, _A, float, float, float, int], int]
    CaptureFn = Callable[[_A, _A, int, float, _A, _A], None]
    ConsumeFn = Callable[[_A, _A, _A, int, float, float, int, _A, _A], None]
    ControlFn = Callable[[_A, _A, _A, _A, float, float, _A, _A], None]
    SendFn = Callable[[_A, int, _A, _A, int, float, float, _A], None]
    AutopilotFn = Callable[[_A, _A, _A, _A, _A, _A, _A, float, float], int]
    WriteLogFn = Callable[[_A, _A, _A, _A, _A, int, float], None]
    SafetyFn = Callable[[_A, _A, float], int]


@dataclass
class World:
    """All arrays of one simulated run (see the module docstrings for each layout).

    Shapes: ``x`` (N, X.SIZE) true states; ``vp`` (N, VP.SIZE); ``cp`` (N, CP.SIZE);
    ``cs`` (N, CS.SIZE); ``op`` (N, OP.SIZE); ``sp`` (N, SP.SIZE); ``fcmd`` (N, 4) [N];
    ``mring`` (N, R, MR.SIZE); ``lring`` (N, R, LR.SIZE); ``lcount`` (N, 2) int64;
    ``mnoise`` (K_m, N, 6); ``mmiss`` (K_m, N) uint8; ``lloss`` (K_l, N) uint8;
    ``gusts`` (N, G, 5) = (t0, duration, fx, fy, fz); ``log_t`` (L,), ``log`` (L, N, LOG.SIZE);
    ``ev`` (E, 4), ``evn`` (1,) int64; ``clock`` (CLK.SIZE,) int64; ``tnow`` (1,) [s];
    ``gp`` world parameters, ``mp`` schedule, ``tp`` leader path; ``sf`` (SF.SIZE,) the
    safety rules' thresholds (:mod:`formflight.ground.safety`).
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
    sf: np.ndarray
    #: a user's formation law (``control.law``, :mod:`formflight.ground.law`), or None: the
    #: station's own law. A law's world runs the control stage :func:`control_with_law`
    law: Any = None

    def advance(self, t_stop: float) -> None:
        """Run the compiled loop until simulated time ``t_stop`` [s]: the ahead-of-time
        module's loop when there is one for this world (:func:`ahead_of_time`), else the
        JIT's."""
        arrays = tuple(getattr(self, f) for f in WORLD_FIELDS)
        avoiding = avoids(self.cp)
        if self.law is None:
            fast = ahead_of_time(avoiding)
            if fast is not None and fast[1](arrays):
                fast[0](float(t_stop), *arrays)
                return
        compiled_advance(self)(t_stop, *_jit_stages(self.law, avoiding), *arrays)


#: the World's arrays in the order :func:`advance` takes them (after the stages)
WORLD_FIELDS = tuple(f for f in World.__dataclass_fields__ if f != "law")


def new_world(
    state: State,
    *,
    vp: np.ndarray,
    cp: np.ndarray,
    op: np.ndarray,
    gp: np.ndarray,
    mp: np.ndarray,
    tp: np.ndarray,
    sf: np.ndarray,
    mnoise: np.ndarray,
    mmiss: np.ndarray,
    lloss: np.ndarray,
    mocap_ring: int,
    log_len: int,
    law: Any = None,
    reuse_log: bool = False,
) -> World:
    """A simulated run: the run's ``state`` (:func:`formflight.worlds.state.new_state`), its
    parameters and randomness, and what only the simulator has: the mocap ring of
    ``mocap_ring`` samples per vehicle and a log of ``log_len`` rows.

    With ``reuse_log`` the log is this thread's scratch log (:func:`scratch_log`): for a run
    whose log is dropped before the thread's next run (a sweep's), it saves zeroing and
    mapping a fresh log (about 1 ms of a 60 s paper run)."""
    n = state.x.shape[0]
    return World(
        x=state.x,
        vp=vp,
        cp=cp,
        cs=state.cs,
        op=op,
        sp=state.sp,
        fcmd=state.fcmd,
        mring=np.zeros((n, mocap_ring, MR.SIZE)),
        lring=state.lring,
        lcount=state.lcount,
        mnoise=mnoise,
        mmiss=mmiss,
        lloss=lloss,
        gusts=state.gusts,
        log_t=np.zeros(log_len),
        log=scratch_log((log_len, n, LOG.SIZE)) if reuse_log else _touched((log_len, n, LOG.SIZE)),
        ev=state.ev,
        evn=state.evn,
        clock=state.clock,
        tnow=state.tnow,
        gp=gp,
        mp=mp,
        tp=tp,
        sf=sf,
        law=law,
    )


_scratch = threading.local()


def scratch_log(shape: tuple[int, ...]) -> np.ndarray:
    """A C-contiguous float64 array of ``shape`` on this thread's one scratch buffer (grown
    when a run needs more): the same memory for each of the thread's runs, so the next call
    overwrites the last one's array. Its contents are left as they are: the loop writes every
    field of each row it logs (``tests/test_loop.py`` checks this), and a log is read only up
    to the rows written (``clock[CLK.NLOG]``)."""
    size = math.prod(shape)
    buf = getattr(_scratch, "log", None)
    if buf is None or buf.size < size:
        buf = _scratch.log = _touched((size,))
    return buf[:size].reshape(shape)


def _touched(shape: tuple[int, ...]) -> np.ndarray:
    """A zeroed array whose pages are already mapped (``np.zeros`` maps them lazily, so the
    first write of each page would otherwise fault inside the timed loop)."""
    a = np.empty(shape)
    a.fill(0.0)
    return a


@inline_kernel
def _gust_force(gusts: np.ndarray, sp: np.ndarray, i: int, t: float) -> tuple[float, float, float]:
    """World-frame gust force on vehicle i at time t [N]: 1-cosine pulses, one at a time."""
    g = int(sp[i, SP.GUST])
    ng = gusts.shape[1]
    while g < ng and t > gusts[i, g, GU.T0] + gusts[i, g, GU.DURATION]:
        g += 1
    sp[i, SP.GUST] = g
    if g >= ng or t < gusts[i, g, GU.T0] or gusts[i, g, GU.DURATION] <= 0.0:
        return 0.0, 0.0, 0.0
    s = 0.5 * (1.0 - math.cos(2.0 * math.pi * (t - gusts[i, g, GU.T0]) / gusts[i, g, GU.DURATION]))
    return s * gusts[i, g, GU.F], s * gusts[i, g, GU.F + 1], s * gusts[i, g, GU.F + 2]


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
        alpha = motor_lag_factor(h, vp[i, VP.TAU])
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
    k = int(cs[i, CS.MNEXT])
    # no ``break`` (see formflight.interfaces.link.simulated.receive)
    while k < k_written and not mring[i, k % r, MR.T] + latency > t + 1e-12:
        slot = k % r
        ts = mring[i, slot, MR.T]
        if mring[i, slot, MR.VALID] > 0.5:
            consume_sample(
                cs,
                cp,
                i,
                ts,
                mring[i, slot, MR.P],
                mring[i, slot, MR.P + 1],
                mring[i, slot, MR.P + 2],
                mring[i, slot, MR.Q],
                mring[i, slot, MR.Q + 1],
                mring[i, slot, MR.Q + 2],
                mring[i, slot, MR.Q + 3],
                ev,
                evn,
            )
        k += 1
    cs[i, CS.MNEXT] = k


@stage_kernel
def _write_log(
    x: np.ndarray, cs: np.ndarray, sp: np.ndarray, log_t: np.ndarray, log: np.ndarray, k: int, t: float
) -> None:
    log_t[k] = t
    n = x.shape[0]
    for i in range(n):
        row = log[k, i]
        controller_log_row(cs, i, t, row)  # what the ground station knows; then the truth
        for a in range(3):
            row[LOG.X + a] = x[i, X.P + a]
            row[LOG.V + a] = x[i, X.V + a]
            row[LOG.RATE + a] = x[i, X.W + a]
        phi, theta, psi = quat_to_euler(x[i, X.Q], x[i, X.Q + 1], x[i, X.Q + 2], x[i, X.Q + 3])
        row[LOG.ATT] = phi
        row[LOG.ATT + 1] = theta
        row[LOG.ATT + 2] = psi
        row[LOG.ARMED] = sp[i, SP.ARMED]
        row[LOG.GROUND] = x[i, X.GROUND]
        for a in range(4):
            row[LOG.F + a] = x[i, X.F + a]


@inline_kernel
def _first_instants(
    clock: np.ndarray, fm: float, fc: float, fl: float, fa: float, flog: float
) -> tuple[float, float, float, float, float]:
    """The next instant [s] of each event of :func:`advance` (mocap frame, control tick, link
    packet, autopilot tick, log tick) from the event counts in ``clock`` (CLK.SIZE,) and
    the rates [Hz]: count / rate."""
    return (
        clock[CLK.KM] / fm,
        clock[CLK.KC] / fc,
        clock[CLK.KL] / fl,
        clock[CLK.KA] / fa,
        clock[CLK.KLOG] / flog,
    )


@inline_kernel
def _next_at(clock: np.ndarray, k: int, f: float) -> float:
    """One more event of count ``clock[k]`` (``CLK.KM``, ``CLK.KC``, ...) done: the instant
    of the next one [s] at rate ``f`` [Hz]."""
    clock[k] += 1
    return clock[k] / f


@inline_kernel
def _arena_exits(
    x: np.ndarray, sp: np.ndarray, sft: tuple[float, ...], t: float, ev: np.ndarray, evn: np.ndarray
) -> None:
    """The truth leaving the arena, at a control tick at t [s]: the one fence test
    (:func:`formflight.ground.safety.fence_rule`, ``sft``: its thresholds) on the true
    positions ``x[:, X.P]`` [m; world]; an ``arena_exit`` event (value: the height [m]) when
    a vehicle leaves, and ``sp[:, SP.OUTSIDE]`` kept (1: outside)."""
    for i in range(x.shape[0]):
        rule, _ = fence_rule(sft, x[i, X.P], x[i, X.P + 1], x[i, X.P + 2])
        out = rule == RULE_ARENA
        if out and sp[i, SP.OUTSIDE] < 0.5:
            log_event(ev, evn, t, i, EV_ARENA_EXIT, x[i, X.P + 2])
        sp[i, SP.OUTSIDE] = 1.0 if out else 0.0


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
    safety: SafetyFn,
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
    sf: np.ndarray,
) -> None:
    """Advance the world to ``t_stop`` [s] (see :class:`World` for the arrays).

    The loop's stages come in as arguments (:func:`stages`, in that order) and are called
    through function pointers: this function then compiles without them and links none of
    their code, so it and each stage compile independently (``formflight.precompile``).
    The indirect calls cost 4-7 % of the loop at two vehicles, less with more (each call
    serves every vehicle); ``docs/performance.md`` has the measurements."""
    sft = safety_params(sf)  # the fence, by value (no array to count references of)
    fm, fc, fl, fa, flog = gp[GP.FM], gp[GP.FC], gp[GP.FL], gp[GP.FA], gp[GP.FLOG]
    mlat, llat, model, inv_dt = gp[GP.MLAT], gp[GP.LLAT], int(gp[GP.MODEL]), 1.0 / gp[GP.DT]
    t = tnow[0]
    eps = 1e-9
    # next instant of each event: k / f, recomputed only when that event fires (_next_at)
    t_m, t_c, t_l, t_a, t_g = _first_instants(clock, fm, fc, fl, fa, flog)
    while t < t_stop - eps:
        t_ev = min(t_m, t_c, t_l, t_a, t_g, t_stop)
        if t_ev > t + eps:
            clock[CLK.NPHYS] += integrate(x, vp, fcmd, sp, gusts, t, t_ev, inv_dt, model)
        t = t_ev
        if t >= t_m - eps:
            capture(x, mring, clock[CLK.KM], t_m, mnoise, mmiss)
            t_m = _next_at(clock, CLK.KM, fm)
        if t >= t_c - eps:
            for i in range(x.shape[0]):
                consume(cs, cp, mring, i, t, mlat, clock[CLK.KM], ev, evn)
            if safety(cs, sf, t):  # the safety rules, before control as in the station
                log_onsets(cs, t, ev, evn)
            control(cs, cp, tp, mp, t, 1.0 / fc, ev, evn)
            _arena_exits(x, sp, sft, t, ev, evn)
            t_c = _next_at(clock, CLK.KC, fc)
        if t >= t_l - eps:
            send_packet(cs, CS.CMD, lring, lcount, clock[CLK.KL], t, llat, lloss)
            t_l = _next_at(clock, CLK.KL, fl)
        if t >= t_a - eps:
            if autopilot(x, vp, op, sp, fcmd, lring, lcount, t, 1.0 / fa):
                autopilot_events(sp, t, ev, evn)
            t_a = _next_at(clock, CLK.KA, fa)
        if t >= t_g - eps:
            k = clock[CLK.NLOG]
            if k < log.shape[0]:
                write_log(x, cs, sp, log_t, log, k, t)
                clock[CLK.NLOG] = k + 1
            t_g = _next_at(clock, CLK.KLOG, flog)
    tnow[0] = t


@stage_kernel
def _safety(cs: np.ndarray, sf: np.ndarray, t: float) -> int:
    """The safety rules at a control tick (:mod:`formflight.ground.safety`): ``judge``, and,
    with ``SF.ACT``, while a rule holds, its ``decisions`` applied to the controller's
    forced phases (``act``); returns 1 when any vehicle's rules changed
    (the loop then logs the onsets). A stage of its own, called through a pointer as the
    others are, so that it compiles apart from :func:`advance` (on the helper process on a
    cold cache): inlined into advance the rules made its compile several seconds longer. It
    takes two arrays only and calls nothing with array arguments, so the call costs little
    at every control tick."""
    sft = safety_params(sf)  # by value into the rules (no array to count references of)
    changed, holds = judge(cs, sft, t)
    if holds and sft[SF.ACT] > 0.5:
        actions, _, _ = decisions(cs, sft, 0)  # no e-stop in a simulation
        act(cs, actions)
    return 1 if changed else 0


def stages(
    law: Any = None,
    avoiding: bool = False,
) -> tuple[IntegrateFn, CaptureFn, ConsumeFn, ControlFn, SendFn, AutopilotFn, WriteLogFn, SafetyFn]:
    """The loop's stages in the order :func:`advance` takes them: physics, mocap capture,
    mocap delivery, control, link, autopilot, log, safety. The control stage is the control
    tick with the avoidance filter's code when some vehicle filters (``avoiding``,
    :func:`formflight.ground.mission.control_tick_for`); with a user's ``law`` it is
    :func:`control_with_law` of it (the same signature: the loop is the same)."""
    return (
        _integrate,
        capture_frame,
        _consume_mocap,
        control_tick_for(avoiding) if law is None else control_with_law(law, avoiding),
        send,
        autopilot_tick,
        _write_log,
        _safety,
    )


def _jit_stages(law: Any = None, avoiding: bool = False) -> tuple:
    """:func:`stages` as numba dispatchers (numba imported): what the JIT's loop takes."""
    return tuple(_jit.dispatcher(s) for s in stages(law, avoiding))


#: per law (by id) and filter: its control stage, and the law itself (kept alive with its id)
_with_law: dict[tuple[int, bool], tuple[Any, Any]] = {}
_with_law_lock = threading.Lock()


def control_with_law(law: Any, avoiding: bool = False) -> Any:
    """The control stage of a world with a user's formation law (:mod:`formflight.ground.law`):
    the station's control tick (with the avoidance filter's code when ``avoiding``), then the
    law for the followers in formation, through the same filter and limits (``law_command``).
    Compiled once per law, filter choice and process, for the control stage's signature, so
    :func:`advance` takes it as it takes :func:`control_tick` (an extra pointer argument of
    the loop, measured, cost the paper scenario 1-2 %). Not cached on disk: it holds the
    law."""
    with _with_law_lock:
        known = _with_law.get((id(law), avoiding))
        if known is not None:
            return known[0]
        tick = _jit.dispatcher(control_tick_for(avoiding))  # a user's law compiles on the JIT

        def control(
            cs: np.ndarray,
            cp: np.ndarray,
            tp: np.ndarray,
            mp: np.ndarray,
            t: float,
            dt: float,
            ev: np.ndarray,
            evn: np.ndarray,
        ) -> None:
            tick(cs, cp, tp, mp, t, dt, ev, evn)
            for i in range(cs.shape[0]):
                if law_flies(cs, cp, i):
                    ax, ay, az = law(cs, cp, i, t, dt)
                    law_command(cs, cp, i, ax, ay, az)

        from numba import njit

        stage = njit(nogil=True, error_model="numpy")(control)  # the kernels' options, uncached
        stage.compile(signatures(type_world())["control_tick"][1])  # type: ignore[arg-type]
        _with_law[(id(law), avoiding)] = (stage, law)
        return stage


def timed_advance(world: World, t_stop: float) -> float:
    """Advance and return the wall time spent in the compiled loop [s]."""
    t0 = time.perf_counter()
    world.advance(t_stop)
    return time.perf_counter() - t0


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
    dt = gp[GP.DT]
    fa = gp[GP.FA]
    model = int(gp[GP.MODEL])
    t = tnow[0]
    eps = 1e-9
    t_a = clock[CLK.KA] / fa
    while t < t_stop - eps:
        t_ev = min(t_a, t_stop)
        if t_ev > t + eps:
            clock[CLK.NPHYS] += _integrate(x, vp, fcmd, sp, gusts, t, t_ev, 1.0 / dt, model)
        t = t_ev
        if t >= t_a - eps:
            if autopilot_tick(x, vp, op, sp, fcmd, lring, lcount, t, 1.0 / fa):
                autopilot_events(sp, t, ev, evn)
            clock[CLK.KA] += 1
            t_a = clock[CLK.KA] / fa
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
    slot = int(lcount[i, LC.SENT]) % r
    lring[i, slot, LR.T] = t_arrival
    lring[i, slot, LR.CMD + CMD.Q : LR.CMD + CMD.Q + 4] = q
    lring[i, slot, LR.CMD + CMD.THRUST] = thrust_n
    lring[i, slot, LR.CMD + CMD.ARMED] = 1.0 if armed else 0.0
    lcount[i, LC.SENT] += 1


# ---------------------------------------------------------------------------------------
# compiling the loop (on two processes on a cold cache, formflight.precompile)
# ---------------------------------------------------------------------------------------

#: dtype and number of dimensions of every :class:`World` array: all the
#: helper needs to know to compile for any scenario (tests check it against built worlds)
WORLD_TYPES = {
    **dict.fromkeys(("x", "vp", "cp", "cs", "op", "sp", "fcmd", "ev"), ("f8", 2)),
    **dict.fromkeys(("mring", "lring", "mnoise", "gusts", "log"), ("f8", 3)),
    **dict.fromkeys(("log_t", "tnow", "gp", "mp", "tp", "sf"), ("f8", 1)),
    **dict.fromkeys(("evn", "clock"), ("i8", 1)),
    "lcount": ("i8", 2),
    "mmiss": ("u1", 2),
    "lloss": ("u1", 2),
}


def signatures(w: World) -> dict[str, tuple]:
    """Each stage of :func:`advance` (in the order it takes them), with the
    signature it is called with (the arrays of world ``w``; floats; int64 indices and
    counters) as a ``(function, numba signature)`` pair."""
    from numba import typeof, types

    t = typeof
    f8, i8, none = types.float64, types.int64, types.none
    args = {
        "_integrate": (i8, (t(w.x), t(w.vp), t(w.fcmd), t(w.sp), t(w.gusts), f8, f8, f8, i8)),
        "capture_frame": (none, (t(w.x), t(w.mring), i8, f8, t(w.mnoise), t(w.mmiss))),
        "_consume_mocap": (none, (t(w.cs), t(w.cp), t(w.mring), i8, f8, f8, i8, t(w.ev), t(w.evn))),
        "control_tick": (none, (t(w.cs), t(w.cp), t(w.tp), t(w.mp), f8, f8, t(w.ev), t(w.evn))),
        "send": (none, (t(w.cs), i8, t(w.lring), t(w.lcount), i8, f8, f8, t(w.lloss))),
        "autopilot_tick": (
            i8,
            (t(w.x), t(w.vp), t(w.op), t(w.sp), t(w.fcmd), t(w.lring), t(w.lcount), f8, f8),
        ),
        "_write_log": (none, (t(w.x), t(w.cs), t(w.sp), t(w.log_t), t(w.log), i8, f8)),
        "_safety": (i8, (t(w.cs), t(w.sf), f8)),
    }
    out = {}
    for fn in _jit_stages():
        ret, a = args[fn.__name__]
        out[fn.__name__] = (fn, ret(*a))
    return out


def advance_signature(w: World) -> tuple:
    """Argument types of :func:`advance` for world ``w``: the stages as
    function pointers of their signatures, then the world's arrays."""
    from numba import typeof, types

    fns = tuple(types.FunctionType(sig) for _, sig in signatures(w).values())
    return (types.float64, *fns, *(typeof(getattr(w, f)) for f in WORLD_FIELDS))


def compile_part(w: World, names: tuple[str, ...]) -> None:
    """Compile the named stages (or ``"advance"``, or ``"control_tick_avoiding"``, the control
    stage with the avoidance filter) for world ``w``'s argument types, into the disk cache
    (or load them from it)."""
    sigs = signatures(w)
    for name in names:
        if name == "advance":
            advance.compile(advance_signature(w))
            continue
        if name == "control_tick_avoiding":  # the control stage of a world that filters
            control_tick_avoiding.compile(sigs["control_tick"][1])
            continue
        fn, sig = sigs[name]
        # the full signature (with its return type), as advance's pointer type asks for it
        # when it is called: the disk cache is keyed by exactly that
        fn.compile(sig)


_entry: Callable[..., None] | None = None

_entry_lock = threading.Lock()


def compiled_advance(w: World) -> Callable[..., None]:
    """The compiled :func:`advance` for ``w``'s types, ready to call (the
    plain Python function when the JIT is off). On a cold cache it is compiled on two
    processes (:func:`formflight.precompile.ensure_compiled`); otherwise it is loaded from the disk cache once
    per process. Thread-safe (batches call it from many threads)."""
    global _entry
    if _entry is None:
        with _entry_lock:
            if _entry is None:
                if precompile.config.DISABLE_JIT:
                    _entry = advance
                else:
                    # a world with the avoidance filter compiles its control tick first
                    own = ("control_tick_avoiding",) if avoids(w.cp) else ()
                    precompile.ensure_compiled(
                        lambda: compile_part(w, (*signatures(w), "advance", *own)),  # loads the helper's
                        tuple(f"formflight.worlds.loop:compile_stage:{name}" for name in own),
                    )
                    _entry = _jit.dispatcher(advance).compile(advance_signature(w))
                    precompile.mark_used()
                    aot.build_when_done()  # the next commands may need no numba at all
    return _entry


def _array_types() -> tuple[str, ...]:
    """The world's arrays (:data:`WORLD_FIELDS`) in numba's notation, all C-contiguous: what
    the ahead-of-time loop takes after ``t_stop``."""
    return tuple(
        f"{WORLD_TYPES[f][0]}[{', '.join([':'] * (WORLD_TYPES[f][1] - 1) + ['::1'])}]" for f in WORLD_FIELDS
    )


_aot_loops: dict[bool, Any] = {}


def ahead_of_time(avoiding: bool) -> aot.Export | None:
    """The ahead-of-time module's loop (:mod:`formflight.aot`) for a world without a user's
    law, with (``avoiding``) or without the avoidance filter, and the test that a world's
    arrays fit its types; None without the module. It is :func:`advance` with the stages of
    :func:`stages` called directly (:func:`direct_advance`): the same arithmetic, in the
    same order (``tests/test_aot.py`` checks every array bit for bit)."""
    if avoiding not in _aot_loops:
        _aot_loops[avoiding] = aot.function("advance_avoiding" if avoiding else "advance", _array_types())
        if _aot_loops[avoiding] is not None:
            precompile.mark_used()
    return _aot_loops[avoiding]


def direct_advance(kind: str) -> tuple[Callable[..., None], tuple[str, ...], str]:
    """For :mod:`formflight.aot`'s build: a function of ``t_stop`` and the world's arrays
    that calls :func:`advance` with the stages of :func:`stages` (``kind``: ``"plain"`` or
    ``"avoiding"``, the control tick with the avoidance filter) passed as compiled functions,
    which numba then calls directly; its argument types; its return type."""
    stage_fns = _jit_stages(None, kind == "avoiding")
    names = ", ".join(WORLD_FIELDS)
    ns: dict[str, Any] = {
        "advance": _jit.dispatcher(advance),
        **{f"s{i}": f for i, f in enumerate(stage_fns)},
    }
    stage_args = ", ".join(f"s{i}" for i in range(len(stage_fns)))
    exec(f"def run(t_stop, {names}):\n    advance(t_stop, {stage_args}, {names})\n", ns)
    return ns["run"], ("f8", *_array_types()), "void"


def type_world() -> SimpleNamespace:
    """Stand-ins with the types of a :class:`World`'s arrays (shape 1 in
    every dimension): compiling needs only the types, and every scenario has the same."""
    return SimpleNamespace(**{k: np.zeros((1,) * nd, dtype=dt) for k, (dt, nd) in WORLD_TYPES.items()})


def compile_stage(name: str) -> None:
    """Compile stage ``name`` of :func:`advance` (or ``"advance"``) for the types every world
    has (:func:`type_world`), into the disk cache: a target of
    :data:`formflight.precompile.TARGETS`, which either process of a cold compile may take."""
    compile_part(type_world(), (name,))  # type: ignore[arg-type]
