"""The flight log on the disk: ``flight.csv``, ``events.csv`` and ``meta.json``, written by a
thread of its own so that no file I/O happens in the control loop."""

from __future__ import annotations

import csv
import io
import json
import os
import threading
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ...log import LOG_FIELDS


class FlightLogWriter:
    """``flight.csv`` (one row per vehicle per tick), ``events.csv`` and ``meta.json``.

    The control loop only formats rows into memory; once a second (:meth:`maybe_flush`) it
    hands them to a thread of its own that writes them and syncs them to the disk, so a
    crash of ``fly`` loses at most the last second or so. No file I/O happens in the loop:
    on ext4 a ``write`` can wait behind another process's ``fsync`` (the journal commit)
    for a tenth of a second or more, which would stop the mocap-driven ticks.
    """

    def __init__(self, out: Path, meta: dict) -> None:
        out.mkdir(parents=True, exist_ok=True)
        self.out = out
        (out / "meta.json").write_text(json.dumps(meta, indent=2))
        self.f = (out / "flight.csv").open("w")
        self.e = (out / "events.csv").open("w", newline="")
        self._fmt = "%.4f,%s," + ",".join(["%.7g"] * len(LOG_FIELDS)) + "\n"
        self._rows: list[str] = ["t,vehicle," + ",".join(LOG_FIELDS) + "\n"]
        self._ebuf = io.StringIO()
        self._events = csv.writer(self._ebuf)  # values hold commas ("at (x, y, z) m"): quoted
        self._events.writerow(("t", "vehicle", "event", "value"))
        self.last_flush = time.monotonic()
        self._handed: deque[tuple[str, str]] = deque()  # (rows, events) for the writer thread
        self._ready = threading.Event()
        self._closing = False
        self._writer = threading.Thread(target=self._write_handed, name="flight-log", daemon=True)
        self._writer.start()

    def _write_handed(self) -> None:
        while True:
            self._ready.wait()
            self._ready.clear()
            closing = self._closing  # read first: close() hands its last rows before setting it
            while self._handed:
                rows, events = self._handed.popleft()
                for fh, text in ((self.f, rows), (self.e, events)):
                    if text:
                        fh.write(text)
                        fh.flush()
                        os.fsync(fh.fileno())
            if closing:
                return

    def rows(self, t: float, vehicles: list[str], block: np.ndarray) -> None:
        """One CSV line per vehicle: ``block`` (n_vehicles, len(LOG_FIELDS))."""
        fmt = self._fmt
        self._rows.append("".join(fmt % (t, v, *r) for v, r in zip(vehicles, block.tolist(), strict=True)))

    def event(self, t: float, vehicle: str, event: str, value: object) -> None:
        self._events.writerow((f"{t:.4f}", vehicle, event, value))

    def maybe_flush(self, force: bool = False) -> None:
        """Hand what was logged to the writer thread (once a second, or now)."""
        now = time.monotonic()
        if force or now - self.last_flush >= 1.0:
            events = self._ebuf.getvalue()
            self._ebuf.seek(0)
            self._ebuf.truncate()
            self._handed.append(("".join(self._rows), events))
            self._rows = []
            self._ready.set()
            self.last_flush = now

    def close(self, extra_meta: dict | None = None) -> None:
        """Write out, sync and close; ``extra_meta`` (end-of-flight figures) is merged into
        meta.json."""
        self.maybe_flush(force=True)
        self._closing = True
        self._ready.set()
        self._writer.join(timeout=30.0)
        self.f.close()
        self.e.close()
        if extra_meta:
            path = self.out / "meta.json"
            meta = json.loads(path.read_text())
            meta.update(extra_meta)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(meta, indent=2))
            os.replace(tmp, path)


def _percentiles_ms(samples: Sequence[float]) -> dict[str, float] | None:
    """p50 and p99 of ``samples`` [s] in milliseconds (None without samples)."""
    if not samples:
        return None
    p50, p99 = np.percentile(np.asarray(samples), (50, 99)) * 1e3
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}
