"""Real motion-capture systems through ``motioncapture`` (Vicon, OptiTrack, Qualisys, VRPN),
read on a worker thread and stamped with the host's monotonic clock.

``motioncapture`` exposes no timestamps, and its ``connect()`` and ``waitForNextFrame()``
block forever when no server answers or the stream stops, so they never run on the control
thread: the worker keeps the newest pose of each body and a queue of samples, and the
control side's watchdog decides from the per-body "last seen" time that a body is lost.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from urllib.parse import parse_qs, urlparse

import numpy as np

from ..errors import UserError

SYSTEMS = {"vicon": "vicon", "optitrack": "optitrack", "qualisys": "qualisys", "vrpn": "vrpn", "mock": "mock"}
_R_YUP = (math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)  # +90 deg about x: y-up -> z-up


@dataclass
class MocapSample:
    """One body in one frame: host time [s, monotonic], position [m; z-up world] (3,),
    quaternion (w, x, y, z; body -> world)."""

    t: float
    name: str
    position: np.ndarray
    quaternion: np.ndarray


def parse_mocap_url(url: str) -> tuple[str, dict[str, str], str]:
    """``optitrack://127.0.0.1:1510?interface=127.0.0.1&axes=y-up`` -> (system, options, axes).

    Raises:
        UserError: unknown system or malformed URL, naming the allowed forms.
    """
    u = urlparse(url)
    if u.scheme not in SYSTEMS or not (u.hostname or u.scheme == "mock"):
        raise UserError(
            f"--mocap = {url!r}: expected vicon://HOST, optitrack://HOST[:PORT], qualisys://HOST, "
            "vrpn://HOST or mavlink"
        )
    q = {k: v[-1] for k, v in parse_qs(u.query).items()}
    axes = q.pop("axes", "z-up")
    if axes not in ("z-up", "y-up"):
        raise UserError(f"--mocap axes = {axes!r}: allowed z-up (default) or y-up (Motive's default)")
    opts: dict[str, str] = {}
    if u.scheme == "optitrack":
        opts = {
            "hostname": u.hostname or "",
            "interface_ip": q.get("interface", u.hostname or ""),
            "port_command": str(u.port or 1510),
        }
    elif u.scheme == "qualisys":
        opts = {"hostname": u.hostname or "", "port": str(u.port or 22222)}
    elif u.scheme == "mock":
        opts = {"rigid_bodies": q.get("bodies", ""), "frequency": q.get("hz", "100")}
    else:
        opts = {"hostname": u.hostname if not u.port else f"{u.hostname}:{u.port}"}
    return SYSTEMS[u.scheme], opts, axes


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def to_z_up(p, q, axes: str) -> tuple[np.ndarray, np.ndarray]:
    """Convert a pose from the server's axes to the lab's z-up frame."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    if axes == "y-up":
        p = np.array([p[0], -p[2], p[1]])
        r = _R_YUP
        q = np.array(_qmul(_qmul(r, q), (r[0], -r[1], -r[2], -r[3])))
    return p, q


class MotionCaptureSource:
    """A mocap system read on a worker thread.

    Attributes:
        names: the rigid bodies the station wants (others are ignored).
        error: the worker's last error text ("" when fine).
    """

    def __init__(self, url: str, names: list[str]) -> None:
        self.system, self.options, self.axes = parse_mocap_url(url)
        self.names = list(names)
        self.error = ""
        self.connected = False
        self.started = False
        self.frames = 0
        self._lock = threading.Lock()
        self._queue: deque[MocapSample] = deque(maxlen=20000)
        self._last_seen: dict[str, float] = {}
        self._stop = threading.Event()
        self.frame_event = threading.Event()  # set whenever a frame with wanted bodies arrives
        self._thread = threading.Thread(target=self._run, name="mocap", daemon=True)

    def start(self) -> MotionCaptureSource:
        try:
            import motioncapture  # noqa: F401
        except ImportError:
            raise UserError(
                "reading a mocap system needs the lab extra: pip install 'formflight[lab]'"
            ) from None
        self._thread.start()
        self.started = True
        return self

    def _run(self) -> None:
        import motioncapture

        try:
            mc = motioncapture.connect(self.system, self.options)
        except Exception as exc:  # the library raises plain RuntimeErrors
            self.error = f"cannot connect to {self.system}: {exc}"
            return
        self.connected = True
        wanted = set(self.names)
        while not self._stop.is_set():
            try:
                mc.waitForNextFrame()
                t = time.monotonic()
                bodies = mc.rigidBodies
            except Exception as exc:
                self.error = f"{self.system} stream error: {exc}"
                return
            samples = []
            for name, rb in bodies.items():
                if name not in wanted:
                    continue
                r = rb.rotation
                p, q = to_z_up(rb.position, (r.w, r.x, r.y, r.z), self.axes)
                samples.append(MocapSample(t, name, p, q))
            with self._lock:
                self.frames += 1
                for s in samples:
                    self._queue.append(s)
                    self._last_seen[s.name] = t
            if samples:
                self.frame_event.set()

    def drain(self) -> list[MocapSample]:
        """All samples that arrived since the last call, oldest first."""
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
        return out

    def last_seen(self, name: str) -> float:
        """Host time [s] a body was last seen (-inf if never)."""
        with self._lock:
            return self._last_seen.get(name, -math.inf)

    def close(self) -> None:
        """Ask the worker to stop (it may stay blocked in the library until the next frame)."""
        self._stop.set()
