"""The ground station (``formflight fly``): poses in, the shared compiled controller, MAVLink
out, a safety supervisor, a live status view and a flight log flushed every second. Built as
the simulator is: one object per concern, the tick as named steps, one record per vehicle.

- the autopilot's dialect (PX4, ArduPilot: modes, streams, parameters, take-off, landing)
  lives in :mod:`formflight.interfaces.link` (``MavlinkVehicle.dialect``);
- the poses come from a :class:`formflight.interfaces.poses.PoseSource` (mocap through
  ``motioncapture``, the autopilots' own estimates, or a plugin);
- time comes from one clock (:mod:`formflight.clock`: real time, or lockstep with a
  simulated lab);
- :mod:`.record` (one :class:`VehicleRecord` per vehicle, its status one enum),
  :mod:`.preflight` (the named checks before take-off), :mod:`.tick` (the loop:
  pace, ingest poses, supervise, control, command, drive modes, read links, log, finish),
  :mod:`.supervisor` (the compiled safety rules decide; :mod:`.actions` carries the decisions
  out), :mod:`.commands` (setpoints and modes), :mod:`.schedule` (holds and progress),
  :mod:`.landings` (the end of flight), :mod:`.journal` (events, interventions, alarms),
  :mod:`.logwriter` and :mod:`.view`.

Safety (defaults; docs/lab-guide.md): geofence = arena shrunk by ``geofence_margin_m``
(outside: that vehicle lands; outside the arena itself it lands too, or is killed when the
scenario says ``arena.exit_action = "kill"``), minimum separation (all land), per-body mocap
loss > ``mocap_timeout_s`` without a plausible pose (that vehicle lands on its autopilot's
own LAND, the others do ``on_loss``), link loss > ``link_timeout_s`` (its own failsafe acts;
the others do ``on_loss``), implausible poses rejected, operator e-stop (SIGINT: first = all
land, second = all kill), an autopilot's own estimate far from mocap (that vehicle lands), a
height ceiling, a take-off that did not happen (aborted: all land), refused commands. The
flight ends when every vehicle's heartbeat confirms it is disarmed.
"""

from __future__ import annotations

import dataclasses
import gc
import os
import signal
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...clock import Clock, RealClock
from ...errors import UserError
from ...ground.control import CP
from ...ground.law import load_law
from ...interfaces.link.mavlink import MavlinkVehicle
from ...interfaces.poses import pose_source
from ...log import LOG_FIELDS
from ...realtime import raise_priority
from ...ui import console
from ...vehicle.airframe import VP
from ..packing import run_info, run_meta, setup
from ..state import new_state
from .actions import Actions
from .commands import Commander
from .config import (
    ARM_TIMEOUT_S,
    DISARM_TIMEOUT_S,
    ESTIMATE_ERROR_M,
    MAX_REFUSALS,
    OPTIONAL_TELEMETRY_HZ,
    TAKEN_CONFIRM_S,
    TAKEOFF_TOLERANCE_M,
    TAKEOFF_WAIT_S,
    FlightResult,
    SafetyConfig,
)
from .context import StationState, Timing
from .journal import Journal
from .landings import Landings
from .logwriter import FlightLogWriter
from .meta import end_of_flight_meta, warm_kernels
from .preflight import run_preflight
from .record import Fleet, Status, VehicleRecord
from .schedule import Schedule
from .supervisor import Supervisor
from .tick import FlightLoop, Steps
from .view import VehicleStatus, status_table

if TYPE_CHECKING:
    from ...scenario import Scenario

__all__ = [
    "ARM_TIMEOUT_S",
    "DISARM_TIMEOUT_S",
    "ESTIMATE_ERROR_M",
    "MAX_REFUSALS",
    "OPTIONAL_TELEMETRY_HZ",
    "TAKEN_CONFIRM_S",
    "TAKEOFF_TOLERANCE_M",
    "TAKEOFF_WAIT_S",
    "FlightLogWriter",
    "FlightResult",
    "GroundStation",
    "SafetyConfig",
    "Status",
    "VehicleStatus",
    "status_table",
    "warm_kernels",
]

COMMANDS = ("attitude", "acceleration", "position")


class GroundStation(StationState):
    """Flies a scenario (see the module docstring): :meth:`fly` runs pre-flight, the loop and
    the end of the flight. ``mocap``: a pose source URL (``vicon://HOST``, ``mavlink``,
    ``plugin:module:factory``); ``links``: per vehicle name a MAVLink URL; ``clock``: real
    time by default (:mod:`formflight.clock`)."""

    def __init__(
        self,
        sc: Scenario,
        mocap: str,
        links: dict[str, str],
        log_dir: Path,
        dialect: str = "px4",
        safety: SafetyConfig | None = None,
        live: bool = True,
        preflight_timeout_s: float = 10.0,
        signing_key: str | None = None,
        command: str = "attitude",
        vision_hz: float = 30.0,
        allow_unsafe_failsafe: bool = False,
        feed: Any = None,
        clock: Clock | None = None,
    ) -> None:
        if not 0.0 <= vision_hz <= 200.0:
            raise UserError(f"--vision-rate = {vision_hz}: allowed 0 (off) to 200 Hz")
        if command not in COMMANDS:
            raise UserError(f"--command = {command!r}: allowed {', '.join(COMMANDS)}")
        self.clock = clock or RealClock()
        self.journal = Journal(feed)
        self.preflight_timeout_s = preflight_timeout_s
        self.allow_unsafe_failsafe = allow_unsafe_failsafe
        self.unsafe_failsafes, self.gain_advice = [], []  # warned about and flown anyway (meta.json)
        self.command = command
        self.sc = sc
        self.st = setup(sc)
        self.names = list(self.st.names)
        missing = [n for n in self.names if n not in links]
        extra = [n for n in links if n not in self.names]
        if missing or extra:
            raise UserError(
                f"--vehicle: scenario vehicles are {', '.join(self.names)}; "
                f"missing {missing or '-'}, unknown {extra or '-'}"
            )
        self.mocap_url = mocap
        self.poses = pose_source(mocap, self.names, self.clock, sc.mocap.rate_hz or sc.rates.mocap_hz)
        # poses that are not independent of the autopilots are not sent back to them as
        # vision (an estimator fed with itself), and the separation rule keeps their error apart
        self.vision_hz = vision_hz if self.poses.independent else 0.0
        base = safety or SafetyConfig.from_scenario(sc)
        self.safety = dataclasses.replace(
            base, min_separation_m=base.min_separation_m + 2.0 * self.poses.error_m
        )
        self._sf_of, self._sf, self._sft = None, np.zeros(0), ()
        self.signing_secret = None
        if signing_key is not None:
            from ...interfaces.link.mavlink import load_signing_key

            self.signing_secret = load_signing_key(signing_key)
        self._build_fleet(links, dialect)
        self.log_dir = Path(log_dir)
        self.live = live and console.is_terminal
        self.live_view = None
        self.status_prev = self.clock.now()
        self.estops = 0
        self.external = sc.leader.path.external
        self.law = load_law(sc.control.law) if sc.control.law else None
        self.switch_started = -float("inf")  # when the external leader's planned mode last changed
        self.t0, self.last_poll = 0.0, -float("inf")
        self.preflight_s = self.warm_s = 0.0
        self.niceness = os.nice(0)
        self.timing = Timing()
        self.loop: FlightLoop | None = None
        self.vision_relayed = False
        self.actions = Actions(self)
        self.landings = Landings(self)
        self.supervisor = Supervisor(self, self.actions, self.landings)
        self.schedule = Schedule(self, self.actions)
        self.commander = Commander(self, self.actions)

    def _build_fleet(self, links: dict[str, str], dialect: str) -> None:
        """The controller's arrays (the simulator's own constructor) and one record per
        vehicle, its hover thrust the scenario's until its autopilot's is read."""
        state = new_state(self.st, events=4096)
        self.cs, self.ev, self.evn = state.cs, state.ev, state.evn
        fmax = 4.0 * self.st.vp[:, VP.FMAX]
        weight = self.st.cp[:, CP.MASS] * self.st.cp[:, CP.G]
        records = []
        for i, n in enumerate(self.names):
            link = MavlinkVehicle(
                n,
                links[n],
                dialect,
                signing_key=self.signing_secret,
                command=self.command,
                clock=self.clock.now,
            )
            records.append(VehicleRecord(n, i, link, float(weight[i]), float(weight[i] / fmax[i])))
        self.fleet = Fleet(records)
        self.vehicles = {r.name: r.link for r in records}
        self.log_buf = np.zeros((len(self.names), len(LOG_FIELDS)))

    def on_sigint(self, *_a: object) -> None:
        self.estops += 1

    def warm_up(self) -> None:
        """Compile (or load from the cache) the controller before any vehicle is contacted."""
        warm_kernels(self.st)

    def preflight(self, timeout_s: float | None = None) -> None:
        """The checks before take-off (:mod:`.preflight`)."""
        run_preflight(self, self.preflight_timeout_s if timeout_s is None else timeout_s)

    def fly(self, duration_s: float | None = None) -> FlightResult:
        """Pre-flight, the loop, the end of flight; the flight log in ``log_dir``."""
        if duration_s is not None:
            from ...scenario import with_overrides

            self.sc = with_overrides(self.sc, {"duration_s": duration_s}, source="--duration")
            self.st = setup(self.sc)
        meta = self._meta()
        self._start()
        t = self.clock.now()
        try:
            self.preflight()
        except BaseException:
            self.poses.close()
            raise
        self.preflight_s = self.clock.now() - t
        self.journal.writer = FlightLogWriter(self.log_dir, meta)
        old = signal.signal(signal.SIGINT, self.on_sigint)
        reason = ""
        try:
            reason = self._loop()
        finally:
            self._end(old)
        completed, reason = self.journal.outcome(reason, clean=all(r.flying for r in self.fleet))
        return FlightResult(completed, reason, self.events, self.log_dir)

    def _meta(self) -> dict:
        meta = run_meta(self.sc, run_info(self.sc, self.st, self.sc.seed))
        meta.update(
            {
                "position": "meas",
                "position_source": self.poses.describe,
                "min_separation_m": self.safety.min_separation_m,
                "names": self.names,
                "mocap": self.mocap_url,
                "links": {r.name: r.link.url for r in self.fleet},
            }
        )
        return meta

    def _start(self) -> None:
        """Compile before any contact; then the process's priority up."""
        from ...precompile import cache_is_warm

        if not cache_is_warm():
            console.print(
                "compiling the controller before any vehicle is contacted (a first run on this "
                "version; `formflight warm` does it ahead of time)"
            )
        t = time.perf_counter()  # compiling takes wall time, whatever the flight's clock
        self.warm_up()
        self.warm_s = time.perf_counter() - t
        if self.warm_s > 1.0:
            console.print(f"controller compiled in {self.warm_s:.1f} s; pre-flight checks begin now")
        self.niceness = raise_priority()  # start-up done: the loop (and the mocap reader) first
        if self.poses.error_m > 0:
            console.print(
                f"positions are the autopilots' own estimates ({self.poses.describe}), not mocap: "
                f"the separation rule keeps {2 * self.poses.error_m:.2f} m more "
                f"({self.safety.min_separation_m:.2f} m)"
            )

    def _loop(self) -> str:
        if self.live:
            from rich.live import Live

            self.live_view = Live(console=console, refresh_per_second=4, transient=False)
            self.live_view.start()
        gc.collect()
        gc.freeze()  # start-up objects out of the cyclic collector's scans: no long pauses in flight
        self.vision_relayed = self.poses.relaying  # the reader sends vision (meta.json)
        self.t0 = self.clock.now()
        self.loop = FlightLoop(self, Steps(self.supervisor, self.schedule, self.commander, self.landings))
        return self.loop.run()

    def _end(self, old_handler: Any) -> None:
        """Every way out of the loop: the live view stopped, SIGINT restored, every vehicle
        left safe (:meth:`Landings.leave_safe`), the pose source finished (its relay left
        running for vehicles still armed), the log closed with the end-of-flight figures."""
        if self.live_view is not None:
            self.live_view.stop()
        signal.signal(signal.SIGINT, old_handler)
        t = self.clock.now() - self.t0
        left = self.landings.leave_safe(t)  # never a non-neutral last command
        if left and self.poses.relaying:
            self.journal.event(
                t,
                left[0],
                "left_to_relay",
                f"{', '.join(left)} still armed: the vision relay lands them and goes on until disarm",
            )
        for name, count in self.poses.finish(left).items():
            self.vehicles[name].sent_by_kind["vision"] = count
        extra = {
            "preflight_s": self.preflight_s,
            "compile_s": self.warm_s,
            "niceness": self.niceness,
            "vision_relayed": self.vision_relayed,
        }
        assert self.journal.writer is not None
        self.journal.writer.close(
            end_of_flight_meta(self, self.schedule, self.loop.pacing if self.loop else None, extra)
        )
