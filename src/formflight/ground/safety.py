"""The safety rules, decided once: one table of rules (:data:`RULES`), the compiled tests
that judge them on the controller's state, and one compiled function that turns the rules
that hold into an action per vehicle (:func:`decisions`). The simulator runs them every
control tick (:func:`judge`, then with ``safety.in_simulation = "act"`` :func:`decisions`
and :func:`act`, in the loop's safety stage ``formflight.worlds.loop._safety``); the ground
station calls :func:`decide` (through :func:`station_decide`) every tick and carries each
action out over MAVLink. A rule fires in a simulation exactly where it would fire in flight,
and the same rules lead to the same actions.

The rules (thresholds packed from the scenario's ``[safety]`` and ``[arena]`` tables,
:func:`formflight.worlds.packing.pack_safety`; their codes are their places in
:data:`RULES`, and the bits of ``CS.SAFETY`` and the values of ``safety`` events):

- **geofence** (0): the arena shrunk by ``safety.geofence_margin_m`` on every side and at the
  ceiling: outside it a vehicle lands. The scenario's plans must clear the arena by
  ``arena.margin_m``, which must be larger (checked on load): a vehicle on its plan never
  reaches the fence, and the difference is what tracking may use.
- **arena** (1): outside the arena itself a vehicle lands, or is killed (motors off) when
  ``arena.exit_action = "kill"``.
- **separation** (2): two airborne vehicles (above :data:`SEPARATION_MIN_Z_M`) closer than
  ``safety.separation_fraction * formation.min_separation_m``: every vehicle lands.
- **mocap_lost** (3): no valid own mocap sample for ``safety.mocap_timeout_s``: that vehicle
  lands (in flight its autopilot lands it), and the others do ``safety.on_loss``.
- **link_lost** (4, the station's): no valid MAVLink message for ``link_timeout_s``: that
  vehicle is left to its autopilot (its own failsafe), the others do ``safety.on_loss``.
- **estimate** (5, the station's): the autopilot's own position estimate far from mocap for
  longer than a grace time: that vehicle lands.
- **ceiling** (6, the station's): above its planned height plus a margin
  (``formflight.worlds.landing.ceiling_m``): that vehicle lands.
- **estop** (7, the station's): the operator's e-stop: at the first every vehicle lands, from
  the second every vehicle is killed.

How actions combine (:func:`decisions`): a landing leader, or a killed one, lands the
followers (their references come from it); "hold" only holds a vehicle not already forced;
a vehicle already killed or landed is left as it is; a vehicle left to its autopilot
(``link_lost``) is neither landed nor held by the station, nor does it land its followers
(only an e-stop's kill still goes to it). Rules apply once the leader is airborne (past
arming) and to vehicles not yet landed, except the e-stop, which applies at once; a vehicle
whose mocap or link is lost is not judged on the fence, the separation, the ceiling or its
estimate (its pose is stale or not its own concern any more).

In a simulation, ``safety.in_simulation = "count"`` (default) only records each rule's
onsets as ``safety`` events (so that results stay those of an unsupervised run and a sweep
can count how often each rule would have fired); ``"act"`` also applies the decisions, as
``fly`` does. The station's own rules (link, estimate, ceiling, e-stop) are judged on flags
the station supplies; the simulator has no telemetry link, no onboard estimator and no
operator, and judges them as never holding (:data:`SIMULATED_RULE_NAMES`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .._jit import inline_kernel, kernel
from ..events import EV_SAFETY, log_event
from ..layout import layout
from .estimation import CH
from .mission import CS, PH_ARMED, PH_HOLD, PH_LAND, PH_LANDED, PH_PREFLIGHT

if TYPE_CHECKING:
    from collections.abc import Sequence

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

#: actions, one per vehicle (:func:`decisions`): nothing new; land (the station's LAND
#: phase; for ``mocap_lost`` its autopilot's own LAND); kill (motors off, forced PH_LANDED);
#: hold (where it is, PH_HOLD); left to its autopilot (the station sends it nothing)
ACT_NONE, ACT_LAND, ACT_KILL, ACT_HOLD, ACT_LOST = 0, 1, 2, 3, 4
ACT_NAMES = ("none", "land", "kill", "hold", "lost")
#: the forced phase (``CS.FORCE``) each action puts a vehicle in (-1: none)
_PHASE_OF_ACT = (-1, PH_LAND, PH_LANDED, PH_HOLD, -1)
ON_LOSS_LAND, ON_LOSS_HOLD, ON_LOSS_CONTINUE = 0, 1, 2
ON_LOSS_NAMES = {"land": ON_LOSS_LAND, "hold": ON_LOSS_HOLD, "continue": ON_LOSS_CONTINUE}
#: separation is judged only between vehicles above this height [m]: on the floor they sit
#: on their pads, which the scenario checks apart
SEPARATION_MIN_Z_M = 0.2

#: what a rule does to the vehicle it holds for: nothing; land it; land it or kill it
#: (``SF.KILL``: ``arena.exit_action``); leave it to its autopilot; land it at the first
#: e-stop, kill it from the second
OWN_NONE, OWN_LAND, OWN_EXIT, OWN_LOST, OWN_ESTOP = 0, 1, 2, 3, 4
#: what a rule does to the other vehicles: nothing; they all land; they do ``safety.on_loss``
OTHERS_NONE, OTHERS_LAND, OTHERS_ON_LOSS = 0, 1, 2


@dataclass(frozen=True)
class Rule:
    """One safety rule: its name (the ``safety`` event's and the metrics' name), what it
    does to the vehicle it holds for (``OWN_*``) and to the others (``OTHERS_*``), whether
    the simulator judges it (else only the station, on flags it supplies), whether it
    judges the vehicle's pose (then a vehicle whose mocap or link is lost is not judged on
    it), and what it tests."""

    name: str
    own: int
    others: int
    in_simulation: bool
    judges_pose: bool
    test: str


#: the rule table: a rule's code is its place here (bit ``1 << code`` of ``CS.SAFETY``; the
#: value of its ``safety`` events), so a new rule goes at the end; :func:`decisions` applies
#: the rules that hold for a vehicle in this order
# fmt: off
RULES: tuple[Rule, ...] = (
    Rule("geofence", OWN_LAND, OTHERS_NONE, True, True,
         "outside the arena shrunk by safety.geofence_margin_m (walls, ceiling)"),
    Rule("arena", OWN_EXIT, OTHERS_NONE, True, True,
         "outside the arena itself (walls, ceiling); arena.exit_action: land or kill"),
    Rule("separation", OWN_LAND, OTHERS_LAND, True, True,
         "two airborne vehicles closer than safety.separation_fraction x formation.min_separation_m"),
    Rule("mocap_lost", OWN_LAND, OTHERS_ON_LOSS, True, False,
         "no valid own mocap sample for safety.mocap_timeout_s, once armed"),
    Rule("link_lost", OWN_LOST, OTHERS_ON_LOSS, False, False,
         "no valid MAVLink message for link_timeout_s (the station's flag)"),
    Rule("estimate", OWN_LAND, OTHERS_NONE, False, True,
         "the autopilot's own position estimate far from mocap past its grace time (the station's flag)"),
    Rule("ceiling", OWN_LAND, OTHERS_NONE, False, True,
         "above its planned height + landing.CEILING_MARGIN_M (the station's flag)"),
    Rule("estop", OWN_ESTOP, OTHERS_NONE, False, False,
         "the operator's e-stop (count): first: every vehicle lands; second: every vehicle is killed"),
)
# fmt: on

#: the rules' names by code, and how many there are (a plain int: a compiled loop must not
#: build the tuple of names)
RULE_NAMES: tuple[str, ...] = tuple(r.name for r in RULES)
N_RULES: int = len(RULES)
#: the names of the rules a simulation judges (the others never hold there)
SIMULATED_RULE_NAMES: tuple[str, ...] = tuple(r.name for r in RULES if r.in_simulation)
#: the table's effects by code, as plain ints for the compiled code
_OWN: tuple[int, ...] = tuple(r.own for r in RULES)
_OTHERS: tuple[int, ...] = tuple(r.others for r in RULES)


def _code(name: str) -> int:
    """The code of rule ``name`` in :data:`RULES` (its place)."""
    return RULE_NAMES.index(name)


#: rule codes, from the table (``tests/test_safety.py`` checks there is one per rule)
RULE_GEOFENCE = _code("geofence")
RULE_ARENA = _code("arena")
RULE_SEPARATION = _code("separation")
RULE_MOCAP_LOST = _code("mocap_lost")
RULE_LINK_LOST = _code("link_lost")
RULE_ESTIMATE = _code("estimate")
RULE_CEILING = _code("ceiling")
RULE_ESTOP = _code("estop")
#: bits of the rules that make a vehicle lost to the station (the others do ``on_loss``;
#: another's loss does not act on it), and of those that leave it to its autopilot
LOST_BITS: int = sum(1 << k for k, r in enumerate(RULES) if r.others == OTHERS_ON_LOSS)
LEFT_BITS: int = sum(1 << k for k, r in enumerate(RULES) if r.own == OWN_LOST)
#: bits of the rules only the station judges (always clear in a simulation)
STATION_ONLY_BITS: int = sum(1 << k for k, r in enumerate(RULES) if not r.in_simulation)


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


@inline_kernel
def _vehicle_bits(
    cs: np.ndarray,
    sft: tuple[float, ...],
    t: float,
    i: int,
    age_s: float,
    link_lost: bool,
    estimate_bad: bool,
    above_ceiling: bool,
) -> tuple[int, float]:
    """The rules of one vehicle ``i`` at time t [s] (all but separation and the e-stop):
    (its bits, whether its pose is judged: 1.0 or 0.0). ``age_s``: seconds since its last
    valid own mocap sample; the flags: the station's rules (False in a simulation). Nothing
    holds for a landed vehicle; a lost one (mocap or link) is not judged on its pose."""
    bits = 0
    judged = 0.0
    if int(cs[i, CS.PHASE]) != PH_LANDED:
        if mocap_lost(sft[SF.T_ARM], sft[SF.MOCAP_S], t, age_s):
            bits = 1 << RULE_MOCAP_LOST
        if link_lost:
            bits |= 1 << RULE_LINK_LOST
        if bits == 0:
            judged = 1.0
            o = CS.OWN + CH.P
            rule, _ = fence_rule(sft, cs[i, o], cs[i, o + 1], cs[i, o + 2])
            if rule >= 0:
                bits = 1 << rule
            if estimate_bad:
                bits |= 1 << RULE_ESTIMATE
            if above_ceiling:
                bits |= 1 << RULE_CEILING
    return bits, judged


@inline_kernel
def _mark_separation(cs: np.ndarray, sft: tuple[float, ...]) -> bool:
    """The separation rule on the vehicles judged this tick (``cs[:, CS.SAFETY_JUDGED]``):
    its bit added to the first close pair's ``CS.SAFETY_NOW``; whether it holds."""
    o = CS.OWN + CH.P
    first, second, _ = _first_close_pair(cs, o, cs, CS.SAFETY_JUDGED, sft[SF.MINSEP])
    if first < 0:
        return False
    cs[first, CS.SAFETY_NOW] = float(int(cs[first, CS.SAFETY_NOW]) | 1 << RULE_SEPARATION)
    cs[second, CS.SAFETY_NOW] = float(int(cs[second, CS.SAFETY_NOW]) | 1 << RULE_SEPARATION)
    return True


@inline_kernel
def judge(cs: np.ndarray, sft: tuple[float, ...], t: float) -> tuple[bool, bool]:
    """The simulator's rules on the controller's state ``cs`` (N, CS.SIZE) at time t [s]
    (``sft``: :func:`safety_params`; the station's own rules never hold): this tick's bits
    per vehicle go to ``cs[i, CS.SAFETY_NOW]`` (:func:`decisions` decides on them). Returns
    (whether any vehicle's bits differ from the last tick's, ``cs[i, CS.SAFETY]``: then
    :func:`log_onsets` must run; whether any rule holds now: then, with ``SF.ACT``,
    :func:`decisions` and :func:`act` must run). No call with array arguments in here: a
    compiled function containing one pays reference counts at every call, even when the
    call is not taken (about 24 ns), and this runs at every control tick."""
    n = cs.shape[0]
    if not airborne(int(cs[0, CS.PHASE])):
        return False, False
    changed = False  # any rule holding now or at the last tick
    for i in range(n):
        bits, judged = _vehicle_bits(cs, sft, t, i, t - cs[i, CS.MTIME], False, False, False)
        cs[i, CS.SAFETY_JUDGED] = judged
        cs[i, CS.SAFETY_NOW] = bits
        changed = changed or bits != 0 or cs[i, CS.SAFETY] != 0.0
    close = _mark_separation(cs, sft)
    if not close and not changed:
        return False, False  # nothing holds and nothing held: the common case
    differs = False
    holds = False
    for i in range(n):
        differs = differs or int(cs[i, CS.SAFETY_NOW]) != int(cs[i, CS.SAFETY])
        holds = holds or cs[i, CS.SAFETY_NOW] != 0.0
    return differs, holds


@inline_kernel
def judge_station(
    cs: np.ndarray,
    sft: tuple[float, ...],
    t: float,
    age_s: np.ndarray,
    link_lost: np.ndarray,
    estimate_bad: np.ndarray,
    above_ceiling: np.ndarray,
    estops: int,
) -> None:
    """Every rule of :data:`RULES` on the controller's state ``cs`` (N, CS.SIZE) at time t
    [s], with the station's inputs (see :func:`decide`): this tick's bits per vehicle to
    ``cs[i, CS.SAFETY_NOW]``, always (no fast path: the station runs it once a tick). The
    e-stop holds for every vehicle from the first (``estops`` >= 1), airborne or not."""
    fly = airborne(int(cs[0, CS.PHASE]))
    for i in range(cs.shape[0]):
        bits, judged = 0, 0.0
        if fly:
            bits, judged = _vehicle_bits(
                cs, sft, t, i, age_s[i], link_lost[i] != 0, estimate_bad[i] != 0, above_ceiling[i] != 0
            )
        if estops >= 1:
            bits |= 1 << RULE_ESTOP
        cs[i, CS.SAFETY_JUDGED] = judged
        cs[i, CS.SAFETY_NOW] = bits
    if fly:
        _mark_separation(cs, sft)


@inline_kernel
def _left(cs: np.ndarray, i: int) -> bool:
    """Whether vehicle ``i`` is left to its autopilot this tick (a rule ``OWN_LOST`` holds)."""
    return (int(cs[i, CS.SAFETY_NOW]) & LEFT_BITS) != 0


@inline_kernel
def _force(
    cs: np.ndarray,
    force: np.ndarray,
    cause: np.ndarray,
    source: np.ndarray,
    i: int,
    phase: int,
    rule: int,
    src: int,
) -> None:
    """In this tick's decision ``force`` (N,): vehicle ``i`` to ``phase`` (PH_LAND, or
    PH_LANDED: killed) for ``rule`` of vehicle ``src`` (kept in ``cause``, ``source`` where
    it changes), unless it is landed or killed already, or (but for a kill) left to its
    autopilot; a leader's landing or kill lands the followers that are not forced or held."""
    if int(cs[i, CS.PHASE]) == PH_LANDED or force[i] == PH_LANDED:
        return
    if phase != PH_LANDED and _left(cs, i):
        return
    if force[i] != phase:
        force[i] = phase
        cause[i] = rule
        source[i] = src
    if i == 0:
        for j in range(1, cs.shape[0]):
            if (force[j] < 0 or force[j] == PH_HOLD) and not _left(cs, j):
                force[j] = PH_LAND
                cause[j] = rule
                source[j] = src


@inline_kernel
def _apply_rule(
    cs: np.ndarray,
    sft: tuple[float, ...],
    estops: int,
    force: np.ndarray,
    cause: np.ndarray,
    source: np.ndarray,
    i: int,
    r: int,
) -> None:
    """Rule ``r``, which holds for vehicle ``i``, on this tick's decision ``force``: its
    table entry's effect on ``i`` (``_OWN[r]``), then on the others (``_OTHERS[r]``)."""
    own = _OWN[r]
    if own == OWN_LAND:
        _force(cs, force, cause, source, i, PH_LAND, r, i)
    elif own == OWN_EXIT:
        _force(cs, force, cause, source, i, PH_LANDED if sft[SF.KILL] > 0.5 else PH_LAND, r, i)
    elif own == OWN_ESTOP:
        _force(cs, force, cause, source, i, PH_LANDED if estops >= 2 else PH_LAND, r, i)
    others = _OTHERS[r]
    if others == OTHERS_LAND:
        for j in range(cs.shape[0]):
            _force(cs, force, cause, source, j, PH_LAND, r, i)
    elif others == OTHERS_ON_LOSS:
        policy = int(sft[SF.ON_LOSS])
        for j in range(cs.shape[0]):
            if j == i or int(cs[j, CS.SAFETY_NOW]) & LOST_BITS:
                continue  # a lost vehicle is not acted on by another's loss
            if policy == ON_LOSS_LAND:
                _force(cs, force, cause, source, j, PH_LAND, r, i)
            elif policy == ON_LOSS_HOLD and force[j] < 0:
                force[j] = PH_HOLD
                cause[j] = r
                source[j] = i


@inline_kernel
def decisions(
    cs: np.ndarray, sft: tuple[float, ...], estops: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the rules that hold this tick (``cs[:, CS.SAFETY_NOW]``, as :func:`judge` or
    :func:`judge_station` left them) ask of each vehicle, given the phases already forced
    (``cs[:, CS.FORCE]``): the one place where rules become actions, for the simulator and
    the station alike. Vehicle by vehicle, the rules that hold for it in :data:`RULES`'
    order, each with its table entry's effects (``estops``: the operator's e-stop count).

    Returns ``(actions, causes, sources)``, each (N,) int64: per vehicle the new action
    (``ACT_*``: ``ACT_LAND``, ``ACT_HOLD``, ``ACT_KILL`` only where its forced phase
    changes, so an action already carried out is not decided again; ``ACT_LOST`` on every
    tick while a rule leaves it to its autopilot, unless it is killed), the rule that
    caused it (its code in :data:`RULES`, -1 for none) and the vehicle that rule holds for
    (itself, the leader whose landing lands it, the lost one whose loss holds it; -1).
    As before these actions had names, a leader's landing also marks followers that have
    landed already (``ACT_LAND`` on a vehicle in PH_LANDED, which stays landed: nothing to
    carry out)."""
    n = cs.shape[0]
    force = np.empty(n, np.int64)
    cause = np.full(n, -1, np.int64)
    source = np.full(n, -1, np.int64)
    for i in range(n):
        force[i] = int(cs[i, CS.FORCE])
    for i in range(n):
        bits = int(cs[i, CS.SAFETY_NOW])
        for r in range(N_RULES):
            if bits & (1 << r):
                _apply_rule(cs, sft, estops, force, cause, source, i, r)
    actions = np.zeros(n, np.int64)
    for i in range(n):
        was = int(cs[i, CS.FORCE])
        if force[i] != was:
            actions[i] = ACT_LAND if force[i] == PH_LAND else ACT_KILL if force[i] == PH_LANDED else ACT_HOLD
        elif _left(cs, i) and was != PH_LANDED:
            actions[i] = ACT_LOST
            bits = int(cs[i, CS.SAFETY_NOW]) & LEFT_BITS
            for r in range(N_RULES - 1, -1, -1):  # the first rule that leaves it
                if bits & (1 << r):
                    cause[i] = r
            source[i] = i
        else:
            cause[i] = -1
            source[i] = -1
    return actions, cause, source


@inline_kernel
def act(cs: np.ndarray, actions: np.ndarray) -> None:
    """Apply the actions of :func:`decisions` (``actions`` (N,) int64) to the controller's
    state ``cs`` (N, CS.SIZE): the forced phases ``cs[:, CS.FORCE]`` (land: PH_LAND, kill:
    PH_LANDED, hold: PH_HOLD; nothing for ``ACT_NONE`` and ``ACT_LOST``). The simulator
    calls it with ``SF.ACT`` set, after :func:`judge` and :func:`decisions`, in the loop's
    safety stage (``formflight.worlds.loop._safety``); the station records its actions in
    its controller state with it."""
    for i in range(cs.shape[0]):
        phase = _PHASE_OF_ACT[actions[i]]
        if phase >= 0:
            cs[i, CS.FORCE] = phase


@kernel
def decide(
    cs: np.ndarray,
    sft: tuple[float, ...],
    t: float,
    age_s: np.ndarray,
    link_lost: np.ndarray,
    estimate_bad: np.ndarray,
    above_ceiling: np.ndarray,
    estops: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every rule of :data:`RULES` judged (:func:`judge_station`) and decided
    (:func:`decisions`) on the controller's state ``cs`` (N, CS.SIZE) at time ``t`` [s]:
    the station's supervisor, once a tick. Leaves this tick's bits in ``cs[:,
    CS.SAFETY_NOW]`` (for :func:`log_onsets`) and changes nothing else.

    Args:
        cs: the controller's state (N, CS.SIZE): positions ``CS.OWN + CH.P`` [m; mocap
            frame], phases ``CS.PHASE``, forced phases ``CS.FORCE`` (what earlier actions
            did: record them with :func:`act`).
        sft: :func:`safety_params` of the flight's ``SF`` row.
        t: the schedule's time [s] (the watchdog waits for ``SF.T_ARM``).
        age_s: (N,) float64, seconds since each vehicle's last plausible pose (``inf``:
            never, or to keep a vehicle lost once declared so).
        link_lost: (N,) float64, nonzero: no valid MAVLink message for ``link_timeout_s``
            (kept nonzero once it was: a vehicle left to its autopilot stays so).
        estimate_bad: (N,) float64, nonzero: its own estimate has disagreed with mocap for
            longer than the grace time.
        above_ceiling: (N,) float64, nonzero: above its ceiling (``landing.ceiling_m``).
        estops: the operator's e-stops so far (0, 1: all land, 2 or more: all killed).

    Returns:
        ``(actions, causes, sources)``, (N,) int64 each, as :func:`decisions`."""
    judge_station(cs, sft, t, age_s, link_lost, estimate_bad, above_ceiling, estops)
    return decisions(cs, sft, estops)


def station_decide(
    cs: np.ndarray,
    sft: tuple[float, ...],
    t: float,
    age_s: Sequence[float] | np.ndarray,
    link_lost: Sequence[float] | np.ndarray,
    estimate_bad: Sequence[float] | np.ndarray,
    above_ceiling: Sequence[float] | np.ndarray,
    estops: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`decide` for the ground station's supervisor (Python): the per-vehicle inputs
    as any sequences of numbers or bools, in the vehicles' order, converted to the float64
    arrays one compiled :func:`decide` takes. Carry each action out, then record it with
    ``act(cs, actions)``; name a cause with ``RULES[cause].name`` and an action with
    ``ACT_NAMES[action]``. See :func:`decide` for the arguments and the returns."""

    def col(v: Sequence[float] | np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(v, dtype=np.float64)

    return decide(
        cs, tuple(float(v) for v in sft), float(t), col(age_s), col(link_lost), col(estimate_bad),
        col(above_ceiling), int(estops),
    )  # fmt: skip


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
