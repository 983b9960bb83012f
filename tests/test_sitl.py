"""The simulated autopilot's MAVLink behaviour, in process (no flight needed)."""

import threading
import time

import numpy as np
import pytest

from formflight.clock import Clock, RealClock, make_clock
from formflight.interfaces.link.mavlink import MavlinkVehicle, load_signing_key
from formflight.scenario import load_scenario
from formflight.worlds.sitl import SitlLab

pytestmark = pytest.mark.xdist_group("sitl")  # a lab in this process: one test at a time

#: the clock the tests step the lab with: lockstep with the newest lab (a serial line
#: delivers late, so a serial lab runs on the wall clock)
_clock: list[Clock] = [RealClock()]


def lab(**kw):
    """A lab on ports the system chooses, run in a thread for at most 120 s of its time
    (vehicles with an onboard position estimate unless ``estimator="vision"`` is asked
    for), in lockstep with this test (:func:`wait` steps it) unless it has serial lines."""
    lockstep = not kw.get("serial")
    lab = SitlLab(
        load_scenario("paper"),
        base_port=0,
        mocap_port=0,
        **{"estimator": "onboard", "lockstep": lockstep, **kw},
    )
    th = threading.Thread(target=lab.run, kwargs={"duration_s": 120.0}, daemon=True)
    th.start()
    _clock[0] = make_clock(lab.clock_url) if lockstep else RealClock()
    return lab, th


def _step() -> None:
    """Let 20 ms pass: of the lab's time in lockstep (at once), of the wall's otherwise."""
    clock = _clock[0]
    clock.sleep_until(clock.now() + 0.02)


def wait(cond, timeout=60.0):
    """Step until ``cond`` is true (a generous wall-time timeout: it costs nothing when the
    event comes)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return True
        _step()
    return False


def stream_until(v, send, cond, timeout=60.0):
    """Send a setpoint every 20 ms (``send()``) and poll until ``cond()``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        send()
        v.poll()
        if cond():
            return True
        _step()
    return False


def new_link(*args, **kw) -> MavlinkVehicle:
    """A ground station's link, its stamps on the lab's clock."""
    return MavlinkVehicle(*args, clock=lambda: _clock[0].now(), **kw)


def gs(lab_, i=0, key=None):
    v = new_link(lab_.vehicles[i].name, f"udp:127.0.0.1:{lab_.vehicles[i].port}", signing_key=key)
    assert lab_.vehicles[i].port != 0  # the port the system chose, read back
    v.heartbeat()
    assert wait(lambda: (v.poll(), v.tm.t_heartbeat > 0)[1])
    return v


def test_arm_offboard_refusal_and_takeoff_by_attitude():
    lb, th = lab(params={"COM_OBL_RC_ACT": 4.0})  # offboard loss: Land (the lab guide's value)
    try:
        v = gs(lb)
        v.arm(True)
        assert wait(lambda: (v.poll(), v.tm.armed)[1])
        v.set_offboard()  # no setpoint stream yet: PX4 refuses OFFBOARD (MAV_RESULT_DENIED = 2)
        assert wait(lambda: (v.poll(), any(a == (176, 2) for a in v.tm.acks))[1])
        level = (1.0, 0.0, 0.0, 0.0)
        n0 = lb.vehicles[0].setpoints
        # stream (the lab counts what it received: at least a second of it), then ask again
        assert stream_until(
            v, lambda: v.send_attitude(level, 0.0), lambda: lb.vehicles[0].setpoints > n0 + 60
        )
        v.set_offboard()
        assert wait(lambda: (v.poll(), any(a == (176, 0) for a in v.tm.acks))[1])
        # 56 % of max thrust (1.12 m g): it climbs
        assert stream_until(v, lambda: v.send_attitude(level, 0.56), lambda: v.tm.position[2] > 0.2)
        # the setpoints stop: after COM_OF_LOSS_T the vehicle lands itself and disarms
        assert wait(lambda: (v.poll(), not v.tm.armed)[1])
        assert v.tm.position[2] < 0.05
    finally:
        lb.stop()
        th.join(5)
        lb.close()


def test_position_target_is_tracked_by_the_onboard_loop():
    lb, th = lab()
    try:
        v = gs(lb)
        v.arm(True)
        target = (1.0, 0.0, 1.0)

        def offboard_then_there() -> bool:
            if not any(a == (176, 0) for a in v.tm.acks) and lb.vehicles[0].setpoints > 60:
                v.set_offboard()  # asked again until accepted (after a second of stream)
            return v.tm.position is not None and np.allclose(v.tm.position, target, atol=0.1)

        assert stream_until(v, lambda: v.send_position(target), offboard_then_there)
        # and it stays there (half a second more of telemetry, by the lab's own clock)
        n = lb.vehicles[0].setpoints
        assert stream_until(v, lambda: v.send_position(target), lambda: lb.vehicles[0].setpoints > n + 25)
        assert np.allclose(v.tm.position, target, atol=0.1)
    finally:
        lb.stop()
        th.join(5)
        lb.close()


def test_unsigned_commands_are_ignored_by_a_signing_vehicle(tmp_path):
    keyfile = tmp_path / "key"
    keyfile.write_text("a shared secret\n")
    key = load_signing_key(keyfile)
    lb, th = lab(signing_key=key)
    try:
        plain = gs(lb, key=None)  # signed heartbeats are still readable
        bad0 = lb.vehicles[0].bad_data
        plain.arm(True)
        assert wait(lambda: lb.vehicles[0].bad_data > bad0)  # the arm arrived, and was rejected
        hb = plain.tm.t_heartbeat
        assert wait(lambda: (plain.poll(), plain.tm.t_heartbeat > hb)[1])  # a heartbeat after it
        assert not plain.tm.armed and not lb.vehicles[0].armed
        signed = gs(lb, key=key)
        signed.arm(True)
        assert wait(lambda: (signed.poll(), signed.tm.armed)[1])
    finally:
        lb.stop()
        th.join(5)
        lb.close()


def test_fault_specs_are_checked():
    from formflight.errors import UserError
    from formflight.worlds.sitl import parse_fault

    f = parse_fault("collide:follower1:8.5", ["leader", "follower1"])
    assert (f.kind, f.vehicle, f.seconds) == ("collide", "follower1", 8.5)
    for bad, msg in (
        ("wobble:leader:3", "KIND one of"),
        ("push:ghost:3", "no vehicle 'ghost'"),
        ("push:leader:soon", "SECONDS must be a number"),
        ("push:leader", "KIND:VEHICLE:SECONDS"),
    ):
        with pytest.raises(UserError, match=msg):
            parse_fault(bad, ["leader", "follower1"])


def test_serial_endpoint_answers_like_the_udp_one():

    lab_, th = lab(serial=True)
    try:
        dev = lab_.vehicles[0].conn.device
        assert lab_.endpoints()[0] == f"leader=serial:{dev}:57600"
        v = new_link("leader", f"serial:{dev}:57600")
        v.heartbeat()
        assert wait(lambda: (v.poll(), v.tm.t_heartbeat > 0)[1])
        v.arm(True)
        assert wait(lambda: (v.poll(), (400, 0) in v.tm.acks)[1])  # arm accepted on the pads
    finally:
        lab_.stop()
        th.join(5)
        lab_.close()


@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_takeoff_and_land_commands(dialect):
    lb, th = lab(dialect=dialect)
    try:
        # position commands: ArduPilot's mode is GUIDED (GUIDED_NOGPS takes no take-off)
        url = f"udp:127.0.0.1:{lb.vehicles[0].port}"
        v = new_link(lb.vehicles[0].name, url, dialect=dialect, command="position")
        v.heartbeat()
        assert wait(lambda: (v.poll(), v.tm.t_heartbeat > 0)[1])
        v.request_streams({"LOCAL_POSITION_NED": 50.0})  # ArduPilot streams only when asked
        assert wait(lambda: (v.poll(), v.tm.position is not None)[1])
        v.arm(True)
        assert wait(lambda: (v.poll(), v.tm.armed)[1])
        if dialect == "ardupilot":  # ArduPilot takes off only in GUIDED
            v.takeoff(1.0)
            assert wait(lambda: (v.poll(), (22, 2) in v.tm.acks)[1])  # denied
            v.set_offboard()
            assert wait(lambda: (v.poll(), (176, 0) in v.tm.acks)[1])
        v.takeoff(1.0)
        assert wait(lambda: (v.poll(), (22, 0) in v.tm.acks)[1])
        assert wait(lambda: (v.poll(), abs(v.tm.position[2] - 1.0) < 0.05)[1])
        # no setpoints: an autonomous take-off holds (no offboard failsafe) for longer than
        # the failsafe time, measured on the telemetry's arrival stamps
        t_hold = v.tm.t_position
        failsafe = lb.sc.autopilot.failsafe_s
        assert wait(lambda: (v.poll(), v.tm.t_position - t_hold > failsafe + 0.5)[1])
        assert v.tm.armed and abs(v.tm.position[2] - 1.0) < 0.1
        v.land()
        assert wait(lambda: (v.poll(), not v.tm.armed)[1])  # landed and disarmed
        assert v.tm.position[2] < 0.05
    finally:
        lb.stop()
        th.join(5)
        lb.close()


def test_ardupilot_streams_only_when_asked():
    """ArduPilot sends nothing but HEARTBEAT until a ground station asks (SRn_* default 0);
    SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM each start a stream at the asked rate."""
    lb, th = lab(dialect="ardupilot")
    try:
        v = new_link("leader", f"udp:127.0.0.1:{lb.vehicles[0].port}", dialect="ardupilot")
        v.heartbeat()
        assert wait(lambda: (v.poll(), v.tm.t_heartbeat > 0)[1])
        hb = v.tm.rx_messages
        assert wait(lambda: (v.poll(), v.tm.rx_messages >= hb + 2)[1])  # two more heartbeats
        assert set(v.tm.arrivals) == {"HEARTBEAT"} and lb.vehicles[0].rates == {}
        v.request_streams({"LOCAL_POSITION_NED": 20.0})
        assert wait(lambda: (v.poll(), (511, 0) in v.tm.acks and v.tm.position is not None)[1])
        assert lb.vehicles[0].rates == {"LOCAL_POSITION_NED": 20.0}
        v.request_streams({"ATTITUDE": 25.0}, fallback=True)  # and its SR0_EXTRA1 group
        assert wait(lambda: (v.poll(), "ATTITUDE" in v.tm.arrivals)[1])
        assert lb.vehicles[0].rates["ATTITUDE"] == 25.0
        assert v.tm.quaternion is not None and abs(v.tm.quaternion[0]) > 0.99  # level on the pad
    finally:
        lb.stop()
        th.join(5)
        lb.close()


def test_px4_streams_its_onboard_defaults_and_a_quiet_vehicle_nothing():
    from formflight.worlds.sitl import Fault
    from formflight.worlds.sitl.px4 import Px4

    lb, th = lab(faults=[Fault("no-streams", "follower1", 0.0)])
    try:
        assert (
            lb.vehicles[0].rates == Px4.default_streams and lb.vehicles[0].rates["LOCAL_POSITION_NED"] == 30
        )
        lead = new_link("leader", f"udp:127.0.0.1:{lb.vehicles[0].port}")
        quiet = new_link("follower1", f"udp:127.0.0.1:{lb.vehicles[1].port}")
        for v in (lead, quiet):
            v.heartbeat()
        assert wait(
            lambda: (lead.poll(), {"LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"} <= set(lead.tm.arrivals))[1]
        )
        quiet.request_streams({"LOCAL_POSITION_NED": 50.0})
        assert wait(lambda: (quiet.poll(), quiet.tm.rx_messages >= 3)[1])  # three heartbeats later
        assert set(quiet.tm.arrivals) == {"HEARTBEAT"} and lb.vehicles[1].rates == {}
    finally:
        lb.stop()
        th.join(5)
        lb.close()


# ---- each firmware's behaviour (link/tuning.py, link/failsafe.py, sitl.py's docstrings) ----


def ask_position(v):
    v.request_streams({"LOCAL_POSITION_NED": 50.0})  # ArduPilot streams only when asked
    assert wait(lambda: (v.poll(), v.tm.position is not None)[1])


def link(lb, i=0, dialect="px4", command="attitude"):
    v = new_link(lb.vehicles[i].name, f"udp:127.0.0.1:{lb.vehicles[i].port}", dialect, command=command)
    v.heartbeat()
    assert wait(lambda: (v.poll(), v.tm.t_heartbeat > 0)[1])
    return v


def armed_in_mode(lb, dialect="ardupilot", command="attitude"):
    """A ground-station link to vehicle 0, its position streaming, armed in the command mode."""
    v = link(lb, dialect=dialect, command=command)
    ask_position(v)
    v.arm(True)
    v.set_offboard()
    assert wait(lambda: (v.poll(), v.tm.armed and v.in_command_mode())[1])
    return v


def test_px4_refuses_to_arm_on_vision_only_until_vision_arrives():
    lb, th = lab(estimator="vision")
    try:
        v = link(lb)
        v.arm(True)  # EKF2's only position source is vision, and none has come
        assert wait(lambda: (v.poll(), (400, 1) in v.tm.acks)[1])  # TEMPORARILY_REJECTED
        assert any("Arming denied: Resolve system health failures" in text for _, _, text in v.tm.texts)
        assert not lb.vehicles[0].armed
        pad = (*lb.st.pads[0], 0.0)
        assert stream_until(
            v, lambda: v.send_vision(pad, (1.0, 0, 0, 0), time.monotonic()), lambda: lb.vehicles[0].vision > 5
        )
        v.arm(True)
        assert wait(lambda: (v.poll(), (400, 0) in v.tm.acks and v.tm.armed)[1])
    finally:
        lb.stop()
        th.join(5)
        lb.close()


def test_ardupilot_guided_ignores_targets_on_the_floor_until_a_takeoff_command():
    lb, th = lab(dialect="ardupilot")
    try:
        v = armed_in_mode(lb, command="position")  # GUIDED
        pad = lb.st.pads[0]
        above = (pad[0], pad[1], 1.0)
        assert stream_until(v, lambda: v.send_position(above), lambda: lb.vehicles[0].ignored > 50)
        assert v.tm.position[2] < 0.05  # a landed copter in GUIDED ignores them
        v.takeoff(1.0)
        assert wait(lambda: (v.poll(), (22, 0) in v.tm.acks)[1])
        top = [0.0]

        def there() -> bool:
            v.poll()
            top[0] = max(top[0], v.tm.position[2])
            return abs(v.tm.position[2] - 1.0) < 0.02

        assert wait(there)
        n = v.tm.rx_messages
        assert wait(lambda: (there(), v.tm.rx_messages > n + 100)[1])  # two more seconds of telemetry
        assert top[0] < 1.1 and abs(v.tm.position[2] - 1.0) < 0.05  # no overshoot, holding there
        # now it takes position targets
        aside = (pad[0] + 0.5, pad[1], 1.0)
        assert stream_until(
            v, lambda: v.send_position(aside), lambda: np.allclose(v.tm.position, aside, atol=0.1)
        )
    finally:
        lb.stop()
        th.join(5)
        lb.close()


def test_ardupilot_guided_nogps_ignores_position_targets():
    lb, th = lab(dialect="ardupilot")
    try:
        v = armed_in_mode(lb)
        assert v.tm.custom_mode == 20  # GUIDED_NOGPS
        pad = lb.st.pads[0]
        assert stream_until(
            v, lambda: v.send_position((pad[0], pad[1], 1.0)), lambda: lb.vehicles[0].ignored > 50
        )
        assert v.tm.position[2] < 0.05
    finally:
        lb.stop()
        th.join(5)
        lb.close()


@pytest.mark.parametrize("thrust_as_thrust", [False, True])
def test_ardupilot_attitude_thrust_is_a_climb_rate_unless_guid_options_bit_3(thrust_as_thrust):
    params = {"GUID_OPTIONS": 8.0} if thrust_as_thrust else {}
    lb, th = lab(dialect="ardupilot", params=params, hover_throttle=0.4)
    try:
        v = armed_in_mode(lb)
        v.request_params(["MOT_THST_HOVER"])
        assert wait(lambda: (v.poll(), "MOT_THST_HOVER" in v.tm.params)[1])
        assert v.tm.params["MOT_THST_HOVER"] == pytest.approx(0.4)  # learned: the airframe's own
        level = (1.0, 0.0, 0.0, 0.0)
        if not thrust_as_thrust:
            # 0.7: climb at 0.4 x WPNAV_SPEED_UP = 1 m/s; then 0.5: hold the height
            assert stream_until(v, lambda: v.send_attitude(level, 0.7), lambda: v.tm.position[2] > 0.6)
            assert v.tm.velocity[2] == pytest.approx(1.0, abs=0.15)
            assert stream_until(v, lambda: v.send_attitude(level, 0.5), lambda: abs(v.tm.velocity[2]) < 0.05)
            z = v.tm.position[2]
            n = v.tm.rx_messages
            assert stream_until(v, lambda: v.send_attitude(level, 0.5), lambda: v.tm.rx_messages > n + 50)
            assert abs(v.tm.position[2] - z) < 0.05  # 0.5 holds
        else:
            # 0.5 of full thrust where the airframe hovers at 0.4: 1.25 g up, accelerating
            assert stream_until(v, lambda: v.send_attitude(level, 0.5), lambda: v.tm.position[2] > 0.6)
            assert v.tm.velocity[2] > 1.2
    finally:
        lb.stop()
        th.join(5)
        lb.close()


def test_ardupilot_disarms_itself_after_disarm_delay_on_the_floor():
    lb, th = lab(dialect="ardupilot", params={"DISARM_DELAY": 1.0})
    try:
        v = link(lb, dialect="ardupilot")
        v.arm(True)
        # armed: the firmware accepted the command, after arming (what it recorded: on a busy
        # host its one second on the floor can end before a heartbeat has shown it armed)
        assert wait(lambda: (v.poll(), (400, 0) in v.tm.acks)[1])
        assert wait(lambda: (v.poll(), not lb.vehicles[0].armed)[1])  # nobody took off: it disarmed itself
        hb = v.tm.t_heartbeat
        # and says so in a heartbeat received since (one sent before it may still arrive)
        assert wait(lambda: (v.poll(), v.tm.t_heartbeat > hb and not v.tm.armed)[1])
    finally:
        lb.stop()
        th.join(5)
        lb.close()


@pytest.mark.parametrize("fs_gcs_enable", [5.0, 1.0])
def test_ardupilot_gcs_failsafe_lands_or_climbs_to_rtl_alt(fs_gcs_enable):
    lb, th = lab(dialect="ardupilot", params={"FS_GCS_ENABLE": fs_gcs_enable})
    try:
        v = armed_in_mode(lb, command="position")  # one heartbeat, then none
        v.takeoff(1.0)
        assert wait(lambda: (v.poll(), v.tm.position[2] > 0.5)[1])
        if fs_gcs_enable == 5.0:  # Land, in place
            assert wait(lambda: (v.poll(), lb.vehicles[0].mode == "land")[1])
            assert wait(lambda: (v.poll(), not v.tm.armed)[1]) and v.tm.position[2] < 0.05
        else:  # RTL: up to RTL_ALT = 15 m first, through a 2.7 m ceiling
            assert wait(lambda: (v.poll(), v.tm.position[2] > 2.7)[1])
            assert lb.vehicles[0].mode == "rtl" and lb.vehicles[0].climb_to == 15.0
    finally:
        lb.stop()
        th.join(5)
        lb.close()


def test_px4_lands_blind_when_vision_stops():
    lb, th = lab(estimator="vision")
    try:
        v = link(lb)
        stop = threading.Event()

        sent = [0]

        def vision() -> None:
            while not stop.is_set():
                p = lb.x[0, :3].copy()
                v.send_vision(p, (1.0, 0.0, 0.0, 0.0), time.monotonic())
                sent[0] += 1
                stop.wait(1 / 30)

        sender = threading.Thread(target=vision, daemon=True)
        sender.start()
        assert wait(lambda: lb.vehicles[0].vision > 5)
        v.arm(True)
        assert wait(lambda: (v.poll(), v.tm.armed)[1])
        v.takeoff(1.0)
        assert wait(lambda: (v.poll(), v.tm.position is not None and v.tm.position[2] > 0.9)[1])
        stop.set()
        sender.join(5)
        # every estimate sent has arrived (loopback) before the count is taken: one still in
        # the socket would otherwise arrive after it
        assert wait(lambda: lb.vehicles[0].vision == sent[0])
        n = lb.vehicles[0].vision
        assert not lb.vehicles[0].blind
        v.land()  # from 1 m at MPC_LAND_SPEED = 0.7 m/s: longer than the 1 s vision timeout
        assert wait(lambda: (v.poll(), lb.vehicles[0].mode == "land")[1])
        assert wait(lambda: (v.poll(), not v.tm.armed)[1]) and v.tm.position[2] < 0.05
        assert lb.vehicles[0].blind and lb.vehicles[0].vision == n  # down blind, level
    finally:
        lb.stop()
        th.join(5)
        lb.close()
