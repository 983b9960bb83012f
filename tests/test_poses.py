"""The station's pose sources (formflight.interfaces.poses): one interface for mocap, the
autopilots' estimates and a plugin for a system ``motioncapture`` cannot read."""

import sys

import numpy as np
import pytest

from formflight.errors import UserError
from formflight.interfaces.link.mavlink import Telemetry
from formflight.interfaces.poses import (
    ESTIMATE_ERROR_M,
    EstimatePoses,
    MocapPoses,
    Pacing,
    PluginPoses,
    _Grid,
    pose_source,
)
from formflight.scenario import load_scenario
from formflight.worlds.station import GroundStation
from lab import StepClock

PLUGIN = '''
import numpy as np

class Reader:
    """Every body at its pad, one pose per poll; counts polls and closes."""
    def __init__(self, names):
        self.names, self.polls, self.closed = names, 0, False
    def poll(self):  # the poses since the last poll: four per body (200 Hz, polled at 50 Hz)
        self.polls += 1
        q = (1.0, 0.0, 0.0, 0.0)
        return [(n, (float(k), 0.0, 0.0), q) for _ in range(4) for k, n in enumerate(self.names)]
    def close(self):
        self.closed = True

def factory(names):
    return Reader(names)

not_callable = 3
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    (tmp_path / "lab_poses.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "plugin:lab_poses:factory"
    sys.modules.pop("lab_poses", None)


def test_a_url_chooses_the_source(plugin):
    clock = StepClock(50.0)
    assert isinstance(pose_source("mavlink", ["a"], clock, 200.0), EstimatePoses)
    assert isinstance(pose_source(plugin, ["a"], clock, 100.0), PluginPoses)
    m = pose_source("optitrack://127.0.0.1:1510?interface=127.0.0.1", ["a"], clock, 200.0)
    assert isinstance(m, MocapPoses) and m.frame_dt == pytest.approx(0.005) and m.independent


@pytest.mark.parametrize(
    ("url", "says"),
    [
        ("plugin:nothing", "expected plugin:package.module:factory"),
        ("plugin:no_such_module_here:f", "cannot load it"),
        ("plugin:lab_poses:missing", "cannot load it"),
        ("plugin:lab_poses:not_callable", "not_callable is not callable"),
    ],
)
def test_a_bad_plugin_is_named(plugin, url, says):
    with pytest.raises(UserError, match=says) as exc:
        pose_source(url, ["a"], StepClock(50.0), 100.0)
    assert url in str(exc.value)


def test_a_plugin_is_polled_and_stamped_with_the_station_clock(plugin):
    clock = StepClock(50.0)
    src = pose_source(plugin, ["leader", "follower1"], clock, 100.0)
    assert src.independent and not src.relaying and src.error_m == 0.0 and src.expected_hz == 100.0
    poses = src.drain(t0=40.0)
    assert [(p.name, p.t, p.ts) for p in poses[:2]] == [("leader", 50.0, 10.0), ("follower1", 50.0, 10.0)]
    assert poses[1].p.tolist() == [1.0, 0.0, 0.0] and len(poses) == 8
    pacing = Pacing(t0=40.0, dt=0.01)
    pacing.k = 1001  # the tick due at 50.01 s: the clock is waited on, not the wall
    assert src.pace(clock, pacing) == pytest.approx(10.01) and clock.t == pytest.approx(50.01)
    src.finish([])
    assert src.reader.closed


def test_a_plugin_flies_the_stations_preflight(plugin, tmp_path):
    # the seam as a lab uses it: the station takes its poses from the plugin (the
    # autopilots' estimates must agree with them, as with mocap)
    sc = load_scenario("paper")
    names = sc.names
    links = {n: "udp:127.0.0.1:9" for n in names}
    gs = GroundStation(sc, plugin, links, tmp_path / "log", live=False, clock=StepClock(50.0))
    assert gs.vision_hz == 30.0 and gs.safety.min_separation_m == SafetyOf(sc)  # poses independent
    with pytest.raises(UserError) as exc:
        gs.preflight(timeout_s=2.0)
    # the plugin's poses came at its rate; nothing answered on the links
    msg = str(exc.value)
    assert "no heartbeat from leader, follower1" in msg and "mocap too slow" not in msg


def SafetyOf(sc) -> float:  # noqa: N802 - the scenario's own separation threshold
    return sc.safety.separation_fraction * sc.formation.min_separation_m


def test_estimates_are_the_autopilots_own_and_keep_a_margin():
    src = EstimatePoses(["a"])
    assert not src.independent and src.error_m == ESTIMATE_ERROR_M

    class Link:
        tm = Telemetry(position=(1.0, 2.0, 0.5), quaternion=(1.0, 0.0, 0.0, 0.0))

    Link.tm.t_position, Link.tm.t_position_stamp = 7.0, 6.5
    src.start([Link()], 0.0, 12.0, None)
    (p,) = src.drain(t0=6.0)
    assert (p.name, p.t, p.ts, p.p.tolist()) == ("a", 6.5, 0.5, [1.0, 2.0, 0.5])
    assert src.drain(t0=6.0) == []  # each estimate once


def test_mocap_frames_are_put_on_their_grid():
    grid = _Grid(0.005)
    rng = np.random.default_rng(3)
    stamps = 1.0 + 0.005 * np.arange(200) + rng.normal(0.0, 0.0008, 200)  # host jitter
    stamps[100:] += 0.005  # a dropped frame: the step is two periods
    times = np.array([grid.time("a", t) for t in stamps])
    steps = np.diff(times) / 0.005
    assert np.allclose(steps[:99], 1.0, atol=0.06) and abs(steps[99] - 2.0) < 0.1
    assert abs(grid.time("a", 5.0) - 5.0) < 0.005  # after a long gap: still on the grid, near the stamp
    assert grid.time("a", 4.9) == 4.9  # a stamp far behind the grid: resynchronised to it
