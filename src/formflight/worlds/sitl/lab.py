"""The simulated lab's real-time loop: N emulated vehicles (their physics and onboard
attitude loop from the simulator, :func:`formflight.worlds.loop.advance_vehicles`, locked to
the wall clock), each running its firmware (:mod:`.firmware`) on its MAVLink endpoint
(:mod:`.endpoints`), the faults (:mod:`.faults`) and the mocap server (:mod:`.mocap_server`).
"""

from __future__ import annotations

import contextlib
import gc
import math
import select
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ...errors import UserError
from ...ground.control import CP, acceleration_to_attitude
from ...interfaces.link import tuning
from ...interfaces.link.mavlink import mavutil
from ...realtime import raise_priority
from ...vehicle.airframe import VP
from ...vehicle.autopilot import OP
from ...vehicle.dynamics import X
from ..loop import advance_vehicles, push_setpoint
from ..packing import setup
from ..state import new_state, world_params
from .ardupilot import ArduPilot
from .endpoints import pty_link_class, udp_server_class
from .faults import Fault, FaultInjector
from .firmware import ONBOARD_HZ, Firmware
from .mocap_server import MocapServer
from .px4 import Px4
from .vehicle import SitlVehicle

if TYPE_CHECKING:
    from ...interfaces.link.radio import RadioSpec
    from ...scenario import Scenario

FIRMWARES: dict[str, type[Firmware]] = {"px4": Px4, "ardupilot": ArduPilot}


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
            :data:`formflight.interfaces.link.tuning.DEFAULTS` and the emulator's own,
            ``Px4.onboard_defaults``, ``ArduPilot.onboard_defaults``).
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
        self.mu = mavutil()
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
        self.fmax_total = 4.0 * self.st.vp[:, VP.FMAX]
        weight = self.st.cp[:, CP.MASS] * self.st.cp[:, CP.G]
        if hover_throttle is not None and not 0.1 <= hover_throttle <= 0.9:
            raise UserError(f"--hover-throttle = {hover_throttle}: allowed 0.1 to 0.9")
        #: the throttle (fraction 0..1) each airframe hovers at: force = throttle x weight / it
        self.hover_true = np.full(n, hover_throttle) if hover_throttle else weight / self.fmax_total
        if estimator not in ("vision", "onboard"):
            raise UserError(f"--estimator = {estimator!r}: allowed vision, onboard")
        self.estimator = estimator
        if px4_ports and (dialect != "px4" or not base_port or serial):
            raise UserError(
                "--px4-ports: PX4's UDP layout needs --autopilot px4, a --mavlink-base-port and no --serial"
            )
        self.px4_ports = px4_ports
        self.serial = serial
        self.rng = np.random.default_rng(seed)  # mocap noise and the faults' garbage: one seed
        self.faults = FaultInjector(faults or [], self.rng)
        self.firmware = FIRMWARES[dialect](self)
        self.vehicles: list[SitlVehicle] = []
        for i, name in enumerate(self.st.names):
            v = SitlVehicle(name, i, *self._endpoint(i, base_port, signing_key))
            if px4_ports:  # PX4 sends to 14540 + N before any ground station has spoken
                v.peer = (host, base_port + i)
                v.remote = base_port + i
            v.rates = {} if self.faults.quiet(name) else dict(self.firmware.default_streams)
            v.next_send = dict.fromkeys(["HEARTBEAT", *v.rates], 0.0)
            v.params = self.firmware.parameters(float(self.hover_true[i]), params or {})
            # the onboard attitude loop flies the firmware's angle gain (one gain for roll and
            # pitch in this model: the lower of the two)
            self.st.op[i, OP.KATT_RP] = min(tuning.attitude_gain(dialect, v.params))
            v.loop = self.firmware.position_loop(v, float(self.hover_true[i]), float(self.fmax_total[i]))
            self.vehicles.append(v)
        self.mocap = MocapServer(sc, self.st.names, host, mocap_port, self.rng)
        self.natnet = self.mocap.natnet
        self._warm_up()
        self._stop = False
        self.max_gap_s = 0.0  # longest pass of the real-time loop after the first arm [s]
        #: a live view fed the true states at the mocap rate (``studies.live.LiveFeed``:
        #: ``offer_truth(t, x, armed)``, never blocking), or None
        self.feed: Any = None

    def _endpoint(self, i: int, base_port: int, signing_key: bytes | None) -> tuple[int, object]:
        """Vehicle ``i``'s MAVLink endpoint: (the port bound, the connection)."""
        port = base_port + i if base_port else 0  # 0: a free port chosen by the system
        if self.px4_ports:
            port = base_port + 40 + i  # PX4 listens on 14580 + N
        try:
            if self.serial:
                conn = pty_link_class()(i + 1)
            else:
                conn = udp_server_class()(f"{self.host}:{port}", source_system=i + 1, source_component=1)
        except OSError as exc:
            where = "a pseudo-terminal" if self.serial else f"{self.host}:{port}"
            raise UserError(f"--mavlink-base-port: cannot open {where} ({exc})") from None
        if not self.serial:
            port = conn.port.getsockname()[1]  # the port actually bound
        if signing_key is not None:  # require signed commands: unsigned ones are rejected
            conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=lambda *_: False)
        return port, conn

    @property
    def t_first_arm(self) -> float | None:
        """Lab time of the first accepted arm command [s] (the faults' clock starts there)."""
        return self.faults.t_first_arm

    @property
    def stale_frames(self) -> int:
        """Mocap frames dropped as stale after a stall of this process."""
        return self.mocap.stale_frames

    def _touchdowns(self) -> None:
        """Report each touchdown with the vertical speed the vehicle had just before it
        [m/s] (its true state, sampled every loop pass)."""
        for v in self.vehicles:
            i = v.index
            on = bool(self.x[i, X.GROUND] > 0.5)
            if on and not v.on_ground and self.t_first_arm is not None:
                v.touchdowns.append(v.last_vz)
                self.firmware.say(v, f"touched down at {abs(v.last_vz):.2f} m/s")
            v.on_ground = on
            v.last_vz = float(self.x[i, X.V + 2])

    def _warm_up(self) -> None:
        """Run every compiled function the loop uses once, on scratch data, before the lab
        is ready: a first call compiles (or loads from the cache), and a stall of a few
        tenths of a second in the middle of a flight would stop the mocap stream."""
        loop = self.vehicles[0].loop
        assert loop is not None
        cp = self.st.cp
        acceleration_to_attitude(
            0.0, 0.0, 0.0, 0.0, cp[0, CP.MASS], cp[0, CP.G], loop.tilt_rad, loop.az_min, loop.az_max
        )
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

    def add_radios(self, spec: RadioSpec, base_port: int) -> None:
        """Put a radio relay (byte rate, latency, loss) in front of every vehicle; the printed
        endpoints become the relays' ports, which carry ``?baud=`` so that ``fly`` checks its
        byte budget against them."""
        from ...interfaces.link.radio import RadioRelay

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

    def _receive(self, t0: float) -> None:
        """Every message waiting on every endpoint, to its vehicle's firmware."""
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
                self.firmware.handle(v, msg, time.monotonic() - t0)
            if v.peer is not None and v.conn.clients != {v.peer}:
                # pymavlink's UDP server sends to every address it has heard a datagram
                # from, garbage included; the vehicle answers the last sender of valid
                # MAVLink only
                v.conn.clients = {v.peer}

    def run(self, duration_s: float | None = None) -> None:
        """Run in real time until stopped (SIGINT/SIGTERM) or ``duration_s`` elapses."""
        if threading.current_thread() is threading.main_thread():
            raise_priority()  # a process of its own (``formflight sitl``): its loop first
        gc.collect()
        gc.freeze()  # start-up objects (numba, pymavlink) out of the collector's way: no long pauses
        t0 = time.monotonic()
        next_ctrl = next_mocap = 0.0
        dt_ctrl = 1.0 / ONBOARD_HZ
        f_mocap = self.mocap.rate_hz
        fds = [v.conn.master if self.serial else v.conn.port.fileno() for v in self.vehicles]
        last = 0.0
        fw = self.firmware
        while not self._stop:
            t = time.monotonic() - t0
            if duration_s is not None and t > duration_s:
                break
            if t - last > self.max_gap_s and self.t_first_arm is not None:
                self.max_gap_s = t - last  # the longest the loop was away (not scheduled, or busy)
            last = t
            self._advance(t)
            self._touchdowns()
            self._receive(t0)
            if t >= next_ctrl:
                for v in self.vehicles:
                    fw.onboard(v, t, dt_ctrl)
                next_ctrl += dt_ctrl
            if t >= next_mocap:
                self.faults.apply(t, self.st.names, self.x, self.st.vp, self.st.cp, self.vehicles, self.mu)
                self.mocap.capture(self.x, t, self.faults)
                if self.feed is not None:  # a live view of the truth (sitl --live)
                    self.feed.offer_truth(t, self.x, [v.armed for v in self.vehicles])
                next_mocap += 1.0 / f_mocap
                if next_mocap < t:  # fell behind: skip frames rather than send a burst
                    next_mocap = t + 1.0 / f_mocap
            self.mocap.release(t)
            for v in self.vehicles:
                fw.telemetry(v, t)
            next_tel = min(min(v.next_send.values(), default=math.inf) for v in self.vehicles)
            nxt = min(next_ctrl, next_mocap, next_tel, self.mocap.next_release()) + t0
            # sleep until the next scheduled event or a message, whichever comes first (a
            # fixed short sleep would wake the loop thousands of times a second for nothing)
            wait = max(0.0, min(0.01, nxt - time.monotonic()))
            if wait > 0.0:
                with contextlib.suppress(OSError, ValueError):
                    select.select(fds, [], [], wait)

    def close(self) -> None:
        self.mocap.close()
        for r in getattr(self, "relays", []):
            r.close()
        for v in self.vehicles:
            with contextlib.suppress(OSError):
                v.conn.close()
