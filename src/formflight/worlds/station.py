"""The real-time ground station (``formflight fly``): mocap in, the shared compiled
controller, MAVLink out, a safety supervisor, a live status view and a flight log that is
flushed every second.

Per tick (the scenario's control rate, 200 Hz by default, on the wall clock):
drain mocap samples (host-stamped, plausibility-checked) -> ``mission.consume_sample`` ->
supervisor -> ``mission.control_tick_for`` -> every link tick, SET_ATTITUDE_TARGET per vehicle
(the paper's split: position control here, attitude on the autopilot) -> mocap forwarded as
VISION_POSITION_ESTIMATE -> log row.

Safety (defaults; see docs/lab-guide.md): geofence = arena shrunk by ``geofence_margin_m``
(outside: that vehicle lands; outside the arena itself it lands too, or is killed when the
scenario says ``arena.exit_action = "kill"``), minimum separation
(all land), per-body mocap loss > ``mocap_timeout_s`` without a plausible pose (that
vehicle lands on its autopilot's own LAND, the others land), link loss > ``link_timeout_s``
without any valid message (the vehicle's own failsafe acts; the others land), implausible
mocap (NaN, absurd, jumps: the sample is rejected), operator e-stop (SIGINT: first = all
land, second = all kill), an autopilot's own estimate far from mocap (that vehicle lands), a
take-off that did not happen (aborted: all land), refused commands (reported with the
autopilot's reason; arming refused 6 times aborts). Before take-off: telemetry requested and
its rates checked, failsafe parameters read and judged (:mod:`formflight.interfaces.link.failsafe`),
every vehicle on its pad; the schedule waits for every autopilot to confirm it is armed.
The flight ends when every vehicle's heartbeat confirms it is disarmed (or after
``DISARM_TIMEOUT_S``, as not completed).
"""

from __future__ import annotations

import csv
import dataclasses
import gc
import io
import json
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from rich.markup import escape

from ..command import CMD
from ..errors import UserError
from ..ground.control import CP
from ..ground.estimation import CH
from ..ground.law import law_command, law_flies, load_law
from ..ground.mission import (
    CS,
    MP,
    PH_FORMATION,
    PH_HOLD,
    PH_JOIN,
    PH_LAND,
    PH_LANDED,
    PH_TAKEOFF,
    PHASE_NAMES,
    avoids,
    consume_sample,
    control_tick_for,
    controller_log_row,
)
from ..ground.safety import (
    ACT_KILL,
    RULE_ARENA,
    RULE_GEOFENCE,
    SF,
    airborne,
    fence_rule,
    mocap_lost,
    safety_params,
    separation_rule,
)
from ..interfaces.link import failsafe, tuning
from ..interfaces.link.mavlink import (
    APM_STREAMS,
    LANDED_NAMES,
    LANDED_ON_GROUND,
    MAV_CMD_TAKEOFF,
    MavlinkVehicle,
    is_alarm,
    link_budget,
)
from ..interfaces.link.params import raw_hex
from ..interfaces.mocap.plausibility import implausible
from ..log import LOG, LOG_FIELDS
from ..realtime import raise_priority
from ..ui import console
from ..vehicle.airframe import VP
from ..vehicle.dynamics import quat_to_euler
from .landing import (
    CEILING_MARGIN_M,
    DESCENT_M_S,
    DISARM_REPEAT_S,
    HARD_TOUCHDOWN_M_S,
    LAND_REPEAT_S,
    LANDED_STATE_FRESH_S,
    Landing,
    ceiling_m,
)
from .packing import pack_safety, run_info, run_meta, setup
from .state import new_state

if TYPE_CHECKING:
    from rich.live import Live
    from rich.table import Table

    from ..scenario import Scenario

#: after every vehicle is handed to its autopilot's LAND, how long they have to be confirmed
#: disarmed [s] (measured: PX4's land detector says ON_GROUND 1-3 s after touchdown,
#: ArduCopter's 1-2 s; docs/lab-guide.md)
DISARM_TIMEOUT_S = 10.0
#: telemetry the station asks each autopilot for [Hz] ("attitude": ATTITUDE_QUATERNION on
#: PX4, ATTITUDE on ArduPilot), and the least it accepts in pre-flight [Hz]
TELEMETRY_HZ = {"LOCAL_POSITION_NED": 50.0, "attitude": 50.0, "SYS_STATUS": 2.0}
#: asked for but not required: the autopilot's land detector (an autopilot without it is
#: disarmed by its own LAND)
OPTIONAL_TELEMETRY_HZ = {"EXTENDED_SYS_STATE": 10.0}
#: AUTOPILOT_VERSION (how integer parameters are encoded) is waited for this long before the
#: dialect's own encoding is assumed [s]
VERSION_WAIT_S = 3.0
MIN_TELEMETRY_HZ = {"LOCAL_POSITION_NED": 10.0, "attitude": 10.0, "SYS_STATUS": 0.5}
PAD_TOLERANCE_M = 0.3  # pre-flight: a vehicle must stand within this of its pad (horizontally)
ON_FLOOR_M = 0.3
#: with the autopilots' estimates as mocap (``--mocap mavlink``) each position may be off by
#: this much (measured on PX4 with simulated GPS: 0.14-0.19 m): the separation rule adds it
#: for both vehicles of a pair
ESTIMATE_ERROR_M = 0.2
#: with real mocap: the farthest a vehicle's own position estimate may be from mocap before
#: take-off, and in flight (for longer than the grace time it lands) [m, s]
ESTIMATE_PREFLIGHT_M = 0.3
ESTIMATE_FLIGHT_M = 0.5
#: an estimate whose height alone is off by more than this [m] has the wrong EKF origin altitude
ORIGIN_ALTITUDE_M = 5.0
ESTIMATE_GRACE_S = 0.5  # pre-flight: ... and no higher than this (it is on the floor, not held up)
#: a refused arm or mode change is retried with the next command (every 0.5 s); after this
#: many refusals of one vehicle the flight is aborted before take-off (everyone lands)
MAX_REFUSALS = 6
#: the schedule waits before take-off for every autopilot to confirm (by its heartbeat) that
#: it is armed and in the command mode; after this long the flight is aborted
ARM_TIMEOUT_S = 5.0
#: when the formation begins every vehicle must be within this of its take-off height [m]
TAKEOFF_TOLERANCE_M = 0.10
#: the longest the schedule waits at the end of the take-off for every vehicle to reach its
#: height [s] (PX4 in position mode: COM_SPOOLUP_TIME 1 s + MPC_TKO_RAMP_T 3 s, measured on
#: its SITL build; ArduCopter: 1.9 s from MAV_CMD_NAV_TAKEOFF to lift-off)
TAKEOFF_WAIT_S = 8.0
#: a vehicle reported out of the command mode (or disarmed) in flight for this long is left
#: to its autopilot: every heartbeat in it said so (two, at 1 Hz)
TAKEN_CONFIRM_S = 1.5
#: an external leader's planned mode changes (to its mission when the formation begins, back
#: to the command mode for the landing) are given this long to show in its heartbeats [s]
#: before it counts as taken (PX4 takes OFFBOARD only over a setpoint stream 0.8 s old)
MODE_SWITCH_S = 5.0
TAKEOFF_RETRY_S = 0.5  # ArduPilot GUIDED: MAV_CMD_NAV_TAKEOFF repeated until accepted


@dataclass(frozen=True)
class SafetyConfig:
    """The station's safety settings: the scenario's ``[safety]`` values and its vehicles'
    plausible speed (:meth:`from_scenario`, the one source of their defaults), which
    ``fly``'s options override, plus the link watchdog, which only a flight has."""

    geofence_margin_m: float
    min_separation_m: float
    mocap_timeout_s: float
    others_on_loss: str  # "land" | "hold" | "continue"
    max_speed_m_s: float  # Table I's 12 m/s (vehicle.max_speed_m_s): faster mocap jumps are implausible
    link_timeout_s: float = 1.5  # a flight's own: no valid message for this long [s]

    @classmethod
    def from_scenario(cls, sc: Scenario, **overrides: Any) -> SafetyConfig:
        """The scenario's rules (``overrides`` that are None keep the scenario's value)."""
        s = sc.safety
        own = {
            "geofence_margin_m": s.geofence_margin_m,
            "min_separation_m": s.separation_fraction * sc.formation.min_separation_m,
            "mocap_timeout_s": s.mocap_timeout_s,
            "others_on_loss": s.on_loss,
            "max_speed_m_s": sc.vehicle.max_speed_m_s,
        }
        return cls(**{**own, **{k: v for k, v in overrides.items() if v is not None}})


@dataclass
class FlightResult:
    completed: bool
    reason: str
    events: list = field(default_factory=list)
    log_dir: Path | None = None


@dataclass
class VehicleStatus:
    """One row of the live view."""

    name: str
    phase: str
    position: tuple
    error_m: float
    mocap_hz: float
    link_hz: float
    armed: bool
    battery_v: float
    safety: str


def status_table(t: float, rows: list[VehicleStatus]) -> Table:
    """The live view: per vehicle, phase, position, formation error, mocap and link rates,
    battery (if reported) and safety state."""
    from rich.table import Table

    tab = Table(title=f"formflight fly  t = {t:6.1f} s   (Ctrl-C: all land, twice: all kill)")
    for col in (
        "vehicle",
        "phase",
        "position [m]",
        "error [m]",
        "mocap [Hz]",
        "link rx [Hz]",
        "armed",
        "battery [V]",
        "safety",
    ):
        tab.add_column(col, justify="left" if col in ("vehicle", "phase", "safety") else "right")
    for r in rows:
        p = r.position
        tab.add_row(
            r.name,
            r.phase,
            f"{p[0]:+.2f} {p[1]:+.2f} {p[2]:.2f}",
            f"{r.error_m:.3f}",
            f"{r.mocap_hz:.0f}",
            f"{r.link_hz:.0f}",
            "yes" if r.armed else "no",
            f"{r.battery_v:.1f}" if math.isfinite(r.battery_v) else "-",
            r.safety if r.safety == "ok" else f"[bold red]{r.safety}[/]",
        )
    return tab


class FlightLogWriter:
    """``flight.csv`` (one row per vehicle per tick), ``events.csv`` and ``meta.json``.

    The control loop only formats rows into memory; once a second (:meth:`maybe_flush`) it
    hands them to a thread of its own that writes them and syncs them to the disk, so a
    crash of ``fly`` loses at most the last second or so. No file I/O happens in the loop:
    on ext4 a ``write`` can wait behind another process's ``fsync`` (the journal commit)
    for a tenth of a second or more, which would stop the mocap-driven ticks.
    """

    def __init__(self, out: Path, meta: dict) -> None:
        out.mkdir(parents=True, exist_ok=True)
        self.out = out
        (out / "meta.json").write_text(json.dumps(meta, indent=2))
        self.f = (out / "flight.csv").open("w")
        self.e = (out / "events.csv").open("w", newline="")
        self._fmt = "%.4f,%s," + ",".join(["%.7g"] * len(LOG_FIELDS)) + "\n"
        self._rows: list[str] = ["t,vehicle," + ",".join(LOG_FIELDS) + "\n"]
        self._ebuf = io.StringIO()
        self._events = csv.writer(self._ebuf)  # values hold commas ("at (x, y, z) m"): quoted
        self._events.writerow(("t", "vehicle", "event", "value"))
        self.last_flush = time.monotonic()
        self._handed: deque[tuple[str, str]] = deque()  # (rows, events) for the writer thread
        self._ready = threading.Event()
        self._closing = False
        self._writer = threading.Thread(target=self._write_handed, name="flight-log", daemon=True)
        self._writer.start()

    def _write_handed(self) -> None:
        while True:
            self._ready.wait()
            self._ready.clear()
            closing = self._closing  # read first: close() hands its last rows before setting it
            while self._handed:
                rows, events = self._handed.popleft()
                for fh, text in ((self.f, rows), (self.e, events)):
                    if text:
                        fh.write(text)
                        fh.flush()
                        os.fsync(fh.fileno())
            if closing:
                return

    def rows(self, t: float, vehicles: list[str], block: np.ndarray) -> None:
        """One CSV line per vehicle: ``block`` (n_vehicles, len(LOG_FIELDS))."""
        fmt = self._fmt
        self._rows.append("".join(fmt % (t, v, *r) for v, r in zip(vehicles, block.tolist(), strict=True)))

    def event(self, t: float, vehicle: str, event: str, value: object) -> None:
        self._events.writerow((f"{t:.4f}", vehicle, event, value))

    def maybe_flush(self, force: bool = False) -> None:
        """Hand what was logged to the writer thread (once a second, or now)."""
        now = time.monotonic()
        if force or now - self.last_flush >= 1.0:
            events = self._ebuf.getvalue()
            self._ebuf.seek(0)
            self._ebuf.truncate()
            self._handed.append(("".join(self._rows), events))
            self._rows = []
            self._ready.set()
            self.last_flush = now

    def close(self, extra_meta: dict | None = None) -> None:
        """Write out, sync and close; ``extra_meta`` (end-of-flight figures) is merged into
        meta.json."""
        self.maybe_flush(force=True)
        self._closing = True
        self._ready.set()
        self._writer.join(timeout=30.0)
        self.f.close()
        self.e.close()
        if extra_meta:
            path = self.out / "meta.json"
            meta = json.loads(path.read_text())
            meta.update(extra_meta)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(meta, indent=2))
            os.replace(tmp, path)


def _percentiles_ms(samples: Sequence[float]) -> dict[str, float] | None:
    """p50 and p99 of ``samples`` [s] in milliseconds (None without samples)."""
    if not samples:
        return None
    p50, p99 = np.percentile(np.asarray(samples), (50, 99)) * 1e3
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}


def warm_kernels(st: Any) -> None:
    """Call the station's compiled controller once on scratch arrays of the scenario setup
    ``st`` (``packing.setup``): a first call compiles, later ones load from the disk cache
    (``formflight warm`` does this ahead of a flight)."""
    state = new_state(st, events=16)
    cs, ev, evn = state.cs, state.ev, state.evn
    consume_sample(cs, st.cp, 0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, ev, evn)
    control_tick_for(avoids(st.cp))(cs, st.cp, st.tp, st.mp, 0.0, 0.005, ev, evn)
    controller_log_row(cs, 0, 0.0, np.zeros(len(LOG_FIELDS)))  # the flight log's row
    law_flies(cs, st.cp, 0)  # a user's law's wrapper (the law itself compiles on import)
    law_command(cs, st.cp, 0, 0.0, 0.0, 0.0)
    # the supervisor's rules (formflight.ground.safety), with the argument types the station uses
    airborne(0)
    mocap_lost(st.sf[SF.T_ARM], st.sf[SF.MOCAP_S], 0.0, 0.0)
    fence_rule(safety_params(st.sf), 0.0, 0.0, 0.0)
    separation_rule(cs[:, CS.OWN + CH.P : CS.OWN + CH.P + 3], np.zeros(len(st.names)), st.sf[SF.MINSEP])


class GroundStation:
    """Flies a scenario with the real-time loop (see the module docstring)."""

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
    ) -> None:
        #: a live view fed each tick's log rows and every event (``studies.live.LiveFeed``:
        #: ``offer(t, rows)``, ``event(t, vehicle, what, value)``, neither blocking), or None
        self.feed = feed
        self.preflight_timeout_s = preflight_timeout_s
        self.allow_unsafe_failsafe = allow_unsafe_failsafe
        self.unsafe_failsafes: list[str] = []  # warned about and flown anyway (meta.json)
        if not 0.0 <= vision_hz <= 200.0:
            raise UserError(f"--vision-rate = {vision_hz}: allowed 0 (off) to 200 Hz")
        # with the autopilots' own telemetry as mocap there is nothing to forward: sending a
        # vehicle its own estimate back as vision would feed its estimator with itself
        self.vision_hz = vision_hz if mocap != "mavlink" else 0.0
        if command not in ("attitude", "acceleration", "position"):
            raise UserError(f"--command = {command!r}: allowed attitude, acceleration, position")
        self.command = command
        # timing, for the benchmark: wake-up delay after a frame (mocap-driven) or after the
        # scheduled instant (telemetry-driven), and frame arrival -> command ready [s]
        self.tick_lateness: list[float] = []
        self.cmd_latency: list[float] = []
        self.send_latency: list[float] = []  # frame arrival -> all commands sent (link ticks)
        self.tick_times: list[float] = []  # flight time of every tick [s]
        self.newest_host: float | None = None
        self.tick_wake = 0.0
        self.seen_times: dict[str, deque] = {}
        self.rx_prev: dict[str, int] = {}
        self.status_prev = time.monotonic()
        self.live_view: Live | None = None
        self.telemetry_used: dict[str, float] = {}  # telemetry-as-mocap: last position consumed
        self.sc = sc
        self.st = setup(sc)
        self.names = self.st.names
        missing = [n for n in self.names if n not in links]
        extra = [n for n in links if n not in self.names]
        if missing or extra:
            raise UserError(
                f"--vehicle: scenario vehicles are {', '.join(self.names)}; "
                f"missing {missing or '-'}, unknown {extra or '-'}"
            )
        self.safety = safety or SafetyConfig.from_scenario(sc)
        self._sf_of: SafetyConfig | None = None  # the settings self._sf was packed for
        self._sf = np.zeros(0)
        self._sft: tuple[float, ...] = ()
        if mocap == "mavlink":  # positions are estimates: the separation rule keeps a margin
            self.safety = dataclasses.replace(
                self.safety, min_separation_m=self.safety.min_separation_m + 2.0 * ESTIMATE_ERROR_M
            )
        key = None
        if signing_key is not None:
            from ..interfaces.link.mavlink import load_signing_key

            key = load_signing_key(signing_key)
        self.signing_secret = key
        self.vehicles = {
            n: MavlinkVehicle(n, links[n], dialect, signing_key=key, command=command) for n in self.names
        }
        #: ArduCopter GUIDED (position, acceleration): the autopilot flies its own take-off
        #: (MAV_CMD_NAV_TAKEOFF) and the station sends targets from the join on
        self.autopilot_takeoff = dialect == "ardupilot" and command != "attitude"
        self.takeoff_sent = dict.fromkeys(self.names, -math.inf)  # when it was last sent [s]
        self.takeoff_accepted: set[str] = set()
        self.mocap_url = mocap
        self.mocap = None
        if mocap != "mavlink":
            from ..interfaces.mocap.lab import MotionCaptureSource

            self.mocap = MotionCaptureSource(mocap, self.names)
        self.log_dir = Path(log_dir)
        # the ground arrays of the one constructor the simulator uses (the vehicles are real)
        state = new_state(self.st, events=4096)
        self.cs, self.ev, self.evn = state.cs, state.ev, state.evn
        self.fmax_total = 4.0 * self.st.vp[:, VP.FMAX]
        self.weight = self.st.cp[:, CP.MASS] * self.st.cp[:, CP.G]
        #: the autopilots' hover thrust (fraction 0..1), read in pre-flight (MOT_THST_HOVER,
        #: MPC_THR_HOVER; :mod:`formflight.interfaces.link.tuning`): thrust fraction = hover x force / m g.
        #: Until read, the scenario's (weight over maximum thrust).
        self.hover = self.weight / self.fmax_total
        self.gain_advice: list[str] = []  # attitude gains unlike the scenario's (meta.json)
        self.frame_dt = 1.0 / (sc.mocap.rate_hz or sc.rates.mocap_hz) if mocap != "mavlink" else 0.02
        self.frame_clock: dict[str, float] = {}
        self.live = live and console.is_terminal
        self.estops = 0
        self.events: list[tuple[float, str, str, object]] = []
        self.lost: set[str] = set()
        self.silent: set[str] = set()  # lost their link (a subset of ``lost``)
        self.killed: set[str] = set()
        self.last_pos: dict[str, tuple[float, np.ndarray, np.ndarray] | None] = dict.fromkeys(self.names)
        self.accepted = dict.fromkeys(self.names, -math.inf)  # host time of the last plausible pose
        self.last_rejection: dict[str, str] = {}
        self.log_rows = np.zeros((len(self.names), len(LOG_FIELDS)))
        self.interventions: list[tuple[float, str, str]] = []  # supervisor landings (t, vehicle, cause)
        self.refusals_seen = dict.fromkeys(self.names, 0)  # refusals already handled, per vehicle
        self.arm_refusals = dict.fromkeys(self.names, 0)  # refused arms and mode changes
        self.last_refusal: dict[str, str] = {}  # the last refusal logged, per vehicle
        self.confirmed: set[str] = set()  # seen armed and in the command mode by telemetry
        self.taken: set[str] = set()  # confirmed, then reported out of the mode in flight
        self.taken_since: dict[str, float] = {}  # first report of being out of the mode [s]
        #: a leader the station does not fly in formation (leader.path.kind = "external"):
        #: it flies its own mission then, the station sends it nothing
        self.external = sc.leader.path.external
        #: a user's formation law (control.law, formflight.ground.law), or None
        self.law = load_law(sc.control.law) if sc.control.law else None
        self.switch_started = -math.inf  # when the external leader's expected mode last changed [s]
        self.aborted = ""  # why the flight was aborted ("" if it was not)
        self.bad_estimate_since: dict[str, float] = {}  # host time an estimate began to disagree
        self.hold_s = 0.0  # how long the schedule waited for arming confirmations [s]
        self.takeoff_hold_s = 0.0  # ... and at the end of the take-off for the heights [s]
        self.takeoff_reached = False  # every vehicle reached its take-off height
        self.t0 = 0.0
        self.missed_ticks = 0
        self.writer: FlightLogWriter | None = None
        self.preflight_s = 0.0  # how long the pre-flight checks took [s]
        self.warm_s = 0.0  # compiling or loading the controller, before any contact [s]
        self.niceness = os.nice(0)  # the process's scheduling niceness in flight
        self.last_poll = -math.inf  # when the links were last read [s, monotonic]
        #: each vehicle's end of flight: the hand-over to its autopilot's LAND, the touchdown
        #: meter, the landed test (:mod:`formflight.worlds.landing`)
        self.landing = {n: Landing() for n in self.names}
        #: what marks a flight failed besides the rules: the autopilots' critical STATUSTEXTs
        #: and hard touchdowns, as (t, vehicle, text)
        self.alarms: list[tuple[float, str, str]] = []
        self.text_seen = dict.fromkeys(self.names, -math.inf)  # the newest STATUSTEXT judged [s, host]

    # ---- events ---------------------------------------------------------------------
    def _event(self, t: float, vehicle: str, what: str, value: object = "") -> None:
        self.events.append((t, vehicle, what, value))
        if self.writer:
            self.writer.event(t, vehicle, what, value)
        if self.feed is not None:
            self.feed.event(t, vehicle, what, value)
        console.print(f"[{t:7.2f} s] {vehicle}: {what} {value}")

    def _land(self, i: int, t: float, cause: str) -> None:
        if int(self.cs[i, CS.FORCE]) != PH_LAND and int(self.cs[i, CS.PHASE]) != PH_LANDED:
            self.cs[i, CS.FORCE] = PH_LAND
            self._event(t, self.names[i], "land", cause)
            self.interventions.append((t, self.names[i], cause))
            if i == 0:  # the followers' references come from the leader: they land too
                for j in range(1, len(self.names)):
                    if self.names[j] not in self.lost:  # a lost one's autopilot is landing it
                        self._land(j, t, f"leader landing ({cause})")

    def _kill(self, i: int, t: float, cause: str) -> None:
        name = self.names[i]
        if name not in self.killed:
            self.killed.add(name)
            self.vehicles[name].kill()
            self._event(t, name, "kill", cause)
            if i == 0:
                for j in range(1, len(self.names)):
                    self._land(j, t, f"leader killed ({cause})")

    def _frame_time(self, name: str, t_host: float) -> float:
        """Mocap frame time [s] from host stamps.

        Host stamps carry the reader process's wake-up jitter and the network's (up to
        milliseconds on a busy machine), which differencing at 200 Hz turns into metres per
        second of velocity noise. Frames come on a fixed grid, so each sample is put on it: the step
        from the previous sample is rounded to whole frame periods (a dropped frame is two),
        and the grid is pulled slowly (5 % per frame) toward the host clock so it cannot drift;
        a gap of more than two periods off the grid resynchronises to the host stamp.
        """
        T = self.frame_dt
        prev = self.frame_clock.get(name)
        if prev is None:
            t = t_host
        else:
            n = max(1, round((t_host - prev) / T))
            pred = prev + n * T
            t = t_host if abs(t_host - pred) > 2.0 * T else pred + 0.05 * (t_host - pred)
        self.frame_clock[name] = t
        return t

    def warm_up(self) -> None:
        """Compile (or load from the cache) the controller before any vehicle is contacted,
        so that compiling never stalls the real-time loop nor eats the pre-flight timers."""
        warm_kernels(self.st)

    def on_sigint(self, *_a: object) -> None:
        self.estops += 1

    # ---- checks before take-off -------------------------------------------------------
    def preflight(self, timeout_s: float | None = None) -> None:
        timeout_s = self.preflight_timeout_s if timeout_s is None else timeout_s
        sc = self.sc
        # the flight's geofence (the one fence test's box, safety.py): xmin, xmax, ymin, ymax, zmax
        fence = tuple(float(v) for v in self._safety_row()[SF.FENCE : SF.FENCE + 5])
        tau, lead, refs = sc.planned_references(720)
        pts = [lead[:, :2], *refs]
        if sc.control.avoidance == "off" and len(pts) > 1:
            from ..ground.formation import closest_pair

            d, pair, when = closest_pair(pts, self.names, tau)
            if d < sc.formation.min_separation_m:  # a plan allowed to cross, and nothing to part them
                raise UserError(
                    f"refused before take-off: the planned references of {pair} come {d:.2f} m apart "
                    f"at t = {when:.1f} s of the formation phase (formation.planned_separation = "
                    f"'allow'), closer than formation.min_separation_m = {sc.formation.min_separation_m} "
                    'm, and control.avoidance is "off": set it to "cbf" to fly this plan'
                )
        for name, xy in zip(self.names, pts, strict=True):
            bad = (
                (xy[:, 0] < fence[0]) | (xy[:, 0] > fence[1]) | (xy[:, 1] < fence[2]) | (xy[:, 1] > fence[3])
            )
            if bad.any():
                k = int(np.argmax(bad))
                raise UserError(
                    f"refused before take-off: {name}'s planned path reaches ({xy[k, 0]:.2f}, "
                    f"{xy[k, 1]:.2f}) m, outside the geofence x [{fence[0]:.2f}, {fence[1]:.2f}], "
                    f"y [{fence[2]:.2f}, {fence[3]:.2f}] m"
                )
        if max(sc.leader_height, *[sc.follower_height(k) for k in range(len(sc.followers))]) > fence[4]:
            raise UserError(
                f"refused before take-off: flight height above the geofence ceiling {fence[4]:.2f} m"
            )
        for name, v in self.vehicles.items():
            setpoint = (
                "SET_ATTITUDE_TARGET" if self.command == "attitude" else "SET_POSITION_TARGET_LOCAL_NED"
            )
            need, cap = link_budget(sc.link.rate_hz, self.vision_hz, v.baud, setpoint)
            if need > 0.9 * cap:
                raise UserError(
                    f"refused before take-off: {name}'s link {v.url} carries {cap:.0f} B/s; the plan "
                    f"({sc.link.rate_hz:g} Hz {setpoint} + {self.vision_hz:g} Hz "
                    f"VISION_POSITION_ESTIMATE) needs {need:.0f} B/s "
                    f"({100 * need / cap:.0f} % of it, limit 90 %)"
                )
        relay_told: set[str] = set()  # udpin links whose vehicle's address the relay knows
        if self.mocap is not None:
            # the reader process forwards vision itself, so that it outlives the station
            # (a vehicle whose station died then lands on its own failsafe, not blind)
            relay = None
            if self.vision_hz > 0:
                links = [self.vehicles[n].relay_endpoint() for n in self.names]
                relay = {
                    "rate_hz": self.vision_hz,
                    "links": links,
                    "max_speed_m_s": self.safety.max_speed_m_s,  # the one plausibility rule, as here
                    "frame_dt": self.frame_dt,
                }
                relay_told = {
                    n for n, ln in zip(self.names, links, strict=True) if ln["dest"] or ln["kind"] != "udp"
                }
            self.mocap.start(relay=relay, key=self.signing_secret)
        t0 = time.monotonic()
        seen: dict[str, list[float]] = {n: [] for n in self.names}  # plausible poses only
        where: dict[str, np.ndarray] = {}  # the newest plausible position of each body
        rejected: dict[str, str] = {}
        expected = (sc.mocap.rate_hz or sc.rates.mocap_hz) if self.mocap else 40.0

        def slow_bodies(now: float) -> list[str]:
            rates = {n: sum(1 for t in ts if now - t <= 1.0) for n, ts in seen.items()}
            return [f"{n} ({r} Hz)" for n, r in rates.items() if r < 0.5 * expected]

        last_hb = -math.inf
        asked = dict.fromkeys(self.names, 0)  # telemetry requests sent, per vehicle
        target_told: set[str] = set()  # vehicles whose autopilot the relay knows
        optional_asked: set[str] = set()  # vehicles asked for OPTIONAL_TELEMETRY_HZ
        judged = False  # the parameters were read and found flyable
        while time.monotonic() - t0 < timeout_s:
            beat = time.monotonic() - last_hb >= 1.0  # a ground station's heartbeat: 1 Hz
            for name, v in self.vehicles.items():
                v.poll()
                if beat:
                    v.heartbeat()
                    missing = self._slow_telemetry(v, time.monotonic())
                    if missing:  # ask (again) for what does not arrive
                        v.request_streams(missing, fallback=v.dialect == "ardupilot" and asked[name] > 0)
                        asked[name] += 1
                    unread = [n for n in self._params_needed(v) if n not in v.tm.params]
                    if unread:
                        v.request_params(unread)
                    if v.tm.capabilities is None:
                        v.request_version()  # how it encodes integer parameters
                    if name not in optional_asked:  # its land detector, once
                        v.request_streams(OPTIONAL_TELEMETRY_HZ)
                        optional_asked.add(name)
                if v.dialect == "px4":
                    v.send_attitude((1.0, 0.0, 0.0, 0.0), 0.0)  # stream before OFFBOARD (PX4 needs it)
            if beat:
                last_hb = time.monotonic()
            for name, th, p, q in self._samples():
                why = implausible(None, 0.0, p, q, self.safety.max_speed_m_s, self.frame_dt)
                if why:
                    rejected[name] = why
                else:
                    seen[name].append(th)
                    where[name] = np.asarray(p, dtype=float)
            if self.mocap is not None and self.mocap.relaying:
                for name in self.names:
                    dest = self.vehicles[name].heard_from() if name not in relay_told else None
                    if dest:
                        self.mocap.relay_dest(name, dest[0], dest[1])
                        relay_told.add(name)
                    ap = self.vehicles[name].autopilot
                    if ap is not None and name not in target_told:  # for its LAND, should we die
                        self.mocap.relay_target(name, ap[0], ap[1])
                        target_told.add(name)
            now = time.monotonic()
            links_ok = all(now - v.tm.t_heartbeat < 2.0 for v in self.vehicles.values())
            telemetry_ok = not any(self._slow_telemetry(v, now) for v in self.vehicles.values())
            params_ok = all(
                all(n in v.tm.params for n in self._params_needed(v)) for v in self.vehicles.values()
            )
            # the autopilots' own readiness (their pre-arm checks), and how they encode integers
            ready_ok = not self._not_ready()
            version_ok = now - t0 >= VERSION_WAIT_S or all(
                v.tm.capabilities is not None for v in self.vehicles.values()
            )
            if links_ok and params_ok and version_ok and not judged:
                # every parameter at once, as soon as all are read: a refusal does not wait
                # for the autopilot to be ready (a vehicle that is never ready says so later)
                refused = self._check_failsafes() + self._check_tuning() + self._check_height_source()
                if refused:
                    raise UserError("refused before take-off: " + "; ".join(refused))
                judged = True
            if judged and telemetry_ok and ready_ok and not slow_bodies(now) and now - t0 >= 1.5:
                self._check_start(where)
                return
            time.sleep(0.02)
        now = time.monotonic()
        problems = []
        dead = [n for n, v in self.vehicles.items() if now - v.tm.t_heartbeat >= 2.0]
        if dead:
            problems.append(f"no heartbeat from {', '.join(dead)}")
        if slow_bodies(now):
            problems.append(f"mocap too slow or missing: {', '.join(slow_bodies(now))}")
        for name, v in self.vehicles.items():
            if name in dead:
                continue
            for typ, hz in self._slow_telemetry(v, now).items():
                problems.append(self._telemetry_problem(v, typ, hz, now))
            unread = [n for n in self._params_needed(v) if n not in v.tm.params]
            if unread:
                problems.append(f"{name}: parameters {', '.join(unread)} not read (no PARAM_VALUE)")
        for name in self._not_ready():
            text = next((tx for _, sev, tx in reversed(self.vehicles[name].tm.texts) if sev <= 4), "")
            problems.append(
                f"{name}: its own pre-arm checks do not pass (SYS_STATUS)"
                + (f"; it says: {text}" if text else "")
            )
        for name, why in rejected.items():
            problems.append(f"implausible poses of {name} ({why})")
        if self.mocap is not None and self.mocap.error:
            problems.append(self.mocap.error)
        elif self.mocap is not None and not self.mocap.connected:
            problems.append(f"no answer from the mocap server ({self.mocap_url})")
        raise UserError("refused before take-off: " + "; ".join(problems))

    @staticmethod
    def _slow_telemetry(v: MavlinkVehicle, now: float) -> dict[str, float]:
        """The telemetry of ``v`` that arrives slower than :data:`MIN_TELEMETRY_HZ`, as
        message type -> the rate to ask for [Hz]."""
        out = {}
        for key, hz in TELEMETRY_HZ.items():
            typ = key if key != "attitude" else ("ATTITUDE_QUATERNION" if v.dialect == "px4" else "ATTITUDE")
            if v.tm.rate_hz(typ, now) < MIN_TELEMETRY_HZ[key]:
                out[typ] = hz
        return out

    @staticmethod
    def _telemetry_problem(v: MavlinkVehicle, typ: str, hz: float, now: float) -> str:
        """A missing stream, with what was asked and the parameter that sets it."""
        key = "attitude" if typ.startswith("ATTITUDE") else typ
        how = "MAV_CMD_SET_MESSAGE_INTERVAL"
        if v.dialect == "ardupilot":
            how += " and REQUEST_DATA_STREAM"
            hint = f"ArduPilot: set {APM_STREAMS[typ][1]} (SRn_* of the link's serial port n) to {hz:g}"
        else:
            hint = "PX4: the link's MAVLink instance must stream it (MAV_n_MODE, MAV_n_RATE)"
        return (
            f"{v.name}: {typ} at {v.tm.rate_hz(typ, now):.0f} Hz, at least "
            f"{MIN_TELEMETRY_HZ[key]:g} Hz needed (asked {hz:g} Hz with {how}; {hint})"
        )

    def _check_failsafes(self) -> list[str]:
        """The refusal for failsafe parameters that would climb out of the arena or leave a
        vehicle flying (:mod:`formflight.interfaces.link.failsafe`), or nothing (none, or with
        ``allow_unsafe_failsafe`` a warning)."""
        ceiling = self.sc.arena.z_m[1]
        found = [
            f"{name}: {p}"
            for name, v in self.vehicles.items()
            for p in failsafe.problems(v.dialect, v.tm.params, ceiling)
        ]
        if not found:
            return []
        if self.allow_unsafe_failsafe:
            for p in found:
                console.print(f"[bold yellow]warning:[/] unsafe failsafe (--allow-unsafe-failsafe): {p}")
            self.unsafe_failsafes = found
            return []
        return [
            f"unsafe failsafe parameters (in a {ceiling:g} m lab every failsafe must land in place; "
            "docs/lab-guide.md): " + "; ".join(found)
        ]

    def _params_needed(self, v: MavlinkVehicle) -> tuple[str, ...]:
        """The parameters read from ``v`` before take-off: failsafes, thrust semantics, hover
        thrust and attitude gains (:mod:`formflight.interfaces.link.failsafe`,
        :mod:`formflight.interfaces.link.tuning`), and with its own estimate as the mocap
        (``--mocap mavlink``) its height source."""
        own = failsafe.HEIGHT_PARAMS[v.dialect] if self.mocap is None else ()
        return failsafe.PARAMS[v.dialect] + tuning.PARAMS[v.dialect] + own

    def _not_ready(self) -> list[str]:
        """The vehicles whose autopilot reports its own pre-arm checks failing (SYS_STATUS
        MAV_SYS_STATUS_PREARM_CHECK): arming them now would be refused (PX4: "Arming denied:
        Resolve system health failures first" while its estimator converges)."""
        return [n for n, v in self.vehicles.items() if v.tm.prearm_ok is False]

    def _check_height_source(self) -> list[str]:
        """With the autopilots' estimates as the mocap (``--mocap mavlink``): the refusal for
        a height source that drifts (:func:`formflight.interfaces.link.failsafe.height_problems`),
        or nothing."""
        if self.mocap is not None:
            return []
        found = [
            f"{name}: {p}"
            for name, v in self.vehicles.items()
            for p in failsafe.height_problems(v.dialect, v.tm.params)
        ]
        if not found:
            return []
        return [
            "--mocap mavlink flies on each autopilot's own position estimate, and its height "
            "would drift (docs/lab-guide.md): " + "; ".join(found)
        ]

    def _check_tuning(self) -> list[str]:
        """The refusal for a command mode the autopilot would misread (ArduCopter attitude
        thrust as a climb rate, a hover thrust that is not one), or nothing; otherwise take
        each vehicle's hover thrust, and warn when the onboard attitude gains differ from the
        scenario's ``autopilot.att_rp`` (:mod:`formflight.interfaces.link.tuning`)."""
        found = [
            f"{name}: {p}"
            for name, v in self.vehicles.items()
            for p in tuning.problems(v.dialect, v.tm.params, self.command)
        ]
        if found:
            return [f"{self.command} commands would be misread (docs/lab-guide.md): " + "; ".join(found)]
        for i, (name, v) in enumerate(self.vehicles.items()):
            self.hover[i] = tuning.hover_thrust(v.dialect, v.tm.params)
            if self.command != "position":  # in position mode the autopilot's own loops fly
                advice = tuning.advice(v.dialect, v.tm.params, self.sc.autopilot.att_rp)
                if advice:
                    self.gain_advice.append(f"{name}: {advice}")
                    console.print(f"[bold yellow]warning:[/] {escape(name)}: {escape(advice)}")
        return []

    def _estimate_problem(self, name: str, mocap_p: Sequence[float] | np.ndarray, bound_m: float) -> str:
        """With real mocap: how far the vehicle's own position estimate (LOCAL_POSITION_NED,
        at most 0.5 s old) is from its mocap position ``mocap_p`` (3,) [m], if beyond
        ``bound_m`` ("" if within, or if there is nothing to compare). Plain floats: the
        supervisor asks for every vehicle on every tick."""
        tm = self.vehicles[name].tm
        if self.mocap is None or tm.position is None or self.last_poll - tm.t_position > 0.5:
            return ""
        est = tm.position
        off = math.dist(est, mocap_p)
        if off <= bound_m:
            return ""
        ardupilot = self.vehicles[name].dialect == "ardupilot"
        dz = est[2] - mocap_p[2]
        if abs(dz) > ORIGIN_ALTITUDE_M and math.dist(est[:2], mocap_p[:2]) <= bound_m:
            # only the height is off, by tens or hundreds of metres: an EKF origin whose
            # altitude is the site's (PX4 SIH with its origin at 488 m: local z -488 m)
            hint = (
                f"its height is {dz:+.1f} m off while x and y agree: the EKF origin's altitude is not "
                "the lab floor's; set the origin (SET_GPS_GLOBAL_ORIGIN) with the altitude the "
                "estimator's height reference measures at the floor"
                + (", before EKF3 takes its own" if ardupilot else ", and EKF2_HGT_REF = 3 (vision)")
                + " (docs/lab-guide.md, 'The EKF origin')"
            )
        else:
            hint = "is vision fused? " + (
                "EK3_SRC1_POSXY/POSZ = 6, VISO_TYPE = 1"
                if ardupilot
                else "EKF2_EV_CTRL, EKF2_HGT_REF = 3 (vision)"
            )
        return (
            f"{name}'s own position estimate ({est[0]:.2f}, {est[1]:.2f}, {est[2]:.2f}) m is {off:.2f} m "
            f"from mocap ({mocap_p[0]:.2f}, {mocap_p[1]:.2f}, {mocap_p[2]:.2f}) m (allowed {bound_m:g} m; "
            f"{hint})"
        )

    def _check_start(self, where: dict[str, np.ndarray]) -> None:
        """Refuse a start where a vehicle is not on its pad (within :data:`PAD_TOLERANCE_M`
        horizontally and :data:`ON_FLOOR_M` of the floor) or two vehicles stand closer than
        the minimum separation: the wrong body, a swapped pair, or (telemetry as mocap)
        estimates that share no frame. ``where``: each vehicle's newest position [m]."""
        problems = []
        for i, name in enumerate(self.names):
            self.landing[name].ground_z = float(where[name][2])  # the height it lands back to
            bad = self._estimate_problem(name, where[name], ESTIMATE_PREFLIGHT_M)
            if bad:
                problems.append(bad)
            p, pad = where[name], self.st.pads[i]
            off = float(np.hypot(p[0] - pad[0], p[1] - pad[1]))
            if off > PAD_TOLERANCE_M or p[2] > ON_FLOOR_M:
                problems.append(
                    f"{name} is at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m, not on its pad "
                    f"({pad[0]:.2f}, {pad[1]:.2f}) m (allowed: {PAD_TOLERANCE_M:g} m from it, "
                    f"{ON_FLOOR_M:g} m above the floor)"
                )
        for a in range(len(self.names)):
            for b in range(a + 1, len(self.names)):
                pa, pb = where[self.names[a]], where[self.names[b]]
                d = float(np.linalg.norm(pa - pb))
                if d < self.safety.min_separation_m:
                    problems.append(
                        f"{self.names[a]} and {self.names[b]} are {d:.2f} m apart, less than the minimum "
                        f"separation {self.safety.min_separation_m:.2f} m"
                    )
        if problems:
            if self.mocap is None:
                problems.append("with --mocap mavlink each position is the autopilot's own estimate")
            raise UserError("refused before take-off: " + "; ".join(problems))

    def _samples(self) -> list[tuple[str, float, np.ndarray, np.ndarray]]:
        """(name, host time, position, quaternion) of every new pose."""
        if self.mocap is not None:
            return [(s.name, s.t, s.position, s.quaternion) for s in self.mocap.drain()]
        out = []
        for name, v in self.vehicles.items():
            tm = v.tm
            if tm.position is not None and tm.t_position != self.telemetry_used.get(name):
                self.telemetry_used[name] = tm.t_position
                out.append(  # stamped with the autopilot's own clock (see Telemetry.t_position_stamp)
                    (
                        name,
                        tm.t_position_stamp,
                        np.array(tm.position),
                        np.array(tm.quaternion or (1, 0, 0, 0)),
                    )
                )
        return out

    # ---- the flight -----------------------------------------------------------------------
    def fly(self, duration_s: float | None = None) -> FlightResult:
        sc = self.sc
        if duration_s is not None:
            from ..scenario import with_overrides

            self.sc = sc = with_overrides(sc, {"duration_s": duration_s}, source="--duration")
            self.st = setup(sc)
        meta = run_meta(sc, run_info(sc, self.st, sc.seed))
        meta.update(
            {
                "position": "meas",
                "position_source": (
                    "mocap" if self.mocap is not None else "autopilot estimate (LOCAL_POSITION_NED)"
                ),
                "min_separation_m": self.safety.min_separation_m,
                "names": self.names,
                "mocap": self.mocap_url,
                "links": {n: v.url for n, v in self.vehicles.items()},
            }
        )
        self.writer = None
        from ..precompile import cache_is_warm

        if not cache_is_warm():
            console.print(
                "compiling the controller before any vehicle is contacted (a first run on this "
                "version; `formflight warm` does it ahead of time)"
            )
        t_warm = time.monotonic()
        self.warm_up()
        self.warm_s = time.monotonic() - t_warm
        if self.warm_s > 1.0:
            console.print(f"controller compiled in {self.warm_s:.1f} s; pre-flight checks begin now")
        self.niceness = raise_priority()  # start-up done: the loop (and the mocap reader) first
        if self.mocap is None:
            console.print(
                "positions are the autopilots' own estimates (LOCAL_POSITION_NED), not mocap: the "
                f"separation rule keeps {2 * ESTIMATE_ERROR_M:.2f} m more "
                f"({self.safety.min_separation_m:.2f} m)"
            )
        t_pre = time.monotonic()
        try:
            self.preflight()
        except BaseException:
            if self.mocap is not None:
                self.mocap.close()
            raise
        self.preflight_s = time.monotonic() - t_pre
        self.writer = writer = FlightLogWriter(self.log_dir, meta)
        old = signal.signal(signal.SIGINT, self.on_sigint)
        self.seen_times = {n: deque(maxlen=2000) for n in self.names}
        if self.live:
            from rich.live import Live

            self.live_view = Live(console=console, refresh_per_second=4, transient=False)
            self.live_view.start()
        cp, mp, tp = self.st.cp, self.st.mp, self.st.tp
        control_tick = control_tick_for(avoids(cp))  # with the avoidance filter's code if it flies
        dt = 1.0 / sc.rates.control_hz
        gc.collect()
        gc.freeze()  # start-up objects out of the cyclic collector's scans: no long pauses in flight
        link_every = max(1, round(sc.rates.control_hz / sc.link.rate_hz))
        relaying = self.mocap is not None and self.mocap.relaying  # the reader sends vision
        self.t0 = time.monotonic()
        k = 0
        phases = [int(p) for p in self.cs[:, CS.PHASE]]
        last_cmd = [-1.0] * len(self.names)
        t_last = 0.0
        reason = ""
        t_end = self.st.t_end + 10.0
        last_hb = -1.0
        next_status = 0.0
        t_all_landed: float | None = None
        try:
            while True:
                if self.mocap is not None:
                    # mocap-synchronous, as in the paper's Vicon-driven loop: a tick runs as
                    # soon as a frame arrives; without frames it runs 1.5 periods after the last
                    wait = t_last + 1.5 * dt - (time.monotonic() - self.t0)
                    if wait > 0:
                        self.mocap.wait(wait)
                else:
                    t_tick = self.t0 + k * dt
                    delay = t_tick - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    elif delay < -0.05:  # fell behind (a stall): skip the missed ticks, do not burst
                        self.missed_ticks += int(-delay / dt)
                        k = int((time.monotonic() - self.t0) / dt)
                t = time.monotonic() - self.t0
                if self.mocap is None:
                    self.tick_lateness.append(t - k * dt)
                elif t - t_last > 2.0 * dt and t > 1.0:
                    self.missed_ticks += 1  # no frame for two periods
                t_last = t
                self.tick_times.append(t)
                # mocap samples -> estimators (plausibility first)
                self.tick_wake = time.monotonic()
                for name, th, p, q in self._samples():
                    self.newest_host = th if self.newest_host is None else max(self.newest_host, th)
                    self.seen_times[name].append(th)
                    i = self.names.index(name)
                    # mocap frames come on a fixed grid; telemetry keeps its own stamps and rate
                    ts = self._frame_time(name, th - self.t0) if self.mocap is not None else th - self.t0
                    why = implausible(
                        self.last_pos[name],
                        ts,
                        p,
                        q,
                        self.safety.max_speed_m_s,
                        self.frame_dt,
                        self.cs[i, CS.OWN + CH.OUT1 : CS.OWN + CH.OUT1 + 3],
                    )
                    if why:
                        if why != self.last_rejection.get(name):  # log each new reason once
                            self._event(t, name, "mocap_rejected", why)
                        self.last_rejection[name] = why
                        continue
                    self.last_rejection.pop(name, None)
                    self.last_pos[name] = (ts, p, q)
                    self.accepted[name] = th
                    consume_sample(
                        self.cs, cp, i, ts, p[0], p[1], p[2], q[0], q[1], q[2], q[3], self.ev, self.evn
                    )
                    self._touchdown(name, t, ts, float(p[2]))
                self._supervise(t)
                t_mission = self._hold_schedule(t, dt)
                control_tick(self.cs, cp, tp, mp, t_mission, dt, self.ev, self.evn)
                if self.law is not None:  # a user's law flies the followers in formation
                    for i in range(len(self.names)):
                        if law_flies(self.cs, cp, i):
                            law_command(self.cs, cp, i, *self.law(self.cs, cp, i, t_mission, dt))
                frame_host = self.newest_host
                if self.newest_host is not None:  # frame arrival -> command ready
                    now = time.monotonic()
                    self.cmd_latency.append(now - self.newest_host)
                    if self.mocap is not None:
                        self.tick_lateness.append(self.tick_wake - self.newest_host)
                    self.newest_host = None
                if k % link_every == 0:
                    for i, name in enumerate(self.names):
                        if name in self.lost or name in self.killed or self.landing[name].handed:
                            continue  # a handed-over vehicle flies its autopilot's own LAND
                        self._send_command(i, name)
                    if frame_host is not None:  # frame arrival -> every vehicle's command sent
                        self.send_latency.append(time.monotonic() - frame_host)
                for i, name in enumerate(self.names):
                    ph = int(self.cs[i, CS.PHASE])
                    if ph != phases[i]:
                        self._event(t, name, "phase", PHASE_NAMES[ph])
                        if i == 0 and self.external and PH_FORMATION in (ph, phases[i]):
                            self.switch_started = t  # to its mission, or back from it
                        phases[i] = ph
                        self._check_progress(i, name, ph, t)
                    # arm/offboard and disarm by state, repeated until telemetry agrees
                    v = self.vehicles[name]
                    if name in self.lost or name in self.killed:
                        continue
                    if self._ending(i, name, ph, t):
                        continue  # handed to its autopilot's LAND: landed, disarmed by its state
                    mission = self._flies_itself(i, ph)
                    in_mode = v.tm.armed and (v.in_mission_mode() if mission else v.in_command_mode())
                    if in_mode:
                        self.confirmed.add(name)
                    if (
                        self.autopilot_takeoff
                        and ph == PH_TAKEOFF
                        and in_mode
                        and name not in self.takeoff_accepted
                        and t - self.takeoff_sent[name] >= TAKEOFF_RETRY_S
                    ):
                        self._autopilot_takeoff(i, name, t)
                    if t - last_cmd[i] < 0.5:
                        continue
                    if ph not in (0, PH_LANDED) and name in self.confirmed:
                        if (
                            i == 0
                            and self.external
                            and not in_mode
                            and t - self.switch_started < MODE_SWITCH_S
                        ):
                            # the external leader's planned switch, repeated until it shows
                            if mission:
                                v.set_mission()
                            else:
                                v.set_offboard()
                            last_cmd[i] = t
                            continue
                        self._check_taken(i, name, t, in_mode)
                    elif ph not in (0, PH_LANDED) and not in_mode:
                        v.arm(True)
                        v.set_offboard()
                        last_cmd[i] = t
                # telemetry after the commands: it is not needed to compute them (the
                # watchdogs and arming logic use what arrived up to the previous tick)
                for v in self.vehicles.values():
                    v.poll()
                self.last_poll = time.monotonic()
                for i, name in enumerate(self.names):
                    self._refusals(i, name, t)
                self._watch_alarms(t)
                if t - last_hb >= 1.0:
                    for v in self.vehicles.values():
                        v.heartbeat()
                    last_hb = t
                if np.all(self.cs[:, CS.NSAMP] > 0):  # log once every body has a pose
                    self._log(t)
                writer.maybe_flush()
                if self.live and t >= next_status:
                    self._status(t)
                    next_status = t + 0.5
                # landing: handed to its autopilot's LAND (or lost to it, or killed)
                landing = [n in self.killed or n in self.lost or self.landing[n].handed for n in self.names]
                armed = [  # a vehicle whose link is lost cannot confirm anything: not waited for
                    n
                    for n in self.names
                    if n not in self.killed and n not in self.silent and self.vehicles[n].tm.armed
                ]
                done = all(n in self.killed or n in self.lost or self.landing[n].done for n in self.names)
                if all(landing) and (t - self.hold_s > mp[MP.T_TAKEOFF] or self.aborted):
                    # done once every vehicle's own heartbeat says disarmed (commands repeat above)
                    t_all_landed = t if t_all_landed is None else t_all_landed
                    if not armed and done:
                        reason = "all vehicles landed"
                        break
                    if t - t_all_landed > DISARM_TIMEOUT_S:
                        reason = f"landed, but {', '.join(armed)} did not confirm disarming"
                        refused = [self.last_refusal[n] for n in armed if n in self.last_refusal]
                        said = self.landing[armed[-1]].reported
                        if refused:
                            reason += f" (last refusal: {refused[-1]})"
                        elif said >= 0:  # never disarmed by the station: its detector disagreed
                            reason += f" (its land detector: {LANDED_NAMES.get(said, str(said))})"
                        self._event(t, armed[0], "disarm_unconfirmed", reason)
                        break
                else:
                    t_all_landed = None
                if t > t_end:
                    reason = "time limit"
                    break
                k += 1
        finally:
            if self.live_view is not None:
                self.live_view.stop()
            signal.signal(signal.SIGINT, old)
            left = self._leave_safe(time.monotonic() - self.t0)  # never a non-neutral last command
            if relaying and self.mocap is not None and not left:  # the relay's own counts
                for name, count in self.mocap.stop_relay().items():
                    self.vehicles[name].sent_by_kind["vision"] = count
            elif relaying and self.mocap is not None:
                # vehicles still armed: the relay lands them and sends vision until disarm
                self._event(
                    time.monotonic() - self.t0,
                    left[0],
                    "left_to_relay",
                    f"{', '.join(left)} still armed: the vision relay lands them and goes on until disarm",
                )
            writer.close(
                {
                    "link_stats": self.link_stats(),
                    "messages_sent": {n: dict(v.sent_by_kind) for n, v in self.vehicles.items()},
                    "ticks": len(self.tick_times),
                    "missed_ticks": self.missed_ticks,
                    "flight_s": self.tick_times[-1] if self.tick_times else 0.0,
                    "preflight_s": self.preflight_s,
                    "compile_s": self.warm_s,
                    "niceness": self.niceness,
                    # frame arrival -> command computed [ms] (the live view must not move it)
                    "cmd_latency_ms": _percentiles_ms(self.cmd_latency),
                    "live_view": (
                        {"offered": self.feed.offered, "dropped": self.feed.dropped}
                        if self.feed is not None
                        else None
                    ),
                    "hold_for_arming_s": self.hold_s,
                    "hold_for_takeoff_s": self.takeoff_hold_s,
                    "failsafe_params": {n: dict(v.tm.params) for n, v in self.vehicles.items()},
                    "unsafe_failsafes": self.unsafe_failsafes,
                    "hover_thrust": dict(zip(self.names, self.hover.tolist(), strict=True)),
                    "attitude_gain_advice": self.gain_advice,
                    "command_mode": {n: v.mode_name for n, v in self.vehicles.items()},
                    "vision_relayed": relaying,
                    "refusals": {
                        n: [list(r) for r in v.tm.refusals] for n, v in self.vehicles.items() if v.tm.refusals
                    },
                    "parameter_values": {  # as they arrived: for traces of each firmware's encoding
                        n: {
                            k: [raw_hex(x), typ, v.tm.params.get(k)]
                            for k, (x, typ) in v.tm.params_raw.items()
                        }
                        for n, v in self.vehicles.items()
                    },
                    "parameter_encoding": {
                        n: "bytewise" if v.tm.bytewise else "c-cast" for n, v in self.vehicles.items()
                    },
                    "handed_to_autopilot_land": {
                        n: [ln.handed_at, ln.why] for n, ln in self.landing.items() if ln.handed
                    },
                    "touchdown_m_s": {n: ln.touchdown_m_s for n, ln in self.landing.items()},
                    "disarmed_by": {n: ln.disarmed_by for n, ln in self.landing.items()},
                    "alarms": [list(a) for a in self.alarms],
                }
            )
            if self.mocap is not None and left:
                self.mocap.detach()
            elif self.mocap is not None:
                self.mocap.close()
        completed = (
            reason == "all vehicles landed"
            and not self.killed
            and not self.lost
            and not self.interventions
            and not self.aborted
            and not self.alarms
        )
        if self.aborted:
            reason += f" (aborted: {self.aborted})"
        elif self.alarms:
            _, who, text = self.alarms[0]
            reason += f" (failed: {who}: {text})"
        elif self.interventions:
            _, who, cause = self.interventions[0]
            reason += f" (first safety action: {who} land, {cause})"
        return FlightResult(completed, reason, self.events, self.log_dir)

    def _hold_schedule(self, t: float, dt: float) -> float:
        """The mission time [s] for flight time ``t``: the schedule waits (its clock stops)
        before the take-off until every autopilot confirms it is armed and in the command
        mode, and at the end of the take-off until every vehicle is within
        :data:`TAKEOFF_TOLERANCE_M` of its take-off height: an autopilot's own take-off
        (PX4: COM_SPOOLUP_TIME, then MPC_TKO_RAMP_T; ArduCopter: TKOFF_SLEW_TIME after
        MAV_CMD_NAV_TAKEOFF) is given the time it needs. Each wait is bounded
        (:data:`ARM_TIMEOUT_S`, :data:`TAKEOFF_WAIT_S`): past it the flight is aborted."""
        mp = self.st.mp
        gone = self.lost | self.killed
        waiting = [n for n in self.names if n not in self.confirmed and n not in gone]
        if waiting and not self.aborted and t - self.hold_s >= mp[MP.T_TAKEOFF] - dt:
            if self.hold_s == 0.0:
                self._event(t, waiting[0], "hold_for_arming", ", ".join(waiting))
            self.hold_s = t - (mp[MP.T_TAKEOFF] - dt) - self.takeoff_hold_s
            if self.hold_s > ARM_TIMEOUT_S:
                self._abort(
                    t,
                    f"{', '.join(waiting)} not armed in the command mode after "
                    f"{ARM_TIMEOUT_S:g} s of waiting",
                )
        climbing = [
            n
            for i, n in enumerate(self.names)
            if n not in gone
            and abs(float(self.cs[i, CS.OWN + CH.P + 2]) - float(self.st.cp[i, CP.HEIGHT]))
            > TAKEOFF_TOLERANCE_M
        ]
        total = self.hold_s + self.takeoff_hold_s
        at_join = not self.takeoff_reached and not waiting and t - total >= mp[MP.T_JOIN] - dt
        if at_join and not climbing:
            self.takeoff_reached = True  # once: the wait is for the take-off only
        elif at_join and not self.aborted:
            if self.takeoff_hold_s == 0.0:
                self._event(t, climbing[0], "hold_for_takeoff", ", ".join(climbing))
            self.takeoff_hold_s = t - (mp[MP.T_JOIN] - dt) - self.hold_s
            if self.takeoff_hold_s > TAKEOFF_WAIT_S:
                i = self.names.index(climbing[0])
                z, h = float(self.cs[i, CS.OWN + CH.P + 2]), float(self.st.cp[i, CP.HEIGHT])
                why = (
                    f"{climbing[0]} did not reach its take-off height {h:.2f} m: at {z:.2f} m after "
                    f"{TAKEOFF_WAIT_S:g} s of waiting at the end of the take-off"
                )
                self._event(t, climbing[0], "no_progress", why)
                self._abort(t, why)
        return t - self.hold_s - self.takeoff_hold_s

    def _abort(self, t: float, why: str) -> None:
        """Abort the flight (``fly`` exits non-zero naming ``why``): every vehicle lands, the
        descent flown slowly by the station and the last centimetres by its autopilot's LAND
        (an autopilot's own LAND from the air touches down too fast: PX4's MPC_LAND_SPEED is
        at least 0.6 m/s, measured 0.35-0.38 m/s at contact on its SITL build)."""
        if self.aborted:
            return
        self.aborted = why
        for j in range(len(self.names)):
            self._land(j, t, f"aborted: {why}")

    def _ceiling(self, i: int, name: str, t: float, z: float) -> None:
        """The height ceiling rule: a vehicle above its planned height plus
        ``landing.CEILING_MARGIN_M`` (:func:`formflight.worlds.landing.ceiling_m`) is handed to
        its autopilot's LAND at once, in every command mode (as the geofence, it lands that
        vehicle alone; a leader's landing lands its followers)."""
        ln = self.landing[name]
        if ln.handed:
            return
        top = ceiling_m(float(self.st.cp[i, CP.HEIGHT]), float(self.cs[i, CS.R + 2]))
        if z <= top:
            return
        why = f"above its ceiling: at {z:.2f} m, allowed {top:.2f} m (planned height + margin)"
        self._event(t, name, "ceiling", why)
        self.interventions.append((t, name, why))
        if self.vehicles[name].lands_gently:
            self._handover(i, t, why)
        elif ln.descent is None:
            # its own LAND from the air is too fast (PX4: 0.44 m/s at contact, measured):
            # held where it is and flown down by position targets, whatever the command
            # mode, then handed over on the floor
            # (from its planned height, not from where it is: pulled down at once)
            x, y = (float(c) for c in self.cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 2])
            ln.descent = (x, y, min(z, top - CEILING_MARGIN_M), t)
            self._land(i, t, why)

    def _handover(self, i: int, t: float, why: str) -> None:
        """Hand vehicle ``i`` to its autopilot's own LAND (:mod:`formflight.worlds.landing`):
        from now on the station sends it no setpoint, repeats the LAND request until it is
        accepted and disarms it once its land detector and mocap agree it is down."""
        name = self.names[i]
        ln = self.landing[name]
        if ln.handed or name in self.killed:
            return
        ln.handed_at, ln.why = t, why
        v = self.vehicles[name]
        if name in self.silent or not (v.tm.armed or name in self.confirmed):
            return  # nothing to land (never armed), or nothing can reach it
        self._event(t, name, "autopilot_land", why)
        v.land()
        ln.last_request = t

    def _ending(self, i: int, name: str, ph: int, t: float) -> bool:
        """The end of vehicle ``i``'s flight, per tick: a landing vehicle that stands at its
        take-off height (:meth:`Landing.low_enough`) is handed over; a handed-over one is
        driven to disarmed (:meth:`_autoland_step`). True once handed over: the station's
        arming and mode logic leave it alone."""
        ln = self.landing[name]
        if not ln.handed and ph in (PH_LAND, PH_LANDED):
            z = float(self.cs[i, CS.OWN + CH.P + 2])
            if ln.low_enough(t, z) or ph == PH_LANDED:
                self._handover(i, t, "landing: the last centimetres")
        if not ln.handed:
            return False
        self._autoland_step(i, name, t)
        return True

    def _autoland_step(self, i: int, name: str, t: float) -> None:
        """A handed-over vehicle: done once its heartbeat says disarmed; until then its LAND
        request is repeated until accepted, and it is disarmed by the station once the
        autopilot's land detector (a fresh EXTENDED_SYS_STATE ON_GROUND) and mocap agree
        (:meth:`Landing.on_ground`). Without a land detector report its own LAND disarms it."""
        ln, v = self.landing[name], self.vehicles[name]
        if ln.done:
            return
        if not v.tm.armed:
            ln.done = True
            station = ln.disarms_sent > 0 and any(c == 400 and r == 0 for c, r in v.tm.acks[-8:])
            ln.disarmed_by = "station" if station else "autopilot"
            self._event(t, name, "disarmed", f"by the {ln.disarmed_by}")
            return
        if not v.land_accepted() and t - ln.last_request >= LAND_REPEAT_S:
            v.land()
            ln.last_request = t
        fresh = self.last_poll - v.tm.t_landed_state <= LANDED_STATE_FRESH_S
        detector = fresh and v.tm.landed_state == LANDED_ON_GROUND
        if fresh and v.tm.landed_state != ln.reported:  # its land detector's word, logged
            ln.reported = v.tm.landed_state
            self._event(t, name, "land_detector", LANDED_NAMES.get(ln.reported, str(ln.reported)))
        z = float(self.cs[i, CS.OWN + CH.P + 2])
        vz = float(self.cs[i, CS.OWN + CH.OUT1 + 2])
        if ln.on_ground(t, z, vz, detector) and t - ln.last_disarm >= DISARM_REPEAT_S:
            v.arm(False)
            ln.last_disarm = t
            ln.disarms_sent += 1

    def _touchdown(self, name: str, t: float, ts: float, z: float) -> None:
        """Feed the touchdown meter one accepted pose (frame time ``ts`` [s], height ``z``
        [m]); a first contact after flight faster than ``landing.HARD_TOUCHDOWN_M_S`` marks the
        flight failed."""
        speed = self.landing[name].touchdown(ts, z)
        if speed is None:
            return
        self._event(t, name, "touchdown", f"{speed:.2f} m/s")
        if speed > HARD_TOUCHDOWN_M_S:
            self.alarms.append(
                (t, name, f"hard touchdown at {speed:.2f} m/s (more than {HARD_TOUCHDOWN_M_S:g} m/s)")
            )

    def _watch_alarms(self, t: float) -> None:
        """Each new STATUSTEXT of an armed vehicle's autopilot that says the flight went wrong
        (:func:`formflight.interfaces.link.mavlink.is_alarm`: a crash, its own failsafe, an
        attitude failure) is logged and marks the flight failed."""
        for name, v in self.vehicles.items():
            texts = v.tm.texts
            if not texts or texts[-1][0] <= self.text_seen[name]:
                continue
            for tt, severity, text in texts:
                if tt > self.text_seen[name] and name in self.confirmed and is_alarm(severity, text):
                    self.alarms.append((t, name, text))
                    self._event(t, name, "autopilot_alarm", text)
            self.text_seen[name] = texts[-1][0]

    def _still_armed(self) -> list[str]:
        """Vehicles the station can reach whose heartbeat says armed and that it has not seen
        disarmed after landing."""
        return [
            n
            for n in self.names
            if n not in self.killed
            and n not in self.silent
            and self.vehicles[n].tm.armed
            and not self.landing[n].done
        ]

    def _leave_safe(self, t: float) -> list[str]:
        """On every way out of the flight loop (its end, an abort, an exception): each vehicle
        still armed and reachable gets a neutral command (level at hover thrust, or a hold
        where it is: ``MavlinkVehicle.send_neutral``) and its autopilot's LAND, repeated for
        up to a second until accepted. Returns the vehicles still armed (the vision relay
        then lands them and keeps vision flowing until they disarm)."""
        relay = self.mocap is not None and self.mocap.relaying

        def relay_flies(name: str) -> bool:  # flown down by the relay's position targets
            i = self.names.index(name)
            up = float(self.cs[i, CS.OWN + CH.P + 2]) - self.landing[name].ground_z > 0.1
            return relay and up and not self.landing[name].handed and not self.vehicles[name].lands_gently

        todo = self._still_armed()
        deadline = time.monotonic() + 1.0
        while todo and time.monotonic() < deadline:
            for name in todo:
                v, i = self.vehicles[name], self.names.index(name)
                ln = self.landing[name]
                if not ln.handed:
                    v.send_neutral(self.cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 3], float(self.hover[i]))
                if not relay_flies(name):
                    v.land()
            time.sleep(0.1)
            for v in self.vehicles.values():
                v.poll()
            todo = [
                n for n in self._still_armed() if not relay_flies(n) and not self.vehicles[n].land_accepted()
            ]
        for name in self._still_armed():
            if not self.landing[name].handed:
                self.landing[name].handed_at, self.landing[name].why = t, "the flight loop ended"
        return self._still_armed()

    def _check_progress(self, i: int, name: str, ph: int, t: float) -> None:
        """Verify, not assume, that the take-off happened: when the join begins a vehicle must
        have left the pad (half its take-off height), when the formation begins it must be
        within :data:`TAKEOFF_TOLERANCE_M` of that height. Otherwise the flight is aborted
        (everyone lands) naming it: "flight completed" means every phase was flown."""
        if name in self.lost or name in self.killed or self.aborted:
            return
        h = float(self.st.cp[i, CP.HEIGHT])
        z = float(self.cs[i, CS.OWN + CH.P + 2])
        why = ""
        if ph == PH_JOIN and z < 0.5 * h:
            why = f"{name} did not leave the pad: at {z:.2f} m when the take-off to {h:.2f} m ended"
        elif ph == PH_FORMATION and abs(z - h) > TAKEOFF_TOLERANCE_M:
            why = (
                f"{name} did not reach its take-off height {h:.2f} m: at {z:.2f} m when the formation "
                f"began (allowed {TAKEOFF_TOLERANCE_M:g} m)"
            )
        if why:
            self._event(t, name, "no_progress", why)
            self._abort(t, why)

    def _refusals(self, i: int, name: str, t: float) -> None:
        """Report each command the autopilot refused (its COMMAND_ACK result and STATUSTEXT
        reason; each distinct refusal logged once in a row), and abort the flight when one
        vehicle's arm or mode change has been refused :data:`MAX_REFUSALS` times before
        take-off (the others land; ``fly`` exits non-zero naming it)."""
        v = self.vehicles[name]
        new = v.tm.refusals[self.refusals_seen[name] :]
        self.refusals_seen[name] = len(v.tm.refusals)
        for _, what, result, reason in new:
            text = f"{what} {result}" + (f": {reason}" if reason else "")
            if text != self.last_refusal.get(name):
                self._event(t, name, "refused", text)
            self.last_refusal[name] = text
            if what == "arm" or what.startswith("mode "):
                self.arm_refusals[name] += 1
                too_many = self.arm_refusals[name] >= MAX_REFUSALS
                if too_many and not self.aborted and name not in self.confirmed:
                    self._abort(t, f"{name}'s {text} ({self.arm_refusals[name]} times)")

    def link_stats(self) -> dict[str, dict[str, int]]:
        """Per vehicle: valid messages from its autopilot, malformed frames, and messages
        from other systems (ignored) received over the flight."""
        return {
            n: {"messages": v.tm.rx_messages, "malformed": v.tm.bad_data, "foreign": v.tm.foreign}
            for n, v in self.vehicles.items()
        }

    def _check_taken(self, i: int, name: str, t: float, in_mode: bool) -> None:
        """A vehicle that was armed in the command mode and whose heartbeats now say it is not:
        its autopilot (a failsafe, its land detector) or its pilot took it. It is never
        re-armed or switched back in the air. Once every heartbeat for
        :data:`TAKEN_CONFIRM_S` has said so (two at 1 Hz: one report is not acted on), the
        station stops commanding it, as a lost vehicle, and the others follow the loss rule;
        a report that does not last is logged as ``mode_report``."""
        v = self.vehicles[name]
        if in_mode:
            since = self.taken_since.pop(name, None)
            if since is not None:
                self._event(
                    t, name, "mode_report", f"out of the command mode for {t - since:.2f} s, then back"
                )
            return
        since = self.taken_since.setdefault(name, t)
        if t - since >= TAKEN_CONFIRM_S and name not in self.taken:
            why = "disarmed" if not v.tm.armed else f"left the command mode (custom mode {v.tm.custom_mode})"
            self.taken.add(name)
            self.lost.add(name)
            self._event(
                t, name, "taken_by_autopilot", f"{why} for {t - since:.2f} s: its autopilot or pilot has it"
            )
            self._others(i, t, f"{name} taken by its autopilot")

    def _autopilot_takeoff(self, i: int, name: str, t: float) -> None:
        """ArduCopter GUIDED: MAV_CMD_NAV_TAKEOFF to the take-off height (a landed copter
        ignores position and acceleration targets until it; ``mode_guided.cpp``), repeated
        every :data:`TAKEOFF_RETRY_S` until its COMMAND_ACK accepts it (a refusal is logged
        with the autopilot's reason by :meth:`_refusals`)."""
        v = self.vehicles[name]
        if any(cmd == MAV_CMD_TAKEOFF and res == 0 for cmd, res in v.tm.acks):
            self.takeoff_accepted.add(name)
            self._event(t, name, "autopilot_takeoff", "accepted")
            return
        # its take-off height is above where it stands (ArduCopter: above its home), not in
        # the mocap frame: a body whose origin stands 10 cm above the floor climbed 10 cm too high
        v.takeoff(float(self.st.cp[i, CP.HEIGHT]) - self.landing[name].ground_z)
        self.takeoff_sent[name] = t

    def _send_command(self, i: int, name: str) -> None:
        """The command of the selected mode: attitude + thrust (the paper's split; thrust
        as a fraction, scaled by the autopilot's hover thrust), the commanded acceleration, or
        the reference with velocity/acceleration feed-forward. On the ground before take-off
        the attitude form carries idle thrust; once the controller calls a vehicle landed
        nothing more is sent (it is handed to its autopilot's LAND within
        ``landing.HANDOVER_S``: the station never cuts thrust itself); in ArduCopter's GUIDED
        nothing is sent until the autopilot's own take-off is over (a target would abandon it)."""
        v = self.vehicles[name]
        cs = self.cs
        ph = int(cs[i, CS.PHASE])
        if self.autopilot_takeoff and ph in (0, 1, PH_TAKEOFF, PH_LANDED):
            return
        if self._flies_itself(i, ph) and v.in_mission_mode():
            return  # an external leader on its own mission: nothing from the station
        if ph == PH_LANDED:
            return  # the controller says motors off: only the autopilot's LAND may cut thrust
        ln = self.landing[name]
        if ln.descent is not None:  # the ceiling rule's descent: position targets, coming down
            x0, y0, z0, t0 = ln.descent
            now = time.monotonic() - self.t0
            v.send_position((x0, y0, max(ln.ground_z - 0.05, z0 - DESCENT_M_S * (now - t0))))
            return
        if self.command == "attitude" or ph in (0, 1):
            v.send_attitude(  # plain floats (ten vehicles: ten calls every link tick)
                cs[i, CS.CMD + CMD.Q : CS.CMD + CMD.Q + 4].tolist(),
                float(self.hover[i] * cs[i, CS.CMD + CMD.THRUST] / self.weight[i]),
            )
        elif self.command == "acceleration":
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
            v.send_position((cs[i, CS.R], cs[i, CS.R + 1], self.st.cp[i, CP.HEIGHT]))
        else:
            v.send_velocity_acceleration(
                cs[i, CS.R : CS.R + 3], cs[i, CS.RV : CS.RV + 3], cs[i, CS.RA : CS.RA + 3]
            )

    def _flies_itself(self, i: int, ph: int) -> bool:
        """Whether vehicle i is an external leader in formation: on its own mission (PX4
        AUTO.MISSION, ArduCopter AUTO), not commanded by the station. It takes off, joins and
        lands with the others under the station's commands."""
        return self.external and i == 0 and ph == PH_FORMATION

    def _supervise(self, t: float) -> None:
        s, sft = self.safety, self._safety_settings()
        now_host = self.t0 + t
        if self.estops >= 1:
            for i in range(len(self.names)):
                self._land(i, t, "operator e-stop")
        if self.estops >= 2:
            for i in range(len(self.names)):
                self._kill(i, t, "operator e-stop (second)")
        if not airborne(int(self.cs[0, CS.PHASE])):
            return
        for i, name in enumerate(self.names):
            if name in self.killed or int(self.cs[i, CS.PHASE]) == PH_LANDED:
                continue
            # mocap loss: this vehicle cannot be position-controlled; its autopilot lands it.
            # Only plausible poses count: a body streamed as NaN or jumping is as good as lost.
            seen = self.accepted[name]
            if name not in self.lost and mocap_lost(sft[SF.T_ARM], sft[SF.MOCAP_S], t, now_host - seen):
                self.lost.add(name)
                self.vehicles[name].land()
                why = f"{now_host - seen:.2f} s without a plausible pose"
                if name in self.last_rejection:
                    why += f" (poses rejected: {self.last_rejection[name]})"
                self._event(t, name, "mocap_lost", why)
                self._others(i, t, f"{name} lost mocap")
            # as of the last look at the link (a station that stalled has not read it since)
            link_age = self.last_poll - self.vehicles[name].tm.t_rx
            if name not in self.lost and link_age > s.link_timeout_s:
                self.lost.add(name)
                self.silent.add(name)
                self._event(t, name, "link_lost", f"{link_age:.2f} s without a message")
                self._others(i, t, f"{name} lost its link")
            if name in self.lost:
                continue  # its autopilot is landing it; its mocap pose is no longer trusted
            # plain floats: this runs for every vehicle on every tick
            x, y, z = p = self.cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 3].tolist()
            self._ceiling(i, name, t, z)
            # the autopilot's own estimate must agree with mocap: its position loop and its
            # failsafe landing fly on it
            bad = self._estimate_problem(name, p, ESTIMATE_FLIGHT_M)
            if not bad:
                self.bad_estimate_since.pop(name, None)
            elif now_host - self.bad_estimate_since.setdefault(name, now_host) > ESTIMATE_GRACE_S:
                self._land(i, t, bad)
            rule, action = fence_rule(sft, x, y, z)  # the one fence test (safety.py)
            if rule >= 0:
                where = f"({x:.2f}, {y:.2f}, {z:.2f}) m"
                if rule == RULE_ARENA and action == ACT_KILL:
                    self._kill(i, t, f"outside the arena at {where}")
                elif rule == RULE_ARENA:
                    self._land(i, t, f"outside the arena at {where}")
                elif rule == RULE_GEOFENCE:
                    self._land(i, t, f"geofence at {where}")
        # separation, all pairs (vehicles with a stale pose left out)
        judged = np.array([0.0 if n in self.lost else 1.0 for n in self.names])
        a, b, d = separation_rule(self.cs[:, CS.OWN + CH.P : CS.OWN + CH.P + 3], judged, sft[SF.MINSEP])
        if a >= 0:
            why = f"separation {self.names[a]}-{self.names[b]} {d:.2f} m < {s.min_separation_m:.2f} m"
            for i in range(len(self.names)):
                self._land(i, t, why)

    def _safety_row(self) -> np.ndarray:
        """The packed rules of :mod:`formflight.ground.safety` for the current settings."""
        s = self.safety
        if self._sf_of is not s:
            self._sf = pack_safety(
                self.sc,
                geofence_margin_m=s.geofence_margin_m,
                min_separation_m=s.min_separation_m,
                mocap_timeout_s=s.mocap_timeout_s,
                on_loss=s.others_on_loss,
            )
            self._sft = safety_params(self._sf)  # by value, as the compiled rules take it
            self._sf_of = s
        return self._sf

    def safety_row(self) -> np.ndarray:
        """The flight's packed safety thresholds (``SF``: the geofence and arena boxes the
        rules used), for the flight's MCAP scene."""
        return self._safety_row().copy()

    def _safety_settings(self) -> tuple[float, ...]:
        """:meth:`_safety_row` by value, as Python floats (``safety_params``): what the rules
        take on every tick."""
        self._safety_row()
        return self._sft

    def _others(self, i: int, t: float, cause: str) -> None:
        act = self.safety.others_on_loss
        for j in range(len(self.names)):
            if j == i or self.names[j] in self.lost:
                continue
            if act == "land":
                self._land(j, t, cause)
            elif act == "hold" and int(self.cs[j, CS.FORCE]) < 0:
                self.cs[j, CS.FORCE] = PH_HOLD
                self._event(t, self.names[j], "hold", cause)

    def _log(self, t: float) -> None:
        """One flight-log row per vehicle (the columns of ``log.LOG_FIELDS``; the true state
        is unknown here, so x/v are the measured position and the estimated velocity)."""
        cs, L = self.cs, self.log_rows
        for i, name in enumerate(self.names):
            controller_log_row(cs, i, t, L[i])  # the same fields as in a simulation's log
            L[i, LOG.ATT : LOG.ATT + 3] = quat_to_euler(*cs[i, CS.QMEAS : CS.QMEAS + 4])
            L[i, LOG.ARMED] = 1.0 if self.vehicles[name].tm.armed else 0.0
        L[:, LOG.X : LOG.X + 3] = L[:, LOG.XMEAS : LOG.XMEAS + 3]
        L[:, LOG.V : LOG.V + 3] = L[:, LOG.VEST : LOG.VEST + 3]
        if self.writer is not None:
            self.writer.rows(t, self.names, L)
        if self.feed is not None:
            self.feed.offer(t, L)

    def _status(self, t: float) -> None:
        """Refresh the live view: one row per vehicle."""
        rows = []
        now = time.monotonic()
        for i, name in enumerate(self.names):
            v = self.vehicles[name]
            seen = self.seen_times[name]
            while seen and now - seen[0] > 1.0:
                seen.popleft()
            rx = v.tm.rx_messages
            link_hz = (rx - self.rx_prev.get(name, rx)) / max(now - self.status_prev, 1e-3)
            self.rx_prev[name] = rx
            safety = (
                "killed"
                if name in self.killed
                else "lost"
                if name in self.lost
                else "land (forced)"
                if int(self.cs[i, CS.FORCE]) == PH_LAND
                else "hold"
                if int(self.cs[i, CS.FORCE]) == PH_HOLD
                else "ok"
            )
            rows.append(
                VehicleStatus(
                    name,
                    PHASE_NAMES[int(self.cs[i, CS.PHASE])],
                    tuple(self.cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 3]),
                    float(
                        np.linalg.norm(
                            self.cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 3] - self.cs[i, CS.R : CS.R + 3]
                        )
                    ),
                    float(len(seen)),
                    link_hz,
                    v.tm.armed,
                    v.tm.battery_v,
                    safety,
                )
            )
        self.status_prev = now
        if self.live_view is not None:
            self.live_view.update(status_table(t, rows))
