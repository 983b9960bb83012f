"""An emulated vehicle: what its firmware holds (mode, targets, parameters, streams,
counters) and its onboard position controller."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MODE_MANUAL, MODE_OFFBOARD, MODE_LAND, MODE_TAKEOFF = "manual", "offboard", "land", "takeoff"
MODE_RTL = "rtl"
#: the autopilot's own mission (PX4 AUTO.MISSION, ArduCopter AUTO): the lab's stand-in for a
#: mission uploaded ahead of the flight is the scenario's leader path (an external leader's
#: ``leader.path.flies``), flown from the moment the mode is entered
MODE_MISSION = "mission"


@dataclass
class SitlVehicle:
    """One emulated vehicle: its endpoint and what its firmware holds (mode, targets,
    parameters, streams, counters). Frames: ENU [m, m/s], as everywhere outside the link."""

    name: str
    index: int
    port: int
    conn: Any  # a pymavlink connection (UDP server or pseudo-terminal)
    mode: str = MODE_MANUAL
    armed: bool = False
    setpoint_times: deque = field(default_factory=lambda: deque(maxlen=64))
    last_setpoint: float = -math.inf
    att: tuple = (1.0, 0.0, 0.0, 0.0)
    thrust_frac: float = 0.0
    target: np.ndarray | None = None  # position target [m; ENU] (position mode or land)
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))  # velocity feed-forward [m/s]
    accel: np.ndarray = field(default_factory=lambda: np.zeros(3))  # acceleration target/ff [m/s^2]
    accel_only: bool = False
    bad_data: int = 0
    dropped: int = 0  # messages lost to a link-stop fault
    refused: int = 0  # disarm commands refused by a disarm-refused fault
    link_stopped: bool = False
    nogps: bool = False  # ArduPilot: in GUIDED_NOGPS (not GUIDED)
    on_ground: bool = True
    last_vz: float = 0.0  # vertical speed at the previous loop pass [m/s]
    touchdowns: list = field(default_factory=list)  # vertical speed at each touchdown [m/s]
    peer: tuple | None = None  # UDP: the address of the last sender of valid MAVLink
    remote: int = 0  # PX4 port layout: the port it sends to until a station speaks (14540 + N)
    rates: dict[str, float] = field(default_factory=dict)  # telemetry streams [Hz] (0: off)
    params: dict[str, float] = field(default_factory=dict)  # parameters (PARAM_REQUEST_READ)
    next_send: dict[str, float] = field(default_factory=dict)  # when each stream is next due [s]
    vision: int = 0
    setpoints: int = 0
    climb_to: float = 0.0  # take-off height [m]
    climb_v: float = 0.0  # the take-off target's climb speed [m/s]
    took_off: bool = False  # ArduPilot GUIDED: a take-off command was accepted since arming
    ignored: int = 0  # position/acceleration targets ignored (GUIDED_NOGPS, or landed in GUIDED)
    last_gcs: float = -math.inf  # lab time of the station's last HEARTBEAT [s]
    last_vision: float = -math.inf  # lab time of the last VISION_POSITION_ESTIMATE [s]
    ground_since: float = math.inf  # armed on the floor since [s] (ArduPilot's auto-disarm)
    gcs_failsafe: bool = False  # ArduPilot: its GCS failsafe has fired in this flight
    blind: bool = False  # landing without a position estimate (no vision): no horizontal hold
    level_hold: bool = False  # ArduCopter's GUID_TIMEOUT passed: level, hold height
    mode_since: float = 0.0  # when the current offboard/guided mode was entered [s]
    floor_since: float = math.inf  # armed on the floor since [s] (its land detector's clock)
    events: list = field(default_factory=list)
    loop: PositionLoop | None = None  # the onboard position controller (Firmware.position_loop)


@dataclass
class PositionLoop:
    """The onboard position controller both firmwares run (PX4 ``PositionControl.cpp``,
    ArduCopter ``AC_PosControl.cpp``): a position P to a velocity setpoint plus the target's
    velocity, then a velocity PI to an acceleration plus the target's acceleration, per
    axis (x, y, z). Left out: PX4's velocity D term (on the measured acceleration, 0.2 by
    default), ArduCopter's square-root shaping of large position errors, both firmwares'
    velocity limits. The integrator runs in flight only and adds at most the acceleration
    range's top.

    Gains: ``k_pos`` [1/s], ``k_vel`` [1/s], ``k_vel_i`` [1/s^2]; ``tilt_rad`` the tilt
    limit; ``az_min``/``az_max`` the vertical acceleration range [m/s^2]."""

    k_pos: tuple[float, float, float]
    k_vel: tuple[float, float, float]
    k_vel_i: tuple[float, float, float]
    tilt_rad: float
    az_min: float
    az_max: float
    integral: np.ndarray = field(default_factory=lambda: np.zeros(3))  # of the velocity error [m/s s]

    def acceleration(
        self,
        p: np.ndarray,
        vel: np.ndarray,
        r: np.ndarray,
        v_ff: np.ndarray,
        a_ff: np.ndarray,
        dt: float,
        airborne: bool,
    ) -> tuple[float, float, float]:
        """The acceleration command [m/s^2; world] for position ``p`` [m] and velocity
        ``vel`` [m/s] toward target ``r`` with feed-forward ``v_ff`` [m/s], ``a_ff``
        [m/s^2]."""
        out = [0.0, 0.0, 0.0]
        for a in range(3):
            e_v = v_ff[a] + self.k_pos[a] * (r[a] - p[a]) - vel[a]
            ki = self.k_vel_i[a]
            if airborne and ki > 0.0:
                bound = self.az_max / ki
                self.integral[a] = min(bound, max(-bound, self.integral[a] + e_v * dt))
            out[a] = a_ff[a] + self.k_vel[a] * e_v + ki * self.integral[a]
        return out[0], out[1], out[2]
