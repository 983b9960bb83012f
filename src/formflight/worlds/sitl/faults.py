"""The faults the simulated lab injects (``formflight sitl --fault KIND:VEHICLE:SECONDS``):
what goes wrong, on which vehicle, when. The injector decides when each is active and does
what it does to the vehicles (forces, malformed MAVLink); the firmware and the mocap server
ask it whether a fault that concerns them is on."""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ...errors import UserError
from ...ground.control import CP
from ...ui import console
from ...vehicle.airframe import VP
from ...vehicle.dynamics import X

if TYPE_CHECKING:
    from .vehicle import SitlVehicle

FAULTS = {
    "mocap-stop": "that body disappears from the mocap stream",
    "mocap-nan": "that body's pose is streamed as NaN (tracked, but garbage)",
    "mocap-jump": "that body's streamed position jumps 2 m along +x and stays there",
    "push": "a 6 N push along +x, more than the 25 deg tilt limit can hold: it drifts out",
    "collide": "a push toward the nearest other vehicle until the two are 0.35 m apart",
    "garbage": "the vehicle's endpoint sends 3 s of malformed MAVLink to the ground station",
    "link-stop": "the vehicle's link goes silent both ways (a radio out of range): no telemetry, "
    "no commands; its own setpoint-loss failsafe lands it",
    "disarm-refused": "its land detector never agrees it has landed (ArduCopter after an attitude "
    "landing: 11-16 s measured): EXTENDED_SYS_STATE never says ON_GROUND, its LAND does not disarm "
    "it, and every (non-forced) disarm is refused as in the air (PX4: TEMPORARILY_REJECTED + "
    "'Disarming denied: not landed'; ArduPilot: FAILED); it stays armed",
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


@dataclass
class FaultInjector:
    """The lab's faults and their clock: each counts its seconds from the first arm command
    (``t_first_arm``, lab time [s]), or from the lab's start where a fault says so."""

    faults: list[Fault]
    rng: np.random.Generator
    t_first_arm: float | None = None
    _fired: set[int] = field(default_factory=set)  # faults already started (by index)
    _ended: set[int] = field(default_factory=set)  # faults that are over (by index)
    _garbage_n: int = 0

    def active(self, kind: str, name: str, t: float, from_start: bool = False) -> bool:
        """Whether a fault of ``kind`` on vehicle ``name`` has begun by lab time ``t`` [s]."""
        t0 = 0.0 if from_start else self.t_first_arm
        if t0 is None:
            return False
        return any(f.kind == kind and f.vehicle == name and t - t0 >= f.seconds for f in self.faults)

    def quiet(self, name: str) -> bool:
        """Whether vehicle ``name`` streams nothing but HEARTBEAT (``no-streams``)."""
        return any(f.kind == "no-streams" and f.vehicle == name for f in self.faults)

    def mocap_pose(
        self, name: str, t: float, p: np.ndarray, q: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """The pose the mocap streams for ``name`` at lab time ``t`` [s] once its faults
        apply: (position [m], quaternion, tracked)."""
        t_rel = (t - self.t_first_arm) if self.t_first_arm is not None else -math.inf
        tracked = True
        for f in self.faults:
            if f.vehicle == name and t_rel >= f.seconds:
                if f.kind == "mocap-stop":
                    tracked = False
                elif f.kind == "mocap-nan":
                    p, q = np.full(3, math.nan), np.full(4, math.nan)
                elif f.kind == "mocap-jump":
                    p = p + np.array([2.0, 0.0, 0.0])
        return p, q, tracked

    def apply(
        self,
        t: float,
        names: list[str],
        x: np.ndarray,
        vp: np.ndarray,
        cp: np.ndarray,
        vehicles: list[SitlVehicle],
        mu: Any,
    ) -> None:
        """Do what the active faults do at lab time ``t`` [s]: forces on the vehicles (their
        constant disturbance ``vp[:, VP.FD]`` [N; world]) and malformed MAVLink."""
        if self.t_first_arm is None:
            return
        for k, f in enumerate(self.faults):
            since = t - self.t_first_arm - f.seconds
            if since < 0.0 or f.vehicle not in names:
                continue
            i = names.index(f.vehicle)
            first = k not in self._fired
            self._fired.add(k)
            if f.kind == "push" and first:
                vp[i, VP.FD] = 6.0  # [N], world +x
                console.print(f"{f.vehicle}: pushed (fault)")
            elif f.kind == "collide" and k not in self._ended and len(vehicles) > 1:
                # pushed toward the nearest vehicle (harder than the tilt limit can resist)
                # until the two are 0.35 m apart: a near miss, which the station must catch
                d = x[:, X.P : X.P + 2] - x[i, X.P : X.P + 2]
                dist = np.hypot(d[:, 0], d[:, 1])
                dist[i] = np.inf
                j = int(np.argmin(dist))
                if first:
                    console.print(f"{f.vehicle}: pushed toward {names[j]} (fault)")
                if dist[j] > 0.35 and since < 5.0:
                    vp[i, VP.FD : VP.FD + 2] = 7.0 * cp[i, CP.MASS] * d[j] / dist[j]
                else:
                    vp[i, VP.FD : VP.FD + 2] = 0.0
                    self._ended.add(k)
            elif f.kind == "stuck":
                weight = cp[i, CP.MASS] * cp[i, CP.G]
                vp[i, VP.FD + 2] = -3.0 * weight if x[i, X.P + 2] > 0.05 else 0.0
            elif f.kind == "garbage" and since < 3.0:
                if first:
                    console.print(f"{f.vehicle}: sending malformed MAVLink (fault)")
                self.send_garbage(vehicles[i], mu)

    def send_garbage(self, v: SitlVehicle, mu: Any) -> None:
        """One malformed datagram to the ground station, cycling through: random bytes, a
        HEARTBEAT with a wrong checksum, a truncated frame, an unknown message id, a MAVLink 1
        frame whose length lies, and a valid HEARTBEAT from a foreign system id."""
        self._garbage_n += 1
        kind = self._garbage_n % 6
        ml = mu.mavlink
        hb = v.conn.mav.heartbeat_encode(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_PX4, 0, 0, 0)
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
            foreign = ml.MAVLink(None, srcSystem=200, srcComponent=1)
            data = hb.pack(foreign)
        with contextlib.suppress(OSError):
            v.conn.write(data)
