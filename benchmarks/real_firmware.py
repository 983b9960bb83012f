"""Real firmware in the loop: ``formflight fly`` against PX4 (SIH) and ArduCopter SITL binaries
that you built yourself, through a matrix of cases, with the vehicles' true states as mocap.

Usage:
    python benchmarks/real_firmware.py --px4 .../build/px4_sitl_default/bin/px4 \\
        --arducopter .../build/sitl/bin/arducopter [--runs 3] [--only px4|ardupilot] \\
        [--cases attitude,kill,...] [--scenario paper] [--duration 20] [--record-traces DIR]

It never builds anything: it runs the binaries it is given. For each case it starts one
firmware instance per scenario vehicle on loopback (PX4: ``-i N`` in a fresh working directory
of its own, the SIH quadrotor, airframe 10040, parameters as ``PX4_PARAM_*`` variables, home
on the vehicle's pad; ArduCopter: ``-I N --model quad`` with its stock copter defaults and a
defaults file of the case's parameters, home on the pad), reads each instance's true state
(PX4 SIH: HIL_STATE_QUATERNION on its SIH display link; ArduCopter: SIM_STATE on its second
serial port), serves it over NatNet at 200 Hz (positions quantised to 1e-7 degrees are
smoothed with the true velocity first) and runs ``formflight fly`` with the case's options.
Cases: the failsafe parameters the station must refuse, one flight per command mode, a station
killed mid-formation (SIGKILL), and ``--mocap mavlink`` on PX4's own estimator.

Reported per case: exit code, "flight completed" printed, the highest true height of any
vehicle, take-off overshoot, formation RMS (mocap), the fastest true touchdown, whether the
station disarmed every vehicle, and after a kill the farthest any vehicle landed from where it
was when the station died. Writes benchmarks/results/real_firmware.json (every run), and with
``--record-traces`` the small firmware traces the emulator's tests compare against.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json

from formflight.interfaces.link.frames import quat_ned_to_enu
from formflight.interfaces.link.mavlink import mavutil
from formflight.interfaces.mocap.natnet import NatNetServer
from formflight.log import read_log
from formflight.scenario import load_scenario
from formflight.studies.metrics import compute_metrics
from formflight.worlds.packing import setup

R_EARTH = 6378137.0
LAT0, LON0 = 0.0, 0.0  # the arena centre: near latitude 0 a float32 degree keeps centimetres
MOCAP_HZ = 200.0
SMOOTH = 0.05  # per truth sample: how far the smoothed position moves to the quantised one
FLY_TIMEOUT_S = 240.0
#: the lab guide's estimator settings per firmware (the station does not read these)
PX4_ESTIMATOR = {"EKF2_EV_CTRL": 11, "EKF2_HGT_REF": 3, "EKF2_GPS_CTRL": 0, "EKF2_BARO_CTRL": 0}
APM_ESTIMATOR = {
    "VISO_TYPE": 1,
    "EK3_SRC1_POSXY": 6,
    "EK3_SRC1_POSZ": 6,
    "EK3_SRC1_YAW": 6,
    "EK3_SRC1_VELXY": 0,
    "EK3_SRC1_VELZ": 0,
}


def guide_params(dialect: str) -> dict[str, float]:
    """What docs/lab-guide.md tells a lab to set (failsafes, thrust semantics): the same
    table ``formflight sitl --guide-params`` sets."""
    from formflight.interfaces.link import failsafe, tuning

    return {**failsafe.LAB_VALUES[dialect], **tuning.LAB_VALUES[dialect]}


@dataclass
class Case:
    """One line of the matrix."""

    name: str
    dialect: str
    params: dict[str, float]
    fly_args: tuple[str, ...] = ()
    expect: str = "flight"  # "flight", "refused" (with the parameter names in ``names``) or "kill"
    names: tuple[str, ...] = ()
    mocap: str = "natnet"  # or "mavlink": the autopilots' own estimates


def cases(dialect: str) -> list[Case]:
    """The matrix for one firmware (see the module docstring)."""
    g = guide_params(dialect)
    if dialect == "px4":
        est = PX4_ESTIMATOR
        return [
            Case("defaults", dialect, dict(est), expect="refused", names=("NAV_RCL_ACT", "COM_OBL_RC_ACT")),
            Case(
                "COM_OBL_RC_ACT=3",
                dialect,
                {**est, **g, "COM_OBL_RC_ACT": 3},
                expect="refused",
                names=("COM_OBL_RC_ACT",),
            ),
            *[
                Case(c, dialect, {**est, **g}, ("--command", c))
                for c in ("attitude", "acceleration", "position")
            ],
            Case("kill", dialect, {**est, **g}, expect="kill"),
            Case("mocap mavlink", dialect, dict(g), expect="either", mocap="mavlink"),
        ]
    est = APM_ESTIMATOR
    return [
        Case(
            "FS_GCS_ENABLE=0",
            dialect,
            {**est, **g, "FS_GCS_ENABLE": 0},
            expect="refused",
            names=("FS_GCS_ENABLE",),
        ),
        Case(
            "FS_GCS_ENABLE=1",
            dialect,
            {**est, **g, "FS_GCS_ENABLE": 1},
            expect="refused",
            names=("FS_GCS_ENABLE",),
        ),
        Case(
            "GUID_OPTIONS=0",
            dialect,
            {**est, **g, "GUID_OPTIONS": 0},
            expect="refused",
            names=("GUID_OPTIONS",),
        ),
        *[Case(c, dialect, {**est, **g}, ("--command", c)) for c in ("attitude", "acceleration", "position")],
        Case("kill", dialect, {**est, **g}, expect="kill"),
    ]


# ---- truth ------------------------------------------------------------------------------
@dataclass
class Truth:
    """One vehicle's true state as its firmware's simulator reports it, smoothed, in the
    mocap frame (x east, y north, z up [m]); ``log`` keeps (host time, x, y, z, vz up)."""

    p: np.ndarray | None = None
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    q: tuple = (1.0, 0.0, 0.0, 0.0)
    t: float = 0.0
    armed: bool = False
    custom_mode: int = 0
    landed_state: int = 0
    log: list = field(default_factory=list)
    texts: list = field(default_factory=list)
    changes: list = field(default_factory=list)  # (host time, "armed"|"mode"|"landed_state", value)

    def change(self, t: float, kind: str, value: object, old: object) -> None:
        if value != old:
            self.changes.append((t, kind, value))

    def update(self, t: float, p: np.ndarray, v: np.ndarray, q: tuple) -> None:
        if self.p is None:
            self.p = p.copy()
        else:
            self.p = self.p + v * (t - self.t)  # predicted with the true velocity
            self.p += SMOOTH * (p - self.p)  # then pulled toward the quantised position
        self.v, self.q, self.t = v, q, t
        self.log.append((t, *self.p.tolist(), float(v[2])))

    def now(self, t: float) -> np.ndarray:
        assert self.p is not None
        return self.p + self.v * min(t - self.t, 0.05)


def enu(lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """(x east, y north) [m] of a latitude/longitude near the arena centre."""
    y = math.radians(lat_deg - LAT0) * R_EARTH
    x = math.radians(lon_deg - LON0) * R_EARTH * math.cos(math.radians(LAT0))
    return x, y


def latlon(x: float, y: float) -> tuple[float, float]:
    """The inverse of :func:`enu`: a pad (x, y) [m] as (latitude, longitude) [deg]."""
    lat = LAT0 + math.degrees(y / R_EARTH)
    return lat, LON0 + math.degrees(x / (R_EARTH * math.cos(math.radians(LAT0))))


def read_truth(conn: object, truth: Truth, stop: threading.Event, ground_alt: float) -> None:
    """Thread: read one instance's truth link until ``stop``."""
    while not stop.is_set():
        m = conn.recv_match(blocking=True, timeout=0.2)  # type: ignore[attr-defined]
        if m is None:
            continue
        t, typ = time.monotonic(), m.get_type()
        if typ == "HIL_STATE_QUATERNION":  # PX4 SIH: lat/lon 1e-7 deg, alt mm, v cm/s (NED)
            x, y = enu(m.lat * 1e-7, m.lon * 1e-7)
            p = np.array((x, y, m.alt / 1000.0 - ground_alt))
            v = np.array((m.vy, m.vx, -m.vz)) / 100.0
            truth.update(t, p, v, tuple(quat_ned_to_enu(tuple(m.attitude_quaternion))))
        elif typ == "SIM_STATE":  # ArduPilot: lat/lon 1e-7 deg (int), alt m, v m/s (NED)
            lat = m.lat_int * 1e-7 if getattr(m, "lat_int", 0) else m.lat
            lon = m.lon_int * 1e-7 if getattr(m, "lon_int", 0) else m.lon
            x, y = enu(lat, lon)
            p = np.array((x, y, m.alt - ground_alt))
            truth.update(
                t, p, np.array((m.ve, m.vn, -m.vd)), tuple(quat_ned_to_enu((m.q1, m.q2, m.q3, m.q4)))
            )
        elif typ == "HEARTBEAT" and m.autopilot != 8:
            armed, mode = bool(m.base_mode & 128), int(m.custom_mode)
            truth.change(t, "armed", armed, truth.armed)
            truth.change(t, "mode", mode, truth.custom_mode)
            truth.armed, truth.custom_mode = armed, mode
        elif typ == "EXTENDED_SYS_STATE":
            truth.change(t, "landed_state", int(m.landed_state), truth.landed_state)
            truth.landed_state = int(m.landed_state)
        elif typ == "STATUSTEXT":
            truth.texts.append((t, int(m.severity), str(m.text)))


def serve_mocap(server: NatNetServer, truths: list[Truth], stop: threading.Event) -> None:
    """Thread: every body's smoothed true pose over NatNet at :data:`MOCAP_HZ`."""
    t0 = time.monotonic()
    k = 0
    while not stop.is_set():
        k += 1
        time.sleep(max(0.0, t0 + k / MOCAP_HZ - time.monotonic()))
        now = time.monotonic()
        if all(tr.p is not None for tr in truths):
            server.send_frame([(tr.now(now).tolist(), tr.q, True) for tr in truths], now - t0)


# ---- the firmware instances -------------------------------------------------------------
@dataclass
class Instance:
    """One running firmware instance: its process, the station's link, its truth link."""

    proc: subprocess.Popen
    link: str  # what ``fly --vehicle NAME=LINK`` takes
    truth_conn: object
    workdir: Path


def start_px4(binary: Path, n: int, pad: tuple[float, float], params: dict, root: Path) -> Instance:
    """PX4 SITL instance ``n`` with the SIH quadrotor (airframe 10040) on its pad; the case's
    parameters as PX4_PARAM_* variables (``init.d-posix/rcS``). Ports (``px4-rc.mavlink``):
    offboard link 14580+n (the station's), SIH display link 19450+n -> 19410+n (the truth)."""
    work = root / f"px4_{n}"
    work.mkdir(parents=True, exist_ok=True)
    lat, lon = latlon(*pad)
    env = {**os.environ, "PX4_SYS_AUTOSTART": "10040", "PX4_SIMULATOR": "sihsim"}
    env |= {
        f"PX4_PARAM_{k}": f"{v:g}" for k, v in {**params, "SIH_LOC_LAT0": lat, "SIH_LOC_LON0": lon}.items()
    }
    etc = binary.resolve().parent.parent / "etc"
    log = (work / "px4.log").open("w")
    proc = subprocess.Popen(
        [str(binary), "-i", str(n), "-d", str(etc)],
        cwd=work,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    conn = mavutil().mavlink_connection(f"udpin:127.0.0.1:{19410 + n}", source_system=250)
    return Instance(proc, f"udpout:127.0.0.1:{14580 + n}", conn, work)


def start_ardupilot(
    binary: Path, defaults: Path, n: int, pad: tuple[float, float], params: dict, root: Path
) -> Instance:
    """ArduCopter SITL instance ``n`` (``--model quad``) on its pad, its stock copter defaults
    plus the case's parameters; serial 0 (the station's link) and serial 1 (the truth) as UDP
    clients of loopback ports, so that nothing listens beyond 127.0.0.1 for MAVLink."""
    work = root / f"apm_{n}"
    work.mkdir(parents=True, exist_ok=True)
    lat, lon = latlon(*pad)
    extra = work / "case.parm"
    extra.write_text("".join(f"{k} {v:g}\n" for k, v in {**params, "SYSID_THISMAV": n + 1}.items()))
    station_port, truth_port = 15760 + 10 * n, 15762 + 10 * n
    cmd = [
        str(binary),
        "-I",
        str(n),
        "--model",
        "quad",
        "--speedup",
        "1",
        "--home",
        f"{lat:.9f},{lon:.9f},0,0",
        "--defaults",
        f"{defaults},{extra}",
        "--serial0",
        f"udpclient:127.0.0.1:{station_port}",
        "--serial1",
        f"udpclient:127.0.0.1:{truth_port}",
        "--serial2",
        "none",
    ]
    log = (work / "arducopter.log").open("w")
    proc = subprocess.Popen(cmd, cwd=work, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    conn = mavutil().mavlink_connection(f"udpin:127.0.0.1:{truth_port}", source_system=250)
    return Instance(proc, f"udpin:127.0.0.1:{station_port}", conn, work)


def ask_truth(inst: Instance, dialect: str) -> None:
    """Ask the truth link for the true state at 200 Hz and the land detector at 10 Hz."""
    mav = inst.truth_conn.mav  # type: ignore[attr-defined]
    msg_id = 115 if dialect == "px4" else 108  # HIL_STATE_QUATERNION, SIM_STATE
    for mid, hz in ((msg_id, 200.0), (245, 10.0), (0, 1.0)):
        mav.command_long_send(0, 0, 511, 0, float(mid), 1e6 / hz, 0, 0, 0, 0, 0)


def stop_instance(inst: Instance) -> None:
    with_timeout = 5.0
    if inst.proc.poll() is None:
        os.killpg(inst.proc.pid, signal.SIGTERM)
        try:
            inst.proc.wait(timeout=with_timeout)
        except subprocess.TimeoutExpired:
            os.killpg(inst.proc.pid, signal.SIGKILL)
            inst.proc.wait()
    inst.truth_conn.close()  # type: ignore[attr-defined]


# ---- one case -----------------------------------------------------------------------------
@dataclass
class Lab:
    """The instances of one case, their truth readers and the NatNet server."""

    instances: list[Instance]
    truths: list[Truth]
    server: NatNetServer
    stop: threading.Event
    threads: list[threading.Thread]

    @property
    def mocap_url(self) -> str:
        return f"optitrack://127.0.0.1:{self.server.command_port}?interface=127.0.0.1"

    def close(self) -> None:
        self.stop.set()
        for th in self.threads:
            th.join(timeout=2.0)
        for inst in self.instances:
            stop_instance(inst)
        self.server.close()


def start_lab(case: Case, names: list[str], pads: np.ndarray, binaries: dict, root: Path) -> Lab:
    """Start one instance per vehicle, wait for each one's truth, and serve it as mocap."""
    insts = []
    for n, _ in enumerate(names):
        pad = (float(pads[n][0]), float(pads[n][1]))
        if case.dialect == "px4":
            insts.append(start_px4(binaries["px4"], n, pad, case.params, root))
        else:
            insts.append(
                start_ardupilot(binaries["arducopter"], binaries["defaults"], n, pad, case.params, root)
            )
    truths = [Truth() for _ in names]
    stop = threading.Event()
    ground = 489.4 if case.dialect == "px4" else 0.0  # SIH_LOC_H0's default; --home altitude 0
    threads = []
    for inst, tr in zip(insts, truths, strict=True):
        first = inst.truth_conn.recv_match(blocking=True, timeout=60.0)  # type: ignore[attr-defined]
        if first is None:
            raise RuntimeError(f"no MAVLink from {inst.workdir}: see its log there")
        ask_truth(inst, case.dialect)
        th = threading.Thread(target=read_truth, args=(inst.truth_conn, tr, stop, ground), daemon=True)
        th.start()
        threads.append(th)
    deadline = time.monotonic() + 60.0
    asked = time.monotonic()
    while any(tr.p is None for tr in truths) and time.monotonic() < deadline:
        time.sleep(0.1)
        if time.monotonic() - asked > 2.0:  # a request sent while it booted may be lost: again
            for inst, tr in zip(insts, truths, strict=True):
                if tr.p is None:
                    ask_truth(inst, case.dialect)
            asked = time.monotonic()
    if any(tr.p is None for tr in truths):
        raise RuntimeError("no true state arrived within 60 s (HIL_STATE_QUATERNION / SIM_STATE)")
    server = NatNetServer(names, command_port=0, data_port=None)
    th = threading.Thread(target=serve_mocap, args=(server, truths, stop), daemon=True)
    th.start()
    return Lab(insts, truths, server, stop, [*threads, th])


def fly_command(
    case: Case, lab: Lab, names: list[str], scenario: str, duration: float, log_dir: Path
) -> list:
    mocap = "mavlink" if case.mocap == "mavlink" else lab.mocap_url
    cmd = [
        sys.executable,
        "-m",
        "formflight.cli",
        "fly",
        scenario,
        "--mocap",
        mocap,
        "--autopilot",
        case.dialect,
    ]
    for name, inst in zip(names, lab.instances, strict=True):
        cmd += ["--vehicle", f"{name}={inst.link}"]
    return [
        *cmd,
        "--duration",
        f"{duration:g}",
        "--log",
        str(log_dir),
        "--preflight-timeout",
        "90",
        *case.fly_args,
    ]


def events_of(log_dir: Path) -> list[tuple[float, str, str, str]]:
    path = log_dir / "events.csv"
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    return [(float(r[0]), r[1], r[2], ",".join(r[3:])) for r in rows[1:] if len(r) >= 3]


def kill_mid_formation(proc: subprocess.Popen, log_dir: Path, lab: Lab, into_s: float = 5.0) -> list:
    """SIGKILL ``fly`` ``into_s`` seconds into the formation; each vehicle's true (x, y) then."""
    deadline = time.monotonic() + FLY_TIMEOUT_S
    t_form = None
    while time.monotonic() < deadline and proc.poll() is None:
        if t_form is None and any(e[2] == "phase" and e[3] == "formation" for e in events_of(log_dir)):
            t_form = time.monotonic()
        if t_form is not None and time.monotonic() - t_form >= into_s:
            break
        time.sleep(0.05)
    if proc.poll() is not None:
        return []
    proc.send_signal(signal.SIGKILL)
    now = time.monotonic()
    return [tr.now(now)[:2].copy() for tr in lab.truths]


def wait_disarmed(lab: Lab, timeout_s: float) -> bool:
    """Wait until every vehicle's heartbeat says disarmed (True), or ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not any(tr.armed for tr in lab.truths):
            return True
        time.sleep(0.1)
    return False


# ---- measures -----------------------------------------------------------------------------
def touchdowns(truth: Truth) -> list[float]:
    """Every contact with the floor after flight: the true descent speed [m/s] just before."""
    out, up, prev_vz = [], False, 0.0
    ground = truth.log[0][3] if truth.log else 0.0  # its height on the pad
    for _, _, _, z_abs, vz in truth.log:
        z = z_abs - ground
        if z > 0.15:
            up = True
        elif up and z < 0.03:
            out.append(max(0.0, -prev_vz))
            up = False
        prev_vz = vz
    return out


def flight_measures(log_dir: Path, sc: object, names: list[str]) -> dict:
    """Take-off overshoot and formation RMS from ``fly``'s log (mocap = the smoothed truth)."""
    from formflight.ground.mission import PH_LAND

    try:
        log = read_log(log_dir)
    except Exception as exc:  # the flight never began: no log
        return {"log": f"none ({type(exc).__name__})"}
    over = []
    for k, name in enumerate(log.names):
        h = sc.leader_height if k == 0 else sc.follower_height(k - 1)  # type: ignore[attr-defined]
        ph, z = log.field("phase", name), log.field("z", name)
        sel = ph < PH_LAND
        if sel.any():
            over.append(float(z[sel].max() - h))
    out: dict = {"takeoff_overshoot_m": round(max(over), 3) if over else None}
    try:
        out["rms_m"] = round(float(compute_metrics(log, position="meas")["formation"]["rms_error_m"]), 4)
    except Exception:  # no formation phase was flown
        out["rms_m"] = None
    ev = events_of(log_dir)
    by = [
        next((e[3].replace("by the ", "") for e in ev if e[1] == n and e[2] == "disarmed"), "-")
        for n in names
    ]
    # "station": its disarm; "autopilot": the LAND the station handed it to disarmed it first
    # (ArduCopter's LAND disarms within a tenth of a second of its land detector); "-": neither
    out["disarmed_by"] = ",".join(by)
    out["disarmed_by_station"] = all(b in ("station", "autopilot") for b in by)
    return out


def run_case(case: Case, args: argparse.Namespace, binaries: dict, root: Path) -> dict:
    """Start the lab, fly (or kill, or expect a refusal), measure, stop the lab."""
    sc = load_scenario(args.scenario)
    names, pads = list(sc.names), setup(sc).pads
    log_dir = root / "log"
    lab = start_lab(case, names, pads, binaries, root)
    row: dict = {"firmware": case.dialect, "case": case.name}
    try:
        cmd = fly_command(case, lab, names, args.scenario, args.duration, log_dir)
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
        )
        at_kill = kill_mid_formation(proc, log_dir, lab) if case.expect == "kill" else []
        try:
            out, err = proc.communicate(timeout=FLY_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, err = proc.communicate()
        row |= {"exit": proc.returncode, "completed": "flight completed" in out}
        row["disarmed"] = wait_disarmed(lab, 60.0)
        if at_kill:
            ends = [tr.p[:2] for tr in lab.truths]
            row["kill_drift_m"] = round(
                max(float(np.hypot(*(e - a))) for a, e in zip(at_kill, ends, strict=True)), 3
            )
        row["max_height_m"] = round(
            max(max((s[3] - tr.log[0][3] for s in tr.log), default=0.0) for tr in lab.truths), 3
        )
        speeds = [s for tr in lab.truths for s in touchdowns(tr)]
        row["touchdown_m_s"] = round(max(speeds), 2) if speeds else None
        refused = re.search(r"refused before take-off: (.*)", out + err)
        row["refused"] = refused[1][:400] if refused else ""
        row["refused_by_name"] = bool(refused) and all(n in refused[1] for n in case.names)
        if case.expect != "refused" and not refused:
            row |= flight_measures(log_dir, sc, names)
        row["tail"] = (out + err)[-600:]
        if args.record_traces:
            record_traces(case, lab, log_dir, Path(args.record_traces), names)
        if args.keep and log_dir.exists():
            import shutil

            dest = Path(args.keep) / f"{case.dialect}-{case.name}-{time.strftime('%H%M%S')}".replace("=", "_")
            shutil.copytree(log_dir, dest)
            row["log"] = str(dest)
    finally:
        lab.close()
    return row


# ---- traces for the emulator's tests --------------------------------------------------
def land_timing(log_dir: Path, name: str) -> dict | None:
    """The land detector's timing on the station's last landing of ``name``, from its event
    log: touchdown (the station's meter) to EXTENDED_SYS_STATE ON_GROUND, and to disarmed [s]."""
    ev = [e for e in events_of(log_dir) if e[1] == name]
    touch = [e[0] for e in ev if e[2] == "touchdown"]
    if not touch:
        return None
    t0 = touch[-1]
    ground = next((e[0] for e in ev if e[2] == "land_detector" and e[3] == "on ground" and e[0] >= t0), None)
    disarm = next((e[0] for e in ev if e[2] == "disarmed" and e[0] >= t0), None)
    return {
        "on_ground_after_contact_s": None if ground is None else round(ground - t0, 2),
        "disarmed_after_contact_s": None if disarm is None else round(disarm - t0, 2),
    }


def record_traces(case: Case, lab: Lab, log_dir: Path, out: Path, names: list[str]) -> None:
    """Append this case's small traces to ``out``: the parameter encodings the station
    read (param_values.csv), and after a flight the land detector's timing (land.csv)."""
    out.mkdir(parents=True, exist_ok=True)
    meta_path = log_dir / "meta.json"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        enc = out / "param_values.csv"
        new = not enc.exists()
        with enc.open("a", newline="") as fh:
            w = csv.writer(fh)
            if new:
                w.writerow(("firmware", "name", "param_type", "raw_hex", "value"))
            for name, (raw, typ, value) in sorted(
                next(iter(meta.get("parameter_values", {}).values()), {}).items()
            ):
                w.writerow((case.dialect, name, typ, raw, value))
    if case.expect in ("flight", "kill"):
        path = out / "land.csv"
        new = not path.exists()
        with path.open("a", newline="") as fh:
            w = csv.writer(fh)
            if new:
                w.writerow(
                    (
                        "firmware",
                        "case",
                        "vehicle",
                        "touchdown_m_s",
                        "on_ground_after_contact_s",
                        "disarmed_after_contact_s",
                    )
                )
            for k, tr in enumerate(lab.truths):
                timing = land_timing(log_dir, names[k])
                speeds = touchdowns(tr)
                if timing:
                    w.writerow(
                        (
                            case.dialect,
                            case.name,
                            k,
                            round(speeds[-1], 3) if speeds else "",
                            timing["on_ground_after_contact_s"],
                            timing["disarmed_after_contact_s"],
                        )
                    )


# ---- the verdict, the table, main ------------------------------------------------------------
CEILING_M, TOUCHDOWN_M_S, KILL_DRIFT_M = 1.5, 0.3, 0.5  # the safety issue's bounds


def verdict(case: Case, row: dict) -> str:
    """ "ok" if the case did what it must, else what went wrong."""
    bad = []
    if case.expect == "refused" or (case.expect == "either" and row.get("refused")):
        if not row.get("refused_by_name"):
            bad.append(f"not refused by name {case.names}")
        if row.get("max_height_m", 0.0) > 0.2:
            bad.append("climbed although refused")
        return "; ".join(bad) or "ok"
    if row.get("max_height_m", 0.0) > CEILING_M:
        bad.append(f"above {CEILING_M} m")
    if (row.get("touchdown_m_s") or 0.0) > TOUCHDOWN_M_S:
        bad.append(f"touchdown above {TOUCHDOWN_M_S} m/s")
    if not row.get("disarmed"):
        bad.append("not disarmed")
    if case.expect == "kill":
        if (row.get("kill_drift_m") or math.inf) > KILL_DRIFT_M:
            bad.append(f"landed more than {KILL_DRIFT_M} m from where the station died")
        return "; ".join(bad) or "ok"
    if row.get("completed") and (row.get("exit") != 0 or not row.get("disarmed_by_station")):
        bad.append("'flight completed' but not every vehicle landed and disarmed by the station")
    if not row.get("disarmed_by_station"):
        bad.append("not every vehicle disarmed by the station or the LAND it handed it to")
    return "; ".join(bad) or "ok"


COLUMNS = (
    "run",
    "firmware",
    "case",
    "exit",
    "completed",
    "max_height_m",
    "takeoff_overshoot_m",
    "rms_m",
    "touchdown_m_s",
    "disarmed_by",
    "kill_drift_m",
    "verdict",
)


def table(rows: list[dict]) -> str:
    """The rows as a Markdown table (``-`` where a column does not apply)."""

    def cell(v: object) -> str:
        return "-" if v is None or v == "" else str(v)

    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in COLUMNS) + " |" for r in rows]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--px4", type=Path, help="PX4 SITL binary (build/px4_sitl_default/bin/px4)")
    ap.add_argument("--arducopter", type=Path, help="ArduCopter SITL binary (build/sitl/bin/arducopter)")
    ap.add_argument(
        "--ardupilot-defaults",
        type=Path,
        help="ArduCopter's stock defaults (Tools/autotest/default_params/copter.parm); "
        "default: found from the binary's source tree",
    )
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--cases", help="comma-separated case names (default: all)")
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--duration", type=float, default=20.0, help="formation-phase duration [s]")
    ap.add_argument("--record-traces", help="folder to append the firmware traces to")
    ap.add_argument("--keep", help="folder to keep each case's flight log in (RUN-FIRMWARE-CASE/)")
    ap.add_argument(
        "--isolate",
        action="store_true",
        help="run in a network namespace of its own with only loopback (needs root; PX4 binds its "
        "MAVLink sockets to every interface, and a link answers whoever sends to it first)",
    )
    args = ap.parse_args()
    if args.isolate and os.environ.get("FF_ISOLATED") != "1":
        inner = " ".join(f"'{a}'" for a in [sys.executable, *sys.argv] if a != "--isolate")
        cmd = ["unshare", "-n", "sh", "-c", f"ip link set lo up && FF_ISOLATED=1 exec {inner}"]
        return subprocess.call(cmd)
    binaries: dict = {}
    for key in ("px4", "arducopter"):
        path = getattr(args, key)
        if path is not None and not path.is_file():
            ap.error(f"--{key} = {path}: no such file (build it first; this script never builds)")
        binaries[key] = path
    if binaries["arducopter"] is not None:
        binaries["defaults"] = args.ardupilot_defaults or (
            binaries["arducopter"].resolve().parents[3] / "Tools/autotest/default_params/copter.parm"
        )
    dialects = [d for d, k in (("px4", "px4"), ("ardupilot", "arducopter")) if binaries[k] is not None]
    if not dialects:
        ap.error("give --px4 and/or --arducopter")
    wanted = set(args.cases.split(",")) if args.cases else None
    rows = []
    for run in range(1, args.runs + 1):
        for d in dialects:
            for case in cases(d):
                if wanted and case.name not in wanted:
                    continue
                with tempfile.TemporaryDirectory(prefix="ff-fw-") as tmp:
                    try:
                        row = {"run": run, **run_case(case, args, binaries, Path(tmp))}
                        row["verdict"] = verdict(case, row)
                    except Exception as exc:  # a firmware that did not start: the row says so
                        row = {"run": run, "firmware": d, "case": case.name, "verdict": f"error: {exc}"}
                rows.append(row)
                print(table([row]).splitlines()[-1], flush=True)
    print(table(rows))
    path = write_json("real_firmware", {"scenario": args.scenario, "duration_s": args.duration, "rows": rows})
    print(f"wrote {path}")
    return 0 if all(r["verdict"] == "ok" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
