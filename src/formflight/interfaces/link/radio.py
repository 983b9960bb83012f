"""A radio on loopback: a UDP relay with a byte rate, a one-way latency and packet loss.

``formflight sitl --radio 57600,10,0.01`` puts one relay in front of each vehicle: the ground
station talks to the relay's port, the relay forwards each datagram after it has "crossed
the air" (queued behind earlier bytes at ``baud / 10`` bytes per second, plus the latency),
or drops it with probability ``loss``; the same in the other direction. A serial radio such
as an XBee at 57600 baud carries 5760 B/s, which is what makes a 100 Hz setpoint stream fall
behind (docs/lab-guide.md, "Radios: one link per vehicle").
"""

from __future__ import annotations

import heapq
import random
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass

from ...errors import UserError


@dataclass(frozen=True)
class RadioSpec:
    """Byte rate (from baud, 10 bits per byte), one-way latency [s], loss probability."""

    baud: int
    latency_s: float = 0.0
    loss: float = 0.0

    @property
    def bytes_per_s(self) -> float:
        return self.baud / 10.0


def parse_radio(text: str) -> RadioSpec:
    """``BAUD[,LATENCY_MS[,LOSS]]`` -> :class:`RadioSpec`."""
    parts = text.split(",")
    try:
        baud = int(parts[0])
        lat = float(parts[1]) / 1000.0 if len(parts) > 1 else 0.0
        loss = float(parts[2]) if len(parts) > 2 else 0.0
    except ValueError:
        baud, lat, loss = -1, 0.0, 0.0
    if len(parts) > 3 or baud <= 0 or lat < 0 or not 0 <= loss < 1:
        raise UserError(f"--radio = {text!r}: expected BAUD[,LATENCY_MS[,LOSS]], e.g. 57600,10,0.01")
    return RadioSpec(baud, lat, loss)


class RadioRelay:
    """Relay between a public port (the ground station's side) and a vehicle's port."""

    def __init__(
        self, spec: RadioSpec, listen_port: int, vehicle_port: int, host: str = "127.0.0.1", seed: int = 0
    ) -> None:
        self.spec = spec
        self.vehicle = (host, vehicle_port)
        self.outer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.outer.bind((host, listen_port))
        self.inner = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.inner.bind((host, 0))
        self.gcs: tuple[str, int] | None = None
        self.rng = random.Random(seed)
        self.free_at = {"up": 0.0, "down": 0.0}  # when each direction's air is free again
        self.queue: list[tuple[float, int, str, bytes]] = []
        self.delivered = {"up": 0, "down": 0}
        #: (direction, arrival, due) of the latest datagrams accepted for the air [s, monotonic]
        self.schedule: deque[tuple[str, float, float]] = deque(maxlen=4096)
        self.dropped = {"up": 0, "down": 0}
        self._n = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="radio", daemon=True)
        self._thread.start()

    def _enqueue(self, direction: str, data: bytes) -> None:
        now = time.monotonic()
        if self.rng.random() < self.spec.loss:
            self.dropped[direction] += 1
            return
        start = max(now, self.free_at[direction])
        done = start + len(data) / self.spec.bytes_per_s
        self.free_at[direction] = done
        self.schedule.append((direction, now, done + self.spec.latency_s))
        self._n += 1
        heapq.heappush(self.queue, (done + self.spec.latency_s, self._n, direction, data))

    def _run(self) -> None:
        while not self._stop.is_set():
            timeout = 0.002
            if self.queue:
                timeout = max(0.0, min(timeout, self.queue[0][0] - time.monotonic()))
            ready, _, _ = select.select([self.outer, self.inner], [], [], timeout)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.outer:
                    self.gcs = addr
                    self._enqueue("up", data)
                else:
                    self._enqueue("down", data)
            now = time.monotonic()
            while self.queue and self.queue[0][0] <= now:
                _, _, direction, data = heapq.heappop(self.queue)
                try:
                    if direction == "up":
                        self.inner.sendto(data, self.vehicle)
                    elif self.gcs is not None:
                        self.outer.sendto(data, self.gcs)
                    self.delivered[direction] += 1
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.outer.close()
        self.inner.close()
