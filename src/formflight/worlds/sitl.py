"""The software-in-the-loop lab: simulated vehicles in real time that speak MAVLink 2 on
loopback as PX4 or ArduCopter does, and a NatNet mocap server that serves their poses with
the simulated Vicon's noise, latency and occlusions.

Each vehicle is one UDP endpoint (``udp:127.0.0.1:PORT`` for ``formflight fly``; with
``px4_ports`` PX4 SITL's layout, the station listening with ``udpin:``), or with ``--serial``
one serial pseudo-terminal (``serial:/dev/pts/N:57600``): HEARTBEAT (1 Hz), COMMAND_LONG
arm/disarm (400, force-disarm with 21196), set mode (176: PX4 OFFBOARD = 6, ArduPilot
GUIDED = 4 / GUIDED_NOGPS = 20), land (21), terminate (185), take-off (22), with
COMMAND_ACK and STATUSTEXT reasons; SET_ATTITUDE_TARGET (quaternion + thrust) and
SET_POSITION_TARGET_LOCAL_NED (position; velocity/acceleration fed forward);
VISION_POSITION_ESTIMATE; PARAM_REQUEST_READ; telemetry as each firmware streams it
(:data:`DEFAULT_STREAMS`), changed by MAV_CMD_SET_MESSAGE_INTERVAL (511) and, on ArduPilot,
REQUEST_DATA_STREAM. On UDP a vehicle answers the last sender of valid MAVLink.

What each firmware does, and the source file it is taken from, is in the methods that do it
(:meth:`SitlLab._handle`, :meth:`SitlLab._failsafes`, :meth:`SitlLab._attitude_thrust`,
:meth:`SitlLab._refuse_arming`, :meth:`SitlLab._start_land`) and tabled in
docs/lab-guide.md ("What formflight sitl takes from each firmware"): OFFBOARD refused without
a setpoint stream; GUIDED_NOGPS ignoring position targets; GUIDED ignoring them on the floor
until a take-off command; thrust as a climb rate unless GUID_OPTIONS bit 3; the firmware's
default attitude gain (MC_ROLL_P, ATC_ANG_RLL_P) in the onboard loop; arming refused on a
vision-only estimator without vision; disarm refused until landed; ArduPilot's auto-disarm;
setpoint-loss and GCS failsafes as their parameters say (RTL climbing to its altitude); a
blind landing without vision.

Physics and the onboard attitude loop are formflight's (``loop.advance_vehicles``), locked to
the wall clock.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import math
import os
import select
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import UserError
from ..ground.control import CP, PL, acceleration_to_attitude, position_control
from ..interfaces.link import failsafe, tuning
from ..interfaces.link.frames import (
    enu_to_ned,
    ned_to_enu,
    quat_enu_to_ned,
    quat_ned_to_enu,
    quat_to_euler_frd,
)
from ..interfaces.link.mavlink import (
    APM_GUIDED,
    APM_GUIDED_NOGPS,
    APM_LAND,
    APM_RTL,
    FORCE_DISARM,
    MAV_CMD_ARM,
    MAV_CMD_LAND,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_CMD_SET_MODE,
    MAV_CMD_TAKEOFF,
    MAV_CMD_TERMINATE,
    PX4_AUTO_LAND,
    PX4_AUTO_RTL,
    PX4_AUTO_TAKEOFF,
    PX4_OFFBOARD,
    load_signing_key,
    mavutil,
)
from ..interfaces.mocap.natnet import NatNetServer
from ..realtime import raise_priority
from ..ui import console
from ..vehicle.airframe import VP
from ..vehicle.autopilot import OP
from ..vehicle.dynamics import X
from .loop import advance_vehicles, push_setpoint
from .packing import setup
from .state import new_state, world_params

if TYPE_CHECKING:
    from ..interfaces.link.radio import RadioSpec
    from ..scenario import Scenario

MODE_MANUAL, MODE_OFFBOARD, MODE_LAND, MODE_TAKEOFF = "manual", "offboard", "land", "takeoff"
MODE_RTL = "rtl"
_ZERO3 = np.zeros(3)  # no feed-forward (read only)

#: the telemetry each dialect streams unasked [Hz], of the messages the station reads.
#: PX4: its MAVLink instance on the offboard port runs in onboard mode (``mavlink_main.cpp``,
#: ``MAVLINK_MODE_ONBOARD``: LOCAL_POSITION_NED 30 Hz, ATTITUDE_QUATERNION 50 Hz; SYS_STATUS
#: as in every mode). ArduPilot: nothing but HEARTBEAT until a ground station asks, its
#: SRn_* stream rates default to 0 (``GCS_Mavlink.cpp``, ``Parameters.cpp``).
DEFAULT_STREAMS: dict[str, dict[str, float]] = {
    "px4": {"LOCAL_POSITION_NED": 30.0, "ATTITUDE_QUATERNION": 50.0, "SYS_STATUS": 1.0},
    "ardupilot": {},
}
#: message ids of the streams the lab can send (MAV_CMD_SET_MESSAGE_INTERVAL's param1)
STREAM_IDS = {32: "LOCAL_POSITION_NED", 31: "ATTITUDE_QUATERNION", 30: "ATTITUDE", 1: "SYS_STATUS"}
#: ArduPilot's REQUEST_DATA_STREAM group of each (MAV_DATA_STREAM: POSITION, EXTRA1, EXTENDED_STATUS)
APM_GROUP_OF = {"LOCAL_POSITION_NED": 6, "ATTITUDE": 10, "SYS_STATUS": 2}
TAKEOFF_DEFAULT_M = 1.0  # when MAV_CMD_NAV_TAKEOFF gives no height (PX4's MIS_TAKEOFF_ALT is 2.5 m)


FAULTS = {
    "mocap-stop": "that body disappears from the mocap stream",
    "mocap-nan": "that body's pose is streamed as NaN (tracked, but garbage)",
    "mocap-jump": "that body's streamed position jumps 2 m along +x and stays there",
    "push": "a 6 N push along +x, more than the 25 deg tilt limit can hold: it drifts out",
    "collide": "a push toward the nearest other vehicle until the two are 0.35 m apart",
    "garbage": "the vehicle's endpoint sends 3 s of malformed MAVLink to the ground station",
    "link-stop": "the vehicle's link goes silent both ways (a radio out of range): no telemetry, "
    "no commands; its own setpoint-loss failsafe lands it",
    "disarm-refused": "every (non-forced) disarm is refused as the firmware refuses it in the air "
    "(PX4: TEMPORARILY_REJECTED + 'Disarming denied: not landed'; ArduPilot: FAILED); it stays armed",
    "estimate-jump": "the vehicle's own position estimate (LOCAL_POSITION_NED) jumps 1 m up and stays "
    "there (a vision fusion that starts wrong)",
    "no-streams": "the vehicle streams nothing but HEARTBEAT and ignores every request for "
    "telemetry (SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM); SECONDS is ignored",
    "stuck": "the vehicle is tethered to the floor (a strap 5 cm long, a snagged guard): it "
    "cannot climb above 5 cm, whatever the thrust",
    "arm-refused": "from SECONDS after the lab starts (not the first arm), every arm is refused "
    "(PX4: TEMPORARILY_REJECTED + STATUSTEXT; ArduPilot: FAILED + 'PreArm: ...')",
}


@dataclass
class Fault:
    """A fault to inject, ``seconds`` after the first arm command (kinds: :data:`FAULTS`)."""

    kind: str
    vehicle: str
    seconds: float


def parse_fault(text: str, names: list[str] | None = None) -> Fault:
    """``KIND:VEHICLE:SECONDS`` -> :class:`Fault` (``names``: the lab's vehicles, checked)."""
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in FAULTS:
        raise UserError(
            f"--fault = {text!r}: expected KIND:VEHICLE:SECONDS with KIND one of {', '.join(FAULTS)}"
        )
    if names is not None and parts[1] not in names:
        raise UserError(f"--fault = {text!r}: no vehicle {parts[1]!r} (vehicles: {', '.join(names)})")
    try:
        return Fault(parts[0], parts[1], float(parts[2]))
    except ValueError:
        raise UserError(f"--fault = {text!r}: SECONDS must be a number") from None


def _pty_link_class() -> Any:
    """A pymavlink ``mavfile`` on the master side of a pseudo-terminal: the vehicle's serial
    port, which ``fly`` opens as ``serial:/dev/pts/N:BAUD`` through pyserial like a radio's
    USB serial port. The slave side is kept open here, so the port survives the ground
    station closing and reopening it. No byte rate is imposed (use ``--radio`` for that)."""
    mu = mavutil()

    class _PtyLink(mu.mavfile):  # type: ignore[name-defined]  # pymavlink: no type stubs
        def __init__(self, source_system: int) -> None:
            import tty

            self.master, self._slave = os.openpty()
            tty.setraw(self._slave)
            tty.setraw(self.master)
            os.set_blocking(self.master, False)
            self.device = os.ttyname(self._slave)
            mu.mavfile.__init__(
                self, self.master, self.device, source_system=source_system, source_component=1
            )

        def recv(self, n: int | None = None) -> bytes:
            try:
                return os.read(self.master, n or 4096)
            except (BlockingIOError, OSError):
                return b""

        def write(self, buf: bytes) -> int:
            try:
                return os.write(self.master, buf)
            except (BlockingIOError, OSError):  # nobody reading and the buffer is full: dropped
                return 0

        def close(self) -> None:
            for fd in (self.master, self._slave):
                with contextlib.suppress(OSError):
                    os.close(fd)

    return _PtyLink


def _udp_server_class() -> Any:
    """pymavlink's UDP server (``udpin:``) that also records the sender of the datagram it
    read last (``sender``): the lab answers only the last sender of valid MAVLink, where
    pymavlink's own server sends to every address it has heard from, garbage included."""
    mu = mavutil()

    class _UdpServer(mu.mavudp):  # type: ignore[name-defined]  # pymavlink: no type stubs
        sender: tuple | None = None

        def __init__(self, address: str, source_system: int, source_component: int) -> None:
            super().__init__(
                address, input=True, source_system=source_system, source_component=source_component
            )

        def recv(self, n: int | None = None) -> bytes | str:
            try:
                data, addr = self.port.recvfrom(65535)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                return ""
            self.sender = addr
            self.clients.add(addr)
            self.clients_last_alive[addr] = time.time()
            return data

    return _UdpServer


@dataclass
class SitlVehicle:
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
    events: list = field(default_factory=list)


class SitlLab:
    """N simulated vehicles on UDP ports ``base_port + i`` and a NatNet server.

    Args:
        sc: scenario (vehicles, pads, noise, autopilot gains).
        base_port: first vehicle's UDP port (127.0.0.1); the others follow; 0: free ports
            chosen by the system (each vehicle's ``port`` holds the one bound).
        mocap_port: NatNet command port (data port = mocap_port + 1); 0: free ports.
        dialect: "px4" or "ardupilot" (mode numbers, heartbeat autopilot id, and each
            firmware's behaviour as the module docstring lists it).
        params: onboard parameters set (name -> value) over the firmware's defaults
            (:data:`formflight.interfaces.link.failsafe.DEFAULTS`,
            :data:`formflight.interfaces.link.tuning.DEFAULTS`).
        hover_throttle: the airframe's true hover thrust, fraction 0..1 of full throttle
            (default: m g over the scenario's maximum thrust). ArduPilot reports it as its
            learned MOT_THST_HOVER; PX4's MPC_THR_HOVER stays at its parameter value.
        px4_ports: PX4 SITL's port layout for its offboard MAVLink instance
            (``px4-rc.mavlink``: ``-u 14580+N -o 14540+N``): vehicle N listens on
            ``base_port + 40 + N`` and sends to ``base_port + N`` until a ground station
            speaks to it (then to that station); ``fly`` listens with ``udpin:``.
        estimator: "vision" (the vehicle's position comes only from VISION_POSITION_ESTIMATE,
            a mocap lab's setup: without vision for 1 s it has none) or "onboard" (it has
            its own, e.g. GPS: ``fly --mocap mavlink``, ``--vision-rate 0``).
    """

    def __init__(
        self,
        sc: Scenario,
        base_port: int = 14540,
        mocap_port: int = 1510,
        dialect: str = "px4",
        host: str = "127.0.0.1",
        faults: list[Fault] | None = None,
        seed: int = 0,
        signing_key: bytes | None = None,
        serial: bool = False,
        params: dict[str, float] | None = None,
        hover_throttle: float | None = None,
        estimator: str = "vision",
        px4_ports: bool = False,
    ) -> None:
        mu = mavutil()
        self.mu = mu
        self.sc = sc
        self.st = setup(sc)
        self.dialect = dialect
        self.host = host
        n = len(self.st.names)
        # the vehicles' arrays, from the one constructor the simulator uses (the lab's
        # ground arrays stay unused: the station flies these vehicles over MAVLink)
        state = new_state(self.st, events=1024, link_ring=64)
        self.x, self.sp, self.fcmd, self.gusts = state.x, state.sp, state.fcmd, state.gusts
        self.lring, self.lcount, self.ev, self.evn = state.lring, state.lcount, state.ev, state.evn
        self.clock, self.tnow = state.clock, state.tnow
        self.gp = world_params(sc, self.st)
        self.mem = np.zeros((n, PL.SIZE))  # onboard position-controller memory
        self.fmax_total = 4.0 * self.st.vp[:, VP.FMAX]
        weight = self.st.cp[:, CP.MASS] * self.st.cp[:, CP.G]
        if hover_throttle is not None and not 0.1 <= hover_throttle <= 0.9:
            raise UserError(f"--hover-throttle = {hover_throttle}: allowed 0.1 to 0.9")
        #: the throttle (fraction 0..1) each airframe hovers at: force = throttle x weight / it
        self.hover_true = np.full(n, hover_throttle) if hover_throttle else weight / self.fmax_total
        if estimator not in ("vision", "onboard"):
            raise UserError(f"--estimator = {estimator!r}: allowed vision, onboard")
        self.estimator = estimator
        self.vehicles: list[SitlVehicle] = []
        if px4_ports and (dialect != "px4" or not base_port or serial):
            raise UserError(
                "--px4-ports: PX4's UDP layout needs --autopilot px4, a --mavlink-base-port and no --serial"
            )
        self.px4_ports = px4_ports
        for i, name in enumerate(self.st.names):
            port = base_port + i if base_port else 0  # 0: a free port chosen by the system
            if px4_ports:
                port = base_port + 40 + i  # PX4 listens on 14580 + N
            try:
                if serial:
                    conn = _pty_link_class()(i + 1)
                else:
                    conn = _udp_server_class()(f"{host}:{port}", source_system=i + 1, source_component=1)
            except OSError as exc:
                where = "a pseudo-terminal" if serial else f"{host}:{port}"
                raise UserError(f"--mavlink-base-port: cannot open {where} ({exc})") from None
            if not serial:
                port = conn.port.getsockname()[1]  # the port actually bound
            if signing_key is not None:  # require signed commands: unsigned ones are rejected
                conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=lambda *_: False)
            v = SitlVehicle(name, i, port, conn)
            if px4_ports:  # PX4 sends to 14540 + N before any ground station has spoken
                v.peer = (host, base_port + i)
                v.remote = base_port + i
            quiet = any(f.kind == "no-streams" and f.vehicle == name for f in faults or [])
            v.rates = {} if quiet else dict(DEFAULT_STREAMS[dialect])
            v.next_send = dict.fromkeys(["HEARTBEAT", *v.rates], 0.0)
            v.params = {**failsafe.DEFAULTS[dialect], **tuning.DEFAULTS[dialect]}
            if dialect == "ardupilot":  # learned in flight and saved (MOT_HOVER_LEARN = 2)
                v.params["MOT_THST_HOVER"] = round(float(self.hover_true[i]), 3)
            v.params.update(params or {})
            # the onboard attitude loop flies the firmware's angle gain (one gain for roll and
            # pitch in this model: the lower of the two)
            self.st.op[i, OP.KATT_RP] = min(tuning.attitude_gain(dialect, v.params))
            self.vehicles.append(v)
        try:
            self.natnet = NatNetServer(
                self.st.names,
                host=host,
                command_port=mocap_port,
                data_port=mocap_port + 1 if mocap_port else None,
            )
        except OSError as exc:
            raise UserError(f"--mocap-port: cannot listen on {host}:{mocap_port} ({exc})") from None
        self.rng = np.random.default_rng(seed)
        self.mocap_queue: deque = deque()
        self.occluded = np.zeros(n, dtype=int)
        self.faults = faults or []
        self.t_first_arm: float | None = None
        self.serial = serial
        self._fired: set[int] = set()  # faults already started (by index)
        self._ended: set[int] = set()  # faults that are over (by index)
        self._warm_up()
        self._garbage_n = 0
        self._stop = False
        self.max_gap_s = 0.0  # longest pass of the real-time loop after the first arm [s]
        self.stale_frames = 0  # mocap frames dropped as stale after a stall of this process

    def _touchdowns(self) -> None:
        """Report each touchdown with the vertical speed the vehicle had just before it
        [m/s] (its true state, sampled every loop pass)."""
        for v in self.vehicles:
            i = v.index
            on = bool(self.x[i, X.GROUND] > 0.5)
            if on and not v.on_ground and self.t_first_arm is not None:
                v.touchdowns.append(v.last_vz)
                self._say(v, f"touched down at {abs(v.last_vz):.2f} m/s")
            v.on_ground = on
            v.last_vz = float(self.x[i, X.V + 2])

    def _warm_up(self) -> None:
        """Run every compiled function the loop uses once, on scratch data, before the lab
        is ready: a first call compiles (or loads from the cache), and a stall of a few
        tenths of a second in the middle of a flight would stop the mocap stream."""
        cp = self.st.cp
        z = 0.0
        position_control(
            np.zeros_like(self.mem),
            0,
            0,
            cp,
            0.01,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
            False,
            np.bool_(True),
        )
        acceleration_to_attitude(0.0, 0.0, 0.0, 0.0, cp[0, CP.MASS], cp[0, CP.G], cp[0, CP.TILT], -5.0, 5.0)
        lring, lcount = self.lring.copy(), self.lcount.copy()
        push_setpoint(lring, lcount, 0, 0.0, (1.0, 0.0, 0.0, 0.0), 0.0, False)
        self._advance(0.0)

    def _advance(self, t: float) -> None:
        advance_vehicles(
            t,
            self.x,
            self.st.vp,
            self.st.op,
            self.sp,
            self.fcmd,
            self.lring,
            self.lcount,
            self.gusts,
            self.ev,
            self.evn,
            self.clock,
            self.tnow,
            self.gp,
        )

    # ---- MAVLink handling -----------------------------------------------------------
    def _ack(self, v: SitlVehicle, cmd: int, ok: bool) -> None:
        res = self.mu.mavlink.MAV_RESULT_ACCEPTED if ok else self.mu.mavlink.MAV_RESULT_DENIED
        v.conn.mav.command_ack_send(cmd, res)

    def _refuse_arming(self, v: SitlVehicle, cmd: int, arm: bool, why: str = "") -> None:
        """A refused arm or disarm, as each firmware answers it. PX4 (``Commander.cpp``,
        ``Commander::arm``/``Commander::disarm``): a STATUSTEXT ("Disarming denied: not
        landed", "Arming denied: Resolve system health failures first"), then
        MAV_RESULT_TEMPORARILY_REJECTED. ArduPilot (``GCS_Mavlink.cpp``,
        ``handle_command_component_arm_disarm``): MAV_RESULT_FAILED, the reason (if any) in
        its own STATUSTEXT ("PreArm: ..." for arming). ``why``: the text (default: the
        fault's)."""
        v.refused += 1
        if self.dialect == "px4":
            text = why or ("Disarming denied: not landed" if not arm else "Arming denied: not landed")
        else:
            text = why or ("PreArm: refused (fault)" if arm else "")
        self._refuse(v, cmd, text)

    def _refuse(self, v: SitlVehicle, cmd: int, text: str = "", severity: int | None = None) -> None:
        """Refuse command ``cmd`` as the firmware does: its reason first, as a STATUSTEXT
        (when it gives one; critical unless ``severity``), then the COMMAND_ACK result it
        uses: PX4 TEMPORARILY_REJECTED (``Commander.cpp``), ArduPilot FAILED
        (``GCS_Mavlink.cpp``)."""
        mu = self.mu.mavlink
        with contextlib.suppress(OSError):
            if text:
                v.conn.mav.statustext_send(
                    mu.MAV_SEVERITY_CRITICAL if severity is None else severity, text.encode()
                )
            px4 = self.dialect == "px4"
            v.conn.mav.command_ack_send(
                cmd, mu.MAV_RESULT_TEMPORARILY_REJECTED if px4 else mu.MAV_RESULT_FAILED
            )

    def _no_position(self, v: SitlVehicle, t: float) -> bool:
        """Whether the vehicle has no position estimate at lab time ``t`` [s]: its only
        source is vision (``estimator = "vision"``) and none has arrived for 1 s (PX4
        COM_POS_FS_DELAY = 1 s; EKF2/EKF3 time out their external-vision fusion about then)."""
        return self.estimator == "vision" and t - v.last_vision > 1.0

    def _fault_active(self, kind: str, name: str, t: float, from_start: bool = False) -> bool:
        """Whether a fault of ``kind`` on vehicle ``name`` has begun by lab time ``t`` [s]
        (its seconds count from the first arm, or with ``from_start`` from the lab's start)."""
        t0 = 0.0 if from_start else self.t_first_arm
        if t0 is None:
            return False
        return any(f.kind == kind and f.vehicle == name and t - t0 >= f.seconds for f in self.faults)

    def _handle(self, v: SitlVehicle, m: Any, t: float) -> None:
        typ = m.get_type()
        if typ == "BAD_DATA":
            v.bad_data += 1
            return
        if self._fault_active("link-stop", v.name, t):
            v.dropped += 1  # the radio is out: nothing reaches the autopilot
            return
        if typ == "COMMAND_LONG":
            cmd = int(m.command)
            if cmd == MAV_CMD_ARM:
                if m.param1 > 0.5:
                    ok = bool(self.x[v.index, X.GROUND] > 0.5 or v.armed)
                    if not v.armed and self._fault_active("arm-refused", v.name, t, from_start=True):
                        self._refuse_arming(v, cmd, arm=True)
                        return
                    if not v.armed and self.dialect == "px4" and self._no_position(v, t):
                        # EKF2 with vision as its only position source has none yet: the
                        # health checks fail (Commander.cpp, HealthAndArmingChecks)
                        self._refuse_arming(
                            v, cmd, arm=True, why="Arming denied: Resolve system health failures first"
                        )
                        return
                    if ok and not v.armed:
                        self._say(v, "armed")
                        v.took_off, v.gcs_failsafe, v.blind = False, False, False
                        v.ground_since = t
                    v.armed = v.armed or ok
                    if ok and self.t_first_arm is None:
                        self.t_first_arm = t
                else:
                    forced = int(m.param2) == FORCE_DISARM
                    ok = bool(self.x[v.index, X.GROUND] > 0.5 or forced)
                    if not forced and (not ok or self._fault_active("disarm-refused", v.name, t)):
                        self._refuse_arming(v, cmd, arm=False)  # its land detector disagrees
                        return
                    if ok and v.armed:
                        self._say(v, "disarmed" if int(m.param2) != FORCE_DISARM else "force-disarmed")
                    if ok:
                        v.armed, v.mode = False, MODE_MANUAL
                self._ack(v, cmd, ok)
            elif cmd == MAV_CMD_SET_MODE:
                want = int(m.param2)
                offboard = (
                    (want == PX4_OFFBOARD)
                    if self.dialect == "px4"
                    else want in (APM_GUIDED, APM_GUIDED_NOGPS)
                )
                if (
                    offboard
                    and self.dialect == "ardupilot"
                    and want == APM_GUIDED
                    and self._no_position(v, t)
                ):
                    # GUIDED needs a position estimate (mode.cpp, Mode::requires_position)
                    warning = self.mu.mavlink.MAV_SEVERITY_WARNING
                    self._refuse(v, cmd, "Mode change failed: GUIDED requires position", warning)
                    return
                if offboard:
                    v.nogps = self.dialect == "ardupilot" and want == APM_GUIDED_NOGPS
                    recent = [s for s in v.setpoint_times if t - s <= 1.0]
                    ok = self.dialect != "px4" or (len(recent) >= 3 and t - recent[0] >= 0.8)
                    if ok and v.mode != MODE_OFFBOARD:
                        v.mode, v.mode_since = MODE_OFFBOARD, t
                        if not recent:  # ArduPilot GUIDED without targets: hold where it is
                            v.target = self._here(v)
                            v.vel, v.accel, v.accel_only = np.zeros(3), np.zeros(3), False
                elif self.dialect == "ardupilot" and want == APM_LAND:
                    ok = True
                    self._start_land(v, t)
                else:
                    ok = False
                self._ack(v, cmd, ok)
            elif cmd == MAV_CMD_LAND:
                self._start_land(v, t)
                self._ack(v, cmd, True)
            elif cmd == MAV_CMD_TAKEOFF:
                # PX4: from any armed state (AUTO.TAKEOFF); ArduPilot: armed, landed, in GUIDED
                # and to a height above the current one (takeoff.cpp, Mode::do_user_takeoff)
                h = float(m.param7) if math.isfinite(m.param7) and m.param7 > 0 else TAKEOFF_DEFAULT_M
                ok = v.armed and (
                    self.dialect == "px4"
                    or (
                        v.mode == MODE_OFFBOARD
                        and not v.nogps
                        and self.x[v.index, X.GROUND] > 0.5
                        and h > self.x[v.index, X.P + 2]
                    )
                )
                if ok:
                    v.climb_to, v.climb_v = h, 0.0
                    v.target = self._here(v)
                    v.mode = MODE_TAKEOFF
                    v.took_off = True
                    self._say(v, f"take-off to {h:.2f} m")
                self._ack(v, cmd, ok)
            elif cmd == MAV_CMD_SET_MESSAGE_INTERVAL:
                if self._fault_active("no-streams", v.name, t, from_start=True):
                    return  # the request never reaches anything that streams
                typ = STREAM_IDS.get(int(m.param1))
                if typ is None:
                    v.conn.mav.command_ack_send(cmd, self.mu.mavlink.MAV_RESULT_UNSUPPORTED)
                    return
                us = float(m.param2)  # -1: off, 0: the default rate, else the interval [us]
                hz = 0.0 if us < 0 else DEFAULT_STREAMS[self.dialect].get(typ, 0.0) if us == 0 else 1e6 / us
                self._set_stream(v, typ, hz, t)
                self._ack(v, cmd, True)
            elif cmd == MAV_CMD_TERMINATE:
                v.armed, v.mode = False, MODE_MANUAL
                self._ack(v, cmd, True)
            else:
                self._ack(v, cmd, False)
        elif typ == "SET_ATTITUDE_TARGET":
            v.setpoints += 1
            v.setpoint_times.append(t)
            v.last_setpoint = t
            v.att = quat_ned_to_enu(m.q)
            v.thrust_frac = float(m.thrust)
            v.level_hold = False
            if v.mode not in (MODE_LAND, MODE_TAKEOFF):  # autonomous modes keep their own target
                v.target = None
                v.accel_only = False  # an attitude target switches offboard to attitude control
        elif typ == "SET_POSITION_TARGET_LOCAL_NED":
            v.setpoints += 1
            v.setpoint_times.append(t)
            v.last_setpoint = t
            # ArduCopter's GUIDED_NOGPS takes attitude targets only (mode_guided_nogps.cpp),
            # and in GUIDED a landed copter ignores them until a take-off command
            # (mode_guided.cpp: is_disarmed_or_landed() -> make_safe_ground_handling())
            if v.mode == MODE_OFFBOARD and (v.nogps or self._guided_landed(v)):
                v.ignored += 1
            elif v.mode not in (MODE_LAND, MODE_TAKEOFF):
                mask = int(m.type_mask)
                v.accel = np.array(ned_to_enu((m.afx, m.afy, m.afz))) if not mask & 64 else np.zeros(3)
                v.vel = np.array(ned_to_enu((m.vx, m.vy, m.vz))) if not mask & 8 else np.zeros(3)
                v.target = np.array(ned_to_enu((m.x, m.y, m.z))) if not mask & 1 else None
                v.accel_only = bool(mask & 1)
        elif typ == "VISION_POSITION_ESTIMATE":
            v.vision += 1
            v.last_vision = t
        elif typ == "HEARTBEAT":
            v.last_gcs = t  # the ground station's (ArduPilot's GCS failsafe watches these)
        elif typ == "PARAM_REQUEST_READ":
            name = m.param_id.decode(errors="replace") if isinstance(m.param_id, bytes) else str(m.param_id)
            name = name.rstrip("\x00")
            if name in v.params:  # an unknown name gets no answer (as on both firmwares)
                names = sorted(v.params)
                with contextlib.suppress(OSError):
                    v.conn.mav.param_value_send(
                        name.encode(),
                        v.params[name],
                        self.mu.mavlink.MAV_PARAM_TYPE_REAL32,
                        len(names),
                        names.index(name),
                    )
        elif typ == "REQUEST_DATA_STREAM" and self.dialect == "ardupilot":
            # ArduPilot's SRn_* stream groups (GCS_Mavlink.cpp); PX4 does not implement it
            if self._fault_active("no-streams", v.name, t, from_start=True):
                return
            hz = float(m.req_message_rate) if m.start_stop else 0.0
            for typ, group in APM_GROUP_OF.items():
                if int(m.req_stream_id) in (0, group):
                    self._set_stream(v, typ, hz, t)

    def _say(self, v: SitlVehicle, what: str) -> None:
        console.print(f"{v.name}: {what}")

    def _here(self, v: SitlVehicle) -> np.ndarray:
        """The vehicle's true position [m; ENU] (3,), a copy: a hold or land target."""
        return self.x[v.index, X.P : X.P + 3].copy()

    def _start_land(self, v: SitlVehicle, t: float, why: str = "land command") -> None:
        """Enter the firmware's LAND: straight down at its land speed (PX4 MPC_LAND_SPEED,
        ArduCopter LAND_SPEED) over where it is, or, with no position estimate (vision gone),
        a blind descent: level, no horizontal hold (PX4's Descend, ArduCopter's LAND without
        position), drifting with the speed it had."""
        if v.mode != MODE_LAND:
            v.blind = self._no_position(v, t)
            x, y = self.x[v.index, X.P], self.x[v.index, X.P + 1]
            self._say(
                v, f"{why} at ({x:.2f}, {y:.2f}) m" + (" (blind: no position estimate)" if v.blind else "")
            )
            v.mode = MODE_LAND
            v.target = self._here(v)
            v.events.append(("land", time.monotonic()))

    def _guided_landed(self, v: SitlVehicle) -> bool:
        """ArduCopter in GUIDED (not GUIDED_NOGPS), on the floor, without a take-off command
        since arming: position and acceleration targets are ignored (``mode_guided.cpp``:
        ``is_disarmed_or_landed()`` -> ``make_safe_ground_handling()``)."""
        return (
            self.dialect == "ardupilot"
            and not v.nogps
            and not v.took_off
            and bool(self.x[v.index, X.GROUND] > 0.5)
        )

    def _land_speed(self, v: SitlVehicle) -> float:
        """The firmware's LAND descent speed [m/s]: PX4 MPC_LAND_SPEED, ArduCopter LAND_SPEED."""
        if self.dialect == "px4":
            return float(v.params["MPC_LAND_SPEED"])
        return float(v.params.get("LAND_SPEED", 50.0)) / 100.0

    def _climb_force(self, i: int, climb_m_s: float, q: tuple) -> float:
        """Total thrust [N] that flies vertical speed ``climb_m_s`` [m/s, up] at attitude
        ``q`` (w, x, y, z): ArduCopter's vertical-speed loop (AC_PosControl, PSC_VELZ_P) as
        its climb-rate thrust, a blind descent and a level hold use it."""
        cp = self.st.cp
        mass, g = cp[i, CP.MASS], cp[i, CP.G]
        kz = self.vehicles[i].params.get("PSC_VELZ_P", 5.0)
        tilt_cos = max(0.5, 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]))
        f = mass * (g + kz * (climb_m_s - self.x[i, X.V + 2])) / tilt_cos
        return float(min(max(f, 0.0), self.fmax_total[i]))

    def _attitude_thrust(self, v: SitlVehicle) -> float:
        """Total thrust [N] of the last attitude target's ``thrust`` field. PX4, and ArduCopter
        with GUID_OPTIONS bit 3: a throttle fraction, the airframe hovering at
        :attr:`hover_true`. ArduCopter without it: a climb rate, 0.5 = hold, up to
        WPNAV_SPEED_UP above and WPNAV_SPEED_DN below (GCS_MAVLink_Copter.cpp,
        handle_message_set_attitude_target)."""
        i = v.index
        cp = self.st.cp
        if self.dialect == "ardupilot" and not int(v.params.get("GUID_OPTIONS", 0)) & tuning.THRUST_AS_THRUST:
            thr = min(1.0, max(0.0, v.thrust_frac))
            up, down = v.params["WPNAV_SPEED_UP"] / 100.0, v.params["WPNAV_SPEED_DN"] / 100.0
            climb = (thr - 0.5) * 2.0 * up if thr >= 0.5 else (thr - 0.5) * 2.0 * down
            if self.x[i, X.GROUND] > 0.5 and climb <= 0.0:
                return 0.1 * cp[i, CP.MASS] * cp[i, CP.G]  # landed, not climbing: ground idle
            return self._climb_force(i, climb, v.att)
        thr = min(1.0, max(0.0, v.thrust_frac))
        return float(min(thr / self.hover_true[i] * cp[i, CP.MASS] * cp[i, CP.G], self.fmax_total[i]))

    def _failsafes(self, v: SitlVehicle, t: float) -> None:
        """Each firmware's own reaction to a lost station, as configured by its parameters.

        PX4: setpoints lost in OFFBOARD for COM_OF_LOSS_T (the scenario's
        ``autopilot.failsafe_s``) -> COM_OBL_RC_ACT: 4 Land, 3 Return (climb to
        RTL_RETURN_ALT), else hold where it is (``commander_params.yaml``).
        ArduCopter: attitude and acceleration targets time out after GUID_TIMEOUT (default
        3 s): level and hold height, or stop (``mode_guided.cpp``); no station HEARTBEAT for
        FS_GCS_TIMEOUT (default 5 s) in flight -> FS_GCS_ENABLE: 1/2/3/6 RTL (climb to RTL_ALT
        first), 4/5/7 Land, 0 nothing (``events.cpp``, ``Parameters.cpp``); on the floor
        armed and idle for DISARM_DELAY (10 s) it disarms itself (``motors.cpp``,
        auto_disarm_check)."""
        i = v.index
        airborne = self.x[i, X.GROUND] < 0.5
        if self.dialect == "px4":
            streamed = v.last_setpoint >= v.mode_since - 1.0  # setpoints came in this mode
            lost = t - v.last_setpoint > self.sc.autopilot.failsafe_s
            if v.armed and v.mode == MODE_OFFBOARD and streamed and lost:
                act = int(v.params.get("COM_OBL_RC_ACT", 0))
                if act == 4 or self._no_position(v, t):  # no position to hold: down
                    self._start_land(v, t, "failsafe land (setpoints lost)")
                elif act == 3:
                    self._start_rtl(
                        v, t, v.params.get("RTL_RETURN_ALT", 60.0), "failsafe RTL (setpoints lost)"
                    )
                else:
                    v.mode, v.target = MODE_TAKEOFF, self._here(v)  # AUTO.LOITER: hold here
                    v.climb_to = float(v.target[2])
                    self._say(v, "failsafe hold (setpoints lost)")
            return
        guid_timeout = v.params.get("GUID_TIMEOUT", 3.0)
        stale = v.last_setpoint > -math.inf and t - v.last_setpoint > guid_timeout
        if v.armed and v.mode == MODE_OFFBOARD and stale:
            if v.accel_only:  # GUID_TIMEOUT: stop
                v.target, v.accel_only = self._here(v), False
                v.vel, v.accel = np.zeros(3), np.zeros(3)
            elif v.target is None and v.att != (1.0, 0.0, 0.0, 0.0):  # level, hold height
                v.att, v.level_hold = (1.0, 0.0, 0.0, 0.0), True
        gcs_timeout = v.params.get("FS_GCS_TIMEOUT", 5.0)
        if (
            v.armed
            and airborne
            and not v.gcs_failsafe
            and t - v.last_gcs > gcs_timeout
            and v.last_gcs > -math.inf
        ):
            v.gcs_failsafe = True
            act = int(v.params.get("FS_GCS_ENABLE", 0))
            if act in (1, 2, 3, 6):
                self._start_rtl(v, t, v.params.get("RTL_ALT", 1500.0) / 100.0, "GCS failsafe: RTL")
            elif act in (4, 5, 7):
                self._start_land(v, t, "failsafe land (GCS lost)")
            else:
                self._say(v, "GCS lost (FS_GCS_ENABLE = 0: no failsafe)")
        if not v.armed or airborne or v.mode in (MODE_TAKEOFF, MODE_RTL):
            v.ground_since = t
        elif t - v.ground_since > v.params.get("DISARM_DELAY", 10.0) > 0:
            v.armed, v.mode = False, MODE_MANUAL
            self._say(v, "auto-disarmed (DISARM_DELAY on the floor)")

    def _start_rtl(self, v: SitlVehicle, t: float, alt_m: float, why: str) -> None:
        """Return to launch: climb to ``alt_m`` [m] over where it is first (both firmwares),
        then fly over its pad and land there."""
        self._say(v, f"{why}, climbing to {alt_m:g} m")
        v.mode, v.target = MODE_RTL, self._here(v)
        v.climb_to, v.climb_v = max(alt_m, float(self.x[v.index, X.P + 2])), 0.0

    # ---- onboard behaviour ------------------------------------------------------------
    def _onboard(self, v: SitlVehicle, t: float, dt: float) -> None:
        i = v.index
        cp = self.st.cp
        mass, g, tilt = cp[i, CP.MASS], cp[i, CP.G], cp[i, CP.TILT]
        self._failsafes(v, t)
        if not v.armed:
            push_setpoint(self.lring, self.lcount, i, t, (1.0, 0.0, 0.0, 0.0), 0.0, False)
            return
        idle = 0.1 * mass * g
        position_type = v.target is not None or v.accel_only  # (attitude targets may take off)
        if v.mode == MODE_OFFBOARD and position_type and self._guided_landed(v):
            push_setpoint(self.lring, self.lcount, i, t, (1.0, 0.0, 0.0, 0.0), idle, True)
            return
        if v.mode == MODE_OFFBOARD and v.accel_only:  # acceleration target: onboard mapping only
            a = v.accel
            qw, qx, qy, qz, thrust, *_ = acceleration_to_attitude(
                a[0], a[1], a[2], 0.0, mass, g, tilt, -5.0, 5.0
            )
            push_setpoint(self.lring, self.lcount, i, t, (qw, qx, qy, qz), thrust, True)
            return
        if v.mode == MODE_LAND:
            speed = self._land_speed(v)
            if self.x[i, X.GROUND] > 0.5 and v.target is not None and v.target[2] < 0.0:
                v.armed, v.mode = False, MODE_MANUAL  # landed: disarm
                self._say(v, f"landed, disarmed at ({self.x[i, X.P]:.2f}, {self.x[i, X.P + 1]:.2f}) m")
                push_setpoint(self.lring, self.lcount, i, t, (1.0, 0.0, 0.0, 0.0), 0.0, False)
                return
            v.blind = v.blind or self._no_position(v, t)
            if v.blind:  # no position: level, down at the land speed, no horizontal hold
                if v.target is not None:
                    v.target[2] = max(-0.3, v.target[2] - speed * dt)
                level = (1.0, 0.0, 0.0, 0.0)
                push_setpoint(self.lring, self.lcount, i, t, level, self._climb_force(i, -speed, level), True)
                return
        target = v.target  # always set in LAND, TAKEOFF and RTL (on entry)
        if target is not None and v.mode in (MODE_LAND, MODE_TAKEOFF, MODE_OFFBOARD, MODE_RTL):
            fv = v.vel if v.mode == MODE_OFFBOARD else _ZERO3
            fa = v.accel if v.mode == MODE_OFFBOARD else _ZERO3
            if v.mode in (MODE_TAKEOFF, MODE_RTL) and target[2] < v.climb_to:
                # a jerk-free climb: up to the climb speed, braking so as to stop at the height
                # (ArduCopter WPNAV_SPEED_UP / WPNAV_ACCEL_Z; PX4 1 m/s, 1 m/s^2)
                apm = self.dialect == "ardupilot"
                vmax = v.params["WPNAV_SPEED_UP"] / 100.0 if apm else 1.0
                amax = v.params["WPNAV_ACCEL_Z"] / 100.0 if apm else 1.0
                brake = math.sqrt(2.0 * amax * max(0.0, v.climb_to - target[2]))
                v_new = min(vmax, brake, v.climb_v + amax * dt)
                # the climb profile's own velocity and acceleration, fed forward
                fv, fa = np.array((0.0, 0.0, v_new)), np.array((0.0, 0.0, (v_new - v.climb_v) / dt))
                v.climb_v = v_new
                target[2] = min(v.climb_to, target[2] + v.climb_v * dt)
                if target[2] >= v.climb_to and v.mode == MODE_TAKEOFF and apm:
                    v.mode = MODE_OFFBOARD  # GUIDED's take-off is done: hold there, take targets
                    v.vel, v.accel, v.accel_only = np.zeros(3), np.zeros(3), False
                    self._say(v, f"take-off complete at {self.x[i, X.P + 2]:.2f} m")
            elif v.mode == MODE_RTL:  # at the return height: over the pad, then land
                pad = self.st.pads[i]
                target[0], target[1] = pad[0], pad[1]
                if math.hypot(self.x[i, X.P] - pad[0], self.x[i, X.P + 1] - pad[1]) < 0.2:
                    v.mode = MODE_LAND
                    self._say(v, "RTL over its pad: landing")
            tgt = target.copy()
            if v.mode == MODE_LAND:
                target[2] = max(-0.3, target[2] - self._land_speed(v) * dt)
                tgt = target
            p = self.x[i, X.P : X.P + 3]
            vel = self.x[i, X.V : X.V + 3]
            ax, ay, az, _, _ = position_control(
                self.mem,
                i,
                0,
                cp,
                dt,
                p[0],
                p[1],
                p[2],
                vel[0],
                vel[1],
                vel[2],
                tgt[0],
                tgt[1],
                tgt[2],
                fv[0],
                fv[1],
                fv[2],
                fa[0],
                fa[1],
                fa[2],
                False,
                self.x[i, X.GROUND] < 0.5,
            )
            qw, qx, qy, qz, thrust, *_ = acceleration_to_attitude(ax, ay, az, 0.0, mass, g, tilt, -5.0, 5.0)
            push_setpoint(self.lring, self.lcount, i, t, (qw, qx, qy, qz), thrust, True)
        elif v.mode == MODE_OFFBOARD:
            if v.level_hold:  # ArduCopter's GUID_TIMEOUT: level, hold height
                force = self._climb_force(i, 0.0, v.att)
            else:
                force = self._attitude_thrust(v)
            push_setpoint(self.lring, self.lcount, i, t, v.att, force, True)
        else:  # armed, not in offboard: idle on the floor
            push_setpoint(self.lring, self.lcount, i, t, (1.0, 0.0, 0.0, 0.0), idle, True)

    def _telemetry(self, v: SitlVehicle, t: float) -> None:
        """Send every stream of ``v`` that is due at lab time ``t`` [s] (HEARTBEAT at 1 Hz,
        the others at the rates of :data:`DEFAULT_STREAMS` or as the station asked)."""
        if self._fault_active("link-stop", v.name, t):
            if not v.link_stopped:
                v.link_stopped = True
                self._say(v, "link silent (fault)")
            return
        for typ, due in list(v.next_send.items()):
            if t < due:
                continue
            hz = 1.0 if typ == "HEARTBEAT" else v.rates.get(typ, 0.0)
            if hz <= 0.0:
                del v.next_send[typ]
                continue
            nxt = due + 1.0 / hz
            v.next_send[typ] = nxt if nxt > t else t + 1.0 / hz  # behind: skip, no burst
            with contextlib.suppress(OSError):  # no ground station yet
                self._send_stream(v, typ, t)

    def _send_stream(self, v: SitlVehicle, typ: str, t: float) -> None:
        i = v.index
        mav = v.conn.mav
        ms = int(t * 1000) & 0xFFFFFFFF
        if typ == "LOCAL_POSITION_NED":
            x, y, z = enu_to_ned(self.x[i, X.P : X.P + 3])
            if self._fault_active("estimate-jump", v.name, t):
                z -= 1.0  # its estimator believes it is 1 m higher (NED z is down)
            vx, vy, vz = enu_to_ned(self.x[i, X.V : X.V + 3])
            mav.local_position_ned_send(ms, x, y, z, vx, vy, vz)
        elif typ in ("ATTITUDE_QUATERNION", "ATTITUDE"):
            q = quat_enu_to_ned(self.x[i, X.Q : X.Q + 4])
            w = self.x[i, X.W : X.W + 3]
            if typ == "ATTITUDE_QUATERNION":
                mav.attitude_quaternion_send(ms, *q, w[0], -w[1], -w[2])
            else:
                mav.attitude_send(ms, *quat_to_euler_frd(q), w[0], -w[1], -w[2])
        elif typ == "SYS_STATUS":
            mav.sys_status_send(0, 0, 0, 500, 16000, -1, 90, 0, 0, 0, 0, 0, 0)
        elif typ == "HEARTBEAT":
            mu = self.mu.mavlink
            base = (mu.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0) | mu.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if self.dialect == "px4":
                custom = {
                    MODE_OFFBOARD: PX4_OFFBOARD << 16,
                    MODE_TAKEOFF: PX4_AUTO_TAKEOFF,
                    MODE_LAND: PX4_AUTO_LAND,
                    MODE_RTL: PX4_AUTO_RTL,
                }.get(v.mode, 0)
                ap = mu.MAV_AUTOPILOT_PX4
            else:
                custom = {
                    MODE_OFFBOARD: APM_GUIDED_NOGPS if v.nogps else APM_GUIDED,
                    MODE_TAKEOFF: APM_GUIDED,
                    MODE_LAND: APM_LAND,
                    MODE_RTL: APM_RTL,
                }.get(v.mode, 0)
                ap = mu.MAV_AUTOPILOT_ARDUPILOTMEGA
            mav.heartbeat_send(
                mu.MAV_TYPE_QUADROTOR,
                ap,
                base,
                custom,
                mu.MAV_STATE_ACTIVE if v.armed else mu.MAV_STATE_STANDBY,
            )

    def _set_stream(self, v: SitlVehicle, typ: str, hz: float, t: float) -> None:
        """Stream ``typ`` at ``hz`` (0: off) from lab time ``t``."""
        v.rates[typ] = hz
        if hz > 0.0:
            v.next_send.setdefault(typ, t)

    def _apply_faults(self, t: float) -> None:
        if self.t_first_arm is None:
            return
        for k, f in enumerate(self.faults):
            since = t - self.t_first_arm - f.seconds
            if since < 0.0 or f.vehicle not in self.st.names:
                continue
            i = self.st.names.index(f.vehicle)
            first = k not in self._fired
            self._fired.add(k)
            if f.kind == "push" and first:
                self.st.vp[i, VP.FD] = 6.0  # [N], world +x
                console.print(f"{f.vehicle}: pushed (fault)")
            elif f.kind == "collide" and k not in self._ended and len(self.vehicles) > 1:
                # pushed toward the nearest vehicle (harder than the tilt limit can resist)
                # until the two are 0.35 m apart: a near miss, which the station must catch
                d = self.x[:, X.P : X.P + 2] - self.x[i, X.P : X.P + 2]
                dist = np.hypot(d[:, 0], d[:, 1])
                dist[i] = np.inf
                j = int(np.argmin(dist))
                if first:
                    console.print(f"{f.vehicle}: pushed toward {self.st.names[j]} (fault)")
                if dist[j] > 0.35 and since < 5.0:
                    self.st.vp[i, VP.FD : VP.FD + 2] = 7.0 * self.st.cp[i, CP.MASS] * d[j] / dist[j]
                else:
                    self.st.vp[i, VP.FD : VP.FD + 2] = 0.0
                    self._ended.add(k)
            elif f.kind == "stuck":
                weight = self.st.cp[i, CP.MASS] * self.st.cp[i, CP.G]
                self.st.vp[i, VP.FD + 2] = -3.0 * weight if self.x[i, X.P + 2] > 0.05 else 0.0
            elif f.kind == "garbage" and since < 3.0:
                if first:
                    console.print(f"{f.vehicle}: sending malformed MAVLink (fault)")
                self._send_garbage(self.vehicles[i])

    def _send_garbage(self, v: SitlVehicle) -> None:
        """One malformed datagram to the ground station, cycling through: random bytes, a
        HEARTBEAT with a wrong checksum, a truncated frame, an unknown message id, a MAVLink 1
        frame whose length lies, and a valid HEARTBEAT from a foreign system id."""
        self._garbage_n += 1
        kind = self._garbage_n % 6
        mu = self.mu.mavlink
        hb = v.conn.mav.heartbeat_encode(mu.MAV_TYPE_QUADROTOR, mu.MAV_AUTOPILOT_PX4, 0, 0, 0)
        frame = bytearray(hb.pack(v.conn.mav))
        if kind == 0:
            data = self.rng.integers(0, 256, int(self.rng.integers(1, 280)), dtype=np.uint8).tobytes()
        elif kind == 1:
            frame[-1] ^= 0xFF
            data = bytes(frame)
        elif kind == 2:
            data = bytes(frame[:5])
        elif kind == 3:
            payload = self.rng.integers(0, 256, 20, dtype=np.uint8).tobytes()
            data = bytes([0xFD, 20, 0, 0, 7, v.index + 1, 1, 0xFE, 0xFF, 0xFF]) + payload + b"\x12\x34"
        elif kind == 4:
            data = bytes([0xFE, 200, 3, v.index + 1, 1, 0]) + b"\x00" * 9
        else:
            foreign = mu.MAVLink(None, srcSystem=200, srcComponent=1)
            data = hb.pack(foreign)
        with contextlib.suppress(OSError):
            v.conn.write(data)

    def _mocap(self, t: float) -> None:
        m = self.sc.mocap
        n = len(self.vehicles)
        noise = self.rng.standard_normal((n, 6))
        poses = []
        t_rel = (t - self.t_first_arm) if self.t_first_arm is not None else -math.inf
        for i, v in enumerate(self.vehicles):
            if self.occluded[i] > 0:
                self.occluded[i] -= 1
            elif self.rng.random() < m.dropout_rate_per_s / self.sc.rates.mocap_hz:
                self.occluded[i] = max(1, int(math.ceil(self.rng.exponential(m.dropout_mean_s) * 200)))
            stopped = any(
                f.kind == "mocap-stop" and f.vehicle == v.name and t_rel >= f.seconds for f in self.faults
            )
            p = self.x[i, X.P : X.P + 3] + noise[i, :3] * m.noise_m
            q = self.x[i, X.Q : X.Q + 4]
            for f in self.faults:
                if f.vehicle == v.name and t_rel >= f.seconds:
                    if f.kind == "mocap-nan":
                        p, q = np.full(3, math.nan), np.full(4, math.nan)
                    elif f.kind == "mocap-jump":
                        p = p + np.array([2.0, 0.0, 0.0])
            poses.append((tuple(p), tuple(q), self.occluded[i] == 0 and not stopped))
        self.mocap_queue.append((t + m.latency_s, poses))
        self._release_frames(t)

    def _release_frames(self, t: float) -> None:
        """Send every captured frame whose latency has passed (checked every loop pass, so
        frames leave one period apart, as a real system's do, not in bursts). A frame due
        more than 1.5 periods ago while a newer capture is queued (this process was not
        scheduled, and skipped the captures in between) is dropped: sent now, a moment
        before the fresh one, it would put 0.1 s of motion between two frames 5 ms apart,
        which no mocap system does (it would have sent every frame, or none)."""
        late = 1.5 / (self.sc.mocap.rate_hz or self.sc.rates.mocap_hz)
        while self.mocap_queue and self.mocap_queue[0][0] <= t:
            ts, ps = self.mocap_queue.popleft()
            if t - ts > late and self.mocap_queue:
                self.stale_frames += 1
                continue
            self.natnet.send_frame(ps, ts)

    # ---- loop -------------------------------------------------------------------------
    def add_radios(self, spec: RadioSpec, base_port: int) -> None:
        """Put a radio relay (byte rate, latency, loss) in front of every vehicle; the printed
        endpoints become the relays' ports, which carry ``?baud=`` so that ``fly`` checks its
        byte budget against them."""
        from ..interfaces.link.radio import RadioRelay

        self.radio = spec
        self.relays = [
            RadioRelay(spec, base_port + k if base_port else 0, v.port, self.host, seed=k)
            for k, v in enumerate(self.vehicles)
        ]

    def endpoints(self) -> list[str]:
        """Each vehicle as ``NAME=LINK`` for ``fly --vehicle``."""
        if self.serial:
            return [f"{v.name}=serial:{v.conn.device}:57600" for v in self.vehicles]
        if self.px4_ports:  # the station listens where PX4 sends
            return [f"{v.name}=udpin:{self.host}:{v.remote}" for v in self.vehicles]
        if getattr(self, "relays", None):
            return [
                f"{v.name}=udp:{self.host}:{r.outer.getsockname()[1]}?baud={self.radio.baud}"
                for v, r in zip(self.vehicles, self.relays, strict=True)
            ]
        return [f"{v.name}=udp:{self.host}:{v.port}" for v in self.vehicles]

    def stop(self, *_args: object) -> None:
        self._stop = True

    def run(self, duration_s: float | None = None) -> None:
        """Run in real time until stopped (SIGINT/SIGTERM) or ``duration_s`` elapses."""
        if threading.current_thread() is threading.main_thread():
            raise_priority()  # a process of its own (``formflight sitl``): its loop first
        gc.collect()
        gc.freeze()  # start-up objects (numba, pymavlink) out of the collector's way: no long pauses
        t0 = time.monotonic()
        next_ctrl = next_mocap = 0.0
        f_mocap = self.sc.mocap.rate_hz or self.sc.rates.mocap_hz
        fds = [v.conn.master if self.serial else v.conn.port.fileno() for v in self.vehicles]
        last = 0.0
        while not self._stop:
            t = time.monotonic() - t0
            if duration_s is not None and t > duration_s:
                break
            if t - last > self.max_gap_s and self.t_first_arm is not None:
                self.max_gap_s = t - last  # the longest the loop was away (not scheduled, or busy)
            last = t
            self._advance(t)
            self._touchdowns()
            for v in self.vehicles:
                while True:
                    try:
                        msg = v.conn.recv_match(blocking=False)
                    except Exception:  # malformed or unsigned (when signing is required): ignored
                        v.bad_data += 1
                        continue
                    if msg is None:
                        break
                    if not self.serial and msg.get_type() != "BAD_DATA":
                        v.peer = v.conn.sender  # a sender of valid MAVLink: the station
                    self._handle(v, msg, time.monotonic() - t0)
                if v.peer is not None and v.conn.clients != {v.peer}:
                    # pymavlink's UDP server sends to every address it has heard a datagram
                    # from, garbage included; the vehicle answers the last sender of valid
                    # MAVLink only
                    v.conn.clients = {v.peer}
            if t >= next_ctrl:
                for v in self.vehicles:
                    self._onboard(v, t, 0.01)
                next_ctrl += 0.01
            if t >= next_mocap:
                self._apply_faults(t)
                self._mocap(t)
                next_mocap += 1.0 / f_mocap
                if next_mocap < t:  # fell behind: skip frames rather than send a burst
                    next_mocap = t + 1.0 / f_mocap
            self._release_frames(t)
            for v in self.vehicles:
                self._telemetry(v, t)
            release = self.mocap_queue[0][0] if self.mocap_queue else math.inf
            next_tel = min(min(v.next_send.values(), default=math.inf) for v in self.vehicles)
            nxt = min(next_ctrl, next_mocap, next_tel, release) + t0
            # sleep until the next scheduled event or a message, whichever comes first (a
            # fixed short sleep would wake the loop thousands of times a second for nothing)
            wait = max(0.0, min(0.01, nxt - time.monotonic()))
            if wait > 0.0:
                with contextlib.suppress(OSError, ValueError):
                    select.select(fds, [], [], wait)

    def close(self) -> None:
        self.natnet.close()
        for r in getattr(self, "relays", []):
            r.close()
        for v in self.vehicles:
            with contextlib.suppress(OSError):
                v.conn.close()


def cmd_sitl(args: argparse.Namespace) -> int:
    """``formflight sitl``: serve a simulated lab until Ctrl-C."""
    from ..scenario import load_scenario, with_overrides

    sc = load_scenario(args.scenario)
    if args.vehicles is not None:
        if args.vehicles < 1:
            raise UserError(f"--vehicles = {args.vehicles}: must be >= 1")
        d = sc.followers[0].distance_m if sc.followers else sc.d_lc
        fol = [
            {"name": f"follower{k}", "angle_deg": 360.0 * k / args.vehicles, "distance_m": d}
            for k in range(1, args.vehicles)
        ]
        sc = with_overrides(sc, {"followers": fol}, source="command line")
    if args.host not in ("127.0.0.1", "localhost", "::1") and not args.allow_remote:
        raise UserError(
            f"--host = {args.host!r}: the lab binds to loopback; pass --allow-remote to bind elsewhere"
        )
    params = (
        {**failsafe.LAB_VALUES[args.autopilot], **tuning.LAB_VALUES[args.autopilot]}
        if args.guide_params
        else {}
    )
    for item in args.param or []:
        name, sep, value = item.partition("=")
        try:
            params[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise UserError(f"--param = {item!r}: expected NAME=NUMBER, e.g. FS_GCS_ENABLE=5")
    lab = SitlLab(
        sc,
        params=params,
        base_port=args.mavlink_base_port,
        mocap_port=args.mocap_port,
        dialect=args.autopilot,
        host="127.0.0.1" if args.host == "localhost" else args.host,
        faults=[parse_fault(f, sc.names) for f in args.fault or []],
        seed=args.seed,
        signing_key=load_signing_key(args.signing_key) if args.signing_key else None,
        serial=args.serial,
        hover_throttle=args.hover_throttle,
        estimator=args.estimator,
        px4_ports=args.px4_ports,
    )
    if args.radio and args.serial:
        raise UserError("--radio and --serial: the radio relay is a UDP relay; choose one")
    if args.radio and args.px4_ports:
        raise UserError("--radio and --px4-ports: the radio relay fronts a listening vehicle; choose one")
    if args.radio:
        from ..interfaces.link.radio import parse_radio

        lab.add_radios(
            parse_radio(args.radio), args.mavlink_base_port + 1000 if args.mavlink_base_port else 0
        )
    signal.signal(signal.SIGINT, lab.stop)
    signal.signal(signal.SIGTERM, lab.stop)
    console.print(f"formflight sitl: {len(lab.vehicles)} vehicles ({args.autopilot}), scenario {sc.name}")
    for e in lab.endpoints():
        console.print(f"  --vehicle {e}")
    console.print(f"  --mocap optitrack://{lab.host}:{lab.natnet.command_port}?interface={lab.host}")
    console.print("ready (Ctrl-C to stop)")
    sys.stdout.flush()
    try:
        lab.run(args.duration)
    finally:
        lab.close()
    for v in lab.vehicles:
        console.print(
            f"{v.name}: received {v.setpoints} setpoints, {v.vision} vision estimates, {v.bad_data} malformed"
            + (f", {v.dropped} lost to the silent link" if v.dropped else "")
            + (f", {v.refused} disarms refused" if v.refused else "")
            + (f", {v.ignored} targets ignored" if v.ignored else "")
        )
    console.print(
        f"sitl stopped (longest loop pass in flight: {1000 * lab.max_gap_s:.0f} ms; "
        f"{lab.stale_frames} stale mocap frames dropped)"
    )
    return 0
