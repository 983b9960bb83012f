"""The live view: a running flight (``fly --live``), simulated lab (``sitl --live``) or
replayed simulation (``simulate --live``) served over the Foxglove WebSocket protocol on
127.0.0.1, with the channels of its MCAP file (:mod:`formflight.studies.mcap`): the 3D scene
(``/scene/arena``, ``/scene/vehicles``, ``/tf``), each vehicle's state
(``/vehicles/<name>/state``, the same CDR schema) and the events (``/events``,
``foxglove.Log``). Foxglove or Lichtblick connects to ``ws://127.0.0.1:PORT`` while it flies.

It never slows the control loop: the server (foxglove-sdk, its own threads) runs in a
process of its own, and the loop hands it the newest log row per vehicle through a pipe
that never blocks: :meth:`LiveFeed.offer` writes one record (a few hundred bytes) with a
non-blocking ``write``; when the pipe is full the record is dropped, counted, and the next
one goes. The loop does no formatting, no GIL-holding work of the publisher's.

Times are the run's own (the station's flight time, the lab's time), as in its MCAP.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import struct
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import UserError
from ..log import LF, LOG_FIELDS, FlightLog
from . import mcap as fmcap

DEFAULT_PORT = 8765
#: the rows a feed passes on at most [Hz] (the loop offers every tick; the rest is skipped)
FEED_HZ = 50.0
_ROW, _EVENT = b"R", b"E"


class LiveFeed:
    """The loop's end of the live view: starts the server process, offers rows and events.

    Args:
        names: the vehicles (N,), leader first.
        safety_row: the run's safety thresholds (SF.SIZE,), for the vehicles drawn red.
        meta: the run's log metadata (the arena's floor height).
        port: the WebSocket port on 127.0.0.1 (0: a free one; :attr:`port` says which).
    """

    def __init__(
        self, names: Sequence[str], safety_row: np.ndarray, meta: dict, port: int = DEFAULT_PORT
    ) -> None:
        try:
            import foxglove  # noqa: F401
        except ImportError:
            raise UserError("the live view needs foxglove-sdk: pip install foxglove-sdk") from None
        self.names = list(names)
        spec = {"names": self.names, "safety": [float(v) for v in safety_row], "port": int(port)}
        spec["floor_z"] = float(meta.get("arena", {}).get("z", [0.0])[0])
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "formflight.studies.live", json.dumps(spec)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            bufsize=0,
        )
        assert self._proc.stdout is not None and self._proc.stdin is not None
        line = _read_line(self._proc.stdout.fileno(), timeout_s=30.0)
        if not line.startswith("port "):
            self.close()
            raise UserError(f"the live view did not start: {line or 'no answer'}")
        self.port = int(line.split()[1])
        self._fd = self._proc.stdin.fileno()
        os.set_blocking(self._fd, False)
        self._row = struct.Struct(f"<d{len(self.names) * len(LOG_FIELDS)}d")
        self._next = -math.inf
        self.offered = 0
        self.dropped = 0

    def offer(self, t: float, rows: np.ndarray) -> None:
        """The newest log rows (N, len(LOG_FIELDS)) at time ``t`` [s]: passed on at most at
        :data:`FEED_HZ`, dropped (and counted) if the pipe is full. Never blocks."""
        if t < self._next - 1e-9:  # (a tick's times carry rounding)
            return
        # on a grid of 1 / FEED_HZ (ticks come a little late or early: from the tick's own
        # time the rate would fall to the next tick after each period, 40 Hz at 200 Hz ticks)
        step = 1.0 / FEED_HZ
        self._next = self._next + step if self._next + step > t else t + step
        self._write(_ROW + self._row.pack(t, *rows.ravel().tolist()))

    def offer_truth(self, t: float, x: np.ndarray, armed: Sequence[bool]) -> None:
        """A simulated lab's true states ``x`` (N, X.SIZE) at time ``t`` [s]
        (:func:`true_rows`), as :meth:`offer`."""
        if t >= self._next - 1e-9:
            self.offer(t, true_rows(x, armed))

    def event(self, t: float, vehicle: str, what: str, value: object) -> None:
        """One event of the run (logged as ``foxglove.Log``)."""
        body = json.dumps([t, vehicle, what, str(value)]).encode()
        self._write(_EVENT + struct.pack("<I", len(body)) + body)

    def _write(self, record: bytes) -> None:
        self.offered += 1
        try:
            n = os.write(self._fd, record)
        except (BlockingIOError, BrokenPipeError, OSError):
            self.dropped += 1
            return
        if n < len(record):  # a partial record would desynchronise the stream: finish it
            with contextlib.suppress(OSError):
                os.set_blocking(self._fd, True)
                os.write(self._fd, record[n:])
                os.set_blocking(self._fd, False)

    def close(self) -> None:
        """Stop the server process."""
        if self._proc.stdin is not None:
            with contextlib.suppress(OSError):
                self._proc.stdin.close()
        try:
            self._proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        if self._proc.stdout is not None:
            self._proc.stdout.close()


def replay(feed: LiveFeed, log: FlightLog, speed: float = 1.0) -> None:
    """Serve a finished run (``simulate --live``) through ``feed`` paced at ``speed`` times
    real time: each row at its log time / ``speed`` from now, each event at its time."""
    t0 = time.monotonic()
    events = sorted(log.events, key=lambda e: e[0])
    j = 0
    for k, t in enumerate(log.t.tolist()):
        delay = t0 + (t - log.t[0]) / speed - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        while j < len(events) and events[j][0] <= t:
            feed.event(*events[j][:3], events[j][3])
            j += 1
        feed.offer(t, log.data[k])


def true_rows(x: np.ndarray, armed: Sequence[bool]) -> np.ndarray:
    """Log rows (N, len(LOG_FIELDS)) of vehicles' true states ``x`` (N, X.SIZE), for a
    simulated lab's live view (``sitl --live``): the true pose as both the true and the
    measured one, the reference at the vehicle (a lab knows no station's plan), the phase
    "formation" while airborne (the rules judge it), else "armed" or "preflight"."""
    from ..ground.mission import PH_ARMED, PH_FORMATION, PH_PREFLIGHT
    from ..vehicle.dynamics import X, quat_to_euler

    up = x[:, X.GROUND] < 0.5
    phases = np.where(up, PH_FORMATION, np.where(np.asarray(armed, dtype=bool), PH_ARMED, PH_PREFLIGHT))

    rows = np.zeros((x.shape[0], len(LOG_FIELDS)))
    p, v = x[:, X.P : X.P + 3], x[:, X.V : X.V + 3]
    for cols, val in ((("x", "y", "z"), p), (("vx", "vy", "vz"), v), (("x_meas", "y_meas", "z_meas"), p)):
        rows[:, LF[cols[0]] : LF[cols[2]] + 1] = val
    rows[:, LF["x_ref"] : LF["z_ref"] + 1] = p
    rows[:, LF["vx_est"] : LF["vz_est"] + 1] = v
    rows[:, LF["p"] : LF["r"] + 1] = x[:, X.W : X.W + 3]
    for i in range(x.shape[0]):
        rows[i, LF["roll"] : LF["yaw"] + 1] = quat_to_euler(*x[i, X.Q : X.Q + 4])
    rows[:, LF["phase"]] = np.asarray(phases, dtype=float)
    rows[:, LF["armed"]] = np.asarray(armed, dtype=float)
    return rows


def _read_line(fd: int, timeout_s: float) -> str:
    """One line from ``fd``, waiting up to ``timeout_s`` [s] ("" if none)."""
    buf = b""
    deadline = time.monotonic() + timeout_s
    while b"\n" not in buf and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            break
        chunk = os.read(fd, 4096)
        if not chunk:
            break
        buf += chunk
    return buf.split(b"\n", 1)[0].decode(errors="replace")


# ---- the server process -----------------------------------------------------------------------
class _Publisher:
    """The server side: channels of the run's MCAP, fed one record at a time."""

    def __init__(self, fg: Any, spec: dict) -> None:
        self.fg = fg
        self.names = list(spec["names"])
        self.sf = np.asarray(spec["safety"], dtype=float)
        self.floor_z = float(spec.get("floor_z", 0.0))
        self.ctx = fg.Context()
        self.server = fg.start_server(
            name="formflight", host="127.0.0.1", port=int(spec["port"]), context=self.ctx
        )
        schema = fg.Schema(
            name=fmcap.STATE_SCHEMA, encoding="ros2msg", data=fmcap.state_schema_text().encode()
        )
        self.states = [
            fg.Channel(fmcap.state_topic(n), schema=schema, message_encoding="cdr", context=self.ctx)
            for n in self.names
        ]
        self.arena = fg.channels.SceneUpdateChannel(fmcap.TOPIC_ARENA, context=self.ctx)
        self.scene = fg.channels.SceneUpdateChannel(fmcap.TOPIC_SCENE, context=self.ctx)
        self.tf = fg.channels.FrameTransformsChannel(fmcap.TOPIC_TF, context=self.ctx)
        self.events = fg.channels.LogChannel(fmcap.TOPIC_EVENTS, context=self.ctx)
        self.next_arena = -math.inf

    def row(self, t: float, rows: np.ndarray) -> None:
        """Publish one tick's rows (N, len(LOG_FIELDS)) at time ``t`` [s]."""
        log = FlightLog(self.names, np.array([t]), rows[None, :, :], meta={"position": "meas"})
        bits = fmcap.safety_bits(log, self.sf)
        pos = rows[:, LF["x_meas"] : LF["z_meas"] + 1]
        ref = rows[:, LF["x_ref"] : LF["z_ref"] + 1]
        track = np.linalg.norm(pos - ref, axis=1)
        form = np.linalg.norm((pos - ref)[:, :2], axis=1)  # a follower's reference: its place
        form[0] = math.nan
        ns = fmcap._ns(t)
        values = np.concatenate(
            [np.full((len(self.names), 1), t), rows, form[:, None], track[:, None], bits.T], axis=1
        )
        for ch, msg in zip(self.states, fmcap.cdr_messages(values), strict=True):
            ch.log(msg, log_time=ns)
        sc = fmcap._Scene(self.names, log.t, pos[None], ref[None], fmcap.quaternions(log), bits)
        if t >= self.next_arena:
            self.arena.log(fmcap._arena_update(t, self.sf, self.floor_z), log_time=ns)
            self.next_arena = t + 1.0
        self.tf.log(fmcap._transforms(sc, 0), log_time=ns)
        ents = [fmcap._vehicle_entity(sc, 0, k) for k in range(len(self.names))]
        self.scene.log(fmcap.fm.SceneUpdate(entities=[*ents, fmcap._links_entity(sc, 0)]), log_time=ns)

    def event(self, t: float, vehicle: str, what: str, value: str) -> None:
        level = getattr(fmcap.fm.LogLevel, fmcap.EVENT_LEVELS.get(what, "Info"))
        text = f"{vehicle}: {what}" + (f" {value}" if value else "")
        msg = fmcap.fm.Log(timestamp=fmcap._stamp(t), level=level, message=text, name=vehicle)
        self.events.log(msg, log_time=fmcap._ns(t))


def _records(fd: int, n_values: int) -> Any:
    """The feed's records from ``fd`` until it closes: ("R", t, rows) or ("E", event)."""
    row = struct.Struct(f"<d{n_values}d")
    buf = b""
    while True:
        chunk = os.read(fd, 65536)
        if not chunk:
            return
        buf += chunk
        while buf:
            kind = buf[:1]
            if kind == _ROW and len(buf) >= 1 + row.size:
                vals = row.unpack_from(buf, 1)
                buf = buf[1 + row.size :]
                yield "R", vals[0], np.asarray(vals[1:])
            elif kind == _EVENT and len(buf) >= 5 and len(buf) >= 5 + struct.unpack_from("<I", buf, 1)[0]:
                size = struct.unpack_from("<I", buf, 1)[0]
                yield "E", json.loads(buf[5 : 5 + size]), None
                buf = buf[5 + size :]
            else:
                break


def main(spec: dict) -> int:
    """The server process: start the server, say its port, publish until stdin closes."""
    fg = fmcap._foxglove()
    pub = _Publisher(fg, spec)
    sys.stdout.write(f"port {pub.server.port}\n")
    sys.stdout.flush()
    n = len(pub.names)
    for kind, a, b in _records(sys.stdin.fileno(), n * len(LOG_FIELDS)):
        if kind == "R":
            pub.row(a, b.reshape(n, len(LOG_FIELDS)))
        else:
            pub.event(float(a[0]), str(a[1]), str(a[2]), str(a[3]))
    pub.server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main(json.loads(sys.argv[1])))
