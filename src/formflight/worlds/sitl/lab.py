"""The simulated lab's loop: N emulated vehicles (their physics and onboard attitude loop
from the simulator, :func:`formflight.worlds.loop.advance_vehicles`), each running its
firmware (:mod:`.firmware`) on its MAVLink endpoint (:mod:`.endpoints`), the faults
(:mod:`.faults`) and the mocap server (:mod:`.mocap_server`).

The loop is one step function (``SitlLab._step``: a pass at a given lab time, returning when
the next event is due) driven two ways: locked to the wall clock (``run``), or in lockstep
with one ground station (``run_lockstep``, :mod:`.lockstep`), where lab time moves only when
the station asks and each pass falls exactly on its scheduled event.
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

from ...clock import REQ_ADVANCE, REQ_STOP
from ...errors import UserError
from ...ground.control import CP, acceleration_to_attitude
from ...interfaces.link import tuning
from ...interfaces.link.mavlink import mavutil
from ...realtime import raise_priority
from ...ui import console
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
from .lockstep import LockstepServer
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
        lockstep: run in lockstep with one station (``fly --clock lockstep://HOST:PORT``,
            the address :attr:`clock_url` names) instead of on the wall clock: lab time
            moves only when the station asks (:meth:`run_lockstep`). UDP endpoints only
            (no ``serial``, no radio relays: neither delivers synchronously).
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
        lockstep: bool = False,
    ) -> None:
        if lockstep and serial:
            raise UserError("--lockstep and --serial: lockstep needs the UDP endpoints; choose one")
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
        self.t_lab = 0.0  # lab time of the last loop pass [s]
        self._dt_ctrl = 1.0 / ONBOARD_HZ
        self._next_ctrl = self._next_mocap = 0.0  # when the onboard loop and the mocap are due [s]
        self._k_ctrl = self._k_mocap = 0  # their passes so far (the next is due at k / rate)
        #: the lockstep socket (``lockstep=True``), or None: the wall clock
        self.lockstep = LockstepServer(host) if lockstep else None
        self.ended = ""  # why a lockstep session ended ("" while it runs)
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

        if self.lockstep is not None:
            raise UserError("--radio and --lockstep: the radio relay runs on the wall clock; choose one")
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

    @property
    def clock_url(self) -> str | None:
        """``lockstep://HOST:PORT`` for ``fly --clock`` (None: a real-time lab)."""
        return self.lockstep.url if self.lockstep is not None else None

    def stop(self, *_args: object) -> None:
        """Stop the loop at its next pass (a signal handler: SIGINT, SIGTERM)."""
        self._stop = True

    def _receive(self, t: float) -> None:
        """Every message waiting on every endpoint, to its vehicle's firmware, at lab time
        ``t`` [s] (the loop pass's)."""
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
                self.firmware.handle(v, msg, t)
            if v.peer is not None and v.conn.clients != {v.peer}:
                # pymavlink's UDP server sends to every address it has heard a datagram
                # from, garbage included; the vehicle answers the last sender of valid
                # MAVLink only
                v.conn.clients = {v.peer}

    def _step(self, t: float) -> float:
        """One pass of the lab's loop at lab time ``t`` [s], the same in real time and in
        lockstep: physics and the onboard attitude loop to ``t``, touchdowns, the messages
        waiting, the onboard position loop when due (:data:`ONBOARD_HZ`), a mocap capture
        when due (the mocap rate; faults first), the frames whose latency has passed, the
        telemetry due. Returns the lab time [s] of the next scheduled event (overdue
        telemetry of a silent link, which every pass checks anyway, aside)."""
        fw = self.firmware
        self._advance(t)
        self.t_lab = max(self.t_lab, t)
        self._touchdowns()
        self._receive(t)
        if t >= self._next_ctrl:
            for v in self.vehicles:
                fw.onboard(v, t, self._dt_ctrl)
            self._k_ctrl += 1
            self._next_ctrl = self._k_ctrl / ONBOARD_HZ  # on a grid: no drift from summing
        if t >= self._next_mocap:
            self.faults.apply(t, self.st.names, self.x, self.st.vp, self.st.cp, self.vehicles, self.mu)
            self.mocap.capture(self.x, t, self.faults)
            if self.feed is not None:  # a live view of the truth (sitl --live)
                self.feed.offer_truth(t, self.x, [v.armed for v in self.vehicles])
            rate = self.mocap.rate_hz
            self._k_mocap += 1
            if self._k_mocap / rate < t:  # fell behind (real time): skip frames rather than send a burst
                self._k_mocap = math.floor(t * rate) + 1
            self._next_mocap = self._k_mocap / rate
        self.mocap.release(t)
        for v in self.vehicles:
            fw.telemetry(v, t)
        due = [d for v in self.vehicles for d in v.next_send.values() if d > t]
        return min(self._next_ctrl, self._next_mocap, min(due, default=math.inf), self.mocap.next_release())

    def _start_loop(self) -> None:
        """Before the first pass: the schedule at lab time 0, the collector out of the way."""
        if threading.current_thread() is threading.main_thread():
            raise_priority()  # a process of its own (``formflight sitl``): its loop first
        gc.collect()
        gc.freeze()  # start-up objects (numba, pymavlink) out of the collector's way: no long pauses
        self._next_ctrl = self._next_mocap = 0.0
        self._k_ctrl = self._k_mocap = 0

    def run(self, duration_s: float | None = None) -> None:
        """Run until stopped (SIGINT/SIGTERM, :meth:`stop`) or ``duration_s`` [s of lab time]
        elapses: on the wall clock, or in lockstep (:meth:`run_lockstep`) when the lab was
        made with ``lockstep=True``."""
        if self.lockstep is not None:
            self.run_lockstep(duration_s)
            return
        self._start_loop()
        t0 = time.monotonic()
        last = 0.0
        fds = [v.conn.master if self.serial else v.conn.port.fileno() for v in self.vehicles]
        while not self._stop:
            t = time.monotonic() - t0
            if duration_s is not None and t > duration_s:
                break
            if t - last > self.max_gap_s and self.t_first_arm is not None:
                self.max_gap_s = t - last  # the longest the loop was away (not scheduled, or busy)
            last = t
            nxt = self._step(t) + t0
            # sleep until the next scheduled event or a message, whichever comes first (a
            # fixed short sleep would wake the loop thousands of times a second for nothing)
            wait = max(0.0, min(0.01, nxt - time.monotonic()))
            if wait > 0.0:
                with contextlib.suppress(OSError, ValueError):
                    select.select(fds, [], [], wait)

    def advance_to(self, t_target: float) -> None:
        """Lockstep: step the lab from its time now to lab time ``t_target`` [s] through every
        scheduled event on the way, exactly as the real-time loop would have passed them. The
        messages already waiting are handled first, at the lab's time now (what the station
        sent before it asked). Nothing happens between the events (no message can arrive
        that was not waiting, the vision relay's aside), so this is the real-time loop with
        a perfect scheduler."""
        t = self.t_lab
        nxt = self._step(t)
        while nxt <= t_target:
            t = nxt
            nxt = self._step(t)
        if t_target > t:
            self._step(t_target)

    def run_lockstep(self, duration_s: float | None = None, idle_timeout_s: float | None = None) -> None:
        """Serve lockstep requests (:mod:`.lockstep`) until stopped (SIGINT/SIGTERM, a stop
        request), ``duration_s`` [s of lab time] is reached, or, with ``idle_timeout_s`` [s of
        wall time], no request has come for that long (default: it waits for a station as
        long as it takes: one may compile its controller first, or fly again later); each advance is answered
        once the lab is there and has sent everything due."""
        server = self.lockstep
        if server is None:
            raise RuntimeError("run_lockstep: this lab was made without lockstep=True")
        self._start_loop()
        last_request = time.monotonic()
        while not self._stop:
            req = server.next_request(0.2)
            if req is None:
                if idle_timeout_s is not None and time.monotonic() - last_request > idle_timeout_s:
                    console.print(f"no lockstep request for {idle_timeout_s:g} s: the station is gone")
                    self.ended = "idle"
                    break
                continue
            last_request = time.monotonic()
            if req.op == REQ_ADVANCE:
                end = req.t if duration_s is None else min(req.t, duration_s)
                self.advance_to(end)
            else:
                self._step(self.t_lab)  # the last messages, handled and answered
            over = req.op == REQ_STOP or (duration_s is not None and self.t_lab >= duration_s)
            server.reply(req, self.t_lab, self.mocap.frames_sent, over)
            if over:
                self.ended = "stop request" if req.op == REQ_STOP else "duration"
                break

    def close(self) -> None:
        """Close the mocap server, the radio relays, the lockstep socket and the endpoints."""
        self.mocap.close()
        if self.lockstep is not None:
            self.lockstep.close()
        for r in getattr(self, "relays", []):
            r.close()
        for v in self.vehicles:
            with contextlib.suppress(OSError):
                v.conn.close()
