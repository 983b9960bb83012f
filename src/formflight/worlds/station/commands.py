"""What the station sends each vehicle: the setpoint of the command mode every link tick
(:meth:`Commander.send`), and the arming and mode logic, repeated until the autopilot's
telemetry agrees (:meth:`Commander.drive`); what the autopilots say back (refusals, alarms,
a vehicle taken out of the mode in flight)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ...command import CMD
from ...ground.control import CP
from ...ground.estimation import CH
from ...ground.mission import CS, PH_FORMATION, PH_LANDED, PH_TAKEOFF
from ...interfaces.link.mavlink import MAV_CMD_TAKEOFF, is_alarm
from ..landing import DESCENT_M_S
from .config import MAX_REFUSALS, MODE_SWITCH_S, TAKEN_CONFIRM_S, TAKEOFF_RETRY_S
from .record import Status

if TYPE_CHECKING:
    from .actions import Actions
    from .context import StationState
    from .record import VehicleRecord

#: arming and mode commands are repeated this often until telemetry agrees [s]
MODE_REPEAT_S = 0.5


class Commander:
    """Setpoints and modes for every vehicle of ``gs``."""

    def __init__(self, gs: StationState, actions: Actions) -> None:
        self.gs = gs
        self.actions = actions
        #: the autopilot flies its own take-off in this command mode (ArduCopter GUIDED:
        #: MAV_CMD_NAV_TAKEOFF) and the station sends targets from the join on
        self.own_takeoff = [r.link.dialect.flies_own_takeoff(gs.command) for r in gs.fleet]

    def flies_itself(self, i: int, ph: int) -> bool:
        """Whether vehicle i is an external leader in formation: on its own mission (PX4
        AUTO.MISSION, ArduCopter AUTO), not commanded by the station. It takes off, joins and
        lands with the others under the station's commands."""
        return self.gs.external and i == 0 and ph == PH_FORMATION

    def send(self, r: VehicleRecord, t: float) -> None:
        """The setpoint of the selected mode: attitude + thrust (the paper's split; thrust as
        a fraction, scaled by the autopilot's hover thrust), the commanded acceleration, or
        the reference with velocity/acceleration feed-forward. On the ground before take-off
        the attitude form carries idle thrust; once the controller calls a vehicle landed
        nothing more is sent (its autopilot's LAND cuts thrust, never the station); while an
        autopilot flies its own take-off nothing is sent (a target would abandon it)."""
        gs = self.gs
        v, cs, i = r.link, gs.cs, r.index
        ph = int(cs[i, CS.PHASE])
        if self.own_takeoff[i] and ph in (0, 1, PH_TAKEOFF, PH_LANDED):
            return
        if ph == PH_LANDED or (self.flies_itself(i, ph) and v.in_mission_mode()):
            return  # motors off by its LAND only / an external leader on its own mission
        ln = r.landing
        if ln.descent is not None:  # the ceiling rule's descent: position targets, coming down
            x0, y0, z0, t0 = ln.descent
            v.send_position((x0, y0, max(ln.ground_z - 0.05, z0 - DESCENT_M_S * (t - t0))))
        elif gs.command == "attitude" or ph in (0, 1):
            v.send_attitude(  # plain floats (ten vehicles: ten calls every link tick)
                cs[i, CS.CMD + CMD.Q : CS.CMD + CMD.Q + 4].tolist(),
                float(r.hover * cs[i, CS.CMD + CMD.THRUST] / r.weight),
            )
        elif gs.command == "acceleration":
            own = CS.OWN + CH.P
            v.send_acceleration(
                cs[i, CS.ACC : CS.ACC + 3],
                cs[i, own : own + 3],
                cs[i, CS.OWN + CH.OUT1 : CS.OWN + CH.OUT1 + 3],
            )
        elif ph == PH_TAKEOFF:
            # the autopilot's own take-off: a position target at the take-off height, no
            # feed-forward. PX4 spools up (COM_SPOOLUP_TIME) and ramps (MPC_TKO_RAMP_T) for
            # 4 s before it follows; fed the station's climb profile meanwhile, its loops
            # wound up and overshot by 0.27-0.34 m (measured on its SITL build)
            v.send_position((cs[i, CS.R], cs[i, CS.R + 1], gs.st.cp[i, CP.HEIGHT]))
        else:
            v.send_velocity_acceleration(
                cs[i, CS.R : CS.R + 3], cs[i, CS.RV : CS.RV + 3], cs[i, CS.RA : CS.RA + 3]
            )

    def drive(self, r: VehicleRecord, ph: int, t: float) -> None:
        """Arming and the command mode by state, repeated every :data:`MODE_REPEAT_S` until
        telemetry agrees; the autopilot's own take-off where it flies one; a confirmed
        vehicle reported out of the mode is judged (:meth:`_check_taken`), never re-armed or
        switched back in the air (an external leader's planned switches excepted)."""
        gs = self.gs
        v, i = r.link, r.index
        mission = self.flies_itself(i, ph)
        in_mode = v.tm.armed and (v.in_mission_mode() if mission else v.in_command_mode())
        if in_mode:
            r.confirmed = True
        own = self.own_takeoff[i] and ph == PH_TAKEOFF and in_mode and not r.takeoff_accepted
        if own and t - r.takeoff_sent >= TAKEOFF_RETRY_S:
            self._autopilot_takeoff(r, t)
        if t - r.last_mode_cmd < MODE_REPEAT_S:
            return
        if ph not in (0, PH_LANDED) and r.confirmed:
            planned = i == 0 and gs.external and not in_mode and t - gs.switch_started < MODE_SWITCH_S
            if planned:  # the external leader's planned switch, repeated until it shows
                v.set_mission() if mission else v.set_offboard()
                r.last_mode_cmd = t
                return
            self._check_taken(r, t, in_mode)
        elif ph not in (0, PH_LANDED) and not in_mode:
            v.arm(True)
            v.set_offboard()
            r.last_mode_cmd = t

    def _autopilot_takeoff(self, r: VehicleRecord, t: float) -> None:
        """MAV_CMD_NAV_TAKEOFF to the take-off height (ArduCopter GUIDED: a landed copter
        ignores targets until it; ``mode_guided.cpp``), repeated every
        :data:`TAKEOFF_RETRY_S` until its COMMAND_ACK accepts it (a refusal is logged with
        the autopilot's reason by :meth:`refusals`). The height is above where it stands (its
        home), not in the mocap frame."""
        v = r.link
        if any(cmd == MAV_CMD_TAKEOFF and res == 0 for cmd, res in v.tm.acks):
            r.takeoff_accepted = True
            self.gs.journal.event(t, r.name, "autopilot_takeoff", "accepted")
            return
        v.takeoff(float(self.gs.st.cp[r.index, CP.HEIGHT]) - r.landing.ground_z)
        r.takeoff_sent = t

    def _check_taken(self, r: VehicleRecord, t: float, in_mode: bool) -> None:
        """A vehicle that was armed in the command mode and whose heartbeats now say it is
        not: its autopilot (a failsafe, its land detector) or its pilot took it. Once every
        heartbeat for :data:`TAKEN_CONFIRM_S` has said so (two at 1 Hz: one report is not
        acted on), the station stops commanding it, as a vehicle whose link is lost, and the
        rules have the others follow the loss rule (the supervisor, next tick); a report that
        does not last is logged as ``mode_report``."""
        if in_mode:
            if r.taken_since is not None:
                self.gs.journal.event(
                    t,
                    r.name,
                    "mode_report",
                    f"out of the command mode for {t - r.taken_since:.2f} s, then back",
                )
            r.taken_since = None
            return
        if r.taken_since is None:
            r.taken_since = t
        if t - r.taken_since >= TAKEN_CONFIRM_S and r.status is not Status.TAKEN:
            v = r.link
            why = "disarmed" if not v.tm.armed else f"left the command mode (custom mode {v.tm.custom_mode})"
            r.status = Status.TAKEN  # left to its autopilot: the rules' link_lost from now on
            self.gs.journal.event(
                t,
                r.name,
                "taken_by_autopilot",
                f"{why} for {t - r.taken_since:.2f} s: its autopilot or pilot has it",
            )

    def refusals(self, r: VehicleRecord, t: float) -> None:
        """Report each command the autopilot refused (its COMMAND_ACK result and STATUSTEXT
        reason; each distinct refusal logged once in a row), and abort the flight when one
        vehicle's arm or mode change has been refused :data:`MAX_REFUSALS` times before
        take-off (the others land; ``fly`` exits non-zero naming it)."""
        tm = r.link.tm
        new = tm.refusals[r.refusals_seen :]
        r.refusals_seen = len(tm.refusals)
        for _, what, result, reason in new:
            text = f"{what} {result}" + (f": {reason}" if reason else "")
            if text != r.last_refusal:
                self.gs.journal.event(t, r.name, "refused", text)
            r.last_refusal = text
            if what == "arm" or what.startswith("mode "):
                r.arm_refusals += 1
                if r.arm_refusals >= MAX_REFUSALS and not self.gs.journal.aborted and not r.confirmed:
                    self.actions.abort(t, f"{r.name}'s {text} ({r.arm_refusals} times)")

    def alarms(self, r: VehicleRecord, t: float) -> None:
        """Each new STATUSTEXT of a confirmed vehicle's autopilot that says the flight went
        wrong (:func:`formflight.interfaces.link.mavlink.is_alarm`: a crash, its own
        failsafe, an attitude failure) is logged and marks the flight failed."""
        texts = r.link.tm.texts
        if not texts or texts[-1][0] <= r.text_seen:
            return
        for tt, severity, text in texts:
            if tt > r.text_seen and r.confirmed and is_alarm(severity, text):
                self.gs.journal.alarm(t, r.name, text)
                self.gs.journal.event(t, r.name, "autopilot_alarm", text)
        r.text_seen = texts[-1][0]
