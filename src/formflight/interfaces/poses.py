"""Where the ground station's poses come from, behind one interface (:class:`PoseSource`):

- :class:`MocapPoses`: a motion-capture system read through ``motioncapture`` in a child
  process (:class:`formflight.interfaces.mocap.lab.MotionCaptureSource`), whose vision relay
  forwards the poses to the vehicles and outlives the station;
- :class:`EstimatePoses` (``--mocap mavlink``): each autopilot's own position estimate
  (LOCAL_POSITION_NED), for a SITL without a mocap server;
- :class:`PluginPoses` (``--mocap plugin:package.module:factory``): the seam for a system
  ``motioncapture`` cannot read. ``factory(names)`` returns a reader with ``poll() ->
  iterable of (name, position (3,) [m; z-up mocap frame], quaternion (4,) w, x, y, z)``
  (non-blocking; each pose is stamped with the station's clock when read) and ``close()``.

Every source hands the station the same record (:class:`Pose`) and answers the same
questions (is it independent of the autopilots' estimates, how fast it should come, how to
wait for the next tick, what is wrong with it), so the station has no branch on the kind.
Times are the station's clock's seconds (:mod:`formflight.clock`); ``ts`` is the flight time
[s] a pose is filed under (mocap frames on their grid).
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ..errors import UserError

if TYPE_CHECKING:
    from ..clock import Clock
    from .link.mavlink import MavlinkVehicle

#: with the autopilots' estimates as the mocap each position may be off by this much
#: (measured on PX4 with simulated GPS: 0.14-0.19 m): the separation rule adds it for both
#: vehicles of a pair [m]
ESTIMATE_ERROR_M = 0.2
#: a fixed-rate loop that falls this far behind its schedule skips the missed ticks [s]
BEHIND_S = 0.05
#: in lockstep, the longest wall time to wait for the reader to deliver the lab's frames,
#: and to connect before the lab's first step [s]
LOCKSTEP_FRAME_WAIT_S = 60.0
LOCKSTEP_CONNECT_S = 5.0


@dataclass
class Pose:
    """One body's pose: ``name``; ``t``: when it arrived [s, station clock]; ``ts``: the flight
    time it is filed under [s] (set by :meth:`PoseSource.drain` in flight, else equal to ``t``);
    ``p`` (3,) [m; mocap frame, z up]; ``q`` (4,) (w, x, y, z; body -> world)."""

    name: str
    t: float
    ts: float
    p: np.ndarray
    q: np.ndarray


@dataclass
class Pacing:
    """The tick schedule's bookkeeping, kept by the pose source's :meth:`PoseSource.pace`:
    ``k`` ticks so far, ``t_last`` the last tick's flight time [s], ``missed`` ticks skipped or
    without a frame for two periods, ``lateness`` [s] of each tick (wake-up after its frame or
    after its scheduled instant)."""

    t0: float
    dt: float
    k: int = 0
    t_last: float = 0.0
    missed: int = 0
    lateness: list[float] = field(default_factory=list)


class PoseSource(Protocol):
    """What the station needs of a pose source (see the module docstring)."""

    #: as meta.json's ``position_source``
    describe: str
    #: measured independently of the autopilots (true for mocap): forwarded to them as
    #: vision, and their own estimates are compared with it
    independent: bool
    #: the error one position may have [m] (the separation rule keeps twice this more)
    error_m: float
    #: the period of its poses [s] and the rate pre-flight expects of each body [Hz]
    frame_dt: float
    expected_hz: float

    @property
    def relaying(self) -> bool:
        """A vision relay forwards the poses to the vehicles (and lands them if the station dies)."""
        ...

    def start(self, vehicles: Sequence[MavlinkVehicle], vision_hz: float, max_speed_m_s: float,
              key: bytes | None) -> None: ...  # fmt: skip
    def introduce(self, vehicles: Sequence[MavlinkVehicle]) -> None: ...
    def drain(self, t0: float | None = None) -> list[Pose]: ...
    def pace(self, clock: Clock, pacing: Pacing) -> float: ...
    def step_to(self, clock: Clock, t: float) -> None: ...
    def problems(self) -> list[str]: ...
    def finish(self, left: Sequence[str]) -> dict[str, int]: ...
    def close(self) -> None: ...


class _Grid:
    """Frame times from arrival stamps (:meth:`time`): host stamps carry the reader's
    wake-up jitter and the network's (up to milliseconds on a busy machine), which
    differencing at 200 Hz turns into metres per second of velocity noise. Frames come on a
    fixed grid, so each sample is put on it: the step from the previous sample is rounded to
    whole frame periods (a dropped frame is two), and the grid is pulled slowly (5 % per
    frame) toward the arrival clock so it cannot drift; a gap of more than two periods off
    the grid resynchronises to the stamp."""

    def __init__(self, frame_dt: float) -> None:
        self.T = frame_dt
        self.prev: dict[str, float] = {}

    def time(self, name: str, t_arrival: float) -> float:
        T = self.T
        prev = self.prev.get(name)
        if prev is None:
            t = t_arrival
        else:
            n = max(1, round((t_arrival - prev) / T))
            pred = prev + n * T
            t = t_arrival if abs(t_arrival - pred) > 2.0 * T else pred + 0.05 * (t_arrival - pred)
        self.prev[name] = t
        return t


def _scheduled_pace(clock: Clock, pacing: Pacing) -> float:
    """A fixed-rate tick: wait for the instant ``t0 + k dt``; a loop that fell behind
    (a stall) skips the missed ticks rather than run a burst. Returns the flight time [s]."""
    t_tick = pacing.t0 + pacing.k * pacing.dt
    delay = t_tick - clock.now()
    if delay > 0:
        clock.sleep_until(t_tick)
    elif delay < -BEHIND_S:
        pacing.missed += int(-delay / pacing.dt)
        pacing.k = int((clock.now() - pacing.t0) / pacing.dt)
    t = clock.now() - pacing.t0
    pacing.lateness.append(t - pacing.k * pacing.dt)
    pacing.t_last = t
    return t


class MocapPoses:
    """A mocap system through ``motioncapture`` (URL: ``vicon://HOST`` etc.,
    :func:`formflight.interfaces.mocap.lab.parse_mocap_url`). Ticks are mocap-synchronous, as
    in the paper's Vicon-driven loop: a tick runs as soon as a frame arrives, and without
    frames 1.5 periods after the last."""

    independent = True
    error_m = 0.0

    def __init__(self, url: str, names: Sequence[str], frame_dt: float, clock: Clock) -> None:
        from .mocap.lab import MotionCaptureSource

        self.url = url
        self.names = list(names)
        self.describe = "mocap"
        self.frame_dt = frame_dt
        self.expected_hz = 1.0 / frame_dt
        self.clock = clock
        self.src = MotionCaptureSource(url, self.names, clock=clock)
        self.grid = _Grid(frame_dt)
        self._told_dest: set[str] = set()
        self._told_target: set[str] = set()
        self._wake = 0.0
        self._lateness: list[float] | None = None
        self._frames_before = 0  # lockstep: frames the lab sent before this reader connected

    @property
    def relaying(self) -> bool:
        return self.src.relaying

    def start(
        self, vehicles: Sequence[MavlinkVehicle], vision_hz: float, max_speed_m_s: float, key: bytes | None
    ) -> None:
        """Start the reader; with ``vision_hz`` > 0 its relay forwards vision to ``vehicles``
        (in the order of ``names``) itself, so that it outlives the station (a vehicle whose
        station died then lands, not blind)."""
        relay = None
        if vision_hz > 0:
            links = [v.relay_endpoint() for v in vehicles]
            relay = {
                "rate_hz": vision_hz,
                "links": links,
                "max_speed_m_s": max_speed_m_s,  # the one plausibility rule, as in the station
                "frame_dt": self.frame_dt,
            }
            self._told_dest = {
                n for n, ln in zip(self.names, links, strict=True) if ln["dest"] or ln["kind"] != "udp"
            }
        self.src.start(relay=relay, key=key)
        if self.clock.lockstep:
            # frames the lab sends before the reader has bound its socket are lost, and
            # every step waits for all of them: the reader must be there first
            deadline = time.monotonic() + LOCKSTEP_CONNECT_S
            while not self.src.connected and not self.src.error and time.monotonic() < deadline:
                self.src.wait(0.05)
            # the frames the lab sent before this reader was there (to an earlier station):
            # a request that moves no time tells how many
            self.clock.sleep_until(self.clock.now())
            self._frames_before = self.clock.frames_sent - self.src.frames

    def introduce(self, vehicles: Sequence[MavlinkVehicle]) -> None:
        """Tell the relay what each link has learned: where a ``udpin:`` link sends, and
        which autopilot is behind it (for its LAND, should the station die)."""
        if not self.src.relaying:
            return
        for name, v in zip(self.names, vehicles, strict=True):
            dest = v.heard_from() if name not in self._told_dest else None
            if dest:
                self.src.relay_dest(name, dest[0], dest[1])
                self._told_dest.add(name)
            if v.autopilot is not None and name not in self._told_target:
                self.src.relay_target(name, v.autopilot[0], v.autopilot[1])
                self._told_target.add(name)

    def drain(self, t0: float | None = None) -> list[Pose]:
        """The poses that arrived since the last call; with the flight's start ``t0`` [s]
        each is filed under its frame's time on the grid."""
        out = []
        for s in self.src.drain():
            ts = s.t if t0 is None else self.grid.time(s.name, s.t - t0)
            out.append(Pose(s.name, s.t, ts, s.position, s.quaternion))
        if out and self._lateness is not None:
            self._lateness.append(self._wake - max(p.t for p in out))
        return out

    def pace(self, clock: Clock, pacing: Pacing) -> float:
        """Wait for the next frame (up to 1.5 periods after the last tick); in lockstep,
        advance the lab by a tick and wait until the reader has every frame it sent."""
        self._lateness = pacing.lateness
        dt = pacing.dt
        if clock.lockstep:  # the lab steps one period on
            self.step_to(clock, pacing.t0 + pacing.t_last + dt)
        else:
            wait = pacing.t_last + 1.5 * dt - (clock.now() - pacing.t0)
            if wait > 0:
                self.src.wait(wait)
        self._wake = clock.now()
        t = self._wake - pacing.t0
        if t - pacing.t_last > 2.0 * dt and t > 1.0:
            pacing.missed += 1  # no frame for two periods
        pacing.t_last = t
        return t

    def step_to(self, clock: Clock, t: float) -> None:
        """Let time pass until ``t`` [s, clock]. In lockstep the lab is stepped one frame
        period at a time, each step's frames waited for: ``motioncapture``'s client keeps
        only the newest of the frames waiting in its socket (measured: of four frames sent
        at once it passed on two), so the lab must not send more than one at a time."""
        if not clock.lockstep or not self.src.connected:  # (no frames to wait for)
            clock.sleep_until(t)
            return
        while True:
            clock.sleep_until(min(t, clock.now() + self.frame_dt))
            self.src.wait_frames(clock.frames_sent - self._frames_before, LOCKSTEP_FRAME_WAIT_S)
            if clock.now() >= t - 1e-9:
                return

    def problems(self) -> list[str]:
        if not self.src.connected:
            return [
                f"no answer from the mocap server ({self.url})"
                + (f": {self.src.error}" if self.src.error else "")
            ]
        return [self.src.error] if self.src.error else []

    def finish(self, left: Sequence[str]) -> dict[str, int]:
        """End of flight: with ``left`` (vehicles still armed) the relay is left running to
        land them and send vision until they disarm; otherwise it is stopped. Returns the
        vision estimates the relay sent per body (empty when it goes on)."""
        counts: dict[str, int] = {}
        if self.src.relaying and not left:
            step = None
            if self.clock.lockstep:  # its final counts come with a frame: the lab must send one

                def step() -> None:
                    self.step_to(self.clock, self.clock.now() + self.frame_dt)

            counts = self.src.stop_relay(step=step)
        if left:
            self.src.detach()
        else:
            self.src.close()
        return counts

    def close(self) -> None:
        self.src.close()


class EstimatePoses:
    """Each autopilot's own estimate (LOCAL_POSITION_NED and its attitude) as the poses
    (``--mocap mavlink``), stamped with the autopilot's own clock; ticks at a fixed rate."""

    independent = False
    error_m = ESTIMATE_ERROR_M
    relaying = False
    describe = "autopilot estimate (LOCAL_POSITION_NED)"
    frame_dt = 0.02
    expected_hz = 40.0

    def __init__(self, names: Sequence[str]) -> None:
        self.names = list(names)
        self.vehicles: Sequence[MavlinkVehicle] = ()
        self._used: dict[str, float] = {}

    def start(
        self, vehicles: Sequence[MavlinkVehicle], vision_hz: float, max_speed_m_s: float, key: bytes | None
    ) -> None:
        self.vehicles = vehicles

    def introduce(self, vehicles: Sequence[MavlinkVehicle]) -> None:
        self.vehicles = vehicles

    def drain(self, t0: float | None = None) -> list[Pose]:
        out = []
        for name, v in zip(self.names, self.vehicles, strict=True):
            tm = v.tm
            if tm.position is not None and tm.t_position != self._used.get(name):
                self._used[name] = tm.t_position
                t = tm.t_position_stamp  # the autopilot's own clock (Telemetry.t_position_stamp)
                out.append(
                    Pose(name, t, t if t0 is None else t - t0, np.array(tm.position),
                         np.array(tm.quaternion or (1, 0, 0, 0)))
                )  # fmt: skip
        return out

    def pace(self, clock: Clock, pacing: Pacing) -> float:
        return _scheduled_pace(clock, pacing)

    def step_to(self, clock: Clock, t: float) -> None:
        """Let time pass until ``t`` [s, clock] (the telemetry arrives by itself)."""
        clock.sleep_until(t)

    def problems(self) -> list[str]:
        return []

    def finish(self, left: Sequence[str]) -> dict[str, int]:
        return {}

    def close(self) -> None:
        pass


class PluginPoses(EstimatePoses):
    """A system ``motioncapture`` cannot read: a user's reader (see the module docstring),
    polled every tick at a fixed rate; its poses are independent of the autopilots (compared
    with their estimates) but nothing forwards them as vision: the autopilots must get their
    position some other way, or fly attitude commands."""

    independent = True
    error_m = 0.0

    def __init__(self, spec: str, names: Sequence[str], clock: Clock, rate_hz: float) -> None:
        super().__init__(names)
        self.describe = f"plugin {spec}"
        self.clock = clock
        self.frame_dt = 1.0 / rate_hz
        self.expected_hz = rate_hz
        self.reader = _load_plugin(spec)(list(names))

    def drain(self, t0: float | None = None) -> list[Pose]:
        now = self.clock.now()
        out = []
        for name, p, q in self.reader.poll():
            if name in self.names:
                out.append(Pose(name, now, now if t0 is None else now - t0, np.asarray(p, float),
                                np.asarray(q, float)))  # fmt: skip
        return out

    def close(self) -> None:
        self.reader.close()

    def finish(self, left: Sequence[str]) -> dict[str, int]:
        self.close()
        return {}


def _load_plugin(spec: str) -> Callable[[list[str]], Any]:
    """``package.module:factory`` -> the factory (UserError naming the spec if it is not one)."""
    mod, _, attr = spec.partition(":")
    if not mod or not attr:
        raise UserError(f"--mocap = 'plugin:{spec}': expected plugin:package.module:factory")
    try:
        factory = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as exc:
        raise UserError(f"--mocap = 'plugin:{spec}': cannot load it ({exc})") from None
    if not callable(factory):
        raise UserError(f"--mocap = 'plugin:{spec}': {attr} is not callable")
    return factory


def pose_source(url: str, names: Iterable[str], clock: Clock, mocap_hz: float) -> PoseSource:
    """The pose source for ``--mocap URL``: ``mavlink`` (the autopilots' estimates),
    ``plugin:package.module:factory``, or a mocap URL (``vicon://HOST``, ...) at ``mocap_hz``."""
    names = list(names)
    if url == "mavlink":
        return EstimatePoses(names)
    if url.startswith("plugin:"):
        return PluginPoses(url[len("plugin:") :], names, clock, mocap_hz)
    return MocapPoses(url, names, 1.0 / mocap_hz, clock)
