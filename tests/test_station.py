"""End to end on loopback: `formflight sitl` and `formflight fly` as a user runs them, through
real MAVLink 2 (UDP) and the real motioncapture OptiTrack client."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("motioncapture")
pytest.importorskip("pymavlink")

from formflight.log import read_log
from formflight.metrics import compute_metrics
from formflight.scenario import load_scenario, with_overrides
from formflight.sim import simulate

SCEN = str(Path(__file__).parent / "data" / "lab_short.toml")
_port = [30000 + (os.getpid() % 400) * 25]  # distinct per test process


def ports():
    _port[0] += 20
    return _port[0], _port[0] + 10


def start_sitl(*extra, vehicles=None):
    mav, moc = ports()
    cmd = [
        sys.executable,
        "-m",
        "formflight.cli",
        "sitl",
        SCEN,
        "--mavlink-base-port",
        str(mav),
        "--mocap-port",
        str(moc),
        "--duration",
        "80",
        *extra,
    ]
    if vehicles:
        cmd += ["--vehicles", str(vehicles)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    while True:
        line = p.stdout.readline()
        assert line, "sitl exited: " + "".join(lines)
        lines.append(line)
        if line.startswith("ready"):
            break
    vehicles_args = []
    mocap = None
    for ln in lines:
        ln = ln.strip()
        if ln.startswith("--vehicle "):
            vehicles_args += ["--vehicle", ln.split(" ", 1)[1]]
        if ln.startswith("--mocap "):
            mocap = ln.split(" ", 1)[1]
    return p, vehicles_args, mocap


def fly(tmp_path, vehicles_args, mocap, *extra, scen=SCEN, wait=True):
    cmd = [
        sys.executable,
        "-m",
        "formflight.cli",
        "fly",
        scen,
        "--mocap",
        mocap,
        *vehicles_args,
        "--log",
        str(tmp_path / "log"),
        *extra,
    ]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if not wait:
        return p
    out, err = p.communicate(timeout=120)
    return p.returncode, out, err


def stop(p):
    p.send_signal(signal.SIGINT)
    try:
        out, _ = p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
    return out


def fly_in_sitl(tmp_path, sitl_args=(), fly_args=(), scen=SCEN, vehicles=None):
    """Start ``formflight sitl``, fly it once with ``formflight fly``, stop the lab:
    (fly's exit code, stdout, stderr, the lab's output)."""
    sitl, vargs, mocap = start_sitl(*sitl_args, vehicles=vehicles)
    try:
        rc, out, err = fly(tmp_path, vargs, mocap, *fly_args, scen=scen)
    finally:
        sitl_out = stop(sitl)
    return rc, out, err, sitl_out


def fly_then_signal(tmp_path, *steps, settle_s=0.0):
    """Start the simulated lab and ``formflight fly``; send each ``(delay_s, signal)`` of
    ``steps`` to the ground station in turn; wait for it to end, then ``settle_s`` more;
    stop the lab. Returns the station's process and the lab's output."""
    sitl, vargs, mocap = start_sitl()
    try:
        p = fly(tmp_path, vargs, mocap, wait=False)
        for delay, sig in steps:
            time.sleep(delay)
            os.kill(p.pid, sig)
        p.communicate(timeout=60)
        time.sleep(settle_s)
    finally:
        sitl_out = stop(sitl)
    return p, sitl_out


def write_scenario(tmp_path, overrides, name):
    """The short lab scenario with overrides, as a TOML file for the CLI."""
    import tomli_w

    sc = with_overrides(load_scenario(SCEN), overrides)
    path = tmp_path / f"{name}.toml"
    path.write_text(tomli_w.dumps(sc.model_dump(mode="json", exclude_none=True)))
    return str(path)


def events(tmp_path):
    return read_log(tmp_path / "log").events


def test_nominal_flight_matches_the_simulator(tmp_path):
    rc, out, err, sitl_out = fly_in_sitl(tmp_path)
    assert rc == 0, out + err
    # disarmed by the station once landed, not by the vehicles' own failsafe
    assert "leader: disarmed" in sitl_out and "follower1: disarmed" in sitl_out
    assert "failsafe" not in sitl_out
    # mocap forwarded to each autopilot at 30 Hz over the ~20 s flight; setpoints at 50 Hz
    got = re.search(r"leader: received (\d+) setpoints, (\d+) vision estimates", sitl_out)
    assert got and 800 < int(got[1]) < 1300 and 450 < int(got[2]) < 750
    ev = events(tmp_path)
    for name in ("leader", "follower1"):
        phases = [e[3] for e in ev if e[1] == name and e[2] == "phase"]
        assert phases[:4] == ["armed", "takeoff", "join", "formation"] and phases[-1] == "landed"
    log = read_log(tmp_path / "log")
    m = compute_metrics(log, position="meas")
    sim = compute_metrics(simulate(load_scenario(SCEN)).log)
    assert m["formation"]["rms_error_m"] < sim["formation"]["rms_error_m"] + 0.03
    assert m["formation"]["min_separation_m"] > 0.8
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "formflight.cli",
            "plot",
            str(tmp_path / "log"),
            "--out",
            str(tmp_path / "plots"),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0 and (tmp_path / "plots" / "trajectory.png").exists()
    meta = json.loads((tmp_path / "log" / "meta.json").read_text())
    assert meta["position"] == "meas"


def test_three_followers(tmp_path):
    followers = [{"name": f"follower{k}", "angle_deg": 90.0 * k, "distance_m": 1.0} for k in (1, 2, 3)]
    scen = write_scenario(tmp_path, {"followers": followers}, "four")
    rc, out, err, _ = fly_in_sitl(tmp_path, scen=scen, vehicles=4)
    assert rc == 0, out + err
    m = compute_metrics(read_log(tmp_path / "log"), position="meas")
    assert len(m["formation"]["followers"]) == 3 and m["formation"]["rms_error_m"] < 0.06


def test_one_body_loses_mocap(tmp_path):
    rc, out, err, sitl_out = fly_in_sitl(tmp_path, ("--fault", "mocap-stop:follower1:9"))
    assert rc == 1
    ev = events(tmp_path)
    lost = [e for e in ev if e[2] == "mocap_lost"]
    assert lost and lost[0][1] == "follower1"
    assert any(e[1] == "leader" and e[2] == "land" for e in ev)  # the other vehicle lands
    assert "follower1: landed" in sitl_out  # its autopilot brought it down


def test_station_killed_vehicles_failsafe(tmp_path):
    # killed after 14 s; then the failsafe after 1 s and a descent from 1 m at 0.5 m/s
    _, sitl_out = fly_then_signal(tmp_path, (14.0, signal.SIGKILL), settle_s=6.0)
    assert "leader: failsafe land" in sitl_out and "leader: landed" in sitl_out
    assert "follower1: landed" in sitl_out
    log = read_log(tmp_path / "log")  # readable up to the last flush
    assert log.t[-1] > 10.0 and np.all(np.isfinite(log.data))


def test_estop_lands_all(tmp_path):
    fly_then_signal(tmp_path, (10.0, signal.SIGINT))
    ev = events(tmp_path)
    lands = {e[1] for e in ev if e[2] == "land" and "e-stop" in str(e[3])}
    assert lands == {"leader", "follower1"}
    assert [e[3] for e in ev if e[1] == "leader" and e[2] == "phase"][-1] == "landed"


def test_geofence_refused_before_takeoff(tmp_path):
    rc, out, err, _ = fly_in_sitl(tmp_path, (), ("--geofence-margin", "1.6"))
    assert rc == 2 and "refused before take-off" in err and "geofence" in err and "Traceback" not in err


def test_link_that_never_answers_and_unknown_body(tmp_path):
    sitl, vargs, mocap = start_sitl()
    try:
        dead = ["--vehicle", vargs[1], "--vehicle", "follower1=udp:127.0.0.1:9"]  # nobody there
        rc, out, err = fly(tmp_path, dead, mocap, "--preflight-timeout", "3")
        assert rc == 2 and "no heartbeat from follower1" in err and "Traceback" not in err
        scen = write_scenario(tmp_path, {"followers[0].name": "ghost"}, "ghost")
        links = ["--vehicle", vargs[1], "--vehicle", "ghost=" + vargs[3].split("=", 1)[1]]
        rc, out, err = fly(tmp_path, links, mocap, "--preflight-timeout", "3", scen=scen)
        assert rc == 2 and "mocap too slow or missing: ghost" in err
        rc, out, err = fly(tmp_path, vargs[:2], mocap, "--preflight-timeout", "3")
        assert rc == 2 and "missing ['follower1']" in err
        # a mocap server that never answers: motioncapture blocks forever in connect(), in
        # its own process, so the station still times out, says so and exits
        t0 = time.monotonic()
        rc, out, err = fly(
            tmp_path, vargs, "optitrack://127.0.0.1:9?interface=127.0.0.1", "--preflight-timeout", "3"
        )
        assert rc == 2 and "no answer from the mocap server" in err and "Traceback" not in err
        assert time.monotonic() - t0 < 30.0
    finally:
        stop(sitl)


def test_second_estop_kills(tmp_path):
    fly_then_signal(tmp_path, (9.0, signal.SIGINT), (0.5, signal.SIGINT))
    ev = events(tmp_path)
    assert {e[1] for e in ev if e[2] == "kill"} == {"leader", "follower1"}


def test_garbage_to_the_vehicle_ports_is_ignored(tmp_path):
    import socket

    sitl, vargs, mocap = start_sitl()
    try:
        p = fly(tmp_path, vargs, mocap, wait=False)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rng = np.random.default_rng(0)
        port = int(vargs[1].rsplit(":", 1)[1])
        for _ in range(200):  # random bytes and truncated MAVLink 2 frames
            s.sendto(
                rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes(), ("127.0.0.1", port)
            )
            s.sendto(bytes([0xFD, 9, 0, 0, 0, 1, 1, 0, 0]), ("127.0.0.1", port))
            time.sleep(0.01)
        out, err = p.communicate(timeout=120)
    finally:
        stop(sitl)
    assert p.returncode == 0, out + err


def test_signed_position_mode_with_telemetry_as_mocap(tmp_path):
    key = tmp_path / "key"
    key.write_text("lab secret\n")
    sitl, vargs, _ = start_sitl("--signing-key", str(key))
    try:
        rc, out, err = fly(tmp_path, vargs, "mavlink", "--signing-key", str(key), "--command", "position")
    finally:
        stop(sitl)
    assert rc == 0, out + err
    m = compute_metrics(read_log(tmp_path / "log"), position="meas")
    assert m["formation"]["rms_error_m"] < 0.06


def test_over_budget_radio_is_refused(tmp_path):
    scen = write_scenario(tmp_path, {"link.rate_hz": 100.0}, "fast_link")
    sitl, vargs, mocap = start_sitl("--radio", "57600,10,0.0")
    try:
        assert "?baud=57600" in vargs[1]
        rc, out, err = fly(tmp_path, vargs, mocap, scen=scen)
    finally:
        stop(sitl)
    assert rc == 2 and "refused before take-off" in err and "5760 B/s" in err and "needs 6561 B/s" in err
    # the mocap forwarding rate counts: 100 x 51 B + 10 x 48 B + 21 B
    rc, out, err, _ = fly_in_sitl(tmp_path, ("--radio", "57600,10,0.0"), ("--vision-rate", "10"), scen=scen)
    assert rc == 2 and "needs 5601 B/s" in err and "10 Hz VISION_POSITION_ESTIMATE" in err


def test_drift_out_of_the_geofence_in_flight_lands(tmp_path):
    rc, out, err, sitl_out = fly_in_sitl(tmp_path, ("--fault", "push:leader:8"))
    assert "leader: pushed" in sitl_out
    ev = events(tmp_path)
    fence = [
        e
        for e in ev
        if e[1] == "leader" and e[2] in ("land", "kill") and ("geofence" in str(e[3]) or "arena" in str(e[3]))
    ]
    assert fence, ev
    assert any(e[1] == "follower1" and e[2] == "land" and "leader" in str(e[3]) for e in ev)
    assert rc == 1


def test_ardupilot_vehicles_on_serial_ports(tmp_path):
    sitl, vargs, mocap = start_sitl("--serial", "--autopilot", "ardupilot")
    try:
        assert vargs[1].startswith("leader=serial:/dev/") and vargs[1].endswith(":57600")
        rc, out, err = fly(tmp_path, vargs, mocap, "--autopilot", "ardupilot")
    finally:
        sitl_out = stop(sitl)
    assert rc == 0, out + err  # GUIDED_NOGPS confirmed by the ArduPilot heartbeat's custom mode
    assert "leader: disarmed" in sitl_out and "follower1: disarmed" in sitl_out
    m = compute_metrics(read_log(tmp_path / "log"), position="meas")
    sim = compute_metrics(simulate(load_scenario(SCEN)).log)
    assert m["formation"]["rms_error_m"] < sim["formation"]["rms_error_m"] + 0.03


def test_separation_violated_lands_all(tmp_path):
    rc, out, err, sitl_out = fly_in_sitl(tmp_path, ("--fault", "collide:follower1:8"))
    assert "follower1: pushed toward leader" in sitl_out
    assert rc == 1 and "separation" in out
    ev = events(tmp_path)
    lands = {e[1] for e in ev if e[2] == "land" and "separation leader-follower1" in str(e[3])}
    assert lands == {"leader", "follower1"}
    assert not [e for e in ev if e[2] == "kill"]
    for name in ("leader", "follower1"):
        assert [e[3] for e in ev if e[1] == name and e[2] == "phase"][-1] == "landed"
        assert f"{name}: disarmed" in sitl_out


def test_nan_and_jumping_mocap_poses(tmp_path):
    # follower1 is streamed as NaN; half a second later the leader's pose jumps 2 m
    rc, out, err, sitl_out = fly_in_sitl(
        tmp_path, ("--fault", "mocap-nan:follower1:8", "--fault", "mocap-jump:leader:8.5")
    )
    assert rc == 1 and "Traceback" not in err
    ev = events(tmp_path)
    lost = {e[1]: str(e[3]) for e in ev if e[2] == "mocap_lost"}
    assert "non-finite pose" in lost["follower1"]
    assert "jump of" in lost["leader"]
    assert not [e for e in ev if e[2] == "kill"]  # no action taken on a pose that was rejected
    # each lost vehicle was landed by its own autopilot (LAND), and disarmed on the floor
    assert "follower1: landed, disarmed" in sitl_out and "leader: landed, disarmed" in sitl_out
    log = read_log(tmp_path / "log")
    assert np.all(np.isfinite(log.data))  # nothing non-finite reached the estimator or the log


def test_malformed_mavlink_to_the_station_is_ignored(tmp_path):
    rc, out, err, sitl_out = fly_in_sitl(tmp_path, ("--fault", "garbage:leader:7"))
    assert "leader: sending malformed MAVLink" in sitl_out
    assert rc == 0, out + err
    stats = json.loads((tmp_path / "log" / "meta.json").read_text())["link_stats"]["leader"]
    assert stats["malformed"] > 100 and stats["foreign"] > 20  # 3 s of it, all of it counted
    assert "malformed frames" in out
    m = compute_metrics(read_log(tmp_path / "log"), position="meas")
    assert m["formation"]["rms_error_m"] < 0.06
