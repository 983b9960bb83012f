"""What an emulated PX4 or ArduCopter firmware does on board: its parameters, the shared
part of its modes and failsafes, its land detector and its onboard position controller
(:class:`OnboardFirmware`); its MAVLink (messages in, telemetry out) is in :mod:`.firmware`,
what differs per dialect in :mod:`.px4` and :mod:`.ardupilot`, each citing the firmware
source it follows.

The onboard position controller is the firmwares' cascade (:class:`PositionLoop`) with
parameters of its own: the firmware's position and velocity loop gains (PX4 ``MPC_*``,
ArduCopter ``PSC_*``), its tilt limit (PX4 ``MPC_TILTMAX_AIR``, ArduCopter ``ANGLE_MAX``)
and the airframe's thrust range, not the ground station's law or gains
(:meth:`OnboardFirmware.position_loop`).
"""

from __future__ import annotations

import contextlib
import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from ...ground.control import CP, acceleration_to_attitude
from ...ground.trajectory import plan
from ...interfaces.link import failsafe, tuning
from ...interfaces.link import params as param_codec
from ...ui import console
from ...vehicle.dynamics import X
from ..loop import push_setpoint
from .vehicle import (
    MODE_LAND,
    MODE_MANUAL,
    MODE_MISSION,
    MODE_OFFBOARD,
    MODE_RTL,
    MODE_TAKEOFF,
    PositionLoop,
    SitlVehicle,
)

if TYPE_CHECKING:
    from ...scenario import Scenario
    from ..packing import Setup
    from .faults import FaultInjector

_ZERO3 = np.zeros(3)  # no feed-forward (read only)
SENSOR_PREARM_CHECK = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK
ONBOARD_HZ = 100.0  # the onboard position loop's rate in the emulator [Hz]


class Lab(Protocol):
    """What a firmware sees of the lab it runs in (:class:`formflight.worlds.sitl.lab.SitlLab`)."""

    mu: Any  # pymavlink's mavutil
    sc: Scenario
    st: Setup
    x: np.ndarray  # (N, X.SIZE) true states
    lring: np.ndarray  # (N, R, LR.SIZE) the onboard attitude loop's setpoint ring
    lcount: np.ndarray  # (N, LC.SIZE) int64
    fmax_total: np.ndarray  # (N,) full thrust [N]
    hover_true: np.ndarray  # (N,) hover throttle 0..1
    estimator: str
    faults: FaultInjector
    vehicles: list[SitlVehicle]


class OnboardFirmware(ABC):
    """The on-board behaviour both firmwares share; a subclass per dialect supplies the rest (the
    abstract methods below: :class:`formflight.worlds.sitl.px4.Px4`,
    :class:`formflight.worlds.sitl.ardupilot.ArduPilot`).

    ``lab`` holds the vehicles' true state and radio ring (the firmware reads its own
    vehicle's state as its estimator would, and pushes attitude setpoints to the onboard
    attitude loop through the ring)."""

    dialect: ClassVar[str]
    #: the telemetry streamed unasked [Hz], of the messages the station reads
    default_streams: ClassVar[dict[str, float]]
    #: onboard parameters the station does not read but the emulator flies by (defaults)
    onboard_defaults: ClassVar[dict[str, float]]
    #: MAV_PARAM_TYPE of each integer parameter (the rest are REAL32), as the firmware
    #: declares it (``tests/data/param_values.csv``, recorded from each firmware)
    param_types: ClassVar[dict[str, int]]
    #: whether PARAM_VALUE carries integers bytewise (PX4) or cast (ArduPilot), and the
    #: AUTOPILOT_VERSION capability bits that say so
    bytewise: ClassVar[bool]
    capabilities: ClassVar[int]
    #: the land detector: on the floor this long [s] before it reports ON_GROUND (and allows
    #: a disarm), and in LAND this long after that before it disarms itself [s]
    land_detect_s: ClassVar[float]
    land_disarm_s: ClassVar[float]
    #: SYS_STATUS marks its pre-arm check bit as present (ArduPilot) or only sets it in
    #: health (PX4)
    prearm_present: ClassVar[bool]

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self.mu = lab.mu

    # ---- set-up ---------------------------------------------------------------------
    def parameters(self, hover_true: float, overrides: dict[str, float]) -> dict[str, float]:
        """The vehicle's parameter table: the firmware's defaults, the emulator's onboard
        ones, then ``overrides`` (``sitl --param``)."""
        p = {**failsafe.DEFAULTS[self.dialect], **tuning.DEFAULTS[self.dialect], **self.onboard_defaults}
        p.update(overrides)
        return p

    def position_loop(self, v: SitlVehicle, hover: float, fmax_total: float) -> PositionLoop:
        """The onboard position controller of vehicle ``v`` from its parameters: the
        firmware's gains and tilt limit (:meth:`cascade_gains`), and the vertical
        acceleration range [m/s^2] its thrust range gives, from the firmware's lowest
        throttle in flight (:meth:`min_throttle`, on an airframe hovering at throttle
        ``hover``) to the full thrust ``fmax_total`` [N]."""
        cp = self.lab.st.cp
        mass, g = float(cp[v.index, CP.MASS]), float(cp[v.index, CP.G])
        xy, z, tilt = self.cascade_gains(v.params)
        return PositionLoop(
            k_pos=(xy[0], xy[0], z[0]),
            k_vel=(xy[1], xy[1], z[1]),
            k_vel_i=(xy[2], xy[2], z[2]),
            tilt_rad=tilt,
            az_min=g * (self.min_throttle(v.params) / hover - 1.0),
            az_max=fmax_total / mass - g,
        )

    # ---- per-dialect hooks --------------------------------------------------------------
    @staticmethod
    @abstractmethod
    def cascade_gains(
        params: dict[str, float],
    ) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
        """((position P, velocity P, velocity I) horizontal, the same vertical, tilt limit [rad])."""

    @staticmethod
    @abstractmethod
    def min_throttle(params: dict[str, float]) -> float:
        """The lowest throttle (fraction 0..1) the position controller commands in flight."""

    @abstractmethod
    def refusal_result(self) -> int:
        """The COMMAND_ACK result of a refused command."""

    @abstractmethod
    def arming_refusal(self, arm: bool) -> str:
        """The STATUSTEXT of a refused arm (``arm``) or disarm ("" for none)."""

    def arm_check(self, v: SitlVehicle, t: float) -> str:
        """Why arming is refused at lab time ``t`` [s] ("" when it is not)."""
        return ""

    @abstractmethod
    def set_mode(self, v: SitlVehicle, want: int, t: float, sub: int = 0) -> bool | None:
        """MAV_CMD_DO_SET_MODE to custom mode ``want`` (PX4: the main mode, ``sub`` its sub
        mode): True/False accepted/refused (the lab answers), None when the firmware has
        answered itself."""

    def enter_mission(self, v: SitlVehicle, t: float) -> bool:
        """The mission mode, accepted in flight only (both firmwares refuse a mission that
        would start from the floor without a take-off item: the lab's missions have none):
        the vehicle flies the scenario's leader path from lab time ``t`` [s]."""
        if not v.armed or self.on_floor(v):
            return False
        if v.mode != MODE_MISSION:
            v.mode, v.mode_since = MODE_MISSION, t
            self.say(v, "mission started (the scenario's leader path)")
        return True

    @abstractmethod
    def takeoff_allowed(self, v: SitlVehicle, h: float) -> bool:
        """Whether MAV_CMD_NAV_TAKEOFF to ``h`` [m] is accepted (the vehicle is armed)."""

    def ignores_targets(self, v: SitlVehicle) -> bool:
        """Whether position and acceleration targets are ignored now."""
        return False

    def idles_on_floor(self, v: SitlVehicle) -> bool:
        """Whether the vehicle, in offboard with a position or acceleration target, stays at
        idle on the floor (a take-off command is missing)."""
        return False

    @abstractmethod
    def vertical_speed_gain(self, v: SitlVehicle) -> float:
        """The vertical-speed loop's P gain [(m/s^2)/(m/s)]."""

    @abstractmethod
    def land_speed(self, v: SitlVehicle) -> float:
        """The firmware's LAND descent speed [m/s]."""

    @abstractmethod
    def climb_limits(self, v: SitlVehicle) -> tuple[float, float]:
        """The take-off and RTL climb's speed [m/s] and acceleration [m/s^2]."""

    @abstractmethod
    def takeoff_done(self, v: SitlVehicle) -> None:
        """The take-off climb has reached its height."""

    @abstractmethod
    def attitude_thrust(self, v: SitlVehicle) -> float:
        """Total thrust [N] of the last attitude target's ``thrust`` field."""

    @abstractmethod
    def failsafes(self, v: SitlVehicle, t: float) -> None:
        """The firmware's own reaction to a lost station, at lab time ``t`` [s]."""

    @abstractmethod
    def heartbeat_mode(self, v: SitlVehicle) -> tuple[int, int]:
        """(custom mode, MAV_AUTOPILOT) of the vehicle's HEARTBEAT."""

    @abstractmethod
    def other_message(self, v: SitlVehicle, m: Any, typ: str, t: float) -> None:
        """A message the shared handling does not know: each dialect's own, or ignored."""

    # ---- shared behaviour ------------------------------------------------------------
    def prearm_bits(self, v: SitlVehicle, t: float) -> tuple[int, int]:
        """SYS_STATUS (sensors present, health) of its pre-arm check bit: set in health when
        it could arm (it has a position estimate: :meth:`arm_check`); ArduPilot marks the
        bit present too (``GCS.cpp``), PX4 only sets it in health (``SYS_STATUS.hpp``)."""
        health = 0 if self.arm_check(v, t) else SENSOR_PREARM_CHECK
        return (SENSOR_PREARM_CHECK if self.prearm_present else 0), health

    def say(self, v: SitlVehicle, what: str) -> None:
        console.print(f"{v.name}: {what}")

    def here(self, v: SitlVehicle) -> np.ndarray:
        """The vehicle's true position [m; ENU] (3,), a copy: a hold or land target."""
        return self.lab.x[v.index, X.P : X.P + 3].copy()

    def no_position(self, v: SitlVehicle, t: float) -> bool:
        """Whether the vehicle has no position estimate at lab time ``t`` [s]: its only
        source is vision (``estimator = "vision"``) and none has arrived for 1 s (PX4
        COM_POS_FS_DELAY = 1 s; EKF2/EKF3 time out their external-vision fusion about then)."""
        return self.lab.estimator == "vision" and t - v.last_vision > 1.0

    def on_floor(self, v: SitlVehicle) -> bool:
        return bool(self.lab.x[v.index, X.GROUND] > 0.5)

    def landed(self, v: SitlVehicle, t: float) -> bool:
        """The land detector at lab time ``t`` [s]: disarmed, or armed on the floor for
        :attr:`land_detect_s` (its report: EXTENDED_SYS_STATE ON_GROUND)."""
        if self.lab.faults.active("disarm-refused", v.name, t):
            return False  # a land detector that never agrees (ArduCopter after attitude landings)
        return not v.armed or t - v.floor_since >= self.land_detect_s

    def param_value(self, v: SitlVehicle, name: str) -> tuple[float, int]:
        """PARAM_VALUE's (float field, param_type) for parameter ``name``, encoded as the
        firmware encodes it (:mod:`formflight.interfaces.link.params`)."""
        typ = self.param_types.get(name, param_codec.REAL32)
        return param_codec.encode(v.params[name], typ, self.bytewise), typ

    def ack(self, v: SitlVehicle, cmd: int, ok: bool) -> None:
        res = self.mu.mavlink.MAV_RESULT_ACCEPTED if ok else self.mu.mavlink.MAV_RESULT_DENIED
        v.conn.mav.command_ack_send(cmd, res)

    def refuse(self, v: SitlVehicle, cmd: int, text: str = "", severity: int | None = None) -> None:
        """Refuse command ``cmd`` as the firmware does: its reason first, as a STATUSTEXT
        (when it gives one; critical unless ``severity``), then its COMMAND_ACK result."""
        ml = self.mu.mavlink
        with contextlib.suppress(OSError):
            if text:
                v.conn.mav.statustext_send(
                    ml.MAV_SEVERITY_CRITICAL if severity is None else severity, text.encode()
                )
            v.conn.mav.command_ack_send(cmd, self.refusal_result())

    def refuse_arming(self, v: SitlVehicle, cmd: int, arm: bool, why: str = "") -> None:
        """A refused arm or disarm, as the firmware answers it; ``why``: the text (default:
        the firmware's)."""
        v.refused += 1
        self.refuse(v, cmd, why or self.arming_refusal(arm))

    def start_land(self, v: SitlVehicle, t: float, why: str = "land command") -> None:
        """Enter the firmware's LAND: straight down at its land speed over where it is, or,
        with no position estimate (vision gone), a blind descent: level, no horizontal hold
        (PX4's Descend, ArduCopter's LAND without position), drifting with the speed it had."""
        if v.mode != MODE_LAND:
            v.blind = self.no_position(v, t)
            x, y = self.lab.x[v.index, X.P], self.lab.x[v.index, X.P + 1]
            self.say(
                v, f"{why} at ({x:.2f}, {y:.2f}) m" + (" (blind: no position estimate)" if v.blind else "")
            )
            v.mode = MODE_LAND
            v.target = self.here(v)
            v.events.append(("land", t))  # lab time [s]

    def start_rtl(self, v: SitlVehicle, t: float, alt_m: float, why: str) -> None:
        """Return to launch: climb to ``alt_m`` [m] over where it is first (both firmwares),
        then fly over its pad and land there."""
        self.say(v, f"{why}, climbing to {alt_m:g} m")
        v.mode, v.target = MODE_RTL, self.here(v)
        v.climb_to, v.climb_v = max(alt_m, float(self.lab.x[v.index, X.P + 2])), 0.0

    def climb_force(self, i: int, climb_m_s: float, q: tuple) -> float:
        """Total thrust [N] that flies vertical speed ``climb_m_s`` [m/s, up] at attitude
        ``q`` (w, x, y, z): the firmware's vertical-speed loop (:meth:`vertical_speed_gain`),
        as its climb-rate thrust, a blind descent and a level hold use it."""
        lab = self.lab
        cp = lab.st.cp
        mass, g = cp[i, CP.MASS], cp[i, CP.G]
        kz = self.vertical_speed_gain(lab.vehicles[i])
        tilt_cos = max(0.5, 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]))
        f = mass * (g + kz * (climb_m_s - lab.x[i, X.V + 2])) / tilt_cos
        return float(min(max(f, 0.0), lab.fmax_total[i]))

    def set_stream(self, v: SitlVehicle, typ: str, hz: float, t: float) -> None:
        """Stream ``typ`` at ``hz`` (0: off) from lab time ``t``."""
        v.rates[typ] = hz
        if hz > 0.0:
            v.next_send.setdefault(typ, t)

    def enter_offboard(self, v: SitlVehicle, t: float, recent: list[float]) -> None:
        """Offboard (PX4) or GUIDED (ArduPilot) accepted at lab time ``t`` [s]; ``recent``:
        the setpoints of the last second."""
        if v.mode != MODE_OFFBOARD:
            v.mode, v.mode_since = MODE_OFFBOARD, t
            if not recent:  # ArduPilot GUIDED without targets: hold where it is
                v.target = self.here(v)
                v.vel, v.accel, v.accel_only = np.zeros(3), np.zeros(3), False

    # ---- onboard behaviour ------------------------------------------------------------
    def onboard(self, v: SitlVehicle, t: float, dt: float) -> None:
        """One pass of the onboard loop at lab time ``t`` [s], ``dt`` [s] after the last:
        failsafes, then the attitude setpoint for the onboard attitude loop."""
        lab = self.lab
        i = v.index
        loop = v.loop
        assert loop is not None  # set up with the vehicle
        mass, g = lab.st.cp[i, CP.MASS], lab.st.cp[i, CP.G]
        self.failsafes(v, t)
        if not (v.armed and self.on_floor(v)):
            v.floor_since = math.inf
        elif v.floor_since == math.inf:
            v.floor_since = t
        if not v.armed:
            push_setpoint(lab.lring, lab.lcount, i, t, (1.0, 0.0, 0.0, 0.0), 0.0, False)
            return
        idle = 0.1 * mass * g
        position_type = v.target is not None or v.accel_only  # (attitude targets may take off)
        if v.mode == MODE_OFFBOARD and position_type and self.idles_on_floor(v):
            push_setpoint(lab.lring, lab.lcount, i, t, (1.0, 0.0, 0.0, 0.0), idle, True)
            return
        if v.mode == MODE_OFFBOARD and v.accel_only:  # acceleration target: onboard mapping only
            a = v.accel
            qw, qx, qy, qz, thrust, *_ = acceleration_to_attitude(
                a[0], a[1], a[2], 0.0, mass, g, loop.tilt_rad, loop.az_min, loop.az_max
            )
            push_setpoint(lab.lring, lab.lcount, i, t, (qw, qx, qy, qz), thrust, True)
            return
        if v.mode == MODE_LAND and self._land_without_target(v, t, dt):
            return
        fv = fa = _ZERO3
        if v.mode == MODE_MISSION:  # the path as its own plan: a target with its feed-forward
            px, py, pz, vx, vy, vz, ax, ay, az = plan(lab.st.tp, t - v.mode_since)
            v.target = np.array((px, py, pz))
            fv, fa = np.array((vx, vy, vz)), np.array((ax, ay, az))
        elif v.mode == MODE_OFFBOARD:
            fv, fa = v.vel, v.accel
        target = v.target  # always set in LAND, TAKEOFF, RTL and MISSION (on entry)
        if target is not None and v.mode in (MODE_LAND, MODE_TAKEOFF, MODE_OFFBOARD, MODE_RTL, MODE_MISSION):
            self._track(v, t, dt, target, fv, fa)
        elif v.mode == MODE_OFFBOARD:
            force = self.climb_force(i, 0.0, v.att) if v.level_hold else self.attitude_thrust(v)
            push_setpoint(lab.lring, lab.lcount, i, t, v.att, force, True)
        else:  # armed, not in offboard: idle on the floor
            push_setpoint(lab.lring, lab.lcount, i, t, (1.0, 0.0, 0.0, 0.0), idle, True)

    def _land_without_target(self, v: SitlVehicle, t: float, dt: float) -> bool:
        """LAND's passes that fly no position target, at lab time ``t`` [s], ``dt`` [s] after
        the last: landed (its land detector agrees): disarm; no position estimate: a blind
        descent, level at the land speed [m/s]. True when it has pushed the setpoint."""
        lab = self.lab
        i = v.index
        x = lab.x
        speed = self.land_speed(v)
        settled = self.landed(v, t) and t - v.floor_since >= self.land_detect_s + self.land_disarm_s
        if settled and v.target is not None and v.target[2] < 0.0:
            v.armed, v.mode = False, MODE_MANUAL  # its land detector says landed: disarm
            self.say(v, f"landed, disarmed at ({x[i, X.P]:.2f}, {x[i, X.P + 1]:.2f}) m")
            push_setpoint(lab.lring, lab.lcount, i, t, (1.0, 0.0, 0.0, 0.0), 0.0, False)
            return True
        v.blind = v.blind or self.no_position(v, t)
        if v.blind:  # no position: level, down at the land speed, no horizontal hold
            if v.target is not None:
                v.target[2] = max(-0.3, v.target[2] - speed * dt)
            level = (1.0, 0.0, 0.0, 0.0)
            push_setpoint(lab.lring, lab.lcount, i, t, level, self.climb_force(i, -speed, level), True)
            return True
        return False

    def _track(
        self, v: SitlVehicle, t: float, dt: float, target: np.ndarray, fv: np.ndarray, fa: np.ndarray
    ) -> None:
        """Fly the position ``target`` [m; ENU] (3,) with velocity ``fv`` [m/s] and
        acceleration ``fa`` [m/s^2] fed forward, at lab time ``t`` [s], ``dt`` [s] after the
        last pass: the take-off and RTL climb profile (which moves the target), RTL over the
        pad, LAND's descent, then the onboard position loop's acceleration as an attitude
        setpoint (eq 7-8's mapping)."""
        lab = self.lab
        i = v.index
        x = lab.x
        loop = v.loop
        assert loop is not None  # set up with the vehicle
        if v.mode in (MODE_TAKEOFF, MODE_RTL) and target[2] < v.climb_to:
            # a jerk-free climb: up to the climb speed, braking so as to stop at the height
            vmax, amax = self.climb_limits(v)
            brake = math.sqrt(2.0 * amax * max(0.0, v.climb_to - target[2]))
            v_new = min(vmax, brake, v.climb_v + amax * dt)
            # the climb profile's own velocity and acceleration, fed forward
            fv, fa = np.array((0.0, 0.0, v_new)), np.array((0.0, 0.0, (v_new - v.climb_v) / dt))
            v.climb_v = v_new
            target[2] = min(v.climb_to, target[2] + v.climb_v * dt)
            if target[2] >= v.climb_to and v.mode == MODE_TAKEOFF:
                self.takeoff_done(v)
        elif v.mode == MODE_RTL:  # at the return height: over the pad, then land
            pad = lab.st.pads[i]
            target[0], target[1] = pad[0], pad[1]
            if math.hypot(x[i, X.P] - pad[0], x[i, X.P + 1] - pad[1]) < 0.2:
                v.mode = MODE_LAND
                self.say(v, "RTL over its pad: landing")
        tgt = target.copy()
        if v.mode == MODE_LAND:
            target[2] = max(-0.3, target[2] - self.land_speed(v) * dt)
            tgt = target
        ax, ay, az = loop.acceleration(
            x[i, X.P : X.P + 3], x[i, X.V : X.V + 3], tgt, fv, fa, dt, bool(x[i, X.GROUND] < 0.5)
        )
        mass, g = lab.st.cp[i, CP.MASS], lab.st.cp[i, CP.G]
        qw, qx, qy, qz, thrust, *_ = acceleration_to_attitude(
            ax, ay, az, 0.0, mass, g, loop.tilt_rad, loop.az_min, loop.az_max
        )
        push_setpoint(lab.lring, lab.lcount, i, t, (qw, qx, qy, qz), thrust, True)
