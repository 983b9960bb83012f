"""The ground station's safety supervisor and pre-flight checks, in process, on hand-set
state: no flight and no real time (each rule is given the state that must trigger it).

The links point at the discard port (nothing listens there): commands the supervisor
sends (land, kill) go nowhere, and what it decided is read from the station's state and
events."""

import math
from collections import deque

import numpy as np
import pytest

from formflight.command import CMD
from formflight.errors import UserError
from formflight.ground.estimation import CH
from formflight.ground.mission import CS, PH_ARMED, PH_FORMATION, PH_HOLD, PH_LAND
from formflight.interfaces.link import tuning
from formflight.interfaces.link.failsafe import DEFAULTS, LAB_VALUES
from formflight.interfaces.link.mavlink import Telemetry
from formflight.interfaces.link.registry import get_dialect
from formflight.interfaces.mocap.plausibility import implausible
from formflight.interfaces.poses import Pose
from formflight.scenario import load_scenario, with_overrides
from formflight.worlds.station import (
    ESTIMATE_ERROR_M,
    MAX_REFUSALS,
    OPTIONAL_TELEMETRY_HZ,
    GroundStation,
    SafetyConfig,
    Status,
)
from lab import FAULTS, StepClock

T = 10.0  # flight time of the supervised tick [s]


CLOCK = StepClock()  # shared by every station and fake here: one time axis
NAMES = ("leader", "follower1")


def station(tmp_path, sc=None, **safety) -> GroundStation:
    sc = sc or load_scenario(FAULTS)
    links = {n: "udp:127.0.0.1:9" for n in NAMES}
    cfg = SafetyConfig.from_scenario(sc, min_separation_m=0.6 * sc.formation.min_separation_m, **safety)
    gs = GroundStation(sc, "mavlink", links, tmp_path / "log", safety=cfg, live=False, clock=CLOCK)
    # "mavlink" spares the tests a mocap reader process; the rules are checked as with mocap
    # (the margin for estimates has a test of its own)
    gs.safety = cfg
    # airborne in formation, every pose and link fresh, 1.41 m apart
    gs.t0 = CLOCK.now() - T
    now = gs.last_poll = gs.t0 + T  # the links were read this tick
    for r in gs.fleet:
        gs.cs[r.index, CS.PHASE] = PH_FORMATION
        r.accepted = now
        r.link.tm.t_rx = now
    gs.cs[0, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (1.0, 0.0, 1.0)
    gs.cs[1, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (0.0, 1.0, 1.0)
    return gs


def use_links(gs: GroundStation, links: dict) -> None:
    """Fly ``links`` (fakes of ``MavlinkVehicle``) in place of the station's own."""
    for r in gs.fleet:
        r.link = links[r.name]
    gs.vehicles = dict(links)


def status(gs: GroundStation, *wanted: Status) -> set[str]:
    return set(gs.fleet.with_status(*wanted))


def lost(gs: GroundStation) -> set[str]:
    """The vehicles left to their autopilot (mocap or link lost, or taken)."""
    return status(gs, Status.LOST, Status.SILENT, Status.TAKEN)


def confirm(gs: GroundStation, *names: str) -> None:
    """As if telemetry had shown ``names`` armed in the command mode."""
    for n in names:
        gs.fleet.named(n).confirmed = True


def watch_alarms(gs: GroundStation, t: float) -> None:
    for r in gs.fleet:
        gs.commander.alarms(r, t)


def acts(gs: GroundStation) -> dict[str, list[tuple[str, str]]]:
    """Per vehicle, the supervisor's actions (event, cause) in order."""
    out: dict[str, list[tuple[str, str]]] = {n: [] for n in NAMES}
    for _, who, what, why in gs.events:
        out[who].append((what, str(why)))
    return out


def test_a_healthy_formation_is_left_alone(tmp_path):
    gs = station(tmp_path)
    gs.supervisor.supervise(T)
    assert gs.events == [] and list(gs.cs[:, CS.FORCE]) == [-1.0, -1.0]


@pytest.mark.parametrize(
    ("on_loss", "leader_force"), [("land", PH_LAND), ("hold", PH_HOLD), ("continue", -1)]
)
def test_mocap_loss_and_what_the_others_do(tmp_path, on_loss, leader_force):
    gs = station(tmp_path, others_on_loss=on_loss)
    gs.fleet.named("follower1").accepted -= 0.5  # no plausible pose for 0.5 s > 0.1 s
    gs.supervisor.supervise(T)
    a = acts(gs)
    assert a["follower1"][0][0] == "mocap_lost" and "0.50 s without a plausible pose" in a["follower1"][0][1]
    # its LAND: MAV_CMD_DO_SET_MODE to the LAND mode, then MAV_CMD_NAV_LAND
    assert lost(gs) == {"follower1"} and gs.vehicles["follower1"].sent_by_kind["command"] == 2
    assert int(gs.cs[0, CS.FORCE]) == leader_force
    expected = {"land": [("land", "follower1 lost mocap")], "hold": [("hold", "follower1 lost mocap")]}
    assert a["leader"] == expected.get(on_loss, [])
    assert len(a["follower1"]) == 1  # the lost vehicle is left to its autopilot's LAND
    gs.supervisor.supervise(T + 0.005)  # decided once: nothing repeats on the next tick
    assert acts(gs) == a


def test_rejected_poses_are_named_when_a_body_is_lost(tmp_path):
    gs = station(tmp_path)
    gs.fleet.named("leader").accepted -= 0.2
    gs.fleet.named("leader").rejection = "jump of 2.00 m"
    gs.supervisor.supervise(T)
    assert "(poses rejected: jump of 2.00 m)" in acts(gs)["leader"][0][1]
    # the leader's landing lands the follower (its references come from the leader)
    assert acts(gs)["follower1"] == [("land", "leader lost mocap")]


def test_link_loss_on_the_station_side(tmp_path):
    gs = station(tmp_path)
    gs.vehicles["follower1"].tm.t_rx -= 2.0  # 2 s without a valid message > 1.5 s
    gs.supervisor.supervise(T)
    a = acts(gs)
    assert a["follower1"] == [("link_lost", "2.00 s without a message")]
    assert lost(gs) == {"follower1"} and status(gs, Status.SILENT) == {"follower1"}
    assert a["leader"] == [("land", "follower1 lost its link")]


def test_a_stalled_station_does_not_blame_the_links(tmp_path):
    # the station itself was not scheduled for 2 s: the links have not been read since, so
    # their silence says nothing (mocap, drained first, is fresh)
    gs = station(tmp_path)
    gs.last_poll = gs.t0 + T - 2.0
    for name in NAMES:
        gs.vehicles[name].tm.t_rx = gs.last_poll - 0.01
    gs.supervisor.supervise(T)
    assert gs.events == [] and lost(gs) == set()


def test_geofence_lands_and_so_does_the_arena_edge(tmp_path):
    gs = station(tmp_path)
    gs.cs[0, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (2.40, 0.0, 1.0)  # fence at 2.35 m, arena at 2.5 m
    gs.supervisor.supervise(T)
    assert acts(gs)["leader"] == [("land", "geofence at (2.40, 0.00, 1.00) m")]
    assert acts(gs)["follower1"] == [("land", "leader landing (geofence at (2.40, 0.00, 1.00) m)")]
    gs.cs[0, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (2.60, 0.0, 1.0)
    gs.supervisor.supervise(T + 0.005)
    assert (
        not status(gs, Status.KILLED) and int(gs.cs[0, CS.FORCE]) == PH_LAND
    )  # still landing: nothing falls
    gs = station(tmp_path)
    gs.cs[0, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (2.60, 0.0, 1.0)
    gs.supervisor.supervise(T)
    assert acts(gs)["leader"] == [("land", "outside the arena at (2.60, 0.00, 1.00) m")]


def test_the_arena_edge_kills_when_the_scenario_says_so(tmp_path):
    sc = with_overrides(load_scenario(FAULTS), {"arena.exit_action": "kill"})
    gs = station(tmp_path, sc=sc)
    gs.cs[0, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (2.60, 0.0, 1.0)
    gs.supervisor.supervise(T)
    assert acts(gs)["leader"][0] == ("kill", "outside the arena at (2.60, 0.00, 1.00) m")
    assert status(gs, Status.KILLED) == {"leader"} and gs.vehicles["leader"].sent_by_kind["command"] == 1


def test_ceiling_is_part_of_the_fence(tmp_path):
    gs = station(tmp_path)
    gs.cs[1, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (0.0, 1.0, 2.60)  # ceiling fence 2.55 m, arena 2.7 m
    gs.supervisor.supervise(T)
    # 2.60 m is far above the follower's planned 1.0 m too: the geofence and the height
    # ceiling rule both hold; the first in the rule table (the geofence) lands it, once
    assert acts(gs)["follower1"] == [("land", "geofence at (0.00, 1.00, 2.60) m")]
    assert acts(gs)["leader"] == []  # a follower's landing does not land the leader
    gs.supervisor.supervise(T + 0.005)
    assert len(acts(gs)["follower1"]) == 1


def test_separation_lands_everyone(tmp_path):
    gs = station(tmp_path)
    gs.cs[1, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (1.3, 0.0, 1.0)  # 0.30 m from the leader < 0.48 m
    gs.supervisor.supervise(T)
    for name in NAMES:  # the follower's landing is recorded as the leader's, with its cause
        what, why = acts(gs)[name][0]
        assert what == "land" and "separation leader-follower1 0.30 m < 0.48 m" in why
    # a vehicle on the floor (below 0.2 m) is not judged on separation
    gs = station(tmp_path)
    gs.cs[1, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (1.3, 0.0, 0.1)
    gs.supervisor.supervise(T)
    assert gs.events == []


def test_estops_land_then_kill(tmp_path):
    gs = station(tmp_path)
    gs.on_sigint()
    gs.supervisor.supervise(T)
    for name in NAMES:
        assert [(w, "operator e-stop" in why) for w, why in acts(gs)[name]] == [("land", True)]
    assert not status(gs, Status.KILLED)
    gs.on_sigint()
    gs.supervisor.supervise(T + 0.005)
    assert status(gs, Status.KILLED) == set(NAMES)
    assert all(acts(gs)[n][-1] == ("kill", "operator e-stop (second)") for n in NAMES)


def test_fence_and_watchdogs_wait_for_take_off(tmp_path):
    gs = station(tmp_path)
    gs.cs[:, CS.PHASE] = PH_ARMED  # on the pads
    gs.cs[0, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (2.60, 0.0, 0.0)
    gs.fleet.named("leader").accepted -= 5.0
    gs.supervisor.supervise(T)
    assert gs.events == []


def test_preflight_refuses_a_plan_above_the_ceiling(tmp_path):
    sc = with_overrides(load_scenario(FAULTS), {"leader.path.height_m": 2.3})
    gs = station(tmp_path, sc=sc, geofence_margin_m=0.5)
    with pytest.raises(UserError, match=r"flight height above the geofence ceiling 2\.20 m"):
        gs.preflight(timeout_s=1.0)


def test_preflight_refuses_a_plan_outside_the_fence(tmp_path):
    gs = station(tmp_path, geofence_margin_m=1.6)
    with pytest.raises(UserError, match=r"leader's planned path reaches .* outside the geofence x \[-0\.90"):
        gs.preflight(timeout_s=1.0)


class FakeVehicle:
    """A PX4 (or ArduPilot) vehicle whose telemetry (its position as mocap) is set by the
    test; it streams everything the station needs at 50 Hz, and records what it is sent."""

    url, baud = "udp:127.0.0.1:9", None

    def __init__(self, position, name: str = "leader", dialect: str = "px4") -> None:
        self.name, self.dialect = name, get_dialect(dialect)
        self.tm = Telemetry(position=position, quaternion=(1.0, 0.0, 0.0, 0.0))
        # configured as the lab guide says
        self.tm.params = {**DEFAULTS[dialect], **LAB_VALUES[dialect], **tuning.DEFAULTS[dialect]}
        self.tm.params.update(tuning.LAB_VALUES[dialect])
        # its own estimate is the station's mocap here (--mocap mavlink): a height source
        # that does not drift (failsafe.height_problems)
        self.tm.params.update({"EKF2_BARO_CTRL": 0.0} if dialect == "px4" else {"EK3_SRC1_POSZ": 3.0})
        self.tm.capabilities = 16 if dialect == "px4" else 131072  # AUTOPILOT_VERSION has come
        self.autopilot = (1, 1)
        self.requests: list[dict[str, float]] = []
        self.param_requests: list[list[str]] = []
        self.attitudes: list[tuple] = []

    def request_params(self, names) -> None:
        self.param_requests.append(list(names))

    def request_version(self) -> None:
        pass

    def poll(self) -> int:
        now = CLOCK.now()
        self.tm.t_heartbeat = self.tm.t_rx = self.tm.t_position = self.tm.t_position_stamp = now
        for typ in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE", "SYS_STATUS"):
            self.tm.arrivals[typ] = deque(now - 0.02 * k for k in range(50))
        return 1

    def heartbeat(self) -> None:
        pass

    def request_streams(self, rates, fallback=False) -> None:
        self.requests.append(rates)

    def send_attitude(self, q, thrust) -> None:
        self.attitudes.append((tuple(q), thrust))


def test_preflight_refuses_implausible_poses(tmp_path):
    gs = station(tmp_path)
    use_links(
        gs,
        {
            "leader": FakeVehicle((1.0, 0.0, 0.0), "leader"),
            "follower1": FakeVehicle((math.nan, 0.0, 0.0), "follower1"),
        },
    )
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=1.0)
    msg = str(exc.value)
    assert "refused before take-off" in msg and "implausible poses of follower1 (non-finite pose)" in msg
    assert "leader" not in msg.split("implausible")[0].split("missing:")[-1]


def test_implausible_names_each_reason():
    q = np.array([1.0, 0.0, 0.0, 0.0])
    assert implausible(None, 0.0, np.array([0.0, 0.0, 1.0]), q, 12.0, 0.005) == ""
    assert implausible(None, 0.0, np.array([math.inf, 0.0, 1.0]), q, 12.0, 0.005) == "non-finite pose"
    assert implausible(None, 0.0, np.array([0.0, 150.0, 1.0]), q, 12.0, 0.005).startswith("absurd position")
    assert "non-unit quaternion" in implausible(None, 0.0, np.zeros(3), 2 * q, 12.0, 0.005)
    prev = (0.0, np.zeros(3), q)
    v = (10.0, 0.0, 0.0)
    assert implausible(prev, 0.005, np.array([0.05, 0.0, 0.0]), q, 12.0, 0.005, v) == ""  # 10 m/s
    assert implausible(prev, 0.005, np.array([0.1, 0.0, 0.0]), q, 12.0, 0.005, v) == "jump of 0.10 m"
    # a pose that jumped 2 m and stayed: by speed alone it would pass after 0.17 s; a
    # vehicle at rest cannot get there until 0.44 s (2 g), so it stays rejected meanwhile
    jumped = np.array([2.0, 0.0, 0.0])
    for dt in (0.2, 0.3, 0.4):
        assert implausible(prev, dt, jumped, q, 12.0, 0.005, (0.0, 0.0, 0.0)) == "jump of 2.00 m", dt
    assert implausible(prev, 0.5, jumped, q, 12.0, 0.005, (0.0, 0.0, 0.0)) == ""  # 2.5 m possible
    # moving as predicted by the velocity estimate is plausible however far it went
    assert implausible(prev, 0.5, np.array([0.25, 0.0, 0.0]), q, 12.0, 0.005, (0.5, 0.0, 0.0)) == ""


def test_refused_arm_is_reported_then_aborts_the_flight(tmp_path):
    gs = station(tmp_path)
    gs.cs[:, CS.PHASE] = PH_ARMED
    refusals = gs.vehicles["leader"].tm.refusals
    for k in range(MAX_REFUSALS):
        refusals.append((T + 0.5 * k, "arm", "TEMPORARILY_REJECTED", "Arming denied: no vision"))
        gs.commander.refusals(gs.fleet[0], T + 0.5 * k)
        if k < MAX_REFUSALS - 1:
            assert gs.journal.aborted == "" and list(gs.cs[:, CS.FORCE]) == [-1.0, -1.0]
    # logged once (the same refusal in a row), then the abort lands everyone
    assert acts(gs)["leader"][0] == ("refused", "arm TEMPORARILY_REJECTED: Arming denied: no vision")
    assert (
        gs.journal.aborted
        == f"leader's arm TEMPORARILY_REJECTED: Arming denied: no vision ({MAX_REFUSALS} times)"
    )
    assert [int(f) for f in gs.cs[:, CS.FORCE]] == [PH_LAND, PH_LAND]


def test_a_refused_disarm_is_reported_and_never_aborts(tmp_path):
    gs = station(tmp_path)
    tm = gs.vehicles["follower1"].tm
    for k in range(2 * MAX_REFUSALS):
        tm.refusals.append((T + k, "disarm", "FAILED", ""))
    gs.commander.refusals(gs.fleet[1], T)
    assert acts(gs)["follower1"] == [("refused", "disarm FAILED")] and gs.journal.aborted == ""


def on_pads(gs: GroundStation) -> dict[str, FakeVehicle]:
    return {n: FakeVehicle((*gs.st.pads[i], 0.0), n) for i, n in enumerate(NAMES)}


def test_preflight_passes_with_every_vehicle_on_its_pad(tmp_path):
    gs = station(tmp_path)
    use_links(gs, on_pads(gs))
    gs.preflight(timeout_s=30.0)  # returns once the checks pass (about 1.5 s)


def test_preflight_refuses_a_vehicle_off_its_pad(tmp_path):
    gs = station(tmp_path)
    use_links(gs, on_pads(gs))
    pad = gs.st.pads[1]
    use_links(gs, {**gs.vehicles, "follower1": FakeVehicle((pad[0] + 0.5, pad[1], 0.0), "follower1")})
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=30.0)
    msg = str(exc.value)
    assert f"follower1 is at ({pad[0] + 0.5:.2f}, {pad[1]:.2f}, 0.00) m, not on its pad" in msg
    assert "(allowed: 0.3 m from it, 0.3 m above the floor)" in msg and "leader" not in msg
    assert "the autopilot's own estimate" in msg  # telemetry as mocap: said so


def test_preflight_refuses_vehicles_without_a_common_frame(tmp_path):
    # each autopilot's estimate starts at its own origin (ArduPilot without a common frame)
    gs = station(tmp_path)
    use_links(gs, {n: FakeVehicle((0.0, 0.0, 0.0), n) for n in NAMES})
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=30.0)
    msg = str(exc.value)
    assert "leader is at (0.00, 0.00, 0.00) m, not on its pad" in msg
    assert "leader and follower1 are 0.00 m apart, less than the minimum separation 0.48 m" in msg


def test_preflight_asks_for_telemetry_and_names_what_never_comes(tmp_path):
    gs = station(tmp_path)
    use_links(gs, on_pads(gs))
    quiet = gs.vehicles["follower1"]
    quiet.poll = lambda: 0  # heard once (below), then nothing but its heartbeat's freshness
    quiet.tm.t_heartbeat = math.inf
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=3.0)
    msg = str(exc.value)
    assert "mocap too slow or missing: follower1 (0 Hz)" in msg  # its telemetry is its mocap here
    assert "follower1: LOCAL_POSITION_NED at 0 Hz, at least 10 Hz needed (asked 50 Hz with " in msg
    assert "MAV_CMD_SET_MESSAGE_INTERVAL; PX4: the link's MAVLink instance must stream it" in msg
    assert "follower1: ATTITUDE_QUATERNION at 0 Hz" in msg and "follower1: SYS_STATUS at 0 Hz" in msg
    # asked once a second, for exactly what was missing
    assert len(quiet.requests) >= 2
    assert quiet.requests[0] == {"LOCAL_POSITION_NED": 50.0, "ATTITUDE_QUATERNION": 50.0, "SYS_STATUS": 2.0}
    # the leader streams all it must: asked only once, for its land detector (not required)
    assert gs.vehicles["leader"].requests == [OPTIONAL_TELEMETRY_HZ]


def test_estimates_as_mocap_widen_the_separation_rule(tmp_path):
    sc = load_scenario(FAULTS)
    links = {n: "udp:127.0.0.1:9" for n in NAMES}
    gs = GroundStation(sc, "mavlink", links, tmp_path / "log", live=False)
    assert gs.safety.min_separation_m == pytest.approx(0.6 * 0.8 + 2 * ESTIMATE_ERROR_M)
    assert gs.vision_hz == 0.0  # and nothing is echoed back as vision


class FakePoses:
    """A pose source (``formflight.interfaces.poses.PoseSource``) measured independently of
    the autopilots, with every body at a fixed position, five frames per read."""

    describe, independent, error_m, relaying = "fake mocap", True, 0.0, False
    frame_dt, expected_hz = 0.005, 200.0

    def __init__(self, poses: dict[str, tuple[float, float, float]]) -> None:
        self.poses = poses

    def start(self, vehicles, vision_hz, max_speed_m_s, key) -> None:
        pass

    def introduce(self, vehicles) -> None:
        pass

    def drain(self, t0=None) -> list[Pose]:
        now = CLOCK.now()
        q = np.array([1.0, 0.0, 0.0, 0.0])
        return [
            Pose(n, now - 0.005 * k, now - 0.005 * k, np.array(p, dtype=float), q)
            for k in range(5)
            for n, p in self.poses.items()
        ]

    def problems(self) -> list[str]:
        return []

    def step_to(self, clock, t: float) -> None:
        clock.sleep_until(t)

    def close(self) -> None:
        pass


def test_preflight_refuses_an_estimate_that_disagrees_with_mocap(tmp_path):
    gs = station(tmp_path)
    use_links(gs, on_pads(gs))
    pads = {n: (*gs.st.pads[i], 0.0) for i, n in enumerate(NAMES)}
    gs.poses = FakePoses(pads)
    gs.preflight(timeout_s=30.0)  # estimates on the pads: agree with mocap, accepted
    p = pads["leader"]
    # PX4 SIH with its EKF origin at the site's altitude (489.4 m): only the height is off
    gs.vehicles["leader"].tm.position = (p[0], p[1], 489.4)
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=30.0)
    msg = str(exc.value)
    assert f"leader's own position estimate ({p[0]:.2f}, {p[1]:.2f}, 489.40) m is 489.40 m from mocap" in msg
    assert "its height is +489.4 m off while x and y agree: the EKF origin's altitude" in msg
    assert "is vision fused?" not in msg and "follower1" not in msg
    # off in x and y too: the hint is the fusion of vision
    gs.vehicles["leader"].tm.position = (p[0] + 2.0, p[1], 0.0)
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=30.0)
    assert "(allowed 0.3 m; is vision fused? EKF2_EV_CTRL, EKF2_HGT_REF = 3 (vision))" in str(exc.value)


def test_an_estimate_that_drifts_from_mocap_in_flight_lands_the_vehicle(tmp_path):
    gs = station(tmp_path)
    gs.poses = FakePoses({})
    tm = gs.vehicles["follower1"].tm
    tm.position, tm.t_position = (0.0, 1.0, 1.6), gs.last_poll  # 0.6 m above its mocap pose
    gs.supervisor.supervise(T)
    assert gs.events == []  # not yet: it must disagree for longer than the grace time
    for later in (0.3, 0.6):
        gs.last_poll = tm.t_position = gs.t0 + T + later
        for name in NAMES:
            gs.fleet.named(name).accepted = gs.vehicles[name].tm.t_rx = gs.last_poll
        gs.supervisor.supervise(T + later)
    (what, why), *_ = acts(gs)["follower1"]
    assert what == "land" and why.startswith(
        "follower1's own position estimate (0.00, 1.00, 1.60) m is 0.60 m"
    )
    assert acts(gs)["leader"] == []


def test_preflight_refuses_unsafe_failsafe_parameters_unless_allowed(tmp_path):
    gs = station(tmp_path)
    use_links(gs, on_pads(gs))
    gs.vehicles["follower1"].tm.params["NAV_RCL_ACT"] = 2.0  # PX4's default: Return on RC loss
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=30.0)
    msg = str(exc.value)
    assert "unsafe failsafe parameters" in msg and "follower1: NAV_RCL_ACT = 2 (Return)" in msg
    assert "set NAV_RCL_ACT = 3 (Land)" in msg and "leader:" not in msg
    gs.allow_unsafe_failsafe = True
    gs.preflight(timeout_s=30.0)  # flies, warned and recorded
    assert len(gs.unsafe_failsafes) == 1 and gs.unsafe_failsafes[0].startswith("follower1: NAV_RCL_ACT")


def test_preflight_reads_missing_parameters(tmp_path):
    gs = station(tmp_path)
    use_links(gs, on_pads(gs))
    del gs.vehicles["leader"].tm.params["GF_ACTION"]
    with pytest.raises(UserError, match=r"leader: parameters GF_ACTION not read \(no PARAM_VALUE\)"):
        gs.preflight(timeout_s=2.5)
    assert gs.vehicles["leader"].param_requests[0] == ["GF_ACTION"]  # asked, once a second
    assert gs.vehicles["follower1"].param_requests == []


def test_take_off_progress_is_verified(tmp_path):
    from formflight.ground.mission import PH_FORMATION, PH_JOIN
    from formflight.worlds.station import TAKEOFF_TOLERANCE_M

    gs = station(tmp_path)
    gs.cs[0, CS.OWN + CH.P + 2], gs.cs[1, CS.OWN + CH.P + 2] = 0.9, 0.9  # 1.0 m take-off height
    for i in range(len(NAMES)):
        gs.schedule.check_progress(i, PH_JOIN, T)
        gs.schedule.check_progress(i, PH_FORMATION, T)
    assert gs.journal.aborted == "" and gs.events == []
    gs = station(tmp_path)
    gs.cs[1, CS.OWN + CH.P + 2] = 0.04  # still on its pad when the take-off ended
    gs.schedule.check_progress(1, PH_JOIN, T)
    assert (
        gs.journal.aborted == "follower1 did not leave the pad: at 0.04 m when the take-off to 1.00 m ended"
    )
    assert [int(f) for f in gs.cs[:, CS.FORCE]] == [PH_LAND, PH_LAND]
    gs = station(tmp_path)
    gs.cs[0, CS.OWN + CH.P + 2] = 1.0 + TAKEOFF_TOLERANCE_M + 0.05  # overshot (thrust read as a climb rate)
    gs.schedule.check_progress(0, PH_FORMATION, T)
    assert gs.journal.aborted.startswith("leader did not reach its take-off height 1.00 m: at 1.15 m")


def test_preflight_refuses_ardupilot_attitude_thrust_read_as_a_climb_rate(tmp_path):
    gs = station(tmp_path)
    use_links(gs, {n: FakeVehicle((*gs.st.pads[i], 0.0), n, "ardupilot") for i, n in enumerate(NAMES)})
    gs.vehicles["leader"].tm.params["GUID_OPTIONS"] = 0.0  # ArduCopter's default
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=30.0)
    msg = str(exc.value)
    assert "refused before take-off: attitude commands would be misread" in msg
    assert "leader: GUID_OPTIONS = 0: ArduCopter reads an attitude target's thrust as a climb rate" in msg
    assert "set GUID_OPTIONS = 8" in msg and "follower1" not in msg
    gs.command = "position"  # GUIDED's position targets have no thrust field
    gs.preflight(timeout_s=30.0)


def test_the_thrust_fraction_is_scaled_by_the_hover_thrust_read(tmp_path):
    from formflight.ground.mission import CS

    gs = station(tmp_path)
    use_links(gs, on_pads(gs))
    gs.vehicles["leader"].tm.params["MPC_THR_HOVER"] = 0.4
    gs.preflight(timeout_s=30.0)
    assert list(gs.hover) == [0.4, 0.5]  # read, not assumed from the scenario's thrust
    gs.cs[:, CS.PHASE] = PH_ARMED
    gs.cs[:, CS.CMD + CMD.Q : CS.CMD + CMD.THRUST] = (1.0, 0.0, 0.0, 0.0)
    gs.cs[:, CS.CMD + CMD.THRUST] = [1.1 * r.weight for r in gs.fleet]  # 1.1 m g
    for r in gs.fleet:
        gs.commander.send(r, T)
    assert gs.vehicles["leader"].attitudes[-1][1] == pytest.approx(0.44)
    assert gs.vehicles["follower1"].attitudes[-1][1] == pytest.approx(0.55)


def test_attitude_gains_unlike_the_scenarios_are_named(tmp_path):
    gs = station(tmp_path)
    use_links(gs, on_pads(gs))
    gs.vehicles["follower1"].tm.params["MC_ROLL_P"] = gs.vehicles["follower1"].tm.params["MC_PITCH_P"] = 12.0
    gs.preflight(timeout_s=30.0)  # a warning, not a refusal: simulate predicts either
    assert len(gs.gain_advice) == 1 and gs.gain_advice[0].startswith("leader: MC_ROLL_P = 4, MC_PITCH_P = 4")
    assert "autopilot.att_rp = 12 1/s" in gs.gain_advice[0]


def test_a_vehicle_its_autopilot_took_is_left_to_it_once_every_heartbeat_says_so(tmp_path):
    from formflight.worlds.station import TAKEN_CONFIRM_S

    gs = station(tmp_path)
    confirm(gs, *NAMES)
    gs.commander._check_taken(gs.fleet[1], T, in_mode=False)  # one report: not acted on
    gs.commander._check_taken(gs.fleet[1], T + 1.0, in_mode=True)  # back in the mode
    assert lost(gs) == set() and acts(gs)["follower1"] == [
        ("mode_report", "out of the command mode for 1.00 s, then back")
    ]
    gs.vehicles["follower1"].tm.armed = True
    gs.vehicles["follower1"].tm.custom_mode = 3 << 16  # PX4 POSCTL: its pilot switched it
    for k in range(4):
        gs.commander._check_taken(gs.fleet[1], T + 2.0 + 0.5 * k, in_mode=False)
    assert lost(gs) == {"follower1"} and status(gs, Status.TAKEN) == {"follower1"}
    what, why = acts(gs)["follower1"][1]
    assert what == "taken_by_autopilot" and why.startswith(
        "left the command mode (custom mode 196608) for 1.50 s"
    )
    # the others follow the loss rule: the rules' decision, on the supervisor's next tick
    gs.last_poll = gs.t0 + T + 3.5
    for r in gs.fleet:
        r.accepted = r.link.tm.t_rx = gs.last_poll
    gs.supervisor.supervise(T + 3.5)
    assert TAKEN_CONFIRM_S == 1.5 and acts(gs)["leader"] == [("land", "follower1 taken by its autopilot")]
    gs.supervisor.supervise(T + 3.505)
    assert len(acts(gs)["follower1"]) == 2 and len(acts(gs)["leader"]) == 1  # decided once


def test_every_parameter_problem_is_named_at_once(tmp_path):
    # ArduCopter as it comes: its GCS failsafe off and its attitude thrust a climb rate; one
    # refusal names both, so a lab fixes them in one go
    gs = station(tmp_path)
    use_links(gs, {n: FakeVehicle((*gs.st.pads[i], 0.0), n, "ardupilot") for i, n in enumerate(NAMES)})
    for v in gs.vehicles.values():
        v.tm.params.update(FS_GCS_ENABLE=0.0, GUID_OPTIONS=0.0)
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=30.0)
    msg = str(exc.value)
    assert msg.startswith("refused before take-off: unsafe failsafe parameters")
    assert "set FS_GCS_ENABLE = 5 (Land)" in msg and "; attitude commands would be misread" in msg
    assert "set GUID_OPTIONS = 8" in msg


# ---- safety that does not wait on the firmware (the safety issue) ------------------------------
class Commands:
    """Records what the station sends one vehicle, in place of its link."""

    def __init__(self, v) -> None:
        self.sent: list[str] = []
        v.land = lambda: self.sent.append("land")
        v.arm = lambda on=True: self.sent.append("arm" if on else "disarm")
        v.send_neutral = lambda p, hover: self.sent.append("neutral")
        v.land_accepted = lambda: False


@pytest.mark.parametrize("command", ["attitude", "acceleration", "position"])
def test_the_height_ceiling_lands_at_once_in_every_mode(tmp_path, command):
    for dialect in ("ardupilot", "px4"):
        gs = station(tmp_path)
        gs.command = command
        confirm(gs, *NAMES)
        v = gs.vehicles["leader"]
        v.dialect = get_dialect(dialect)
        cmds = Commands(v)
        targets: list[tuple] = []
        v.send_position = lambda p, yaw=0.0, got=targets: got.append(tuple(p))
        gs.cs[0, CS.R + 2] = 1.0  # its reference: the planned 1.0 m
        gs.cs[0, CS.OWN + CH.P + 2] = 1.29  # within planned + 0.3 m: nothing
        gs.supervisor.supervise(T)
        assert gs.events == [] and cmds.sent == []
        gs.cs[0, CS.OWN + CH.P + 2] = 1.31  # climbing away (ArduCopter's 29 m climb began so)
        gs.supervisor.supervise(T + 0.005)
        (what, why), *rest = acts(gs)["leader"]
        assert what == "ceiling" and "at 1.31 m, allowed 1.30 m" in why
        assert ("leader", why) == gs.journal.interventions[0][1:]  # the flight is not "completed"
        if dialect == "ardupilot":  # its own LAND, now (it descends at LAND_SPEED, 0.3 m/s)
            assert ("autopilot_land", why) in rest and cmds.sent == ["land"]
            assert gs.fleet.named("leader").landing.handed and not gs.fleet.named("follower1").landing.handed
        else:  # PX4's AUTO.LAND is too fast from the air: held there, flown down by targets
            assert ("land", why) in rest and cmds.sent == [] and not gs.fleet.named("leader").landing.handed
            gs.cs[0, CS.PHASE] = PH_LAND
            gs.commander.send(gs.fleet[0], T + 1.005)  # one second after the rule fired
            # from its planned height (1.0 m), 0.15 m/s down
            assert targets[-1] == pytest.approx((1.0, 0.0, 1.0 - 0.15), abs=0.01)


def test_a_critical_statustext_fails_the_flight(tmp_path):
    gs = station(tmp_path)
    confirm(gs, "leader")
    tm = gs.vehicles["leader"].tm
    now = CLOCK.now()
    tm.texts.append((now, 2, "Arming denied: not landed"))  # a refusal: not an alarm
    tm.texts.append((now + 0.001, 6, "Landing detected"))
    watch_alarms(gs, T)
    assert gs.journal.alarms == []
    tm.texts.append((now + 0.002, 2, "Attitude failure (roll)"))  # PX4, flipping
    tm.texts.append((now + 0.003, 4, "Failsafe activated"))
    watch_alarms(gs, T)
    assert [a[2] for a in gs.journal.alarms] == ["Attitude failure (roll)", "Failsafe activated"]
    watch_alarms(gs, T + 0.005)  # each text judged once
    assert len(gs.journal.alarms) == 2


def test_a_hard_touchdown_fails_the_flight(tmp_path):
    gs = station(tmp_path)
    t, z = 0.0, 1.0
    while z > 0.0:  # falling from 1 m at 3.2 m/s (PX4, landing on a drifted estimate)
        gs.landings.touchdown(gs.fleet[0], T + t, t, z)
        t, z = t + 0.005, z - 3.2 * 0.005
    gs.landings.touchdown(gs.fleet[0], T + t, t, 0.0)
    assert gs.journal.alarms and "hard touchdown at 3.20 m/s" in gs.journal.alarms[0][2]
    assert ("touchdown", "3.20 m/s") in acts(gs)["leader"]


def test_a_landing_is_handed_over_at_the_floor_and_disarmed_on_both_words(tmp_path):
    from formflight.interfaces.link.mavlink import LANDED_IN_AIR, LANDED_ON_GROUND

    gs = station(tmp_path)
    confirm(gs, *NAMES)
    v = gs.vehicles["leader"]
    cmds = Commands(v)
    v.tm.armed = True
    gs.cs[0, CS.PHASE] = PH_LAND
    gs.cs[0, CS.OWN + CH.P + 2] = 0.03  # 3 cm above its pad
    assert not gs.landings.ending(gs.fleet[0], PH_LAND, T)  # one low sample: not yet
    assert gs.landings.ending(gs.fleet[0], PH_LAND, T + 0.11)  # 0.1 s low: its autopilot's LAND
    assert cmds.sent == ["land"] and gs.fleet.named("leader").landing.why == "landing: the last centimetres"
    v.tm.landed_state, v.tm.t_landed_state = LANDED_IN_AIR, gs.last_poll
    for k in range(1, 100):  # mocap says down, its land detector does not: no disarm
        gs.landings.ending(gs.fleet[0], PH_LAND, T + 0.1 + 0.005 * k)
    assert "disarm" not in cmds.sent
    v.tm.landed_state = LANDED_ON_GROUND  # now both agree: disarmed after GROUND_CONFIRM_S
    t = T + 1.0
    while "disarm" not in cmds.sent and t < T + 3.0:
        gs.landings.ending(gs.fleet[0], PH_LAND, t)
        t += 0.005
    assert "disarm" in cmds.sent and t - (T + 1.0) >= 0.3
    v.tm.armed = False  # its heartbeat agrees
    gs.landings.ending(gs.fleet[0], PH_LAND, t)
    assert gs.fleet.named("leader").landing.done


def test_preflight_waits_for_the_autopilots_own_checks(tmp_path):
    gs = station(tmp_path)
    use_links(gs, on_pads(gs))
    gs.vehicles["follower1"].tm.prearm_ok = False  # PX4 while its estimator converges
    gs.vehicles["follower1"].tm.texts.append((CLOCK.now(), 2, "Preflight Fail: ekf2 missing data"))
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=2.0)
    msg = str(exc.value)
    assert "follower1: its own pre-arm checks do not pass (SYS_STATUS); it says: Preflight Fail" in msg
    gs.vehicles["follower1"].tm.prearm_ok = True
    gs.preflight(timeout_s=30.0)


def test_estimates_as_mocap_refuse_a_height_that_drifts(tmp_path):
    gs = station(tmp_path)
    use_links(gs, on_pads(gs))
    gs.vehicles["leader"].tm.params["EKF2_BARO_CTRL"] = 1.0  # PX4's default: the barometer fused
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=30.0)
    msg = str(exc.value)
    assert "--mocap mavlink flies on each autopilot's own position estimate" in msg
    assert "leader: EKF2_BARO_CTRL = 1: the barometer is fused into the height" in msg
    assert "follower1" not in msg


def test_every_exit_leaves_a_neutral_command_and_a_land(tmp_path):
    gs = station(tmp_path)
    for name in NAMES:
        gs.vehicles[name].tm.armed = True
    sent = {n: Commands(gs.vehicles[n]).sent for n in NAMES}
    gs.vehicles["follower1"].tm.armed = False  # landed and disarmed already: left alone
    left = gs.landings.leave_safe(T)
    assert sent["leader"][:2] == ["neutral", "land"] and sent["follower1"] == []
    assert left == ["leader"] and gs.fleet.named("leader").landing.why == "the flight loop ended"
