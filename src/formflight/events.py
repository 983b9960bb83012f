"""The event table of a run: what happened, when, to which vehicle.

Rows of an (E, EVR.SIZE) float64 array ``ev`` = (t [s], vehicle index, code, value), with the count
in ``evn`` (1,) int64. Written by the compiled loop on both sides (the ground station's
mission logic and the vehicles' autopilots), read into a log by
:func:`formflight.worlds.sim.events_of` (names: :data:`EVENT_NAMES`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ._jit import kernel
from .layout import layout

if TYPE_CHECKING:
    import numpy as np

#: one row of the event table ``ev`` (E, EVR.SIZE)
EVR = layout(
    "EVRLayout", "event row", [("T", 1), ("VEHICLE", 1), ("CODE", 1), ("VALUE", 1)]
)  # [s], index, EV_*, value

#: event codes are floats so that :func:`log_event` compiles once, not once per literal code
EV_PHASE, EV_ARENA_EXIT, EV_FORMATION_FLAG, EV_FAILSAFE, EV_VEHICLE_DISARMED = 1.0, 2.0, 3.0, 4.0, 5.0
EV_SAFETY = 6.0  # a safety rule began to hold (value: its code, formflight.ground.safety.RULE_NAMES)
EVENT_NAMES = {
    EV_PHASE: "phase",
    EV_ARENA_EXIT: "arena_exit",
    EV_FORMATION_FLAG: "formation_guard",
    EV_FAILSAFE: "link_failsafe",
    EV_VEHICLE_DISARMED: "vehicle_disarmed",
    EV_SAFETY: "safety",
}


@kernel
def log_event(ev: np.ndarray, evn: np.ndarray, t: float, vehicle: int, code: float, value: float) -> None:
    """Append (t, vehicle, code, value) to the event table; counts overflow but never fails."""
    k = evn[0]
    evn[0] = k + 1  # first: each array's last use then ends a block of its own, which
    # lets numba drop their reference counts in every compiled caller (docs/performance.md)
    if k < ev.shape[0]:
        ev[k, EVR.T] = t
        ev[k, EVR.VEHICLE] = vehicle
        ev[k, EVR.CODE] = code
        ev[k, EVR.VALUE] = value
