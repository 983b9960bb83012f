"""Real motion-capture systems through ``motioncapture`` (Vicon, OptiTrack, Qualisys, VRPN),
read in a child process and stamped with the host's monotonic clock.

``motioncapture`` exposes no timestamps, and its ``connect()`` and ``waitForNextFrame()``
block forever, *holding the GIL*, when no server answers or the stream stops (measured: a
ticking thread stops ticking). In-process, a wrong mocap address would freeze the ground
station, Ctrl-C included. So the library runs in a child process (``python -m
formflight.interfaces.mocap.lab``) that writes every frame, host-stamped with ``time.monotonic()``
(system-wide on Linux and macOS), to a pipe; the control loop waits on the pipe with
``select`` and parses it itself, keeping a queue of samples and each body's "last seen"
time, from which its watchdog decides that a body is lost. Closing kills the child
wherever it is blocked; the child also dies with its parent (Linux: PR_SET_PDEATHSIG).

Pipe records: ``C`` connected; ``E`` + u16 length + UTF-8 text: an error (the child then
exits); ``F`` + f64 host time + u16 count + count x (u16 body index, 7 x f64 position [m],
quaternion w, x, y, z), already in the lab's z-up frame; ``V`` + u16 count + count x u32:
vision estimates the relay has sent per body (about once a second).

With a vision relay (:mod:`formflight.interfaces.mocap.relay`) the child also forwards the poses to
the vehicles itself, and then outlives its parent by a bounded time instead of dying with
it: it reads JSON lines on its stdin (the first: ``{"key": HEX or null}``, the signing
secret, never on the command line; then ``{"dest": [INDEX, HOST, PORT]}`` as the station
learns where a ``udpin:`` link sends), and every frame re-arms a
:data:`ALARM_S` alarm with the default action, so a child blocked in the library with no
frames (and no parent to kill it) still ends.
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import os
import select
import signal
import struct
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING
from urllib.parse import parse_qs, urlparse

import numpy as np

from ...errors import UserError

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from ...clock import Clock
    from .relay import VisionRelay

SYSTEMS = {"vicon": "vicon", "optitrack": "optitrack", "qualisys": "qualisys", "vrpn": "vrpn", "mock": "mock"}
_R_YUP = (math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)  # +90 deg about x: y-up -> z-up


@dataclass
class MocapSample:
    """One body in one frame: its time stamp [s] (host time, monotonic; with a lockstep
    clock the lab time at which the station parsed it), position [m; z-up world] (3,),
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
    forms = "expected vicon://HOST, optitrack://HOST[:PORT], qualisys://HOST, vrpn://HOST or mavlink"
    u = urlparse(url)
    if u.scheme not in SYSTEMS:
        raise UserError(f"--mocap = {url!r}: {forms}")
    try:
        port = u.port  # (urllib raises ValueError for a port that is no number in 0-65535)
    except ValueError:
        raise UserError(f"--mocap = {url!r}: the port is not a number from 0 to 65535; {forms}") from None
    if not (u.hostname or u.scheme == "mock"):
        raise UserError(f"--mocap = {url!r}: no host (e.g. {u.scheme}://192.168.1.10); {forms}")
    q = {k: v[-1] for k, v in parse_qs(u.query).items()}
    axes = q.pop("axes", "z-up")
    if axes not in ("z-up", "y-up"):
        raise UserError(f"--mocap axes = {axes!r}: allowed z-up (default) or y-up (Motive's default)")
    opts: dict[str, str] = {}
    if u.scheme == "optitrack":
        opts = {
            "hostname": u.hostname or "",
            "interface_ip": q.get("interface", u.hostname or ""),
            "port_command": str(port or 1510),
        }
    elif u.scheme == "qualisys":
        opts = {"hostname": u.hostname or "", "port": str(port or 22222)}
    elif u.scheme == "mock":
        opts = {"rigid_bodies": q.get("bodies", ""), "frequency": q.get("hz", "100")}
    else:
        opts = {"hostname": (u.hostname or "") if not port else f"{u.hostname}:{port}"}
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

    ``clock``: the station's clock. With a lockstep clock (``clock.lockstep``) a sample is
    stamped with ``clock.now()`` [s, lab time] when it is parsed here, instead of the
    child's host time (which means nothing in simulated time): parse the frames of a step
    right after it (:meth:`wait_frames`), before the clock moves on. Without one, or with
    the wall clock, the stamps are the child's host times, as ever.

    Attributes:
        names: the rigid bodies the station wants (others are ignored).
        error: the reader's last error text ("" when fine).
        connected: the library connected to the server.
        frames: frames received (with or without wanted bodies).
    """

    def __init__(self, url: str, names: list[str], clock: Clock | None = None) -> None:
        self.url = url
        self.clock = clock if clock is not None and clock.lockstep else None  # None: host stamps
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
        self.relaying = False  # the reader forwards vision itself (start(relay=...))
        #: vision estimates the reader's relay has sent, per body (its ``V`` records)
        self.relayed: dict[str, int] = dict.fromkeys(self.names, 0)
        self._count_records = 0

    def start(self, relay: dict | None = None, key: bytes | None = None) -> MotionCaptureSource:
        """Start the reader process. ``relay``: the vision relay's spec (``rate_hz``,
        ``links``: per body ``{"fd", "kind", "dest"}`` or None; the link file descriptors
        are inherited), ``key``: the links' signing secret."""
        try:
            import motioncapture  # noqa: F401
        except ImportError:
            raise UserError(
                "reading a mocap system needs the lab extra: pip install 'formflight[lab]'"
            ) from None
        spec: dict = {"system": self.system, "options": self.options, "axes": self.axes, "names": self.names}
        fds: tuple[int, ...] = ()
        if relay is not None:
            spec["relay"] = relay
            spec["frame_clock"] = self.clock is not None  # lockstep: the relay on lab time
            fds = tuple(ln["fd"] for ln in relay["links"] if ln is not None)
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "formflight.interfaces.mocap.lab", json.dumps(spec)],
            stdin=subprocess.PIPE if relay is not None else subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            bufsize=0,
            pass_fds=fds,
        )
        assert self._proc.stdout is not None
        if relay is not None:
            self.relaying = True
            self._control({"key": key.hex() if key is not None else None})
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

    def _control(self, line: dict) -> None:
        """One JSON line to the reader's relay (see the module docstring)."""
        if self._proc is None or self._proc.stdin is None:
            return
        with contextlib.suppress(OSError, ValueError):
            self._proc.stdin.write((json.dumps(line) + "\n").encode())

    def relay_target(self, name: str, system: int, component: int) -> None:
        """Tell the relay which autopilot is behind ``name``'s link (for its LAND, should the
        station die)."""
        self._control({"target": [self.names.index(name), int(system), int(component)]})

    def relay_dest(self, name: str, host: str, port: int) -> None:
        """Tell the relay where ``name``'s UDP link sends (learned by a ``udpin:`` link)."""
        self._control({"dest": [self.names.index(name), host, int(port)]})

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
            elif kind == b"V":
                if len(buf) < pos + 3:
                    break
                (n,) = struct.unpack_from("<H", buf, pos + 1)
                if len(buf) < pos + 3 + 4 * n:
                    break
                counts = struct.unpack_from(f"<{n}I", buf, pos + 3)
                for name, c in zip(self.names, counts, strict=False):
                    self.relayed[name] = int(c)
                self._count_records += 1
                pos += 3 + 4 * n
            elif kind == b"F":
                if len(buf) < pos + 11:
                    break
                t, count = struct.unpack_from("<dH", buf, pos + 1)
                end = pos + 11 + count * _BODY.size
                if len(buf) < end:
                    break
                if self.clock is not None:
                    t = self.clock.now()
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

    def wait_frames(self, n: int, timeout: float) -> bool:
        """Block up to ``timeout`` [s, wall time] until :attr:`frames` (F records, with or
        without wanted bodies) is at least ``n``; True if it is. In lockstep: ``n`` is the
        lab's ``frames_sent`` after a step (every frame the lab has sent reaches the
        reader, when it was connected before the first step)."""
        self._pump()
        deadline = time.monotonic() + max(0.0, timeout)
        while self.frames < n:
            left = deadline - time.monotonic()
            if left <= 0.0 or self._fd < 0:
                return False
            readable, _, _ = select.select([self._fd], [], [], left)
            if readable:
                self._pump()
        return True

    def drain(self) -> list[MocapSample]:
        """All samples that arrived since the last call, oldest first."""
        self._pump()
        out = list(self._queue)
        self._queue.clear()
        return out

    def last_seen(self, name: str) -> float:
        """The time stamp [s] of a body's last sample (host time; lab time with a lockstep
        clock; -inf if never seen)."""
        return self._last_seen.get(name, -math.inf)

    def stop_relay(self, timeout: float = 1.0, step: Callable[[], None] | None = None) -> dict[str, int]:
        """Stop the relay (the flight is over) and return its final counts per body (waits up
        to ``timeout`` [s] for them; the last reported counts if they do not come). The child
        sends them with its next frame: in lockstep, ``step`` lets the lab send one."""
        if not self.relaying:
            return dict(self.relayed)
        self.relaying = False
        seen = self._count_records
        self._control({"stop": True})
        deadline = time.monotonic() + timeout
        while self._count_records == seen and self._fd >= 0 and time.monotonic() < deadline:
            if step is not None:
                step()
            self.wait(0.05)
            self._queue.clear()
        return dict(self.relayed)

    def detach(self) -> None:
        """Leave a relaying reader running on its own, as if the station had died: its
        next frame finds the pipe closed and it lands every vehicle that is still armed,
        sending vision until each is disarmed (:mod:`formflight.interfaces.mocap.relay`).
        For a station that ends with vehicles it could not see disarmed. Without a relay,
        the same as :meth:`close`."""
        if not self.relaying or self._proc is None:
            self.close()
            return
        self.relaying = False
        for pipe in (self._proc.stdin, self._proc.stdout):
            if pipe is not None:
                with contextlib.suppress(OSError):
                    pipe.close()
        self._fd = -1
        self._proc = None  # not ours to stop any more: it ends at disarm or after its linger

    def close(self) -> None:
        """Stop the reader process (and its relay), wherever it is blocked."""
        self.stop_relay()
        if self._proc is not None and self._proc.stdin is not None:
            with contextlib.suppress(OSError):
                self._proc.stdin.close()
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

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


ALARM_S = 30  # with a relay: a child that has seen no frame for this long ends [s]


_control_buf = bytearray()


def _read_control(blocking_s: float = 0.0) -> list[dict]:
    """Every complete JSON line the station has written on stdin, waiting up to
    ``blocking_s`` [s] for the first (empty if none, or stdin is closed). Read from the file
    descriptor, not through Python's buffered reader: lines that arrive together must not
    wait in its buffer where ``select`` cannot see them. Only a relaying reader has a
    control stdin."""
    fd = sys.stdin.fileno()
    with contextlib.suppress(OSError, ValueError):
        while b"\n" not in _control_buf:
            ready, _, _ = select.select([fd], [], [], blocking_s)
            if not ready:
                break
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            _control_buf.extend(chunk)
            blocking_s = 0.0
    *lines, rest = _control_buf.split(b"\n")
    _control_buf[:] = rest
    out = []
    for line in lines:
        with contextlib.suppress(ValueError):
            out.append(json.loads(line))
    return out


def _start_relay(spec: dict) -> tuple[VisionRelay | None, list[dict]]:
    """The child's vision relay (None without one) and the control lines already read.
    With a relay: the signing key from the first control line, and the :data:`ALARM_S`
    alarm armed (a child blocked with no frames and no parent still ends); without one, the
    child dies with its parent."""
    if not spec.get("relay"):
        _die_with_parent()
        return None, []
    from .relay import relay_from_spec

    pending = _read_control(blocking_s=10.0)  # the key first; more may have come with it
    first = pending.pop(0) if pending else {}
    key = bytes.fromhex(first["key"]) if first.get("key") else None
    relay = relay_from_spec(spec["relay"], key)
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    signal.alarm(ALARM_S)
    return relay, pending


def _body_records(
    bodies: dict, index: dict[str, int], axes: str, relay: VisionRelay | None, t: float
) -> list[bytes]:
    """The wanted bodies of one frame as pipe records (``_BODY``: index, position [m],
    quaternion w, x, y, z; z-up), each also handed to the relay (host time ``t`` [s])."""
    rec = []
    for name, rb in bodies.items():
        k = index.get(name)
        if k is None:
            continue
        r = rb.rotation
        if axes == "z-up":  # plain floats: half the time of the general path, per body
            x, y, z = rb.position.tolist()
            q = (r.w, r.x, r.y, r.z)
        else:
            pz, qz = to_z_up(rb.position, (r.w, r.x, r.y, r.z), axes)
            x, y, z = pz.tolist()
            q = tuple(qz.tolist())
        rec.append(_BODY.pack(k, x, y, z, *q))
        if relay is not None:
            relay.frame(t, k, (float(x), float(y), float(z)), tuple(float(c) for c in q))
    return rec


def _relay_control(relay: VisionRelay, lines: list[dict]) -> bool:
    """Carry out the station's control lines (``dest``, ``target``, ``stop``); True when
    one was a stop (the final counts are then due at once)."""
    stopped = False
    for line in lines:
        if line.get("dest"):
            relay.set_dest(*line["dest"])
        if line.get("target"):
            relay.set_target(*line["target"])
        if line.get("stop"):
            relay.stop()
            stopped = True
    return stopped


def reader_main(spec: dict) -> int:
    """The child: connect, then write every frame's wanted bodies to stdout (see module
    doc); with a relay, also forward them to the vehicles, and outlive the station.

    In a lockstep session (``spec["frame_clock"]``) the relay goes by the frames' own
    clock (their count times the frame period), not the host's, so it sends at its rate in
    lab time however fast the lab runs; and it sends a frame's vision before the frame's
    record is written to the pipe, so by the time the station has the frame (and asks the
    lab to step on) the vision is in the vehicle's socket: the lab reads it in the next
    step, the same step in every run. (A frame the lab dropped does not advance that clock.)"""
    relay, pending = _start_relay(spec)
    out = sys.stdout.buffer
    index = {n: k for k, n in enumerate(spec["names"])}

    def fail(text: str) -> int:
        b = text.encode()[:65000]
        with contextlib.suppress(OSError):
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
    next_count = 0.0
    # in lockstep the frames' own clock (count x period): the relay's rate and plausibility
    # then go by lab time, however fast the lab runs
    frame_dt = spec["relay"]["frame_dt"] if spec.get("frame_clock") and spec.get("relay") else 0.0
    frames = 0
    while True:
        try:
            mc.waitForNextFrame()
            frames += 1
            t = frames * frame_dt if frame_dt else time.monotonic()
            bodies = mc.rigidBodies
        except Exception as exc:
            return fail(f"{spec['system']} stream error: {exc}")
        rec = _body_records(bodies, index, spec["axes"], relay, t)
        if relay is not None:
            signal.alarm(ALARM_S)
            if relay.orphaned_at is not None:
                relay.poll_links()
                if relay.finished():
                    return 0
                continue
            lines, pending = pending + _read_control(), []
            if _relay_control(relay, lines):
                next_count = 0.0  # the final counts, now
        try:
            out.write(b"F" + struct.pack("<dH", t, len(rec)) + b"".join(rec))
            if relay is not None and t >= next_count:
                counts = relay.counts()
                out.write(b"V" + struct.pack(f"<H{len(counts)}I", len(counts), *counts))
                next_count = t + 1.0
            out.flush()
        except (BrokenPipeError, OSError):
            if relay is None:
                return 0  # the station is gone
            relay.orphan()  # the station is gone: go on until its vehicles are disarmed


if __name__ == "__main__":
    sys.exit(reader_main(json.loads(sys.argv[1])))
