"""The state every step of the station shares (:class:`StationState`): the scenario and its
packed setup, the controller's arrays, the vehicles' records, the clock, the pose source, the
journal, the safety settings. The steps (:mod:`.supervisor`, :mod:`.commands`, ...) are given
it and their collaborators explicitly; :class:`formflight.worlds.station.GroundStation` is
the state with the steps built around it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ...ground.safety import safety_params
from ..packing import pack_safety

if TYPE_CHECKING:
    from rich.live import Live

    from ...clock import Clock
    from ...interfaces.poses import PoseSource
    from ...scenario import Scenario
    from .config import SafetyConfig
    from .journal import Journal
    from .record import Fleet


@dataclass
class Timing:
    """For the benchmark and meta.json: each tick's flight time, arrival -> command ready,
    and arrival -> every command sent [s]."""

    tick_times: list[float] = field(default_factory=list)
    cmd_latency: list[float] = field(default_factory=list)
    send_latency: list[float] = field(default_factory=list)


class StationState:
    """What a flight's steps read and write. Times are the clock's seconds; ``t0`` is the
    flight's start on it (flight time t = clock time - t0); ``last_poll`` when the links
    were last read."""

    sc: Scenario
    st: Any  # the packed setup (worlds.packing.setup)
    names: list[str]
    fleet: Fleet
    cs: np.ndarray  # the controller state (N, CS.SIZE)
    ev: np.ndarray
    evn: np.ndarray
    clock: Clock
    poses: PoseSource
    journal: Journal
    safety: SafetyConfig
    command: str  # "attitude" | "acceleration" | "position"
    vision_hz: float
    signing_secret: bytes | None
    allow_unsafe_failsafe: bool
    unsafe_failsafes: list[str]
    gain_advice: list[str]
    external: bool  # a leader flying its own mission in formation
    law: Any  # a user's formation law (ground.law), or None
    switch_started: float
    t0: float
    last_poll: float
    estops: int
    live: bool
    live_view: Live | None
    status_prev: float
    timing: Timing
    log_buf: np.ndarray
    _sf_of: SafetyConfig | None
    _sf: np.ndarray
    _sft: tuple[float, ...]

    @property
    def feed(self) -> Any:
        """The live view (``studies.live.LiveFeed``) or None."""
        return self.journal.feed

    @feed.setter
    def feed(self, value: Any) -> None:
        self.journal.feed = value

    @property
    def events(self) -> list[tuple[float, str, str, object]]:
        return self.journal.events

    @property
    def hover(self) -> np.ndarray:
        """Each vehicle's hover thrust fraction (0..1), (N,)."""
        return np.array([r.hover for r in self.fleet])

    def safety_row(self) -> np.ndarray:
        """The flight's packed safety thresholds (``SF``: the fence and arena boxes the rules
        use), packed again when the settings change."""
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
        return self._sf.copy()

    def safety_settings(self) -> tuple[float, ...]:
        """:meth:`safety_row` as the compiled rules take it (Python floats)."""
        self.safety_row()
        return self._sft

    def link_stats(self) -> dict[str, dict[str, int]]:
        """Per vehicle: valid messages from its autopilot, malformed frames, and messages
        from other systems (ignored) received over the flight."""
        return {
            r.name: {
                "messages": r.link.tm.rx_messages,
                "malformed": r.link.tm.bad_data,
                "foreign": r.link.tm.foreign,
            }
            for r in self.fleet
        }
