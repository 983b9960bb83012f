"""Real motion-capture systems through ``motioncapture`` (Vicon, OptiTrack, Qualisys, VRPN),
read in a child process and stamped with the host's monotonic clock.

``motioncapture`` exposes no timestamps, and its ``connect()`` and ``waitForNextFrame()``
block forever, *holding the GIL*, when no server answers or the stream stops (measured: a
ticking thread stops ticking). In-process, a wrong mocap address would freeze the ground
station, Ctrl-C included. So the library runs in a child process (``python -m
formflight.mocap.lab``) that writes every frame, host-stamped with ``time.monotonic()``
(system-wide on Linux and macOS), to a pipe; the control loop waits on the pipe with
``select`` and parses it itself, keeping a queue of samples and each body's "last seen"
time, from which its watchdog decides that a body is lost. Closing kills the child
wherever it is blocked; the child also dies with its parent (Linux: PR_SET_PDEATHSIG).

Pipe records: ``C`` connected; ``E`` + u16 length + UTF-8 text: an error (the child then
exits); ``F`` + f64 host time + u16 count + count x (u16 body index, 7 x f64 position [m],
quaternion w, x, y, z), already in the lab's z-up frame.
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import os
import select
import struct
import subprocess
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING
from urllib.parse import parse_qs, urlparse

import numpy as np

from ..errors import UserError

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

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
        opts = {"hostname": (u.hostname or "") if not u.port else f"{u.hostname}:{u.port}"}
    return SYSTEMS[u.scheme], opts, axes


def _qmul(
    a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray
) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def to_z_up(p: ArrayLike, q: ArrayLike, axes: str) -> tuple[np.ndarray, np.ndarray]:
    """Convert a pose from the server's axes to the lab's z-up frame."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    if axes == "y-up":
        p = np.array([p[0], -p[2], p[1]])
        r = _R_YUP
        q = np.array(_qmul(_qmul(r, q), (r[0], -r[1], -r[2], -r[3])))
    return p, q


class MotionCaptureSource:
    """A mocap system read in a child process (see the module docstring). The caller's
    thread reads the pipe (:meth:`wait`, :meth:`drain`): no reader thread, so a frame wakes
    the control loop directly, without a hand-over of the GIL.

    Attributes:
        names: the rigid bodies the station wants (others are ignored).
        error: the reader's last error text ("" when fine).
        connected: the library connected to the server.
        frames: frames received (with or without wanted bodies).
    """

    def __init__(self, url: str, names: list[str]) -> None:
        self.url = url
        self.system, self.options, self.axes = parse_mocap_url(url)
        self.names = list(names)
        self.error = ""
        self.connected = False
        self.started = False
        self.frames = 0
        self._queue: deque[MocapSample] = deque(maxlen=20000)
        self._last_seen: dict[str, float] = {}
        self._buf = bytearray()
        self._proc: subprocess.Popen | None = None
        self._fd = -1

    def start(self) -> MotionCaptureSource:
        try:
            import motioncapture  # noqa: F401
        except ImportError:
            raise UserError(
                "reading a mocap system needs the lab extra: pip install 'formflight[lab]'"
            ) from None
        spec = {"system": self.system, "options": self.options, "axes": self.axes, "names": self.names}
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "formflight.mocap.lab", json.dumps(spec)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            bufsize=0,
        )
        assert self._proc.stdout is not None
        self._fd = self._proc.stdout.fileno()
        os.set_blocking(self._fd, False)
        self.started = True
        return self

    def _pump(self) -> int:
        """Read what the child has written and parse every complete record; returns the
        number of new samples."""
        if self._fd < 0:
            return 0
        eof = False
        while True:
            try:
                chunk = os.read(self._fd, 65536)
            except BlockingIOError:
                break
            except OSError:
                eof = True
                break
            if not chunk:
                eof = True
                break
            self._buf += chunk
        n_new = self._parse()
        if eof:
            self._fd = -1
            code = self._proc.poll() if self._proc is not None else None
            if not self.error and code not in (0, -15, -9):
                self.error = f"{self.system} reader exited (code {code})"
        return n_new

    def _parse(self) -> int:
        buf, pos, n_new = self._buf, 0, 0
        while pos < len(buf):
            kind = buf[pos : pos + 1]
            if kind == b"C":
                self.connected = True
                pos += 1
            elif kind == b"E":
                if len(buf) < pos + 3:
                    break
                (n,) = struct.unpack_from("<H", buf, pos + 1)
                if len(buf) < pos + 3 + n:
                    break
                self.error = bytes(buf[pos + 3 : pos + 3 + n]).decode(errors="replace")
                pos += 3 + n
            elif kind == b"F":
                if len(buf) < pos + 11:
                    break
                t, count = struct.unpack_from("<dH", buf, pos + 1)
                end = pos + 11 + count * _BODY.size
                if len(buf) < end:
                    break
                for k in range(count):
                    idx, *v = _BODY.unpack_from(buf, pos + 11 + k * _BODY.size)
                    name = self.names[idx]
                    self._queue.append(MocapSample(t, name, np.array(v[:3]), np.array(v[3:])))
                    self._last_seen[name] = t
                n_new += count
                self.frames += 1
                pos = end
            else:  # cannot happen with our child; do not guess at resynchronising
                self.error = f"{self.system} reader: corrupt record {bytes(kind)!r}"
                self._fd = -1
                break
        del buf[:pos]
        return n_new

    def wait(self, timeout: float) -> bool:
        """Block up to ``timeout`` [s] until samples are pending; True if there are some."""
        if self._queue or self._pump():
            return True
        if self._fd < 0:
            time.sleep(max(0.0, timeout))
            return False
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            left = deadline - time.monotonic()
            if left <= 0.0:
                return False
            readable, _, _ = select.select([self._fd], [], [], left)
            if readable and (self._pump() or self._fd < 0):
                return bool(self._queue)

    def drain(self) -> list[MocapSample]:
        """All samples that arrived since the last call, oldest first."""
        self._pump()
        out = list(self._queue)
        self._queue.clear()
        return out

    def last_seen(self, name: str) -> float:
        """Host time [s] a body was last seen (-inf if never)."""
        return self._last_seen.get(name, -math.inf)

    def close(self) -> None:
        """Stop the reader process, wherever it is blocked."""
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        if self._proc is not None and self._proc.stdout is not None:
            self._proc.stdout.close()
        self._fd = -1


_BODY = struct.Struct("<H7d")


def _die_with_parent() -> None:
    """Linux: ask the kernel to SIGTERM this process when its parent dies."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


def reader_main(spec: dict) -> int:
    """The child: connect, then write every frame's wanted bodies to stdout (see module doc)."""
    _die_with_parent()
    out = sys.stdout.buffer
    names = list(spec["names"])
    index = {n: k for k, n in enumerate(names)}

    def fail(text: str) -> int:
        b = text.encode()[:65000]
        out.write(b"E" + struct.pack("<H", len(b)) + b)
        out.flush()
        return 1

    try:
        import motioncapture

        mc = motioncapture.connect(spec["system"], spec["options"])
    except Exception as exc:  # the library raises plain RuntimeErrors
        return fail(f"cannot connect to {spec['system']}: {exc}")
    out.write(b"C")
    out.flush()
    gc.collect()
    gc.freeze()
    axes = spec["axes"]
    while True:
        try:
            mc.waitForNextFrame()
            t = time.monotonic()
            bodies = mc.rigidBodies
        except Exception as exc:
            return fail(f"{spec['system']} stream error: {exc}")
        rec = []
        for name, rb in bodies.items():
            k = index.get(name)
            if k is None:
                continue
            r = rb.rotation
            if axes == "z-up":  # plain floats: half the time of the general path, per body
                x, y, z = rb.position.tolist()
                rec.append(_BODY.pack(k, x, y, z, r.w, r.x, r.y, r.z))
            else:
                p, q = to_z_up(rb.position, (r.w, r.x, r.y, r.z), axes)
                rec.append(_BODY.pack(k, *p, *q))
        try:
            out.write(b"F" + struct.pack("<dH", t, len(rec)) + b"".join(rec))
            out.flush()
        except (BrokenPipeError, OSError):
            return 0  # the station is gone


if __name__ == "__main__":
    sys.exit(reader_main(json.loads(sys.argv[1])))
