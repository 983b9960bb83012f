"""The end of each vehicle's flight (:mod:`formflight.worlds.landing` holds the rules): the
hand-over to its autopilot's own LAND at the floor, the disarm once its land detector and
mocap agree, the touchdown meter, and what every way out of the loop leaves behind."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ...ground.estimation import CH
from ...ground.mission import CS, PH_LAND, PH_LANDED
from ...interfaces.link.mavlink import LANDED_NAMES, LANDED_ON_GROUND
from ..landing import DISARM_REPEAT_S, HARD_TOUCHDOWN_M_S, LAND_REPEAT_S, LANDED_STATE_FRESH_S

if TYPE_CHECKING:
    from .context import StationState
    from .record import VehicleRecord

#: MAV_CMD_COMPONENT_ARM_DISARM (its accepted ack says the station's disarm did it)
_ARM_DISARM = 400
#: how long every way out of the loop repeats the neutral command and the LAND [s]
LEAVE_S = 1.0


class Landings:
    """Per vehicle, per tick: :meth:`ending`; per pose: :meth:`touchdown`; at the end:
    :meth:`leave_safe`."""

    def __init__(self, gs: StationState) -> None:
        self.gs = gs

    def handover(self, r: VehicleRecord, t: float, why: str) -> None:
        """Hand vehicle ``r`` to its autopilot's own LAND: from now on the station sends it
        no setpoint, repeats the LAND request until it is accepted and disarms it once its
        land detector and mocap agree it is down."""
        ln = r.landing
        if ln.handed or r.killed:
            return
        ln.handed_at, ln.why = t, why
        if r.silent or not (r.link.tm.armed or r.confirmed):
            return  # nothing to land (never armed), or nothing can reach it
        self.gs.journal.event(t, r.name, "autopilot_land", why)
        r.link.land()
        ln.last_request = t

    def ending(self, r: VehicleRecord, ph: int, t: float) -> bool:
        """A landing vehicle that stands at its take-off height (``Landing.low_enough``) is
        handed over; a handed-over one is driven to disarmed (:meth:`_autoland_step`). True
        once handed over: the arming and mode logic leave it alone."""
        ln = r.landing
        if not ln.handed and ph in (PH_LAND, PH_LANDED):
            z = float(self.gs.cs[r.index, CS.OWN + CH.P + 2])
            if ln.low_enough(t, z) or ph == PH_LANDED:
                self.handover(r, t, "landing: the last centimetres")
        if not ln.handed:
            return False
        self._autoland_step(r, t)
        return True

    def _autoland_step(self, r: VehicleRecord, t: float) -> None:
        """A handed-over vehicle: done once its heartbeat says disarmed; until then its LAND
        request is repeated until accepted, and it is disarmed by the station once the
        autopilot's land detector (a fresh EXTENDED_SYS_STATE ON_GROUND) and mocap agree
        (``Landing.on_ground``). Without a land detector report its own LAND disarms it."""
        gs = self.gs
        ln, v = r.landing, r.link
        if ln.done:
            return
        if not v.tm.armed:
            ln.done = True
            by_station = ln.disarms_sent > 0 and any(
                c == _ARM_DISARM and res == 0 for c, res in v.tm.acks[-8:]
            )
            ln.disarmed_by = "station" if by_station else "autopilot"
            gs.journal.event(t, r.name, "disarmed", f"by the {ln.disarmed_by}")
            return
        if not v.land_accepted() and t - ln.last_request >= LAND_REPEAT_S:
            v.land()
            ln.last_request = t
        fresh = gs.last_poll - v.tm.t_landed_state <= LANDED_STATE_FRESH_S
        detector = fresh and v.tm.landed_state == LANDED_ON_GROUND
        if fresh and v.tm.landed_state != ln.reported:  # its land detector's word, logged
            ln.reported = v.tm.landed_state
            gs.journal.event(t, r.name, "land_detector", LANDED_NAMES.get(ln.reported, str(ln.reported)))
        z = float(gs.cs[r.index, CS.OWN + CH.P + 2])
        vz = float(gs.cs[r.index, CS.OWN + CH.OUT1 + 2])
        if ln.on_ground(t, z, vz, detector) and t - ln.last_disarm >= DISARM_REPEAT_S:
            v.arm(False)
            ln.last_disarm = t
            ln.disarms_sent += 1

    def touchdown(self, r: VehicleRecord, t: float, ts: float, z: float) -> None:
        """Feed the touchdown meter one accepted pose (frame time ``ts`` [s], height ``z``
        [m]); a first contact after flight faster than ``landing.HARD_TOUCHDOWN_M_S`` marks
        the flight failed."""
        speed = r.landing.touchdown(ts, z)
        if speed is None:
            return
        self.gs.journal.event(t, r.name, "touchdown", f"{speed:.2f} m/s")
        if speed > HARD_TOUCHDOWN_M_S:
            self.gs.journal.alarm(
                t, r.name, f"hard touchdown at {speed:.2f} m/s (more than {HARD_TOUCHDOWN_M_S:g} m/s)"
            )

    def _relay_flies(self, r: VehicleRecord) -> bool:
        """Whether the vision relay will fly ``r`` down by position targets (its autopilot's
        own LAND from the air is too fast) once the station is gone."""
        up = float(self.gs.cs[r.index, CS.OWN + CH.P + 2]) - r.landing.ground_z > 0.1
        return self.gs.poses.relaying and up and not r.landing.handed and not r.link.dialect.lands_gently

    def leave_safe(self, t: float) -> list[str]:
        """On every way out of the flight loop (its end, an abort, an exception): each vehicle
        still armed and reachable gets a neutral command (level at hover thrust, or a hold
        where it is: ``MavlinkVehicle.send_neutral``) and its autopilot's LAND, repeated for
        up to :data:`LEAVE_S` until accepted. Returns the vehicles still armed (the vision
        relay then lands them and keeps vision flowing until they disarm)."""
        gs = self.gs
        fleet, clock = gs.fleet, gs.clock
        todo = [fleet.named(n) for n in fleet.still_armed()]
        deadline = clock.now() + LEAVE_S
        while todo and clock.now() < deadline:
            for r in todo:
                if not r.landing.handed:
                    r.link.send_neutral(gs.cs[r.index, CS.OWN + CH.P : CS.OWN + CH.P + 3], float(r.hover))
                if not self._relay_flies(r):
                    r.link.land()
            gs.poses.step_to(clock, clock.now() + 0.1)
            for r in fleet:
                r.link.poll()
            todo = [
                fleet.named(n)
                for n in fleet.still_armed()
                if not self._relay_flies(fleet.named(n)) and not fleet.named(n).link.land_accepted()
            ]
        left = fleet.still_armed()
        for n in left:
            ln = fleet.named(n).landing
            if not ln.handed:
                ln.handed_at, ln.why = t, "the flight loop ended"
        return left
