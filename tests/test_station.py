"""End to end on loopback: `formflight sitl` and `formflight fly` as a user runs them, through
real MAVLink 2 (UDP, serial pseudo-terminals) and the real motioncapture OptiTrack client.

Every flight waits for events (lines the lab prints, rows of the station's event log) and
asserts what the programs recorded; the flights are split into three groups of about equal
length that run side by side (``xdist_group``), so no more than three real-time flights
share the machine (their loops raise their own priority, ``formflight.realtime``).
The supervisor's rules without real time are in ``test_station_supervisor.py``.
"""

import json
import re
import signal
import socket
import threading
from pathlib import Path

import numpy as np
import pytest

from formflight.log import LF, read_log
from formflight.scenario import load_scenario
from formflight.studies.metrics import compute_metrics
from lab import (
    FAULTS,
    SHORT,
    Flight,
    Lab,
    events,
    fly_in_lab,
    free_udp_base,
    phases,
    simulated,
    takeoff_heights,
    touchdowns,
    wait_until,
    write_scenario,
)

group_a = pytest.mark.xdist_group("flights-a")
group_b = pytest.mark.xdist_group("flights-b")
group_c = pytest.mark.xdist_group("flights-c")


# the simulator's prediction of each flight: the same scenario, its onboard attitude loop
# flown with the gain the lab's vehicles fly: the scenario's (the labs match their gains to
# it, tests/lab.py) or, where a flight keeps the firmware's default, that
@pytest.fixture(scope="module")
def sim_short_px4():
    return simulated(SHORT, "px4")


@pytest.fixture(scope="module")
def sim_faults():
    return simulated(FAULTS)


@pytest.fixture(scope="module")
def sim_faults_apm():
    return simulated(FAULTS, "ardupilot")


def within_twice(tmp_path, sim: dict, slack_m: float = 0.02) -> float:
    """The flight's formation RMS [m] (measured positions), asserted within 2x of the
    simulator's ``sim``, or within ``slack_m`` of it where the prediction is of that order
    (a short flight on a shared machine: the mocap path's jitter is worth a centimetre)."""
    rms = compute_metrics(read_log(tmp_path / "log"), position="meas")["formation"]["rms_error_m"]
    pred = sim["formation"]["rms_error_m"]
    m = meta(tmp_path)  # on failure: was the station's loop starved (ticks without a frame)?
    assert rms <= max(2.0 * pred, pred + slack_m), (rms, pred, m["ticks"], m["missed_ticks"])
    return rms


def clean_flight(tmp_path, rc: int, out: str, err: str, lab_out: str, height: float = 1.0) -> None:
    """Every phase flown: exit 0, "flight completed", take-off within 10 cm (no overshoot
    beyond it, at the height when the formation begins), a touchdown below 0.3 m/s, and every
    vehicle landed and disarmed by the station (not by its own failsafe)."""
    assert rc == 0, out + err + "\n--- the lab (what each vehicle did, in full):\n" + lab_out
    assert "flight completed" in out
    assert "failsafe" not in lab_out
    # no heartbeat said a vehicle left the command mode, not even once
    assert not [e for e in events(tmp_path) if e[2] in ("taken_by_autopilot", "mode_report")]
    for name, (top, at_formation) in takeoff_heights(tmp_path).items():
        assert top <= height + 0.1 and abs(at_formation - height) <= 0.1, (name, top, at_formation)
        speeds = touchdowns(lab_out, name)
        assert speeds and speeds[-1] < 0.3, (name, speeds)  # the last contact is the landing
        assert disarmed(lab_out, name)
        assert "disarmed" in [e[2] for e in events(tmp_path) if e[1] == name]  # the station saw it
        assert phases(events(tmp_path), name)[-1] == "landed"


def disarmed(lab_out: str, name: str) -> bool:
    """Whether the lab says ``name`` was disarmed: by the station's command, or by the LAND
    the station handed it to (its land detector; never by one of its failsafes)."""
    return f"{name}: disarmed" in lab_out or f"{name}: landed, disarmed" in lab_out


def received(lab_out: str, name: str) -> tuple[int, int]:
    """(setpoints, vision estimates) that the lab's vehicle ``name`` says it received."""
    got = re.search(rf"{name}: received (\d+) setpoints, (\d+) vision estimates", lab_out)
    assert got, lab_out
    return int(got[1]), int(got[2])


def meta(tmp_path) -> dict:
    return json.loads((tmp_path / "log" / "meta.json").read_text())


def m_hold(tmp_path) -> float:
    """How long the schedule waited for the autopilots to confirm arming [s]."""
    return meta(tmp_path)["hold_for_arming_s"]


# ---- lockstep: the same flight, bit for bit ----------------------------------------------


@group_c
def test_a_lockstep_flight_is_the_same_flight_every_time(tmp_path):
    # lab and station on the lab's simulated time (sitl --lockstep, fly --clock): the log is
    # the same to the byte, however busy the machine (the vision relay goes by the frames'
    # own clock, so even what the vehicles fused is the same)
    logs, vision = [], []
    for k in range(2):
        rc, out, err, lab_out = fly_in_lab(tmp_path / str(k), scen=FAULTS)
        assert rc == 0, out + err
        logs.append((tmp_path / str(k) / "log" / "flight.csv").read_bytes())
        vision.append(received(lab_out, "leader"))
        assert json.loads((tmp_path / str(k) / "log" / "meta.json").read_text())["clock"] == "lockstep"
    assert logs[0] == logs[1] and len(logs[0]) > 100_000
    # the setpoints, and the vision sent in flight; the relay's process reads the station's
    # "stop" beside its frames, so after the flight it may send one frame's vision more
    assert vision[0][0] == vision[1][0] and abs(vision[0][1] - vision[1][1]) <= 1


# ---- full-length nominal flight, compared with the simulator ------------------------------


@group_a
def test_nominal_flight_matches_the_simulator(tmp_path, sim_short_px4):
    # PX4's own default attitude gain (MC_ROLL_P = 4), predicted by simulate --firmware px4
    rc, out, err, lab_out = fly_in_lab(tmp_path, matched_gains=False)
    clean_flight(tmp_path, rc, out, err, lab_out)
    ev = events(tmp_path)
    for name in ("leader", "follower1"):
        ph = phases(ev, name)
        assert ph[:4] == ["armed", "takeoff", "join", "formation"] and ph[-2:] == ["land", "landed"]
    assert m_hold(tmp_path) < 1.5  # the schedule waited at most for one heartbeat to confirm arming
    # every message the station sent reached the vehicle (loopback), and the vision stream
    # (sent by the mocap reader's relay, from the first pose in pre-flight) ran at 30 Hz
    m = meta(tmp_path)
    assert m["vision_relayed"] is True
    for name in ("leader", "follower1"):
        sent = m["messages_sent"][name]
        got_sp, got_vis = received(lab_out, name)
        assert 0.98 * sent["setpoint"] <= got_sp <= sent["setpoint"]
        assert 0.98 * sent["vision"] <= got_vis <= sent["vision"]
        span = m["preflight_s"] + m["flight_s"]
        assert 0.9 * 30 * span <= sent["vision"] <= 30 * span + 5
        # a ground station's heartbeat is 1 Hz, in pre-flight too (MAVLink's rule)
        beats = m["preflight_s"] + m["flight_s"]
        assert beats - 3 <= sent["heartbeat"] <= beats + 3
    log = read_log(tmp_path / "log")
    fm = compute_metrics(log, position="meas")
    within_twice(tmp_path, sim_short_px4)
    assert fm["formation"]["min_separation_m"] > 0.8
    # the onboard attitude gain is PX4's default, not the scenario's: the station said so
    assert m["attitude_gain_advice"][0].startswith("leader: MC_ROLL_P = 4, MC_PITCH_P = 4")
    assert m["hover_thrust"] == {"leader": 0.5, "follower1": 0.5}
    assert log.meta["position"] == "meas"
    # the flight log makes the paper's figures, through the CLI
    from formflight.cli import main

    assert main(["plot", str(tmp_path / "log"), "--out", str(tmp_path / "plots")]) == 0
    # ... and it was written as run.mcap too, on the station's clock: Foxglove's schemas for
    # the scene, the transforms and the events, read back with the mcap reader, and its
    # poses are the log's
    from mcap.reader import make_reader

    from formflight.studies.mcap import read_mcap

    assert "wrote " in out and "run.mcap" in out
    with (tmp_path / "log" / "run.mcap").open("rb") as fh:
        summary = make_reader(fh).get_summary()
    schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert (
        schemas["/scene/vehicles"] == "foxglove.SceneUpdate" and schemas["/tf"] == "foxglove.FrameTransforms"
    )
    assert schemas["/events"] == "foxglove.Log"
    back = read_mcap(tmp_path / "log" / "run.mcap")
    for name in ("leader", "follower1"):
        assert np.array_equal(back.position(name), log.position(name))
    assert np.array_equal(back.t, log.t)
    assert (tmp_path / "plots" / "trajectory.png").stat().st_size > 0


# ---- other nominal flights (short) -------------------------------------------------------


@group_b
def test_an_external_leader_on_its_own_mission_and_a_users_law(tmp_path):
    # leader.path.kind = "external": the station takes the leader off and lands it, but in
    # formation switches it to its own mission (PX4 AUTO.MISSION; the lab's mission is the
    # scenario's circle) and sends it nothing; the follower flies on the leader's motion
    # estimated from mocap, with a user's law (control.law: the example's consensus law,
    # imported by the station from its file) in place of the station's own
    law = str(Path(__file__).parents[1] / "examples" / "consensus_law.py") + ":consensus"
    overrides = {
        "leader.path.kind": "external",
        "leader.path.flies": "circle",
        "control.feedforward": "estimated",
        "control.law": law,
    }
    scen = write_scenario(tmp_path, overrides, "external", base=FAULTS)
    rc, out, err, lab_out = fly_in_lab(tmp_path, scen=scen)
    assert rc == 0, out + err + lab_out
    assert "leader: mission started" in lab_out and "follower1: mission started" not in lab_out
    ph = phases(events(tmp_path), "leader")
    assert ph[:4] == ["armed", "takeoff", "join", "formation"] and ph[-2:] == ["land", "landed"]
    sent = meta(tmp_path)["messages_sent"]
    # of 4 s of formation at the link's 50 Hz, nothing is sent to the leader once its
    # heartbeat (1 Hz) says it flies its mission: at least 2.5 s of setpoints fewer
    assert sent["follower1"]["setpoint"] - sent["leader"]["setpoint"] > 2.5 * 50
    assert received(lab_out, "follower1")[0] - received(lab_out, "leader")[0] > 2.5 * 50
    log = read_log(tmp_path / "log")
    assert not [e for e in log.events if e[2] in ("taken_by_autopilot", "land")]
    # the law flew the follower: the station's own law's sliding variable is not computed
    form = (log.t > log.meta["t_form"] + 0.5) & (log.t < log.meta["t_land"] - 0.5)
    assert form.sum() > 400 and np.all(log.data[form, 1, LF["sigma_x"]] == 0.0)
    within_twice(tmp_path, simulated(scen))


@group_c
def test_three_followers_change_shape(tmp_path):
    # N followers at offsets from the leader (world frame), changing from a line abreast to
    # a wedge a second into formation: the station flies the same shape schedule as the
    # simulator (formflight.ground.formation), vehicle for vehicle, with the avoidance
    # filter on (formflight.ground.avoidance: the same compiled law as in the simulator).
    # The line is 1 m abreast, 0.2 m more than the filter's distance: at 0.85 m the filter
    # acted on the estimates' noise on about every fifth tick (in the simulator and on
    # loopback alike), and the flight's error was up to 2.3x the prediction (docs/control.md)
    followers = [{"name": f"follower{k}"} for k in (1, 2, 3)]
    overrides = {
        "followers": followers,
        "control.avoidance": "cbf",
        "leader.path.radius_m": 0.5,
        "formation": {
            "geometry": "world",
            "shape": "line",
            "spacing_m": 1.0,
            "changes": [{"t_s": 0.5, "shape": "wedge", "spacing_m": 1.2, "transition_s": 2.5}],
        },
    }
    scen = write_scenario(tmp_path, overrides, "four", base=FAULTS)
    rc, out, err, _ = fly_in_lab(tmp_path, scen=scen, vehicles=4)
    assert rc == 0, out + err
    log = read_log(tmp_path / "log")
    m = compute_metrics(log, position="meas")
    assert len(m["formation"]["followers"]) == 3 and m["formation"]["min_separation_m"] > 0.7
    within_twice(tmp_path, simulated(scen))
    # at the end of formation each reference is the leader plus its wedge offset
    sc = load_scenario(scen)
    t_end = log.meta["t_land"]
    k = int(np.searchsorted(log.t, t_end - 0.2))
    lead = log.data[k, 0, LF["x_meas"] : LF["y_meas"] + 1]
    for f, table in enumerate(sc.shape_tables()):
        ref = log.data[k, f + 1, LF["x_ref"] : LF["y_ref"] + 1]
        assert np.allclose(ref - lead, table[-1, 2:], atol=0.03), (f, ref - lead)


@group_b
def test_signed_position_mode_with_telemetry_as_mocap(tmp_path):
    key = tmp_path / "key"
    key.write_text("lab secret\n")
    # the vehicles have estimates of their own here (as with GPS): --estimator onboard
    # ... and a height without the barometer (EKF2_BARO_CTRL = 0): with its own estimate as
    # the mocap the station refuses one that fuses it (failsafe.height_problems)
    with Lab(
        "--signing-key", str(key), "--estimator", "onboard", "--param", "EKF2_BARO_CTRL=0", scen=FAULTS
    ) as lab:
        fl = Flight(
            lab,
            tmp_path / "log",
            "--signing-key",
            str(key),
            "--command",
            "position",
            scen=FAULTS,
            mocap="mavlink",
        )
        rc, out, err = fl.finish()
        lab_out = lab.stop()
    assert rc == 0, out + err
    # position mode (the autopilot's own position loop, at PX4's default gains: MPC_XY_P
    # 0.95, MPC_XY_VEL_P_ACC 1.8, softer than the station's law) on 30 Hz estimates: the
    # simulator flies neither, so the bound is absolute (measured 0.063 m)
    rms = compute_metrics(read_log(tmp_path / "log"), position="meas")["formation"]["rms_error_m"]
    assert rms < 0.09, rms
    m = meta(tmp_path)
    assert m["position_source"] == "autopilot estimate (LOCAL_POSITION_NED)"
    assert m["min_separation_m"] == pytest.approx(0.6 * 0.8 + 0.4)  # a margin for two estimates
    assert "positions are the autopilots' own estimates" in out
    # the vehicles' own estimates are the mocap here: nothing is echoed back as vision
    for name in ("leader", "follower1"):
        assert meta(tmp_path)["messages_sent"][name]["vision"] == 0 and received(lab_out, name)[1] == 0


@group_c
def test_ardupilot_attitude_on_serial_ports(tmp_path, sim_faults):
    with Lab("--serial", "--autopilot", "ardupilot", scen=FAULTS) as lab:
        assert lab.link("leader").startswith("serial:/dev/") and lab.link("leader").endswith(":57600")
        rc, out, err = Flight(lab, tmp_path / "log", "--autopilot", "ardupilot", scen=FAULTS).finish()
        lab_out = lab.stop()
    # GUIDED_NOGPS confirmed by the ArduPilot heartbeat's custom mode, thrust as thrust
    # (GUID_OPTIONS = 8, the lab guide's) scaled by the learned MOT_THST_HOVER; the vision
    # relay shares the serial line with the station
    clean_flight(tmp_path, rc, out, err, lab_out)
    within_twice(tmp_path, sim_faults)
    m = meta(tmp_path)
    assert m["command_mode"] == {"leader": "GUIDED_NOGPS", "follower1": "GUIDED_NOGPS"}
    assert m["failsafe_params"]["leader"]["GUID_OPTIONS"] == 8.0
    for name in ("leader", "follower1"):
        assert received(lab_out, name)[1] == m["messages_sent"][name]["vision"] > 100


@group_a
@pytest.mark.parametrize("command", ["position", "acceleration"])
def test_ardupilot_guided_takes_off_by_command_then_takes_targets(
    tmp_path, command, sim_faults, sim_faults_apm
):
    # ArduCopter's GUIDED: a landed copter ignores targets until MAV_CMD_NAV_TAKEOFF; the
    # station sends it when the take-off phase begins, and targets from the join on.
    # Position mode with ArduCopter's own default attitude gain (ATC_ANG_RLL_P = 4.5)
    default_gains = command == "position"
    rc, out, err, lab_out = fly_in_lab(
        tmp_path,
        ("--autopilot", "ardupilot"),
        ("--autopilot", "ardupilot", "--command", command),
        scen=FAULTS,
        matched_gains=not default_gains,
    )
    clean_flight(tmp_path, rc, out, err, lab_out)
    within_twice(tmp_path, sim_faults_apm if default_gains else sim_faults)
    ev = events(tmp_path)
    for name in ("leader", "follower1"):
        assert [e[3] for e in ev if e[1] == name and e[2] == "autopilot_takeoff"] == ["accepted"]
        assert f"{name}: take-off to 1.00 m" in lab_out and f"{name}: take-off complete" in lab_out
        assert "targets ignored" not in lab_out  # none came before the take-off was over
    assert meta(tmp_path)["command_mode"]["leader"] == "GUIDED"


@group_a
def test_flight_through_radios_with_latency_and_loss(tmp_path, sim_faults):
    rc, out, err, lab_out = fly_in_lab(tmp_path, ("--radio", "57600,10,0.02"), scen=FAULTS)
    clean_flight(tmp_path, rc, out, err, lab_out)
    for name in ("leader", "follower1"):
        sent = meta(tmp_path)["messages_sent"][name]
        got, vision = received(lab_out, name)
        assert 0.9 * sent["setpoint"] < got < sent["setpoint"]  # 2 % of the radio's packets lost
        assert 0.9 * sent["vision"] < vision < sent["vision"]  # (and some queued): the relay's too
    within_twice(tmp_path, sim_faults, slack_m=0.03)  # the radio's own latency and queueing on top


@group_c
def test_px4_ports_and_acceleration_commands_without_vision_forwarding(tmp_path, sim_faults):
    # PX4 SITL's layout: each vehicle listens on 14580+N and sends to 14540+N, where the
    # station listens (udpin:); no vision: the vehicles have a position estimate of their own
    base = free_udp_base(2)
    with Lab("--px4-ports", "--mavlink-base-port", str(base), "--estimator", "onboard", scen=FAULTS) as lab:
        assert lab.link("leader") == f"udpin:127.0.0.1:{base}"
        assert lab.link("follower1") == f"udpin:127.0.0.1:{base + 1}"
        fl = Flight(lab, tmp_path / "log", "--command", "acceleration", "--vision-rate", "0", scen=FAULTS)
        rc, out, err = fl.finish()
        lab_out = lab.stop()
    clean_flight(tmp_path, rc, out, err, lab_out)
    assert meta(tmp_path)["messages_sent"]["leader"]["vision"] == 0
    assert meta(tmp_path)["vision_relayed"] is False
    for name in ("leader", "follower1"):
        assert received(lab_out, name)[1] == 0
    within_twice(tmp_path, sim_faults)


@group_b
def test_px4_ports_with_vision_relayed_to_a_listening_station(tmp_path):
    # the station listens (udpin:) and learns each vehicle's address from its first
    # datagram; the mocap reader's relay is told it, and the vehicles, whose only position
    # source is vision, arm on what it sends
    base = free_udp_base(2)
    with Lab("--px4-ports", "--mavlink-base-port", str(base), scen=FAULTS) as lab:
        fl = Flight(lab, tmp_path / "log", "--command", "position", scen=FAULTS)
        rc, out, err = fl.finish()
        lab_out = lab.stop()
    clean_flight(tmp_path, rc, out, err, lab_out)
    m = meta(tmp_path)
    assert m["vision_relayed"] is True
    for name in ("leader", "follower1"):
        sent = m["messages_sent"][name]["vision"]
        assert received(lab_out, name)[1] == sent and sent > 0.9 * 30 * (m["preflight_s"] + m["flight_s"])


@group_c
def test_malformed_mavlink_both_ways_is_ignored(tmp_path, sim_faults):
    # the lab's leader sends 3 s of malformed MAVLink to the station in formation, and
    # random bytes and truncated frames go to both vehicles' ports for the whole flight
    done = threading.Event()
    with Lab("--fault", "garbage:leader:5.5", scen=FAULTS) as lab:
        ports = [int(lab.link(n).rsplit(":", 1)[1]) for n in ("leader", "follower1")]
        fl = Flight(lab, tmp_path / "log", scen=FAULTS)

        def spray() -> None:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            rng = np.random.default_rng(0)
            while not done.is_set():
                for port in ports:
                    junk = rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
                    s.sendto(junk, ("127.0.0.1", port))
                    s.sendto(bytes([0xFD, 9, 0, 0, 0, 1, 1, 0, 0]), ("127.0.0.1", port))
                done.wait(0.05)  # 20 junk datagrams a second per port, for the whole flight

        th = threading.Thread(target=spray, daemon=True)
        th.start()
        try:
            rc, out, err = fl.finish()
        finally:
            done.set()
            th.join(timeout=10)
        lab_out = lab.stop()
    assert "leader: sending malformed MAVLink" in lab_out
    assert rc == 0, out + err
    assert "flight completed" in out and "malformed frames" in out
    for name in ("leader", "follower1"):
        assert phases(events(tmp_path), name)[-1] == "landed"
        bad = re.search(rf"{name}: received \d+ setpoints, \d+ vision estimates, (\d+) malformed", lab_out)
        assert bad and int(bad[1]) > 100  # what the vehicles were sprayed with was counted
    stats = meta(tmp_path)["link_stats"]["leader"]
    assert stats["malformed"] > 100 and stats["foreign"] > 20  # 3 s of it, all of it counted
    # a vehicle's stream parser (as PX4's mavlink_parse_char and pymavlink's) loses the good
    # message after a truncated frame: about 40 % of the setpoints here. The formation holds.
    m = compute_metrics(read_log(tmp_path / "log"), position="meas")
    assert m["formation"]["rms_error_m"] < max(4 * sim_faults["formation"]["rms_error_m"], 0.06)
    assert m["formation"]["min_separation_m"] > 0.8


# ---- faults in flight ----------------------------------------------------------------------


@group_b
def test_one_body_loses_mocap(tmp_path):
    rc, out, err, lab_out = fly_in_lab(tmp_path, ("--fault", "mocap-stop:follower1:5.5"), scen=FAULTS)
    assert rc == 1
    ev = events(tmp_path)
    lost = [e for e in ev if e[2] == "mocap_lost"]
    assert lost and lost[0][1] == "follower1"
    assert any(e[1] == "leader" and e[2] == "land" and "follower1 lost mocap" in str(e[3]) for e in ev)
    assert phases(ev, "leader")[-1] == "landed"
    assert "follower1: land command" in lab_out and "follower1: landed, disarmed" in lab_out


@group_b
def test_station_side_link_loss(tmp_path):
    rc, out, err, lab_out = fly_in_lab(tmp_path, ("--fault", "link-stop:follower1:5.5"), scen=FAULTS)
    assert rc == 1, out + err
    assert "follower1: link silent" in lab_out
    ev = events(tmp_path)
    lost = [e for e in ev if e[2] == "link_lost"]
    assert [e[1] for e in lost] == ["follower1"]
    # (if not: what landed the leader first is in the events, e.g. a mocap pause on a starved
    # machine longer than the flights' mocap timeout, tests/lab.py)
    assert any(e[1] == "leader" and e[2] == "land" and "follower1 lost its link" in str(e[3]) for e in ev), [
        e for e in ev if e[2] != "phase" or e[3] in ("land", "landed")
    ]
    assert phases(ev, "leader")[-1] == "landed" and disarmed(lab_out, "leader")
    # the silent vehicle's own setpoint-loss failsafe landed it
    assert "follower1: failsafe land (setpoints lost)" in lab_out
    assert "follower1: landed, disarmed" in lab_out
    assert not [e for e in ev if e[2] == "disarm_unconfirmed"]  # a silent link is not waited for


@group_b
def test_landed_but_still_armed(tmp_path):
    # the leader's land detector never agrees it has landed (ArduCopter after an attitude
    # landing, measured: 11-16 s): the station never disarms on mocap alone, and ends the
    # flight as not completed after DISARM_TIMEOUT_S, naming what the detector says
    rc, out, err, lab_out = fly_in_lab(tmp_path, ("--fault", "disarm-refused:leader:1"), scen=FAULTS)
    assert rc == 1, out + err
    assert "flight completed" not in out
    assert "leader did not confirm disarming (its land detector: landing)" in out, out
    ev = events(tmp_path)
    assert [e[1] for e in ev if e[2] == "disarm_unconfirmed"] == ["leader"]
    assert ("follower1", "disarmed", "by the station") in [(e[1], e[2], e[3]) for e in ev]
    # its LAND was asked (at the floor), so the relay goes on landing it after the station
    assert any(e[1] == "leader" and e[2] == "autopilot_land" for e in ev)
    assert disarmed(lab_out, "follower1") and not disarmed(lab_out, "leader")


@group_c
def test_refused_arm_aborts_before_takeoff(tmp_path):
    rc, out, err, lab_out = fly_in_lab(
        tmp_path,
        ("--fault", "arm-refused:leader:0", "--autopilot", "ardupilot"),
        ("--autopilot", "ardupilot"),
        scen=FAULTS,
    )
    assert rc == 1, out + err
    assert "aborted: leader's arm FAILED: PreArm: refused (fault) (6 times)" in out
    ev = events(tmp_path)
    assert [e[3] for e in ev if e[1] == "leader" and e[2] == "refused"] == [
        "arm FAILED: PreArm: refused (fault)"
    ]
    # the schedule waited for the leader's arm: nobody took off, the follower was landed
    # (disarmed) on its pad
    holds = [e[3] for e in ev if e[2] == "hold_for_arming"]  # who was not confirmed yet, then
    assert len(holds) == 1 and "leader" in holds[0].split(", ")
    assert "takeoff" not in phases(ev, "leader") and "takeoff" not in phases(ev, "follower1")
    assert phases(ev, "follower1")[-1] == "landed" and disarmed(lab_out, "follower1")
    assert "leader: armed" not in lab_out


@group_a
def test_a_vehicle_stuck_on_its_pad_aborts_the_flight(tmp_path):
    # the follower cannot leave the floor (tethered): the schedule waits at the end of the
    # take-off (an autopilot's own take-off takes its time), then the station says so
    # instead of "flight completed", everyone lands, and fly exits non-zero
    rc, out, err, lab_out = fly_in_lab(tmp_path, ("--fault", "stuck:follower1:0"), scen=FAULTS)
    assert rc == 1, out + err
    assert "flight completed" not in out
    got = re.search(
        r"aborted: follower1 did not reach its take-off height 1.00 m: at (-?[\d.]+) m after 8 s of waiting",
        out,
    )
    assert got and float(got[1]) < 0.5, out  # held near the floor (a strap of 5 cm, and bounces)
    ev = events(tmp_path)
    assert [e[3] for e in ev if e[2] == "hold_for_takeoff"] == ["follower1"]
    assert [(e[1], e[2]) for e in ev if e[2] == "no_progress"] == [("follower1", "no_progress")]
    for name in ("leader", "follower1"):
        assert phases(ev, name)[-1] == "landed" and disarmed(lab_out, name)


@group_c
@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_station_killed_vehicles_land_in_place(tmp_path, dialect):
    # real time: with the station killed only the lab and the relay are left, on the wall clock
    with Lab("--autopilot", dialect, scen=FAULTS, lockstep=False) as lab:
        fl = Flight(lab, tmp_path / "log", "--autopilot", dialect, scen=FAULTS)
        t_form = fl.wait_event("leader", "phase", "formation")[0]
        fl.signal(signal.SIGKILL)
        fl.finish()
        # no station: the mocap reader's vision relay lands each vehicle at once, where it is,
        # and goes on sending vision until it is disarmed (else its landing is "blind"):
        # ArduPilot by its own LAND, PX4 flown down slowly by position targets first
        # (its AUTO.LAND touches down at 0.35-0.38 m/s), then AUTO.LAND on the floor
        for name in ("leader", "follower1"):
            lab.wait_for(f"{name}: landed, disarmed")
        assert "blind" not in lab.output and "failsafe" not in lab.output  # no firmware timeout
        port = lab.mocap.split("?")[0].rsplit(":", 1)[1]
        wait_until(lambda: not relay_processes(port), 120.0, "the vision relay to end")
        lab_out = lab.stop()
    log = read_log(tmp_path / "log")  # readable up to the last flush
    assert log.t[-1] >= t_form - 1.0 and np.all(np.isfinite(log.data))
    xy = r"at \(([-\d.]+), ([-\d.]+)\) m"
    for name in ("leader", "follower1"):
        last = log.position(name)[-1, :2]  # the station's last record (flushed each second)
        down = re.search(rf"{name}: landed, disarmed {xy}", lab_out)
        end = np.array([float(down[1]), float(down[2])])
        # within half a metre of where it was (formation speed 0.5 m/s, and up to a second
        # between the last flushed record and the kill)
        assert np.hypot(*(end - last)) < 0.8, (name, last, end)
        # slowly: ArduCopter's LAND at LAND_SPEED (30 cm/s), PX4 flown down at 0.15 m/s
        assert touchdowns(lab_out, name)[-1] <= 0.3 + 1e-6, touchdowns(lab_out, name)


def relay_processes(mocap_port: str) -> list[int]:
    """Pids of mocap reader processes (the vision relay) reading from the lab's NatNet port."""
    from pathlib import Path

    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if "formflight.interfaces.mocap.lab" in cmd and f'"port_command": "{mocap_port}"' in cmd:
            out.append(int(d.name))
    return out


@group_b
def test_estop_lands_all(tmp_path):
    # real time: the operator's Ctrl-C comes on the wall clock, at a moment the test picks by
    # watching the flight's events; in lockstep the flight would run on past it
    with Lab(scen=FAULTS, lockstep=False) as lab:
        fl = Flight(lab, tmp_path / "log", scen=FAULTS)
        fl.wait_event("leader", "phase", "formation")
        fl.signal(signal.SIGINT)
        rc, out, err = fl.finish()
        lab_out = lab.stop()
    assert rc == 1, out + err
    ev = events(tmp_path)
    lands = {e[1] for e in ev if e[2] == "land" and "e-stop" in str(e[3])}
    assert lands == {"leader", "follower1"}
    assert not [e for e in ev if e[2] == "kill"]
    for name in ("leader", "follower1"):
        assert phases(ev, name)[-1] == "landed" and disarmed(lab_out, name)


@group_b
def test_second_estop_kills(tmp_path):
    # real time: the second Ctrl-C must come while the vehicles are still in the air (as
    # test_estop_lands_all)
    with Lab(scen=FAULTS, lockstep=False) as lab:
        fl = Flight(lab, tmp_path / "log", scen=FAULTS)
        fl.wait_event("leader", "phase", "formation")
        fl.signal(signal.SIGINT)
        fl.wait_event("follower1", "land", "e-stop")
        fl.signal(signal.SIGINT)
        fl.finish()
        # the motors stopped: each vehicle was force-disarmed (in the air)
        lab.wait_for("leader: force-disarmed")
        lab.wait_for("follower1: force-disarmed")
    ev = events(tmp_path)
    assert {e[1] for e in ev if e[2] == "kill"} == {"leader", "follower1"}


@group_c
def test_drift_out_of_the_geofence_in_flight_lands(tmp_path):
    rc, out, err, lab_out = fly_in_lab(tmp_path, ("--fault", "push:leader:5.5"), scen=FAULTS)
    assert "leader: pushed" in lab_out
    assert rc == 1
    ev = events(tmp_path)
    acts = [e for e in ev if e[1] == "leader" and e[2] in ("land", "kill")]
    # the first action is the geofence's landing, inside the arena (the fence is 0.15 m in)
    assert acts and acts[0][2] == "land" and "geofence at" in acts[0][3], acts
    x = float(re.search(r"geofence at \(([-\d.]+),", acts[0][3])[1])
    assert 2.35 - 0.05 < x <= 2.5
    assert any(e[1] == "follower1" and e[2] == "land" and "leader" in str(e[3]) for e in ev)


@group_c
def test_an_estimate_that_jumps_away_from_mocap_lands(tmp_path):
    rc, out, err, lab_out = fly_in_lab(tmp_path, ("--fault", "estimate-jump:leader:5.5"), scen=FAULTS)
    assert rc == 1, out + err
    ev = events(tmp_path)
    lands = [e for e in ev if e[1] == "leader" and e[2] == "land"]
    assert lands and "leader's own position estimate" in lands[0][3] and "is 1.00 m from mocap" in lands[0][3]
    assert any(e[1] == "follower1" and e[2] == "land" and "leader landing" in e[3] for e in ev)
    assert not [e for e in ev if e[2] == "kill"]
    for name in ("leader", "follower1"):
        assert phases(ev, name)[-1] == "landed" and disarmed(lab_out, name)


@group_b
def test_separation_violated_lands_all(tmp_path):
    rc, out, err, lab_out = fly_in_lab(tmp_path, ("--fault", "collide:follower1:5.5"), scen=FAULTS)
    assert "follower1: pushed toward leader" in lab_out
    assert rc == 1 and "separation" in out
    ev = events(tmp_path)
    lands = {e[1] for e in ev if e[2] == "land" and "separation leader-follower1" in str(e[3])}
    assert lands == {"leader", "follower1"}, (ev, out, lab_out)
    assert not [e for e in ev if e[2] == "kill"]
    for name in ("leader", "follower1"):
        assert phases(ev, name)[-1] == "landed"
        assert disarmed(lab_out, name)


@group_a
def test_nan_and_jumping_mocap_poses(tmp_path):
    # follower1 is streamed as NaN; half a second later the leader's pose jumps 2 m. At a
    # timeout of 0.3 s (the flights' usual one is longer): 0.44 s after the last accepted
    # pose a 2 m jump is within what 2 g could do (interfaces/mocap/plausibility.py), so a
    # longer wait accepts the jumped pose before it would call the leader lost
    rc, out, err, lab_out = fly_in_lab(
        tmp_path,
        ("--fault", "mocap-nan:follower1:5.5", "--fault", "mocap-jump:leader:6"),
        ("--mocap-timeout", "0.3"),
        scen=FAULTS,
    )
    assert rc == 1 and "Traceback" not in err
    ev = events(tmp_path)
    lost = {e[1]: str(e[3]) for e in ev if e[2] == "mocap_lost"}
    assert "non-finite pose" in lost["follower1"]
    assert "jump of" in lost["leader"]
    assert not [e for e in ev if e[2] == "kill"]  # no action taken on a pose that was rejected
    # each lost vehicle was landed by its own autopilot (LAND), and disarmed on the floor
    assert "follower1: landed, disarmed" in lab_out and "leader: landed, disarmed" in lab_out
    log = read_log(tmp_path / "log")
    assert np.all(np.isfinite(log.data))  # nothing non-finite reached the estimator or the log


# ---- refused before take-off ----------------------------------------------------------------


@group_a
def test_refusals_before_takeoff(tmp_path):
    with Lab(scen=FAULTS) as lab:

        def fly(*extra, vehicle_args=None, mocap=None, scen=FAULTS):
            return Flight(
                lab, tmp_path / "log", *extra, scen=scen, vehicle_args=vehicle_args, mocap=mocap
            ).finish()

        rc, out, err = fly("--geofence-margin", "1.6")
        assert rc == 2 and "refused before take-off" in err and "geofence" in err and "Traceback" not in err
        dead = ["--vehicle", "leader=" + lab.link("leader"), "--vehicle", "follower1=udp:127.0.0.1:9"]
        rc, out, err = fly("--preflight-timeout", "3", vehicle_args=dead)  # nobody on port 9
        assert rc == 2 and "no heartbeat from follower1" in err and "Traceback" not in err
        scen = write_scenario(tmp_path, {"followers[0].name": "ghost"}, "ghost", base=FAULTS)
        links = ["--vehicle", "leader=" + lab.link("leader"), "--vehicle", "ghost=" + lab.link("follower1")]
        rc, out, err = fly("--preflight-timeout", "3", vehicle_args=links, scen=scen)
        assert rc == 2 and "mocap too slow or missing: ghost" in err
        rc, out, err = fly(
            "--preflight-timeout", "3", vehicle_args=["--vehicle", "leader=" + lab.link("leader")]
        )
        assert rc == 2 and "missing ['follower1']" in err
        # the station expects follower1 on another pad than the one it stands on
        moved = write_scenario(tmp_path, {"followers[0].pad_m": [0.0, -1.6]}, "moved", base=FAULTS)
        rc, out, err = fly(scen=moved)
        assert rc == 2 and "refused before take-off: follower1 is at (" in err
        assert "not on its pad (0.00, -1.60) m" in err and "leader" not in err
        # a plan allowed to cross (through the leader) is flown only with the avoidance filter
        cross = {
            "formation": {
                "geometry": "world",
                "planned_separation": "allow",
                "changes": [{"t_s": 0.5, "offsets_m": [[0.0, -1.0]], "transition_s": 3.0}],
            },
            "followers": [{"name": "follower1", "offset_m": [0.0, 1.0]}],
        }
        rc, out, err = fly(scen=write_scenario(tmp_path, cross, "cross", base=FAULTS))
        assert rc == 2 and "the planned references of leader-follower1 come 0.00 m apart" in err
        assert 'control.avoidance is "off"' in err and "Traceback" not in err
        # a mocap server that never answers: motioncapture blocks forever in connect(), in
        # its own process, so the station still times out, says so and exits
        rc, out, err = fly("--preflight-timeout", "3", mocap="optitrack://127.0.0.1:9?interface=127.0.0.1")
        assert rc == 2 and "no answer from the mocap server" in err and "Traceback" not in err
        lab_out = lab.stop()
    assert "armed" not in lab_out.replace("disarmed", "")  # nothing was ever armed


@group_b
def test_unsafe_failsafe_parameters_are_refused(tmp_path):
    # the firmware's defaults: ArduPilot's GCS failsafe is off (FS_GCS_ENABLE = 0)
    with Lab("--autopilot", "ardupilot", "--param", "FS_GCS_ENABLE=1", scen=FAULTS, lab_params=False) as lab:
        rc, out, err = Flight(lab, tmp_path / "log", "--autopilot", "ardupilot", scen=FAULTS).finish()
        assert rc == 2 and "refused before take-off: unsafe failsafe parameters" in err
        assert "leader: FS_GCS_ENABLE = 1 (RTL): RTL climbs to RTL_ALT = 15 m, above the 2.7 m ceiling" in err
        assert "set FS_GCS_ENABLE = 5 (Land)" in err and "follower1: FS_GCS_ENABLE = 1" in err
        assert "Traceback" not in err
        lab_out = lab.stop()
    assert "armed" not in lab_out.replace("disarmed", "")  # nothing was ever armed


@group_c
def test_a_vehicle_that_streams_nothing_is_refused(tmp_path):
    with Lab("--autopilot", "ardupilot", "--fault", "no-streams:follower1:0", scen=FAULTS) as lab:
        fl = Flight(
            lab, tmp_path / "log", "--autopilot", "ardupilot", "--preflight-timeout", "4", scen=FAULTS
        )
        rc, out, err = fl.finish()
    assert rc == 2 and "refused before take-off" in err and "Traceback" not in err
    assert "follower1: LOCAL_POSITION_NED at 0 Hz, at least 10 Hz needed (asked 50 Hz with " in err
    assert "MAV_CMD_SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM; ArduPilot: set SR0_POSITION" in err
    assert "follower1: ATTITUDE at 0 Hz" in err and "leader: LOCAL_POSITION_NED" not in err


@group_a
def test_over_budget_radio_is_refused(tmp_path):
    scen = write_scenario(tmp_path, {"link.rate_hz": 100.0}, "fast_link", base=FAULTS)
    with Lab("--radio", "57600,10,0.0", scen=scen) as lab:
        assert "?baud=57600" in lab.link("leader")
        rc, out, err = Flight(lab, tmp_path / "log", scen=scen).finish()
        assert rc == 2 and "refused before take-off" in err and "5760 B/s" in err and "needs 6561 B/s" in err
        # the mocap forwarding rate counts: 100 x 51 B + 10 x 48 B + 21 B
        rc, out, err = Flight(lab, tmp_path / "log", "--vision-rate", "10", scen=scen).finish()
        assert rc == 2 and "needs 5601 B/s" in err and "10 Hz VISION_POSITION_ESTIMATE" in err
