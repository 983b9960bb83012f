"""How a flight ends on real autopilots: the hand-over to each autopilot's own LAND, the
touchdown meter, the landed test and the height ceiling.

Why a hand-over: measured on PX4 (SIH) and ArduCopter software-in-the-loop builds, a landing
that the station flies to the floor and ends by cutting thrust is not one either firmware's
land detector always accepts (ArduCopter refused the disarm after an attitude landing in
GUIDED_NOGPS for 11-16 s, until its own failsafe), and cutting thrust on one low sample of an
estimate (``--mocap mavlink`` on PX4, its height 1 m off) dropped a vehicle from 1.04 m. So
the station flies the descent itself, slowly (``mission.LAND_FINAL_SPEED_M_S``), until the
vehicle stands within :data:`HANDOVER_DZ_M` of the height it took off from for
:data:`HANDOVER_S`; then it asks for the autopilot's own LAND (PX4 AUTO.LAND, ArduCopter
LAND) and sends no more setpoints: the last centimetres, the motors' spool-down and the land
detector are the firmware's. The station disarms it itself once the autopilot's land
detector (EXTENDED_SYS_STATE.landed_state = ON_GROUND) and mocap agree that it stands on
the floor for :data:`GROUND_CONFIRM_S`; never on one of the two alone.

Every safety landing that cannot trust the station's own controller (a take-off abort, the
ceiling rule, an exit with vehicles in the air) hands over at once, wherever the vehicle is.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

#: a landing vehicle within this of its take-off height [m] ...
HANDOVER_DZ_M = 0.05
#: ... for this long [s] is handed to its autopilot's LAND (one low sample is not enough)
HANDOVER_S = 0.1
#: landed: the autopilot says ON_GROUND and mocap has it within this of its take-off height
#: [m], moving slower than :data:`GROUND_SPEED_M_S`, for :data:`GROUND_CONFIRM_S`
GROUND_DZ_M = 0.10
GROUND_SPEED_M_S = 0.15
GROUND_CONFIRM_S = 0.3
#: the autopilot's landed state must be this fresh to count [s]
LANDED_STATE_FRESH_S = 1.5
LAND_REPEAT_S = 0.25  # the LAND request is repeated this often until accepted [s]
DISARM_REPEAT_S = 0.5  # the disarm command is repeated this often until the heartbeat agrees [s]
#: the height ceiling: above its planned height (its take-off height or its reference,
#: whichever is higher) plus this [m], a vehicle is handed to its autopilot's LAND at once
CEILING_MARGIN_M = 0.3
#: a touchdown faster than this [m/s] marks the flight failed (a hard landing, or a fall)
HARD_TOUCHDOWN_M_S = 0.5
#: the touchdown meter's window: the vertical speed over the last this long before contact [s]
TOUCHDOWN_WINDOW_S = 0.05
CONTACT_DZ_M = 0.02  # contact: within this of the take-off height [m]
#: a descent flown by position targets (the ceiling rule, the vision relay) [m/s]: the
#: station's own final landing speed (``mission.LAND_FINAL_SPEED_M_S``)
DESCENT_M_S = 0.15


@dataclass
class Landing:
    """One vehicle's end of flight, as the station drives it (see the module docstring).
    Times are flight time [s]; heights in the mocap frame [m, z up]."""

    ground_z: float = 0.0  # its mocap height on the pad before take-off [m]
    handed_at: float | None = None  # when its autopilot's LAND was first asked [s]
    why: str = ""
    last_request: float = -math.inf
    low_since: float | None = None
    ground_since: float | None = None
    last_disarm: float = -math.inf
    disarms_sent: int = 0
    done: bool = False  # disarmed (its heartbeat says so) after the hand-over
    disarmed_by: str = ""  # "station" (its disarm was the last command) or "autopilot"
    airborne: bool = False  # has been above the contact height since arming
    reported: int = -1  # the land detector's last word logged (MAV_LANDED_STATE)
    #: the ceiling rule's descent for an autopilot whose own LAND is not gentle: (x, y, z
    #: [m, mocap frame], flight time [s]) where it began, or None
    descent: tuple[float, float, float, float] | None = None
    touchdown_m_s: float | None = None  # vertical speed at the first contact after flight [m/s]
    samples: deque = field(default_factory=lambda: deque(maxlen=64))  # (t, z) of recent poses

    @property
    def handed(self) -> bool:
        return self.handed_at is not None

    def low_enough(self, t: float, z: float) -> bool:
        """Whether a landing vehicle at height ``z`` [m] at time ``t`` [s] has stood within
        :data:`HANDOVER_DZ_M` of its take-off height for :data:`HANDOVER_S`."""
        if z - self.ground_z > HANDOVER_DZ_M:
            self.low_since = None
            return False
        if self.low_since is None:
            self.low_since = t
        return t - self.low_since >= HANDOVER_S

    def on_ground(self, t: float, z: float, vz: float, landed_on_ground: bool) -> bool:
        """Whether the autopilot (``landed_on_ground``: its fresh EXTENDED_SYS_STATE) and
        mocap (height ``z`` [m], vertical speed ``vz`` [m/s]) have agreed for
        :data:`GROUND_CONFIRM_S` that the vehicle stands on the floor."""
        agree = landed_on_ground and z - self.ground_z <= GROUND_DZ_M and abs(vz) <= GROUND_SPEED_M_S
        if not agree:
            self.ground_since = None
            return False
        if self.ground_since is None:
            self.ground_since = t
        return t - self.ground_since >= GROUND_CONFIRM_S

    def touchdown(self, t: float, z: float) -> float | None:
        """Feed one pose (time [s], height [m]); the vertical speed [m/s, positive down] of the
        first contact after the vehicle has flown, once, when it happens (else None)."""
        self.samples.append((t, z))
        dz = z - self.ground_z
        if dz > 2.0 * HANDOVER_DZ_M:
            self.airborne = True
            return None
        if not self.airborne or self.touchdown_m_s is not None or dz > CONTACT_DZ_M:
            return None
        old = next((s for s in self.samples if t - s[0] <= TOUCHDOWN_WINDOW_S), self.samples[0])
        span = t - old[0]
        self.touchdown_m_s = (old[1] - z) / span if span > 0.0 else 0.0
        return self.touchdown_m_s


def ceiling_m(planned_height_m: float, reference_z_m: float) -> float:
    """The height a vehicle must not exceed [m]: its planned height (the higher of its
    take-off height and its reference now) plus :data:`CEILING_MARGIN_M`."""
    return max(planned_height_m, reference_z_m) + CEILING_MARGIN_M
