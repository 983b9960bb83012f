"""The station's safety supervisor, once per tick: the facts only a flight has are gathered
here (how old each vehicle's newest plausible pose is, whether its link is silent or its
autopilot took it, whether its own estimate disagrees with mocap, whether it is above its
ceiling, the operator's e-stops), the compiled rules of :mod:`formflight.ground.safety`
decide what each vehicle does (``station_decide``: the table ``RULES``, the very function the
simulator's loop runs), and the decisions are carried out over MAVLink and recorded in the
controller state (``act``). Nothing is decided here: a rule fires in a simulation exactly
where it would fire in flight, with the same consequences for the others."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ...ground.control import CP
from ...ground.estimation import CH
from ...ground.mission import CS
from ...ground.safety import (
    ACT_HOLD,
    ACT_KILL,
    ACT_LAND,
    ACT_LOST,
    ACT_NONE,
    RULE_ARENA,
    RULE_CEILING,
    RULE_ESTIMATE,
    RULE_ESTOP,
    RULE_GEOFENCE,
    RULE_LINK_LOST,
    RULE_MOCAP_LOST,
    RULE_SEPARATION,
    RULES,
    SF,
    act,
    separation_rule,
    station_decide,
)
from ..landing import CEILING_MARGIN_M, ceiling_m
from .config import ESTIMATE_FLIGHT_M, ESTIMATE_GRACE_S, ORIGIN_ALTITUDE_M
from .record import Status

if TYPE_CHECKING:
    from .actions import Actions
    from .context import StationState
    from .landings import Landings
    from .record import VehicleRecord


@dataclass
class Facts:
    """The station's inputs to the rules for one tick, per vehicle (N,): seconds since the
    last plausible pose (inf: lost for good), link silent or left to its autopilot, own
    estimate bad past its grace time (and why), above its ceiling (and the ceiling [m])."""

    age_s: np.ndarray
    link_lost: np.ndarray
    estimate_bad: np.ndarray
    above_ceiling: np.ndarray
    estimate_why: list[str]
    ceiling: list[float]


class Supervisor:
    """Judges every vehicle each tick (:meth:`supervise`) and carries out the decisions
    through ``actions`` (and ``landings``: the ceiling's hand-over)."""

    def __init__(self, gs: StationState, actions: Actions, landings: Landings) -> None:
        self.gs = gs
        self.actions = actions
        self.landings = landings

    def supervise(self, t: float) -> None:
        """The rules at flight time ``t`` [s], on the controller state and the links as of
        their last reading (a station that stalled has not read them since: their silence
        then says nothing)."""
        gs = self.gs
        facts = self.facts(t)
        actions, causes, sources = station_decide(
            gs.cs, gs.safety_settings(), t, facts.age_s, facts.link_lost,
            facts.estimate_bad, facts.above_ceiling, gs.estops,
        )  # fmt: skip
        lost = [r for r in gs.fleet if r.flying and int(gs.cs[r.index, CS.SAFETY_NOW]) & _MOCAP_LOST_BIT]
        if not actions.any() and not lost:
            return
        for r in lost:  # whoever else's rule lands it, it cannot be position-controlled now
            r.status = Status.LOST
            r.link.land()  # its autopilot's own LAND
            gs.journal.event(t, r.name, "mocap_lost", self._own_text(r.index, RULE_MOCAP_LOST, facts))
        own = {i: self._own_text(i, int(causes[i]), facts) for i in range(len(gs.fleet)) if sources[i] == i}
        for r in gs.fleet:
            a, cause, src = int(actions[r.index]), int(causes[r.index]), int(sources[r.index])
            if a != ACT_NONE and r not in lost:
                self._carry_out(r, a, cause, src, own, facts, t, actions)
        act(gs.cs, actions)

    def facts(self, t: float) -> Facts:
        """What only a flight knows, gathered for the rules."""
        gs = self.gs
        n = len(gs.fleet)
        now = gs.t0 + t
        f = Facts(np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), [""] * n, [math.inf] * n)
        for r in gs.fleet:
            i = r.index
            f.age_s[i] = math.inf if r.status is Status.LOST else now - r.accepted
            link_age = gs.last_poll - r.link.tm.t_rx
            f.link_lost[i] = r.status in (Status.SILENT, Status.TAKEN) or (
                r.flying and link_age > gs.safety.link_timeout_s
            )
            if not r.flying:
                continue
            p = gs.cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 3].tolist()  # plain floats
            f.ceiling[i] = ceiling_m(float(gs.st.cp[i, CP.HEIGHT]), float(gs.cs[i, CS.R + 2]))
            f.above_ceiling[i] = p[2] > f.ceiling[i] and not r.landing.handed
            bad = estimate_problem(gs, r, p, ESTIMATE_FLIGHT_M)
            if not bad:
                r.bad_estimate_since = None
                continue
            if r.bad_estimate_since is None:
                r.bad_estimate_since = now
            f.estimate_bad[i] = now - r.bad_estimate_since > ESTIMATE_GRACE_S
            f.estimate_why[i] = bad
        return f

    def _own_text(self, i: int, cause: int, facts: Facts) -> str:
        """Why vehicle ``i``'s own rule ``cause`` acts, as its event says it."""
        gs = self.gs
        r = gs.fleet[i]
        x, y, z = gs.cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 3].tolist()
        where = f"({x:.2f}, {y:.2f}, {z:.2f}) m"
        if cause == RULE_GEOFENCE:
            return f"geofence at {where}"
        if cause == RULE_ARENA:
            return f"outside the arena at {where}"
        if cause == RULE_SEPARATION:
            return self._separation_text()
        if cause == RULE_MOCAP_LOST:
            age = facts.age_s[i]
            why = f"{age:.2f} s without a plausible pose"
            return why + (f" (poses rejected: {r.rejection})" if r.rejection else "")
        if cause == RULE_LINK_LOST:
            return f"{gs.last_poll - r.link.tm.t_rx:.2f} s without a message"
        if cause == RULE_ESTIMATE:
            return facts.estimate_why[i]
        if cause == RULE_CEILING:
            return (
                f"above its ceiling: at {z:.2f} m, allowed {facts.ceiling[i]:.2f} m (planned height + margin)"
            )
        if cause == RULE_ESTOP:
            return "operator e-stop (second)" if gs.estops >= 2 else "operator e-stop"
        return RULES[cause].name

    def _separation_text(self) -> str:
        gs = self.gs
        judged = np.array([0.0 if r.lost else 1.0 for r in gs.fleet])
        sft = gs.safety_settings()
        a, b, d = separation_rule(gs.cs[:, CS.OWN + CH.P : CS.OWN + CH.P + 3], judged, sft[SF.MINSEP])
        names = gs.fleet.names
        return f"separation {names[a]}-{names[b]} {d:.2f} m < {gs.safety.min_separation_m:.2f} m"

    def _others_text(self, cause: int, src: int, own: dict[int, str], actions: np.ndarray) -> str:
        """Why a vehicle acts on another's rule (``src``'s, of code ``cause``)."""
        gs = self.gs
        s = gs.fleet[src]
        if cause == RULE_MOCAP_LOST:
            return f"{s.name} lost mocap"
        if cause == RULE_LINK_LOST:
            return f"{s.name} {'taken by its autopilot' if s.status is Status.TAKEN else 'lost its link'}"
        if cause in (RULE_SEPARATION, RULE_ESTOP):
            return own.get(src) or self._own_text(src, cause, _NO_FACTS)
        killed = int(actions[src]) == ACT_KILL or s.killed
        return f"leader {'killed' if killed else 'landing'} ({own.get(src, RULES[cause].name)})"

    def _carry_out(
        self, r: VehicleRecord, a: int, cause: int, src: int, own: dict[int, str], facts: Facts, t: float,
        actions: np.ndarray,
    ) -> None:  # fmt: skip
        """One vehicle's decision over MAVLink (and in its record)."""
        gs = self.gs
        i = r.index
        why = own[i] if src == i else self._others_text(cause, src, own, actions)
        if a == ACT_LOST:
            if r.flying:  # a silent link (the autopilot's own failsafe acts): once
                r.status = Status.SILENT
                gs.journal.event(t, r.name, "link_lost", why)
        elif a == ACT_KILL:
            self.actions.kill(i, t, why)
        elif a == ACT_HOLD:
            self.actions.hold(i, t, why)
        elif a == ACT_LAND and src == i and cause == RULE_CEILING:
            self._ceiling(r, t, why)
        elif a == ACT_LAND:
            self.actions.land(i, t, why)

    def _ceiling(self, r: VehicleRecord, t: float, why: str) -> None:
        """The height ceiling rule's landing: an autopilot whose own LAND is gentle is handed
        to it at once; one whose LAND from the air is too fast (PX4: 0.44 m/s at contact,
        measured) is held and flown down by position targets from its planned height, then
        handed over on the floor."""
        gs = self.gs
        gs.journal.event(t, r.name, "ceiling", why)
        gs.journal.intervene(t, r.name, why)
        if r.link.dialect.lands_gently:
            self.landings.handover(r, t, why)
            return
        i = r.index
        x, y, z = (float(c) for c in gs.cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 3])
        top = ceiling_m(float(gs.st.cp[i, CP.HEIGHT]), float(gs.cs[i, CS.R + 2]))
        r.landing.descent = (x, y, min(z, top - CEILING_MARGIN_M), t)
        self.actions.land(i, t, why)


_MOCAP_LOST_BIT = 1 << RULE_MOCAP_LOST
_NO_FACTS = Facts(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), [], [])


def estimate_problem(gs: StationState, r: VehicleRecord, p: Sequence[float], bound_m: float) -> str:
    """With poses independent of the autopilots (mocap): how far vehicle ``r``'s own position
    estimate (LOCAL_POSITION_NED, at most 0.5 s old) is from its pose ``p`` (3,) [m], if
    beyond ``bound_m`` ("" if within, or if there is nothing to compare). Plain floats: the
    supervisor asks for every vehicle on every tick."""
    tm = r.link.tm
    if not gs.poses.independent or tm.position is None or gs.last_poll - tm.t_position > 0.5:
        return ""
    est = tm.position
    off = math.dist(est, p)
    if off <= bound_m:
        return ""
    dialect = r.link.dialect
    dz = est[2] - p[2]
    if abs(dz) > ORIGIN_ALTITUDE_M and math.dist(est[:2], p[:2]) <= bound_m:
        # only the height is off, by tens or hundreds of metres: an EKF origin whose
        # altitude is the site's (PX4 SIH with its origin at 488 m: local z -488 m)
        hint = (
            f"its height is {dz:+.1f} m off while x and y agree: the EKF origin's altitude is not "
            "the lab floor's; set the origin (SET_GPS_GLOBAL_ORIGIN) with the altitude the "
            "estimator's height reference measures at the floor"
            + dialect.origin_hint
            + " (docs/lab-guide.md, 'The EKF origin')"
        )
    else:
        hint = "is vision fused? " + dialect.vision_hint
    return (
        f"{r.name}'s own position estimate ({est[0]:.2f}, {est[1]:.2f}, {est[2]:.2f}) m is {off:.2f} m "
        f"from mocap ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m (allowed {bound_m:g} m; {hint})"
    )
