"""The mission's clock in flight: it waits (stops) before the take-off until every autopilot
confirms it is armed in the command mode, and at the end of the take-off until every vehicle
has reached its height; and it verifies, not assumes, that the take-off happened."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ...ground.control import CP
from ...ground.estimation import CH
from ...ground.mission import CS, MP, PH_FORMATION, PH_JOIN
from .config import ARM_TIMEOUT_S, TAKEOFF_TOLERANCE_M, TAKEOFF_WAIT_S

if TYPE_CHECKING:
    from .actions import Actions
    from .context import StationState


class Schedule:
    """The hold times (``hold_s`` for arming, ``takeoff_hold_s`` for the take-off [s]) and
    whether every vehicle reached its take-off height."""

    def __init__(self, gs: StationState, actions: Actions) -> None:
        self.gs = gs
        self.actions = actions
        self.hold_s = 0.0
        self.takeoff_hold_s = 0.0
        self.takeoff_reached = False

    def mission_time(self, t: float, dt: float) -> float:
        """The mission time [s] for flight time ``t``: the schedule waits before the
        take-off until every autopilot confirms it is armed and in the command mode, and at
        the end of the take-off until every vehicle is within :data:`TAKEOFF_TOLERANCE_M` of
        its take-off height: an autopilot's own take-off (PX4: COM_SPOOLUP_TIME, then
        MPC_TKO_RAMP_T; ArduCopter: TKOFF_SLEW_TIME after MAV_CMD_NAV_TAKEOFF) is given the
        time it needs. Each wait is bounded (:data:`ARM_TIMEOUT_S`, :data:`TAKEOFF_WAIT_S`):
        past it the flight is aborted."""
        self._hold_for_arming(t, dt)
        self._hold_for_takeoff(t, dt)
        return t - self.hold_s - self.takeoff_hold_s

    def _hold_for_arming(self, t: float, dt: float) -> None:
        gs = self.gs
        t_takeoff = gs.st.mp[MP.T_TAKEOFF]
        waiting = [r.name for r in gs.fleet if not r.confirmed and r.flying]
        if not waiting or gs.journal.aborted or t - self.hold_s < t_takeoff - dt:
            return
        if self.hold_s == 0.0:
            gs.journal.event(t, waiting[0], "hold_for_arming", ", ".join(waiting))
        self.hold_s = t - (t_takeoff - dt) - self.takeoff_hold_s
        if self.hold_s > ARM_TIMEOUT_S:
            self.actions.abort(
                t, f"{', '.join(waiting)} not armed in the command mode after {ARM_TIMEOUT_S:g} s of waiting"
            )

    def _hold_for_takeoff(self, t: float, dt: float) -> None:
        gs = self.gs
        cs, cp = gs.cs, gs.st.cp
        climbing = [
            r
            for r in gs.fleet
            if r.flying
            and abs(float(cs[r.index, CS.OWN + CH.P + 2]) - float(cp[r.index, CP.HEIGHT]))
            > TAKEOFF_TOLERANCE_M
        ]
        waiting = any(not r.confirmed and r.flying for r in gs.fleet)
        t_join = gs.st.mp[MP.T_JOIN]
        at_join = (
            not self.takeoff_reached and not waiting and t - self.hold_s - self.takeoff_hold_s >= t_join - dt
        )
        if at_join and not climbing:
            self.takeoff_reached = True  # once: the wait is for the take-off only
            return
        if not at_join or gs.journal.aborted:
            return
        if self.takeoff_hold_s == 0.0:
            gs.journal.event(t, climbing[0].name, "hold_for_takeoff", ", ".join(r.name for r in climbing))
        self.takeoff_hold_s = t - (t_join - dt) - self.hold_s
        if self.takeoff_hold_s > TAKEOFF_WAIT_S:
            r = climbing[0]
            z, h = float(cs[r.index, CS.OWN + CH.P + 2]), float(cp[r.index, CP.HEIGHT])
            why = (
                f"{r.name} did not reach its take-off height {h:.2f} m: at {z:.2f} m after "
                f"{TAKEOFF_WAIT_S:g} s of waiting at the end of the take-off"
            )
            gs.journal.event(t, r.name, "no_progress", why)
            self.actions.abort(t, why)

    def check_progress(self, i: int, ph: int, t: float) -> None:
        """When the join begins a vehicle must have left the pad (half its take-off height),
        when the formation begins it must be within :data:`TAKEOFF_TOLERANCE_M` of that
        height; otherwise the flight is aborted (everyone lands) naming it: "flight
        completed" means every phase was flown."""
        gs = self.gs
        r = gs.fleet[i]
        if not r.flying or gs.journal.aborted:
            return
        h = float(gs.st.cp[i, CP.HEIGHT])
        z = float(gs.cs[i, CS.OWN + CH.P + 2])
        why = ""
        if ph == PH_JOIN and z < 0.5 * h:
            why = f"{r.name} did not leave the pad: at {z:.2f} m when the take-off to {h:.2f} m ended"
        elif ph == PH_FORMATION and abs(z - h) > TAKEOFF_TOLERANCE_M:
            why = (
                f"{r.name} did not reach its take-off height {h:.2f} m: at {z:.2f} m when the formation "
                f"began (allowed {TAKEOFF_TOLERANCE_M:g} m)"
            )
        if why:
            gs.journal.event(t, r.name, "no_progress", why)
            self.actions.abort(t, why)
