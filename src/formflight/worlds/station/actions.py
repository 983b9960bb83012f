"""Carrying out decisions: into the controller state (forced phases) and over MAVLink (a
kill). What to do is decided elsewhere (the compiled safety rules, through the supervisor;
the schedule's abort): here it is only done, once each."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ...ground.mission import CS, PH_HOLD, PH_LAND, PH_LANDED
from .record import Status

if TYPE_CHECKING:
    from .context import StationState


class Actions:
    """The station's hands (``gs``: the station whose state they act on)."""

    def __init__(self, gs: StationState) -> None:
        self.gs = gs

    def land(self, i: int, t: float, cause: str) -> None:
        """Vehicle ``i`` lands under the station's control (forced PH_LAND), once. (Who else
        lands with it, a leader's followers, is the rules' decision: the supervisor.)"""
        gs = self.gs
        cs = gs.cs
        if int(cs[i, CS.FORCE]) == PH_LAND or int(cs[i, CS.PHASE]) == PH_LANDED:
            return
        cs[i, CS.FORCE] = PH_LAND
        name = gs.fleet[i].name
        gs.journal.event(t, name, "land", cause)
        gs.journal.intervene(t, name, cause)

    def kill(self, i: int, t: float, cause: str) -> None:
        """Motors off now (MAV_CMD_COMPONENT_ARM_DISARM, forced)."""
        r = self.gs.fleet[i]
        if r.killed:
            return
        r.status = Status.KILLED
        r.link.kill()
        self.gs.journal.event(t, r.name, "kill", cause)

    def hold(self, i: int, t: float, cause: str) -> None:
        """Vehicle ``i`` holds where it is (forced PH_HOLD) unless already forced."""
        gs = self.gs
        if int(gs.cs[i, CS.FORCE]) < 0:
            gs.cs[i, CS.FORCE] = PH_HOLD
            gs.journal.event(t, gs.fleet[i].name, "hold", cause)

    def abort(self, t: float, why: str) -> None:
        """Abort the flight (``fly`` exits non-zero naming ``why``): every vehicle lands, the
        descent flown slowly by the station and the last centimetres by its autopilot's LAND
        (an autopilot's own LAND from the air touches down too fast: PX4's MPC_LAND_SPEED is
        at least 0.6 m/s, measured 0.35-0.38 m/s at contact on its SITL build)."""
        gs = self.gs
        if gs.journal.aborted:
            return
        gs.journal.aborted = why
        for r in gs.fleet:
            self.land(r.index, t, f"aborted: {why}")
