"""formflight.studies.mcap: a run as one MCAP file for Foxglove and Lichtblick.

Read back with the ``mcap`` package (the state topics decoded as CDR by hand, the
``foxglove.*`` messages with protobuf from the schemas the file carries), never with the
writer's own code: what a viewer would see is what is checked."""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from formflight.errors import UserError
from formflight.ground.mission import PH_FORMATION
from formflight.ground.safety import (
    RULE_ARENA,
    RULE_GEOFENCE,
    RULE_MOCAP_LOST,
    RULE_NAMES,
    RULE_SEPARATION,
    SF,
)
from formflight.log import LF, LOG_FIELDS
from formflight.scenario import with_overrides
from formflight.studies import mcap as fm
from formflight.studies.metrics import compute_metrics
from formflight.worlds.sim import simulate

ROOT = Path(__file__).resolve().parents[1]
#: a short paper run whose mocap drops out often enough for the watchdog to fire (seed 1:
#: 12 onsets of mocap_lost in 26 s)
LOSSY = {"duration_s": 12.0, "settle_s": 2.0, "mocap.dropout_rate_per_s": 0.5, "mocap.dropout_mean_s": 0.15}


@pytest.fixture(scope="module")
def run(paper):
    return simulate(with_overrides(paper, LOSSY, source="test"), seed=1)


@pytest.fixture(scope="module")
def written(run, tmp_path_factory):
    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    assert fm.write_mcap(run.log, path, safety=run.world.sf) == path
    return path


def _messages(path: Path, topics: list[str] | None = None, in_time_order: bool = True):
    with path.open("rb") as fh:
        yield from make_reader(fh).iter_messages(topics=topics, log_time_order=in_time_order)


def _decoder(schema):
    """A protobuf message class from the FileDescriptorSet a ``foxglove.*`` schema carries."""
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def _decoded(path: Path, topic: str):
    cls = None
    for schema, _, message in _messages(path, [topic]):
        cls = cls or _decoder(schema)
        yield message.log_time, cls.FromString(message.data)


def test_read_back_is_the_log_that_was_written(run, written):
    log, back = run.log, fm.read_mcap(written)
    assert back.names == log.names
    assert back.t.view(np.uint64).tolist() == np.asarray(log.t).view(np.uint64).tolist()  # bit for bit
    assert np.array_equal(back.data.view(np.uint64), np.ascontiguousarray(log.data).view(np.uint64))
    assert back.events == [tuple(e) for e in json.loads(json.dumps(log.events))]
    assert back.meta == log.meta
    assert json.dumps(compute_metrics(back)) == json.dumps(compute_metrics(log))


def test_every_topic_with_its_schema_and_its_messages_in_time_order(run, written):
    log = run.log
    with written.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    topics = {
        c.topic: (
            summary.schemas[c.schema_id].name,
            c.message_encoding,
            summary.statistics.channel_message_counts[c.id],
        )
        for c in summary.channels.values()
    }
    scene_n = len(fm.scene_rows(log.t, fm.SCENE_HZ))
    expected = {
        "/scene/arena": ("foxglove.SceneUpdate", "protobuf"),
        "/scene/vehicles": ("foxglove.SceneUpdate", "protobuf", scene_n),
        "/scene/trails": ("foxglove.SceneUpdate", "protobuf", len(fm.scene_rows(log.t, fm.TRAIL_HZ))),
        "/tf": ("foxglove.FrameTransforms", "protobuf", scene_n),
        "/events": ("foxglove.Log", "protobuf", len(log.events)),
    }
    for name in log.names:
        expected[f"/vehicles/{name}/state"] = ("formflight/msg/VehicleState", "cdr", len(log.t))
        changes = 1 + int(np.count_nonzero(np.diff(log.field("phase", name))))
        expected[f"/vehicles/{name}/phase"] = ("formflight.Phase", "json", changes)
    assert set(topics) == set(expected)
    for topic, want in expected.items():
        assert topics[topic][: len(want)] == want, topic
    assert 0 < topics["/scene/arena"][2] <= log.t[-1] + 1  # once a second
    times = [m.log_time for _, _, m in _messages(written, in_time_order=False)]  # the file's own order
    assert times == sorted(times) and times[-1] == round(log.t[-1] * 1e9)


def test_a_state_message_is_the_log_row_and_the_formation_error_is_the_metrics_one(run, written):
    log = run.log
    fields = [line.split() for line in fm.state_schema_text().splitlines()]
    assert all(f[0] == "float64" for f in fields) and [f[1] for f in fields] == list(fm.STATE_FIELDS)
    msgs = [m for _, _, m in _messages(written, ["/vehicles/follower1/state"])]
    k = len(msgs) // 2
    raw = msgs[k].data
    assert raw[:4] == b"\x00\x01\x00\x00" and len(raw) == 4 + 8 * len(fm.STATE_FIELDS)
    row = dict(zip(fm.STATE_FIELDS, np.frombuffer(raw[4:], dtype="<f8"), strict=True))
    assert row["t"] == log.t[k] and msgs[k].log_time == round(log.t[k] * 1e9)
    for name in ("x", "y_ref", "roll_cmd", "thrust_cmd", "phase"):
        assert row[name] == log.data[k, 1, LF[name]], name
    # the formation error over the settled window is the one metrics.json measures
    err = np.array([np.frombuffer(m.data[4:], dtype="<f8")[-3] for m in msgs])
    m = log.meta
    window = (log.t >= m["t_form"] + m["settle_s"]) & (log.t <= m["t_land"] - m["ramp_s"])
    rms = float(np.sqrt(np.mean(err[window] ** 2)))
    assert rms == pytest.approx(
        compute_metrics(log)["formation"]["followers"]["follower1"]["rms_error_m"], rel=1e-12
    )
    assert np.isnan(err[log.t < m["t_form"]]).all()


def _onsets(log, bits):
    out = []
    for k, name in enumerate(log.names):
        prev = np.r_[0, bits[:-1, k]]
        for r, rule in enumerate(RULE_NAMES):
            now = (bits[:, k] >> r) & 1
            out += [(float(log.t[i]), name, rule) for i in np.flatnonzero(now & ~((prev >> r) & 1))]
    return sorted(out)


def test_the_rules_on_the_log_begin_where_the_simulators_rules_began(run):
    """safety_bits applies the rules of ground.safety.judge to the logged state: each onset
    the simulator recorded (its 'safety' events) is an onset on the log, within a log tick."""
    log = run.log
    sim = sorted((float(t), who, value) for t, who, what, value in log.events if what == "safety")
    ours = _onsets(log, fm.safety_bits(log, run.world.sf))
    assert len(sim) >= 10 and len(ours) == len(sim)
    dt = float(np.median(np.diff(log.t)))
    for (ts, ws, rs), (to, wo, ro) in zip(sim, ours, strict=True):
        assert (ws, rs) == (wo, ro) and abs(ts - to) <= dt + 1e-9


def _moved(log, name, rows, dx=0.0, onto=None):
    """A copy of ``log`` with ``name``'s mocap position moved by dx [m] in x (or onto
    another vehicle's) at ``rows``."""
    out = copy.copy(log)
    out.data = np.array(log.data)
    k = log.names.index(name)
    cols = slice(LF["x_meas"], LF["z_meas"] + 1)
    if onto is None:
        out.data[rows, k, LF["x_meas"]] += dx
    else:
        out.data[rows, k, cols] = out.data[rows, log.names.index(onto), cols] + 0.05
    return out


def test_each_rule_holds_where_the_log_breaks_it(run):
    log, sf = run.log, run.world.sf
    form = np.flatnonzero(log.field("phase", "leader") == PH_FORMATION)[200:600]
    clean = fm.safety_bits(log, sf)
    assert not (clean[form] & ~(1 << RULE_MOCAP_LOST)).any()
    form = form[(clean[form] == 0).all(axis=1)]  # (a vehicle whose mocap is lost is not judged)
    assert len(form) > 200
    fence_x = sf[SF.span("FENCE")][1]
    x = log.data[form, 1, LF["x_meas"]]
    bits = fm.safety_bits(_moved(log, "follower1", form, dx=(fence_x + 0.05) - x), sf)  # past the fence
    assert (bits[form, 1] & (1 << RULE_GEOFENCE)).all() and not (bits[form, 1] & (1 << RULE_ARENA)).any()
    bits = fm.safety_bits(_moved(log, "follower1", form, dx=3.0), sf)  # out of the arena
    assert (bits[form, 1] & (1 << RULE_ARENA)).all() and not (bits[form, 1] & (1 << RULE_GEOFENCE)).any()
    bits = fm.safety_bits(_moved(log, "follower1", form, onto="leader"), sf)  # on the leader
    assert (bits[form] & (1 << RULE_SEPARATION)).all()
    pre = np.flatnonzero(log.t < 1.0)  # before the leader takes off no rule applies
    assert not fm.safety_bits(_moved(log, "follower1", pre, dx=9.0), sf)[pre].any()
    assert fm.rule_names(1 << RULE_GEOFENCE | 1 << RULE_SEPARATION) == ["geofence", "separation"]


def test_a_vehicle_is_red_while_a_rule_holds(run, tmp_path):
    log = run.log
    form = np.flatnonzero(log.field("phase", "leader") == PH_FORMATION)[400:800]  # 2 s
    bad = _moved(log, "follower1", form, dx=3.0)
    path = fm.write_mcap(bad, tmp_path / "bad.mcap", safety=run.world.sf)
    bits = fm.safety_bits(bad, run.world.sf)
    row_of = {round(t * 1e9): i for i, t in enumerate(log.t)}
    red = np.array([224, 0, 0]) / 255
    seen = {"red": 0, "not": 0}
    for ns, update in _decoded(path, "/scene/vehicles"):
        i = row_of[ns]
        for k, name in enumerate(log.names):
            (ent,) = [e for e in update.entities if e.id == name]
            c = ent.arrows[0].color
            is_red = bool(np.allclose([c.r, c.g, c.b], red))
            assert is_red == bool(bits[i, k]), (name, log.t[i])
            if bits[i, k]:
                assert ent.texts[0].text == f"{name} ({', '.join(fm.rule_names(int(bits[i, k])))})"
            p = ent.arrows[0].pose.position
            assert (p.x, p.y, p.z) == tuple(bad.data[i, k, LF["x"] : LF["z"] + 1])
            seen["red" if is_red else "not"] += 1
    assert seen["red"] >= 2 * fm.SCENE_HZ * 0.9 and seen["not"] > seen["red"]
    state = [np.frombuffer(m.data[4:], "<f8") for _, _, m in _messages(path, ["/vehicles/follower1/state"])]
    assert [int(s[-1]) for s in state] == bits[:, 1].tolist()


def test_the_scene_has_the_arena_the_fence_the_links_and_the_trails(run, written):
    log, sf = run.log, run.world.sf
    _, arena = next(_decoded(written, "/scene/arena"))
    boxes = {e.id: e for e in arena.entities}
    a, f = sf[SF.span("ARENA")], sf[SF.span("FENCE")]
    for name, box in (("arena", a), ("geofence", f)):
        size = boxes[name].cubes[0].size
        assert (size.x, size.y, size.z) == pytest.approx((box[1] - box[0], box[3] - box[2], box[4]))
        assert len(boxes[name].lines[0].points) == 24  # the 12 edges
    ns, update = list(_decoded(written, "/scene/vehicles"))[-1]
    (links,) = [e for e in update.entities if e.id == "formation_links"]
    pts = [(p.x, p.y, p.z) for p in links.lines[0].points]
    assert pts == [tuple(log.data[-1, k, LF["x"] : LF["z"] + 1]) for k in (0, 1)]
    ns, trails = list(_decoded(written, "/scene/trails"))[-1]
    (trail,) = [e for e in trails.entities if e.id == "follower1/trail"]
    assert len(trail.lines[0].points) == pytest.approx(fm.TRAIL_S * fm.TRAIL_HZ, abs=2)
    end = trail.lines[0].points[-1]
    assert (end.x, end.y) == tuple(log.data[-1, 1, LF["x"] : LF["y"] + 1])
    _, tf = list(_decoded(written, "/tf"))[-1]
    assert [t.child_frame_id for t in tf.transforms] == log.names
    q = tf.transforms[1].rotation  # the attitude: unit quaternion, its yaw the logged yaw
    yaw = np.arctan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y**2 + q.z**2))
    assert yaw == pytest.approx(log.data[-1, 1, LF["yaw"]], abs=1e-9)
    levels = [m.level for _, m in _decoded(written, "/events")]
    assert len(levels) == len(log.events) and 3 in levels  # the safety onsets are warnings


def test_the_shipped_layout_reads_only_what_a_run_has(written):
    """docs/foxglove-layout.json is foxglove_layout of the paper's vehicles, and every topic
    and field its panels read is in a simulated run's MCAP."""
    text = (ROOT / "docs" / "foxglove-layout.json").read_text()
    assert text == fm.layout_json(["leader", "follower1"])
    layout = json.loads(text)
    with written.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    fields = {"formflight/msg/VehicleState": set(fm.STATE_FIELDS), "formflight.Phase": {"phase", "code"}}
    schema_of = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    paths = fm.layout_topics(layout)
    assert len(paths) > 20
    for path in paths:
        topic, _, field = path.partition(".")
        assert topic in topics, path
        if field:
            assert field in fields[schema_of[topic]], path
    ids = set(layout["configById"])

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(ids)  # every panel placed, once


def test_the_default_safety_row_is_the_scenarios(run):
    sf, default = run.world.sf, fm.default_safety_row(run.log.meta)
    for name in ("FENCE", "ARENA", "MINSEP", "MOCAP_S"):
        assert default[SF.span(name)] == pytest.approx(sf[SF.span(name)]), name


def test_written_in_the_background_as_here(run, written, tmp_path):
    job = fm.start_write_mcap(run.log, tmp_path / "bg.mcap", safety=run.world.sf)
    assert job.wait() == tmp_path / "bg.mcap"
    assert fm.is_mcap(job.path) and not fm.is_mcap(ROOT / "pyproject.toml")
    assert json.dumps(compute_metrics(fm.read_mcap(job.path))) == json.dumps(compute_metrics(run.log))


def test_missing_packages_and_foreign_files_are_one_clear_error(run, written, tmp_path, monkeypatch):
    import foxglove

    other = tmp_path / "other.mcap"  # an MCAP file, not formflight's
    ctx = foxglove.Context()
    with foxglove.open_mcap(other, context=ctx):
        foxglove.Channel("/x", context=ctx).log({"a": 1}, log_time=1)
    with pytest.raises(ValueError, match="not one formflight wrote"):
        fm.read_mcap(other)
    cut = tmp_path / "cut.mcap"
    for size in (20, 2000):  # a file cut short (an interrupted copy)
        cut.write_bytes(written.read_bytes()[:size])
        with pytest.raises(ValueError, match="not a readable MCAP file"):
            fm.read_mcap(cut)
    monkeypatch.setitem(sys.modules, "foxglove", None)  # as if foxglove-sdk were not installed
    with pytest.raises(UserError, match="needs foxglove-sdk: pip install foxglove-sdk"):
        fm.write_mcap(run.log, tmp_path / "no.mcap")
    monkeypatch.setitem(sys.modules, "mcap.reader", None)
    with pytest.raises(UserError, match="pip install mcap"):
        fm.read_mcap(other)


def test_state_fields_are_the_log_fields_and_three_more():
    assert fm.STATE_FIELDS[1 : 1 + len(LOG_FIELDS)] == LOG_FIELDS
    assert fm.STATE_FIELDS[0] == "t" and len(fm.STATE_FIELDS) == len(LOG_FIELDS) + 4


def test_a_flight_log_folder_goes_through_the_same_function(run, tmp_path):
    """A ground station's flight log (flight.csv, events.csv, meta.json: the files
    formflight.log.read_flight_log reads) becomes an MCAP file and back, metrics and all."""
    from formflight.log import read_log

    log = run.log
    folder = tmp_path / "flight_log"
    folder.mkdir()
    meta = {**log.meta, "position": "meas", "names": log.names, "min_separation_m": 0.48}
    (folder / "meta.json").write_text(json.dumps(meta))
    lines = ["t,vehicle," + ",".join(LOG_FIELDS)]
    for i, t in enumerate(log.t):
        for k, name in enumerate(log.names):
            lines.append(f"{float(t)!r},{name}," + ",".join(repr(float(v)) for v in log.data[i, k]))
    (folder / "flight.csv").write_text("\n".join(lines) + "\n")
    (folder / "events.csv").write_text(
        "t,vehicle,event,value\n" + "".join(f"{t},{v},{e},{val}\n" for t, v, e, val in log.events)
    )
    flight = read_log(folder)
    path = fm.write_mcap(flight, tmp_path / "flight.mcap")  # no row given: the meta's thresholds
    back = fm.read_mcap(path)
    assert back.meta == flight.meta and back.events == flight.events
    assert json.dumps(compute_metrics(back, position="meas")) == json.dumps(
        compute_metrics(flight, position="meas")
    )
    assert fm.default_safety_row(flight.meta)[SF.MINSEP] == 0.48  # a flight's meta has the threshold


def test_an_empty_log_is_an_empty_file_not_an_error(run, tmp_path):
    log = copy.copy(run.log)
    log.t, log.data = log.t[:0], log.data[:0]
    back = fm.read_mcap(fm.write_mcap(log, tmp_path / "empty.mcap"))
    assert back.names == log.names and len(back.t) == 0 and back.data.shape == (0, 2, len(LOG_FIELDS))
