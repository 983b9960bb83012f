"""The live view (studies/live.py) through a Foxglove WebSocket protocol client on loopback:
what a viewer subscribes to, and what it receives, from a feed and from a loopback flight."""

import json
import re
import struct
import threading
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from formflight.log import LF, LOG_FIELDS
from formflight.scenario import load_scenario
from formflight.studies import mcap as fmcap
from formflight.studies.live import FEED_HZ, LiveFeed
from formflight.worlds.packing import pack_safety
from lab import FAULTS, Flight, Lab

#: the subprotocol foxglove-sdk's server speaks (Foxglove's WebSocket protocol, v1)
SUBPROTOCOL = "foxglove.sdk.v1"


class Viewer:
    """A minimal Foxglove WebSocket client: the advertised channels, a subscription, and the
    messages received on it as (log time [ns], payload)."""

    def __init__(self, port: int) -> None:
        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=30)
        self.channels: dict[str, dict] = {}
        self.got: list[tuple[int, bytes]] = []
        self._stop = threading.Event()

    def advertised(self, topics: set[str], timeout: float = 30.0) -> dict[str, dict]:
        deadline = time.monotonic() + timeout
        while not topics <= set(self.channels) and time.monotonic() < deadline:
            msg = self.ws.recv(timeout=deadline - time.monotonic())
            if isinstance(msg, str) and json.loads(msg).get("op") == "advertise":
                for ch in json.loads(msg)["channels"]:
                    self.channels[ch["topic"]] = ch
        assert topics <= set(self.channels), sorted(self.channels)
        return self.channels

    def subscribe(self, topic: str) -> None:
        sub = {"op": "subscribe", "subscriptions": [{"id": 1, "channelId": self.channels[topic]["id"]}]}
        self.ws.send(json.dumps(sub))

    def receive_for(self, seconds: float) -> list[tuple[int, bytes]]:
        """The subscription's messages over the next ``seconds`` (opcode 1: message data)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                msg = self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(msg, bytes) and msg[0] == 1:
                sub, log_time = struct.unpack_from("<IQ", msg, 1)
                if sub == 1:
                    self.got.append((log_time, msg[13:]))
        return self.got

    def receive_until(self, count: int, timeout: float) -> list[tuple[int, bytes]]:
        """Receive until ``count`` messages have come on the subscription (or ``timeout``)."""
        deadline = time.monotonic() + timeout
        while len(self.got) < count and time.monotonic() < deadline:
            self.receive_for(min(0.5, deadline - time.monotonic()))
        return self.got

    def close(self) -> None:
        self.ws.close()


def state_values(payload: bytes) -> np.ndarray:
    """A state message (CDR: a 4-byte header, then float64 fields) as its values."""
    return np.frombuffer(payload[len(fmcap.CDR_HEADER) :], dtype="<f8")


def test_a_feed_serves_the_mcap_channels_and_the_rows_it_was_offered():
    sc = load_scenario(FAULTS)
    feed = LiveFeed(sc.names, pack_safety(sc), {"arena": {"z": list(sc.arena.z_m)}}, port=0)
    viewer = Viewer(feed.port)
    try:
        rows = np.zeros((len(sc.names), len(LOG_FIELDS)))
        feed.offer(0.0, rows)  # the channels are advertised once they exist
        chans = viewer.advertised({"/scene/vehicles", "/tf", "/events", "/vehicles/leader/state"})
        assert chans["/scene/vehicles"]["schemaName"] == "foxglove.SceneUpdate"
        assert chans["/tf"]["schemaName"] == "foxglove.FrameTransforms"
        assert chans["/vehicles/leader/state"]["schemaName"] == fmcap.STATE_SCHEMA
        viewer.subscribe("/vehicles/leader/state")
        # the subscription is live once a row offered after it arrives (no wait on the clock)
        t, deadline = 0.0, time.monotonic() + 30.0
        while not viewer.got and time.monotonic() < deadline:
            t += 1 / FEED_HZ
            feed.offer(100.0 + t, rows)  # before the rows under test, on the feed's grid
            viewer.receive_for(0.05)
        assert viewer.got, "no message after subscribing"
        first = len(viewer.got)
        for k in range(1, 11):  # ten rows, 1 / FEED_HZ apart: each is passed on
            rows[0, LF["x_meas"]] = 0.1 * k
            feed.offer(1000.0 + k / FEED_HZ, rows)
        got = viewer.receive_until(first + 10, timeout=30.0)
        xs = [state_values(p)[1 + LF["x_meas"]] for _, p in got]
        assert xs[-10:] == pytest.approx([0.1 * k for k in range(1, 11)])
        assert [t for t, _ in got][-1] == round((1000.0 + 10 / FEED_HZ) * 1e9)  # the run's own time
        offered = feed.offered
        feed.offer(1000.0 + 10 / FEED_HZ + 1e-4, rows)  # sooner than 1 / FEED_HZ after the last: skipped
        assert feed.offered == offered and feed.dropped == 0
    finally:
        viewer.close()
        feed.close()


@pytest.mark.xdist_group("flights-b")
def test_a_viewer_follows_a_loopback_flight_live(tmp_path):
    # real time: a live view is watched on the wall clock (in lockstep this short flight
    # would be over before a viewer had subscribed)
    with Lab(scen=FAULTS, lockstep=False) as lab:
        fl = Flight(lab, tmp_path / "log", "--live", "0", scen=FAULTS)
        fl.wait_event("leader", "phase", "takeoff")
        port = None
        deadline = time.monotonic() + 30
        while port is None and time.monotonic() < deadline:  # fly printed its port at start
            line = fl.proc.stdout.readline()
            got = re.search(r"live view: ws://127.0.0.1:(\d+)", line)
            port = int(got[1]) if got else None
        viewer = Viewer(port)
        viewer.advertised({"/vehicles/leader/state", "/scene/vehicles"})
        viewer.subscribe("/vehicles/leader/state")
        msgs = viewer.receive_for(3.0)
        viewer.close()
        rc, out, err = fl.finish()
    assert rc == 0, out + err
    # the stated rate (FEED_HZ, 50 Hz) while it flies, the station's own clock
    times = np.array([t for t, _ in msgs]) / 1e9
    assert len(times) >= 0.8 * 3.0 * FEED_HZ and np.all(np.diff(times) > 0)
    assert np.median(np.diff(times)) == pytest.approx(1 / FEED_HZ, rel=0.2)
    # what it received is what the station logged
    from formflight.log import read_log

    log = read_log(tmp_path / "log")
    meta = json.loads((tmp_path / "log" / "meta.json").read_text())
    assert meta["live_view"]["offered"] > 0 and meta["live_view"]["dropped"] == 0  # never blocked
    # frame arrival -> command: the live view's work is in its own process (the 10 % bound
    # against a flight without it is measured by benchmarks/bench_station.py --live)
    assert meta["cmd_latency_ms"]["p50"] < 2.0, meta["cmd_latency_ms"]
    t, values = times[-1], state_values(msgs[-1][1])
    k = int(np.argmin(np.abs(log.t - t)))
    assert values[1 + LF["x_meas"]] == pytest.approx(log.data[k, 0, LF["x_meas"]], abs=1e-5)
