"""One object per autopilot dialect (link/dialect.py, px4.py, ardupilot.py, registry.py): the
registry, each dialect's answers, and a third dialect, defined here, that drives a
MavlinkVehicle and the vision relay without any other code knowing it."""

import math
import re
import select
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from formflight.errors import UserError
from formflight.interfaces.link import failsafe, registry, tuning
from formflight.interfaces.link import params as param_codec
from formflight.interfaces.link.dialect import Command, Dialect, Mode
from formflight.interfaces.link.mavlink import (
    APM_STREAMS,
    PX4_AUTO_LAND,
    PX4_AUTO_MISSION,
    MavlinkVehicle,
    mavutil,
)
from formflight.interfaces.link.registry import DIALECTS, get_dialect

SRC = Path(__file__).resolve().parents[1] / "src" / "formflight"
PX4, APM = get_dialect("px4"), get_dialect("ardupilot")


# ---- the registry --------------------------------------------------------------------


def test_the_registry_names_every_dialect_and_refuses_others():
    assert registry.dialect_names() == ("px4", "ardupilot")
    assert all(d.name == n and isinstance(d, Dialect) for n, d in DIALECTS.items())
    assert get_dialect(PX4) is PX4  # an object is its own dialect
    for bad in ("nope", "PX4", ""):
        with pytest.raises(UserError, match=rf"autopilot = {re.escape(repr(bad))}: allowed px4, ardupilot"):
            get_dialect(bad)
    with pytest.raises(UserError, match="allowed px4, ardupilot"):
        MavlinkVehicle("leader", "udp:127.0.0.1:9", dialect="nope")


def test_no_dialect_is_tested_by_name_outside_the_dialect_modules():
    """Differences live in the dialect objects: no ``dialect ==`` (or ``== "px4"``) test in
    the package except the emulator's own registry, the CLI and the station (the lead's)."""
    pattern = re.compile(r'dialect\s*[!=]=|[!=]=\s*"(px4|ardupilot)"|"(px4|ardupilot)"\s+(not\s+)?in\b')
    allowed = {"cli.py", "worlds/station.py", "interfaces/link/px4.py", "interfaces/link/ardupilot.py"}
    found = [
        f"{p.relative_to(SRC)}:{i}"
        for p in sorted(SRC.rglob("*.py"))
        if not str(p.relative_to(SRC)).startswith("worlds/sitl/") and str(p.relative_to(SRC)) not in allowed
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not found


# ---- each dialect's answers ------------------------------------------------------------


def test_modes_per_command():
    assert [PX4.mode_name(c) for c in ("attitude", "acceleration", "position")] == ["OFFBOARD"] * 3
    assert [APM.mode_name(c) for c in ("attitude", "acceleration", "position")] == [
        "GUIDED_NOGPS",
        "GUIDED",
        "GUIDED",
    ]
    offboard = PX4.command_mode("attitude")
    assert offboard.shown_by(6 << 16) and offboard.shown_by((6 << 16) | (3 << 24))  # any sub mode
    assert not offboard.shown_by(PX4_AUTO_LAND)
    assert PX4.land_mode.shown_by(PX4_AUTO_LAND) and PX4.mission_mode.shown_by(PX4_AUTO_MISSION)
    assert APM.land_mode.shown_by(9) and APM.mission_mode.shown_by(3) and not APM.land_mode.shown_by(4)
    assert APM.command_mode("attitude").shown_by(20) and APM.command_mode("position").shown_by(4)
    # how they are asked: MAV_CMD_DO_SET_MODE (custom), then MAV_CMD_NAV_LAND for a landing
    assert PX4.land_commands() == [Command(176, (1.0, 4.0, 6.0), "mode LAND"), Command(21, (), "land")]
    assert APM.land_commands() == [Command(176, (1.0, 9.0, 0.0), "mode LAND"), Command(21, (), "land")]
    assert PX4.mode_commands(PX4.mission_mode) == [Command(176, (1.0, 4.0, 4.0), "mode MISSION")]
    assert APM.mode_commands(APM.command_mode("position")) == [Command(176, (1.0, 4.0, 0.0), "mode GUIDED")]
    for d in (PX4, APM):
        assert d.arm_command(True) == Command(400, (1.0,), "arm")
        assert d.arm_command(False) == Command(400, (0.0,), "disarm")
        assert d.kill_command() == Command(400, (0.0, 21196.0), "force-disarm")
        take = d.takeoff_command(0.8)
        assert take.id == 22 and take.params[6] == 0.8 and take.what == "take-off"


def test_streams_takeoff_landing_and_setpoints():
    assert (PX4.attitude_message, APM.attitude_message) == ("ATTITUDE_QUATERNION", "ATTITUDE")
    assert (PX4.stream_fallback, APM.stream_fallback) == (False, True)
    assert dict(APM.data_streams) == APM_STREAMS and not PX4.data_streams
    assert (PX4.streams_before_offboard, APM.streams_before_offboard) == (True, False)
    assert (PX4.lands_gently, APM.lands_gently) == (False, True)
    assert (PX4.descends_by_position, APM.descends_by_position) == (True, False)
    assert PX4.relay_position_mode is None and APM.relay_position_mode is None
    assert (PX4.params_bytewise, APM.params_bytewise) == (True, False)
    assert param_codec.DIALECT_BYTEWISE == {"px4": True, "ardupilot": False}
    assert [APM.flies_own_takeoff(c) for c in ("attitude", "acceleration", "position")] == [False, True, True]
    assert not any(PX4.flies_own_takeoff(c) for c in ("attitude", "acceleration", "position"))
    a, p, v = (0.1, -0.2, 0.3), (1.0, 2.0, -1.5), (0.5, 0.0, 0.0)
    assert PX4.acceleration_target(a, p, v) == (2111, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), a)
    assert APM.acceleration_target(a, p, v) == (2048, p, v, a)


def test_hints_are_the_stations_texts():
    assert PX4.telemetry_hint("ATTITUDE_QUATERNION", 50.0) == (
        "MAV_CMD_SET_MESSAGE_INTERVAL",
        "PX4: the link's MAVLink instance must stream it (MAV_n_MODE, MAV_n_RATE)",
    )
    assert APM.telemetry_hint("LOCAL_POSITION_NED", 30.0) == (
        "MAV_CMD_SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM",
        "ArduPilot: set SR0_POSITION (SRn_* of the link's serial port n) to 30",
    )
    assert (APM.origin_hint, APM.vision_hint) == (
        ", before EKF3 takes its own",
        "EK3_SRC1_POSXY/POSZ = 6, VISO_TYPE = 1",
    )
    assert (PX4.origin_hint, PX4.vision_hint) == (
        ", and EKF2_HGT_REF = 3 (vision)",
        "EKF2_EV_CTRL, EKF2_HGT_REF = 3 (vision)",
    )


@pytest.mark.parametrize("name", ["px4", "ardupilot"])
def test_parameters_read_and_judged(name):
    d = get_dialect(name)
    assert d.params_needed("attitude", False) == failsafe.PARAMS[name] + tuning.PARAMS[name]
    assert d.params_needed("position", True) == (
        failsafe.PARAMS[name] + tuning.PARAMS[name] + failsafe.HEIGHT_PARAMS[name]
    )
    raw = {**failsafe.DEFAULTS[name], **tuning.DEFAULTS[name]}
    good = {**raw, **failsafe.LAB_VALUES[name], **tuning.LAB_VALUES[name]}
    assert d.failsafe_problems(raw, 2.7) == failsafe.problems(name, raw, 2.7) != []
    assert d.failsafe_problems(good, 2.7) == []
    assert d.height_problems(raw) == failsafe.height_problems(name, raw) != []  # barometric by default
    assert d.tuning_problems(good, "attitude") == [] == tuning.problems(d, good, "attitude")
    assert d.hover_thrust({}) == tuning.hover_thrust(name, {}) == {"px4": 0.5, "ardupilot": 0.35}[name]
    assert d.hover_thrust({d.hover_param: 0.42}) == 0.42
    gain = {"px4": 4.0, "ardupilot": 4.5}[name]
    assert d.attitude_gain(raw) == (gain, gain) and d.default_attitude_gain() == gain
    assert d.gain_advice(raw, gain) == ""
    assert d.gain_advice(raw, 12.0) == tuning.advice(name, raw, 12.0)
    assert f"{d.gain_params[0]} = {gain:g}" in d.gain_advice(raw, 12.0)
    assert f"--firmware {name}" in d.gain_advice(raw, 12.0)


def test_ardupilot_alone_reads_thrust_as_a_climb_rate():
    apm = {**failsafe.DEFAULTS["ardupilot"], **tuning.DEFAULTS["ardupilot"]}
    assert APM.tuning_problems(apm, "attitude")[0].startswith("GUID_OPTIONS = 0: ArduCopter reads")
    assert APM.tuning_problems(apm, "position") == []
    assert PX4.thrust_problems({}, "attitude") == []


# ---- a third dialect, known only to this file -------------------------------------------

TOY_COMMAND = Mode("HOVERBOT", 11, 2, (11 << 8) | 2)
TOY_MISSION, TOY_LAND = Mode("PATROL", 12, 0, 12 << 8), Mode("DESCEND", 13, 0, 13 << 8)
TOY_MASK = 3000  # its acceleration targets' type mask (neither PX4's 2111 nor ArduPilot's 2048)


@dataclass(frozen=True, eq=False)
class Toy(Dialect):
    """A minimal autopilot: its own modes, arming magic, acceleration encoding and parameters."""

    name: str = "toy"
    label: str = "Toy"
    attitude_message: str = "ATTITUDE"
    params_bytewise: bool = True
    mission_mode: Mode = TOY_MISSION
    land_mode: Mode = TOY_LAND
    lands_gently: bool = True
    tuning_params: tuple[str, ...] = ("TOY_HOVER", "TOY_ROLL_P", "TOY_PITCH_P", "TOY_MODE")
    tuning_defaults: dict = field(
        default_factory=lambda: {"TOY_HOVER": 0.4, "TOY_ROLL_P": 6.0, "TOY_PITCH_P": 6.0, "TOY_MODE": 0}
    )
    hover_param: str = "TOY_HOVER"
    gain_params: tuple[str, str] = ("TOY_ROLL_P", "TOY_PITCH_P")

    def command_mode(self, command: str) -> Mode:
        return TOY_COMMAND

    def arm_command(self, on: bool) -> Command:
        return Command(400, (1.0 if on else 0.0, 7.0), "toy arm" if on else "toy disarm")

    def acceleration_target(self, a_ned, p_ned, v_ned):
        return TOY_MASK, p_ned, (0.0, 0.0, 0.0), a_ned


class Clock:
    """A host clock that moves only when told [s]."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def toy(monkeypatch):
    dialect = Toy()
    monkeypatch.setitem(DIALECTS, "toy", dialect)
    return dialect


def _messages(sock: socket.socket, want: str, n: int = 1, timeout_s: float = 30.0) -> list:
    parser = mavutil().mavlink.MAVLink(None)
    got: list = []
    t0 = time.monotonic()
    while len(got) < n and time.monotonic() - t0 < timeout_s:
        data, _ = sock.recvfrom(4096)
        got += [m for m in (parser.parse_buffer(data) or []) if m.get_type() == want]
    return got


def _poll_until(v: MavlinkVehicle, cond, timeout_s: float = 30.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        v.poll()
        if cond():
            return True
        select.select([v.conn.port], [], [], 0.05)  # until the toy autopilot's next datagram
    return False


def test_a_third_dialect_flies_a_vehicle_with_nothing_else_edited(toy):
    mu = mavutil().mavlink
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))  # the toy autopilot, on a free port
    ap.settimeout(30.0)
    clock = Clock()
    v = MavlinkVehicle(
        "leader", f"udp:127.0.0.1:{ap.getsockname()[1]}", "toy", command="acceleration", clock=clock
    )
    mav = mu.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        assert v.dialect is toy and v.mode_name == "HOVERBOT" and v.lands_gently and v.tm.bytewise
        v.heartbeat()
        _, peer = ap.recvfrom(4096)

        def send(msg) -> None:
            ap.sendto(msg.pack(mav), peer)

        send(mu.MAVLink_heartbeat_message(2, 12, 0, TOY_COMMAND.shows, 3, 3))
        assert _poll_until(v, lambda: v.autopilot is not None)
        assert v.in_command_mode() and not v.in_land_mode() and not v.in_mission_mode()
        assert v.tm.t_heartbeat == v.tm.t_rx == 100.0  # stamped by the vehicle's clock
        v.arm(True)
        (arm,) = _messages(ap, "COMMAND_LONG")
        assert (arm.command, arm.param1, arm.param2) == (400, 1.0, 7.0)  # the toy's arming
        v.set_offboard()
        (mode,) = _messages(ap, "COMMAND_LONG")
        assert (mode.command, mode.param1, mode.param2, mode.param3) == (176, 1.0, 11.0, 2.0)
        clock.t = 101.5  # 1.5 s after the vehicle was opened
        v.send_acceleration((0.0, 0.0, 1.0), (1.0, 2.0, 3.0), (0.5, 0.5, 0.5))
        (target,) = _messages(ap, "SET_POSITION_TARGET_LOCAL_NED")
        assert target.type_mask == TOY_MASK and target.time_boot_ms == 1500
        assert (target.x, target.y, target.z) == (2.0, 1.0, -3.0)  # NED, the toy's choice
        assert (target.vx, target.afz) == (0.0, -1.0)
        # its integer parameters come bytewise, as the toy said, until AUTOPILOT_VERSION
        send(mu.MAVLink_param_value_message(b"TOY_MODE", param_codec.encode(5, 6, True), 6, 4, 3))
        send(mu.MAVLink_param_value_message(b"TOY_HOVER", 0.45, 9, 4, 0))
        assert _poll_until(v, lambda: len(v.tm.params) == 2)
        assert v.tm.params["TOY_MODE"] == 5.0 and math.isclose(v.tm.params["TOY_HOVER"], 0.45, rel_tol=1e-6)
        assert v.dialect.hover_thrust(v.tm.params) == pytest.approx(0.45)
        assert v.dialect.tuning_problems(v.tm.params, "acceleration") == [
            "TOY_ROLL_P: not read (no PARAM_VALUE)",
            "TOY_PITCH_P: not read (no PARAM_VALUE)",
        ]
        # its landing: its own LAND mode, accepted by its ACK
        v.land()
        land = _messages(ap, "COMMAND_LONG", 2)
        assert [(m.command, m.param2) for m in land] == [(176, 13.0), (21, 0.0)]
        assert not v.land_accepted()
        send(mu.MAVLink_command_ack_message(176, 0))
        assert _poll_until(v, v.land_accepted)
        send(mu.MAVLink_heartbeat_message(2, 12, 128, 13 << 8, 4, 3))
        assert _poll_until(v, v.in_land_mode)
        assert v.relay_endpoint()["dialect"] == "toy"
    finally:
        v.close()
        ap.close()


def test_a_third_dialect_is_landed_by_the_orphaned_relay(toy):
    from formflight.interfaces.mocap.relay import relay_from_spec

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    link = {
        "fd": tx.fileno(),
        "kind": "udp",
        "dest": list(rx.getsockname()),
        "dialect": "toy",
        "target": [7, 1],
    }
    relay = relay_from_spec(
        {"rate_hz": 30.0, "links": [link], "max_speed_m_s": 12.0, "frame_dt": 0.005}, None
    )
    try:
        for k in range(20):
            relay.frame(0.005 * k, 0, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0))
        relay.orphan()  # not flown down (descends_by_position False): its own LAND at once
        got = _messages(rx, "COMMAND_LONG", 2)
        assert [(m.command, m.param2, m.target_system) for m in got] == [(176, 13.0, 7), (21, 0.0, 7)]
        mav = mavutil().mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
        rx.sendto(mav.heartbeat_encode(2, 12, 128, 13 << 8, 4).pack(mav), tx.getsockname())
        relay.poll_links()
        assert relay.links[0].landing  # its heartbeat shows the toy's LAND
    finally:
        tx.close()
        rx.close()
