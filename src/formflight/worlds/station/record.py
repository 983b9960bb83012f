"""One record per vehicle the station flies: its link, its pose bookkeeping, its status as one
enum, its timers and counters. The tick walks the records in order (``Fleet``), so no step looks
a vehicle up by name in the loop."""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..landing import Landing

if TYPE_CHECKING:
    from ...interfaces.link.mavlink import MavlinkVehicle


class Status(enum.Enum):
    """Who flies a vehicle. Only ``FLYING`` vehicles get the station's commands; the others
    are left to their autopilot (``LOST``: it lost mocap and was handed its own LAND;
    ``SILENT``: its link is lost, its own failsafe acts; ``TAKEN``: its autopilot or pilot
    took it out of the command mode in flight) or had their motors stopped (``KILLED``)."""

    FLYING = "ok"
    LOST = "lost"
    SILENT = "link lost"
    TAKEN = "taken"
    KILLED = "killed"


#: the statuses in which the vehicle's autopilot, not the station, has it
LEFT_TO_AUTOPILOT = (Status.LOST, Status.SILENT, Status.TAKEN)


@dataclass
class VehicleRecord:
    """A vehicle of the flight (``index``: its row in the controller state ``cs``).

    Times are flight-clock seconds (the station's clock, :mod:`formflight.clock`) unless
    named otherwise; positions [m; mocap frame, z up]."""

    name: str
    index: int
    link: MavlinkVehicle
    weight: float  # m g [N]
    hover: float  # the autopilot's hover thrust fraction (0..1), read in pre-flight
    status: Status = Status.FLYING
    landing: Landing = field(default_factory=Landing)
    confirmed: bool = False  # seen armed and in the command mode by its telemetry
    takeoff_accepted: bool = False  # its autopilot accepted MAV_CMD_NAV_TAKEOFF
    takeoff_sent: float = -math.inf
    # poses: the newest accepted one (frame time, position (3,), quaternion (4,)), when it came
    # (clock time), the reason the newest was rejected ("" if it was not)
    last_pose: tuple[float, np.ndarray, np.ndarray] | None = None
    accepted: float = -math.inf
    rejection: str = ""
    seen: deque = field(default_factory=lambda: deque(maxlen=2000))  # arrival times (live view)
    rx_prev: int | None = None  # messages received at the last live-view refresh
    # commands and what the autopilot said of them
    phase: int = -1  # the controller phase last seen by the tick (events on change)
    last_mode_cmd: float = -1.0  # when arming/mode commands were last sent
    refusals_seen: int = 0
    arm_refusals: int = 0
    last_refusal: str = ""
    text_seen: float = -math.inf  # the newest STATUSTEXT judged [s, its link's clock]
    taken_since: float | None = None  # first report of being out of the mode in flight
    bad_estimate_since: float | None = None  # when its own estimate began to disagree

    @property
    def flying(self) -> bool:
        """Commanded by the station (not lost, silent, taken or killed)."""
        return self.status is Status.FLYING

    @property
    def lost(self) -> bool:
        """Left to its autopilot (mocap or link lost, or taken)."""
        return self.status in LEFT_TO_AUTOPILOT

    @property
    def killed(self) -> bool:
        return self.status is Status.KILLED

    @property
    def silent(self) -> bool:
        """Its link is lost: nothing can reach it or confirm anything."""
        return self.status is Status.SILENT

    @property
    def reachable_and_armed(self) -> bool:
        """Its heartbeat says armed, the station can reach it, and it was not seen disarmed
        after landing."""
        return (
            self.status not in (Status.KILLED, Status.SILENT) and self.link.tm.armed and not self.landing.done
        )


class Fleet:
    """The flight's vehicles in the scenario's order (the leader first)."""

    def __init__(self, records: list[VehicleRecord]) -> None:
        self.records = records
        self.by_name = {r.name: r for r in records}
        self.names = [r.name for r in records]

    def __iter__(self) -> Iterator[VehicleRecord]:
        return iter(self.records)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> VehicleRecord:
        return self.records[i]

    def named(self, name: str) -> VehicleRecord:
        return self.by_name[name]

    def with_status(self, *status: Status) -> list[str]:
        """The names of the vehicles in any of ``status``, in order."""
        return [r.name for r in self.records if r.status in status]

    def still_armed(self) -> list[str]:
        """:attr:`VehicleRecord.reachable_and_armed` vehicles, by name."""
        return [r.name for r in self.records if r.reachable_and_armed]
