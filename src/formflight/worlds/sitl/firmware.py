"""The emulated autopilot firmware's MAVLink: what a PX4 or ArduCopter vehicle does with
the messages it receives and what it streams (:class:`Firmware`). What it does on board
(parameters, modes, failsafes, the onboard position controller) is in :mod:`.onboard`, what
differs per dialect in :mod:`.px4` and :mod:`.ardupilot`, each citing the firmware source it
follows.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

import numpy as np

from ...interfaces.link.frames import (
    enu_to_ned,
    ned_to_enu,
    quat_enu_to_ned,
    quat_ned_to_enu,
    quat_to_euler_frd,
)
from ...interfaces.link.mavlink import (
    FORCE_DISARM,
    MAV_CMD_ARM,
    MAV_CMD_LAND,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_CMD_SET_MODE,
    MAV_CMD_TAKEOFF,
    MAV_CMD_TERMINATE,
)
from ...vehicle.dynamics import X
from .onboard import ONBOARD_HZ, Lab, OnboardFirmware
from .vehicle import MODE_LAND, MODE_MANUAL, MODE_OFFBOARD, MODE_TAKEOFF, SitlVehicle

#: message ids of the streams the lab can send (MAV_CMD_SET_MESSAGE_INTERVAL's param1)
STREAM_IDS = {
    32: "LOCAL_POSITION_NED",
    31: "ATTITUDE_QUATERNION",
    30: "ATTITUDE",
    1: "SYS_STATUS",
    245: "EXTENDED_SYS_STATE",
}
MAV_CMD_REQUEST_MESSAGE, MSG_AUTOPILOT_VERSION = 512, 148
TAKEOFF_DEFAULT_M = 1.0  # when MAV_CMD_NAV_TAKEOFF gives no height (PX4's MIS_TAKEOFF_ALT is 2.5 m)

__all__ = ["ONBOARD_HZ", "STREAM_IDS", "Firmware", "Lab"]


class Firmware(OnboardFirmware):
    """An emulated firmware: its on-board behaviour (:class:`OnboardFirmware`) and its
    MAVLink, the messages it handles (:meth:`handle`) and the telemetry it streams
    (:meth:`telemetry`); a subclass per dialect supplies the rest
    (:class:`formflight.worlds.sitl.px4.Px4`, :class:`formflight.worlds.sitl.ardupilot.ArduPilot`)."""

    # ---- MAVLink in ------------------------------------------------------------------
    def handle(self, v: SitlVehicle, m: Any, t: float) -> None:
        """One received message ``m`` at lab time ``t`` [s]."""
        lab = self.lab
        faults = lab.faults
        typ = m.get_type()
        if typ == "BAD_DATA":
            v.bad_data += 1
            return
        if faults.active("link-stop", v.name, t):
            v.dropped += 1  # the radio is out: nothing reaches the autopilot
            return
        if typ == "COMMAND_LONG":
            self.command(v, m, t)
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
            if v.mode == MODE_OFFBOARD and self.ignores_targets(v):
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
                value, typ = self.param_value(v, name)
                with contextlib.suppress(OSError):
                    v.conn.mav.param_value_send(name.encode(), value, typ, len(names), names.index(name))
        else:
            self.other_message(v, m, typ, t)

    def command(self, v: SitlVehicle, m: Any, t: float) -> None:
        """A COMMAND_LONG."""
        lab = self.lab
        faults = lab.faults
        cmd = int(m.command)
        if cmd == MAV_CMD_ARM:
            if m.param1 > 0.5:
                ok = self.on_floor(v) or v.armed
                if not v.armed and faults.active("arm-refused", v.name, t, from_start=True):
                    self.refuse_arming(v, cmd, arm=True)
                    return
                why = "" if v.armed else self.arm_check(v, t)
                if why:
                    self.refuse_arming(v, cmd, arm=True, why=why)
                    return
                if ok and not v.armed:
                    self.say(v, "armed")
                    v.took_off, v.gcs_failsafe, v.blind = False, False, False
                    v.ground_since = t
                v.armed = v.armed or ok
                if ok and faults.t_first_arm is None:
                    faults.t_first_arm = t
            else:
                forced = int(m.param2) == FORCE_DISARM
                ok = self.landed(v, t) or forced  # its land detector must agree
                if not forced and (not ok or faults.active("disarm-refused", v.name, t)):
                    self.refuse_arming(v, cmd, arm=False)  # its land detector disagrees
                    return
                if ok and v.armed:
                    self.say(v, "disarmed" if not forced else "force-disarmed")
                if ok:
                    v.armed, v.mode = False, MODE_MANUAL
            self.ack(v, cmd, ok)
        elif cmd == MAV_CMD_SET_MODE:
            res = self.set_mode(v, int(m.param2), t, int(m.param3))
            if res is not None:
                self.ack(v, cmd, res)
        elif cmd == MAV_CMD_LAND:
            self.start_land(v, t)
            self.ack(v, cmd, True)
        elif cmd == MAV_CMD_TAKEOFF:
            h = float(m.param7) if math.isfinite(m.param7) and m.param7 > 0 else TAKEOFF_DEFAULT_M
            ok = v.armed and self.takeoff_allowed(v, h)
            if ok:
                v.climb_to, v.climb_v = h, 0.0
                v.target = self.here(v)
                v.mode = MODE_TAKEOFF
                v.took_off = True
                self.say(v, f"take-off to {h:.2f} m")
            self.ack(v, cmd, ok)
        elif cmd == MAV_CMD_SET_MESSAGE_INTERVAL:
            if faults.active("no-streams", v.name, t, from_start=True):
                return  # the request never reaches anything that streams
            typ = STREAM_IDS.get(int(m.param1))
            if typ is None:
                v.conn.mav.command_ack_send(cmd, self.mu.mavlink.MAV_RESULT_UNSUPPORTED)
                return
            us = float(m.param2)  # -1: off, 0: the default rate, else the interval [us]
            hz = 0.0 if us < 0 else self.default_streams.get(typ, 0.0) if us == 0 else 1e6 / us
            self.set_stream(v, typ, hz, t)
            self.ack(v, cmd, True)
        elif cmd == MAV_CMD_REQUEST_MESSAGE and int(m.param1) == MSG_AUTOPILOT_VERSION:
            self.ack(v, cmd, True)
            with contextlib.suppress(OSError):
                v.conn.mav.autopilot_version_send(
                    self.capabilities, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0
                )
        elif cmd == MAV_CMD_TERMINATE:
            v.armed, v.mode = False, MODE_MANUAL
            self.ack(v, cmd, True)
        else:
            self.ack(v, cmd, False)

    # ---- telemetry out ----------------------------------------------------------------
    def telemetry(self, v: SitlVehicle, t: float) -> None:
        """Send every stream of ``v`` that is due at lab time ``t`` [s] (HEARTBEAT at 1 Hz,
        the others at the firmware's default rates or as the station asked)."""
        lab = self.lab
        if lab.faults.active("link-stop", v.name, t):
            if not v.link_stopped:
                v.link_stopped = True
                self.say(v, "link silent (fault)")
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
                self.send_stream(v, typ, t)

    def send_stream(self, v: SitlVehicle, typ: str, t: float) -> None:
        """One message of stream ``typ`` at lab time ``t`` [s], from the vehicle's true state
        (its estimator is taken as perfect, the faults aside)."""
        lab = self.lab
        i = v.index
        mav = v.conn.mav
        ms = int(t * 1000) & 0xFFFFFFFF
        if typ == "LOCAL_POSITION_NED":
            x, y, z = enu_to_ned(lab.x[i, X.P : X.P + 3])
            if lab.faults.active("estimate-jump", v.name, t):
                z -= 1.0  # its estimator believes it is 1 m higher (NED z is down)
            vx, vy, vz = enu_to_ned(lab.x[i, X.V : X.V + 3])
            mav.local_position_ned_send(ms, x, y, z, vx, vy, vz)
        elif typ in ("ATTITUDE_QUATERNION", "ATTITUDE"):
            q = quat_enu_to_ned(lab.x[i, X.Q : X.Q + 4])
            w = lab.x[i, X.W : X.W + 3]
            if typ == "ATTITUDE_QUATERNION":
                mav.attitude_quaternion_send(ms, *q, w[0], -w[1], -w[2])
            else:
                mav.attitude_send(ms, *quat_to_euler_frd(q), w[0], -w[1], -w[2])
        elif typ == "SYS_STATUS":
            present, health = self.prearm_bits(v, t)
            mav.sys_status_send(present, present, health, 500, 16000, -1, 90, 0, 0, 0, 0, 0, 0)
        elif typ == "EXTENDED_SYS_STATE":
            ml = self.mu.mavlink
            if self.landed(v, t):
                state = ml.MAV_LANDED_STATE_ON_GROUND
            else:
                state = ml.MAV_LANDED_STATE_LANDING if v.mode == MODE_LAND else ml.MAV_LANDED_STATE_IN_AIR
            mav.extended_sys_state_send(0, state)
        elif typ == "HEARTBEAT":
            ml = self.mu.mavlink
            base = (ml.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0) | ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            custom, ap = self.heartbeat_mode(v)
            mav.heartbeat_send(
                ml.MAV_TYPE_QUADROTOR,
                ap,
                base,
                custom,
                ml.MAV_STATE_ACTIVE if v.armed else ml.MAV_STATE_STANDBY,
            )
