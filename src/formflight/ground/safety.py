"""The safety rules: one geofence test, the separation rule, the mocap watchdog and what the
others do when one vehicle is lost, as pure compiled functions of state. The simulator runs
them every control tick (:func:`judge` and :func:`log_onsets`, inlined into
:func:`formflight.worlds.loop.advance`) and the ground station acts on the same functions every
tick (``GroundStation._supervise``), so a rule fires in a simulation exactly where it would
fire in flight.

The rules (thresholds packed from the scenario's ``[safety]`` and ``[arena]`` tables,
:func:`formflight.worlds.packing.pack_safety`):

- **geofence**: the arena shrunk by ``safety.geofence_margin_m`` on every side and at the
  ceiling: outside it a vehicle lands. The scenario's plans must clear the arena by
  ``arena.margin_m``, which must be larger (checked on load): a vehicle on its plan never
  reaches the fence, and the difference is what tracking may use.
- **arena**: outside the arena itself a vehicle lands, or is killed (motors off) when
  ``arena.exit_action = "kill"``.
- **separation**: two airborne vehicles (above :data:`SEPARATION_MIN_Z_M`) closer than
  ``safety.separation_fraction * formation.min_separation_m``: every vehicle lands.
- **mocap_lost**: no valid own mocap sample for ``safety.mocap_timeout_s``: that vehicle
  lands (in flight its autopilot lands it), and the others do ``safety.on_loss``.
- a landing leader lands the followers (their references come from it).

Rules apply once the leader is airborne (past arming) and to vehicles not yet landed; a
vehicle whose mocap is lost is not judged on the fence or on separation (its pose is stale).
In a simulation, ``safety.in_simulation = "count"`` (default) only records each rule's
onsets as ``safety`` events (so that results stay those of an unsupervised run and a sweep
can count how often each rule would have fired); ``"act"`` also applies the decisions, as
``fly`` does. Link loss and an autopilot's estimate drifting from mocap are judged by the
station alone: the simulator has no telemetry link and no onboard estimator.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from .._jit import inline_kernel, kernel
from ..events import EV_SAFETY, log_event
from ..layout import layout
from .estimation import CH
from .mission import CS, PH_ARMED, PH_HOLD, PH_LAND, PH_LANDED, PH_PREFLIGHT

if TYPE_CHECKING:
    pass

#: the safety rules' thresholds: (SF.SIZE,) float64
# fmt: off
SF = layout(
    "SFLayout",
    "safety thresholds",
    [
        ("FENCE", 5),  # geofence: xmin, xmax, ymin, ymax, zmax [m]
        ("ARENA", 5),  # arena: xmin, xmax, ymin, ymax, zmax [m]
        ("MINSEP", 1),  # separation threshold [m]
        ("KILL", 1),  # 1: outside the arena -> kill; 0: land
        ("MOCAP_S", 1),  # mocap watchdog [s]
        ("ON_LOSS", 1),  # what the others do when one is lost (ON_LOSS_*)
        ("ACT", 1),  # simulation: 1 = act on the decisions; 0 = count their onsets only
        ("T_ARM", 1),  # the schedule's arming time [s]: the watchdog waits for it
    ],
)
# fmt: on

#: rule codes (bit k of a vehicle's ``CS.SAFETY`` while rule k holds; event values)
RULE_GEOFENCE, RULE_ARENA, RULE_SEPARATION, RULE_MOCAP_LOST = 0, 1, 2, 3
RULE_NAMES = ("geofence", "arena", "separation", "mocap_lost")
N_RULES = 4  # len(RULE_NAMES), as a number: a compiled loop must not build the tuple of names
ACT_NONE, ACT_LAND, ACT_KILL = 0, 1, 2
ON_LOSS_LAND, ON_LOSS_HOLD, ON_LOSS_CONTINUE = 0, 1, 2
ON_LOSS_NAMES = {"land": ON_LOSS_LAND, "hold": ON_LOSS_HOLD, "continue": ON_LOSS_CONTINUE}
#: separation is judged only between vehicles above this height [m]: on the floor they sit
#: on their pads, which the scenario checks apart
SEPARATION_MIN_Z_M = 0.2


@inline_kernel
def safety_params(sf: np.ndarray) -> tuple[float, ...]:
    """The row ``sf`` as a tuple (read once per call of the loop): the compiled rules take
    it by value, since an array argument costs a reference count at every call (about
    10 ns per array, which the simulator's tick would pay 200 times a simulated second)."""
    # every slot of the row in order, 0 .. SF.SIZE - 1 (tests/test_safety.py checks the length)
    return (
        sf[0], sf[1], sf[2], sf[3], sf[4], sf[5], sf[6], sf[7],
        sf[8], sf[9], sf[10], sf[11], sf[12], sf[13], sf[14], sf[15],
    )  # fmt: skip


@kernel
def fence_rule(sft: tuple[float, ...], px: float, py: float, pz: float) -> tuple[int, int]:
    """The one fence test (``sft``: :func:`safety_params`): (rule, action) for a position
    [m; mocap frame]: outside the arena ``(RULE_ARENA, ACT_KILL or ACT_LAND)``, outside the
    geofence ``(RULE_GEOFENCE, ACT_LAND)``, else ``(-1, ACT_NONE)``. Walls and ceiling; the
    floor is where vehicles land."""
    a, f = SF.ARENA, SF.FENCE
    if px < sft[a] or px > sft[a + 1] or py < sft[a + 2] or py > sft[a + 3] or pz > sft[a + 4]:
        return RULE_ARENA, ACT_KILL if sft[SF.KILL] > 0.5 else ACT_LAND
    if px < sft[f] or px > sft[f + 1] or py < sft[f + 2] or py > sft[f + 3] or pz > sft[f + 4]:
        return RULE_GEOFENCE, ACT_LAND
    return -1, ACT_NONE


@kernel
def too_close(min_m: float, a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    """The separation rule for one pair of positions [m]: their distance if both are above
    :data:`SEPARATION_MIN_Z_M` and they are closer than ``min_m``, else -1."""
    if a[2] <= SEPARATION_MIN_Z_M or b[2] <= SEPARATION_MIN_Z_M:
        return -1.0
    dx, dy, dz = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    d2 = dx * dx + dy * dy + dz * dz
    return math.sqrt(d2) if d2 < min_m * min_m else -1.0  # no root for the pairs far apart


@inline_kernel
def _first_close_pair(
    p: np.ndarray, pcol: int, judged: np.ndarray, jcol: int, min_m: float
) -> tuple[int, int, float]:
    """The first pair (a < b, in order) of rows of ``p`` whose flags ``judged[:, jcol]`` are
    set and whose positions ``p[:, pcol : pcol + 3]`` [m] are :func:`too_close`, as (a, b,
    distance [m]), or (-1, -1, inf). Columns, not slices: the simulator's tick passes the
    controller state itself."""
    n = p.shape[0]
    for a in range(n):
        for b in range(a + 1, n):
            if judged[a, jcol] > 0.5 and judged[b, jcol] > 0.5:
                pa = (p[a, pcol], p[a, pcol + 1], p[a, pcol + 2])
                d = too_close(min_m, pa, (p[b, pcol], p[b, pcol + 1], p[b, pcol + 2]))
                if d >= 0.0:
                    return a, b, d
    return -1, -1, math.inf


@kernel
def separation_rule(p: np.ndarray, judged: np.ndarray, min_m: float) -> tuple[int, int, float]:
    """The separation rule over all pairs of positions ``p`` (N, 3) [m] whose ``judged``
    (N,) flag is set: the first pair (a < b, in order) :func:`too_close`, as (a, b, distance
    [m]), or (-1, -1, inf). The station calls it; the simulator's tick calls the same pair
    walk on its controller state."""
    return _first_close_pair(p, 0, judged.reshape(judged.shape[0], 1), 0, min_m)


@inline_kernel
def mocap_lost(t_arm: float, timeout_s: float, t: float, age_s: float) -> bool:
    """The mocap watchdog: no valid own sample for longer than ``timeout_s``
    (``sf[SF.MOCAP_S]``) once the schedule has armed (``t_arm``: ``sf[SF.T_ARM]``) [s]."""
    return t > t_arm and age_s > timeout_s


@inline_kernel
def airborne(leader_phase: int) -> bool:
    """Whether the rules apply: the leader has left the floor's phases."""
    return leader_phase != PH_PREFLIGHT and leader_phase != PH_ARMED and leader_phase != PH_LANDED


@kernel
def _force_land(cs: np.ndarray, i: int, phase: int) -> None:
    """Land vehicle ``i`` (``phase`` PH_LAND), or kill it (PH_LANDED: motors off); a
    leader's landing lands the followers."""
    if int(cs[i, CS.PHASE]) == PH_LANDED or int(cs[i, CS.FORCE]) == PH_LANDED:
        return
    cs[i, CS.FORCE] = phase
    if i == 0:
        for j in range(1, cs.shape[0]):
            if int(cs[j, CS.FORCE]) < 0 or int(cs[j, CS.FORCE]) == PH_HOLD:
                cs[j, CS.FORCE] = PH_LAND


@inline_kernel
def judge(cs: np.ndarray, sft: tuple[float, ...], t: float) -> tuple[bool, bool]:
    """The rules on the controller's state ``cs`` (N, CS.SIZE) at time t [s] (``sft``:
    :func:`safety_params`): this tick's bits per vehicle go to ``cs[i, CS.SAFETY_NOW]``
    (:func:`act` applies their decisions). Returns (whether any vehicle's bits differ from
    the last tick's, ``cs[i, CS.SAFETY]``: then :func:`log_onsets` must run; whether any
    rule holds now: then, with ``SF.ACT``, :func:`act` must run). No call with array arguments
    in here: a compiled function containing one pays reference counts at every call, even
    when the call is not taken (about 24 ns), and this runs at every control tick."""
    n = cs.shape[0]
    if not airborne(int(cs[0, CS.PHASE])):
        return False, False
    o = CS.OWN + CH.P
    changed = False  # any rule holding now or at the last tick
    for i in range(n):
        judged = 0.0
        bits = 0
        if int(cs[i, CS.PHASE]) != PH_LANDED:
            if mocap_lost(sft[SF.T_ARM], sft[SF.MOCAP_S], t, t - cs[i, CS.MTIME]):
                bits = 1 << RULE_MOCAP_LOST
            else:
                judged = 1.0
                rule, _ = fence_rule(sft, cs[i, o], cs[i, o + 1], cs[i, o + 2])
                if rule >= 0:
                    bits = 1 << rule
        cs[i, CS.SAFETY_JUDGED] = judged
        cs[i, CS.SAFETY_NOW] = bits
        changed = changed or bits != 0 or cs[i, CS.SAFETY] != 0.0
    first, second, _ = _first_close_pair(cs, o, cs, CS.SAFETY_JUDGED, sft[SF.MINSEP])
    if first < 0 and not changed:
        return False, False  # nothing holds and nothing held: the common case
    if first >= 0:
        cs[first, CS.SAFETY_NOW] = float(int(cs[first, CS.SAFETY_NOW]) | 1 << RULE_SEPARATION)
        cs[second, CS.SAFETY_NOW] = float(int(cs[second, CS.SAFETY_NOW]) | 1 << RULE_SEPARATION)
    differs = False
    holds = False
    for i in range(n):
        differs = differs or int(cs[i, CS.SAFETY_NOW]) != int(cs[i, CS.SAFETY])
        holds = holds or cs[i, CS.SAFETY_NOW] != 0.0
    return differs, holds


@inline_kernel
def act(cs: np.ndarray, sft: tuple[float, ...]) -> None:
    """Apply the decisions of the rules that hold this tick (``cs[i, CS.SAFETY_NOW]``, as
    :func:`judge` left them), as ``fly`` applies them: forced phases in ``cs[:, CS.FORCE]``
    (a landing leader lands the followers; a lost vehicle's others do ``SF.ON_LOSS``). The
    simulator calls it with ``SF.ACT`` set, after :func:`judge`, in the loop's safety stage
    (``formflight.worlds.loop._safety``)."""
    n = cs.shape[0]
    for i in range(n):
        now = int(cs[i, CS.SAFETY_NOW])
        if now == 0:
            continue
        if now & (1 << RULE_MOCAP_LOST):
            _force_land(cs, i, PH_LAND)
            policy = int(sft[SF.ON_LOSS])
            for j in range(n):
                if j != i and policy == ON_LOSS_LAND:
                    _force_land(cs, j, PH_LAND)
                elif j != i and policy == ON_LOSS_HOLD and int(cs[j, CS.FORCE]) < 0:
                    cs[j, CS.FORCE] = PH_HOLD
        if now & (1 << RULE_ARENA):
            _force_land(cs, i, PH_LANDED if sft[SF.KILL] > 0.5 else PH_LAND)
        if now & (1 << RULE_GEOFENCE):
            _force_land(cs, i, PH_LAND)
        if now & (1 << RULE_SEPARATION):
            for j in range(n):
                _force_land(cs, j, PH_LAND)


@inline_kernel
def log_onsets(cs: np.ndarray, t: float, ev: np.ndarray, evn: np.ndarray) -> None:
    """After :func:`judge` said so: each rule's onset per vehicle as an event ``safety``
    (value = rule code), and this tick's bits kept for the next."""
    for i in range(cs.shape[0]):
        now = int(cs[i, CS.SAFETY_NOW])
        was = int(cs[i, CS.SAFETY])
        for r in range(N_RULES):
            if now & (1 << r) and not was & (1 << r):
                log_event(ev, evn, t, i, EV_SAFETY, float(r))
        cs[i, CS.SAFETY] = float(now)
