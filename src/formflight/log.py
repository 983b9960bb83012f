"""Flight and simulation logs: the per-tick record layout and its files.

A log is a time vector ``t`` (T,) [s] and a record array (T, N, len(LOG_FIELDS)) float64, one
row per vehicle per log tick, plus an event table. On disk (``write_log``):

- ``log_<vehicle>.csv``: one per vehicle, one row per log tick: ``t`` then every field;
  pandas ``read_csv`` and MATLAB ``readtable`` read it directly.
- ``events.csv``: ``t, vehicle, event, value`` (phase changes, failsafes, guards).
- ``log.npz``: the same arrays for fast reloading (``read_log``).
"""

from __future__ import annotations

import csv
import functools
import json
import os
import sys
import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .layout import layout

#: the log row, one group of columns per field: (field, its columns). The one declaration of
#: both the compiled writers' offsets (:data:`LOG`) and the files' column names
#: (:data:`LOG_FIELDS`).
_COLUMNS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("PHASE", ("phase",)),
    ("X", ("x", "y", "z")),  # true position [m; world]
    ("V", ("vx", "vy", "vz")),  # true velocity [m/s; world]
    ("ATT", ("roll", "pitch", "yaw")),  # true attitude [rad]
    ("RATE", ("p", "q", "r")),  # true body rates [rad/s]
    ("XMEAS", ("x_meas", "y_meas", "z_meas")),  # last mocap position used [m]
    ("VEST", ("vx_est", "vy_est", "vz_est")),  # estimated velocity [m/s]
    ("XREF", ("x_ref", "y_ref", "z_ref")),  # reference in use [m]
    ("VREF", ("vx_ref", "vy_ref", "vz_ref")),  # its velocity [m/s]
    ("AFF", ("ax_ff", "ay_ff", "az_ff")),  # reference feed-forward acceleration [m/s^2]
    ("ACMD", ("ax_cmd", "ay_cmd", "az_cmd")),  # commanded acceleration after limits [m/s^2]
    ("THRUST", ("thrust_cmd",)),  # commanded thrust [N]
    ("ATTCMD", ("roll_cmd", "pitch_cmd")),  # commanded attitude [rad]
    ("ARMED", ("armed",)),  # vehicle-side armed flag
    ("MOCAP_AGE", ("mocap_age",)),  # time since the last valid own mocap sample [s]
    ("SIGMA", ("sigma_x", "sigma_y")),  # sliding variables [m/s]
    ("GROUND", ("ground",)),  # resting on the floor
    ("F", ("f1", "f2", "f3", "f4")),  # motor thrusts [N]
)
#: offsets of the log row for the compiled writers
LOG = layout("LOGLayout", "log row", [(g, len(cols)) for g, cols in _COLUMNS])
#: the columns of a log file, in row order
LOG_FIELDS: tuple[str, ...] = tuple(c for _, cols in _COLUMNS for c in cols)
LF = {name: k for k, name in enumerate(LOG_FIELDS)}


@dataclass
class FlightLog:
    """An in-memory log.

    Attributes:
        names: vehicle names (N,), leader first.
        t: times (T,) [s].
        data: records (T, N, LOG.SIZE).
        events: list of (t [s], vehicle name, event, value).
        meta: free-form metadata (scenario, seed, formation geometry for metrics).
    """

    names: list[str]
    t: np.ndarray
    data: np.ndarray
    events: list[tuple[float, str, str, float | str]] = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    def field(self, name: str, vehicle: int | str | None = None) -> np.ndarray:
        """One field as (T, N), or (T,) for one vehicle (by index or name)."""
        col = self.data[:, :, LF[name]]
        if vehicle is None:
            return col
        idx = self.names.index(vehicle) if isinstance(vehicle, str) else vehicle
        return col[:, idx]

    def position(self, vehicle: int | str) -> np.ndarray:
        """True position (T, 3) [m]."""
        idx = self.names.index(vehicle) if isinstance(vehicle, str) else vehicle
        return self.data[:, idx, LF["x"] : LF["z"] + 1]


def write_log(log: FlightLog, out_dir: Path) -> list[Path]:
    """Write ``log_<vehicle>.csv`` (one per vehicle), ``events.csv`` and ``log.npz`` into
    ``out_dir``; return the paths.

    ``log.npz`` is stored uncompressed: the log's floats compress by only about a quarter
    (a paper run: 10.4 MB raw, 7.7 MB deflated), and deflating them cost 0.3 s, half of the
    writing, where storing costs about 0.02 s."""
    return start_write_log(log, out_dir, background=False).wait()


@dataclass
class LogWrite:
    """A log being written (:func:`start_write_log`): :meth:`wait` for its files."""

    paths: list[Path]
    pids: dict[int, tuple[Path, ...]] = field(default_factory=dict)  # writer process -> its files

    def wait(self) -> list[Path]:
        """Wait until every file is written; return the paths. Raises OSError naming the
        files whose writer failed (its traceback went to stderr)."""
        failed: list[str] = []
        for pid, paths in self.pids.items():
            _, status = os.waitpid(pid, 0)
            if os.waitstatus_to_exitcode(status) != 0:
                failed.extend(p.name for p in paths)
        self.pids = {}
        if failed:
            raise OSError(f"writing {', '.join(failed)} failed (see the error above)")
        return self.paths


def start_write_log(log: FlightLog, out_dir: Path, background: bool = True) -> LogWrite:
    """Start writing the files of :func:`write_log`; the caller goes on (metrics, figures)
    and calls :meth:`LogWrite.wait` before it reports them.

    The CSV rows of a paper run take about 0.06 s per vehicle to format (0.14 s with
    ``numpy.savetxt``, without the ahead-of-time module), and ``log.npz`` some 10 MB to
    write, so with ``background`` on Linux each vehicle's CSV, and ``log.npz`` with
    ``events.csv``, is written by a forked child process, in parallel with each other and
    with the caller. Elsewhere (no ``fork``, or other threads running, which a fork could
    copy mid-operation) everything is written here before this returns."""
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_paths = [out_dir / f"log_{name}.csv" for name in log.names]
    ev_path = out_dir / "events.csv"
    npz_path = out_dir / "log.npz"
    jobs: list[tuple[tuple[Path, ...], Callable[[], None]]] = [
        ((path,), functools.partial(_write_vehicle_csv, log, k, path)) for k, path in enumerate(csv_paths)
    ]
    jobs.append(((npz_path, ev_path), functools.partial(_write_arrays_and_events, log, npz_path, ev_path)))
    pids: dict[int, tuple[Path, ...]] = {}
    forking = background and sys.platform == "linux" and threading.active_count() == 1
    for paths, job in jobs:
        pid = os.fork() if forking else -1
        if pid == 0:  # the child: write its files, exit without running the parent's atexit
            code = 1
            try:
                job()
                code = 0
            except BaseException:
                traceback.print_exc()
            finally:
                os._exit(code)
        if pid > 0:
            pids[pid] = paths
        else:
            job()
    return LogWrite([*csv_paths, ev_path, npz_path], pids)


def _write_arrays_and_events(log: FlightLog, npz_path: Path, ev_path: Path) -> None:
    with ev_path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "vehicle", "event", "value"])
        for t, v, e, val in log.events:
            w.writerow([f"{t:.4f}", v, e, val])
    np.savez(
        npz_path,
        t=log.t,
        data=log.data,
        names=np.array(log.names),
        fields=np.array(LOG_FIELDS),
        meta=json.dumps(log.meta),
        events=json.dumps(log.events),
    )


def _write_vehicle_csv(log: FlightLog, k: int, path: Path) -> None:
    """One vehicle's CSV: t ``%.4f``, the first field ``%d``, the others ``%.7g``. With the
    ahead-of-time module, formatted in compiled code (:mod:`formflight.textfmt`: the same
    characters), else by ``numpy.savetxt``."""
    from . import textfmt  # (compiled code: not imported by what only reads logs)

    header = "t," + ",".join(LOG_FIELDS)
    table = np.column_stack([log.t, log.data[:, k, :]])
    run = textfmt.ahead_of_time()
    if run is not None:
        kinds = np.array([textfmt.FIXED4, textfmt.INTEGER] + [textfmt.GENERAL7] * (LOG.SIZE - 1))
        with path.open("wb") as fh:
            fh.write(header.encode() + b"\n")
            fh.write(textfmt.csv_rows(table, kinds, run))
        return
    fmt = ["%.4f", "%d"] + ["%.7g"] * (LOG.SIZE - 1)
    np.savetxt(path, table, delimiter=",", header=header, comments="", fmt=fmt)


def read_flight_log(folder: Path) -> FlightLog:
    """Read a ground-station flight log (``flight.csv``, ``events.csv``, ``meta.json``).

    The log is written incrementally, so after a crash its last line may be cut and its last
    tick incomplete: such rows are dropped, everything before them is read.
    """
    folder = Path(folder)
    meta = json.loads((folder / "meta.json").read_text())
    names = list(meta["names"])
    rows: dict[float, dict[str, list[float]]] = {}
    with (folder / "flight.csv").open() as fh:
        header = fh.readline().strip().split(",")
        if header[2:] != list(LOG_FIELDS):
            raise ValueError(f"{folder}: flight log fields do not match this formflight version")
        for line in fh:
            parts = line.rstrip("\n").split(",")
            if len(parts) != LOG.SIZE + 2 or not line.endswith("\n"):
                continue
            try:
                t = float(parts[0])
                vals = [float(v) for v in parts[2:]]
            except ValueError:
                continue
            rows.setdefault(t, {})[parts[1]] = vals
    times = sorted(t for t, d in rows.items() if len(d) == len(names))
    data = np.array([[rows[t][n] for n in names] for t in times]).reshape(len(times), len(names), LOG.SIZE)
    events: list = []
    ev_path = folder / "events.csv"
    if ev_path.exists():
        with ev_path.open() as fh:
            for r in csv.DictReader(fh):
                try:
                    events.append((float(r["t"]), r["vehicle"], r["event"], r["value"]))
                except (TypeError, ValueError):
                    continue
    return FlightLog(names=names, t=np.array(times), data=data, events=events, meta=meta)


def read_log(path: Path) -> FlightLog:
    """Read a log: a simulation's ``log.npz`` (or its folder) or a flight-log folder."""
    path = Path(path)
    if path.is_dir() and (path / "flight.csv").exists():
        return read_flight_log(path)
    if path.is_dir():
        path = path / "log.npz"
    with np.load(path, allow_pickle=False) as z:
        fields = [str(f) for f in z["fields"]]
        if tuple(fields) != LOG_FIELDS:
            raise ValueError(f"{path}: log fields do not match this formflight version")
        events = [tuple(e) for e in json.loads(str(z["events"]))]
        return FlightLog(
            names=[str(n) for n in z["names"]],
            t=z["t"],
            data=z["data"],
            events=events,
            meta=json.loads(str(z["meta"])),
        )
