"""The flight loop, one tick at a time, as named steps (:meth:`FlightLoop.tick`):

pace -> ingest poses -> supervise -> control -> command -> drive modes -> read links -> log
-> finish.

Each step reads and writes the station (``gs``) and the loop's own state (this object: the
schedule's pacing, the heartbeat and status timers, the landing timer, the end reason)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ...ground.estimation import CH
from ...ground.law import law_command, law_flies
from ...ground.mission import CS, MP, PH_FORMATION, PHASE_NAMES, avoids, consume_sample, control_tick_for
from ...interfaces.link.mavlink import LANDED_NAMES
from ...interfaces.mocap.plausibility import implausible
from ...interfaces.poses import Pacing
from .config import DISARM_TIMEOUT_S
from .view import log_rows, show_status

if TYPE_CHECKING:
    from ...interfaces.poses import Pose
    from .commands import Commander
    from .context import StationState
    from .landings import Landings
    from .record import VehicleRecord
    from .schedule import Schedule
    from .supervisor import Supervisor

#: the flight ends at the latest this long after the scenario's end [s]
OVERTIME_S = 10.0
#: the live view refreshes this often [s]
STATUS_EVERY_S = 0.5


@dataclass
class Steps:
    """The station's parts a tick calls."""

    supervisor: Supervisor
    schedule: Schedule
    commander: Commander
    landings: Landings


class FlightLoop:
    """The loop of one flight of ``gs`` (the station's state, after pre-flight), calling
    ``steps``."""

    def __init__(self, gs: StationState, steps: Steps) -> None:
        self.gs = gs
        self.steps = steps
        sc = gs.sc
        self.dt = 1.0 / sc.rates.control_hz
        self.link_every = max(1, round(sc.rates.control_hz / sc.link.rate_hz))
        self.control_tick: Any = control_tick_for(avoids(gs.st.cp))  # the avoidance filter's code if it flies
        self.pacing = Pacing(t0=gs.t0, dt=self.dt)
        self.t_end = gs.st.t_end + OVERTIME_S
        self.last_hb = -1.0
        self.next_status = 0.0
        self.t_all_landed: float | None = None
        self.newest: float | None = None  # the newest pose's arrival this tick [s, clock]
        for r in gs.fleet:
            r.phase = int(gs.cs[r.index, CS.PHASE])

    def run(self) -> str:
        """Tick until the flight ends; returns why it ended."""
        while True:
            reason = self.tick()
            if reason:
                return reason

    def tick(self) -> str:
        """One tick; returns why the flight ended, or ""."""
        t = self.pace()
        self.ingest(t)
        self.steps.supervisor.supervise(t)
        self.control(t)
        self.command(t)
        self.drive_modes(t)
        self.read_links(t)
        self.log(t)
        return self.finish(t)

    def pace(self) -> float:
        """Wait for this tick (the pose source knows how: a mocap frame, or the schedule);
        returns its flight time [s]."""
        t = self.gs.poses.pace(self.gs.clock, self.pacing)
        self.gs.timing.tick_times.append(t)
        return t

    def ingest(self, t: float) -> None:
        """Every new pose -> plausibility -> the vehicle's estimator (eq 12) and touchdown
        meter; each new reason for a rejection is logged once."""
        gs = self.gs
        for pose in gs.poses.drain(gs.t0):
            self.newest = pose.t if self.newest is None else max(self.newest, pose.t)
            r = gs.fleet.named(pose.name)
            r.seen.append(pose.t)
            self._accept(r, pose, t)

    def _accept(self, r: VehicleRecord, pose: Pose, t: float) -> None:
        gs = self.gs
        i, p, q = r.index, pose.p, pose.q
        velocity = gs.cs[i, CS.OWN + CH.OUT1 : CS.OWN + CH.OUT1 + 3]
        why = implausible(r.last_pose, pose.ts, p, q, gs.safety.max_speed_m_s, gs.poses.frame_dt, velocity)
        if why:
            if why != r.rejection:
                gs.journal.event(t, r.name, "mocap_rejected", why)
            r.rejection = why
            return
        r.rejection = ""
        r.last_pose = (pose.ts, p, q)
        r.accepted = pose.t
        consume_sample(gs.cs, gs.st.cp, i, pose.ts, p[0], p[1], p[2], q[0], q[1], q[2], q[3], gs.ev, gs.evn)
        self.steps.landings.touchdown(r, t, pose.ts, float(p[2]))

    def control(self, t: float) -> None:
        """The shared compiled controller at the schedule's mission time, and a user's
        formation law for the followers it flies."""
        gs = self.gs
        cp = gs.st.cp
        t_mission = self.steps.schedule.mission_time(t, self.dt)
        self.control_tick(gs.cs, cp, gs.st.tp, gs.st.mp, t_mission, self.dt, gs.ev, gs.evn)
        if gs.law is not None:
            for r in gs.fleet:
                if law_flies(gs.cs, cp, r.index):
                    law_command(gs.cs, cp, r.index, *gs.law(gs.cs, cp, r.index, t_mission, self.dt))

    def command(self, t: float) -> None:
        """Every link tick, each flying vehicle's setpoint (a handed-over one flies its
        autopilot's own LAND)."""
        gs = self.gs
        frame = self.newest
        if frame is not None:  # arrival -> command ready
            gs.timing.cmd_latency.append(gs.clock.now() - frame)
            self.newest = None
        if self.pacing.k % self.link_every:
            return
        for r in gs.fleet:
            if r.flying and not r.landing.handed:
                self.steps.commander.send(r, t)
        if frame is not None:  # arrival -> every vehicle's command sent
            gs.timing.send_latency.append(gs.clock.now() - frame)

    def drive_modes(self, t: float) -> None:
        """Per vehicle: phase changes logged (and checked), the end of its flight, arming and
        the mode by state."""
        gs = self.gs
        for r in gs.fleet:
            ph = int(gs.cs[r.index, CS.PHASE])
            if ph != r.phase:
                gs.journal.event(t, r.name, "phase", PHASE_NAMES[ph])
                if r.index == 0 and gs.external and PH_FORMATION in (ph, r.phase):
                    gs.switch_started = t  # to its mission, or back from it
                r.phase = ph
                self.steps.schedule.check_progress(r.index, ph, t)
            if not r.flying or self.steps.landings.ending(r, ph, t):
                continue  # handed to its autopilot's LAND: landed, disarmed by its state
            self.steps.commander.drive(r, ph, t)

    def read_links(self, t: float) -> None:
        """Telemetry after the commands (not needed to compute them: the watchdogs and the
        mode logic use what arrived up to the previous tick), what the autopilots refused or
        reported, and the station's 1 Hz heartbeat."""
        gs = self.gs
        for r in gs.fleet:
            r.link.poll()
        gs.last_poll = gs.clock.now()
        for r in gs.fleet:
            self.steps.commander.refusals(r, t)
            self.steps.commander.alarms(r, t)
        if t - self.last_hb >= 1.0:
            for r in gs.fleet:
                r.link.heartbeat()
            self.last_hb = t

    def log(self, t: float) -> None:
        """A log row per vehicle once every body has a pose; the log handed to its writer
        once a second; the live view."""
        gs = self.gs
        if np.all(gs.cs[:, CS.NSAMP] > 0):
            log_rows(gs, t)
        if gs.journal.writer is not None:
            gs.journal.writer.maybe_flush()
        if gs.live and t >= self.next_status:
            show_status(gs, t)
            self.next_status = t + STATUS_EVERY_S

    def finish(self, t: float) -> str:
        """Why the flight ends now, or "": once every vehicle is handed to its autopilot's
        LAND (or lost to it, or killed) and every reachable one is seen disarmed; or when
        they do not confirm disarming within :data:`DISARM_TIMEOUT_S`; or at the time limit."""
        gs = self.gs
        self.pacing.k += 1
        fleet = gs.fleet
        landing = all(r.killed or r.lost or r.landing.handed for r in fleet)
        if landing and (t - self.steps.schedule.hold_s > gs.st.mp[MP.T_TAKEOFF] or gs.journal.aborted):
            self.t_all_landed = t if self.t_all_landed is None else self.t_all_landed
            armed = [r.name for r in fleet if not r.killed and not r.silent and r.link.tm.armed]
            if not armed and all(r.killed or r.lost or r.landing.done for r in fleet):
                return "all vehicles landed"
            if t - self.t_all_landed > DISARM_TIMEOUT_S:
                return self._unconfirmed(t, armed)
        else:
            self.t_all_landed = None
        return "time limit" if t > self.t_end else ""

    def _unconfirmed(self, t: float, armed: list[str]) -> str:
        gs = self.gs
        reason = f"landed, but {', '.join(armed)} did not confirm disarming"
        refused = [gs.fleet.named(n).last_refusal for n in armed if gs.fleet.named(n).last_refusal]
        said = gs.fleet.named(armed[-1]).landing.reported
        if refused:
            reason += f" (last refusal: {refused[-1]})"
        elif said >= 0:  # never disarmed by the station: its land detector disagreed
            reason += f" (its land detector: {LANDED_NAMES.get(said, str(said))})"
        gs.journal.event(t, armed[0], "disarm_unconfirmed", reason)
        return reason
